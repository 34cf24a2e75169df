"""``himem quickstart --out DIR``: the main job on the built-in suite, resumable after a kill."""

from __future__ import annotations

import argparse
from pathlib import Path

from himem.errors import ConfigError

CONFIG_OVERRIDES = True


def add_arguments(p: argparse.ArgumentParser) -> None:
    # lazy: `himem quickstart --help` builds its parser without torch, numpy or the suite (cli/main.py)
    from himem.quickstart.run import ALL_VARIANTS, DEFAULT_TASK_SCALE, DEFAULT_TASKS, DEFAULT_VARIANTS

    scales = ", ".join(f"{t} {x:g}x" for t, x in DEFAULT_TASK_SCALE.items()) or "none"

    p.add_argument("--out", default="runs/quickstart", help="output directory (re-run the same command to resume)")
    p.add_argument("--preset", default="quickstart",
                   help="config preset (default: quickstart, the cpu preset at the quickstart's budget; the same config as "
                        "`himem train --preset quickstart` stage by stage)")
    p.add_argument("--tasks", default=",".join(DEFAULT_TASKS), help="comma list of suite tasks")
    p.add_argument("--variants", default=",".join(DEFAULT_VARIANTS), help=f"comma list from {', '.join(ALL_VARIANTS)}")
    p.add_argument("--episodes", default=None, metavar="N[,TASK=N...]",
                   help="demonstrations per task, with optional per-task exceptions, e.g. 200,pick_place=800 "
                        "(default 200; tasks without an exception collect N times their scale in "
                        f"himem.quickstart.run.DEFAULT_TASK_SCALE: {scales})")
    p.add_argument("--eval-episodes", type=int, default=None, help="evaluation episodes per task and variant (default: QuickstartOptions; --full 100)")
    p.add_argument("--videos", type=int, default=2, help="mp4 rollouts per task and variant")
    p.add_argument("--cue-swap-layouts", type=int, default=8,
                   help="layouts of the cue-swap test per memory task and variant (does the policy use the cue?); 0 = off")
    p.add_argument("--workers", type=int, default=2, help="worker processes for collection, optical flow and evaluation")
    p.add_argument("--parallel-variants", type=int, default=2,
                   help="Stage III variants trained at once, each in its own process (1 = one after the other)")
    p.add_argument("--seeds", type=int, default=1,
                   help="training seeds (config seed 0..N-1) on the same demonstrations and evaluation seeds; seed k > 0 "
                        "runs under OUT/seeds/<k>, and the report gives each figure's mean and range (default 1: one seed)")
    p.add_argument("--full", action="store_true",
                   help="every single-arm task and every ablation, 100 evaluation episodes, training steps scaled by the "
                        "number of tasks over the default's (--budget-scale); hours on a CPU")
    p.add_argument("--additions", action="store_true",
                   help="also train the full model with each of our additions to the paper removed, one at a time "
                        "(minus_subgoal, minus_chunk_discount, minus_palette, minus_pos_weight, minus_pooled_ratio): "
                        "the report's additions table")
    p.add_argument("--budget-scale", type=float, default=None,
                   help="multiply the preset's training steps of every stage (himem.config.BUDGET_STEPS; default 1; "
                        f"--full: tasks / {len(DEFAULT_TASKS)}); explicit KEY=VALUE step overrides still win")
    p.add_argument("overrides", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides for all stages")


def parse_episodes(text: str) -> tuple[int | None, dict[str, int]]:
    """``--episodes``: "200", "200,pick_place=800" or "pick_place=800" -> (default or None, {task: count})."""
    default, per = None, {}
    for part in (x.strip() for x in str(text).split(",") if x.strip()):
        key, _, val = part.rpartition("=")
        try:
            n = int(val)
        except ValueError:
            raise ConfigError(f"--episodes: {part!r} is not N or TASK=N (e.g. --episodes 200,pick_place=800)") from None
        if key:
            per[key] = n
        elif default is None:
            default = n
        else:
            raise ConfigError(f"--episodes {text}: two default counts ({default}, {n}); give one N and TASK=N for the rest")
    return default, per


def full_tasks() -> tuple[str, ...]:
    """``--full``'s tasks: every single-arm task of the suite (the quickstart's cameras are front + wrist)."""
    # lazy: `himem quickstart --help` builds its parser without torch, numpy or the suite (cli/main.py)
    from himem.envs import TASKS

    return tuple(t for t, spec in TASKS.items() if spec["arms"] == 1)


def main(args: argparse.Namespace) -> int:
    # lazy: `himem quickstart --help` builds its parser without torch, numpy or the suite (cli/main.py)
    from himem.quickstart.run import ADDITION_VARIANTS, DEFAULT_TASKS, VARIANTS, QuickstartOptions, run_quickstart

    if args.full:
        tasks = full_tasks()
        variants = tuple(VARIANTS)
    else:
        tasks = tuple(t for t in args.tasks.split(",") if t)
        variants = tuple(v for v in args.variants.split(",") if v)
    if args.additions:
        variants = (*variants, *(v for v in ADDITION_VARIANTS if v not in variants))
    counts = {}
    default, per_task = parse_episodes(args.episodes) if args.episodes else (None, {})
    if default is not None or args.full:
        counts["episodes"] = 200 if default is None else default
    if per_task:
        counts["task_episodes"] = per_task
    if args.eval_episodes or args.full:
        counts["eval_episodes"] = args.eval_episodes or 100
    scale = args.budget_scale if args.budget_scale is not None else (len(tasks) / len(DEFAULT_TASKS) if args.full else 1.0)
    opts = QuickstartOptions(
        out=Path(args.out), preset=args.preset, tasks=tasks, variants=variants, videos=args.videos, workers=args.workers,
        parallel_variants=args.parallel_variants, budget_scale=scale,
        cue_swap_layouts=args.cue_swap_layouts, seeds=args.seeds,
        overrides=list(args.overrides) + list(getattr(args, "extra_overrides", [])), **counts,
    )
    # lazy: `himem quickstart --help` builds its parser without torch, numpy or the suite (cli/main.py)
    from himem.envs import get_task

    for t in opts.tasks:
        get_task(t)  # did-you-mean on a typo before anything runs
    report = run_quickstart(opts)
    print(f"done: {report}")
    return 0
