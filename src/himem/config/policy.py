"""Policy section: encoder, planner, executor, memory, action decoder. Shared by Stage II and III work."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class PolicyConfig:
    hidden_dim: int = 128  # D: width of x_t


PRESETS = {"tiny": PolicyConfig(hidden_dim=32), "cpu": PolicyConfig(), "paper": PolicyConfig(hidden_dim=512)}
