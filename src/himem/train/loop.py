"""The training loop shared by all three stages.

A stage hands the loop a module whose ``forward(batch) -> (loss, metrics)``, a dataset of dict
items, and a ``TrainConfig``; the loop does the rest: AdamW with linear warmup and cosine decay,
gradient accumulation and clipping, bf16 autocast on CUDA, DDP/FSDP under ``torchrun``, a
resumable seeded data order, TensorBoard scalars, a tqdm bar, and atomic checkpoints.

A module may carry state from one batch to the next (Stage III's bank per batch row,
``memory.carry_across_windows``): ``carry_state() -> dict[str, Tensor]`` and ``load_carry_state(tensors)``. The
checkpoints keep every rank's carried state (``carry.safetensors``), so a resume goes on with it.

Resuming restores weights, optimizer, schedule, RNG states and the data position, so a run killed
after step n and resumed produces the same losses as one that never stopped. It starts from the newest intact
checkpoint and refuses one whose config, seed or data differ from this run's unless the caller accepts the
changes (``himem.train.resume``); weights of another shape are a named error, not load_state_dict's.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset, default_collate

from himem.config.train import TrainConfig
from himem.data.sampler import EpochBatches
from himem.errors import ConfigError, HimemError
from himem.train import checkpoint as ckpt
from himem.train import resume as rs


# ---- distributed -----------------------------------------------------------------------------
def dist_info() -> tuple[int, int, int]:
    """(rank, world_size, local_rank); (0, 1, 0) outside torchrun."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0"))
    return 0, 1, 0


def maybe_init_distributed(device: str) -> tuple[int, int, int]:
    """Initialise the process group when launched by torchrun (WORLD_SIZE > 1)."""
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device == "cuda" else "gloo")
    return dist_info()


def resolve_device(name: str) -> str:
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("train.device: 'cuda' requested but no CUDA device is available; use train.device=cpu or auto")
    return name


# ---- data order ------------------------------------------------------------------------------
class ResumableBatches(EpochBatches):
    """Endless seeded batches of indices: epoch e's order is a permutation seeded by (seed, e),
    sharded across ranks; the position (epoch, batch) is saved in checkpoints."""

    def __init__(self, n: int, batch_size: int, seed: int, rank: int = 0, world: int = 1, epoch: int = 0, offset: int = 0,
                 lengths: list[int] | None = None, group: int = 0):
        self.n, self.bs, self.seed, self.rank, self.world = n, batch_size, seed, rank, world
        self.epoch, self.offset = epoch, offset
        # length grouping: each run of `group` batches of the permutation is sorted by item length (longest first)
        # and re-cut, then the batch order is shuffled; deterministic in (seed, epoch), so resume stays exact
        self.lengths, self.group = (list(lengths) if lengths is not None else None), int(group)
        if self.lengths is not None and len(self.lengths) != n:
            raise ValueError(f"ResumableBatches: {len(self.lengths)} lengths for {n} items")

    def batches_per_epoch(self) -> int:
        local = self.n // self.world
        return max(1, local // self.bs)

    def _epoch_batches(self, epoch: int) -> list[list[int]]:
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
        perm = torch.randperm(self.n, generator=g).tolist()
        local = perm[self.rank :: self.world][: max(1, self.n // self.world)]
        nb = self.batches_per_epoch()
        bs = min(self.bs, len(local))
        local = local[: nb * bs]
        if self.lengths is not None and self.group > 0:
            span = bs * self.group
            local = [i for g0 in range(0, len(local), span)
                     for i in sorted(local[g0 : g0 + span], key=lambda i: -self.lengths[i])]
            batches = [local[b * bs : (b + 1) * bs] for b in range(nb)]
            order = torch.randperm(nb, generator=g).tolist()
            return [batches[o] for o in order]
        return [local[b * bs : (b + 1) * bs] for b in range(nb)]



def lr_factor(step: int, cfg: TrainConfig) -> float:
    """Linear warmup to 1, then cosine decay to cfg.min_lr_ratio at cfg.steps."""
    if cfg.warmup_steps > 0 and step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    span = max(1, cfg.steps - cfg.warmup_steps)
    prog = min(1.0, (step - cfg.warmup_steps) / span)
    return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * prog))


def _to_device(batch: Any, device: str) -> Any:
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: _to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(_to_device(v, device) for v in batch)
    return batch


def _scalar(v: Any) -> float:
    return float(v.detach().float().mean().item()) if isinstance(v, torch.Tensor) else float(v)


class Trainer:
    def __init__(
        self,
        model: torch.nn.Module,
        dataset: Dataset,
        cfg: TrainConfig,
        run_dir: str | os.PathLike,
        full_config: dict[str, Any],
        norm_stats: dict[str, Any] | None = None,
        seed: int = 0,
        collate_fn: Callable | None = None,
        extra_artifacts: dict[str, dict[str, torch.Tensor]] | Callable[[], dict[str, dict[str, torch.Tensor]]] | None = None,
        progress: bool = True,
        desc: str = "train",
        inputs: dict[str, Any] | None = None,
        resume_rules: rs.ResumeRules | None = None,
        batch_order: Callable[..., Any] | None = None,
        batch_transform: Callable[..., dict] | None = None,
    ):
        # inputs: what the data is (store fingerprint, episode lists), recorded so a resume can refuse other data;
        # resume_rules: which config sections a resume must find unchanged (himem.train.resume);
        # batch_order(batch_size=, seed=, rank=, world=): the batches of item indices in place of ResumableBatches (an
        # endless iterable with the same saved position, .epoch and .offset; e.g. himem.data.sampler.StreamBatches);
        # batch_transform(batch, step=, micro=, rank=): applied to every training batch before the model sees it, its
        # randomness keyed by those (himem.data.augment.batch_transform), so a resumed run draws what an uninterrupted one does
        self.batch_transform = batch_transform
        self.inputs, self.resume_rules = dict(inputs or {}), resume_rules or rs.ResumeRules()
        self.cfg, self.run_dir, self.seed = cfg, Path(run_dir), seed
        self.full_config, self.norm_stats = full_config, norm_stats
        self.dataset, self.collate_fn = dataset, collate_fn or default_collate
        self.extra_artifacts, self.progress, self.desc = extra_artifacts, progress, desc
        self.device = resolve_device(cfg.device)
        self.rank, self.world, self.local_rank = maybe_init_distributed(self.device)
        if self.device == "cuda":
            self.device = f"cuda:{self.local_rank}"
            torch.cuda.set_device(self.local_rank)
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        if self.device == "cpu":
            # Small models drift into denormal floats as their losses fall; x86 CPUs then run 10-30x slower.
            torch.set_flush_denormal(True)
        self.module = model.to(self.device)  # unwrapped module: weights are saved from here
        self.model = self._wrap(self.module)
        decay = [p for n, p in self.module.named_parameters() if p.requires_grad and p.ndim >= 2]
        no_decay = [p for n, p in self.module.named_parameters() if p.requires_grad and p.ndim < 2]
        self.param_names = [n for n, p in self.module.named_parameters() if p.requires_grad and p.ndim >= 2] + [
            n for n, p in self.module.named_parameters() if p.requires_grad and p.ndim < 2
        ]
        self.opt = torch.optim.AdamW(
            [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
            lr=cfg.lr, betas=tuple(cfg.betas),
        )
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, lambda s: lr_factor(s, cfg))
        self.step = 0
        lengths = dataset.item_lengths() if cfg.group_by_length and hasattr(dataset, "item_lengths") else None
        if batch_order is not None:
            self.batches = batch_order(batch_size=cfg.batch_size, seed=seed, rank=self.rank, world=self.world)
        else:
            self.batches = ResumableBatches(len(dataset), cfg.batch_size, seed, self.rank, self.world,
                                            lengths=lengths, group=cfg.group_by_length)
        self.history: list[dict[str, float]] = []  # per optimizer step: loss + metrics (rank 0)

    def _wrap(self, module: torch.nn.Module) -> torch.nn.Module:
        if self.world == 1:
            return module
        if self.cfg.distributed == "fsdp":
            from torch.distributed.fsdp import FullyShardedDataParallel as FSDP

            return FSDP(module, use_orig_params=True)
        from torch.nn.parallel import DistributedDataParallel as DDP

        ids = [self.local_rank] if self.device.startswith("cuda") else None
        return DDP(module, device_ids=ids, find_unused_parameters=True)

    # ---- state -----------------------------------------------------------------------------
    def _model_state(self) -> dict[str, torch.Tensor]:
        if self.world > 1 and self.cfg.distributed == "fsdp":
            from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

            return get_model_state_dict(self.model, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
        return self.module.state_dict()

    def _optim_tensors(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        if self.world > 1 and self.cfg.distributed == "fsdp":
            from torch.distributed.checkpoint.state_dict import StateDictOptions, get_optimizer_state_dict

            sd = get_optimizer_state_dict(self.model, self.opt, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
            tensors = {f"{name}.{k}": (v if isinstance(v, torch.Tensor) else torch.tensor(v)) for name, st in sd["state"].items() for k, v in st.items()}
            return tensors, {"param_groups": sd["param_groups"], "keyed_by": "fqn"}
        sd = self.opt.state_dict()
        tensors = {}
        for idx, st in sd["state"].items():
            for k, v in st.items():
                tensors[f"{self.param_names[idx]}.{k}"] = v if isinstance(v, torch.Tensor) else torch.tensor(v)
        groups = [{k: v for k, v in g.items() if k != "params"} for g in sd["param_groups"]]
        return tensors, {"param_groups": groups, "keyed_by": "name"}

    def _load_optim(self, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
        if self.world > 1 and self.cfg.distributed == "fsdp":
            from torch.distributed.checkpoint.state_dict import StateDictOptions, set_optimizer_state_dict

            state: dict[str, dict[str, torch.Tensor]] = {}
            for key, v in tensors.items():
                name, k = key.rsplit(".", 1)
                state.setdefault(name, {})[k] = v
            set_optimizer_state_dict(self.model, self.opt, {"state": state, "param_groups": meta["param_groups"]},
                                     options=StateDictOptions(full_state_dict=True))
            return
        sd = self.opt.state_dict()
        name_to_idx = {n: i for i, n in enumerate(self.param_names)}
        state: dict[int, dict[str, torch.Tensor]] = {}
        for key, v in tensors.items():
            name, k = key.rsplit(".", 1)
            state.setdefault(name_to_idx[name], {})[k] = v
        for g, saved in zip(sd["param_groups"], meta["param_groups"]):
            g.update(saved)
        self.opt.load_state_dict({"state": state, "param_groups": sd["param_groups"]})

    def _carry_tensors(self) -> dict[str, torch.Tensor]:
        """Every rank's ``module.carry_state()``, keyed ``rank<r>.<name>`` (collective: every rank calls it)."""
        get = getattr(self.module, "carry_state", None)
        if get is None:  # (the same module on every rank: none of them carries anything)
            return {}
        own = {k: v.detach().cpu() for k, v in get().items()}
        per_rank = [own]
        if self.world > 1:
            per_rank = [None] * self.world
            dist.all_gather_object(per_rank, own)
        return {f"rank{r}.{k}": v.contiguous() for r, st in enumerate(per_rank) for k, v in st.items()}

    def save(self) -> Path | None:
        tensors, optim_meta = self._optim_tensors()  # collective under FSDP: every rank calls it
        model_state = self._model_state()
        carry = self._carry_tensors()
        path = None
        if self.rank == 0:
            rng = {"torch": torch.get_rng_state()}
            if torch.cuda.is_available():
                rng["cuda"] = torch.cuda.get_rng_state()
            np_state = np.random.get_state()
            train_state = {
                "step": self.step,
                "epoch": self.batches.epoch,
                "offset": self.batches.offset,
                "optim": optim_meta,
                "sched_last_epoch": self.sched.last_epoch,
                "numpy_rng": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])],
                "python_rng": json.loads(json.dumps(random.getstate(), default=list)),
                "world_size": self.world,
                "seed": self.seed,
                "train": dataclasses.asdict(self.cfg),  # the effective TrainConfig, compared on resume
                "inputs": self.inputs,
            }
            arts = self.extra_artifacts() if callable(self.extra_artifacts) else self.extra_artifacts
            if carry:
                arts = {**(arts or {}), "carry": carry}
            config = dict(self.full_config)
            config["_checkpoint"] = {"step": self.step, "himem_version": __import__("himem").__version__}
            path = ckpt.write_checkpoint(self.run_dir, self.step, model_state, config, self.norm_stats, tensors, rng,
                                         train_state, artifacts=arts, keep_last=self.cfg.keep_last)
        if self.world > 1:
            dist.barrier()
        return path

    def load(self, point: rs.ResumePoint | Path) -> None:
        """Restore weights, optimizer, schedule, data position and RNG states from a checkpoint."""
        if not isinstance(point, rs.ResumePoint):
            point = rs.read(point)
        path, ts = point.path, point.train_state
        state = ckpt.load_safetensors(path / "model.safetensors")
        if self.world > 1 and self.cfg.distributed == "fsdp":
            from torch.distributed.checkpoint.state_dict import StateDictOptions, set_model_state_dict

            set_model_state_dict(self.model, state, options=StateDictOptions(full_state_dict=True))
        else:
            rs.check_state(self.module.state_dict(), state, point, self.full_config, self.desc)  # shapes: a named error
            self.module.load_state_dict(state)
        self._load_optim(ckpt.load_safetensors(path / "optimizer.safetensors"), ts["optim"])
        self.sched.last_epoch = ts["sched_last_epoch"]
        # hyper-parameters come from this run's config (the saved ones differ only in a resume that accepted changes)
        for i, (g, base) in enumerate(zip(self.opt.param_groups, self.sched.base_lrs)):
            g["lr"], g["initial_lr"], g["betas"] = base * lr_factor(self.sched.last_epoch, self.cfg), base, tuple(self.cfg.betas)
            g["weight_decay"] = self.cfg.weight_decay if i == 0 else 0.0
        self.step = ts["step"]
        self.batches.epoch, self.batches.offset = ts["epoch"], ts["offset"]
        if hasattr(self.module, "load_carry_state"):  # this rank's carried state ({}: none was saved, start afresh)
            f, own = path / "carry.safetensors", f"rank{self.rank}."
            carry = ckpt.load_safetensors(f) if f.exists() else {}
            self.module.load_carry_state({k[len(own):]: v for k, v in carry.items() if k.startswith(own)})
        rng = ckpt.load_safetensors(path / "rng.safetensors")
        torch.set_rng_state(rng["torch"])
        if "cuda" in rng and torch.cuda.is_available():
            torch.cuda.set_rng_state(rng["cuda"])
        n = ts["numpy_rng"]
        np.random.set_state((n[0], np.asarray(n[1], dtype=np.uint32), n[2], n[3], n[4]))
        p = ts["python_rng"]
        random.setstate((p[0], tuple(p[1]), p[2]))

    def resume_point(self, allow_changes: bool = False) -> rs.ResumePoint | None:
        """The newest intact checkpoint of this run, checked against this Trainer's config, seed, ranks, inputs
        and norm stats (``himem.train.resume.open_resume``); None when there is none yet."""
        return rs.open_resume(self.run_dir, config=self.full_config, train=self.cfg, rules=self.resume_rules, seed=self.seed,
                              world=self.world, inputs=self.inputs, norm_stats=self.norm_stats,
                              allow_changes=allow_changes, desc=self.desc)

    def close(self) -> None:
        """Release the distributed wrapper (call before ``dist.destroy_process_group()``)."""
        import gc

        self.model = self.module
        gc.collect()

    # ---- loop ------------------------------------------------------------------------------
    def fit(self, resume: bool | rs.ResumePoint = False, stop_at: int | None = None, allow_changes: bool = False) -> Path:
        """Train to ``cfg.steps`` (resuming from the newest intact checkpoint if ``resume``).

        ``resume`` may be a ResumePoint a stage already checked (it chose its data from it); ``True`` checks
        here and refuses a checkpoint this run differs from unless ``allow_changes``. ``stop_at`` stops early
        after that step with a checkpoint, as an interruption would; Ctrl-C also writes a checkpoint before
        exiting, so ``--resume`` loses nothing.
        """
        cfg = self.cfg
        point = resume if isinstance(resume, rs.ResumePoint) else self.resume_point(allow_changes) if resume else None
        if point is not None:
            self.load(point)
        if self.step >= cfg.steps:
            return point.path if point is not None else ckpt.latest_checkpoint(self.run_dir)
        # A private generator: creating the iterator must not draw from the global RNG (resume exactness).
        loader = DataLoader(self.dataset, batch_sampler=self.batches, num_workers=0, collate_fn=self.collate_fn,
                            generator=torch.Generator().manual_seed(self.seed))
        it = iter(loader)
        writer = None
        if self.rank == 0:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(str(self.run_dir / "tb"), purge_step=self.step)
        bar = None
        if self.rank == 0 and self.progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=cfg.steps, initial=self.step, desc=self.desc, dynamic_ncols=True, leave=True)
        use_amp = self.device.startswith("cuda") and cfg.amp
        self.model.train()
        t0 = time.time()
        start_step = self.step
        end = cfg.steps if stop_at is None else min(cfg.steps, stop_at)
        try:
            last_path = self._run(it, writer, bar, use_amp, end, t0, start_step)
        except KeyboardInterrupt:
            if self.step > start_step:
                self.save()
            raise
        finally:
            if bar is not None:
                bar.close()
            if writer is not None:
                writer.close()
        return last_path or ckpt.latest_checkpoint(self.run_dir)

    def _run(self, it, writer, bar, use_amp: bool, end: int, t0: float, start_step: int) -> Path | None:
        cfg, last_path = self.cfg, None
        while self.step < end:
            if hasattr(self.module, "on_step"):
                self.module.on_step(self.step)
            metrics_acc: dict[str, float] = {}
            loss_acc = 0.0
            for micro in range(cfg.grad_accum):
                batch = _to_device(next(it), self.device)
                if self.batch_transform is not None:
                    batch = self.batch_transform(batch, step=self.step, micro=micro, rank=self.rank)
                sync_ctx = self.model.no_sync() if (self.world > 1 and micro < cfg.grad_accum - 1 and hasattr(self.model, "no_sync")) else _null()
                with sync_ctx:
                    with torch.autocast("cuda", dtype=torch.bfloat16, enabled=use_amp):
                        loss, metrics = self.model(batch)
                    (loss / cfg.grad_accum).backward()
                loss_acc += float(loss.detach()) / cfg.grad_accum
                for k, v in metrics.items():
                    metrics_acc[k] = metrics_acc.get(k, 0.0) + _scalar(v) / cfg.grad_accum
            if not math.isfinite(loss_acc):
                raise HimemError(f"{self.desc}: loss is {loss_acc} at step {self.step}; lower train.lr or check the data for NaNs")
            gnorm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip if cfg.grad_clip > 0 else float("inf"))
            self.opt.step()
            self.sched.step()
            self.opt.zero_grad(set_to_none=True)
            self.step += 1
            rec = {"step": self.step, "loss": loss_acc, "lr": self.opt.param_groups[0]["lr"], "grad_norm": float(gnorm), **metrics_acc}
            if self.rank == 0:
                self.history.append(rec)
                if writer is not None and (self.step % cfg.log_every == 0 or self.step == cfg.steps):
                    for k, v in rec.items():
                        if k != "step":
                            writer.add_scalar(f"{self.desc}/{k}", v, self.step)
                if bar is not None:
                    sps = (self.step - start_step) / max(1e-9, time.time() - t0)
                    bar.set_postfix(loss=f"{loss_acc:.4f}", it_s=f"{sps:.2f}")
                    bar.update(1)
            if self.step % cfg.save_every == 0 or self.step == end:
                last_path = self.save()
        return last_path


class _null:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False
