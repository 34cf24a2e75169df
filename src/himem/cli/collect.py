"""``himem collect --task T --episodes N --out DIR``: scripted-expert demonstrations into a native store.

Worker processes (multiprocessing spawn) each build their own environment and expert, roll episodes
out on the seeds they are handed, and append the successful ones to the store themselves (the store's
atomic rename settles the races). Failed expert episodes are counted, never stored; more seeds are
drawn until N episodes are stored (at most 3N attempts). ``DIR/summary.json`` records the expert
success rate, mean episode length and seconds per episode.

Each stored episode has T = steps + 1 frames: the observation after the last action is kept, with
its action row masked out (``action_mask[-1] = False``). Metadata: seed, cue, per-step expert phase
(``phase``, ``phase_names``, ``segment``), ``cue_hidden_step`` and the env config.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

HELP = "record scripted-expert demonstrations into a store"

_W: dict[str, Any] = {}  # per-process env, expert and store


def add_arguments(p) -> None:
    p.add_argument("--task", required=True, help="suite task (see docs/suite.md)")
    p.add_argument("--episodes", type=int, required=True, help="successful episodes to store")
    p.add_argument("--out", required=True, help="store directory (created)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (1 = in this process)")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--cameras", default=None, help="comma list (default: all cameras of the task)")
    p.add_argument("--delay", type=int, default=None, help="hold steps after the cue is hidden (default: the task's)")
    p.add_argument("--delay-mode", default="wait", choices=["wait", "distractor"],
                   help="fill the delay by holding still (wait) or by pressing the side button (distractor)")
    p.add_argument("--seed-start", type=int, default=0, help="first collection seed (eval seeds start at 1_000_000)")
    p.add_argument("--instruction-split", default="train", choices=["train", "heldout", "all"])
    p.add_argument("--append", action="store_true", help="append to an existing store with the same cameras/dims")


def _env_kwargs(args) -> dict:
    return {"image_size": args.image_size, "cameras": args.cameras.split(",") if args.cameras else None,
            "delay": args.delay, "delay_mode": args.delay_mode, "instruction_split": args.instruction_split}


def _init(task: str, env_kwargs: dict, store_root: str) -> None:
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from himem.data.store import EpisodeStore
    from himem.envs import make_env
    from himem.envs.experts import make_expert

    _W["env"] = env = make_env(task, **env_kwargs)
    _W["expert"] = make_expert(env)
    _W["store"] = EpisodeStore(store_root)


def record_episode(env, expert, seed: int):
    """Roll the expert out once; returns (Episode or None if it failed, stats dict)."""
    import numpy as np

    from himem.data.schema import Episode
    from himem.envs.experts import PHASE_NAMES

    t0 = time.perf_counter()
    obs, info = env.reset(seed=int(seed))
    expert.reset(seed=int(seed))
    frames = {c: [im] for c, im in obs["images"].items()}
    proprio, actions = [obs["proprio"]], []
    term = trunc = False
    while not (term or trunc):
        a = expert.select_action(obs)
        obs, _, term, trunc, info = env.step(a)
        actions.append(a)
        proprio.append(obs["proprio"])
        for c, im in obs["images"].items():
            frames[c].append(im)
    steps = len(actions)
    stats = {"seed": int(seed), "success": bool(info["success"]), "length": steps, "seconds": time.perf_counter() - t0,
             "reason": info["failure_reason"] or ("truncated" if trunc else "")}
    if not info["success"]:
        return None, stats
    A = np.stack(actions + [np.zeros_like(actions[0])]).astype(np.float32)
    mask = np.ones(steps + 1, bool)
    mask[-1] = False
    u = env.unwrapped
    ep = Episode(
        images={c: np.stack(v) for c, v in frames.items()},
        proprio=np.stack(proprio).astype(np.float32),
        action=A,
        action_mask=mask,
        instruction=obs["instruction"],
        task=u.task.name,
        fps=10.0,
        metadata={
            "seed": int(seed), "cue": int(u.cue), "cue_hidden_step": int(info["cue_hidden_step"]),
            "phase": [int(p) for p in expert.phases + expert.phases[-1:]], "phase_names": PHASE_NAMES,
            "segment": [int(s) for s in expert.segments + expert.segments[-1:]], "env": u.config(), "source": "scripted_expert",
        },
    )
    return ep, stats


def _collect_one(seed: int) -> dict:
    ep, stats = record_episode(_W["env"], _W["expert"], seed)
    if ep is not None:
        stats["index"] = _W["store"].append(ep)
    return stats


def collect(task: str, episodes: int, out: str | Path, workers: int = 2, seed_start: int = 0, append: bool = False,
            progress: bool = True, **env_kwargs) -> dict:
    import multiprocessing as mp

    import numpy as np
    from tqdm import tqdm

    from himem.data.store import EpisodeStore, atomic_write_text
    from himem.envs import make_env
    from himem.errors import ConfigError

    if episodes < 1 or workers < 1:
        raise ConfigError(f"--episodes and --workers must be >= 1, got {episodes} and {workers}")
    probe = make_env(task, render=False, **env_kwargs)
    H = probe.image_size
    store = EpisodeStore.create(out, cameras={c: (H, H) for c in probe.cameras}, proprio_dim=probe.proprio_dim,
                                action_dim=probe.action_dim, fps=10.0, exist_ok=append,
                                info={"task": task, "env": probe.config(), "source": "himem collect"})
    env_cfg = probe.config()
    probe.close()
    before = len(store)
    t0 = time.perf_counter()
    stats: list[dict] = []
    next_seed, max_attempts = seed_start, 3 * episodes
    bar = tqdm(total=episodes, desc=f"collect {task}", unit="ep", disable=not progress)
    pool = None
    if workers > 1:
        pool = mp.get_context("spawn").Pool(workers, initializer=_init, initargs=(task, env_kwargs, str(store.root)))
    else:
        _init(task, env_kwargs, str(store.root))
    try:
        while sum(s["success"] for s in stats) < episodes and len(stats) < max_attempts:
            need = min(episodes - sum(s["success"] for s in stats), max_attempts - len(stats))
            seeds = list(range(next_seed, next_seed + need))
            next_seed += need
            it = pool.imap_unordered(_collect_one, seeds) if pool else map(_collect_one, seeds)
            for s in it:
                stats.append(s)
                bar.update(int(s["success"]))
                bar.set_postfix(failed=sum(not x["success"] for x in stats))
    finally:
        bar.close()
        if pool:
            pool.close()
            pool.join()
    ok = [s for s in stats if s["success"]]
    fails: dict[str, int] = {}
    for s in stats:
        if not s["success"]:
            fails[s["reason"]] = fails.get(s["reason"], 0) + 1
    summary = {
        "task": task, "episodes_requested": episodes, "episodes_stored": len(ok), "attempts": len(stats),
        "expert_success_rate": len(ok) / max(1, len(stats)), "failures": fails,
        "mean_episode_length": float(np.mean([s["length"] for s in ok])) if ok else 0.0,
        "seconds_per_episode": float(np.mean([s["seconds"] for s in stats])) if stats else 0.0,
        "wall_seconds": time.perf_counter() - t0, "workers": workers, "store_size_before": before,
        "seeds_stored": sorted(s["seed"] for s in ok), "env": env_cfg,
    }
    atomic_write_text(Path(out) / "summary.json", json.dumps(summary, indent=2))
    return summary


def main(args) -> int:
    s = collect(args.task, args.episodes, args.out, workers=args.workers, seed_start=args.seed_start, append=args.append,
                **_env_kwargs(args))
    print(f"stored {s['episodes_stored']}/{s['episodes_requested']} episodes of {s['task']} in {args.out} "
          f"(expert success {s['expert_success_rate']:.3f} over {s['attempts']} attempts, mean length "
          f"{s['mean_episode_length']:.1f} steps, {s['seconds_per_episode']:.2f} s/episode)")
    return 0 if s["episodes_stored"] == s["episodes_requested"] else 1
