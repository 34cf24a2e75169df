"""What a LIBERO step and reset cost under each LIBERO-Plus perturbation (docs/libero_plus.md).

    .venv-libero/bin/python benchmarks/bench_libero_plus_step.py [--suite libero_object] [--task 0] [--level 2]
        [--steps 30] [--size 128]

Runs in the LIBERO venv after ``python -m himem.envclients.libero_plus fetch``. One task, episode 0 of each
perturbation at ``--level`` and clean, both cameras rendered every step, the same seeded random actions in every row.
Per row: the reset's CPU seconds (``LiberoPlusEnv.reset``: restoring the scene, applying the draw, the init state),
and per step the CPU ms of the two frames (the noise's corruption included) and of the physics (medians). CPU time of
the whole process (llvmpipe's render threads included): the number that compares on a shared machine. Layout builds
its own env (LIBERO-Plus's BDDL file), whose build time is reported too. Writes ``benchmarks/results/libero_plus_step.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from himem.envclients import libero as L
from himem.envclients import libero_plus as LP

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="libero_object")
    ap.add_argument("--task", type=int, default=0)
    ap.add_argument("--level", type=int, default=2)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "libero_plus_step.json")
    args = ap.parse_args()
    files = LP.LiberoPlusFiles()
    L.import_libero()
    s = L.Suite(args.suite)
    inits = s.init_states(args.task)
    own = LP._own_styles(s, args.task)
    actions = np.random.default_rng(0).uniform(-0.5, 0.5, (args.steps, 7))
    rows, envs, builds = [], {}, {}
    for dim in (LP.CLEAN, *LP.DIMENSIONS):
        d = LP.make_draw(dim, 0 if dim == LP.CLEAN else args.level, s.name, args.task, s.names[args.task], 0, L.EVAL_SEED,
                         files, own)
        bddl = d.bddl or s.bddl(args.task)
        if bddl not in envs:
            t = time.process_time(), time.time()
            envs[bddl] = LP.LiberoPlusEnv(bddl, ("agentview", "wrist"), args.size)
            builds[bddl.name] = {"cpu_s": round(time.process_time() - t[0], 2), "wall_s": round(time.time() - t[1], 2)}
        env = envs[bddl]
        env.prepare(d)
        t = time.process_time()
        env.reset(d.init_state if d.init_state is not None else inits[0], L.EVAL_SEED * 1000)
        reset = time.process_time() - t
        for _ in range(L.SETTLE_STEPS):
            env.step(L.SETTLE_ACTION)
        frames, physics = [], []
        for a in actions:
            t = time.process_time()
            env.frames()
            frames.append(time.process_time() - t)
            t = time.process_time()
            env.step(a)
            physics.append(time.process_time() - t)
        rows.append({"perturb": d.perturb, "variant": d.variant, "route": LP.ROUTES.get(dim, "libero"),
                     "reset_cpu_s": round(reset, 3), "frames_cpu_ms": round(float(np.median(frames)) * 1e3, 1),
                     "physics_cpu_ms": round(float(np.median(physics)) * 1e3, 1),
                     "step_cpu_ms": round(float(np.median(np.add(frames, physics))) * 1e3, 1)})
        print(f"{d.perturb:>14} {d.variant[:48]:<48} reset {reset:6.3f} s  frames {rows[-1]['frames_cpu_ms']:6.1f} ms  "
              f"physics {rows[-1]['physics_cpu_ms']:5.1f} ms", flush=True)
    for env in envs.values():
        env.close()
    out = {"suite": args.suite, "task": args.task, "level": args.level, "steps": args.steps, "size": args.size,
           "cameras": ["agentview", "wrist"], "builds": builds, "rows": rows, "load_average": os.getloadavg()}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
