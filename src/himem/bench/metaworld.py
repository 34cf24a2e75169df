"""``himem bench metaworld --out DIR``: Meta-World MT10 end to end, resumable step by step.

    DIR/demos (npz per episode, written by the Meta-World venv) -> DIR/data (our store) -> DIR/run/{flow, stage1,
    latents, stage2, stage3, stage3_no_memory} -> DIR/eval/<policy>/episodes.jsonl -> DIR/results.json + DIR/report.md

The demonstrations and every evaluation episode run in the Meta-World environment (``make env-metaworld`` builds
``.venv-metaworld``: metaworld 3.1.1, its mujoco 3.3.0, and himem's torch-free client), as
``python -m himem.envclients.metaworld``. The stages are the quickstart's (``himem.quickstart.run.Pipeline``) with the
robot told what it is (``METAWORLD_OVERRIDES``). Each trained variant is served from this process in openpi's protocol
(``himem.serve.server.PolicyServer``) and evaluated by a client process under MT10's protocol; the scripted experts are
evaluated the same way, as the ceiling. Every finished step leaves a marker in ``DIR/.done``; a re-run after a kill
resumes (evaluation per episode).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from himem.bench import env_python, run_client
from himem.config import to_dict
from himem.config.base import closest
from himem.data.schema import Episode
from himem.data.store import EpisodeStore, atomic_write_text
from himem.envclients.metaworld import MT10
from himem.errors import ConfigError, DataError
from himem.eval.rollout import wilson_interval
from himem.policies.himem_policy import HiMemPolicy
from himem.quickstart.run import STAGE1_METRICS_UNIT, Pipeline, QuickstartOptions
from himem.serve.server import PolicyServer
from himem.workers import watch_parent

# What the stages must be told about Meta-World's Sawyer (docs/data.md "Training on it"): one camera, the gripper is
# action dimension 3, the hand position is proprio 0..2, and the suite's colour-grounding warmup is off.
METAWORLD_OVERRIDES = ["data.cameras={camera}", "subgoal.gripper_dims=3", "subgoal.position_dims=0,1,2",
                       "policy.ground_steps=0", "policy.ground_colour_weight=0", "policy.ground_freeze=false"]
VARIANTS = ("himem", "no_memory")


@dataclass
class MetaWorldOptions:
    out: Path
    tasks: tuple[str, ...] = MT10
    episodes: int = 40  # successful expert demonstrations per task
    eval_episodes: int = 50  # per task and policy (MT10's protocol: one per goal)
    camera: str = "corner2"
    size: int = 32  # rendered frame side = data.image_size
    noise: float = 0.3  # DART execution noise (action units, 1 = 1 cm) on half the steps
    settle: int = 20  # demonstration steps recorded past the first success (the expert holding at the goal)
    bench_seed: int = 0  # metaworld.MT10(seed) that draws the evaluation goals
    videos: int = 2
    env_python: str = ".venv-metaworld/bin/python"
    budget_scale: float = 1.0
    overrides: list[str] = field(default_factory=list)
    progress: bool = True

    def __post_init__(self):
        bad = [t for t in self.tasks if t not in MT10]
        if bad:
            raise ConfigError(f"--tasks: {bad[0]!r} is not an MT10 task{closest(bad[0], list(MT10))}; tasks: {', '.join(MT10)}")
        if self.episodes < 2 or self.eval_episodes < 1:
            raise ConfigError(f"--episodes must be >= 2 and --eval-episodes >= 1, got {self.episodes}, {self.eval_episodes}")


def _say(msg: str) -> None:
    print(f"[bench metaworld {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def _env_python(opts: MetaWorldOptions) -> str:
    return env_python(opts.env_python, "Meta-World", "run `make env-metaworld` (it creates .venv-metaworld with "
                      "metaworld 3.1.1 and mujoco 3.3.0)")


def _run_env(opts: MetaWorldOptions, args: list[str]) -> None:
    """``python -m himem.envclients.metaworld ARGS`` in the Meta-World venv (its output streams through)."""
    run_client(_env_python(opts), "himem.envclients.metaworld", args, "Meta-World", opts.progress)


def import_demos(demos: Path, store_dir: Path, camera: str) -> dict[str, int]:
    """Append every ``demos/<task>/<seed>.npz`` not yet in the store (keyed by task and seed: resumable)."""
    files = sorted(demos.glob("*/[0-9]*.npz"))
    if not files:
        raise DataError(f"{demos}: no demonstrations (*/<seed>.npz) to import")
    first = np.load(files[0])
    S = int(first["images"].shape[1])
    store = EpisodeStore.create(store_dir, cameras={camera: (S, S)}, proprio_dim=int(first["proprio"].shape[1]),
                                action_dim=int(first["action"].shape[1]), fps=float(first["fps"]), exist_ok=True,
                                info={"source": "metaworld", "demos": str(demos)})
    have = {(store.info(i).task, store.info(i).metadata.get("seed")) for i in store.episode_indices()}
    counts: dict[str, int] = {}
    for f in files:
        task, seed = f.parent.name, int(f.stem)
        counts[task] = counts.get(task, 0) + 1
        if (task, seed) in have:
            continue
        d = np.load(f)
        store.append(Episode(images={camera: d["images"]}, proprio=d["proprio"], action=d["action"],
                             instruction=str(d["instruction"]), task=task, fps=float(d["fps"]),
                             metadata={"seed": seed, "source": "metaworld.policies", "camera": camera,
                                       "success_step": int(d["success_step"]) if "success_step" in d else None}))
    return counts


def _summarise(log: Path, tasks: tuple[str, ...], episodes: int) -> dict[str, dict[str, Any]]:
    rows: dict[tuple[str, int], dict] = {}
    for line in log.read_text().splitlines():
        try:
            r = json.loads(line)
        except ValueError:
            continue
        rows[(r["task"], int(r["episode"]))] = r
    out = {}
    for t in tasks:
        rs = [rows[(t, i)] for i in range(episodes) if (t, i) in rows]
        if len(rs) < episodes:
            raise DataError(f"{log}: {t} has {len(rs)} of {episodes} episodes; re-run the command to finish them")
        k = sum(r["success"] for r in rs)
        lat = [r["roundtrip_ms"] for r in rs if r.get("roundtrip_ms") is not None]
        inf = [r["infer_ms"] for r in rs if r.get("infer_ms") is not None]
        out[t] = {"success": k / len(rs), "ci95": list(wilson_interval(k, len(rs))),
                  "mean_length": float(np.mean([r["steps"] for r in rs])),
                  "roundtrip_ms": float(np.mean(lat)) if lat else None, "infer_ms": float(np.mean(inf)) if inf else None,
                  "videos": [r["video"] for r in rs if r.get("video")]}
    return out


def run(opts: MetaWorldOptions) -> Path:
    _Pipeline = _pipeline_class()

    out = Path(opts.out)
    demos = out / "demos"
    overrides = [o.format(camera=opts.camera) for o in METAWORLD_OVERRIDES] + [f"data.image_size={opts.size}", *opts.overrides]
    qs = QuickstartOptions(out=out, tasks=tuple(opts.tasks), variants=VARIANTS, episodes=opts.episodes, task_scale={},
                           eval_episodes=opts.eval_episodes, videos=opts.videos, cue_swap_layouts=0,
                           budget_scale=opts.budget_scale, overrides=overrides, progress=opts.progress)
    p = _Pipeline(qs)
    p.check_same_experiment()
    _env_python(opts)
    p.step("collect_metaworld", lambda: _run_env(opts, ["collect", "--out", str(demos), "--tasks", ",".join(opts.tasks),
                                                        "--episodes", str(opts.episodes), "--camera", opts.camera,
                                                        "--size", str(opts.size), "--noise", str(opts.noise),
                                                        "--settle", str(opts.settle)]))
    p.step("import_demos", lambda: import_demos(demos, p.data, opts.camera))
    p.flow()
    p.stage1()
    p.stage2()
    ckpts = p.stage3()
    p.run_units(p.eval_units(ckpts))  # Stage I's held-out metrics, unless a free worker ran them beside Stage III

    # ---- evaluation: the experts in their env; each variant served from here, its client in the env ------------------
    tasks = ",".join(opts.tasks)
    common = ["--tasks", tasks, "--episodes", str(opts.eval_episodes), "--camera", opts.camera, "--size", str(opts.size),
              "--bench-seed", str(opts.bench_seed), "--videos", str(opts.videos)]
    p.step("eval_expert", lambda: _run_env(opts, ["eval", "--policy", "expert", "--out", str(out / "eval" / "expert"),
                                                  *common, "--videos", "0"]))
    _eval_variants(p, opts, ckpts, common)

    results: dict[str, Any] = {"tasks": {}, "wall_seconds": p.wall_seconds(), "step_seconds": {},
                               "config": to_dict(p.cfg), "invocations": p.invocations(), "metaworld": {
                                   "options": {k: (str(x) if isinstance(x, Path) else x) for k, x in vars(opts).items()},
                                   "collection": json.loads((demos / "summary.json").read_text())["tasks"],
                                   "protocol": "metaworld.MT10 train goals, episode i on goal i mod 50, <= 500 steps, "
                                               "ended at the first success"}}
    per = {name: _summarise(out / "eval" / name / "episodes.jsonl", opts.tasks, opts.eval_episodes)
           for name in ("expert", *ckpts)}
    for t in opts.tasks:
        results["tasks"][t] = {"episodes": opts.eval_episodes,
                               "demonstrations": results["metaworld"]["collection"][t]["episodes"],
                               **{key: {name: per[name][t][key] for name in per}
                                  for key in ("success", "ci95", "mean_length", "roundtrip_ms", "infer_ms", "videos")}}
    results["mean_success"] = {name: float(np.mean([per[name][t]["success"] for t in opts.tasks])) for name in per}
    results["step_seconds"] = p.step_seconds()
    atomic_write_text(out / "results.json", json.dumps(results, indent=2, default=str))
    report = write_report(out, results)
    _say(f"report: {report}")
    return report


def _pipeline_class():
    class MetaWorldPipeline(Pipeline):
        """The quickstart's stages; its evaluation units (the built-in suite's) are replaced by the served MT10 runs,
        but for Stage I's held-out metrics."""

        def eval_units(self, ckpts):
            return [STAGE1_METRICS_UNIT]

        def record_step(self, name: str, result) -> None:
            """Mark a step another process ran as done (its seconds are in ``timings``)."""
            atomic_write_text(self.done / name, json.dumps(result, default=str))
            self.record_wall()

    return MetaWorldPipeline


def _eval_variants(p, opts: MetaWorldOptions, ckpts: dict[str, str], common: list[str]) -> None:
    """Every variant not yet evaluated, side by side: one process each (its server, one inference thread) and its
    Meta-World client process, so the two cores each carry one variant's render-infer loop."""
    import multiprocessing as mp

    todo = {v: ck for v, ck in ckpts.items() if not (p.done / f"eval_{v}").exists()}
    if len(todo) <= 1:
        for v, ck in todo.items():
            p.step(f"eval_{v}", lambda v=v, ck=ck: _eval_served(opts, ck, p.out / "eval" / v, common))
        return
    _say(f"evaluate {', '.join(todo)} side by side ...")
    with mp.get_context("spawn").Pool(len(todo), initializer=watch_parent) as pool:
        jobs = {v: pool.apply_async(_eval_job, (opts, ck, str(p.out / "eval" / v), common)) for v, ck in todo.items()}
        for v, job in jobs.items():
            log, seconds = job.get()
            p.timings[f"eval_{v}"] = seconds
            p.record_step(f"eval_{v}", log)


def _eval_job(opts: MetaWorldOptions, ckpt: str, out: str, common: list[str]) -> tuple[str, float]:
    t0 = time.time()
    return _eval_served(opts, ckpt, Path(out), common), time.time() - t0


def _eval_served(opts: MetaWorldOptions, ckpt: str, out: Path, common: list[str]) -> str:
    """Serve ``ckpt`` from this process (openpi's protocol) and run the Meta-World client against it."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the client renders on the other core
    try:
        policy = HiMemPolicy.from_pretrained(ckpt)
        with PolicyServer(policy.new_session, metadata=policy.metadata(), port=0, max_workers=1) as srv:
            _run_env(opts, ["eval", "--policy", f"ws://127.0.0.1:{srv.port}", "--out", str(out), *common])
    finally:
        torch.set_num_threads(threads)
    return str(out / "episodes.jsonl")


def write_report(out: Path, results: dict) -> Path:
    names = list(results["mean_success"])
    label = {"expert": "scripted expert", "himem": "HiMem-WAM", "no_memory": "w/o memory"}

    def cell(r, n):
        lo, hi = r["ci95"][n]
        return f"{100 * r['success'][n]:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"

    n_eval = results["tasks"][next(iter(results["tasks"]))]["episodes"]
    lines = ["# Meta-World MT10", "", f"{n_eval} episodes per task and policy (MT10's goals, one per episode), 95% Wilson intervals.", "",
             "| task | demos | " + " | ".join(label.get(n, n) for n in names) + " |", "|---|---|" + "---|" * len(names)]
    for t, r in results["tasks"].items():
        lines.append(f"| {t} | {r['demonstrations']} | " + " | ".join(cell(r, n) for n in names) + " |")
    lines.append("| *mean* | | " + " | ".join(f"**{100 * results['mean_success'][n]:.1f}%**" for n in names) + " |")
    lines += ["", "| step | seconds |", "|---|---|"]
    lines += [f"| {k} | {v:.0f} |" for k, v in results["step_seconds"].items()]
    lines += ["", f"Total wall time: {results['wall_seconds'] / 60:.1f} min."]
    lat = {n: [r["roundtrip_ms"][n] for r in results["tasks"].values() if r["roundtrip_ms"].get(n)] for n in names}
    inf = {n: [r["infer_ms"][n] for r in results["tasks"].values() if r["infer_ms"].get(n)] for n in names}
    for n in names:
        if lat[n]:
            lines.append(f"- {label.get(n, n)}: round trip {np.mean(lat[n]):.1f} ms per served call (client-measured), "
                         f"server infer_ms {np.mean(inf[n]):.1f} ms")
    path = out / "report.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path
