"""``himem bench metaworld|libero|peers``: a benchmark end to end, resumable.

    himem bench metaworld --out DIR                         # Meta-World MT10 from its own environment
    himem bench libero --out DIR                            # LIBERO-Object and -Spatial from scripted demonstrations
    himem bench peers --quickstart QDIR --out DIR           # LeRobot's ACT and Diffusion Policy beside a quickstart run
"""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

from himem.errors import ConfigError

CONFIG_OVERRIDES = True


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="benchmark", metavar="BENCHMARK", required=True)
    mw = sub.add_parser("metaworld", help="Meta-World MT10: demonstrations, every stage and the served evaluation, "
                                          "from its own environment (make env-metaworld)")
    mw.add_argument("--out", default="runs/metaworld", help="output directory (re-run the same command to resume)")
    mw.add_argument("--tasks", default="mt10", help="'mt10' or a comma list of MT10 task names")
    mw.add_argument("--episodes", type=int, default=40, help="expert demonstrations per task")
    mw.add_argument("--eval-episodes", type=int, default=50, help="evaluation episodes per task and policy (MT10: 50)")
    mw.add_argument("--settle", type=int, default=20, help="demonstration steps recorded past the first success")
    mw.add_argument("--camera", default="corner2", help="rendered Meta-World camera")
    mw.add_argument("--size", type=int, default=32, help="frame side (px) = data.image_size")
    mw.add_argument("--videos", type=int, default=2, help="mp4s per task and policy")
    mw.add_argument("--env-python", default=".venv-metaworld/bin/python", help="python of the benchmark's venv")
    mw.add_argument("--budget-scale", type=float, default=1.0, help="multiply every stage's training steps")
    mw.add_argument("overrides", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides for all stages")

    li = sub.add_parser("libero", help="LIBERO-Object, -Spatial and -Goal: scripted-expert demonstrations, every stage and "
                                       "the served evaluation under LIBERO's protocol, from its own environment "
                                       "(make env-libero)")
    li.add_argument("--out", default="runs/libero", help="output directory (re-run the same command to resume)")
    li.add_argument("--suites", default="libero_object,libero_spatial",
                    help="comma list of libero_object, libero_spatial, libero_goal (Goal's push task 5 has no expert "
                         "demonstrations: run Goal with --tasks 0,1,2,3,4,6,7,8,9)")
    li.add_argument("--tasks", default="all", help="'all' or a comma list of task indices 0-9, the same in every suite")
    li.add_argument("--episodes", type=int, default=20, help="scripted-expert demonstrations per task")
    li.add_argument("--eval-episodes", type=int, default=10, help="evaluation episodes per task and policy (protocol: 50)")
    li.add_argument("--size", type=int, default=32, help="frame side (px) of both cameras = data.image_size")
    li.add_argument("--noise", type=float, default=0.2, help="execution noise of the demonstrations (action units)")
    li.add_argument("--settle", type=int, default=10, help="demonstration steps recorded past the first success")
    li.add_argument("--videos", type=int, default=2, help="mp4s per task and trained policy")
    li.add_argument("--max-steps", type=int, default=None, help="end evaluation episodes sooner than the suite's limit (tests)")
    li.add_argument("--preset", default="quickstart", help="config preset of every stage")
    li.add_argument("--variants", default="himem,no_memory", help="comma list of himem, no_memory, no_stage2")
    li.add_argument("--env-python", default=".venv-libero/bin/python", help="python of the LIBERO venv")
    li.add_argument("--eval-workers", type=int, default=1, help="env processes per evaluation client (its --workers)")
    li.add_argument("--eval-parallel", type=int, default=2, help="evaluations (policy x suite) and collections at once")
    li.add_argument("--budget-scale", type=float, default=1.0, help="multiply every stage's training steps")
    li.add_argument("--plus-level", type=int, default=None,
                    help="also evaluate --plus-variants under LIBERO-Plus's seven dimensions at this level (1-3)")
    li.add_argument("--plus-episodes", type=int, default=5, help="LIBERO-Plus episodes per task and perturbation")
    li.add_argument("--plus-variants", default=None, help="comma list of the trained variants LIBERO-Plus evaluates "
                                                          "(default: all of --variants)")
    li.add_argument("--publish", action="store_true",
                    help="copy the results to benchmarks/results/libero.json, <suite>.json (and libero_plus.json)")
    li.add_argument("--no-progress", action="store_true", help="no progress output")
    li.add_argument("overrides", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides for all stages")

    pe = sub.add_parser("peers", help="LeRobot's ACT and Diffusion Policy trained by lerobot-train on a finished "
                                      "quickstart's demonstrations at himem's training time (and multiples), evaluated "
                                      "by our evaluator beside himem (make env-lerobot)")
    pe.add_argument("--quickstart", required=True, help="a finished `himem quickstart --out` directory (runs/quickstart)")
    pe.add_argument("--out", default="runs/peers", help="output directory (re-run the same command to resume)")
    pe.add_argument("--policies", default="act,diffusion", help="comma list of act, diffusion")
    pe.add_argument("--multipliers", default="1,4", help="training budgets as multiples of himem's training wall time")
    pe.add_argument("--sizes", default="lerobot", help="the peers' sizes: lerobot (LeRobot's defaults) or cpu (sized for "
                                                      "a 2-core CPU at himem's budget; docs/peers.md)")
    pe.add_argument("--tiny", action="store_true", help="envs/lerobot/smoke.sh's tiny configurations at batch 2 (tests)")
    pe.add_argument("--lerobot-env", default=".venv-lerobot", help="the LeRobot environment (make env-lerobot)")
    pe.add_argument("--parallel", type=int, default=2, help="trainings (and served evaluations) at once")
    pe.add_argument("--threads", type=int, default=None, help="torch threads per training (default: cores / --parallel)")
    pe.add_argument("--batch-size", type=int, default=None, help="lerobot-train --batch_size (default: LeRobot's 8)")
    pe.add_argument("--probe-steps", type=int, default=20, help="steps of the run that measures seconds a step")
    pe.add_argument("--probe-warmup", type=int, default=5, help="first probe steps left out of the measurement")
    pe.add_argument("--max-steps", type=int, default=None, help="cap the planned training steps (tests)")
    pe.add_argument("--train-seconds", type=float, default=None,
                    help="himem's training wall seconds (default: QDIR's Stage I + latents + Stage II + Stage III himem)")
    pe.add_argument("--checkpoint-minutes", type=float, default=30.0, help="a LeRobot checkpoint this often (resume)")
    pe.add_argument("--videos", type=int, default=None, help="mp4s per task and policy (default: the quickstart's)")
    pe.add_argument("--latency-episodes", type=int, default=1, help="expert episodes per task in the latency stream")
    pe.add_argument("--latency-threads", type=int, default=1, help="torch threads of the latency measurements")
    for pol in ("act", "diffusion"):
        pe.add_argument(f"--{pol}-flags", default="", metavar="'FLAGS'",
                        help=f"more lerobot-train flags for {pol}, one quoted argument with '=': "
                             f"--{pol}-flags='--policy.n_action_steps=20 ...' (they come last and win)")
    pe.add_argument("--publish", action="store_true", help="copy DIR/results.json to benchmarks/results/peers.json")
    pe.add_argument("--no-progress", action="store_true", help="no progress bars")


def main(args: argparse.Namespace) -> int:
    if args.benchmark == "peers":
        return _peers(args)
    if args.benchmark == "libero":
        return _libero(args)
    # lazy: `himem bench --help` builds its parser without numpy or torch (cli/main.py)
    from himem.bench.metaworld import MT10, MetaWorldOptions, run

    tasks = MT10 if args.tasks == "mt10" else _csv(args.tasks)
    opts = MetaWorldOptions(out=Path(args.out), tasks=tasks, episodes=args.episodes, eval_episodes=args.eval_episodes,
                            camera=args.camera, size=args.size, videos=args.videos, env_python=args.env_python,
                            settle=args.settle, budget_scale=args.budget_scale,
                            overrides=[*args.overrides, *getattr(args, "extra_overrides", [])])
    print(run(opts).read_text())
    return 0


def _csv(text: str) -> tuple[str, ...]:
    """A comma list's items, stripped, empty ones left out."""
    return tuple(x.strip() for x in text.split(",") if x.strip())


def _libero(args: argparse.Namespace) -> int:
    # lazy: `himem bench --help` builds its parser without numpy or torch (cli/main.py)
    from himem.bench.libero import TASKS_PER_SUITE, LiberoOptions, run

    if args.tasks.strip() == "all":
        tasks = tuple(range(TASKS_PER_SUITE))
    else:
        try:
            tasks = tuple(int(t) for t in args.tasks.split(",") if t.strip())
        except ValueError:
            raise ConfigError(f"--tasks {args.tasks!r}: expected 'all' or a comma list of task indices, e.g. 0,3") from None
    opts = LiberoOptions(out=Path(args.out), suites=_csv(args.suites),
                         tasks=tasks, episodes=args.episodes, eval_episodes=args.eval_episodes, size=args.size,
                         noise=args.noise, settle=args.settle, videos=args.videos, max_steps=args.max_steps,
                         preset=args.preset, variants=_csv(args.variants),
                         env_python=args.env_python, eval_workers=args.eval_workers, eval_parallel=args.eval_parallel,
                         budget_scale=args.budget_scale, overrides=[*args.overrides, *getattr(args, "extra_overrides", [])],
                         plus_level=args.plus_level, plus_episodes=args.plus_episodes,
                         plus_variants=None if args.plus_variants is None else _csv(args.plus_variants), publish=args.publish,
                         progress=not args.no_progress)
    print(run(opts).read_text())
    return 0


def _peers(args: argparse.Namespace) -> int:
    # lazy: `himem bench --help` builds its parser without numpy or torch (cli/main.py)
    from himem.bench.peers import PeersOptions, run

    extra = getattr(args, "extra_overrides", [])
    if extra:  # a LeRobot flag given as its own argument: the entry point takes --a.b=v for a himem config override
        raise ConfigError(f"{extra[0]!r}: himem bench peers takes no config overrides; pass LeRobot flags as one quoted "
                          f"argument with '=': --act-flags='--{extra[0]}' (or --diffusion-flags=...)")
    try:
        multipliers = tuple(float(x) for x in args.multipliers.split(",") if x.strip())
    except ValueError:
        raise ConfigError(f"--multipliers {args.multipliers!r}: expected a comma list of numbers, e.g. 1,4") from None
    flags = {pol: shlex.split(getattr(args, f"{pol}_flags")) for pol in ("act", "diffusion") if getattr(args, f"{pol}_flags")}
    opts = PeersOptions(quickstart=Path(args.quickstart), out=Path(args.out),
                        policies=_csv(args.policies), multipliers=multipliers,
                        sizes=args.sizes, tiny=args.tiny, lerobot_env=Path(args.lerobot_env), parallel=args.parallel, threads=args.threads,
                        batch_size=args.batch_size, probe_steps=args.probe_steps, probe_warmup=args.probe_warmup,
                        max_steps=args.max_steps, train_seconds=args.train_seconds,
                        checkpoint_minutes=args.checkpoint_minutes, videos=args.videos,
                        latency_episodes=args.latency_episodes, latency_threads=args.latency_threads, extra_flags=flags,
                        publish=args.publish, progress=not args.no_progress)
    print(run(opts).read_text())
    return 0
