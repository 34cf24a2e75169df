"""The quickstart pipeline, one resumable step at a time.

``DIR/data`` (one store, all tasks) -> ``DIR/run/flow`` -> ``DIR/run/stage1`` -> ``DIR/run/latents`` ->
``DIR/run/stage2`` + ``DIR/run/skills`` -> ``DIR/run/stage3*`` (one per variant) -> ``DIR/eval/*.json`` ->
``DIR/report.md`` + ``DIR/results.json``.

Every finished step leaves a marker in ``DIR/.done/``; re-running the same command after a kill skips
finished steps and resumes the interrupted one from its newest checkpoint.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from himem.config import HiMemConfig, apply_overrides, get_preset, to_dict
from himem.data.store import atomic_write_text
from himem.errors import ConfigError

DEFAULT_TASKS = ("observe_and_pick_up", "put_back_block", "press_button", "pick_place")

# Stage-III variants (see himem.quickstart.ablations); all share data, Stage I and step budgets.
VARIANTS = ("himem", "no_memory", "no_stage2", "dense_history")
DEFAULT_VARIANTS = ("himem", "no_memory")

# The quickstart's compute budget per preset (30 min on 2 CPU cores for the default run), applied before the user's
# overrides (which win). Measured with denormals flushed (see Pipeline.__init__), 2 cores, 200 noisy demonstrations
# per task: Stage I ~17 it/s (B=32), Stage II pretraining ~6 it/s (B=32), Stage III ~3.3 it/s teacher-forced and
# ~2.4 it/s after warmup (himem; no_memory ~3.7 it/s), B=8 whole episodes in length-grouped, trimmed batches.
# data.window=0 trains Stage III on whole episodes (the bank starts empty at every window start, so a window must
# hold both the cue and the step that needs it: put_back_block spans ~80 steps).
PRESET_OVERRIDES: dict[str, list[str]] = {
    "cpu": [
        "data.image_size=32", "data.window=0",
        "train1.steps=300", "train1.batch_size=32",
        "skills.steps=300", "train2.steps=600", "train2.batch_size=32",
        "train3.steps=1200", "train3.batch_size=8", "memory.teacher_warmup_steps=300",
    ],
}


@dataclass
class QuickstartOptions:
    out: Path  # output directory
    preset: str = "cpu"  # config preset for all stages
    tasks: tuple[str, ...] = DEFAULT_TASKS  # suite tasks (one shared multi-task store)
    variants: tuple[str, ...] = DEFAULT_VARIANTS  # stage-3 variants to train and evaluate
    episodes: int = 200  # demonstrations per task (collected with execution noise: himem collect --noise)
    eval_episodes: int = 30  # closed-loop evaluation episodes per task and variant
    videos: int = 2  # mp4 rollouts per task and variant
    cue_swap_layouts: int = 8  # layouts of the cue-swap test per memory task and variant (himem.eval.cue_swap); 0 = off
    workers: int = 2  # worker processes for collection and evaluation
    parallel_variants: int = 2  # Stage III variants trained at once, each in its own process with cores / n threads
    #                             (small convs gain little from a second thread: see the timing note in Pipeline.stage3)
    overrides: list[str] = field(default_factory=list)  # extra config overrides (key=value)
    progress: bool = True

    def __post_init__(self):
        unknown = [v for v in self.variants if v not in VARIANTS]
        if unknown:
            from himem.config.base import closest

            raise ConfigError(f"--variants: unknown variant {unknown[0]!r}{closest(unknown[0], list(VARIANTS))}; valid: {', '.join(VARIANTS)}")
        if "himem" not in self.variants or "no_memory" not in self.variants:
            raise ConfigError("--variants must include himem and no_memory (the report compares them)")
        if self.cue_swap_layouts < 0:
            raise ConfigError(f"--cue-swap-layouts must be >= 0 (0 = off), got {self.cue_swap_layouts}")
        if self.parallel_variants < 1:
            raise ConfigError(f"--parallel-variants must be >= 1, got {self.parallel_variants}")
        if self.episodes < 2 or self.eval_episodes < 1:
            raise ConfigError(f"--episodes must be >= 2 and --eval-episodes >= 1, got {self.episodes}, {self.eval_episodes}")


def _say(msg: str) -> None:
    print(f"[quickstart {time.strftime('%H:%M:%S')}] {msg}", flush=True)


class Pipeline:
    def __init__(self, opts: QuickstartOptions):
        import torch

        # Small CPU models drift into denormal floats as their losses fall; x86 then runs 10-30x slower
        # (measured: Stage I at 32 px went from 5 it/s to 0.3 it/s after ~130 steps). Flush them to zero.
        torch.set_flush_denormal(True)
        self.o = opts
        self.out = Path(opts.out)
        self.data = self.out / "data"
        self.run = self.out / "run"
        self.done = self.out / ".done"
        self.done.mkdir(parents=True, exist_ok=True)
        self.timings: dict[str, float] = {}
        cfg = get_preset(opts.preset)
        budget = PRESET_OVERRIDES.get(opts.preset, [])
        self.cfg: HiMemConfig = apply_overrides(cfg, [f"data.store={self.data}", *budget, *opts.overrides])
        self.image_size = self.cfg.data.image_size  # frames are rendered at the size the models train on

    def step(self, name: str, fn: Callable[[], Any]) -> Any:
        marker = self.done / name
        if marker.exists():
            _say(f"{name}: done already, skipping")
            return json.loads(marker.read_text() or "null")
        _say(f"{name} ...")
        t0 = time.time()
        res = fn()
        self.timings[name] = time.time() - t0
        atomic_write_text(marker, json.dumps(res, default=str))
        _say(f"{name}: finished in {self.timings[name]:.0f} s")
        return res

    # ---- steps -------------------------------------------------------------------------------
    def collect(self) -> dict:
        from himem.cli.collect import collect

        sums = {}
        for k, task in enumerate(self.o.tasks):
            sums[task] = self.step(f"collect_{task}", lambda task=task, k=k: collect(
                task, self.o.episodes, self.data, workers=self.o.workers, seed_start=100_000 * k, append=True,
                progress=self.o.progress, image_size=self.image_size, cameras=list(self.cfg.data.cameras)))
        return sums

    def flow(self) -> None:
        from himem.flow.cache import compute_cache

        self.step("flow", lambda: (compute_cache(self.data, self.run / "flow", self.cfg.flow, progress=self.o.progress), None)[1])

    def stage1(self) -> None:
        from himem.stages import stage1

        self.step("stage1", lambda: str(stage1.train(self.cfg, self.run, resume=True, progress=self.o.progress)))
        self.step("extract_latents", lambda: str(stage1.extract_latents(self.cfg, self.run, progress=self.o.progress)))

    def stage2(self) -> None:
        from himem.stages import stage2

        self.step("stage2", lambda: str(stage2.train(self.cfg, self.run, resume=True, progress=self.o.progress)))

    def stage3(self) -> dict[str, str]:
        """Train every Stage III variant; ``parallel_variants`` at a time, each in a spawned process.

        On 2 cores a Stage III step of the cpu preset gains little from the second thread, so two variants side by
        side with one thread each finish sooner than one after the other with two. Each finished variant leaves its
        marker as it ends; a re-run resumes the unfinished ones from their checkpoints.
        """
        import multiprocessing as mp
        import os

        from himem.quickstart.ablations import train_variant

        todo = [v for v in self.o.variants if not (self.done / f"stage3_{v}").exists()]
        par = min(self.o.parallel_variants, len(todo))
        if par > 1:
            threads = max(1, (self.cfg.train3.threads or os.cpu_count() or 1) // par)
            cfg = apply_overrides(self.cfg, [f"train3.threads={threads}"])
            _say(f"stage3: {', '.join(todo)}, {par} at a time ({threads} thread(s) each) ...")
            with mp.get_context("spawn").Pool(par) as pool:
                jobs = {v: pool.apply_async(_train_variant_job, (cfg, str(self.run), v, self.o.progress)) for v in todo}
                for v, job in jobs.items():
                    ck, seconds = job.get()
                    self.timings[f"stage3_{v}"] = seconds
                    atomic_write_text(self.done / f"stage3_{v}", json.dumps(ck))
                    _say(f"stage3_{v}: finished in {seconds:.0f} s")
        out = {}
        for v in self.o.variants:
            if v in todo and par > 1:  # trained just now, side by side
                out[v] = json.loads((self.done / f"stage3_{v}").read_text())
                continue
            out[v] = self.step(f"stage3_{v}", lambda v=v: str(train_variant(self.cfg, self.run, v, progress=self.o.progress)))
        return out

    def evaluate(self, ckpts: dict[str, str]) -> dict[str, dict[str, dict]]:
        from himem.eval import evaluate

        res: dict[str, dict[str, dict]] = {}
        for task in self.o.tasks:
            res[task] = {}
            for v, ck in ckpts.items():
                path = self.out / "eval" / f"{task}__{v}.json"

                def run(task=task, v=v, ck=ck, path=path):
                    r = evaluate(ck, task, self.o.eval_episodes, workers=self.o.workers, videos=self.o.videos,
                                 video_dir=self.out / "videos" / f"{task}__{v}", trace=True, progress=self.o.progress,
                                 image_size=self.image_size)
                    atomic_write_text(path, json.dumps(r, indent=2, default=str))
                    return str(path)

                self.step(f"eval_{task}__{v}", run)
                res[task][v] = json.loads(path.read_text())
        return res

    def cue_swap(self, ckpts: dict[str, str]) -> dict[str, dict[str, dict]]:
        """The cue-swap test on every memory task: does the policy use the cue at all (himem.eval.cue_swap)."""
        from himem.envs import TASKS
        from himem.eval.cue_swap import cue_swap

        res: dict[str, dict[str, dict]] = {}
        if self.o.cue_swap_layouts == 0:
            return res
        for task in self.o.tasks:
            if TASKS[task]["memory"] == "markov":
                continue
            res[task] = {}
            for v, ck in ckpts.items():
                path = self.out / "eval" / f"cue_swap_{task}__{v}.json"

                def run(task=task, ck=ck, path=path):
                    r = cue_swap(ck, task, layouts=self.o.cue_swap_layouts, image_size=self.image_size, progress=self.o.progress)
                    atomic_write_text(path, json.dumps(r, indent=2, default=str))
                    return str(path)

                self.step(f"cue_swap_{task}__{v}", run)
                r = json.loads(path.read_text())
                res[task][v] = {k: r[k] for k in ("layouts", "multi_cue_layouts", "mean_success", "cue_blind_bound")}
        return res


def _train_variant_job(cfg: HiMemConfig, run: str, variant: str, progress: bool) -> tuple[str, float]:
    """One Stage III variant in a worker process (Pipeline.stage3): (final checkpoint, seconds)."""
    import torch

    from himem.quickstart.ablations import train_variant

    torch.set_flush_denormal(True)  # process-wide, as in Pipeline.__init__
    t0 = time.time()
    return str(train_variant(cfg, Path(run), variant, progress=progress)), time.time() - t0


def run_quickstart(opts: QuickstartOptions) -> Path:
    """Run every step (skipping finished ones); returns the report path."""
    from himem.envs import TASKS
    from himem.quickstart.report import write_report

    t0 = time.time()
    p = Pipeline(opts)
    prev = p.done / "wall_seconds"  # wall time of earlier, interrupted invocations
    p.collect()
    p.flow()
    p.stage1()
    p.stage2()
    ckpts = p.stage3()
    evals = p.evaluate(ckpts)
    swaps = p.cue_swap(ckpts)
    wall = time.time() - t0 + (float(prev.read_text()) if prev.exists() else 0.0)
    results: dict[str, Any] = {"tasks": {}, "wall_seconds": wall, "config": to_dict(p.cfg),
                               "quickstart": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(opts).items()},
                               "step_seconds": p.timings}
    media: dict[str, list[str]] = {"Rollout videos": [], "Memory-write timelines": [], "Skill segmentation": []}
    for task, per in evals.items():
        t = {"memory": TASKS[task]["memory"], "episodes": opts.eval_episodes, "success": {}, "ci95": {}, "mean_length": {}, "latency_ms": {}}
        for v, r in per.items():
            t["success"][v] = r["success_rate"]
            t["ci95"][v] = r.get("ci95")
            t["mean_length"][v] = r.get("mean_length")
            t["latency_ms"][v] = (r.get("latency_ms") or {}).get("mean")
            media["Rollout videos"] += [str(x) for x in r.get("videos", [])]
        if task in swaps:
            t["cue_swap"] = swaps[task]
        results["tasks"][task] = t
    media["Memory-write timelines"] = _memory_timelines(p, evals)
    media["Skill segmentation"] = sorted(str(x) for x in (p.out / "plots").glob("segments_*.png"))
    notes = [f"{len(opts.tasks)} tasks x {opts.episodes} demonstrations; {opts.eval_episodes} evaluation episodes per task and variant "
             "on seeds disjoint from the demonstrations."]
    atomic_write_text(prev, str(wall))
    report = write_report(p.out, results, media, notes)
    _say(f"report: {report}")
    return report


def _memory_timelines(p: Pipeline, evals: dict) -> list[str]:
    """One plot per task: the full policy's gate values and writes over its first traced episode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    out = []
    for task, per in evals.items():
        r = per.get("himem", {})
        eps = [e for e in r.get("per_episode", []) if e.get("trace")]
        if not eps:
            continue
        tr = eps[0]["trace"]
        fig, ax = plt.subplots(figsize=(7, 2.2))
        for key in ("write_gate", "read_gate", "boundary_prob"):
            vals = tr.get(key)
            if vals is not None and any(v is not None for v in vals):
                ax.plot([np.nan if v is None else v for v in vals], label=key)
        writes = [i for i, w in enumerate(tr.get("memory_write", [])) if w]
        for i in writes:
            ax.axvline(i, color="k", alpha=0.4, lw=1)
        ax.set_title(f"{task}: memory writes (vertical lines) and gates, seed {eps[0].get('seed')}", fontsize=9)
        ax.set_xlabel("step")
        ax.set_ylim(-0.05, 1.05)
        ax.legend(fontsize=7, loc="upper right")
        fig.tight_layout()
        path = p.out / "plots" / f"memory_{task}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
        plt.close(fig)
        out.append(str(path))
    return out
