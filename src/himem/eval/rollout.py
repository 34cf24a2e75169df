"""The rollout loop every policy goes through (scripted experts included), and its statistics.

Seeds: collection uses seeds from 0 (``himem collect --seed-start``), evaluation from
``EVAL_SEED_START`` = 1_000_000, so an evaluated layout/cue pair was never in the training data.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

EVAL_SEED_START = 1_000_000


TRACE_KEYS = ("memory_write", "write_gate", "read_gate", "boundary_prob", "bank_size", "new_chunk")  # step_info() keys


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    failure_reason: str  # "" when succeeded or truncated
    length: int  # steps taken
    truncated: bool
    seconds: float
    latency_ms: dict[str, float] = field(default_factory=dict)  # policy.select_action time: mean, p50, p95
    trace: dict[str, list] | None = None  # per-step values (see run_episode), only when recorded
    video: str | None = None  # path of the episode's mp4, when one was written
    step_ms: list[float] = field(default_factory=list, repr=False)  # raw select_action times (not in to_dict)

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("step_ms")
        if d["trace"] is None:
            d.pop("trace")
        if d["video"] is None:
            d.pop("video")
        return d


def wilson_interval(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of a success rate k/n (returns (0, 1) for n = 0)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def latency_stats(ms: list[float]) -> dict[str, float]:
    if not ms:
        return {"mean": 0.0, "p50": 0.0, "p95": 0.0}
    a = np.asarray(ms, float)
    return {"mean": float(a.mean()), "p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95))}


def run_episode(policy, env, seed: int, options: dict | None = None, on_step: Callable | None = None,
                record: bool = False, frames: list | None = None) -> EpisodeResult:
    """One closed-loop episode: ``env.reset(seed)``, ``policy.reset(seed)``, act until terminated/truncated.

    Every ``policy.select_action`` call is timed. ``record=True`` keeps a per-step trace: ``phase`` (the
    expert's, from ``info["phase"]``, -1 otherwise), ``events`` (what the step did, from ``info["events"]``, e.g.
    "press:button" or "grasp:block0,release:block1"; "" when nothing or the env does not say) and, when the policy has ``step_info() -> dict``
    (duck-typed, called after each ``select_action``), its keys of ``TRACE_KEYS`` (None where missing); a
    policy without ``step_info`` but with a cumulative ``memory_trace`` property (``HiMemPolicy``) gives
    the write, the gates and the bank size of its newest model step.
    ``frames`` (a list) receives every observation's images, the one after the last action included.
    """
    t0 = time.perf_counter()
    obs, info = env.reset(seed=int(seed), options=options)
    policy.reset(seed=int(seed))
    introspect = callable(getattr(policy, "step_info", None))
    from_trace = not introspect and hasattr(type(policy), "memory_trace")  # HiMemPolicy-style cumulative logs
    seen = [0]
    trace: dict[str, list] | None = {"phase": [], "events": []} if record else None
    if frames is not None:
        frames.append(obs["images"])
    steps, term, trunc, step_ms = 0, False, False, []
    while not (term or trunc):
        ts = time.perf_counter()
        action = np.asarray(policy.select_action(obs), np.float32)
        step_ms.append((time.perf_counter() - ts) * 1e3)
        si = None
        if record and introspect:
            si = policy.step_info()
        elif record and from_trace:
            si = _step_info_from_memory_trace(policy, seen)
        nobs, _, term, trunc, info = env.step(action)
        if trace is not None:
            trace["phase"].append(int(info.get("phase", -1)))
            trace["events"].append(",".join(str(e) for e in info.get("events", ()) or ()))
            for k in TRACE_KEYS if si else ():
                if k in si:
                    trace.setdefault(k, [None] * steps).append(_plain(si[k]))
            for k in TRACE_KEYS:  # keys seen earlier but missing this step
                if k in trace and len(trace[k]) == steps:
                    trace[k].append(None)
        if on_step is not None:
            on_step(obs, action, info)
        if frames is not None:
            frames.append(nobs["images"])
        obs, steps = nobs, steps + 1
    return EpisodeResult(int(seed), bool(info.get("success", False)), str(info.get("failure_reason", "")), steps,
                         bool(trunc and not term), time.perf_counter() - t0, latency_stats(step_ms), trace,
                         step_ms=step_ms)


def _step_info_from_memory_trace(policy, seen: list[int]) -> dict | None:
    """``step_info`` for policies that only expose a cumulative ``memory_trace`` (per model step: ``written``,
    ``alpha_w``, ``alpha_r``, ``bank_size``): the newest model step's values, or no write when the policy
    did not step its model this env step. None when the trace is missing or has another shape."""
    try:
        mt = policy.memory_trace
        if not bool(mt.get("enabled", False)):
            return None
        n = len(mt["written"])
        bank = int(mt["bank_size"][-1]) if len(mt["bank_size"]) else None
        if n == seen[0]:
            return {"memory_write": False, "bank_size": bank}
        seen[0] = n
        return {"memory_write": bool(mt["written"][-1]), "write_gate": float(mt["alpha_w"][-1]),
                "read_gate": float(mt["alpha_r"][-1]), "bank_size": bank}
    except (AttributeError, KeyError, IndexError, TypeError, ValueError):
        return None


def _plain(v):
    """numpy / torch scalars -> python numbers (JSON)."""
    if v is None or isinstance(v, (bool, int, float)):
        return v
    try:
        x = v.item() if hasattr(v, "item") else v
    except (ValueError, RuntimeError):  # not a scalar
        return None
    return x if isinstance(x, (bool, int, float)) else None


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
        "latency_ms": latency_stats([m for r in results for m in r.step_ms]),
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
