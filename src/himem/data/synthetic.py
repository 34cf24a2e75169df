"""A tiny synthetic world for tests and examples: a coloured square moved by its actions.

Each step the action (dx, dy) moves the square; the front camera sees it from above, the wrist
camera sees a crop centred on it. Image motion is caused by the actions, so optical flow, latent
actions and action alignment are all learnable, in seconds, on a CPU.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from himem.data.schema import Episode
from himem.data.store import EpisodeStore


def _render(pos: np.ndarray, size: int, color: np.ndarray, zoom: float = 1.0) -> np.ndarray:
    """The square at ``pos`` (in [0,1]^2) seen through a camera zoomed ``zoom``x about the centre."""
    img = np.full((size, size, 3), 40, np.uint8)
    img[:, : max(1, size // 8)] = (np.arange(size)[:, None, None] * 255 // size).astype(np.uint8)  # static gradient stripe
    yy, xx = np.mgrid[0:size, 0:size] / size
    cx, cy = 0.5 + (pos - 0.5) * zoom
    half = 0.12 * zoom
    img[(np.abs(xx - cx) < half) & (np.abs(yy - cy) < half)] = color
    return img


def make_episode(T: int = 24, size: int = 32, cameras: Sequence[str] = ("front", "wrist"), seed: int = 0,
                 action_free: bool = False, task: str = "synthetic_square") -> Episode:
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0.3, 0.7, 2)
    color = rng.integers(100, 255, 3).astype(np.uint8)
    goal = rng.uniform(0.2, 0.8, 2)
    frames = {c: [] for c in cameras}
    prop, act, phase = [], [], []
    for t in range(T):
        for c in cameras:
            frames[c].append(_render(pos, size, color, zoom=1.0 if c == "front" else 1.6))
        d = goal - pos
        a = np.clip(d, -0.04, 0.04) + rng.normal(0, 0.005, 2)
        if t == T // 2:  # a new goal halfway: two phases, a skill boundary
            goal = rng.uniform(0.2, 0.8, 2)
        phase.append(int(t >= T // 2))
        prop.append(np.concatenate([pos, goal * 0]).astype(np.float32))
        act.append(a.astype(np.float32))
        pos = np.clip(pos + a, 0.1, 0.9)
    return Episode(
        images={c: np.stack(v) for c, v in frames.items()},
        proprio=np.stack(prop),
        action=None if action_free else np.stack(act),
        instruction="move the square to the goal",
        task=task,
        fps=10.0,
        metadata={"phase": phase, "phase_names": ["reach_1", "reach_2"], "seed": seed},
    )


def make_synthetic_store(root: str | Path, episodes: int = 4, T: int = 24, cameras: Sequence[str] = ("front", "wrist"),
                         size: int = 32, action_free: int = 0, seed: int = 0) -> EpisodeStore:
    """A store of ``episodes`` episodes, the last ``action_free`` of them without action labels."""
    store = EpisodeStore.create(root, cameras={c: (size, size) for c in cameras}, proprio_dim=4, action_dim=2, fps=10.0)
    for k in range(episodes):
        store.append(make_episode(T=T, size=size, cameras=cameras, seed=seed + k, action_free=k >= episodes - action_free))
    return store
