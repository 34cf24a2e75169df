"""Where a Stage III training step goes, on a finished quickstart run's Stage I and II.

    python benchmarks/bench_stage3_step.py --quickstart runs/quickstart [--variant himem] [--steps 40] [--warm 10]
        [--out benchmarks/results/stage3_step.json] [KEY=VALUE ...]

It trains the quickstart config's Stage III (``stage3.train``, one thread) into a scratch run root beside the
quickstart's Stage I and II (linked: only its conv stem cache, RUN/cache, may gain files), for ``--warm`` teacher-forced steps and ``--steps`` after them,
and prints per step: the seconds of a teacher-forced step and of a step after the warmup, and the forward time of each
top-level module (planner, executor, encoder, memory read, ...). Overrides (``memory.fixed_point_iters=2``) apply on top of
the quickstart preset, as ``himem quickstart KEY=VALUE`` would. Timings only mean something with nothing else
running; the JSON carries the config, the machine and the overrides.
"""

from __future__ import annotations

import argparse
import collections
import itertools
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import torch

from himem.config import apply_overrides, get_preset, to_dict
from himem.data.store import atomic_write_text
from himem.stages import stage3
from himem.train import loop

LINKED = ("latents", "skills", "stage2", "cache")  # what Stage III reads from the quickstart's run
MODULES = ("encoder", "planner", "executor", "action_decoder", "subgoal")
MEMORY_MODULES = ("read_gate", "write_gate", "token_net")


def _timed(acc: dict, calls: collections.Counter, name: str, fn):
    def wrapper(*a, **k):
        t = time.perf_counter()
        out = fn(*a, **k)
        acc[name] += time.perf_counter() - t
        calls[name] += 1
        return out
    return wrapper


def measure(quickstart: Path, variant: str, steps: int, warm: int, overrides: list[str], preset: str = "quickstart") -> dict:
    data, run = quickstart / "data", quickstart / "run"
    for d in ("latents", "skills", "stage2"):
        if not (run / d).exists():
            sys.exit(f"bench_stage3_step: {run / d} is missing: run `himem quickstart --out {quickstart}` first "
                     "(this benchmark starts from its Stage I and II)")
    torch.set_num_threads(1)
    cfg = apply_overrides(get_preset(preset), [
        f"data.store={data}", f"memory.teacher_warmup_steps={warm}", "train3.threads=1",
        f"memory.enabled={'false' if variant == 'no_memory' else 'true'}", *overrides])
    if cfg.train3.steps < warm + 2 + steps:  # (a tiny preset's budget) the run must last the steps it times
        cfg = apply_overrides(cfg, [f"train3.steps={warm + 2 + steps}"])
    scratch = Path(tempfile.mkdtemp(prefix="bench_stage3_step_"))
    for d in LINKED:
        if (run / d).exists():
            os.symlink((run / d).resolve(), scratch / d)
    stamps: list[float] = []
    acc: dict[str, float] = collections.defaultdict(float)
    calls: collections.Counter = collections.Counter()
    run_steps = loop.Trainer._run

    def _run(self, it, writer, bar, use_amp, end, t0, start_step):
        m = self.module
        on_step = m.on_step

        def stamp(s):
            stamps.append(time.perf_counter())
            on_step(s)
        m.on_step = stamp
        run_steps(self, it, writer, bar, use_amp, warm + 2, t0, start_step)  # the warmup, then 2 steps not timed by module
        for name in MODULES:
            if getattr(m, name, None) is not None:
                getattr(m, name).forward = _timed(acc, calls, name, getattr(m, name).forward)
        if m.memory is not None:
            for name in MEMORY_MODULES:
                getattr(m.memory, name).forward = _timed(acc, calls, f"memory.{name}", getattr(m.memory, name).forward)
            m.memory.read_parallel = _timed(acc, calls, "memory.read_parallel", m.memory.read_parallel)
        m.forward = _timed(acc, calls, "model forward (all)", m.forward)
        out = run_steps(self, it, writer, bar, use_amp, end, t0, start_step)
        stamps.append(time.perf_counter())
        return out

    loop.Trainer._run = _run
    t0 = time.perf_counter()
    try:
        stage3.train(cfg, scratch, progress=False, stop_at=warm + 2 + steps)
    finally:
        loop.Trainer._run = run_steps
        shutil.rmtree(scratch, ignore_errors=True)
    dt = [b - a for a, b in itertools.pairwise(stamps)]  # dt[k]: optimizer step k
    teacher = dt[1:warm]  # the first step also builds the lookup tables
    after = dt[warm + 2:]
    n = max(1, len(after))
    return {
        "variant": variant, "overrides": overrides, "warm_steps": warm, "timed_steps": len(after),
        "setup_s": stamps[0] - t0 if stamps else None,
        "teacher_step_s": sum(teacher) / max(1, len(teacher)),
        "step_after_warmup_s": sum(after) / n,
        "forward_ms_per_step": {k: 1000 * v / n for k, v in sorted(acc.items(), key=lambda kv: -kv[1])},
        "calls_per_step": {k: v / n for k, v in calls.items()},
        "config": to_dict(cfg),
        "machine": {"cpu": _cpu_name(), "cores": os.cpu_count(), "torch": torch.__version__, "platform": platform.platform()},
    }


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quickstart", type=Path, default=Path("runs/quickstart"), help="a finished `himem quickstart --out` directory")
    ap.add_argument("--preset", default="quickstart", help="the config the quickstart trained (tests: tiny)")
    ap.add_argument("--variant", choices=("himem", "no_memory"), default="himem")
    ap.add_argument("--steps", type=int, default=40, help="steps timed after the teacher-forced warmup")
    ap.add_argument("--warm", type=int, default=10, help="teacher-forced steps first (memory.teacher_warmup_steps)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/stage3_step.json"))
    ap.add_argument("overrides", nargs="*", metavar="KEY=VALUE")
    a = ap.parse_args(argv)
    if a.steps < 1 or a.warm < 2:
        ap.error("--steps must be >= 1 and --warm >= 2")
    r = measure(a.quickstart, a.variant, a.steps, a.warm, a.overrides, a.preset)
    print(f"{a.variant} {' '.join(a.overrides)}: teacher-forced {r['teacher_step_s']:.3f} s a step, "
          f"after the warmup {r['step_after_warmup_s']:.3f} s ({r['timed_steps']} steps, one thread)")
    print("| module | forward ms a step | calls a step |\n|---|---:|---:|")
    for k, v in r["forward_ms_per_step"].items():
        print(f"| {k} | {v:.1f} | {r['calls_per_step'].get(k, 0):.1f} |")
    a.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(a.out, json.dumps(r, indent=2))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
