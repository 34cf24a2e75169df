"""Flow section (Stage I preprocessing). OWNED BY the Stage I work; placeholder fields."""

from __future__ import annotations

from dataclasses import dataclass

from himem.config.base import check


@dataclass
class FlowConfig:
    backend: str = "dis"  # "dis" (OpenCV DIS, default, no weights) | "dpflow" | "sea_raft_s" | "raft" (ptlflow)

    def __post_init__(self):
        check(self.backend in ("dis", "dpflow", "sea_raft_s", "raft"), "flow.backend", f"unknown backend {self.backend!r}")


PRESETS = {"tiny": FlowConfig(), "cpu": FlowConfig(), "paper": FlowConfig(backend="dpflow")}
