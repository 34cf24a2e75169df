"""Where does put_back_block's policy put the block back? Closed-loop episodes of a trained policy; for each, the
block's final offset (cm) from the spot it came from, its distance to the three spots and to the mat, and the outcome.
Then, over the episodes that put the block down after the press, a least-squares slope of where the block landed (x)
on where its spot is (x): 1 = the arm goes to the spot, below 1 = it is pulled toward the row's middle (the three spots
blended, as a regression to the mean of an uncertain target does).

    python benchmarks/probes/putback_probe.py POLICY_DIR SEED[,SEED...] [--out probe.json]

Seeds are evaluation seeds (1,000,000 on). A block 2-4 cm from the spot it came from is a placement off by a little
(the world counts a spot within 2 cm); one between two spots, or near another, is the memory's. Results:
docs/stage3.md "Twenty-eighth session" and "Twenty-ninth session".
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from himem.data.store import atomic_write_text
from himem.envs import make_env
from himem.policies.himem_policy import HiMemPolicy


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("policy", help="a Stage III checkpoint directory")
    ap.add_argument("seeds", help="comma-separated evaluation seeds")
    ap.add_argument("--out", default=None, help="JSON file to write")
    a = ap.parse_args()
    torch.set_num_threads(1)
    pol = HiMemPolicy.from_pretrained(a.policy)
    env = make_env("put_back_block", image_size=pol.cfg.data.image_size, cameras=pol.cameras)
    rows = []
    for seed in [int(s) for s in a.seeds.split(",")]:
        obs, _ = env.reset(seed=seed)
        w = env.unwrapped.world
        pol.reset(seed)
        info: dict = {}
        for _ in range(env.unwrapped.max_steps):
            obs, _, term, trunc, info = env.step(pol.select_action(obs))
            if term or trunc:
                break
        b = np.asarray(w.objs["block"].pos[:2])
        own = np.asarray(w.objs[f"spot{w.s.orig}"].pos[:2])
        spots = [float(np.linalg.norm(b - np.asarray(w.objs[f"spot{i}"].pos[:2])) * 100) for i in range(3)]
        mat = float(np.linalg.norm(b - np.asarray(w.objs["mat"].pos[:2])) * 100)
        dx, dy = ((b - own) * 100).tolist()
        outcome = "success" if w.success else info.get("failure_reason") or "time-out"
        rows.append({"seed": seed, "orig": int(w.s.orig), "stage": int(w.s.stage), "spot_x": float(own[0]), "block_x": float(b[0]),
                     "dx_cm": dx, "dy_cm": dy, "to_spots_cm": spots, "to_mat_cm": mat, "outcome": outcome})
        print(f"{seed}: came from spot {w.s.orig}; block - spot dx {dx:+.1f} dy {dy:+.1f} cm; to spots 0/1/2 "
              f"{spots[0]:.1f} / {spots[1]:.1f} / {spots[2]:.1f} cm, to the mat {mat:.1f} cm; {outcome}", flush=True)
    put = [r for r in rows if r["stage"] == 2 and min(r["to_spots_cm"]) < 8 and r["to_mat_cm"] > 3]  # put down after the press
    summary: dict = {"episodes": len(rows), "put_back": len(put)}
    if len(put) >= 3 and len({r["orig"] for r in put}) > 1:
        sx, bx = np.array([r["spot_x"] for r in put]), np.array([r["block_x"] for r in put])
        slope, icpt = np.polyfit(sx, bx, 1)
        summary.update(slope_x=float(slope), intercept_x_cm=float(icpt * 100),
                       mean_dx_cm_by_spot={str(k): float(np.mean([r["dx_cm"] for r in put if r["orig"] == k]))
                                           for k in sorted({r["orig"] for r in put})},
                       mean_dy_cm=float(np.mean([r["dy_cm"] for r in put])))
        print(f"put back after the press: {len(put)}; landing x on spot x: slope {slope:.2f}, intercept {icpt * 100:+.1f} cm; "
              f"mean dx by spot {summary['mean_dx_cm_by_spot']}; mean dy {summary['mean_dy_cm']:+.1f} cm")
    if a.out:
        atomic_write_text(a.out, json.dumps({"policy": a.policy, "episodes": rows, "summary": summary}, indent=2))


if __name__ == "__main__":
    main()
