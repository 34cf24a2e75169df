"""``himem bench peers --quickstart QDIR --out DIR``: LeRobot's ACT and Diffusion Policy, trained by LeRobot's own
``lerobot-train`` on a finished quickstart's demonstrations, served, and evaluated by our evaluator beside himem.

    QDIR/data -> DIR/lerobot (himem export-lerobot) -> DIR/probe/<policy> (seconds a step) -> DIR/train/<key>
    (lerobot-train at each budget) -> DIR/eval/*.json (served by envs/lerobot/serve_policy.py; himem.eval.evaluate and
    the cue swap on the quickstart's tasks and seeds) -> DIR/latency.json -> DIR/results.json + DIR/report.md

Budgets: himem's training wall time in QDIR (``TRAIN_STAGES``: Stage I + latents + Stage II + Stage III of the himem
variant, as QDIR's results.json ``step_seconds`` records them) times each multiplier. A short probe run of each
policy measures its seconds a step on this machine, in the arrangement the trainings run in (``parallel`` at once),
and the steps are ``(budget - start-up) / (s/step)``; the planned and the actual wall time are both recorded.

Everything LeRobot runs in the peer environment (``make env-lerobot``: ``.venv-lerobot``), as subprocesses; nothing of
LeRobot is imported here. Every finished step leaves a marker in ``DIR/.done``; a re-run after a kill skips finished
steps, resumes a killed training from its newest LeRobot checkpoint (``--resume=true``) and a killed evaluation at its
first unfinished unit. See docs/peers.md, "The peer benchmark".
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import himem
from himem.config.base import closest
from himem.data.lerobot_export import ExportOptions, export_lerobot
from himem.data.store import atomic_write_text
from himem.errors import ConfigError, DataError
from himem.eval import evaluate
from himem.eval.rollout import EVAL_SEED_START, wilson_interval
from himem.policies.registry import load_policy
from himem.quickstart.report import cue_swap_table, results_table
from himem.quickstart.run import _dict_diff
from himem.workers import watch_parent

POLICIES = ("act", "diffusion")
# Quickstart steps whose wall seconds make up himem's training (the flow cache, the collection and the evaluations
# are not training; the no_memory and other variants are ablations, not the method).
TRAIN_STAGES = ("stage1", "extract_latents", "stage2", "stage3_himem")
# Quickstart variants copied into the peer table where QDIR evaluated them.
QUICKSTART_KEYS = ("himem", "no_memory", "dense_history")
NAMES = {"himem": "HiMem-WAM", "no_memory": "w/o memory", "no_stage2": "w/o Stage II", "dense_history": "dense history",
         "act": "ACT", "diffusion": "Diffusion Policy"}
REPO_ID = "local/himem_quickstart"  # lerobot-train's --dataset.repo_id (any name: the dataset is read from --dataset.root)

# Every lerobot-train flag that differs from LeRobot's defaults, for all policies (docs/peers.md says why for each).
COMMON_FLAGS = ("--dataset.video_backend=pyav", "--policy.device=cpu", "--policy.push_to_hub=false",
                "--policy.pretrained_backbone_weights=null", "--wandb.enable=false", "--num_workers=0")


def _diffusion_flags(px: int) -> tuple[str, ...]:
    """Diffusion Policy's flags at every size but the smoke's: GroupNorm, frames resized to ``px`` and cropped to 87.5%,
    DDIM with 10 denoising steps."""
    return ("--policy.use_group_norm=true", f"--policy.resize_shape=[{px},{px}]", "--policy.crop_ratio=0.875",
            "--policy.noise_scheduler_type=DDIM", "--policy.num_inference_steps=10")


# Per policy, at LeRobot's default sizes. Diffusion Policy: GroupNorm (BatchNorm fails on ResNet18's 1x1 feature map of
# a 32 px frame, and LeRobot allows GroupNorm only without pretrained weights); frames resized to 96 px and randomly
# cropped to 84 px in training (the Diffusion Policy paper's PushT setting), because at 32 px ResNet18's 1x1 feature
# map makes the spatial softmax's keypoints a constant: the policy would not see the images at all; and DDIM with 10
# denoising steps at inference (the paper's real-robot setting; training is the same, as DDIM adds noise as DDPM
# does), because LeRobot's 100 DDPM passes of its U-Net outlast the client's reply timeout on a CPU (docs/peers.md).
POLICY_FLAGS: dict[str, tuple[str, ...]] = {"act": (), "diffusion": _diffusion_flags(96)}
# --sizes cpu: what a 2-core CPU can train within himem's budget (docs/peers.md, "`--sizes cpu`", says why for each and
# what was measured). ACT: a 20-step chunk (2 s at the store's 10 fps) replanned every 10 steps, a transformer of half
# the width and depth (the ResNet18 backbone stays), and lr 1e-4 for the whole network, since LeRobot's 1e-5 is the
# fine-tuning rate of an ImageNet backbone and ours starts from scratch. Diffusion Policy: a 16-step horizon and 8
# executed actions (the Diffusion Policy paper's setting), a U-Net an eighth as wide, and frames resized to 64 px (a
# random 56 px crop: a 2x2 feature map for the spatial softmax, cheaper than the default sizes' 96 px).
CPU_FLAGS: dict[str, tuple[str, ...]] = {
    "act": ("--policy.chunk_size=20", "--policy.n_action_steps=10", "--policy.dim_model=256",
            "--policy.dim_feedforward=1024", "--policy.n_encoder_layers=2", "--policy.n_vae_encoder_layers=2",
            "--policy.optimizer_lr=1e-4", "--policy.optimizer_lr_backbone=1e-4"),
    "diffusion": (*_diffusion_flags(64), "--policy.horizon=16", "--policy.n_action_steps=8",
                  "--policy.down_dims=[64,128,256]", "--policy.diffusion_step_embed_dim=64"),
}
# --sizes: LeRobot's default sizes (POLICY_FLAGS) or CPU_FLAGS, with the report's words for each
SIZE_NAMES = {"lerobot": "LeRobot's defaults (`--sizes lerobot`)", "cpu": "sized for a 2-core CPU (`--sizes cpu`)"}
SIZES = tuple(SIZE_NAMES)
# --tiny: envs/lerobot/smoke.sh's configurations (the plumbing in seconds; tests).
TINY_FLAGS: dict[str, tuple[str, ...]] = {
    "act": ("--policy.chunk_size=10", "--policy.n_action_steps=10", "--policy.dim_model=64", "--policy.n_heads=2",
            "--policy.dim_feedforward=128", "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1",
            "--policy.n_vae_encoder_layers=1", "--policy.latent_dim=8"),
    "diffusion": ("--policy.use_group_norm=true", "--policy.horizon=16", "--policy.n_action_steps=8",
                  "--policy.down_dims=[32,64]", "--policy.diffusion_step_embed_dim=32",
                  "--policy.spatial_softmax_num_keypoints=8", "--policy.num_inference_steps=5"),
}
TINY_BATCH = 2
DP_WARMUP = 500  # LeRobot's Diffusion Policy scheduler_warmup_steps, capped at a tenth of a run (plan_steps)
STEP_RE = re.compile(r"\bstep:(\S+) .*?\bupdt_s:([0-9.]+) data_s:([0-9.]+)")
LOSS_RE = re.compile(r"\bloss:([0-9.eE+-]+)")


@dataclass
class PeersOptions:
    quickstart: Path  # a finished `himem quickstart --out` directory
    out: Path  # output directory (re-run the same command to resume)
    policies: tuple[str, ...] = POLICIES
    multipliers: tuple[float, ...] = (1.0, 4.0)  # budgets, as multiples of himem's training wall time
    sizes: str = "lerobot"  # the peers' sizes: "lerobot" (LeRobot's defaults) or "cpu" (CPU_FLAGS)
    tiny: bool = False  # the smoke's tiny configurations at batch 2 (tests)
    lerobot_env: Path = Path(".venv-lerobot")  # the peer environment (make env-lerobot)
    parallel: int = 2  # trainings, probes and served evaluations at once (each with `threads` torch threads)
    threads: int | None = None  # torch threads per training (default: cores / parallel)
    batch_size: int | None = None  # lerobot-train --batch_size (default: LeRobot's 8; --tiny: 2)
    probe_steps: int = 20  # steps of the probe run that measures seconds a step
    probe_warmup: int = 5  # of which the first ones are left out (start-up, allocator)
    max_steps: int | None = None  # a cap on the planned steps (tests)
    train_seconds: float | None = None  # himem's training wall seconds, in place of QDIR's TRAIN_STAGES sum
    checkpoint_minutes: float = 30.0  # a LeRobot checkpoint this often (resume after a kill); only the newest is kept
    videos: int | None = None  # mp4s per task and policy (default: the quickstart's)
    latency_episodes: int = 1  # expert episodes per task in the latency stream (eval seeds)
    latency_threads: int = 1  # torch threads of every latency measurement
    extra_flags: dict[str, list[str]] = field(default_factory=dict)  # more lerobot-train flags per policy (last: they win)
    publish: bool = False  # copy results.json to benchmarks/results/peers.json
    progress: bool = True

    def __post_init__(self):
        self.quickstart, self.out, self.lerobot_env = Path(self.quickstart), Path(self.out), Path(self.lerobot_env)
        self.policies, self.multipliers = tuple(self.policies), tuple(float(m) for m in self.multipliers)
        if self.sizes not in SIZES:
            raise ConfigError(f"--sizes: unknown sizes {self.sizes!r}{closest(self.sizes, SIZES)}; valid: {', '.join(SIZES)}")
        if self.tiny and self.sizes != "lerobot":
            raise ConfigError(f"--tiny with --sizes {self.sizes}: --tiny is its own sizes (the smoke's); pass one of them")
        for p in self.policies:
            if p not in POLICIES:
                raise ConfigError(f"--policies: unknown policy {p!r}{closest(p, POLICIES)}; valid: {', '.join(POLICIES)}")
        if not self.policies or len(set(self.policies)) != len(self.policies):
            raise ConfigError(f"--policies: expected distinct names from {', '.join(POLICIES)}, got {list(self.policies)}")
        if not self.multipliers or any(not m > 0 for m in self.multipliers) or len(set(self.multipliers)) != len(self.multipliers):
            raise ConfigError(f"--multipliers: expected distinct budgets > 0 (multiples of himem's training time, e.g. 1,4), "
                              f"got {list(self.multipliers)}")
        for name, lo in (("parallel", 1), ("probe_steps", 2), ("latency_episodes", 1), ("latency_threads", 1)):
            if getattr(self, name) < lo:
                raise ConfigError(f"--{name.replace('_', '-')}: expected >= {lo}, got {getattr(self, name)}")
        if not 0 <= self.probe_warmup < self.probe_steps:
            raise ConfigError(f"--probe-warmup {self.probe_warmup}: expected 0 <= warmup < --probe-steps ({self.probe_steps}), "
                              "so that some probe steps are timed")
        for name in ("threads", "batch_size", "max_steps"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ConfigError(f"--{name.replace('_', '-')}: expected >= 1, got {v}")
        if self.train_seconds is not None and not self.train_seconds > 0:
            raise ConfigError(f"--train-seconds: expected > 0 (himem's training wall time), got {self.train_seconds}")
        if not self.checkpoint_minutes > 0:
            raise ConfigError(f"--checkpoint-minutes: expected > 0, got {self.checkpoint_minutes}")
        for p in self.extra_flags:
            if p not in POLICIES:
                raise ConfigError(f"extra lerobot-train flags for {p!r}: not a policy{closest(p, POLICIES)}")
        if self.videos is not None and self.videos < 0:
            raise ConfigError(f"--videos: expected >= 0, got {self.videos}")

    def threads_per_job(self) -> int:
        return self.threads or max(1, (os.cpu_count() or 1) // self.parallel)

    def batch(self) -> int:
        return self.batch_size or (TINY_BATCH if self.tiny else 8)


def key_of(policy: str, multiplier: float) -> str:
    """Result key of a policy at a budget: ``act`` at 1x, ``act_4x`` at 4x, ``act_0.5x`` at half."""
    return policy if multiplier == 1 else f"{policy}_{multiplier:g}x"


def _say(msg: str) -> None:
    print(f"[bench peers {time.strftime('%H:%M:%S')}] {msg}", flush=True)


# ---- the inputs: a finished quickstart, the peer environment, the repository's envs/lerobot ------------------------------
@dataclass
class Quickstart:
    """What the peer benchmark takes from a finished quickstart run."""

    dir: Path
    results: dict[str, Any]
    tasks: list[str]
    eval_episodes: int
    cue_swap_layouts: int
    videos: int
    image_size: int
    cameras: list[str]
    store: Path
    checkpoint: Path  # himem's Stage III checkpoint (the one the quickstart evaluated)
    train_seconds: dict[str, float]  # TRAIN_STAGES -> wall seconds


def read_quickstart(qdir: Path) -> Quickstart:
    """QDIR's results.json, store and himem checkpoint; a named error for anything that is not a finished quickstart."""
    qdir = Path(qdir)
    fix = "pass the --out of a finished `himem quickstart` run (`make quickstart` writes runs/quickstart)"
    if not qdir.is_dir():
        raise ConfigError(f"--quickstart {qdir}: no such directory; {fix}")
    res_path = qdir / "results.json"
    if not res_path.is_file():
        raise ConfigError(f"--quickstart {qdir}: no results.json, so the quickstart has not finished; re-run "
                          f"`himem quickstart --out {qdir}` (it resumes) until it writes results.json")
    try:
        res = json.loads(res_path.read_text())
    except ValueError as e:
        raise ConfigError(f"{res_path}: not JSON ({e}); re-run `himem quickstart --out {qdir}` to rewrite it") from None
    for k in ("tasks", "config", "quickstart"):
        if k not in res:
            raise ConfigError(f"{res_path}: no {k!r} field; expected a `himem quickstart` results.json (tasks, config, "
                              f"quickstart, step_seconds), got fields {sorted(res)}; {fix}")
    opts, cfg = res["quickstart"], res["config"]
    data = cfg.get("data", {})
    for section, d, k in (("quickstart", opts, "tasks"), ("quickstart", opts, "eval_episodes"), ("config.data", data, "image_size"),
                          ("config.data", data, "cameras")):
        if k not in d:
            raise ConfigError(f"{res_path}: no {section}.{k}; expected a `himem quickstart` results.json; {fix}")
    store = qdir / "data"
    if not (store / "store.json").is_file():
        raise ConfigError(f"--quickstart {qdir}: no store at {store} (store.json); the peers train on the quickstart's "
                          f"demonstrations, so QDIR must be the quickstart's --out with its data/ folder")
    ckpt = himem_checkpoint(qdir, fix)
    missing = [t for t in opts["tasks"] if t not in res["tasks"]]
    if missing:
        raise ConfigError(f"{res_path}: tasks {missing} of quickstart.tasks have no results; re-run `himem quickstart "
                          f"--out {qdir}` to finish it")
    secs = res.get("step_seconds") or {}
    return Quickstart(dir=qdir, results=res, tasks=list(opts["tasks"]), eval_episodes=int(opts["eval_episodes"]),
                      cue_swap_layouts=int(opts.get("cue_swap_layouts", 0)), videos=int(opts.get("videos", 0)),
                      image_size=int(data["image_size"]), cameras=list(data["cameras"]), store=store, checkpoint=ckpt,
                      train_seconds={k: float(secs[k]) for k in TRAIN_STAGES if k in secs})


def himem_checkpoint(qdir: Path, fix: str) -> Path:
    """The himem checkpoint the quickstart evaluated (its ``.done/stage3_himem`` marker), else the newest complete one
    of ``QDIR/run/stage3``."""
    # lazy: torch; the spawned evaluation workers import this module and drive served policies without it
    from himem.train.checkpoint import latest_checkpoint

    marker = qdir / ".done" / "stage3_himem"
    if marker.is_file():
        try:
            p = Path(json.loads(marker.read_text()))
        except (ValueError, TypeError):
            p = None
        for c in ([p, qdir / "run" / "stage3" / "checkpoints" / p.name] if p else []):  # as recorded, or under QDIR
            if (c / "model.safetensors").is_file():
                return c
    run = qdir / "run" / "stage3"
    c = latest_checkpoint(run)
    if c is None:
        raise ConfigError(f"--quickstart {qdir}: no himem Stage III checkpoint in {run} (checkpoints/step_* with "
                          f"train_state.json; the latency is measured on it); {fix}")
    return c


def himem_train_seconds(q: Quickstart, override: float | None) -> dict[str, Any]:
    """himem's training wall time: ``override`` (--train-seconds), else the sum of QDIR's TRAIN_STAGES seconds."""
    if override is not None:
        return {"seconds": float(override), "source": "--train-seconds", "stages": q.train_seconds}
    missing = [k for k in TRAIN_STAGES if k not in q.train_seconds]
    if missing:
        raise ConfigError(f"{q.dir / 'results.json'}: step_seconds has no {', '.join(missing)} (the results.json of a "
                          f"resumed run from an older himem times only its last invocation's steps); pass himem's training wall time as "
                          f"--train-seconds S (the sum of {' + '.join(TRAIN_STAGES)})")
    return {"seconds": float(sum(q.train_seconds[k] for k in TRAIN_STAGES)), "source": f"{q.dir}/results.json step_seconds: "
            + " + ".join(TRAIN_STAGES), "stages": dict(q.train_seconds)}


@dataclass
class LeRobotEnv:
    python: Path
    train: Path
    scripts: Path  # the repository's envs/lerobot


def lerobot_env(path: Path) -> LeRobotEnv:
    path = Path(path)
    py, train = path / "bin" / "python", path / "bin" / "lerobot-train"
    if not (py.exists() and train.exists()):
        raise ConfigError(f"--lerobot-env {path}: no LeRobot environment there (expected {py} and {train}); build it with "
                          "`make env-lerobot` (Python 3.12, lerobot 0.6.1; docs/peers.md), or pass --lerobot-env PATH")
    return LeRobotEnv(python=py.absolute(), train=train.absolute(), scripts=envs_lerobot())


def envs_lerobot() -> Path:
    d = Path(himem.__file__).resolve().parents[2] / "envs" / "lerobot"
    if not (d / "serve_policy.py").is_file():
        raise ConfigError(f"himem bench peers runs envs/lerobot/serve_policy.py and latency.py from the repository, and "
                          f"{d} has none; install himem editable from a clone (`make install`)")
    return d


def peer_env(threads: int) -> dict[str, str]:
    """Environment of every peer-venv process: torch threads, offline hub, no wandb, this tree's himem first."""
    src = str(Path(himem.__file__).resolve().parents[1])
    pp = os.environ.get("PYTHONPATH")
    return dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads), HF_HUB_OFFLINE="1",
                WANDB_MODE="disabled", TOKENIZERS_PARALLELISM="false", PYTHONPATH=src + (os.pathsep + pp if pp else ""))


# Runs a command (argv[2:]) in place of itself after asking the kernel for SIGTERM when its parent (argv[1]'s pid) dies
# (Linux's PR_SET_PDEATHSIG survives exec), so a killed benchmark leaves no trainer or server behind. A shim, not a
# preexec_fn: forking with a hook is unsafe once torch has started threads here.
_PDEATHSIG_SHIM = ("import ctypes, os, signal, sys\n"
                   "try:\n    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)\n"
                   "except (OSError, AttributeError):\n    pass\n"
                   "if os.getppid() != int(sys.argv[1]):\n    sys.exit(1)\n"
                   "os.execv(sys.argv[2], sys.argv[2:])")


def guarded(argv: list[str]) -> list[str]:
    """``argv`` wrapped so that it ends with this process (``_PDEATHSIG_SHIM``)."""
    return [sys.executable, "-c", _PDEATHSIG_SHIM, str(os.getpid()), *argv]


# ---- lerobot-train: flags, logs, the budget arithmetic -----------------------------------------------------------------
def policy_flags(opts: PeersOptions, policy: str) -> list[str]:
    return [*(TINY_FLAGS if opts.tiny else CPU_FLAGS if opts.sizes == "cpu" else POLICY_FLAGS)[policy]]


def train_argv(lr: LeRobotEnv, opts: PeersOptions, policy: str, dataset: Path, out: Path, steps: int, *, log_freq: int,
               save_freq: int | None, extra: list[str] = ()) -> list[str]:
    """The lerobot-train command line (``save_freq`` None: no checkpoint, the probe)."""
    save = ["--save_checkpoint=false"] if save_freq is None else [f"--save_freq={save_freq}"]
    return [str(lr.train), f"--dataset.repo_id={REPO_ID}", f"--dataset.root={dataset}", *COMMON_FLAGS,
            f"--policy.type={policy}", *policy_flags(opts, policy), *extra, f"--batch_size={opts.batch()}",
            f"--steps={steps}", f"--log_freq={log_freq}", *save, f"--output_dir={out}", *opts.extra_flags.get(policy, [])]


def parse_train_log(text: str) -> list[dict[str, float]]:
    """Every logged step of a lerobot-train log: {'updt_s', 'data_s', 'loss'} in order (each line is its log interval's mean)."""
    rows = []
    for line in text.splitlines():
        m = STEP_RE.search(line)
        if m:
            loss = LOSS_RE.search(line)
            rows.append({"updt_s": float(m.group(2)), "data_s": float(m.group(3)),
                         "loss": float(loss.group(1)) if loss else float("nan")})
    return rows


def probe_result(log: str, wall_s: float, warmup: int) -> dict[str, float]:
    """Seconds a step (mean update + data time of the logged steps after ``warmup``) and the start-up seconds (the
    process's wall time less that many steps at that rate): the two numbers the plan needs."""
    rows = parse_train_log(log)
    if len(rows) <= warmup:
        raise DataError(f"the probe logged {len(rows)} steps (log_freq=1), expected more than the {warmup} warm-up steps; "
                        "see its log")
    timed = [r["updt_s"] + r["data_s"] for r in rows[warmup:]]
    s_per_step = float(np.mean(timed))
    startup = max(0.0, wall_s - len(rows) * s_per_step)  # imports, dataset, model, and the warm-up steps' extra
    return {"s_per_step": s_per_step, "startup_s": startup, "wall_s": wall_s, "steps": len(rows), "timed_steps": len(timed),
            "s_per_step_p50": float(np.median(timed)), "update_s": float(np.mean([r["updt_s"] for r in rows[warmup:]])),
            "data_s": float(np.mean([r["data_s"] for r in rows[warmup:]]))}


def plan_steps(budget_s: float, probe: dict[str, float], max_steps: int | None = None) -> dict[str, Any]:
    """Optimizer steps that fill ``budget_s`` of wall time: (budget - start-up) / (s/step), at least 1, at most max_steps."""
    s, startup = float(probe["s_per_step"]), float(probe["startup_s"])
    if not s > 0:
        raise DataError(f"probe: {s} seconds a step; expected > 0")
    steps = max(1, int((budget_s - startup) // s))
    capped = max_steps is not None and steps > max_steps
    if capped:
        steps = int(max_steps)
    return {"budget_s": float(budget_s), "steps": steps, "capped_by_max_steps": capped,
            "planned_wall_s": startup + steps * s, "s_per_step": s, "startup_s": startup}


def dp_warmup(steps: int, tiny: bool) -> int:
    """Diffusion Policy's lr warm-up: LeRobot's 500 steps, but at most a tenth of the run (a run of a few hundred steps
    would otherwise never reach its learning rate); 0 for --tiny (the smoke's)."""
    return 0 if tiny else min(DP_WARMUP, steps // 10)


def save_freq(steps: int, s_per_step: float, minutes: float) -> int:
    return max(1, min(steps, int(minutes * 60 // max(s_per_step, 1e-9))))


def checkpoint_steps(ckpt_dir: Path) -> tuple[int | None, list[Path]]:
    """(the step ``last`` points at, the numbered checkpoint folders older than it)."""
    last = ckpt_dir / "last"
    if not last.exists():
        return None, []
    try:
        head = int(Path(os.readlink(last)).name) if last.is_symlink() else int(last.resolve().name)
    except ValueError:
        return None, []
    old = [d for d in ckpt_dir.iterdir() if d.is_dir() and not d.is_symlink() and d.name.isdigit() and int(d.name) < head]
    return head, old


def prune_checkpoints(ckpt_dir: Path) -> None:
    """Keep the newest LeRobot checkpoint only (DP's is 3.3 GB with its optimizer state); one being written is newer
    than ``last`` and stays."""
    for d in checkpoint_steps(ckpt_dir)[1]:
        shutil.rmtree(d, ignore_errors=True)


# ---- markers and wall time ----------------------------------------------------------------------------------------------
class Steps:
    """DIR/.done markers (JSON results of finished steps), DIR/.done/step_seconds.json and the run's wall time."""

    def __init__(self, out: Path, records_wall: bool = True):
        self.out = Path(out)
        self.records_wall = records_wall  # False in worker processes: the main process keeps the run's wall time
        self.done = self.out / ".done"
        self.done.mkdir(parents=True, exist_ok=True)
        self._wall_file = self.done / "wall_seconds"
        self._wall_base = float(self._wall_file.read_text()) if self._wall_file.exists() else 0.0
        self._t0 = time.time()

    def has(self, name: str) -> bool:
        return (self.done / name).exists()

    def get(self, name: str) -> Any:
        return json.loads((self.done / name).read_text() or "null")

    def mark(self, name: str, result: Any, seconds: float | None = None) -> Any:
        atomic_write_text(self.done / name, json.dumps(result, default=str))
        if seconds is not None:
            self.add_seconds({name: seconds})
        self.record_wall()
        return result

    def add_seconds(self, timings: dict[str, float]) -> None:
        f = self.done / "step_seconds.json"
        old = json.loads(f.read_text()) if f.exists() else {}
        old.update(timings)
        atomic_write_text(f, json.dumps(old, indent=2))

    def step(self, name: str, fn: Callable[[], Any]) -> Any:
        if self.has(name):
            _say(f"{name}: done already, skipping")
            return self.get(name)
        _say(f"{name} ...")
        t0 = time.time()
        res = fn()
        self.mark(name, res, time.time() - t0)
        _say(f"{name}: finished in {time.time() - t0:.0f} s")
        return res

    def seconds(self) -> dict[str, float]:
        f = self.done / "step_seconds.json"
        return json.loads(f.read_text()) if f.exists() else {}

    def wall_seconds(self) -> float:
        return self._wall_base + time.time() - self._t0

    def record_wall(self) -> None:
        if self.records_wall:
            atomic_write_text(self._wall_file, str(self.wall_seconds()))


# Options that change what is trained; a re-run with others is refused (policies and budgets may be added: each key has
# its own markers; scheduling fields may change).
EXPERIMENT_FIELDS = ("quickstart", "sizes", "tiny", "batch_size", "probe_steps", "probe_warmup", "max_steps", "train_seconds",
                     "extra_flags")


def check_same_experiment(steps: Steps, opts: PeersOptions) -> None:
    now = {k: (str(Path(v).resolve()) if k == "quickstart" else v) for k, v in asdict(opts).items() if k in EXPERIMENT_FIELDS}
    now = json.loads(json.dumps(now, default=str))
    f = steps.done / "experiment.json"
    if not f.exists():
        atomic_write_text(f, json.dumps(now, indent=2))
        return
    before = json.loads(f.read_text())
    before.setdefault("sizes", "lerobot")  # runs started before --sizes existed trained LeRobot's sizes
    diffs = [f"{k}: {a!r} -> {b!r}" for k, a, b in _dict_diff(before, now)]
    if diffs:
        raise ConfigError(f"--out {steps.out} was started as another experiment ({'; '.join(diffs)}). A re-run resumes the "
                          f"finished steps, so use a new --out, or re-run with the first invocation's options (in {f})")


# ---- subprocess jobs ----------------------------------------------------------------------------------------------------
@dataclass
class Job:
    name: str
    argv: list[str]
    log: Path
    env: dict[str, str]
    on_poll: Callable[[float], None] | None = None  # called with the seconds since the start, every poll
    on_done: Callable[[int, float], None] | None = None  # (exit status, seconds), once it has ended


def run_jobs(jobs: list[Job], parallel: int, poll: float = 2.0) -> None:
    """Run ``jobs`` as subprocesses, ``parallel`` at a time in order, each logging to its ``log`` (appended); raise
    after all have ended if any failed, naming each and the end of its log."""
    queue, running, failed = list(jobs), [], []
    try:
        while queue or running:
            while queue and len(running) < parallel:
                j = queue.pop(0)
                j.log.parent.mkdir(parents=True, exist_ok=True)
                fh = open(j.log, "a")  # noqa: SIM115 (open while the job runs; closed when it ends)
                fh.write(f"\n# {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(j.argv)}\n")
                fh.flush()
                proc = subprocess.Popen(guarded(j.argv), stdout=fh, stderr=subprocess.STDOUT, env=j.env)
                running.append((j, proc, fh, time.time()))
            time.sleep(poll)
            for item in list(running):
                j, proc, fh, t0 = item
                rc = proc.poll()
                if j.on_poll is not None:
                    j.on_poll(time.time() - t0)
                if rc is None:
                    continue
                fh.close()
                running.remove(item)
                if rc == 0 and j.on_done is not None:
                    j.on_done(rc, time.time() - t0)
                elif rc != 0:
                    failed.append(j)
    finally:
        for j, proc, fh, _ in running:  # an exception here (Ctrl-C): the children end with us
            proc.terminate()
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
            fh.close()
    if failed:
        tails = "\n".join(f"--- {j.name} ({j.log}):\n" + "\n".join(_tail(j.log, 15)) for j in failed)
        raise DataError(f"{', '.join(j.name for j in failed)} failed; the ends of their logs:\n{tails}")


def _tail(path: Path, n: int) -> list[str]:
    try:
        lines = [x for x in Path(path).read_text(errors="replace").splitlines() if x.strip()]
    except OSError:
        return []
    return lines[-n:]


# ---- the pipeline -------------------------------------------------------------------------------------------------------
class Peers:
    def __init__(self, opts: PeersOptions):
        self.o = opts
        self.out = opts.out
        self.q = read_quickstart(opts.quickstart)
        self.lr = lerobot_env(opts.lerobot_env)
        self.budget = himem_train_seconds(self.q, opts.train_seconds)
        self.steps = Steps(self.out)
        check_same_experiment(self.steps, opts)
        self.dataset = (self.out / "lerobot").absolute()
        self.keys = [(key_of(p, m), p, m) for m in opts.multipliers for p in opts.policies]

    def versions(self) -> dict[str, Any]:
        code = ("import json, sys, lerobot, torch; print(json.dumps({'lerobot': lerobot.__version__, 'torch': "
                "torch.__version__, 'python': sys.version.split()[0]}))")
        r = subprocess.run([str(self.lr.python), "-c", code], capture_output=True, text=True, env=peer_env(1), check=False)
        if r.returncode != 0:
            raise ConfigError(f"--lerobot-env {self.o.lerobot_env}: importing lerobot and torch failed ({_last(r.stderr)}); "
                              "rebuild it with `make env-lerobot`")
        import torch

        from himem.train.seed import code_version

        return {"peer": json.loads(r.stdout.strip().splitlines()[-1]),
                "main": {"himem": himem.__version__, "torch": torch.__version__, "python": sys.version.split()[0]},
                "code": code_version()}  # recorded once, when the run starts (the `versions` step)

    def export(self) -> dict[str, Any]:
        if (self.dataset / "meta" / "info.json").is_file():  # exported by a run killed before its marker
            return {"root": str(self.dataset), "resumed": True}
        s = export_lerobot(self.q.store, self.dataset, ExportOptions(cameras=tuple(self.q.cameras)), progress=self.o.progress)
        return {"root": str(self.dataset), **{k: s[k] for k in ("episodes", "frames", "tasks", "fps", "cameras",
                                                                "skipped_action_free") if k in s},
                "trimmed_steps": sum((s.get("trimmed_trailing_steps") or {}).values())}

    # -- the probe and the plan --
    def probe(self) -> dict[str, dict]:
        todo = [p for p in self.o.policies if not self.steps.has(f"probe_{p}")]
        if len(todo) < len(self.o.policies):
            _say(f"probe: {', '.join(p for p in self.o.policies if p not in todo)} done already, skipping")
        threads = self.o.threads_per_job()
        jobs = []
        for p in todo:
            d = self.out / "probe" / p
            shutil.rmtree(d, ignore_errors=True)  # lerobot-train refuses an existing output_dir
            log = self.out / "logs" / f"probe_{p}.log"
            log.unlink(missing_ok=True)

            def done(rc, secs, p=p, log=log):
                res = probe_result(log.read_text(errors="replace"), secs, self.o.probe_warmup) | {"threads": threads,
                                                                                               "alongside": todo}
                self.steps.mark(f"probe_{p}", res, secs)
                shutil.rmtree(self.out / "probe" / p, ignore_errors=True)
                _say(f"probe {p}: {res['s_per_step']:.3f} s/step (p50 {res['s_per_step_p50']:.3f}), start-up "
                     f"{res['startup_s']:.0f} s, {threads} thread(s)")

            jobs.append(Job(f"probe_{p}", train_argv(self.lr, self.o, p, self.dataset, d, self.o.probe_steps, log_freq=1,
                                                     save_freq=None), log, peer_env(threads), on_done=done))
        if jobs:
            _say(f"probe: {', '.join(todo)}, {self.o.probe_steps} steps each, {min(self.o.parallel, len(jobs))} at a time ...")
            run_jobs(jobs, self.o.parallel)
        return {p: self.steps.get(f"probe_{p}") for p in self.o.policies}

    def plan(self, probes: dict[str, dict]) -> dict[str, dict]:
        out = {}
        for key, p, m in self.keys:
            def make(p=p, m=m):
                plan = plan_steps(self.budget["seconds"] * m, probes[p], self.o.max_steps)
                return plan | {"policy": p, "multiplier": m,
                               "save_freq": save_freq(plan["steps"], plan["s_per_step"], self.o.checkpoint_minutes)}
            out[key] = self.steps.get(f"plan_{key}") if self.steps.has(f"plan_{key}") else self.steps.mark(f"plan_{key}", make())
        return out

    # -- training --
    def extra_train_flags(self, policy: str, steps: int) -> list[str]:
        return [f"--policy.scheduler_warmup_steps={dp_warmup(steps, self.o.tiny)}"] if policy == "diffusion" else []

    def train(self, plans: dict[str, dict]) -> dict[str, dict]:
        threads = self.o.threads_per_job()
        done = [key for key, _, _ in self.keys if self.steps.has(f"train_{key}")]
        if done:
            _say(f"train: {', '.join(done)} done already, skipping")
        jobs = [self._train_job(key, p, plans[key], threads) for key, p, _ in self.keys if key not in done]
        if jobs:
            _say(f"train: {', '.join(j.name for j in jobs)}, {min(self.o.parallel, len(jobs))} at a time, {threads} "
                 f"thread(s) each ...")
            run_jobs(jobs, self.o.parallel)
        return {key: self.steps.get(f"train_{key}") for key, _, _ in self.keys}

    def _train_job(self, key: str, policy: str, plan: dict, threads: int) -> Job:
        d = self.out / "train" / key
        log = self.out / "logs" / f"train_{key}.log"
        wall_f = self.out / "train" / f"{key}.wall.json"
        wall = json.loads(wall_f.read_text()) if wall_f.exists() else {"segments": []}
        steps = int(plan["steps"])
        argv = full = train_argv(self.lr, self.o, policy, self.dataset, d, steps, log_freq=1,
                                 save_freq=int(plan["save_freq"]), extra=self.extra_train_flags(policy, steps))
        resume_from, _ = checkpoint_steps(d / "checkpoints")
        if resume_from is not None:  # a killed training: LeRobot resumes from its newest checkpoint (data order included)
            prune_checkpoints(d / "checkpoints")
            argv = [str(self.lr.train), "--resume=true",
                    f"--config_path={d / 'checkpoints' / 'last' / 'pretrained_model' / 'train_config.json'}"]
            _say(f"train {key}: resuming from step {resume_from} of {steps}")
        else:  # a fresh start: what earlier segments trained (no checkpoint kept it) is thrown away with their wall time
            wall["segments"] = []
            if d.exists():
                shutil.rmtree(d)  # started, no checkpoint yet: LeRobot refuses an existing output_dir
        wall["segments"].append({"start": time.strftime("%Y-%m-%d %H:%M:%S"), "from_step": resume_from or 0, "seconds": 0.0})
        last_say = [0.0]

        def save_wall(secs: float) -> None:
            wall["segments"][-1]["seconds"] = secs
            atomic_write_text(wall_f, json.dumps(wall, indent=2))

        def poll(secs: float) -> None:
            save_wall(secs)
            prune_checkpoints(d / "checkpoints")
            if self.o.progress and secs - last_say[0] >= 60:
                last_say[0] = secs
                n = len(parse_train_log(log.read_text(errors="replace").split("\n# ")[-1]))
                total = sum(s["seconds"] for s in wall["segments"])
                _say(f"train {key}: ~step {(resume_from or 0) + n} of {steps}, {total / 60:.1f} of "
                     f"{plan['planned_wall_s'] / 60:.1f} planned min")

        def done(rc: int, secs: float) -> None:
            save_wall(secs)
            res = self._train_result(key, policy, plan, d, log, wall, threads) | {"argv": ["lerobot-train", *full[1:]]}
            self.steps.mark(f"train_{key}", res, sum(s["seconds"] for s in wall["segments"]))
            _say(f"train {key}: {res['steps']} steps in {res['actual_wall_s'] / 60:.1f} min (planned "
                 f"{plan['planned_wall_s'] / 60:.1f}), {res['actual_s_per_step'] or float('nan'):.3f} s/step logged")

        return Job(f"train_{key}", argv, log, peer_env(threads), on_poll=poll, on_done=done)

    def _train_result(self, key, policy, plan, d: Path, log: Path, wall: dict, threads: int) -> dict[str, Any]:
        ckpt = d / "checkpoints" / "last" / "pretrained_model"
        if not (ckpt / "model.safetensors").is_file():
            raise DataError(f"train {key}: lerobot-train ended without a checkpoint at {ckpt}; see {log}")
        tc = json.loads((ckpt / "train_config.json").read_text())
        rows = parse_train_log(log.read_text(errors="replace"))
        prune_checkpoints(d / "checkpoints")
        shutil.rmtree(ckpt.parent / "training_state", ignore_errors=True)  # the optimizer state: not needed past the end
        actual = sum(s["seconds"] for s in wall["segments"])
        logged = [r["updt_s"] + r["data_s"] for r in rows]
        return {"policy": policy, "checkpoint": str(ckpt), "steps": int(tc.get("steps", plan["steps"])),
                "planned_steps": plan["steps"], "budget_s": plan["budget_s"], "planned_wall_s": plan["planned_wall_s"],
                "actual_wall_s": actual, "segments": len(wall["segments"]),
                "actual_s_per_step": float(np.mean(logged)) if logged else None,
                "final_loss": rows[-1]["loss"] if rows else None, "threads": threads, "batch_size": tc.get("batch_size"),
                "policy_config": json.loads((ckpt / "config.json").read_text())}

    # -- evaluation --
    def eval_units(self, key: str) -> list[tuple[str, str, str]]:
        """(marker, kind, task): the closed-loop eval of every task, then the cue swap of every memory task."""
        # lazy: the suite needs the sim extra; this module imports without it
        from himem.envs import TASKS

        units = [(f"eval_{t}__{key}", "eval", t) for t in self.q.tasks]
        if self.q.cue_swap_layouts:
            units += [(f"cue_swap_{t}__{key}", "cue_swap", t) for t in self.q.tasks if TASKS[t]["memory"] != "markov"]
        return units

    def evaluate(self, trained: dict[str, dict]) -> None:
        import multiprocessing as mp

        # Diffusion Policy's first: a chunk of it takes seconds, so its units are the longest; ACT's fill the other worker
        order = sorted(self.keys, key=lambda k: k[1] != "diffusion")
        todo = {key: [u for u in self.eval_units(key) if not self.steps.has(u[0])] for key, _, _ in order}
        todo = {k: u for k, u in todo.items() if u}
        if not todo:
            _say("evaluate: every unit done already, skipping")
            return
        args = {k: (self._eval_spec(), k, trained[k]["checkpoint"], u) for k, u in todo.items()}
        n = min(self.o.parallel, len(todo))
        _say(f"evaluate: {', '.join(todo)} ({sum(map(len, todo.values()))} units), {n} at a time, each policy served by "
             "its own server ...")
        if n == 1:
            for a in args.values():
                self._eval_done(_eval_key_job(*a))
            return
        with mp.get_context("spawn").Pool(n, initializer=watch_parent) as pool:
            for job in [pool.apply_async(_eval_key_job, a) for a in args.values()]:
                self._eval_done(job.get())

    def _eval_done(self, timings: dict[str, float]) -> None:
        self.steps.add_seconds(timings)
        self.steps.record_wall()

    def _eval_spec(self) -> dict[str, Any]:
        return {"out": str(self.out), "python": str(self.lr.python), "scripts": str(self.lr.scripts),
                "eval_episodes": self.q.eval_episodes, "cue_swap_layouts": self.q.cue_swap_layouts,
                "image_size": self.q.image_size, "videos": self.q.videos if self.o.videos is None else self.o.videos,
                "progress": self.o.progress}

    # -- latency --
    def latency(self, trained: dict[str, dict]) -> dict[str, Any]:
        stream = self.out / "latency" / "stream.npz"
        self.steps.step("latency_stream", lambda: record_stream(stream, self.q.tasks, self.q.image_size, self.q.cameras,
                                                                  self.o.latency_episodes))
        return self.steps.step("latency", lambda: self._latency(stream, trained))

    def _latency(self, stream: Path, trained: dict[str, dict]) -> dict[str, Any]:
        """himem in this process, then the 1x peers through their adapter in the peer venv: one after the other, nothing
        else running, the same stream and thread count."""
        peers = [(key, trained[key]["checkpoint"]) for key, _, m in self.keys if m == 1] or \
                [(key, trained[key]["checkpoint"]) for key, _, _ in self.keys[:len(self.o.policies)]]
        him = himem_latency(self.q.checkpoint, stream, self.o.latency_threads)
        js = self.out / "latency" / "peers.json"
        argv = [str(self.lr.python), str(self.lr.scripts / "latency.py"), "--obs", str(stream), "--threads",
                str(self.o.latency_threads), "--json", str(js), *[a for k, c in peers for a in ("--policy", f"{k}={c}")]]
        log = self.out / "logs" / "latency.log"
        with open(log, "w") as fh:
            r = subprocess.run(guarded(argv), stdout=fh, stderr=subprocess.STDOUT, env=peer_env(self.o.latency_threads),
                               check=False)
        if r.returncode != 0:
            raise DataError(f"envs/lerobot/latency.py failed (exit {r.returncode}); the end of {log}:\n" + "\n".join(_tail(log, 15)))
        peer = json.loads(js.read_text())
        return latency_summary(him, peer)


def _last(text: str) -> str:
    lines = [x for x in (text or "").splitlines() if x.strip()]
    return lines[-1] if lines else "no output"


# ---- served evaluation (a spawned worker per policy) ---------------------------------------------------------------------
def _eval_key_job(spec: dict[str, Any], key: str, ckpt: str, units: list[tuple[str, str, str]]) -> dict[str, float]:
    """Serve ``ckpt`` with envs/lerobot/serve_policy.py (peer venv, 1 thread) and run ``units`` against it with our
    evaluator, one episode at a time (one session: Diffusion Policy's sampling draws from torch's global generator, so
    two sessions of one server would make each other's episodes irreproducible). Writes each unit's result and marker."""
    # a default-size Diffusion Policy takes seconds to predict a chunk on one CPU core (docs/peers.md has the timings), so
    # the client's default 30 s reply timeout would end a session when two such servers share the cores.
    env = {"OMP_NUM_THREADS": "1", "HIMEM_REPLY_TIMEOUT": str(spec.get("reply_timeout", 600))}
    before = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        return _eval_units(spec, key, ckpt, units)
    finally:  # run in the main process too (--parallel 1)
        for k, v in before.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _eval_units(spec: dict[str, Any], key: str, ckpt: str, units: list[tuple[str, str, str]]) -> dict[str, float]:
    out = Path(spec["out"])
    steps = Steps(out, records_wall=False)
    timings: dict[str, float] = {}
    with PeerServer(Path(spec["python"]), Path(spec["scripts"]), Path(ckpt), out / "logs" / f"serve_{key}.log",
                    out / "serve" / f"{key}.port") as url:
        for name, kind, task in units:
            if steps.has(name):
                continue
            t0 = time.time()
            path = eval_path(out, kind, task, key)
            try:
                r = run_unit(url, kind, task, spec, out / "videos" / f"{task}__{key}")
            except Exception as e:  # noqa: BLE001 (any failure of a unit is named: a pool worker's traceback is lost)
                raise DataError(f"{name}: {type(e).__name__}: {e} ({key} served from {ckpt}; the server's log: "
                                f"{out / 'logs' / f'serve_{key}.log'})") from None

            atomic_write_text(path, json.dumps(r, indent=2, default=str))
            timings[name] = time.time() - t0
            steps.mark(name, str(path))
            _say(f"{name}: {_unit_line(kind, r)} ({timings[name]:.0f} s)")
    return timings


def eval_path(out: Path, kind: str, task: str, key: str) -> Path:
    return Path(out) / "eval" / f"{'' if kind == 'eval' else 'cue_swap_'}{task}__{key}.json"


def run_unit(url: str, kind: str, task: str, spec: dict[str, Any], video_dir: Path) -> dict[str, Any]:
    """One evaluation unit, as the quickstart runs it (``Pipeline.run_unit``): its seeds, episodes and image size."""
    # lazy: the cue swap runs the suite (sim extra); this module imports without it
    from himem.eval.cue_swap import cue_swap

    if kind == "eval":
        return evaluate(url, task, spec["eval_episodes"], workers=1, videos=spec["videos"], video_dir=video_dir,
                        progress=spec["progress"], image_size=spec["image_size"])
    return cue_swap(url, task, layouts=spec["cue_swap_layouts"], image_size=spec["image_size"], progress=spec["progress"])


def _unit_line(kind: str, r: dict) -> str:
    if kind == "eval":
        return f"success {r['successes']}/{r['episodes']}"
    return f"mean success {r['mean_success']:.2f} over cues, {r['multi_cue_layouts']}/{r['layouts']} layouts on more than one cue"


class PeerServer:
    """``envs/lerobot/serve_policy.py --port 0`` in the peer venv for the duration of a ``with`` block (its URL)."""

    def __init__(self, python: Path, scripts: Path, ckpt: Path, log: Path, port_file: Path, threads: int = 1,
                 timeout: float = 600.0):
        self.python, self.scripts, self.ckpt, self.log, self.port_file = python, scripts, ckpt, log, port_file
        self.threads, self.timeout = threads, timeout
        self.proc: subprocess.Popen | None = None

    def __enter__(self) -> str:
        self.port_file.parent.mkdir(parents=True, exist_ok=True)
        self.log.parent.mkdir(parents=True, exist_ok=True)
        self.port_file.unlink(missing_ok=True)
        self._fh = open(self.log, "a")
        self.proc = subprocess.Popen(guarded([str(self.python), str(self.scripts / "serve_policy.py"), "--policy-dir",
                                              str(self.ckpt), "--port", "0", "--port-file", str(self.port_file),
                                              "--threads", str(self.threads)]),
                                     stdout=self._fh, stderr=subprocess.STDOUT, env=peer_env(self.threads))
        t0 = time.time()
        while not (self.port_file.exists() and self.port_file.read_text().strip()):
            if self.proc.poll() is not None or time.time() - t0 > self.timeout:
                self.__exit__(None, None, None)
                raise DataError(f"serve_policy.py did not start serving {self.ckpt}; the end of {self.log}:\n"
                                + "\n".join(_tail(self.log, 15)))
            time.sleep(0.5)
        return f"ws://127.0.0.1:{int(self.port_file.read_text())}"

    def __exit__(self, *exc) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self._fh.close()


# ---- latency: one observation stream, every policy -----------------------------------------------------------------------
def record_stream(path: Path, tasks: list[str], image_size: int, cameras: list[str], episodes: int) -> dict[str, Any]:
    """The scripted expert's observations on ``episodes`` evaluation seeds of every task, as policies receive them:
    ``cam_<camera>`` (N, H, W, 3) uint8, ``proprio`` (N, P), ``instruction`` (N,), ``episode`` (N,) and ``seeds`` (E,)."""
    # lazy: the suite needs the sim extra; this module imports without it
    from himem.envs import make_env

    frames: dict[str, list] = {c: [] for c in cameras}
    proprio, instr, episode, seeds = [], [], [], []
    for task in tasks:
        env = make_env(task, image_size=image_size, cameras=list(cameras))
        try:
            pol = load_policy("expert", env)
            for i in range(episodes):
                seed = EVAL_SEED_START + i
                obs, _ = env.reset(seed=seed)
                pol.reset(seed=seed)
                done = False
                while not done:
                    for c in cameras:
                        frames[c].append(np.asarray(obs["images"][c], np.uint8))
                    proprio.append(np.asarray(obs["proprio"], np.float32))
                    instr.append(str(obs.get("instruction", "")))
                    episode.append(len(seeds))
                    obs, _, term, trunc, _ = env.step(np.asarray(pol.select_action(obs), np.float32))
                    done = term or trunc
                seeds.append(seed)
        finally:
            env.close()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **{f"cam_{c}": np.stack(v) for c, v in frames.items()}, proprio=np.stack(proprio),
             instruction=np.array(instr), episode=np.asarray(episode, np.int64), seeds=np.asarray(seeds, np.int64))
    os.replace(tmp, path)
    return {"path": str(path), "observations": len(episode), "episodes": len(seeds), "tasks": list(tasks)}


def load_stream(path: Path) -> tuple[list[dict], np.ndarray, np.ndarray]:
    """(observations in himem's format, episode index per observation, each episode's seed) of ``record_stream``'s file."""
    z = np.load(path, allow_pickle=False)
    cams = [k[len("cam_"):] for k in z.files if k.startswith("cam_")]
    need = {"proprio", "instruction", "episode", "seeds"}
    if not cams or not need <= set(z.files):
        raise DataError(f"{path}: expected cam_<camera>, proprio, instruction, episode and seeds arrays, got {z.files}")
    obs = [{"images": {c: z[f"cam_{c}"][i] for c in cams}, "proprio": z["proprio"][i], "instruction": str(z["instruction"][i])}
           for i in range(len(z["proprio"]))]
    return obs, z["episode"], z["seeds"]


def step_stats(ms: list[float]) -> dict[str, float]:
    if not ms:
        return {"n": 0}
    a = np.asarray(ms, float)
    return {"n": int(a.size), "mean": float(a.mean()), "p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)),
            "max": float(a.max())}


def himem_latency(ckpt: Path, stream: Path, threads: int) -> dict[str, Any]:
    """``HiMemPolicy.select_action`` on the stream, in this process with ``threads`` torch threads (restored after)."""
    import torch

    # lazy: torch; the spawned evaluation workers import this module and drive served policies without it
    from himem.policies.himem_policy import HiMemPolicy

    obs, episode, seeds = load_stream(stream)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        pol = HiMemPolicy.from_pretrained(ckpt)
        pol.reset(seed=int(seeds[0]))
        pol.select_action(obs[0])  # warm-up
        ms, model_ms, queue_ms, current = [], [], [], None
        for o, e in zip(obs, episode, strict=True):
            if e != current:
                current = e
                pol.reset(seed=int(seeds[int(e)]))
            t = pol.t
            t0 = time.perf_counter()
            pol.select_action(o)
            dt = (time.perf_counter() - t0) * 1e3
            ms.append(dt)
            (model_ms if pol.t > t else queue_ms).append(dt)
        params = sum(p.numel() for p in pol.model.parameters())
    finally:
        torch.set_num_threads(before)
    return {"all": step_stats(ms), "model_steps": step_stats(model_ms), "queue_steps": step_stats(queue_ms),
            "params": int(params), "checkpoint": str(ckpt), "torch": torch.__version__}


def latency_summary(himem: dict[str, Any], peer: dict[str, Any]) -> dict[str, Any]:
    """{threads, observations, policies: {name: {mean_ms, p50_ms, p95_ms, ...}}, ratio: {'<peer>/himem': mean ratio}}."""
    pols = {"himem": himem, **peer["policies"]}

    def row(r):
        a = r["all"]
        return {"mean_ms": a.get("mean"), "p50_ms": a.get("p50"), "p95_ms": a.get("p95"), "max_ms": a.get("max"),
                "steps": a.get("n"), "model_steps": r["model_steps"].get("n", 0),
                "model_step_mean_ms": r["model_steps"].get("mean"), "params": r.get("params")}

    rows = {k: row(v) for k, v in pols.items()}
    base = rows["himem"]["mean_ms"]
    ratio = {f"{k}/himem": (v["mean_ms"] / base if base else None) for k, v in rows.items() if k != "himem"}
    ratio_p50 = {f"{k}/himem": (v["p50_ms"] / rows["himem"]["p50_ms"] if rows["himem"]["p50_ms"] else None)
                 for k, v in rows.items() if k != "himem"}
    return {"threads": peer.get("threads"), "observations": peer.get("observations"), "episodes": peer.get("episodes"),
            "policies": rows, "ratio_mean": ratio, "ratio_p50": ratio_p50,
            "note": "per select_action call on the same recorded stream (the scripted expert on the eval seeds), in-process, "
                    "one after the other; peers through serve_policy.py's adapter (LeRobot's predict_action)"}


# ---- results and report --------------------------------------------------------------------------------------------------
CUE_KEYS = ("layouts", "multi_cue_layouts", "mean_success", "cue_blind_bound")


def assemble_results(q: dict[str, Any], tasks: list[str], keys: list[str], evals: dict[str, dict[str, dict]],
                     swaps: dict[str, dict[str, dict]], extra: dict[str, Any]) -> dict[str, Any]:
    """The quickstart's results shape: ``tasks.<task>.{memory, episodes, demonstrations, success, ci95, mean_length,
    latency_ms, cue_swap}`` keyed by QUICKSTART_KEYS (copied from QDIR's results ``q`` where it evaluated them) and the
    peer ``keys`` (``evals[key][task]``: a ``himem.eval.evaluate`` result; ``swaps[key][task]``: a cue-swap result);
    ``extra`` (budgets, latency, wall_seconds, config, ...) is merged at the top level."""
    out: dict[str, Any] = {"tasks": {}}
    for t in tasks:
        qt = q["tasks"][t]
        n = int(qt["episodes"])
        row: dict[str, Any] = {"memory": qt.get("memory"), "episodes": n, "demonstrations": qt.get("demonstrations"),
                               "success": {}, "ci95": {}, "mean_length": {}, "latency_ms": {}}
        for v in QUICKSTART_KEYS:
            if v not in qt["success"]:
                continue
            s = float(qt["success"][v])
            row["success"][v] = s
            ci = (qt.get("ci95") or {}).get(v)
            row["ci95"][v] = list(ci) if ci else list(wilson_interval(round(s * n), n))
            row["mean_length"][v] = (qt.get("mean_length") or {}).get(v)
            row["latency_ms"][v] = (qt.get("latency_ms") or {}).get(v)
        for k in keys:
            r = evals[k][t]
            if int(r["episodes"]) != n:
                raise DataError(f"eval of {k} on {t}: {r['episodes']} episodes, the quickstart's {n}; delete DIR/eval/{t}__{k}.json "
                                f"and DIR/.done/eval_{t}__{k} and re-run")
            row["success"][k] = float(r["success_rate"])
            row["ci95"][k] = list(r["ci95"])
            row["mean_length"][k] = r.get("mean_length")
            row["latency_ms"][k] = (r.get("latency_ms") or {}).get("mean")
        cs = {v: {c: x[c] for c in CUE_KEYS} for v, x in (qt.get("cue_swap") or {}).items() if v in QUICKSTART_KEYS}
        cs.update({k: {c: swaps[k][t][c] for c in CUE_KEYS} for k in keys if t in swaps.get(k, {})})
        if cs:
            row["cue_swap"] = cs
        out["tasks"][t] = row
    out.update(extra)
    return out


def name_of(key: str) -> str:
    base, _, mult = key.partition("_")
    if key in NAMES:
        return NAMES[key]
    if base in NAMES and mult.endswith("x"):
        return f"{NAMES[base]} ({mult})"
    return key


def budgets_table(budgets: dict[str, Any]) -> str:
    rows = ["| policy | budget | s/step (probe) | start-up | planned steps | planned wall | actual wall | actual s/step | final loss |",
            "|---|---|---|---|---|---|---|---|---|"]
    for k, b in budgets["runs"].items():
        loss = b.get("final_loss")
        rows.append(f"| {name_of(k)} | {b['multiplier']:g}x = {b['budget_s'] / 60:.1f} min | {b['s_per_step']:.2f} s | "
                    f"{b['startup_s']:.0f} s | {b['planned_steps']} | {b['planned_wall_s'] / 60:.1f} min | "
                    f"{b['actual_wall_s'] / 60:.1f} min | {b['actual_s_per_step'] or float('nan'):.2f} s | "
                    f"{'-' if loss is None else f'{loss:.3f}'} |")
    return "\n".join(rows)


def latency_table(lat: dict[str, Any]) -> str:
    rows = ["| policy | params | mean | p50 | p95 | steps that run the model (mean) | mean / HiMem-WAM's |",
            "|---|---|---|---|---|---|---|"]
    for k, r in lat["policies"].items():
        ratio = 1.0 if k == "himem" else lat["ratio_mean"].get(f"{k}/himem")
        params = f"{r['params'] / 1e6:.1f}M" if r.get("params") else "-"
        model = f"{r['model_steps']} ({r['model_step_mean_ms']:.1f} ms)" if r.get("model_step_mean_ms") is not None else "-"
        rows.append(f"| {name_of(k)} | {params} | {r['mean_ms']:.2f} ms | {r['p50_ms']:.2f} ms | {r['p95_ms']:.2f} ms | "
                    f"{model} | {'-' if ratio is None else f'{ratio:.2f}x'} |")
    return "\n".join(rows)


def sizes_name(peers: dict[str, Any]) -> str:
    """The report's words for a run's peer sizes (its recorded options; runs from before --sizes trained LeRobot's)."""
    return "the smoke's tiny configurations (`--tiny`)" if peers.get("tiny") else SIZE_NAMES[peers.get("sizes", "lerobot")]


def write_report(out: Path, results: dict[str, Any]) -> Path:
    names = {k: name_of(k) for t in results["tasks"].values() for k in t["success"]}
    b = results["budgets"]
    first = next(iter(results["tasks"].values()))
    lines = ["# Peers: LeRobot's ACT and Diffusion Policy beside HiMem-WAM", "",
             (f"Quickstart run `{results['config']['quickstart']['dir']}`: {first['episodes']} evaluation episodes per task "
              "and policy on its seeds (from 1,000,000), 95% Wilson intervals in brackets. HiMem-WAM and its ablations are "
              "the quickstart's own numbers; the peers were trained by `lerobot-train` on the same demonstrations, served by "
              "`envs/lerobot/serve_policy.py` and evaluated by the same evaluator."), "",
             (f"Peer sizes: {sizes_name(results['config'].get('peers', {}))} "
              "(every lerobot-train flag is in results.json, `config.lerobot`)."), "",
             "## Closed-loop success", "", results_table(results, names), ""]
    cs = cue_swap_table(results, names)
    if cs:
        lines += ["## Cue swap", "", ("Every layout once per cue value, all else equal; a policy that ignores the cue stays "
                                      "at or below the cue-blind bound. Cells: mean success over layouts and cues (layouts "
                                      "solved for more than one cue)."), "", cs, ""]
    lines += ["## Budgets", "", (f"HiMem-WAM's training: {b['himem_train_s'] / 60:.1f} min ({b['himem_source']}). Each peer "
                                 f"trains for a multiple of it: steps = (budget - start-up) / (s/step of a "
                                 f"{b['probe_steps']}-step probe, its first {b['probe_warmup']} left out), "
                                 f"{b['parallel']} trainings at a time, {b['threads']} torch thread(s) each."), "",
              budgets_table(b), ""]
    if results.get("latency"):
        lat = results["latency"]
        lines += ["## Inference latency", "", (f"`select_action` per control step on one recorded stream ({lat['observations']} "
                                               f"observations: the scripted expert on {lat['episodes']} evaluation "
                                               f"episode(s)), in-process, {lat['threads']} torch thread(s), one policy after "
                                               "the other on this CPU."), "", latency_table(lat), ""]
    lines += [f"Wall time of this command: {results['wall_seconds'] / 60:.1f} min.", ""]
    path = Path(out) / "report.md"
    atomic_write_text(path, "\n".join(lines))
    return path


def run(opts: PeersOptions) -> Path:
    p = Peers(opts)
    _say(f"himem's training time {p.budget['seconds'] / 60:.1f} min ({p.budget['source']}); budgets "
         f"{', '.join(f'{m:g}x' for m in opts.multipliers)}; policies {', '.join(opts.policies)}")
    versions = p.steps.step("versions", p.versions)
    p.steps.step("export", p.export)
    probes = p.probe()
    plans = p.plan(probes)
    for key, plan in plans.items():
        _say(f"plan {key}: {plan['steps']} steps x {plan['s_per_step']:.2f} s + {plan['startup_s']:.0f} s start-up = "
             f"{plan['planned_wall_s'] / 60:.1f} of {plan['budget_s'] / 60:.1f} min")
    trained = p.train(plans)
    p.evaluate(trained)
    latency = p.latency(trained)

    keys = [k for k, _, _ in p.keys]
    evals = {k: {t: json.loads(eval_path(p.out, "eval", t, k).read_text()) for t in p.q.tasks} for k in keys}
    swaps = {k: {u[2]: json.loads(eval_path(p.out, "cue_swap", u[2], k).read_text()) for u in p.eval_units(k)
                 if u[1] == "cue_swap"} for k in keys}
    runs = {k: {"policy": pol, "multiplier": m, "budget_s": plans[k]["budget_s"], "s_per_step": plans[k]["s_per_step"],
                "startup_s": plans[k]["startup_s"], "planned_steps": plans[k]["steps"],
                "capped_by_max_steps": plans[k]["capped_by_max_steps"], "planned_wall_s": plans[k]["planned_wall_s"],
                **{x: trained[k][x] for x in ("steps", "actual_wall_s", "actual_s_per_step", "final_loss", "segments")}}
            for k, pol, m in p.keys}
    budgets = {"himem_train_s": p.budget["seconds"], "himem_source": p.budget["source"], "himem_stages_s": p.budget["stages"],
               "multipliers": list(opts.multipliers), "probe_steps": opts.probe_steps, "probe_warmup": opts.probe_warmup,
               "parallel": opts.parallel, "threads": opts.threads_per_job(), "probes": probes, "runs": runs}
    config = {"quickstart": {"dir": str(p.q.dir.resolve()), "options": p.q.results["quickstart"], "config": p.q.results["config"],
                             "wall_seconds": p.q.results.get("wall_seconds")},
              "peers": json.loads(json.dumps(asdict(opts), default=str)),
              "lerobot": {"dataset": str(p.dataset), "repo_id": REPO_ID, "common_flags": list(COMMON_FLAGS),
                          "policy_flags": {pol: policy_flags(opts, pol) for pol in opts.policies},
                          "extra_flags": opts.extra_flags, "batch_size": opts.batch(),
                          "argv": {k: trained[k]["argv"] for k in keys},
                          "policy_configs": {k: trained[k]["policy_config"] for k in keys}},
              "eval": {"episodes": p.q.eval_episodes, "cue_swap_layouts": p.q.cue_swap_layouts, "image_size": p.q.image_size,
                       "cameras": p.q.cameras, "seed_start": 1_000_000, "workers_per_policy": 1, "server_threads": 1},
              "versions": versions}
    results = assemble_results(p.q.results, p.q.tasks, keys, evals, swaps, {
        "budgets": budgets, "latency": latency, "wall_seconds": p.steps.wall_seconds(), "step_seconds": p.steps.seconds(),
        "config": config})
    atomic_write_text(p.out / "results.json", json.dumps(results, indent=2, default=str))
    report = write_report(p.out, results)
    p.steps.record_wall()
    if opts.publish:
        dest = publish(p.out / "results.json", opts.sizes)
        _say(f"published {dest}")
    _say(f"report: {report}")
    return report


def publish(results: Path, sizes: str = "lerobot") -> Path:
    """Copy a finished run's results.json to the repository's benchmarks/results/peers.json (peers_cpu.json for
    --sizes cpu, so that both tables stay)."""
    name = "peers.json" if sizes == "lerobot" else f"peers_{sizes}.json"
    dest = envs_lerobot().parents[1] / "benchmarks" / "results" / name
    atomic_write_text(dest, Path(results).read_text())
    return dest
