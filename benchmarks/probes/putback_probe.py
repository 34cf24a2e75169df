"""Where does put_back_block's policy put the block back? Closed-loop episodes of a trained policy; for each, the
block's final distance (cm) to the three spots and to the mat, beside the spot it came from and the outcome.

    python benchmarks/probes/putback_probe.py POLICY_DIR SEED[,SEED...]

Seeds are evaluation seeds (1,000,000 on). A block 2-4 cm from the spot it came from is a placement off by a little
(the world counts a spot within 2 cm); one between two spots, or near another, is the memory's. Results:
docs/stage3.md "Twenty-eighth session".
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from himem.envs import make_env
from himem.policies.himem_policy import HiMemPolicy


def main() -> None:
    torch.set_num_threads(1)
    pol = HiMemPolicy.from_pretrained(sys.argv[1])
    env = make_env("put_back_block", image_size=pol.cfg.data.image_size, cameras=pol.cameras)
    for seed in [int(s) for s in sys.argv[2].split(",")]:
        obs, _ = env.reset(seed=seed)
        w = env.unwrapped.world
        pol.reset(seed)
        info: dict = {}
        for _ in range(env.unwrapped.max_steps):
            obs, _, term, trunc, info = env.step(pol.select_action(obs))
            if term or trunc:
                break
        b = np.asarray(w.objs["block"].pos[:2])
        spots = [np.linalg.norm(b - np.asarray(w.objs[f"spot{i}"].pos[:2])) * 100 for i in range(3)]
        mat = np.linalg.norm(b - np.asarray(w.objs["mat"].pos[:2])) * 100
        print(f"{seed}: came from spot {w.s.orig}; block to spots 0/1/2 {spots[0]:.1f} / {spots[1]:.1f} / {spots[2]:.1f} cm, "
              f"to the mat {mat:.1f} cm; {'success' if w.success else info.get('failure_reason') or 'time-out'}")


if __name__ == "__main__":
    main()
