"""What decides put_back_block's release on the mat? Two probes of a trained policy, printed as tables (and JSON).

    python benchmarks/probes/release_probe.py POLICY_DIR [--episodes 30] [--expert-episodes 6] [--out probe.json]

1. Along expert demonstrations (seeds 2,000,000 on; the policy reads every observation and writes its memory as at
   inference, the expert acts), at the two steps whose arm state is the same (block held just above the mat, gripper
   closed): the first release (stage 0, expert: open) and the lift after the second grasp (stage 2, expert: up, closed).
   The policy's action there, and again with the button's colour flipped (unpressed <-> latched, 3-5 pixels of the front
   view) on a copy of the same memory state. If the flip flips the action, the decision reads the button, not memory.
2. In closed loop (evaluation seeds 1,000,000 on): the first step the policy, having lifted the block, holds it below
   3 cm in stage 0 (over the mat, about to release), where the arm is relative to the mat, and what the policy does there; then the
   same step with the arm (and block) moved onto the mat's centre. And a least-squares slope of where the arm came down
   on where the mat is (1 = it follows the mat, 0 = it goes to the same place every time).

The world is edited and re-rendered through the env's private ``_sync`` / ``_obs`` (a probe, not an API). Results of
run N: docs/stage3.md "Eleventh session".
"""

from __future__ import annotations

import argparse
import copy
import json

import numpy as np
import torch

from himem.config import to_dict
from himem.envs import make_env
from himem.envs.experts import PHASE_NAMES, make_expert
from himem.envs.memsuite import scene as S
from himem.eval.rollout import EVAL_SEED_START
from himem.policies.himem_policy import HiMemPolicy

TASK = "put_back_block"


def _query(pol: HiMemPolicy, state, obs) -> np.ndarray:
    """The policy's first action for ``obs`` from a copy of memory ``state`` (the policy's own state is left as it was)."""
    keep = pol.state
    pol.state = copy.deepcopy(state)
    try:
        return pol._model_step(obs)[0]
    finally:
        pol.state = keep


def _rerender(env) -> dict:
    u = env.unwrapped
    u._sync()
    return u._obs()


def expert_probe(pol: HiMemPolicy, env, episodes: int) -> list[dict]:
    rows = []
    for seed in range(2_000_000, 2_000_000 + episodes):
        obs, _ = env.reset(seed=seed)
        expert, w = make_expert(env), env.unwrapped.world
        pol.reset(seed)
        done = False
        while not done:
            a = expert.select_action(obs)
            phase = PHASE_NAMES[expert._phase] if expert._phase >= 0 else "-"
            state = copy.deepcopy(pol.state)
            pred = pol._model_step(obs)[0]  # builds the memory on the expert's observations
            arm = w.arms[0]
            tag = None
            if phase == "release" and w.s.stage == 0 and arm.holding:
                tag = "release (stage 0)"
            elif phase == "lift" and w.s.stage == 2 and arm.pos[2] < 0.05:
                tag = "lift (stage 2)"
            if tag:
                old = w.rgba["button"]
                w.rgba["button"] = S.COLORS["orange"] if w.s.stage == 2 else S.BUTTON_LATCHED
                flipped = _query(pol, state, _rerender(env))
                w.rgba["button"] = old
                _rerender(env)
                rows.append({"seed": seed, "step": int(w.t), "case": tag, "expert": a.round(3).tolist(),
                             "policy": pred.round(3).tolist(), "button_flipped": flipped.round(3).tolist()})
            obs, _, term, trunc, _ = env.step(a)
            done = term or trunc
    return rows


def closed_loop_probe(pol: HiMemPolicy, env, episodes: int) -> list[dict]:
    rows = []
    for seed in range(EVAL_SEED_START, EVAL_SEED_START + episodes):
        obs, _ = env.reset(seed=seed)
        pol.reset(seed)
        w = env.unwrapped.world
        mat = w.objs["mat"].pos.copy()
        row, carried, done, info = None, False, False, {}
        while not done:
            arm = w.arms[0]
            carried = carried or (arm.holding is not None and arm.pos[2] > 0.09)  # lifted off its spot: now the carry
            if row is None and carried and w.s.stage == 0 and arm.holding and arm.pos[2] < 0.03:
                state, pos, block = copy.deepcopy(pol.state), arm.pos.copy(), w.objs["block"].pos.copy()
                here = _query(pol, state, obs)
                arm.pos = np.r_[mat[:2], pos[2]]
                w.objs["block"].pos = block + (arm.pos - pos)
                centred = _query(pol, state, _rerender(env))
                arm.pos, w.objs["block"].pos = pos, block
                _rerender(env)
                row = {"seed": seed, "step": int(w.t), "mat_xy": mat[:2].round(4).tolist(), "arm_xy": pos[:2].round(4).tolist(),
                       "offset_cm": float(np.linalg.norm(pos[:2] - mat[:2]) * 100), "gripper_here": float(here[-1]),
                       "gripper_centred": float(centred[-1])}
            obs, _, term, trunc, info = env.step(pol.select_action(obs))
            done = term or trunc
        if row is None:
            row = {"seed": seed, "step": None}
        row["outcome"] = "success" if info.get("success") else (info.get("failure_reason") or "time-out")
        row["end_stage"] = int(w.s.stage)
        rows.append(row)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy")
    ap.add_argument("--episodes", type=int, default=30, help="closed-loop episodes")
    ap.add_argument("--expert-episodes", type=int, default=6, help="expert demonstrations for the button probe")
    ap.add_argument("--out", default=None, help="write both tables as JSON")
    a = ap.parse_args()
    torch.set_num_threads(1)
    pol = HiMemPolicy.from_pretrained(a.policy)
    env = make_env(TASK, image_size=pol.cfg.data.image_size, cameras=pol.cameras)

    ex = expert_probe(pol, env, a.expert_episodes)
    print(f"\n1. expert demonstrations ({a.expert_episodes}): gripper command (+1 closed, -1 open) and dz (m)")
    print(f"{'case':18s} {'n':>3s} {'expert grip':>12s} {'policy grip':>12s} {'policy dz':>10s} {'flipped grip':>13s} {'flipped dz':>11s}")
    for case in ("release (stage 0)", "lift (stage 2)"):
        r = [x for x in ex if x["case"] == case]
        if r:
            mean = {k: np.mean([x[k] for x in r], axis=0) for k in ("expert", "policy", "button_flipped")}  # (A,) each
            print(f"{case:18s} {len(r):3d} {mean['expert'][3]:12.2f} {mean['policy'][3]:12.2f} {mean['policy'][2]:10.3f} "
                  f"{mean['button_flipped'][3]:13.2f} {mean['button_flipped'][2]:11.3f}")

    cl = closed_loop_probe(pol, env, a.episodes)
    low = [r for r in cl if r.get("step") is not None]
    print(f"\n2. closed loop ({a.episodes} episodes): the first step holding the block below 3 cm in stage 0")
    print(f"{'group':28s} {'n':>3s} {'offset cm':>10s} {'grip there':>11s} {'grip centred':>13s}")
    for name, sel in (("released (reached stage 1)", lambda r: r["end_stage"] >= 1),
                      ("never released (stage 0)", lambda r: r["end_stage"] == 0)):
        g = [r for r in low if sel(r)]
        if g:
            print(f"{name:28s} {len(g):3d} {np.mean([r['offset_cm'] for r in g]):10.2f} "
                  f"{np.mean([r['gripper_here'] for r in g]):11.2f} {np.mean([r['gripper_centred'] for r in g]):13.2f}")
    slope = None
    if len(low) >= 3:
        mat, arm = np.array([r["mat_xy"] for r in low]), np.array([r["arm_xy"] for r in low])
        slope = [float(np.polyfit(mat[:, k], arm[:, k], 1)[0]) for k in range(2)]
        print(f"arm-on-mat slope (x, y): {slope[0]:.2f}, {slope[1]:.2f}   (1 = follows the mat, 0 = same place every time)")
    outcomes: dict[str, int] = {}
    for r in cl:
        outcomes[r["outcome"]] = outcomes.get(r["outcome"], 0) + 1
    print("outcomes:", outcomes)
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"policy": a.policy, "policy_config": to_dict(pol.cfg), "expert": ex, "closed_loop": cl,
                       "slope": slope, "outcomes": outcomes}, f, indent=2)


if __name__ == "__main__":
    main()
