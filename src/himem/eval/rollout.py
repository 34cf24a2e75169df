"""The rollout loop every policy goes through (scripted experts included), and its statistics.

Seeds: collection uses seeds from 0 (``himem collect --seed-start``), evaluation from
``EVAL_SEED_START`` = 1_000_000, so an evaluated layout/cue pair was never in the training data.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

EVAL_SEED_START = 1_000_000


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    failure_reason: str  # "" when succeeded or truncated
    length: int  # steps taken
    truncated: bool
    seconds: float

    def to_dict(self) -> dict:
        return asdict(self)


def wilson_interval(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of a success rate k/n (returns (0, 1) for n = 0)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def run_episode(policy, env, seed: int, options: dict | None = None, on_step: Callable | None = None) -> EpisodeResult:
    """One closed-loop episode: ``env.reset(seed)``, ``policy.reset(seed)``, act until terminated/truncated."""
    t0 = time.perf_counter()
    obs, info = env.reset(seed=int(seed), options=options)
    policy.reset(seed=int(seed))
    steps, term, trunc = 0, False, False
    while not (term or trunc):
        action = np.asarray(policy.select_action(obs), np.float32)
        nobs, _, term, trunc, info = env.step(action)
        if on_step is not None:
            on_step(obs, action, info)
        obs, steps = nobs, steps + 1
    return EpisodeResult(int(seed), bool(info.get("success", False)), str(info.get("failure_reason", "")), steps,
                         bool(trunc and not term), time.perf_counter() - t0)


def rollout(policy, env, seeds: Iterable[int], progress: bool = False, desc: str = "eval") -> list[EpisodeResult]:
    seeds = list(seeds)
    it = seeds
    if progress:
        from tqdm import tqdm

        it = tqdm(seeds, desc=desc, unit="ep")
    return [run_episode(policy, env, s) for s in it]


def summarize(results: list[EpisodeResult]) -> dict[str, Any]:
    n = len(results)
    k = sum(r.success for r in results)
    lo, hi = wilson_interval(k, n)
    reasons: dict[str, int] = {}
    for r in results:
        if not r.success:
            key = r.failure_reason or ("truncated" if r.truncated else "unknown")
            reasons[key] = reasons.get(key, 0) + 1
    return {
        "episodes": n,
        "successes": k,
        "success_rate": k / n if n else 0.0,
        "ci95": [lo, hi],
        "mean_length": float(np.mean([r.length for r in results])) if n else 0.0,
        "seconds_per_episode": float(np.mean([r.seconds for r in results])) if n else 0.0,
        "failures": reasons,
    }


def format_table(rows: list[dict[str, Any]], columns: list[tuple[str, str]]) -> str:
    """A plain-text (markdown-compatible) table: ``columns`` = [(key, header)]."""

    def fmt(v):
        if isinstance(v, float):
            return f"{v:.3f}"
        if isinstance(v, (list, tuple)) and len(v) == 2 and all(isinstance(x, float) for x in v):
            return f"[{v[0]:.3f}, {v[1]:.3f}]"
        return str(v)

    cells = [[fmt(r.get(k, "")) for k, _ in columns] for r in rows]
    heads = [h for _, h in columns]
    widths = [max(len(h), *(len(c[i]) for c in cells)) if cells else len(h) for i, h in enumerate(heads)]
    line = lambda xs: "| " + " | ".join(x.ljust(w) for x, w in zip(xs, widths)) + " |"
    return "\n".join([line(heads), "|" + "|".join("-" * (w + 2) for w in widths) + "|"] + [line(c) for c in cells])
