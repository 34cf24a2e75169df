"""What the policy sees of the cue: the first frame of every cue value of a suite task, all cameras side by side, at a
given frame size (the checkpoint's data.image_size), upscaled without smoothing so each pixel stays visible.

    python benchmarks/probes/cue_frames.py --task press_button --size 32 --seed 5 --out cue.png

Rows: cue 0, 1, ... (press_button: 1 to 4 dots); columns: the task's cameras in sorted order.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="press_button")
    ap.add_argument("--size", type=int, default=32, help="rendered frame size (data.image_size)")
    ap.add_argument("--seed", type=int, default=5, help="layout seed (the same layout for every cue)")
    ap.add_argument("--scale", type=int, default=6, help="nearest-neighbour upscaling of the saved image")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()

    import numpy as np
    from PIL import Image

    from himem.envs import make_env
    from himem.envs.memsuite.tasks import _TASKS

    cued = sorted(k for k, c in _TASKS.items() if getattr(c, "n_cues", 0))
    if args.task not in cued:
        raise SystemExit(f"--task {args.task!r}: expected a suite task with cues, one of {cued}")
    n_cues = _TASKS[args.task].n_cues
    env = make_env(args.task, image_size=args.size)
    rows = []
    for cue in range(n_cues):
        obs, _ = env.reset(seed=args.seed, options={"cue": cue})
        rows.append(np.concatenate([np.asarray(obs["images"][k]) for k in sorted(obs["images"])], 1))
    env.close()
    grid = np.concatenate(rows, 0)
    Image.fromarray(grid).resize((grid.shape[1] * args.scale, grid.shape[0] * args.scale), Image.NEAREST).save(args.out)
    print(f"wrote {args.out}: {n_cues} cues x cameras {sorted(obs['images'])} at {args.size} px")


if __name__ == "__main__":
    main()
