"""Cue-swap probe: does a policy use the cue of observe_and_pick_up at all?

    python benchmarks/probes/cue_swap_probe.py CKPT_DIR [--layouts 12] [--out cue_swap.json]

For each eval layout (seeds from 1_000_000) the episode is run once per cue value (target = cue % n candidates).
A policy that ignores the cue acts the same in all of them (the memory property: after the cue is hidden the
frames are identical), so it can succeed on at most one cue per layout; a policy that remembers the cue succeeds on
several. Prints the per-layout successes and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> int:
    import torch

    from himem.data.store import atomic_write_text
    from himem.envs import make_env
    from himem.eval.rollout import EVAL_SEED_START
    from himem.policies.registry import load_policy

    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("ckpt")
    p.add_argument("--layouts", type=int, default=12)
    p.add_argument("--image-size", type=int, default=32)
    p.add_argument("--out", default="cue_swap.json")
    a = p.parse_args()
    torch.set_flush_denormal(True)
    pol = load_policy(a.ckpt)
    env = make_env("observe_and_pick_up", image_size=a.image_size)
    rows = []
    for seed in range(EVAL_SEED_START, EVAL_SEED_START + a.layouts):
        env.reset(seed=seed)
        n = env.unwrapped.world.s.n
        res = []
        for cue in range(n):
            obs, info = env.reset(seed=seed, options={"cue": cue})
            pol.reset(seed)
            done = False
            while not done:
                obs, _, term, trunc, info = env.step(pol.select_action(obs))
                done = term or trunc
            res.append(bool(info["success"]))
        rows.append({"seed": seed, "candidates": n, "success_per_cue": res})
        print(f"seed {seed}: {n} candidates, successes per cue {[int(x) for x in res]}", flush=True)
    multi = sum(sum(r["success_per_cue"]) > 1 for r in rows)
    mean = sum(sum(r["success_per_cue"]) / r["candidates"] for r in rows) / len(rows)
    print(f"layouts solved for more than one cue: {multi}/{len(rows)}; mean success over all cues {mean:.2f}")
    atomic_write_text(a.out, json.dumps({"ckpt": a.ckpt, "rows": rows, "multi_cue_layouts": multi, "mean_success": mean}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
