"""Zero-shot robustness grid: success per task x perturbation dimension (LIBERO-Plus's seven) x level.

    OMP_NUM_THREADS=1 python benchmarks/bench_robustness.py --policy expert [--episodes 20] [--workers 2]
        [--tasks observe_and_pick_up,press_button,put_back_block] [--dims camera,noise] [--levels 1,2,3]
        [--image-size 64] [--sheets docs/robustness]

Every cell runs the same eval seeds (from 1_000_000) through ``himem.eval.robustness``, every camera
rendered. For the scripted expert the grid is a check of the suite, not of a policy: the expert reads
the simulator state, so every cell must stay at 1.0 (a perturbation must not change what the task asks).
For a checkpoint (``--policy runs/exp1/stage3``) it is the zero-shot robustness table (train clean, test
perturbed). Prints the table; writes benchmarks/results/robustness_<name>.json (name: expert or the
checkpoint folder's name). A second table says how much each level changes the first front-camera
frame (mean absolute pixel difference to the clean frame). ``--sheets DIR`` also draws the contact sheets (one front frame per level).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_NUM_THREADS", "1")


def main() -> int:
    from himem.data.store import atomic_write_text
    from himem.envs.perturb import DIMENSIONS
    from himem.eval import robustness
    from himem.eval.robustness_grid import DEFAULT_TASKS, contact_sheet, grid_table, image_change
    from himem.eval.runner import default_workers

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", default="expert")
    p.add_argument("--tasks", default=",".join(DEFAULT_TASKS))
    p.add_argument("--dims", default=",".join(DIMENSIONS))
    p.add_argument("--levels", default="1,2,3")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--workers", type=int, default=default_workers())
    p.add_argument("--image-size", type=int, default=None, help="default: 64 for the expert, the checkpoint's otherwise")
    p.add_argument("--out", default=None, help="default benchmarks/results/robustness_<name>.json")
    p.add_argument("--sheets", default=None, help="also write contact sheets <dim>.png here")
    a = p.parse_args()
    res = robustness(a.policy, tasks=a.tasks.split(","), dims=a.dims.split(","), levels=[int(x) for x in a.levels.split(",")],
                     episodes=a.episodes, workers=a.workers, image_size=a.image_size)
    levels = [int(x) for x in a.levels.split(",")]
    change = image_change(res["tasks"], res["dimensions"], levels, res["seeds"][:5], a.image_size or 64)
    res["front_image_change"] = change
    for t in change:
        for d in change[t]:
            change[t][d] = {"0": 0.0, **change[t][d]}
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    res.update({"machine": platform.platform(), "cpus": os.cpu_count(), "load_average": load, "workers": a.workers})
    print(f"Success per task x dimension x level ({a.episodes} eval seeds from {res['seeds'][0]}, policy {a.policy}):")
    print(res["text"])
    print("\nHow much each level changes the first front-camera frame (mean |perturbed - clean|, 0..255, 5 seeds):")
    print(grid_table(change, res["dimensions"], levels))
    name = "expert" if a.policy == "expert" else Path(a.policy).resolve().name
    out = Path(a.out) if a.out else Path(__file__).resolve().parent / "results" / f"robustness_{name}.json"
    atomic_write_text(out, json.dumps(res, indent=2))
    print(f"wall {res['wall_seconds']:.0f} s, load average {load:.1f} on {os.cpu_count()} cores; wrote {out}")
    if a.sheets:
        for d in a.dims.split(","):
            print(contact_sheet(d, Path(a.sheets)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
