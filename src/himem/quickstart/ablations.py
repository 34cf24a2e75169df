"""The ablations of the quickstart's table, each trained with the same data, Stage I and step budget.

- ``himem``: the full method (Stage II skills + gated memory).
- ``no_memory``: ``memory.enabled=false`` (c^m = 0, no bank), everything else equal.
- ``no_stage2`` (the paper's "w/o Stage II"): no skill discovery and no latent pretraining. Stage III starts from
  random weights (``memory.init_from_stage2=false``, the whole encoder trained, nothing frozen), there are no skill targets
  (zbar^h = 0, ``alpha_h = 0``), and the memory's write labels are *fixed-interval* boundaries (every K steps)
  instead of discovered skill boundaries. Trained under ``RUN_no_stage2/``.
- ``dense_history`` (RMBench's observation-history design): memory written at *every* step, so the bank holds
  the last N_max - 1 steps plus a running mean of older ones (the bank's summary slot), instead of
  boundary-gated skill events. Implemented with all-ones write labels (teacher-forced for the whole run, and the
  write gate trained toward 1) and ``alpha_b = 0`` so the planner's boundary head is not taught those labels.
  Differs from a pure fixed window by that summary slot. Trained under ``RUN_dense_history/``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from himem import constants as C
from himem.config import HiMemConfig, apply_overrides
from himem.data.store import EpisodeStore


class _Rows:
    """A PerStepSource over T-1 transition rows computed by ``fn(T) -> (T-1, ...)`` array."""

    def __init__(self, store: EpisodeStore, fn):
        self.store, self.fn, self._cache = store, fn, {}

    def read(self, episode_index: int, start: int, stop: int) -> np.ndarray:
        rows = self._cache.get(episode_index)
        if rows is None:
            rows = self._cache[episode_index] = self.fn(self.store.info(episode_index).length)
        return rows[start:stop]


def fixed_interval_labels(store: EpisodeStore, every: int, skill_dim: int) -> dict:
    """{BOUNDARY: 1 at t = 0, every, 2*every, ...; LATENT_H: zeros} over each episode's T-1 transitions."""
    return {
        C.BOUNDARY: _Rows(store, lambda T: (np.arange(T - 1) % every == 0).astype(np.float32)),
        C.LATENT_H: _Rows(store, lambda T: np.zeros((T - 1, skill_dim), np.float32)),
    }


def dense_labels(store: EpisodeStore) -> dict:
    return {C.BOUNDARY: _Rows(store, lambda T: np.ones(T - 1, np.float32))}


def variant_config(cfg: HiMemConfig, variant: str) -> HiMemConfig:
    if variant == "himem":
        return cfg
    if variant == "no_memory":
        return apply_overrides(cfg, ["memory.enabled=false"])
    if variant == "no_stage2":
        return apply_overrides(cfg, ["memory.init_from_stage2=false", "memory.freeze_encoder=false", "memory.freeze_conv_stages=0",
                                     "memory.alpha_h=0.0"])
    if variant == "dense_history":
        return apply_overrides(cfg, [f"memory.teacher_warmup_steps={cfg.train3.steps}", "memory.alpha_b=0.0"])
    raise ValueError(f"unknown variant {variant!r}")


def variant_run(run: Path, variant: str) -> Path:
    """Run root of a variant: the shared RUN for himem / no_memory, a sibling root for the others."""
    return run if variant in ("himem", "no_memory") else run.with_name(f"{run.name}_{variant}")


def train_variant(cfg: HiMemConfig, run: Path, variant: str, progress: bool = True) -> Path:
    """Train one Stage III variant; returns its final checkpoint directory."""
    from himem.stages import stage3

    vcfg = variant_config(cfg, variant)
    if variant in ("himem", "no_memory"):
        return stage3.train(vcfg, run, resume=True, progress=progress)
    store = EpisodeStore(cfg.data.store)
    sources = stage3.default_sources(cfg, run, store)  # Z^l of Stage I (+ Stage II labels, replaced below)
    if variant == "no_stage2":
        sources.update(fixed_interval_labels(store, cfg.data.chunk, cfg.skills.skill_dim))
    else:
        sources.update(dense_labels(store))
    vrun = variant_run(run, variant)
    vrun.mkdir(parents=True, exist_ok=True)
    if variant == "dense_history" and (run / "stage2").exists() and not (vrun / "stage2").exists():
        (vrun / "stage2").symlink_to((run / "stage2").resolve(), target_is_directory=True)  # same Stage II init
    # the main run's conv stem cache: dense_history starts from the same Stage II encoder (no_stage2 has no frozen stages)
    return stage3.train(vcfg, vrun, resume=True, progress=progress, sources=sources, cache_dir=run / "cache")
