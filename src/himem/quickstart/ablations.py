"""The ablations of the quickstart's table, each trained with the same data, Stage I and step budget.

- ``himem``: the full method (Stage II skills + gated memory).
- ``no_memory``: ``memory.enabled=false`` (c^m = 0, no bank), everything else equal.
- ``no_stage2`` (the paper's "w/o Stage II"): no skill discovery and no latent pretraining. Stage III starts from
  random weights (``finetune.init_from_stage2=false``, the whole encoder trained but for what ``policy.ground_freeze``
  keeps after the grounding warmup), there are no skill targets
  (zbar^h = 0, ``alpha_h = 0``), and the memory's write labels are *fixed-interval* boundaries (every K steps)
  instead of discovered skill boundaries. The grounding warmup of the pixel query (ours, not the paper's Stage II)
  runs before its Stage III, as it does in Stage II for the full model. Trained under ``RUN_no_stage2/``.
- ``dense_history`` (RMBench's observation-history design): memory written at *every* step, so the bank holds
  the last N_max - 1 steps plus a running mean of older ones (the bank's summary slot), instead of
  boundary-gated skill events. Implemented with all-ones write labels (teacher-forced for the whole run, and the
  write gate trained toward 1) and ``alpha_b = 0`` so the planner's boundary head is not taught those labels.
  Differs from a pure fixed window by that summary slot. Trained under ``RUN_dense_history/``.
- ``paper_literal``: the method as the paper writes it, at the same scale, encoder family and step budget: none of
  the additions below, plain BCE for the boundary head and the write gate, and L_ratio per sequence. It trains its own
  Stage II (the additions change what Stage II learns) on the main run's Stage I and latents, under
  ``RUN_paper_literal/``.
- ``oracle_boundaries``: the full model with the memory's write labels (and the boundary head's targets) taken from
  the scripted expert's segments (``Episode.metadata["segment"]``, a new segment at every expert primitive) instead
  of the discovered skill boundaries; everything else, the Stage II init and its skill latents included, is the main
  run's. An upper bound on what the memory gains from better boundaries; it needs demonstrations recorded by
  ``himem collect``. Trained under ``RUN_oracle_boundaries/``.
- ``augmented``, ``no_stage2_augmented``: the full model and w/o Stage II trained on augmented frames (``AUGMENT``:
  random shifts and colour jitter, ``himem.data.augment``), for zero-shot robustness (docs/eval.md). ``augmented``
  trains its own Stage II (the encoder learns there too) under ``RUN_augmented/``; ``no_stage2_augmented`` is
  ``no_stage2`` with the same augmentation, under ``RUN_no_stage2_augmented/``. Augmented frames cannot use the conv
  stem cache, so their Stage III runs the frozen conv stages at every step.
- ``minilm``, ``no_stage2_minilm``: the full model and w/o Stage II with the frozen MiniLM sentence encoder for the
  instruction (``MINILM``: ``policy.text_kind=minilm``, extra ``text``) in place of the hashed n-gram bag, for
  held-out paraphrases. ``minilm`` trains its own Stage II (the grounding warmup learns the instruction's projection)
  under ``RUN_minilm/``; ``no_stage2_minilm`` is ``no_stage2`` with the same encoder. Stage I keeps its own text
  encoder (``tokenizer.text_kind``), so the main run's Stage I and latents are shared.
- ``minus_<addition>``: the full model with one of our additions to the paper removed (``ADDITIONS``), so that a
  reader can credit the paper and the additions separately. Those that change Stage II train their own, as
  ``paper_literal`` does; the others are Stage III variants of the main run's Stage II.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from himem import constants as C
from himem.config import HiMemConfig, apply_overrides
from himem.data.store import EpisodeStore
from himem.errors import DataError

# Our additions to the paper's method, each as the overrides that remove it and whether removing it changes Stage II.
ADDITIONS: dict[str, tuple[list[str], bool]] = {
    # L_sub: x~ also predicts where the next gripper events happen (subgoal.events; Stage II's policy.lambda_sub)
    "subgoal": (["subgoal.events=0", "policy.lambda_sub=0"], False),
    # L_act weights chunk position k by chunk_discount^k; the paper averages the chunk uniformly
    "chunk_discount": (["finetune.chunk_discount=1.0"], False),
    # palette-keyed pixel queries grounded by a warmup before Stage II; removed: the spatial queries read the conv
    # stage map as the encoder's attention pooling, without colour keys or a warmup
    "palette": (["policy.spatial_source=stage", "policy.spatial_queries=2", "policy.spatial_palette=0",
                 "policy.spatial_chain=false", "policy.ground_steps=0", "policy.ground_colour_weight=0",
                 "policy.ground_freeze=false"], True),
    # positive-class weights in the boundary head's and the write gate's BCE; the paper's losses are plain BCE
    "pos_weight": (["policy.boundary_pos_weight=1.0", "finetune.gate_pos_weight=1.0"], True),
    # L_ratio on the batch's pooled boundary fraction; the paper writes it per sequence
    "pooled_ratio": (["skills.ratio_per_sequence=true"], True),
}
PAPER_LITERAL: list[str] = [o for overrides, _ in ADDITIONS.values() for o in overrides]
# Training-time augmentation for the robustness variants: a 2-pixel shift of the 32 px frames (DrQ's 4 of 84) and
# brightness / contrast / saturation jitter. No hue jitter: the instructions name colours ("the red block"), and a
# rotated hue would make the frames contradict them.
AUGMENT: list[str] = ["data.aug_shift=2", "data.aug_brightness=0.2", "data.aug_contrast=0.2", "data.aug_saturation=0.2"]
ADDITION_VARIANTS = tuple(f"minus_{a}" for a in ADDITIONS)
OWN_STAGE2 = ("paper_literal", "augmented", "minilm", *(f"minus_{a}" for a, (_, stage2) in ADDITIONS.items() if stage2))
# The frozen sentence encoder for the policy's instruction (the robustness variants for held-out paraphrases).
MINILM: list[str] = ["policy.text_kind=minilm"]
# Variants trained from scratch on fixed-interval write labels (w/o Stage II), plain or with a robustness tool.
NO_STAGE2 = ("no_stage2", "no_stage2_augmented", "no_stage2_minilm")
ROBUSTNESS_VARIANTS = ("augmented", "no_stage2_augmented", "minilm", "no_stage2_minilm")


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


def expert_segment_labels(store: EpisodeStore) -> dict:
    """{BOUNDARY: 1 at t = 0 and wherever the expert's segment changes}, over each episode's T-1 transitions."""

    def rows(i: int) -> np.ndarray:
        meta = store.info(i).metadata
        seg = meta.get("segment", meta.get("phase"))
        if seg is None:
            raise DataError(f"episode {i} of {store.root}: oracle_boundaries needs metadata['segment'] (the scripted "
                            f"expert's segments, which `himem collect` records); this store has none: use another variant")
        seg = np.asarray(seg)
        T = store.info(i).length
        b = np.zeros(T - 1, np.float32)
        b[0] = 1.0
        b[1:][seg[1 : T - 1] != seg[: T - 2]] = 1.0
        return b

    return {C.BOUNDARY: _EpisodeRows(rows)}


class _EpisodeRows:
    """A PerStepSource over per-episode rows computed by ``fn(episode_index) -> (T-1, ...)`` array."""

    def __init__(self, fn):
        self.fn, self._cache = fn, {}

    def read(self, episode_index: int, start: int, stop: int) -> np.ndarray:
        rows = self._cache.get(episode_index)
        if rows is None:
            rows = self._cache[episode_index] = self.fn(episode_index)
        return rows[start:stop]


def dense_labels(store: EpisodeStore) -> dict:
    return {C.BOUNDARY: _Rows(store, lambda T: np.ones(T - 1, np.float32))}


def variant_config(cfg: HiMemConfig, variant: str) -> HiMemConfig:
    if variant in ("himem", "oracle_boundaries"):
        return cfg
    if variant == "no_memory":
        return apply_overrides(cfg, ["memory.enabled=false"])
    if variant == "no_stage2":
        return apply_overrides(cfg, ["finetune.init_from_stage2=false", "finetune.freeze_encoder=false", "finetune.freeze_conv_stages=0",
                                     "finetune.alpha_h=0.0"])
    if variant == "dense_history":
        return apply_overrides(cfg, [f"memory.teacher_warmup_steps={cfg.train3.steps}", "finetune.alpha_b=0.0"])
    if variant == "paper_literal":
        return apply_overrides(cfg, PAPER_LITERAL)
    if variant == "augmented":
        return apply_overrides(cfg, AUGMENT)
    if variant == "no_stage2_augmented":
        return apply_overrides(variant_config(cfg, "no_stage2"), AUGMENT)
    if variant == "minilm":
        return apply_overrides(cfg, MINILM)
    if variant == "no_stage2_minilm":
        return apply_overrides(variant_config(cfg, "no_stage2"), MINILM)
    if variant.startswith("minus_") and variant[len("minus_"):] in ADDITIONS:
        return apply_overrides(cfg, ADDITIONS[variant[len("minus_"):]][0])
    raise ValueError(f"unknown variant {variant!r}")


def variant_run(run: Path, variant: str) -> Path:
    """Run root of a variant: the shared RUN for himem / no_memory, a sibling root for the others."""
    return run if variant in ("himem", "no_memory") else run.with_name(f"{run.name}_{variant}")


def _share(run: Path, vrun: Path, names: tuple[str, ...]) -> None:
    """Link the main run's artifacts ``names`` into the variant's root (those it has not made itself)."""
    for name in names:
        if (run / name).exists() and not (vrun / name).exists():
            (vrun / name).symlink_to((run / name).resolve(), target_is_directory=True)


def train_variant(cfg: HiMemConfig, run: Path, variant: str, progress: bool = True) -> Path:
    """Train one Stage III variant; returns its final checkpoint directory."""
    # lazy: torch; himem.quickstart.run imports this module, and `himem quickstart --help` reads its defaults without it
    from himem.stages import stage2, stage3

    vcfg = variant_config(cfg, variant)
    if variant in ("himem", "no_memory"):
        return stage3.train(vcfg, run, resume=True, progress=progress)
    if variant in OWN_STAGE2 or variant in ADDITION_VARIANTS:
        vrun = variant_run(run, variant)
        vrun.mkdir(parents=True, exist_ok=True)
        if variant in OWN_STAGE2:
            _share(run, vrun, ("flow", "stage1", "latents"))  # the main run's Stage I hand-offs, unchanged by the variant
            stage2.train(vcfg, vrun, resume=True, progress=progress)
            return stage3.train(vcfg, vrun, resume=True, progress=progress)
        _share(run, vrun, ("latents", "skills", "stage2"))  # a Stage III variant of the main run's Stage II
        return stage3.train(vcfg, vrun, resume=True, progress=progress, cache_dir=run / "cache")
    store = EpisodeStore(cfg.data.store)
    sources = stage3.default_sources(cfg, run, store)  # Z^l of Stage I (+ Stage II labels, replaced below)
    if variant in NO_STAGE2:
        sources.update(fixed_interval_labels(store, cfg.data.chunk, cfg.skills.skill_dim))
    elif variant == "oracle_boundaries":
        sources.update(expert_segment_labels(store))  # Z^l and the Stage II skill latents stay; only the boundaries change
    else:
        sources.update(dense_labels(store))
    vrun = variant_run(run, variant)
    vrun.mkdir(parents=True, exist_ok=True)
    if variant in ("dense_history", "oracle_boundaries"):
        _share(run, vrun, ("stage2",))  # same Stage II init
    # the main run's conv stem cache: dense_history and oracle_boundaries start from the same Stage II encoder (no_stage2
    # has no frozen stages)
    return stage3.train(vcfg, vrun, resume=True, progress=progress, sources=sources, cache_dir=run / "cache")
