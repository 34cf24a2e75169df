"""Stage III: fine-tune the full policy with the gated memory on action-labelled demonstrations (Eq. app_ft_loss).

Run layout (one experiment root RUN)::

    RUN/latents/         Z^l from Stage I (supervision of L_exec and of gamma^teach)
    RUN/skills/          unfolded skill labels zbar^h, b_bar from Stage II (L_plan, L_bd, L_gate, teacher writes)
    RUN/stage2/          Stage II LatentPolicy checkpoint: initialises encoder.*, planner.*, executor.*
    RUN/stage3/          this stage (memory.enabled = true)
    RUN/stage3_no_memory/  the --no-memory ablation (memory.enabled = false), everything else equal
    RUN/cache/stem/      the frozen conv stages' output per frame (finetune.freeze_conv_stages; himem.artifacts.caches), shared
                         by the variants and resumed runs; safe to delete between runs

With the pixel query frozen (policy.ground_freeze) its readout of every frame is cached too (in RAM); with both caches
the training batches carry no frames (``needs_frames``).

RUN/latents and RUN/skills are opened through ``himem.artifacts`` (each checked fresh against the store).

Training items are windows of ``data.window`` decision steps plus K - 1 steps of action/latent targets
(``data.window = 0``: whole episodes, one window per episode). The bank is carried across a window. Where it starts:

- ``memory.carry_across_windows = false``: empty at every window start; windows start at any step of an episode;
- ``memory.carry_across_windows = true``: each episode is cut into consecutive windows (steps 0, W, 2W, ...), each batch
  row plays one episode's windows in order (``himem.data.sampler.StreamBatches``) and the model carries the row's bank,
  detached, from each window to the next (``himem.models.himem_wam.WindowCarry``), so it trains on the bank the deployed
  policy builds over the whole episode.

For the first ``memory.teacher_warmup_steps`` optimizer steps the writes are teacher-forced
(b_bar, gamma^teach); then they come from alpha^w > eta (see ``himem.models.himem_wam``). The Trainer tells the
model the optimizer step through ``model.on_step(step)``.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from himem import constants as C
from himem.artifacts.caches import FeatureSource, ReadoutSource, StemSource, readout_cacheable
from himem.artifacts.common import require_store, split_episodes
from himem.artifacts.latents import open_latents
from himem.artifacts.skills import open_skills
from himem.config import HiMemConfig, check_carry, to_dict
from himem.data.augment import Augment, training_transform
from himem.data.collate import trim_collate
from himem.data.normalize import load_or_compute_stats
from himem.data.sampler import StreamBatches, WindowDataset
from himem.data.store import EpisodeStore
from himem.errors import DataError
from himem.models.encoder import init_palette_from_store
from himem.models.himem_wam import HiMemWAM, ModelSpec, default_submodules
from himem.train.checkpoint import load_checkpoint, load_safetensors
from himem.train.loop import Trainer
from himem.train.resume import ResumeRules, check_state, run_data
from himem.train.seed import seed_everything

STAGE_PREFIXES = ("encoder.", "planner.", "executor.")  # submodules initialised from RUN/stage2


def stage_dir(cfg: HiMemConfig, run: str | os.PathLike) -> Path:
    """RUN/stage3, or RUN/stage3_no_memory for the --no-memory ablation."""
    return Path(run) / ("stage3" if cfg.memory.enabled else "stage3_no_memory")


def default_sources(cfg: HiMemConfig, run: Path, store: EpisodeStore) -> dict:
    """Z^l (Stage I) and the unfolded skill labels (Stage II), checked fresh against the store."""
    lat = open_latents(run / "latents", store, cfg.tokenizer.latent_dim, in_memory=cfg.data.in_memory)
    labels = open_skills(run / "skills", store)
    return {C.LATENT_L: lat, **labels.sources()}


def use_feature_cache(cfg: HiMemConfig) -> bool:
    """Cached features need a frozen encoder, a planner that reads no raw images (the small one), and frames that are
    not augmented (data.aug_*: every step sees other frames)."""
    return (cfg.finetune.freeze_encoder and cfg.finetune.cache_features and cfg.policy.planner == "small"
            and Augment.from_config(cfg.data) is None)


def use_stem_cache(cfg: HiMemConfig) -> bool:
    """Cache the frozen conv stages' output (finetune.freeze_conv_stages) when the whole encoder is not cached anyway and
    no spatial query reads a map inside the frozen stages."""
    n = cfg.finetune.freeze_conv_stages
    if not (n and cfg.finetune.cache_features) or cfg.finetune.freeze_encoder:  # (a frozen encoder caches x_t instead)
        return False
    if Augment.from_config(cfg.data) is not None:  # augmented frames: the frozen stages run on them at every step
        return False
    pol = cfg.policy
    if pol.spatial_queries and pol.spatial_source != "pixels":
        return range(len(pol.image_widths))[pol.spatial_stage] >= n
    return True


def use_readout_cache(cfg: HiMemConfig) -> bool:
    """Cache the pixel query's readout (``artifacts.caches.ReadoutSource``) where it is fixed per frame
    (``readout_cacheable``) and the whole encoder is not cached anyway (finetune.freeze_encoder)."""
    return readout_cacheable(cfg) and not cfg.finetune.freeze_encoder


def needs_frames(cfg: HiMemConfig) -> bool:
    """Whether a Stage III batch must carry the frames: False when the caches replace every read of them (the conv stem
    and the pixel-query readout, a planner that reads no raw images, no memory.spatial_read over the pixels)."""
    if use_feature_cache(cfg):
        return False
    cached = use_stem_cache(cfg) and (cfg.policy.spatial_queries == 0 or use_readout_cache(cfg))
    return not (cached and cfg.policy.planner == "small" and cfg.memory.spatial_read == 0)


def window_length(cfg: HiMemConfig, store: EpisodeStore, episodes) -> int:
    """L = W + K - 1: W decision steps plus the K - 1 steps the last chunk's targets reach."""
    W = cfg.data.window or max(store.info(i).length for i in episodes)
    return W + cfg.data.chunk - 1


def window_starts(cfg: HiMemConfig) -> str:
    """Where training windows start (``WindowDataset(starts=...)``): at step 0 of each episode (whole episodes), at
    0, W, 2W, ... (windows played in order, the bank carried between them), or at any step."""
    check_carry(cfg)
    if cfg.data.window == 0:
        return "episode"
    return "consecutive" if cfg.memory.carry_across_windows else "all"


def build_dataset(cfg: HiMemConfig, store: EpisodeStore, stats: dict, episodes, sources: dict, load_images: bool = True,
                  trim: bool = False):
    """The Stage III windows. ``trim``: items end K - 1 rows after their last valid step, the rows ``trim_collate``
    keeps (what training uses); False: every item has the full window length."""
    return WindowDataset(store, cfg.data.cameras, length=window_length(cfg, store, episodes), image_size=cfg.data.image_size,
                         stats=stats, episodes=episodes, sources=sources, in_memory=cfg.data.in_memory,
                         starts=window_starts(cfg), stride=cfg.data.window, load_images=load_images,
                         tail=cfg.data.chunk - 1 if trim else None)


def batch_order(cfg: HiMemConfig, ds) -> Callable | None:
    """The Trainer's batches: streams of each episode's windows in order when the bank is carried across them
    (``StreamBatches``); None = the Trainer's shuffled (length-grouped) batches."""
    if window_starts(cfg) != "consecutive":
        return None
    from functools import partial

    return partial(StreamBatches, ds.episode_windows())


def build_model(cfg: HiMemConfig, store: EpisodeStore, submodules_fn: Callable | None = None):
    spec = ModelSpec(proprio_dim=store.proprio_dim, action_dim=store.action_dim, latent_dim=cfg.tokenizer.latent_dim,
                     skill_dim=cfg.skills.skill_dim)
    return HiMemWAM(cfg, spec, (submodules_fn or default_submodules)(cfg, spec))


def init_from_stage2(model, stage2_dir: str | os.PathLike) -> list[str]:
    """Copy encoder.* / planner.* / executor.* weights from the Stage II checkpoint by name; returns the keys loaded."""
    state, _, _ = load_checkpoint(stage2_dir)
    own = model.state_dict()
    take = {k: v for k, v in state.items() if k.startswith(STAGE_PREFIXES)}
    missing = [k for k in own if k.startswith(STAGE_PREFIXES) and k not in take]
    if missing or not take:
        raise DataError(f"Stage II checkpoint {stage2_dir} does not match this model (missing {missing[:3] or 'all keys'}); "
                        "train Stage II with the same preset/overrides, or set finetune.init_from_stage2=false")
    bad = [k for k, v in take.items() if k in own and own[k].shape != v.shape]
    if bad:
        raise DataError(f"Stage II checkpoint {stage2_dir}: {bad[0]} has shape {tuple(take[bad[0]].shape)}, this model "
                        f"{tuple(own[bad[0]].shape)}; use the Stage II preset/overrides")
    # the subgoal head too, when Stage II trained one of the same shape (policy.lambda_sub > 0)
    take |= {k: v for k, v in state.items() if k.startswith("subgoal.") and k in own and own[k].shape == v.shape}
    model.load_state_dict({k: v for k, v in take.items() if k in own}, strict=False)
    return sorted(take)


def train(cfg: HiMemConfig, run: str | os.PathLike, resume: bool = False, progress: bool = True,
          stop_at: int | None = None, sources: dict | None = None, submodules_fn: Callable | None = None,
          cache_dir: str | os.PathLike | None = None, allow_changes: bool = False) -> Path:
    """Fine-tune into RUN/stage3 (or RUN/stage3_no_memory); returns the final checkpoint directory.

    ``sources`` / ``submodules_fn`` replace the Stage I/II sources and modules (tests). ``cache_dir`` holds the
    conv stem cache (default RUN/cache; an ablation under its own root passes the main run's, to share it).
    ``resume`` refuses a checkpoint whose config or data differ from this run's unless ``allow_changes``; a
    resumed run keeps the checkpoint's normalisation stats and train/val split (``himem.train.resume``).
    """
    import torch

    torch.set_flush_denormal(True)  # denormal floats make small CPU models 10-30x slower late in training
    run = Path(run)
    store = require_store(cfg)
    seed_everything(cfg.seed)
    out = stage_dir(cfg, run)
    rules = ResumeRules(train_key="train3")  # every section but train1 / train2
    data = run_data(out, store, split_episodes(store.episode_indices(), cfg.data.val_fraction, cfg.seed),
                    lambda: load_or_compute_stats(store), resume=resume, config=to_dict(cfg), train=cfg.train3,
                    rules=rules, seed=cfg.seed, allow_changes=allow_changes, desc=out.name)
    train_eps, val_eps, stats, inputs, point = data.train_episodes, data.val_episodes, data.stats, data.inputs, data.point
    sources = default_sources(cfg, run, store) if sources is None else dict(sources)
    model = build_model(cfg, store, submodules_fn)
    full = to_dict(cfg)
    full["_stage3"] = {"store_fingerprint": store.fingerprint(), "train_episodes": train_eps, "val_episodes": val_eps,
                       "initialised_from": None, "feature_cache": use_feature_cache(cfg)}
    s2 = run / "stage2"
    if cfg.finetune.init_from_stage2 and s2.exists():  # a resumed checkpoint overwrites these weights
        init_from_stage2(model, s2)
        full["_stage3"]["initialised_from"] = str(s2)
    elif cfg.finetune.freeze_encoder or cfg.finetune.freeze_conv_stages:
        what = "freeze_encoder=true" if cfg.finetune.freeze_encoder else f"freeze_conv_stages={cfg.finetune.freeze_conv_stages}"
        off = "freeze_encoder=false" if cfg.finetune.freeze_encoder else "freeze_conv_stages=0"
        raise DataError(f"finetune.{what} keeps Stage II weights, but there is no Stage II checkpoint to take them from "
                        f"({s2}{' is not used: finetune.init_from_stage2=false' if s2.exists() else ' does not exist'}); run Stage II "
                        f"first (or set finetune.{off}, or finetune.init_from_stage2=true)")
    else:  # no Stage II to take the encoder's palette from (a resumed checkpoint overwrites it)
        init_palette_from_store(model.encoder, store, cfg.data.cameras, cfg.data.image_size, train_eps, seed=cfg.seed)
        if cfg.policy.ground_steps > 0:
            # The grounding warmup is an encoder warmup of ours, not the paper's Stage II (latent pretraining): without
            # Stage II it runs here, so that policy.ground_freeze keeps what it learned, not a random attention.
            from himem.train.grounding import GROUND_DIR, ground

            gm = ground(cfg, run, model.encoder, store, train_eps, val_eps, resume=resume, progress=progress,
                        allow_changes=allow_changes, out=out / GROUND_DIR, desc=f"{out.name}/ground")
            full["_stage3"]["grounding"] = gm
    if point is not None and (use_feature_cache(cfg) or use_stem_cache(cfg) or use_readout_cache(cfg)):
        # cache with the (frozen) encoder weights of the run being resumed (another shape: a named error)
        st = {k: v for k, v in load_safetensors(point.path / "model.safetensors").items() if k.startswith("encoder.")}
        check_state({k: v for k, v in model.state_dict().items() if k.startswith("encoder.")}, st, point, to_dict(cfg), out.name)
        model.load_state_dict(st, strict=False)
    full["_stage3"]["stem_cache"] = use_stem_cache(cfg)
    if use_feature_cache(cfg):  # encode every frame once with the frozen encoder; train without images
        feats = FeatureSource(model.encoder, store, cfg.data.cameras, cfg.data.image_size, stats, train_eps,
                              tokens=cfg.policy.planner_obs_tokens, progress=progress)
        sources.update(feats.sources())
    ds = build_dataset(cfg, store, stats, train_eps, sources, load_images=not use_feature_cache(cfg), trim=True)
    if use_stem_cache(cfg):  # the frozen conv stages run once per frame (on the frames the dataset holds), not per step
        stem = StemSource(model.encoder, store, cfg.data.cameras, cfg.data.image_size, cfg.finetune.freeze_conv_stages,
                          train_eps, progress=progress, frames_of=ds.frames,
                          cache_dir=Path(cache_dir or run / "cache") / "stem", order_seed=str(out))
        ds.sources.update(stem.sources())
    full["_stage3"]["readout_cache"] = use_readout_cache(cfg)
    if use_readout_cache(cfg):  # the frozen pixel query's attention runs once per frame, not per step
        readout = ReadoutSource(model.encoder, store, cfg.data.cameras, cfg.data.image_size, train_eps, progress=progress,
                                frames_of=ds.frames)
        ds.sources.update(readout.sources())
    full["_stage3"]["frames_in_batches"] = needs_frames(cfg)
    if ds.load_images and not needs_frames(cfg):  # every read of the frames is cached: batches carry none
        ds.drop_images()
    full["_stage3"]["window_length"] = ds.L
    trainer = Trainer(model, ds, cfg.train3, out, full, norm_stats=stats, seed=cfg.seed, progress=progress,
                      collate_fn=trim_collate(cfg.data.chunk), desc="stage3" if cfg.memory.enabled else "stage3_no_memory",
                      inputs=inputs, resume_rules=rules, batch_order=batch_order(cfg, ds),
                      batch_transform=training_transform(cfg))
    return trainer.fit(resume=point or False, stop_at=stop_at)
