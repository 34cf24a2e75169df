"""Optimisation section, one instance per stage (``train1``, ``train2``, ``train3``)."""

from __future__ import annotations

from dataclasses import dataclass

from himem.config.base import check


@dataclass
class TrainConfig:
    steps: int = 1000  # optimizer steps
    batch_size: int = 32  # per-rank batch size (global = batch_size * world_size * grad_accum)
    grad_accum: int = 1  # micro-batches accumulated per optimizer step
    lr: float = 3e-4  # peak learning rate (AdamW)
    weight_decay: float = 0.01  # AdamW decoupled weight decay
    betas: tuple[float, float] = (0.9, 0.95)  # AdamW betas
    warmup_steps: int = 50  # linear warmup from 0 to lr
    min_lr_ratio: float = 0.1  # cosine decays to lr * min_lr_ratio at the last step
    grad_clip: float = 1.0  # max global gradient norm (0 disables clipping)
    amp: bool = True  # bf16 autocast on CUDA (ignored on CPU)
    save_every: int = 500  # write a checkpoint every N steps (and always at the end)
    keep_last: int = 2  # checkpoints kept on disk (older ones are removed)
    log_every: int = 10  # TensorBoard scalars every N steps
    device: str = "auto"  # "auto" (cuda if available), "cpu" or "cuda"
    threads: int = 0  # torch intra-op threads on CPU (0 = leave torch's default)
    distributed: str = "ddp"  # under torchrun: "ddp" or "fsdp"
    group_by_length: int = 0  # > 0: batches of similar-length items, sorted within groups of this many batches
    # (dataset.item_lengths()); with a trimming collate (Stage III) a batch costs its own longest item, not the store's

    def __post_init__(self):
        check(self.steps >= 1, "train.steps", f"expected >= 1, got {self.steps}")
        check(self.batch_size >= 1, "train.batch_size", f"expected >= 1, got {self.batch_size}")
        check(self.grad_accum >= 1, "train.grad_accum", f"expected >= 1, got {self.grad_accum}")
        check(self.lr > 0, "train.lr", f"expected > 0, got {self.lr}")
        check(self.warmup_steps >= 0, "train.warmup_steps", f"expected >= 0, got {self.warmup_steps}")
        check(0.0 <= self.min_lr_ratio <= 1.0, "train.min_lr_ratio", f"expected in [0, 1], got {self.min_lr_ratio}")
        check(self.grad_clip >= 0, "train.grad_clip", f"expected >= 0, got {self.grad_clip}")
        check(self.save_every >= 1, "train.save_every", f"expected >= 1, got {self.save_every}")
        check(self.keep_last >= 1, "train.keep_last", f"expected >= 1, got {self.keep_last}")
        check(self.log_every >= 1, "train.log_every", f"expected >= 1, got {self.log_every}")
        check(self.device in ("auto", "cpu", "cuda"), "train.device", f"expected auto|cpu|cuda, got {self.device!r}")
        check(self.distributed in ("ddp", "fsdp"), "train.distributed", f"expected ddp|fsdp, got {self.distributed!r}")
        check(self.group_by_length >= 0, "train.group_by_length", f"expected >= 0 (0 = random batches), got {self.group_by_length}")
