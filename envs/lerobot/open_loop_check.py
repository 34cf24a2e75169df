"""Has a trained LeRobot policy learned the demonstrations? Open loop on training episodes, in the peer venv.

    .venv-lerobot/bin/python envs/lerobot/open_loop_check.py --policy-dir DIR --dataset ROOT [--episodes 0,300,700,1100] [--steps 40]

For each episode of the exported dataset (``himem export-lerobot``), the policy is reset and fed the episode's own
observations through the serving adapter (``serve_policy.LeRobotServedPolicy``, what ``himem eval`` reaches over
the wire); its actions are compared with the recorded ones, per action dimension, as the mean absolute error, beside
the error of always answering the dataset's mean action. A policy that has learned the demonstrations is well below
that baseline on its own training episodes; one at the baseline predicts the mean (undertrained, or observations that
do not reach it). Each episode's opening hold (the still steps before the suite's first red lamp ends) is checked
too: how many of the policy's actions there would fail the suite's hold rule. Prints a table and, with ``--json``,
writes it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main(argv=None) -> int:
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from serve_policy import LoadedPolicy

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy-dir", required=True)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--episodes", default="0,300,700,1100")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--hold-tolerance", type=float, default=0.01,
                    help="the suite's red-lamp rule: a motion above this (m, any axis) or a grip change fails")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    loaded = LoadedPolicy(a.policy_dir)
    session = loaded.session()
    ds = LeRobotDataset(repo_id="local/open_loop_check", root=a.dataset, video_backend="pyav")
    ep_of = np.asarray(ds.hf_dataset["episode_index"])
    mean = np.stack([np.asarray(x) for x in ds.hf_dataset["action"]]).mean(0)
    rows = []
    for ep in [int(x) for x in a.episodes.split(",")]:
        idx = np.nonzero(ep_of == ep)[0][: a.steps]
        if not len(idx):
            raise SystemExit(f"--episodes: the dataset has no episode {ep} (it has {ds.num_episodes})")
        session.reset(seed=0)
        pred, true = [], []
        for j in idx:
            f = ds[int(j)]
            obs = {"images": {c: (f["observation.images." + c].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
                              for c in loaded.cameras},
                   "proprio": f["observation.state"].numpy(), "instruction": f["task"]}
            pred.append(session.select_action(obs))
            true.append(f["action"].numpy())
        pred, true = np.array(pred), np.array(true)
        rows.append({"episode": ep, "task": f["task"], "steps": len(idx),
                     "mae": np.abs(pred - true).mean(0).round(5).tolist(),
                     "mean_action_mae": np.abs(mean - true).mean(0).round(5).tolist(),
                     **opening_hold(pred, true, a.hold_tolerance)})
    print("| episode | steps | policy MAE per action dim | mean-action MAE | opening hold: steps, broken by motion / grip |"
          "\n|---|---:|---|---|---|")
    for r in rows:
        print(f"| {r['episode']} | {r['steps']} | {r['mae']} | {r['mean_action_mae']} | {r['hold_steps']}, "
              f"{r['hold_broken_motion']} / {r['hold_broken_grip']} |")
    pol = np.mean([r["mae"] for r in rows], 0)
    base = np.mean([r["mean_action_mae"] for r in rows], 0)
    print(f"| all | | {pol.round(5).tolist()} | {base.round(5).tolist()} |")
    if a.json:
        a.json.write_text(json.dumps({"policy_dir": a.policy_dir, "dataset": a.dataset, "episodes": rows,
                                      "mae": pol.tolist(), "mean_action_mae": base.tolist()}, indent=2))
    return 0


def opening_hold(pred: np.ndarray, true: np.ndarray, tol: float) -> dict:
    """The episode's opening steps where the demonstration stands still (the suite's first red lamp: zero motion, the
    grip unchanged), and how many of the policy's actions there would fail the hold: a motion above ``tol`` on any
    axis, or a grip (the last dim's sign) other than the recorded one."""
    still = np.abs(true[:, :3]).max(1) <= 1e-6  # (T,)
    n = int(np.argmin(still)) if not still.all() else len(still)  # the still prefix
    motion = np.abs(pred[:n, :3]).max(1) > tol if n else np.zeros(0, bool)
    grip = (pred[:n, -1] > 0) != (true[:n, -1] > 0)
    return {"hold_steps": n, "hold_broken_motion": int(motion.sum()), "hold_broken_grip": int(grip.sum()),
            "hold_first_break": int(np.argmax(motion | grip)) if (motion | grip).any() else None}


if __name__ == "__main__":
    sys.exit(main())
