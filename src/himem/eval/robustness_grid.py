"""The zero-shot robustness grid: success per task x perturbation dimension x level (LIBERO-Plus's seven).

    from himem.eval import robustness
    res = robustness("expert", tasks=["press_button"], dims=["camera", "noise"], levels=[1, 3], episodes=10)
    print(res["text"])                     # one row per (task, dimension), one column per level
    res["grid"]["press_button"]["camera"]  # {"0": 1.0, "1": 1.0, "3": 1.0}  (level 0 = clean)

Every cell runs the same eval seeds (from 1_000_000), so a level differs from the clean run only by the
perturbation. All cells go through one pool of spawn workers; each worker keeps one env per config.
Contact sheets (``python -m himem.eval.robustness_grid --sheets docs/robustness``) show one front-camera
frame per level.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import himem
from himem.errors import ConfigError
from himem.eval.rollout import EVAL_SEED_START, EpisodeResult, format_table, summarize
from himem.eval.runner import Runner, _work_any, policy_config
from himem.policies.registry import needs_env
from himem.workers import watch_parent

DEFAULT_TASKS = ("observe_and_pick_up", "press_button", "put_back_block")


def _cells(tasks, dims, levels) -> list[tuple[str, str, int]]:
    out = []
    for t in tasks:
        out.append((t, "clean", 0))
        out += [(t, d, lv) for d in dims for lv in levels]
    return out


def robustness(policy_spec: str, tasks=DEFAULT_TASKS, dims=None, levels=(1, 2, 3), episodes: int = 10,
               workers: int = 2, seed_start: int | None = None, progress: bool = True, **env_kwargs) -> dict[str, Any]:
    """Run the grid; returns {"rows": [...], "grid": {task: {dim: {level: success}}}, "text": table, ...}."""
    # lazy: the suite needs the sim extra; himem.eval (which imports this module) loads without it
    from himem.envs import get_task
    from himem.envs.perturb import DIMENSIONS, perturbation

    dims = list(DIMENSIONS if dims is None else dims)
    levels = [int(lv) for lv in levels]
    for t in tasks:
        get_task(t)
    for d in dims:
        perturbation(d, levels[0] if levels else 1)  # did-you-mean on a bad dimension / level
    if int(episodes) < 1 or int(workers) < 1:
        raise ConfigError(f"robustness: expected episodes >= 1 and workers >= 1, got {episodes}, {workers}")
    start = EVAL_SEED_START if seed_start is None else int(seed_start)
    seeds = list(range(start, start + int(episodes)))
    base = {k: v for k, v in env_kwargs.items() if v is not None}

    if needs_env(policy_spec):
        base.setdefault("image_size", 64)
    cells = _cells(list(tasks), dims, levels)
    cfg = {c: {**base, "perturb": {**base.get("perturb", {}), **(perturbation(c[1], c[2]) if c[2] else {})}} for c in cells}
    jobs = [(c, s) for c in cells for s in seeds]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc="robustness", unit="ep")
    t0 = time.perf_counter()
    results: dict[tuple, dict[int, EpisodeResult]] = {c: {} for c in cells}
    if int(workers) == 1:
        for c in cells:
            r = Runner(policy_spec, c[0], cfg[c])
            for s in seeds:
                results[c][s] = r.run(s, False, None)
                if bar is not None:
                    bar.update(1)
            r.close()
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(int(workers), mp_context=mp.get_context("spawn"), initializer=watch_parent) as ex:
            futs = {ex.submit(_work_any, policy_spec, c[0], cfg[c], s): (c, s) for c, s in jobs}
            for f in as_completed(futs):
                c, s = futs[f]
                results[c][s] = f.result()[1]
                if bar is not None:
                    bar.update(1)
    if bar is not None:
        bar.close()
    rows, grid = [], {}
    for c in cells:
        summ = summarize([results[c][s] for s in seeds])
        rows.append({"task": c[0], "dimension": c[1], "level": c[2], "perturb": cfg[c]["perturb"], **summ})
        grid.setdefault(c[0], {}).setdefault(c[1], {})[str(c[2])] = summ["success_rate"]
    for per_dim in grid.values():  # every dimension's level-0 column is the clean run
        for d in dims:
            per_dim[d] = {"0": per_dim["clean"]["0"], **per_dim[d]}

    return {"policy": policy_spec, "policy_config": policy_config(None, policy_spec), "tasks": list(tasks),
            "dimensions": dims, "levels": levels, "seeds": seeds,
            "env_kwargs": base, "rows": rows, "grid": grid, "text": grid_table(grid, dims, levels),
            "himem_version": himem.__version__, "wall_seconds": time.perf_counter() - t0,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def grid_table(grid: dict, dims: list[str], levels: list[int]) -> str:
    """One row per (task, dimension); columns: clean (level 0) and each level's success rate."""
    cols = [("task", "task"), ("dimension", "dimension"), ("0", "clean")] + [(str(lv), f"level {lv}") for lv in levels]
    rows = [{"task": t, "dimension": d, **{k: float(v) for k, v in grid[t][d].items()}} for t in grid for d in dims]
    return format_table(rows, cols)


def relative_drops(grids: dict[str, dict], tasks, dims, levels) -> dict[str, dict]:
    """Each dimension's relative drop from clean, LIBERO-Plus's measure: 1 - perturbed / clean on the success averaged
    over ``tasks`` (the mean success first, then the ratio, so a task near 0% clean does not dominate).

    ``grids`` maps a label to a ``robustness(...)["grid"]``. Returns {label: {"clean": c, dim: {level: {"success": s,
    "drop": d}}}}; ``drop`` is None where the clean mean is 0. A task, dimension or level a grid lacks is a ConfigError
    naming it and the grid."""
    tasks, dims, levels = list(tasks), list(dims), [str(int(lv)) for lv in levels]
    out: dict[str, dict] = {}
    for label, grid in grids.items():
        for t in tasks:
            if t not in grid:
                raise ConfigError(f"relative_drops: grid {label!r} has no task {t!r}; it has {sorted(grid)}: pass --tasks "
                                  f"from those, or run the grid on {t}")
            for d in dims:
                missing = [lv for lv in ["0", *levels] if lv not in grid[t].get(d, {})]
                if missing:
                    raise ConfigError(f"relative_drops: grid {label!r} lacks {t} / {d} at level(s) {missing}: run "
                                      f"bench_robustness.py with --dims {d} --levels {','.join(levels)}")
        clean = sum(float(grid[t]["clean"]["0"]) for t in tasks) / len(tasks)
        res: dict[str, Any] = {"clean": clean}
        for d in dims:
            res[d] = {}
            for lv in levels:
                s = sum(float(grid[t][d][lv]) for t in tasks) / len(tasks)
                res[d][lv] = {"success": s, "drop": (clean - s) / clean if clean > 0 else None}
        out[label] = res
    return out


def drops_table(drops: dict[str, dict], dims, level: int) -> str:
    """One row per dimension; per label the success at ``level`` and its relative drop, e.g. ``72 (-20%)``."""
    lv = str(int(level))
    rows = []
    for d in ["clean", *dims]:
        row = {"dimension": d}
        for label, res in drops.items():
            if d == "clean":
                row[label] = f"{100 * res['clean']:.0f}"
            else:
                c = res[d][lv]
                change = "n/a" if c["drop"] is None else f"{round(-100 * c['drop']) + 0:+d}%"
                row[label] = f"{100 * c['success']:.0f} ({change})"
        rows.append(row)
    return format_table(rows, [("dimension", "dimension")] + [(k, k) for k in drops])


def image_change(tasks, dims, levels, seeds, image_size: int = 64) -> dict:
    """How much each level changes the first front-camera frame: mean |perturbed - clean| in 0..255 units
    over ``seeds`` (0 for the language and robot-initial-state dimensions' images is possible: the
    instruction or only the gripper changes). Returns {task: {dim: {level: value}}}."""
    import numpy as np

    # lazy: the suite needs the sim extra; himem.eval (which imports this module) loads without it
    from himem.envs import make_env
    from himem.envs.perturb import perturbation

    out: dict = {}
    for t in tasks:
        clean = make_env(t, image_size=image_size, cameras=["front"])
        ref = [clean.reset(seed=s)[0]["images"]["front"].astype(float) for s in seeds]
        clean.close()
        for d in dims:
            for lv in levels:
                env = make_env(t, image_size=image_size, cameras=["front"], perturb=perturbation(d, lv))
                diff = [np.abs(env.reset(seed=s)[0]["images"]["front"] - r).mean() for s, r in zip(seeds, ref)]
                env.close()
                out.setdefault(t, {}).setdefault(d, {})[str(lv)] = float(np.mean(diff))
    return out


# ---- contact sheets ------------------------------------------------------------------------------
def contact_sheet(dim: str, out_dir: Path, task: str = "observe_and_pick_up", size: int = 128, seed: int = EVAL_SEED_START,
                  step: int = 0) -> Path:
    """``out_dir/<dim>.png``: the front-camera frame at ``step`` for the clean env and each level of ``dim``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # lazy: the suite needs the sim extra; himem.eval (which imports this module) loads without it
    from himem.envs import make_env
    from himem.envs.experts import make_expert
    from himem.envs.perturb import PERTURBATIONS, perturbation

    levels = [0, *sorted(PERTURBATIONS[dim])]
    fig, axes = plt.subplots(1, len(levels), figsize=(2.6 * len(levels), 3.6), squeeze=False)
    for ax, lv in zip(axes[0], levels):
        env = make_env(task, image_size=size, cameras=["front"], perturb=perturbation(dim, lv))
        obs, _ = env.reset(seed=seed)
        ex = make_expert(env)
        for _ in range(step):
            obs, *_ = env.step(ex.select_action(obs))
        env.close()
        ax.imshow(obs["images"]["front"])
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title("clean" if lv == 0 else f"level {lv}", fontsize=9)
        p = perturbation(dim, lv)
        text = obs["instruction"] if dim == "language" else ", ".join(f"{k}={_short(v)}" for k, v in p.items()) or "-"
        ax.set_xlabel(_wrap(text, 34), fontsize=6)
    fig.suptitle(f"{dim}: {task}, seed {seed}, front camera, {size} px", fontsize=9)
    fig.tight_layout()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{dim}.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _short(v) -> str:
    if isinstance(v, (tuple, list)):
        return "(" + ",".join(f"{x:g}" if isinstance(x, float) else str(x) for x in v) + ")"
    return f"{v:g}" if isinstance(v, float) else str(v)


def _wrap(text: str, width: int) -> str:
    import textwrap

    return "\n".join(textwrap.wrap(text, width, break_long_words=False)[:5])


def main(argv=None) -> int:
    # lazy: the suite needs the sim extra; himem.eval (which imports this module) loads without it
    from himem.envs.perturb import DIMENSIONS

    p = argparse.ArgumentParser(description="robustness contact sheets (one front-camera frame per level)")
    p.add_argument("--sheets", default="docs/robustness", help="output folder")
    p.add_argument("--task", default="observe_and_pick_up")
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--dims", default=",".join(DIMENSIONS))
    a = p.parse_args(argv)
    for d in a.dims.split(","):
        print(contact_sheet(d, Path(a.sheets), a.task, a.size))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
