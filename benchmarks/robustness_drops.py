"""Each perturbation dimension's relative drop from clean, side by side for several policies' robustness grids
(LIBERO-Plus's measure; the paper's Key Finding 1 compares the full model with w/o Stage II this way).

    python benchmarks/robustness_drops.py "HiMem-WAM=benchmarks/results/robustness_himem_X.json" \\
        "w/o Stage II=benchmarks/results/robustness_no_stage2_X.json" [--level 1] [--tasks observe_and_pick_up,put_back_block] \\
        [--out benchmarks/results/robustness_drops_X.json]

Each input is a ``bench_robustness.py`` result. The drop is 1 - perturbed / clean on the success averaged over the tasks
(``himem.eval.robustness_grid.relative_drops``). Prints one table per task set: the M(1) tasks, then all the grids'
tasks; each cell is the success in % and its relative change. Writes the numbers with the inputs' policies and configs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

M1_TASKS = ("observe_and_pick_up", "put_back_block")


def main(argv=None) -> int:
    from himem.data.store import atomic_write_text
    from himem.errors import ConfigError
    from himem.eval.robustness_grid import drops_table, relative_drops

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("grids", nargs="+", help="LABEL=PATH of a bench_robustness.py result")
    p.add_argument("--level", type=int, default=1)
    p.add_argument("--tasks", default=None, help="comma list; default: the M(1) tasks, then every task the grids share")
    p.add_argument("--out", default=None, help="write the drops as JSON here")
    a = p.parse_args(argv)
    results = {}
    for spec in a.grids:
        label, sep, path = spec.partition("=")
        if not sep or not Path(path).is_file():
            print(f"error: expected LABEL=PATH of a bench_robustness.py result, got {spec!r}"
                  + ("" if not sep else f" ({path} does not exist)"), file=sys.stderr)
            return 2
        results[label] = json.loads(Path(path).read_text())
    shared = [t for t in next(iter(results.values()))["tasks"] if all(t in r["grid"] for r in results.values())]
    dims = [d for d in next(iter(results.values()))["dimensions"] if all(d in r["dimensions"] for r in results.values())]
    sets = {"tasks": a.tasks.split(",")} if a.tasks else {"M(1) tasks": [t for t in M1_TASKS if t in shared], "all tasks": shared}
    out = {"level": a.level, "dimensions": dims, "inputs": {k: {"path": s.partition("=")[2], "policy": results[k]["policy"],
           "policy_config": results[k].get("policy_config"), "episodes": len(results[k]["seeds"])} for k, s in zip(results, a.grids)},
           "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "tables": {}}
    for name, tasks in sets.items():
        if not tasks:
            continue
        try:
            drops = relative_drops({k: r["grid"] for k, r in results.items()}, tasks, dims, [a.level])
        except ConfigError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print(f"\nLevel {a.level}, {name} ({', '.join(tasks)}): success % (relative change from clean)")
        print(drops_table(drops, dims, a.level))
        out["tables"][name] = {"tasks": tasks, "drops": drops}
    if a.out:
        atomic_write_text(Path(a.out), json.dumps(out, indent=2))
        print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
