"""Per-feature normalization statistics: computed once per store, saved, carried by every checkpoint.

Statistics are keyed by the store fingerprint; a stats file that no longer matches its store is
recomputed (never silently reused).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from himem import constants as C
from himem.data.store import EpisodeStore, atomic_write_text
from himem.errors import DataError

STATS_FILE = "stats.json"
EPS = 1e-6


def _summary(x: np.ndarray) -> dict[str, list[float]]:
    return {
        "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(),
        "min": x.min(0).tolist(),
        "max": x.max(0).tolist(),
        "count": int(x.shape[0]),
    }


def compute_stats(store: EpisodeStore) -> dict[str, Any]:
    """Mean/std/min/max of proprio and (labelled) actions over every step of the store."""
    props, acts = [], []
    for i in store.episode_indices():
        ep = store.read_window(i, 0, store.info(i).length, cameras=[])  # no images needed
        props.append(ep.proprio)
        acts.append(ep.action[ep.action_mask])
    if not props:
        raise DataError(f"store {store.root}: has no episodes; collect or import some before training")
    prop = np.concatenate(props)
    act = np.concatenate(acts) if acts else np.zeros((0, store.action_dim), np.float32)
    stats = {"fingerprint": store.fingerprint(), C.PROPRIO: _summary(prop)}
    if act.shape[0] > 0:
        stats[C.ACTION] = _summary(act)
    else:  # an action-free store: identity normalization for actions
        stats[C.ACTION] = {"mean": [0.0] * store.action_dim, "std": [1.0] * store.action_dim,
                           "min": [-1.0] * store.action_dim, "max": [1.0] * store.action_dim, "count": 0}
    return stats


def load_or_compute_stats(store: EpisodeStore, recompute: bool = False) -> dict[str, Any]:
    """Stats saved in ``store.root/stats.json``; recomputed when missing or stale."""
    path = Path(store.root) / STATS_FILE
    fp = store.fingerprint()
    if path.exists() and not recompute:
        try:
            stats = json.loads(path.read_text())
            if stats.get("fingerprint") == fp:
                return stats
        except json.JSONDecodeError:
            pass  # corrupt: recompute below
    stats = compute_stats(store)
    atomic_write_text(path, json.dumps(stats))
    return stats


class Normalizer:
    """z-score normalization (std floored at EPS) of proprio and action; numpy or torch inputs."""

    def __init__(self, stats: dict[str, Any] | None):
        self.stats = stats
        self._cache: dict[tuple[str, str], Any] = {}

    def _params(self, key: str, like):
        mean = np.asarray(self.stats[key]["mean"], np.float32)
        std = np.maximum(np.asarray(self.stats[key]["std"], np.float32), EPS)
        if hasattr(like, "device") and not isinstance(like, np.ndarray):
            import torch

            return torch.as_tensor(mean, device=like.device, dtype=like.dtype), torch.as_tensor(std, device=like.device, dtype=like.dtype)
        return mean, std

    def normalize(self, key: str, x):
        if self.stats is None:
            return x
        mean, std = self._params(key, x)
        if x.shape[-1] != mean.shape[-1]:
            raise DataError(f"normalize {key!r}: last dim {x.shape[-1]} does not match stats dim {mean.shape[-1]}; the stats belong to another robot/store")
        return (x - mean) / std

    def unnormalize(self, key: str, x):
        if self.stats is None:
            return x
        mean, std = self._params(key, x)
        return x * std + mean
