"""Flow section (Stage I preprocessing): which optical-flow backend, at what resolution, stored how.

The cache key (``himem.flow.cache.cache_key``) hashes the store fingerprint together with every field
that changes the numbers (``backend``, ``dis_preset``, ``compute_size``, ``size``, ``checkpoint``);
``workers``, ``batch_size`` and ``device`` only change how fast the cache is built, so they are not in it.
"""

from __future__ import annotations

from dataclasses import dataclass

from himem.config.base import check

FLOW_BACKENDS = ("dis", "dpflow", "sea_raft_s", "raft")  # dis: OpenCV; the others: ptlflow models
DIS_PRESETS = ("ultrafast", "fast", "medium")


@dataclass
class FlowConfig:
    backend: str = "dis"  # "dis" (OpenCV DIS, default, no weights) | "dpflow" | "sea_raft_s" | "raft" (ptlflow, extra dpflow)
    dis_preset: str = "medium"  # DIS quality preset (ultrafast | fast | medium); only for backend=dis
    compute_size: int = 0  # frames are resized to compute_size^2 before the flow is computed (0 = the store's native size)
    size: int = 32  # stored flow resolution (size x size, area-averaged after normalization; 0 = compute resolution)
    checkpoint: str = ""  # local checkpoint file for the ptlflow backends (never downloaded); required for them
    batch_size: int = 16  # frame pairs per forward pass (ptlflow backends)
    device: str = "auto"  # ptlflow device: auto (cuda if available) | cpu | cuda
    workers: int = 1  # processes computing episodes in parallel (dis); ptlflow runs in the main process

    def __post_init__(self):
        check(self.backend in FLOW_BACKENDS, "flow.backend", f"unknown backend {self.backend!r}; expected one of {FLOW_BACKENDS}")
        check(self.dis_preset in DIS_PRESETS, "flow.dis_preset", f"expected one of {DIS_PRESETS}, got {self.dis_preset!r}")
        check(self.compute_size == 0 or 8 <= self.compute_size <= 2048, "flow.compute_size", f"expected 0 or 8..2048, got {self.compute_size}")
        check(self.size == 0 or 4 <= self.size <= 2048, "flow.size", f"expected 0 or 4..2048, got {self.size}")
        check(self.batch_size >= 1, "flow.batch_size", f"expected >= 1, got {self.batch_size}")
        check(self.device in ("auto", "cpu", "cuda"), "flow.device", f"expected auto|cpu|cuda, got {self.device!r}")
        check(self.workers >= 1, "flow.workers", f"expected >= 1, got {self.workers}")

    def key_settings(self) -> dict:
        """The settings that change the flow values (part of the cache key)."""
        s = {"backend": self.backend, "compute_size": self.compute_size, "size": self.size}
        if self.backend == "dis":
            s["dis_preset"] = self.dis_preset
        else:
            s["checkpoint"] = self.checkpoint
        return s


PRESETS = {
    # tiny: 32 px frames, flow stored at 16x16 (tests run in seconds)
    "tiny": FlowConfig(backend="dis", dis_preset="fast", size=16),
    # cpu: DIS at native resolution, stored at 32x32 (the tokenizer decodes at 16x16)
    "cpu": FlowConfig(backend="dis", dis_preset="medium", size=32),
    # paper: DPFlow through ptlflow (needs flow.checkpoint=/path/to/dpflow.ckpt), stored at 64x64
    "paper": FlowConfig(backend="dpflow", size=64, batch_size=32),
}
