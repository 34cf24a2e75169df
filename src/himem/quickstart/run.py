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
from dataclasses import dataclass, field, replace
from multiprocessing import parent_process as mp_parent_process
from pathlib import Path
from typing import Any

from himem.config import HiMemConfig, apply_overrides, get_preset, scaled_budget, to_dict
from himem.config.base import added_at_default, closest, move_keys
from himem.data.store import EpisodeStore, atomic_write_text
from himem.errors import ConfigError
from himem.eval import evaluate
from himem.flow.cache import compute_cache
from himem.quickstart.ablations import ADDITION_VARIANTS, ROBUSTNESS_VARIANTS, train_variant
from himem.quickstart.report import write_report
from himem.workers import watch_parent

DEFAULT_TASKS = ("observe_and_pick_up", "put_back_block", "press_button", "pick_place")

# Variants (see himem.quickstart.ablations); all share data, Stage I and step budgets. --full runs VARIANTS; the
# additions table (--additions) adds ADDITION_VARIANTS; oracle_boundaries (the expert's segments as write labels) and the
# robustness variants (augmentation, MiniLM) are opt-in.
VARIANTS = ("himem", "no_memory", "no_stage2", "dense_history", "paper_literal")
ALL_VARIANTS = (*VARIANTS, *ADDITION_VARIANTS, "oracle_boundaries", *ROBUSTNESS_VARIANTS)
DEFAULT_VARIANTS = ("himem", "no_memory")
# Demonstrations per task as a multiple of QuickstartOptions.episodes. observe_and_pick_up's choice ("the block that
# matches the one shown on the pedestal") is learned from its layouts, and the grounding warmup overfits the layouts
# of 200 demonstrations (it fits its training frames, not held-out ones), so that task collects three times as many.
# put_back_block's return must land within 2 cm (about one pixel of a 32 px frame) of the spot the memory names among
# three identical ones, and that precision needs more demonstrations than the other tasks, so it collects twice as
# many (what each count measured: docs/stage3.md "Where the cpu and quickstart settings come from").
DEFAULT_TASK_SCALE: dict[str, float] = {"observe_and_pick_up": 3.0, "put_back_block": 2.0}


@dataclass
class QuickstartOptions:
    out: Path  # output directory
    preset: str = "quickstart"  # config preset for all stages (himem.config: the cpu preset at the quickstart's budget)
    tasks: tuple[str, ...] = DEFAULT_TASKS  # suite tasks (one shared multi-task store)
    variants: tuple[str, ...] = DEFAULT_VARIANTS  # stage-3 variants to train and evaluate
    episodes: int = 200  # demonstrations per task (collected with execution noise: himem collect --noise)
    task_episodes: dict[str, int] = field(default_factory=dict)  # per-task exceptions to `episodes`, e.g. {"pick_place": 800}
    task_scale: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_TASK_SCALE))  # tasks without an exception
    #                                         collect round(episodes * scale) demonstrations ({} = `episodes` for every task)
    eval_episodes: int = 30  # closed-loop evaluation episodes per task and variant
    videos: int = 2  # mp4 rollouts per task and variant
    cue_swap_layouts: int = 8  # layouts of the cue-swap test per memory task and variant (himem.eval.cue_swap); 0 = off
    workers: int = 2  # worker processes for collection and evaluation
    parallel_variants: int = 2  # Stage III variants trained at once, each in its own process with cores / n threads
    #                             (small convs gain little from a second thread: see the timing note in Pipeline.stage3)
    overrides: list[str] = field(default_factory=list)  # extra config overrides (key=value)
    budget_scale: float = 1.0  # multiplies the preset's optimizer steps (himem.config.BUDGET_STEPS: every stage, the grounding
    #                            and the teacher-forced warmups) before `overrides`, which win; --full sets it to the number
    #                            of tasks over the default's 4, so that every task gets the updates it gets in the default run
    seeds: int = 1  # training seeds: config seed 0..seeds-1, each a whole training (Stage I to III) on the same
    #                 demonstrations, flow and evaluation seeds; seed k > 0 runs under out/seeds/<k>
    progress: bool = True

    def __post_init__(self):
        unknown = [v for v in self.variants if v not in ALL_VARIANTS]
        if unknown:
            raise ConfigError(f"--variants: unknown variant {unknown[0]!r}{closest(unknown[0], list(ALL_VARIANTS))}; valid: {', '.join(ALL_VARIANTS)}")
        if "himem" not in self.variants or "no_memory" not in self.variants:
            raise ConfigError("--variants must include himem and no_memory (the report compares them)")
        if self.cue_swap_layouts < 0:
            raise ConfigError(f"--cue-swap-layouts must be >= 0 (0 = off), got {self.cue_swap_layouts}")
        if not self.budget_scale > 0:
            raise ConfigError(f"--budget-scale must be > 0 (a multiple of the preset's training steps), got {self.budget_scale}")
        if self.parallel_variants < 1:
            raise ConfigError(f"--parallel-variants must be >= 1, got {self.parallel_variants}")
        if self.seeds < 1:
            raise ConfigError(f"--seeds must be >= 1 (training seeds 0..N-1), got {self.seeds}")
        if any(o.split("=", 1)[0].strip() == "seed" for o in self.overrides) and self.seeds > 1:
            raise ConfigError("--seeds sets the config seed of each run (0..N-1); drop the seed=... override, or use --seeds 1")
        if self.episodes < 2 or self.eval_episodes < 1:
            raise ConfigError(f"--episodes must be >= 2 and --eval-episodes >= 1, got {self.episodes}, {self.eval_episodes}")
        for t, n in self.task_episodes.items():
            if t not in self.tasks:
                raise ConfigError(f"--episodes {t}={n}: {t!r} is not one of the run's tasks{closest(t, list(self.tasks))}; "
                                  f"tasks: {', '.join(self.tasks)}")
            if int(n) < 2:
                raise ConfigError(f"--episodes {t}={n}: expected >= 2 demonstrations")
        # lazy: the suite needs the sim extra; `himem bench metaworld` builds a Pipeline without it
        from himem.envs.memsuite.tasks import task_names

        suite = task_names()
        for t, x in self.task_scale.items():
            if t not in suite:  # a scale of a task the run does not collect is fine; of no task at all, a typo
                raise ConfigError(f"QuickstartOptions.task_scale: {t!r} is not a suite task{closest(t, suite)}; "
                                  f"tasks: {', '.join(suite)}")
            if not x > 0:
                raise ConfigError(f"QuickstartOptions.task_scale[{t!r}]: expected > 0 (a multiple of episodes), got {x}")

    def episodes_of(self, task: str) -> int:
        """Demonstrations collected for ``task``: its exception, else ``episodes`` times its scale (at least 2)."""
        if task in self.task_episodes:
            return int(self.task_episodes[task])
        return max(2, round(self.episodes * self.task_scale.get(task, 1.0)))


# Fields of .done/experiment.json a resumed run may change: where the store lives (it follows --out), the preset's name
# (a run started as `cpu` plus the quickstart's budget is the `quickstart` preset now: every other field still has to
# match), and any field named for how the work is scheduled rather than what is trained.
RESUME_EXEMPT_KEYS = ("config.data.store", "config.preset")
RESUME_EXEMPT_SUFFIXES = (".threads", ".workers", ".num_workers", ".device", ".save_every", ".log_every", ".keep_last")
# Files of DIR/.done/ that are not step markers: the experiment's record, the wall time, the benchmarks' step times
# (bench/metaworld.py, bench/libero.py) and the invocations' record
INVOCATIONS = "invocations.json"
RUN_FILES = ("experiment.json", "wall_seconds", "step_seconds.json", INVOCATIONS)
# Stage I's held-out metrics as an evaluation unit (marker, kind, task, variant, checkpoint): Pipeline.eval_units
STAGE1_METRICS_UNIT = ("stage1_metrics", "stage1_metrics", "", "", "")


def _resume_exempt(key: str) -> bool:
    return key in RESUME_EXEMPT_KEYS or key.endswith(RESUME_EXEMPT_SUFFIXES)


def _dict_diff(a: Any, b: Any, prefix: str = "") -> list[tuple[str, Any, Any]]:
    """(dotted key, a's value, b's value) wherever two JSON trees differ (a missing key reads as <missing>)."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _dict_diff(a.get(k, "<missing>"), b.get(k, "<missing>"), f"{prefix}.{k}" if prefix else k)
        return out
    return [] if a == b else [(prefix, a, b)]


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
        # wall time of earlier invocations (killed ones included: it is written after every finished step)
        self._wall_file = self.done / "wall_seconds"
        self._wall_base = float(self._wall_file.read_text()) if self._wall_file.exists() else 0.0
        self._t0 = time.time()
        self._record_invocation()
        cfg = apply_overrides(get_preset(opts.preset), [f"data.store={self.data}"])
        self.cfg: HiMemConfig = apply_overrides(cfg, [*scaled_budget(cfg, opts.budget_scale), *opts.overrides])
        self.image_size = self.cfg.data.image_size  # frames are rendered at the size the models train on

    def check_same_experiment(self) -> None:
        """A re-run skips the finished steps, so it must be the experiment the first invocation started: its tasks
        and its config (``.done/experiment.json``, written then), up to fields that do not change what is trained
        (RESUME_EXEMPT_KEYS, RESUME_EXEMPT_SUFFIXES). Anything else is a named error, before any step runs. Variants, evaluation settings and the
        demonstration counts may change (the store is kept: results.json reports its counts)."""
        now = json.loads(json.dumps({"tasks": list(self.o.tasks), "config": to_dict(self.cfg)}))
        f = self.done / "experiment.json"
        if not f.exists():
            atomic_write_text(f, json.dumps(now, indent=2))
            return
        try:
            before = json.loads(f.read_text())
        except ValueError as e:
            raise ConfigError(f"{f}: corrupt ({e}); delete it to accept the current options for this run") from None

        if isinstance(before.get("config"), dict):  # recorded in an older layout: moved keys at their new places
            before["config"] = move_keys(HiMemConfig, before["config"])
        diffs = [f"{k}: {a!r} -> {b!r}" for k, a, b in _dict_diff(before, now) if not _resume_exempt(k)
                 and not (k.startswith("config.") and added_at_default(HiMemConfig, k[len("config."):], a, b, "<missing>"))]
        if diffs:
            raise ConfigError(f"--out {self.out} was started as another experiment ({'; '.join(diffs[:6])}"
                              f"{f'; and {len(diffs) - 6} more' if len(diffs) > 6 else ''}). A re-run resumes the finished "
                              f"steps, so use a new --out, or re-run with the first invocation's options (recorded in {f})")

    def wall_seconds(self) -> float:
        """Wall time of this run so far: earlier invocations (up to their last finished step) plus this one."""
        return self._wall_base + time.time() - self._t0

    def record_wall(self) -> None:
        """After every finished step (main process only: evaluation workers build a Pipeline too): the run's wall time
        in ``.done/wall_seconds`` and every finished step's seconds in ``.done/step_seconds.json``."""
        if mp_parent_process() is None:
            atomic_write_text(self._wall_file, str(self.wall_seconds()))
            self._save_seconds()

    def _save_seconds(self) -> None:
        f = self.done / "step_seconds.json"
        try:
            old = json.loads(f.read_text()) if f.exists() else {}
        except ValueError:
            old = {}  # a damaged record: this invocation's steps are still written
        atomic_write_text(f, json.dumps({**old, **self.timings}, indent=2))

    def step_seconds(self) -> dict[str, float]:
        """Every finished step's seconds, this invocation's and earlier ones' (a resumed run keeps them)."""
        self._save_seconds()
        return json.loads((self.done / "step_seconds.json").read_text())

    def _record_invocation(self) -> None:
        """Append this invocation's code version to ``.done/invocations.json`` (the main process only): a run that
        was killed and resumed under another commit says which commits ran which steps."""
        if mp_parent_process() is not None:
            return
        from himem.train.seed import code_version  # lazy: torch

        done = [m for m in self.done.iterdir() if m.is_file() and m.name not in RUN_FILES and not m.name.startswith(".")]
        rows = self.invocations()
        rows.append({"started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **code_version(), "steps_done_before": len(done)})
        atomic_write_text(self.done / INVOCATIONS, json.dumps(rows, indent=2))

    def invocations(self) -> list[dict[str, Any]]:
        """Every invocation of this run so far, oldest first: when it started, himem's version, the commit (None
        outside a git checkout), whether the tree was dirty, and how many steps were already done."""
        f = self.done / INVOCATIONS
        try:
            rows = json.loads(f.read_text()) if f.exists() else []
        except ValueError:
            rows = []  # a damaged record is started afresh: it describes provenance, not the run's state
        return rows if isinstance(rows, list) else []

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
        self.record_wall()
        _say(f"{name}: finished in {self.timings[name]:.0f} s")
        return res

    # ---- steps -------------------------------------------------------------------------------
    def collect(self) -> dict:
        # lazy: the suite needs the sim extra; `himem bench metaworld` builds a Pipeline without it
        from himem.envs.record import collect

        sums = {}
        for k, task in enumerate(self.o.tasks):
            sums[task] = self.step(f"collect_{task}", lambda task=task, k=k: collect(
                task, self.o.episodes_of(task), self.data, workers=self.o.workers, seed_start=100_000 * k, append=True,
                progress=self.o.progress, image_size=self.image_size, cameras=list(self.cfg.data.cameras)))
        return sums

    def flow(self) -> None:
        # the DIS episodes are independent, so they spread over the run's worker processes (the cache is the same
        # bytes with any count: tests/flow/test_cache.py); flow.workers above --workers still wins
        cfg = replace(self.cfg.flow, workers=max(self.cfg.flow.workers, self.o.workers))
        self.step("flow", lambda: (compute_cache(self.data, self.run / "flow", cfg, progress=self.o.progress), None)[1])

    def stage1(self) -> None:
        # lazy: torch; `himem quickstart --help` reads this module's defaults without it
        from himem.stages import stage1

        # Stage I's held-out metrics are a diagnostic nothing downstream reads: they run later, as the evaluation unit
        # "stage1_metrics", on the worker that the first Stage III variant to finish frees (eval_units)
        self.step("stage1", lambda: str(stage1.train(self.cfg, self.run, resume=True, progress=self.o.progress,
                                                     evaluate_after=False)))
        self.step("extract_latents", lambda: str(stage1.extract_latents(self.cfg, self.run, progress=self.o.progress)))

    def stage2(self) -> None:
        # lazy: torch; `himem quickstart --help` reads this module's defaults without it
        from himem.stages import stage2

        self.step("stage2", lambda: str(stage2.train(self.cfg, self.run, resume=True, progress=self.o.progress)))

    def stage3(self) -> dict[str, str]:
        """Train every Stage III variant; ``parallel_variants`` at a time, each in a spawned process.

        On 2 cores a Stage III step of the cpu preset gains little from the second thread, so two variants side by
        side with one thread each finish sooner than one after the other with two. Each finished variant leaves its
        marker as it ends; a re-run resumes the unfinished ones from their checkpoints. A worker that would idle
        while the other variants still train evaluates a finished variant instead, one eval / cue-swap unit at a time
        (one thread, the same markers and files as ``run_units``): in the default run no_memory finishes ~1.5 min
        before himem.
        """
        import multiprocessing as mp
        import os

        todo = [v for v in self.o.variants if not (self.done / f"stage3_{v}").exists()]
        par = min(self.o.parallel_variants, len(todo))
        if par > 1:
            cfg, threads = worker_config(self.cfg, par, os.cpu_count() or 1)
            _say(f"stage3: {', '.join(todo)}, {par} at a time ({threads} thread(s) each) ...")
            with mp.get_context("spawn").Pool(par, initializer=watch_parent) as pool:
                training = {v: pool.apply_async(_train_variant_job, (cfg, str(self.run), v, self.o.progress)) for v in todo}

                def trained(v: str, result: tuple[str, float]) -> None:
                    ck, seconds = result
                    self.timings[f"stage3_{v}"] = seconds
                    atomic_write_text(self.done / f"stage3_{v}", json.dumps(ck))
                    self.record_wall()
                    _say(f"stage3_{v}: finished in {seconds:.0f} s")

                def units_of(v: str, ck: str) -> list:
                    return [u for u in self.eval_units({v: ck}) if not (self.done / u[0]).exists()]

                def submit(unit):
                    _say(f"stage3: {unit[0]} on the free worker, beside the training of the others")
                    return pool.apply_async(_units_job, (self.o, [unit]))

                self.timings.update(overlap_training_and_eval(training, trained, units_of, submit, par))
        out = {}
        for v in self.o.variants:
            if v in todo and par > 1:  # trained just now, side by side
                out[v] = json.loads((self.done / f"stage3_{v}").read_text())
                continue
            out[v] = self.step(f"stage3_{v}", lambda v=v: str(train_variant(self.cfg, self.run, v, progress=self.o.progress)))
        return out

    # ---- evaluation: units of (marker, kind, task, variant, checkpoint) -------------------------------------------
    def eval_units(self, ckpts: dict[str, str]) -> list[tuple[str, str, str, str, str]]:
        """Every evaluation the report needs: closed-loop eval of each task and variant, then the cue-swap test of each
        memory task and variant (``himem.eval.cue_swap``, skipped with cue_swap_layouts = 0)."""
        # lazy: the suite needs the sim extra; `himem bench metaworld` builds a Pipeline without it
        from himem.envs import TASKS

        # Stage I's metrics first: on the worker freed beside Stage III the longest unit goes early, so the one still
        # running when the last variant ends (and the evaluation after it waits for) is a short one
        units = [STAGE1_METRICS_UNIT] + [(f"eval_{t}__{v}", "eval", t, v, ck) for t in self.o.tasks for v, ck in ckpts.items()]
        if self.o.cue_swap_layouts:
            units += [(f"cue_swap_{t}__{v}", "cue_swap", t, v, ck) for t in self.o.tasks
                      if TASKS[t]["memory"] != "markov" for v, ck in ckpts.items()]
        return units

    def _result_path(self, kind: str, task: str, variant: str) -> Path:
        return self.out / "eval" / f"{'' if kind == 'eval' else 'cue_swap_'}{task}__{variant}.json"

    def run_unit(self, unit: tuple[str, str, str, str, str], workers: int) -> None:
        # lazy: the cue swap runs the suite (sim extra); `himem bench metaworld` builds a Pipeline without it
        from himem.eval.cue_swap import cue_swap

        name, kind, task, v, ck = unit
        if kind == "stage1_metrics":
            from himem.stages import stage1  # lazy: torch

            self.step(name, lambda: str(stage1.write_val_metrics(self.cfg, self.run)))
            return
        path = self._result_path(kind, task, v)

        def run():
            if kind == "eval":
                r = evaluate(ck, task, self.o.eval_episodes, workers=workers, videos=self.o.videos,
                             video_dir=self.out / "videos" / f"{task}__{v}", trace=True, progress=self.o.progress,
                             image_size=self.image_size)
            else:
                r = cue_swap(ck, task, layouts=self.o.cue_swap_layouts, image_size=self.image_size, progress=self.o.progress)
            atomic_write_text(path, json.dumps(r, indent=2, default=str))
            return str(path)

        self.step(name, run)

    def run_units(self, units: list[tuple[str, str, str, str, str]]) -> None:
        """Run the unfinished units: with ``workers`` > 1 as that many single-thread processes, one unit each at a time
        (a unit's episodes run in one process; the cue-swap test has no workers of its own), else here, one by one."""
        import multiprocessing as mp

        todo = [u for u in units if not (self.done / u[0]).exists()]
        n = min(self.o.workers, len(todo))
        if n <= 1:
            for u in todo:
                self.run_unit(u, workers=self.o.workers)
            return
        _say(f"evaluate: {len(todo)} units, {n} at a time ...")
        with mp.get_context("spawn").Pool(n, initializer=watch_parent) as pool:
            for job in [pool.apply_async(_units_job, (self.o, [u])) for u in todo]:
                self.timings.update(job.get())
                self.record_wall()

    def evaluate(self, ckpts: dict[str, str]) -> dict[str, dict[str, dict]]:
        """{task: {variant: eval result}} (runs the units still missing)."""
        self.run_units(self.eval_units(ckpts))
        return {t: {v: json.loads(self._result_path("eval", t, v).read_text()) for v in ckpts} for t in self.o.tasks}

    def cue_swap(self, ckpts: dict[str, str]) -> dict[str, dict[str, dict]]:
        """{memory task: {variant: cue-swap summary}}: does the policy use the cue at all (himem.eval.cue_swap)."""
        # lazy: the suite needs the sim extra; `himem bench metaworld` builds a Pipeline without it
        from himem.envs import TASKS

        if self.o.cue_swap_layouts == 0:
            return {}
        self.run_units(self.eval_units(ckpts))
        keys = ("layouts", "multi_cue_layouts", "mean_success", "cue_blind_bound")
        return {t: {v: {k: r[k] for k in keys} for v in ckpts
                    for r in [json.loads(self._result_path("cue_swap", t, v).read_text())]}
                for t in self.o.tasks if TASKS[t]["memory"] != "markov"}


def overlap_training_and_eval(training: dict, on_trained: Callable[[str, Any], None], units_of: Callable[[str, str], list],
                              submit: Callable[[Any], Any], workers: int, poll: float = 0.2) -> dict[str, float]:
    """Wait for the training jobs ({variant: async result of (checkpoint, seconds)}, queued in a pool of ``workers``).

    Whenever fewer than ``workers`` jobs are unfinished (training, queued or evaluating) while some variant still
    trains, the next evaluation unit of a finished variant (``units_of(variant, checkpoint)``, in order) starts on the
    free worker (``submit(unit)`` -> an async result of {marker: seconds}). Units are started one at a time and only
    while training goes on, so once the last variant has trained, only the units already running are waited for;
    the rest are left to ``Pipeline.run_units`` (all workers). Returns the started units' timings. Jobs are anything
    with ``ready()`` / ``get()`` (multiprocessing's AsyncResult).
    """
    training = dict(training)
    queue: list = []  # units of trained variants not yet started
    evaluating: list = []
    timings: dict[str, float] = {}
    while training or evaluating:
        for v, job in list(training.items()):
            if job.ready():
                result = job.get()
                del training[v]
                on_trained(v, result)
                queue.extend(units_of(v, result[0]))
        for job in [j for j in evaluating if j.ready()]:
            timings.update(job.get())
            evaluating.remove(job)
        while queue and training and len(training) + len(evaluating) < workers:
            evaluating.append(submit(queue.pop(0)))
        if training or evaluating:
            time.sleep(poll)
    return timings


def worker_config(cfg: HiMemConfig, par: int, cores: int) -> tuple[HiMemConfig, int]:
    """The config a variant's worker trains with when ``par`` workers share ``cores``: (config, threads per worker).

    Every stage the worker trains (its own Stage II where the variant has one, then Stage III) keeps to its share of
    ``train3.threads`` (0 = every core): two workers at the machine's full thread count run twice as many threads
    as there are cores, and on 2 cores a step is then about 10x slower (docs/quickstart.md).
    """
    threads = max(1, (cfg.train3.threads or cores) // par)
    return apply_overrides(cfg, [f"train{n}.threads={threads}" for n in (1, 2, 3)]), threads


def _train_variant_job(cfg: HiMemConfig, run: str, variant: str, progress: bool) -> tuple[str, float]:
    """One Stage III variant in a worker process (Pipeline.stage3): (final checkpoint, seconds)."""
    import torch

    torch.set_flush_denormal(True)  # process-wide, as in Pipeline.__init__
    if cfg.train3.threads > 0:  # the worker's share of the cores, also for what runs before a trainer sets it
        torch.set_num_threads(cfg.train3.threads)
    t0 = time.time()
    return str(train_variant(cfg, Path(run), variant, progress=progress)), time.time() - t0


def _units_job(opts: QuickstartOptions, units: list) -> dict[str, float]:
    """Evaluation units in a worker process, one thread (Pipeline.stage3 / run_units): {marker: seconds}."""
    import torch

    torch.set_num_threads(1)
    p = Pipeline(opts)  # sets the denormal flush; same directories and markers as the parent
    for u in units:
        p.run_unit(u, workers=1)
    return p.timings


def seed_options(opts: QuickstartOptions, k: int) -> QuickstartOptions:
    """Seed k's run: the same experiment with config ``seed=k``, under ``out/seeds/<k>``, without videos."""
    return replace(opts, out=Path(opts.out) / "seeds" / str(k), seeds=1, videos=0, overrides=[*opts.overrides, f"seed={k}"])


def link_shared_inputs(main_out: Path, seed_out: Path, tasks: tuple[str, ...]) -> None:
    """Seed runs train on the main run's demonstrations and optical flow (both independent of the training seed):
    link them into the seed's directory and mark those steps done there."""
    main_out, seed_out = Path(main_out).resolve(), Path(seed_out)
    (seed_out / ".done").mkdir(parents=True, exist_ok=True)
    (seed_out / "run").mkdir(parents=True, exist_ok=True)
    for src, dst in ((main_out / "data", seed_out / "data"), (main_out / "run" / "flow", seed_out / "run" / "flow")):
        if not dst.exists():
            dst.symlink_to(src, target_is_directory=True)
    for name in (*(f"collect_{t}" for t in tasks), "flow"):
        marker = seed_out / ".done" / name
        if not marker.exists():
            atomic_write_text(marker, (main_out / ".done" / name).read_text())


def seed_summary(per_seed: list[dict[str, Any]]) -> dict[str, Any]:
    """{"n", "tasks": {task: {variant: {"per_seed", "mean", "min", "max", "pooled"}}}, "means": {memory type: {variant:
    ...}}} over the seeds' results.json (success rates and, for memory tasks, the cue swap's mean success).

    ``pooled`` (where the results give their episode counts): every seed's evaluation episodes taken together,
    ``{"successes", "episodes", "rate", "ci95"}`` with the 95% Wilson interval, which says how well the mean is
    measured (the seeds' range says how much training varies)."""
    from himem.eval.rollout import wilson_interval

    def stats(v: list[float], episodes: list[int | None] | None = None) -> dict[str, Any]:
        out = {"per_seed": v, "mean": sum(v) / len(v), "min": min(v), "max": max(v)}
        if episodes and all(isinstance(n, int) and n > 0 for n in episodes):
            k = sum(round(r * n) for r, n in zip(v, episodes))
            n = sum(episodes)
            out["pooled"] = {"successes": k, "episodes": n, "rate": k / n, "ci95": list(wilson_interval(k, n))}
        return out

    first = per_seed[0]["tasks"]
    tasks: dict[str, Any] = {}
    groups: dict[str, dict[str, list[list[float]]]] = {}
    for task, t in first.items():
        out: dict[str, Any] = {"memory": t["memory"], "success": {}, "cue_swap": {}}
        for v in t["success"]:
            vals = [r["tasks"][task]["success"][v] for r in per_seed]
            out["success"][v] = stats(vals, [r["tasks"][task].get("episodes") for r in per_seed])
            groups.setdefault(t["memory"], {}).setdefault(v, []).append(vals)
            if "cue_swap" in t and v in t["cue_swap"]:
                out["cue_swap"][v] = stats([r["tasks"][task]["cue_swap"][v]["mean_success"] for r in per_seed])
        tasks[task] = out
    means = {g: {v: stats([sum(col) / len(col) for col in zip(*rows)]) for v, rows in per_v.items()}
             for g, per_v in groups.items()}
    return {"n": len(per_seed), "tasks": tasks, "means": means}


def run_quickstart(opts: QuickstartOptions) -> Path:
    """Run every step (skipping finished ones) of every seed; returns the report path."""
    report, results, media, notes = _run_one(opts)
    if opts.seeds == 1:
        return report
    per_seed = [results]
    for k in range(1, opts.seeds):
        sub = seed_options(opts, k)
        link_shared_inputs(Path(opts.out), Path(sub.out), opts.tasks)
        _say(f"seed {k} of {opts.seeds - 1}: {sub.out}")
        per_seed.append(_run_one(sub)[1])
    results["seeds"] = seed_summary(per_seed)
    results["wall_seconds_all_seeds"] = sum(r["wall_seconds"] for r in per_seed)
    notes = [*notes, (f"Training seeds 0..{opts.seeds - 1}: the seed table gives each figure's mean and range over them; "
                      f"seed k > 0 is under seeds/<k>/ (its own report.md).")]
    report = write_report(Path(opts.out), results, media, notes)
    _say(f"report: {report}")
    return report


def _run_one(opts: QuickstartOptions) -> tuple[Path, dict[str, Any], dict[str, list[str]], list[str]]:
    """One training seed's run, every step (skipping finished ones): (report, results, media, notes)."""
    # lazy: the suite needs the sim extra; `himem bench metaworld` builds a Pipeline without it
    from himem.envs import TASKS
    from himem.train.seed import numerics_info  # lazy: torch

    p = Pipeline(opts)
    p.check_same_experiment()
    p.collect()
    p.flow()
    p.stage1()
    p.stage2()
    ckpts = p.stage3()
    evals = p.evaluate(ckpts)
    swaps = p.cue_swap(ckpts)
    wall = p.wall_seconds()
    results: dict[str, Any] = {"tasks": {}, "wall_seconds": wall, "config": to_dict(p.cfg),
                               "quickstart": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(opts).items()},
                               "step_seconds": p.step_seconds(), "machine": numerics_info(), "invocations": p.invocations()}
    media: dict[str, list[str]] = {"Rollout videos": [], "Memory-write timelines": [], "Skill segmentation": []}
    demos_in_store = EpisodeStore(p.data).task_counts()  # what was trained on (a resumed run keeps its old store)
    for task, per in evals.items():
        t = {"memory": TASKS[task]["memory"], "episodes": opts.eval_episodes, "demonstrations": demos_in_store.get(task, 0),
             "success": {}, "ci95": {}, "mean_length": {}, "latency_ms": {}}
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
    demos = f"{opts.episodes} demonstrations" + "".join(f", {t} {demos_in_store.get(t, 0)}" for t in opts.tasks
                                                         if demos_in_store.get(t, 0) != opts.episodes)
    notes = [(f"{len(opts.tasks)} tasks x {demos}; {opts.eval_episodes} evaluation episodes per task and variant "
              "on seeds disjoint from the demonstrations.")]
    p.record_wall()
    report = write_report(p.out, results, media, notes)
    _say(f"report: {report}")
    return report, results, media, notes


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
