"""Closed-loop success of trained Stage III policies on the built-in suite, through `himem eval`'s machinery.

    OMP_NUM_THREADS=1 MUJOCO_GL=egl python benchmarks/bench_closed_loop.py --run RUN --tasks observe_and_pick_up,pick_place \
        --episodes 100 --out benchmarks/results/closed_loop.json

Evaluates every variant found under RUN (``stage3`` = full HiMem-WAM, ``stage3_no_memory`` = the ablation) on seeds from
1,000,000 (disjoint from collection), prints a table (success, 95% Wilson CI, mean length, latency) and writes JSON that
carries each policy's config.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

VARIANT_DIRS = {"himem": "stage3", "no_memory": "stage3_no_memory"}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", required=True, help="run root holding stage3/ and stage3_no_memory/")
    p.add_argument("--tasks", required=True, help="comma list of suite tasks")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default="benchmarks/results/closed_loop.json")
    args = p.parse_args()

    from himem.data.store import atomic_write_text
    from himem.envs import TASKS
    from himem.eval import evaluate

    run = Path(args.run)
    variants = {v: run / d for v, d in VARIANT_DIRS.items() if (run / d).exists()}
    if not variants:
        raise SystemExit(f"{run}: no stage3/ or stage3_no_memory/ directory; train Stage III first")
    t0 = time.time()
    rows, results = [], {}
    for task in args.tasks.split(","):
        results[task] = {"memory": TASKS[task]["memory"], "variants": {}}
        for v, path in variants.items():
            r = evaluate(str(path), task, args.episodes, workers=args.workers, progress=True)
            results[task]["variants"][v] = {k: r[k] for k in ("success_rate", "ci95", "mean_length", "latency_ms", "failures",
                                                              "seeds", "policy_config", "episodes")}
            rows.append((task, TASKS[task]["memory"], v, r["episodes"], r["success_rate"], r["ci95"], r["mean_length"],
                         r["latency_ms"]["mean"]))
    print("| task | memory | variant | episodes | success | 95% CI | mean length | latency ms |")
    print("|---|---|---|---:|---:|---|---:|---:|")
    for t, m, v, n, s, ci, ml, lat in rows:
        print(f"| {t} | {m} | {v} | {n} | {s:.2f} | [{ci[0]:.2f}, {ci[1]:.2f}] | {ml:.1f} | {lat:.1f} |")
    out = {"command": "python benchmarks/bench_closed_loop.py " + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items()),
           "run": str(run), "tasks": results, "wall_seconds": time.time() - t0}
    atomic_write_text(Path(args.out), json.dumps(out, indent=2, default=str))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
