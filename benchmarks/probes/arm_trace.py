"""Where does a policy stop? Roll a trained policy out and, for every failed episode, print the arm, gripper and
action over its last steps and where the scene's objects ended up.

    python benchmarks/probes/arm_trace.py POLICY_DIR TASK [--episodes 8] [--last 24] [--every 2]

Seeds are the evaluation seeds (1,000,000 on). Used in the eighth session (docs/stage3.md) to see that put_back_block's
time-outs hold the block 2-4 cm from its spot with the gripper closed, and pick_place's hover with it open.
"""

from __future__ import annotations

import argparse

import numpy as np

from himem.envs import make_env
from himem.eval.rollout import EVAL_SEED_START
from himem.policies.himem_policy import HiMemPolicy


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy")
    ap.add_argument("task")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--last", type=int, default=24, help="steps shown before the end of a failed episode")
    ap.add_argument("--every", type=int, default=2, help="show every n-th of those steps")
    a = ap.parse_args()
    pol = HiMemPolicy.from_pretrained(a.policy)
    env = make_env(a.task, image_size=pol.cfg.data.image_size, cameras=pol.cameras)
    for seed in range(EVAL_SEED_START, EVAL_SEED_START + a.episodes):
        obs, info = env.reset(seed=seed)
        pol.reset(seed)
        w = env.unwrapped.world
        log, done, trunc = [], False, False
        while not done:
            act = pol.select_action(obs)
            obs, _, term, trunc, info = env.step(act)
            arm = w.arms[0]
            log.append((w.t, arm.pos.copy(), arm.opening, arm.holding, act.copy()))
            done = term or trunc
        why = "ok" if info["success"] else ("time-out" if trunc and not info["failure"] else info["failure_reason"])
        print(f"seed {seed}: {why}, {len(log)} steps")
        if info["success"]:
            continue
        for t, p, o, h, act in log[-a.last :: a.every]:
            print(f"   t{t:4d} arm {np.round(p, 3)} opening {o:.2f} holding {h} action {np.round(act, 3)}")
        print("   objects", {k: np.round(v.pos, 3).tolist() for k, v in w.objs.items() if not v.hidden})


if __name__ == "__main__":
    main()
