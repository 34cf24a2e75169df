"""``ActionQueue``: one action per control step from a stream of predicted chunks (numpy only, no torch).

The local ``HiMemPolicy`` and the remote ``PolicyClient`` both act through it, so a policy served over the wire
executes exactly the actions it executes in-process:

- queue (default): when the queue is empty, the chunk predicted at this step fills it with its first
  ``n_action_steps`` actions; one is popped per step. With ``query_every_step`` the model still runs at every step
  (a memory policy's bank then changes at every step, as in training) and those chunks are not executed;
- temporal ensemble (ACT): a chunk is predicted every step and the step's action is the exp(-m i)-weighted mean of
  every live chunk's prediction for it (i = 0 is the oldest chunk).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

import numpy as np


class ActionQueue:
    def __init__(self, chunk: int, n_action_steps: int, temporal_ensemble: float | None = None,
                 query_every_step: bool = True):
        if not 1 <= n_action_steps <= chunk:
            raise ValueError(f"n_action_steps: expected 1..chunk={chunk}, got {n_action_steps}")
        if temporal_ensemble is not None and temporal_ensemble < 0:
            raise ValueError(f"temporal_ensemble: expected a weight m >= 0 (ACT uses 0.01) or None, got {temporal_ensemble}")
        self.chunk, self.n_action_steps = int(chunk), int(n_action_steps)
        self.temporal_ensemble, self.query_every_step = temporal_ensemble, bool(query_every_step)
        self.reset()

    def reset(self) -> None:
        self.t = 0  # control steps taken this episode
        self.queue: deque[np.ndarray] = deque()
        self.ensemble: list[tuple[int, np.ndarray]] = []  # (step the chunk was predicted at, (K, A) actions)
        self.new_chunk = True  # whether the last act() started executing a new chunk

    def wants_prediction(self) -> bool:
        """Whether this step's act() calls ``predict`` (a remote client sends the observation only then)."""
        return self.temporal_ensemble is not None or not self.queue or self.query_every_step

    def act(self, predict: Callable[[], np.ndarray]) -> np.ndarray:
        """The (A,) action of this step; ``predict()`` -> the (K, A) chunk predicted at this step, called when needed."""
        t = self.t
        self.t += 1
        if self.temporal_ensemble is not None:
            self.ensemble.append((t, self._checked(predict())))
            self.ensemble = [(s, c) for s, c in self.ensemble if t - s < min(self.chunk, len(c))]
            preds = np.stack([c[t - s] for s, c in self.ensemble])  # oldest first
            w = np.exp(-self.temporal_ensemble * np.arange(len(preds)))
            self.new_chunk = True
            return (preds * (w / w.sum())[:, None]).sum(0).astype(np.float32)
        self.new_chunk = not self.queue
        if not self.queue:
            self.queue.extend(self._checked(predict())[: self.n_action_steps])
        elif self.query_every_step:
            predict()  # the model steps (its memory is updated); the chunk itself is not executed
        return self.queue.popleft()

    @staticmethod
    def _checked(chunk: np.ndarray) -> np.ndarray:
        chunk = np.asarray(chunk, np.float32)
        if chunk.ndim != 2 or chunk.shape[0] < 1:
            raise ValueError(f"a predicted chunk must have shape (K >= 1, A), got {chunk.shape}")
        return chunk
