"""The one interface for everything that acts: scripted experts, HiMem-WAM, baselines, remote clients.

Observations are plain dicts (numpy), the shape the gymnasium suite returns::

    {"images": {camera: (H, W, 3) uint8}, "proprio": (P,) float32, "instruction": str}

``select_action`` returns one (A,) float32 action in the environment's (unnormalized) units.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Policy(Protocol):
    def reset(self, seed: int | None = None) -> None:
        """Start a new episode: clear queues, memory, internal state."""

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        """One action for the current observation (may pop from an internal chunk queue)."""
