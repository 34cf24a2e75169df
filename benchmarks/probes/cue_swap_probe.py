"""Cue-swap probe on observe_and_pick_up (kept for the numbers in docs/stage3.md); the test itself now lives in
``himem.eval.cue_swap`` and runs as ``himem eval --policy CKPT --task TASK --cue-swap LAYOUTS``.

    python benchmarks/probes/cue_swap_probe.py CKPT_DIR [--layouts 12] [--out cue_swap.json]
"""

from __future__ import annotations

import argparse
import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> int:
    import torch

    from himem.data.store import atomic_write_text
    from himem.eval.cue_swap import cue_swap

    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("ckpt")
    p.add_argument("--layouts", type=int, default=12)
    p.add_argument("--image-size", type=int, default=None)
    p.add_argument("--out", default="cue_swap.json")
    a = p.parse_args()
    torch.set_flush_denormal(True)
    r = cue_swap(a.ckpt, "observe_and_pick_up", layouts=a.layouts, image_size=a.image_size)
    for row in r["rows"]:
        print(f"seed {row['seed']}: {len(row['cues'])} candidates, successes per cue {[int(x) for x in row['success_per_cue']]}")
    print(f"layouts solved for more than one cue: {r['multi_cue_layouts']}/{r['layouts']}; "
          f"mean success over all cues {r['mean_success']:.2f}")
    atomic_write_text(a.out, json.dumps(r, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
