"""Does put_back_block's policy leave home when the delay ends? Two probes of a trained policy, printed and as JSON.

    python benchmarks/probes/departure_probe.py POLICY_DIR [--episodes 20] [--closed-loop-episodes 30] [--out probe.json]

After the block is on the mat the robot goes home, the lamp is red for the delay, and then turns green: the next
step must leave for the button. A policy that stays there times out with the button unpressed.

1. Along expert demonstrations (seeds 2,000,000 on; the policy reads every observation and writes its memory as at
   inference, the expert acts): the policy's motion |a_xyz| at the first step after that delay, on the frame as
   rendered (lamp green) and with the lamp's pixels painted red (the delay's colour), on a copy of the same memory.
2. In closed loop (evaluation seeds 1,000,000 on): in every episode whose delay ended with the arm home and the
   button unpressed, at the step the lamp turns green and 4 and 20 steps later while the policy has not left: the
   arm's distance to its start pose, and |a_xyz| with the policy's memory, with an empty bank, with the lamp
   painted red, and with the arm (and the frame) moved exactly onto the start pose.

The world is edited and re-rendered through the env's private ``_sync`` / ``_obs`` (a probe, not an API). Results:
docs/stage3.md "Twenty-eighth session".
"""

from __future__ import annotations

import argparse
import copy
import json

import numpy as np
import torch
from release_probe import _query, _rerender  # a sibling script (benchmarks/probes/ is sys.path[0])

from himem.data.store import atomic_write_text
from himem.envs import make_env
from himem.envs.experts import make_expert
from himem.eval.rollout import EVAL_SEED_START
from himem.policies.himem_policy import HiMemPolicy

TASK = "put_back_block"
MOVES = 0.01  # |a_xyz| above this (m a step) counts as leaving; the expert leaves at 0.05


def _lamp_red(obs: dict) -> dict:
    """The observation with the front view's green lamp pixels painted red (R and G swapped where G dominates)."""
    out = copy.deepcopy(obs)
    f = out["images"]["front"]
    g = (f[..., 1] > 140) & (f[..., 0] < 60)
    f[g] = f[g][:, [1, 0, 2]]
    return out


def _motion(a: np.ndarray) -> float:
    return float(np.linalg.norm(a[:3]))


def expert_probe(pol: HiMemPolicy, env, episodes: int) -> dict:
    rows = []
    for seed in range(2_000_000, 2_000_000 + episodes):
        obs, _ = env.reset(seed=seed)
        expert, w = make_expert(env), env.unwrapped.world
        expert.reset(seed)
        pol.reset(seed)
        held = on_mat = False
        for _ in range(env.unwrapped.max_steps):
            a = expert.select_action(obs)
            state = copy.deepcopy(pol.state)
            if on_mat and held and w.hold_left == 0:  # the first step after the delay that follows the return home
                rows.append({"seed": seed, "green": _motion(_query(pol, state, obs)),
                             "red": _motion(_query(pol, state, _lamp_red(obs))), "expert": _motion(a)})
                break
            pol._model_step(obs)  # builds the memory on the expert's observations
            held, on_mat = w.hold_left > 0, on_mat or w.s.stage == 1
            obs, _, term, trunc, _ = env.step(a)
            if term or trunc:
                break
    return {"episodes": len(rows), "leaves_green": sum(r["green"] > MOVES for r in rows),
            "leaves_red": sum(r["red"] > MOVES for r in rows),
            "mean_motion": {k: float(np.mean([r[k] for r in rows])) for k in ("green", "red", "expert")} if rows else {},
            "rows": rows}


def closed_loop_probe(pol: HiMemPolicy, env, episodes: int) -> dict:
    u = env.unwrapped
    rows, outcomes = [], []
    for seed in range(EVAL_SEED_START, EVAL_SEED_START + episodes):
        obs, _ = env.reset(seed=seed)
        w = u.world
        pol.reset(seed)
        held = on_mat = False
        green = None
        for t in range(u.max_steps):
            if green is None and on_mat and held and w.hold_left == 0 and w.s.stage == 1:
                green = t
            if green is not None and t in (green, green + 4, green + 20) and w.s.stage == 1:
                st = copy.deepcopy(pol.state)
                arm = w.arms[0]
                row = {"seed": seed, "t": t, "after_green": t - green,
                       "from_home_mm": float(np.linalg.norm(arm.pos - w.homes[0]) * 1000),
                       "policy": _motion(_query(pol, st, obs)),
                       "empty_bank": _motion(_query(pol, pol.model.init_state(1, device=pol.device), obs)),
                       "lamp_red": _motion(_query(pol, st, _lamp_red(obs)))}
                keep = arm.pos.copy()
                arm.pos[:] = w.homes[0]
                row["arm_at_home"] = _motion(_query(pol, st, _rerender(env)))
                arm.pos[:] = keep
                u._sync()
                rows.append(row)
            held, on_mat = w.hold_left > 0, on_mat or w.s.stage == 1
            obs, _, term, trunc, _ = env.step(pol.select_action(obs))
            if term or trunc:
                break
        outcomes.append({"seed": seed, "success": bool(w.success), "stalled": bool(trunc and w.s.stage == 1 and green is not None)})
    stalled = {o["seed"] for o in outcomes if o["stalled"]}
    first = [r for r in rows if r["after_green"] == 0]
    summary = {}
    for name, sel in (("stalled", [r for r in first if r["seed"] in stalled]), ("left", [r for r in first if r["seed"] not in stalled])):
        summary[name] = {"episodes": len(sel), **{k: float(np.mean([r[k] for r in sel])) if sel else None
                                                  for k in ("from_home_mm", "policy", "empty_bank", "lamp_red", "arm_at_home")}}
    return {"episodes": episodes, "successes": sum(o["success"] for o in outcomes), "stalled": len(stalled),
            "at_green": summary, "rows": rows, "outcomes": outcomes}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy")
    ap.add_argument("--episodes", type=int, default=20, help="expert demonstrations for probe 1")
    ap.add_argument("--closed-loop-episodes", type=int, default=30, help="closed-loop episodes for probe 2")
    ap.add_argument("--out", default=None, help="JSON file to write")
    a = ap.parse_args()
    torch.set_num_threads(1)
    pol = HiMemPolicy.from_pretrained(a.policy)
    env = make_env(TASK, image_size=pol.cfg.data.image_size, cameras=pol.cameras)
    ex = expert_probe(pol, env, a.episodes)
    print(f"1. along {ex['episodes']} expert demonstrations, the first step after the delay: leaves with the lamp green "
          f"{ex['leaves_green']}/{ex['episodes']}, painted red {ex['leaves_red']}/{ex['episodes']}; mean |a_xyz| "
          + ", ".join(f"{k} {v:.3f}" for k, v in ex["mean_motion"].items()))
    cl = closed_loop_probe(pol, env, a.closed_loop_episodes)
    print(f"2. closed loop, {cl['episodes']} episodes: {cl['successes']} successes, {cl['stalled']} stayed home after the delay "
          "until the time ran out; at the step the lamp turns green:")
    print("| episodes | n | mm from the start pose | policy | empty bank | lamp painted red | arm set on the start pose |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, s in cl["at_green"].items():
        if s["episodes"]:
            print(f"| {name} | {s['episodes']} | {s['from_home_mm']:.1f} | {s['policy']:.3f} | {s['empty_bank']:.3f} | "
                  f"{s['lamp_red']:.3f} | {s['arm_at_home']:.3f} |")
    if a.out:
        atomic_write_text(a.out, json.dumps({"policy": a.policy, "expert": ex, "closed_loop": cl}, indent=2))


if __name__ == "__main__":
    main()
