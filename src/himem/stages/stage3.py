"""Stage III: fine-tune the full policy with the gated memory on action-labelled demonstrations (Eq. app_ft_loss).

Run layout (one experiment root RUN)::

    RUN/latents/         Z^l from Stage I (supervision of L_exec and of gamma^teach)
    RUN/skills/          unfolded skill labels zbar^h, b_bar from Stage II (L_plan, L_bd, L_gate, teacher writes)
    RUN/stage2/          Stage II LatentPolicy checkpoint: initialises encoder.*, planner.*, executor.*
    RUN/stage3/          this stage (memory.enabled = true)
    RUN/stage3_no_memory/  the --no-memory ablation (memory.enabled = false), everything else equal
    RUN/cache/stem/      the frozen conv stages' output per frame (memory.freeze_conv_stages; StemSource), shared by
                         the variants and resumed runs; safe to delete between runs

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
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from himem import constants as C
from himem.config import HiMemConfig, check_carry, to_dict
from himem.data.store import EpisodeStore, atomic_savez, remove_tmp_leftovers
from himem.errors import DataError, StaleCacheError

STAGE_PREFIXES = ("encoder.", "planner.", "executor.")  # submodules initialised from RUN/stage2


def stage_dir(cfg: HiMemConfig, run: str | os.PathLike) -> Path:
    """RUN/stage3, or RUN/stage3_no_memory for the --no-memory ablation."""
    return Path(run) / ("stage3" if cfg.memory.enabled else "stage3_no_memory")


def skill_sources(labels) -> dict:
    """{C.BOUNDARY: ..., C.LATENT_H: ...} PerStepSources from Stage II's SkillLabelSource."""
    if hasattr(labels, "sources"):
        return dict(labels.sources())
    if hasattr(labels, "read_key"):
        from himem.stages.stage2 import KeyView

        return {k: KeyView(labels, k) for k in (C.BOUNDARY, C.LATENT_H)}
    raise DataError(f"{type(labels).__name__}: expected a SkillLabelSource with sources() or read_key(key, ep, start, stop)")


def default_sources(cfg: HiMemConfig, run: Path, store: EpisodeStore) -> dict:
    """Z^l (Stage I) and the unfolded skill labels (Stage II), checked fresh against the store."""
    from himem.stages.stage1 import LatentSource

    lat = LatentSource(run / "latents", in_memory=cfg.data.in_memory)
    lat.check(store)
    if lat.latent_dim != cfg.tokenizer.latent_dim:
        raise StaleCacheError(f"latents {run / 'latents'} have D_l={lat.latent_dim} but tokenizer.latent_dim="
                              f"{cfg.tokenizer.latent_dim}; use the preset the tokenizer was trained with or re-extract")
    try:
        from himem.stages.stage2 import SkillLabelSource
    except ImportError as e:
        raise DataError(f"Stage II is not available in this install ({e}); Stage III needs RUN/skills") from None
    labels = SkillLabelSource(run / "skills")
    if hasattr(labels, "check"):
        labels.check(store)
    return {C.LATENT_L: lat, **skill_sources(labels)}


def _episode_bar(episodes, desc: str, progress: bool):
    """The episodes, behind a tqdm bar when ``progress``."""
    if not progress:
        return episodes
    from tqdm.auto import tqdm

    return tqdm(episodes, desc=desc, unit="ep")


class FeatureSource:
    """Cached x_t = E(o_t, p_t, l) (and tokens) of every step, from a frozen encoder: a PerStepSource, T rows.

    Frames and proprio go through the sampler's own transforms (``frames_to_tensor``, ``Normalizer``), so the cached
    features are exactly what the encoder would compute on a training batch (tested).
    """

    def __init__(self, encoder, store: EpisodeStore, cameras, image_size: int, stats: dict | None, episodes,
                 tokens: bool = False, batch_steps: int = 64, progress: bool = False):
        import torch

        from himem.data.normalize import Normalizer
        from himem.data.sampler import stack_views
        from himem.data.transforms import frames_to_tensor

        norm = Normalizer(stats)
        self.x: dict[int, np.ndarray] = {}
        self.tok: dict[int, np.ndarray] = {}
        device = next(encoder.parameters()).device
        was_training = encoder.training
        encoder.eval()
        with torch.no_grad():
            for i in _episode_bar(episodes, "stage3/encode", progress):
                ep = store.read_episode(i, cameras=cameras)
                frames = stack_views(ep, cameras, image_size)  # (T, V, H, W, 3)
                prop = norm.normalize(C.PROPRIO, ep.proprio).astype(np.float32)
                xs, ts = [], []
                for a in range(0, ep.length, batch_steps):
                    img = frames_to_tensor(frames[a : a + batch_steps], image_size)[None].to(device)  # (1, n, V, 3, S, S)
                    p = torch.from_numpy(prop[a : a + batch_steps])[None].to(device)
                    if tokens:
                        x, tk = encoder(img, p, [ep.instruction], return_tokens=True)
                        ts.append(tk[0].float().cpu().numpy())
                    else:
                        x = encoder(img, p, [ep.instruction])
                    xs.append(x[0].float().cpu().numpy())
                self.x[i] = np.concatenate(xs)
                if tokens:
                    self.tok[i] = np.concatenate(ts)
        encoder.train(was_training)

    def sources(self) -> dict:
        from himem.models.himem_wam import OBS_FEATURE_TOKENS, OBS_FEATURES

        out = {OBS_FEATURES: _ArraySource(self.x)}
        if self.tok:
            out[OBS_FEATURE_TOKENS] = _ArraySource(self.tok)
        return out


STEM_CACHE_FORMAT = "himem-conv-stem"
STEM_CACHE_VERSION = 1


def stem_cache_key(vision, stages: int, image_size: int, cameras) -> str:
    """Hash of what a cached stem depends on besides the frames: the frozen stages' weights and buffers (bit for
    bit), how many stages, the frame size, the camera order and the cache format."""
    import hashlib

    h = hashlib.blake2b(digest_size=12)
    h.update(f"{STEM_CACHE_FORMAT}:{STEM_CACHE_VERSION}:{int(stages)}:{int(image_size)}:{','.join(cameras)};".encode())
    for name, t in vision.stages[: int(stages)].state_dict().items():
        a = t.detach().cpu().contiguous().numpy()
        h.update(f"{name}:{a.dtype}:{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


class StemSource:
    """Cached output of the frozen first stages of the encoder's ConvEncoder (memory.freeze_conv_stages = n) for every
    frame: a PerStepSource of (T, V, C, h, w) rows, stored as float16 (half the memory of float32; the pass on it agrees
    with the pass on the frames to ~1e-3, tested).

    Frames go through the sampler's own ``frames_to_tensor``. The later stages, the projection, the pixel query and
    the rest of E_theta still run, with gradient, on every training step; only the frozen stages' forward is saved.

    With ``cache_dir`` the rows are also kept on disk, one ``.npz`` per episode::

        cache_dir/<key>/000123-<episode content hash>.npz     rows (T, V, C, h, w) float16, digest (blake2b of rows)
        cache_dir/<key>/.tmp-*                                files being written (a killed write's are removed
                                                              by the next pass, once an hour old)

    ``<key>`` is ``stem_cache_key`` (the frozen weights, bit for bit), and each file name carries its episode's
    content hash, so a file is only ever read for the same weights and the same frames: a resumed run, and every
    variant that starts from the same Stage II encoder, read the pass back instead of redoing it. Each file is written
    atomically; a killed pass resumes where it stopped. (Rows are read into RAM, not memory-mapped: one map per
    episode would hold one file descriptor each.) Episodes are computed in an order drawn from ``order_seed`` and
    skipped once another process has written them, so two variants that start together split the pass between them.
    An unreadable or wrongly shaped file, or one whose rows do not match their digest, is recomputed.
    """

    def __init__(self, encoder, store: EpisodeStore, cameras, image_size: int, stages: int, episodes,
                 batch_steps: int = 64, progress: bool = False, frames_of: Callable[[int], np.ndarray] | None = None,
                 cache_dir: str | os.PathLike | None = None, order_seed: str = ""):
        """``frames_of(i) -> (T, V, H, W, 3)`` uint8 supplies an episode's frames (e.g. ``WindowDataset.frames``, which has
        them in RAM already); by default they are read from ``store``."""
        import torch

        from himem.data.sampler import stack_views
        from himem.data.transforms import frames_to_tensor

        if frames_of is None:
            def frames_of(i):
                return stack_views(store.read_episode(i, cameras=cameras), cameras, image_size)

        self.stages = int(stages)
        self.rows: dict[int, np.ndarray] = {}
        vision = encoder.vision
        n = self.stages
        shape = (len(cameras), vision.stage_channels(n - 1), vision.stage_size(n - 1), vision.stage_size(n - 1))
        self.dir = None if cache_dir is None else Path(cache_dir) / stem_cache_key(vision, n, image_size, cameras)
        episodes = [int(i) for i in episodes]
        paths = {} if self.dir is None else {i: self.dir / f"{i:06d}-{store.info(i).content_hash}.npz" for i in episodes}
        todo = episodes
        if self.dir is not None:
            import hashlib

            try:
                self.dir.mkdir(parents=True, exist_ok=True)
                remove_tmp_leftovers(self.dir, older_than_s=3600.0)  # a younger one may be another variant's
            except OSError as e:
                self._no_cache(e)
            rank = {i: hashlib.blake2b(f"{order_seed}:{i}".encode(), digest_size=8).digest() for i in episodes}
            todo = sorted(episodes, key=rank.__getitem__)  # another order per process: side-by-side passes split the work
        device = next(vision.parameters()).device
        was_training = vision.training
        vision.eval()
        self.computed = 0  # episodes this process ran through the stem (the rest came from the cache)
        with torch.no_grad():
            for i in _episode_bar(todo, "stage3/conv stem", progress):
                if self.dir is not None and (row := _load_stem(paths[i], store.info(i).length, shape)) is not None:
                    self.rows[i] = row
                    continue
                frames = frames_of(i)  # (T, V, H, W, 3)
                out = []
                for a in range(0, len(frames), batch_steps):
                    img = frames_to_tensor(frames[a : a + batch_steps], image_size).to(device)  # (n, V, 3, S, S)
                    m = vision.stem(img.flatten(0, 1), self.stages)  # (n*V, C, h, w)
                    out.append(m.reshape(*img.shape[:2], *m.shape[1:]).to(torch.float16).cpu().numpy())
                row = np.concatenate(out)  # (T, V, C, h, w)
                self.computed += 1
                if self.dir is not None:
                    try:
                        # no fsync (one per file added ~45 s to a ~70 s pass on our VM): the digest, checked on
                        # every read, catches a file that a power loss left with the wrong bytes
                        atomic_savez(paths[i], fsync=False, rows=row, digest=np.array(_digest(row)))
                    except OSError as e:
                        self._no_cache(e)
                self.rows[i] = row
        vision.train(was_training)

    def _no_cache(self, e: OSError) -> None:
        """A full or read-only disk: the cache is an optimisation, so training goes on with the rows in RAM."""
        print(f"stage3/conv stem: cannot write the cache in {self.dir} ({e}); going on without it (free disk space, "
              "or delete RUN/cache, to use it)", file=sys.stderr, flush=True)
        self.dir = None

    def sources(self) -> dict:
        from himem.models.himem_wam import OBS_CONV_STEM

        return {OBS_CONV_STEM: _ArraySource(self.rows)}


def _digest(arr: np.ndarray) -> str:
    import hashlib

    return hashlib.blake2b(np.ascontiguousarray(arr).data, digest_size=16).hexdigest()


def _load_stem(path: Path, length: int, shape: tuple) -> np.ndarray | None:
    """The cached (T, V, C, h, w) float16 rows of one episode; None when missing, unreadable, not of that shape or not
    matching their digest (the file is then recomputed and replaced)."""
    import zipfile

    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            row, digest = z["rows"], str(z["digest"])
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None
    if row.dtype != np.float16 or row.shape != (length, *shape) or _digest(row) != digest:
        return None
    return row


class _ArraySource:
    def __init__(self, arrays: dict[int, np.ndarray]):
        self.arrays = arrays

    def read(self, episode_index: int, start: int, stop: int) -> np.ndarray:
        return self.arrays[int(episode_index)][max(0, start) : max(0, stop)]


def use_feature_cache(cfg: HiMemConfig) -> bool:
    """Cached features need a frozen encoder and a planner that reads no raw images (the small one)."""
    return cfg.memory.freeze_encoder and cfg.memory.cache_features and cfg.policy.planner == "small"


def use_stem_cache(cfg: HiMemConfig) -> bool:
    """Cache the frozen conv stages' output (memory.freeze_conv_stages) when the whole encoder is not cached anyway and
    no spatial query reads a map inside the frozen stages."""
    n = cfg.memory.freeze_conv_stages
    if not (n and cfg.memory.cache_features) or cfg.memory.freeze_encoder:  # (a frozen encoder caches x_t instead)
        return False
    pol = cfg.policy
    if pol.spatial_queries and pol.spatial_source != "pixels":
        return range(len(pol.image_widths))[pol.spatial_stage] >= n
    return True


def window_length(cfg: HiMemConfig, store: EpisodeStore, episodes) -> int:
    """L = W + K - 1: W decision steps plus the K - 1 steps the last chunk's targets reach."""
    W = cfg.data.window or max(store.info(i).length for i in episodes)
    return W + cfg.data.chunk - 1


def trim_collate(chunk: int) -> Callable[[list[dict]], dict]:
    """default_collate, then cut every (B, L, ...) tensor after the batch's last valid step + chunk - 1.

    Items are padded to the longest episode of the store; a batch of short episodes (length-grouped batches,
    ``train3.group_by_length``) then costs its own length. Every valid step stays a decision step with all its
    chunk targets, and padded steps are masked out of every loss and never written to memory (causal model),
    so the loss is the same as on the untrimmed batch (tested).
    """
    from torch.utils.data import default_collate

    def collate(items: list[dict]) -> dict:
        batch = default_collate(items)
        inside = batch[C.IN_EPISODE_MASK]  # (B, L)
        L = inside.shape[1]
        valid = inside.any(0).nonzero()
        keep = min(L, (int(valid.max()) + 1 if valid.numel() else 1) + chunk - 1)
        if keep < L:
            batch = {k: (v[:, :keep] if hasattr(v, "ndim") and v.ndim >= 2 and v.shape[1] == L else v) for k, v in batch.items()}
        return batch

    return collate


def window_starts(cfg: HiMemConfig) -> str:
    """Where training windows start (``WindowDataset(starts=...)``): at step 0 of each episode (whole episodes), at
    0, W, 2W, ... (windows played in order, the bank carried between them), or at any step."""
    check_carry(cfg)
    if cfg.data.window == 0:
        return "episode"
    return "consecutive" if cfg.memory.carry_across_windows else "all"


def build_dataset(cfg: HiMemConfig, store: EpisodeStore, stats: dict, episodes, sources: dict, load_images: bool = True):
    from himem.data.sampler import WindowDataset

    return WindowDataset(store, cfg.data.cameras, length=window_length(cfg, store, episodes), image_size=cfg.data.image_size,
                         stats=stats, episodes=episodes, sources=sources, in_memory=cfg.data.in_memory,
                         starts=window_starts(cfg), stride=cfg.data.window, load_images=load_images)


def batch_order(cfg: HiMemConfig, ds) -> Callable | None:
    """The Trainer's batches: streams of each episode's windows in order when the bank is carried across them
    (``StreamBatches``); None = the Trainer's shuffled (length-grouped) batches."""
    if window_starts(cfg) != "consecutive":
        return None
    from functools import partial

    from himem.data.sampler import StreamBatches

    return partial(StreamBatches, ds.episode_windows())


def build_model(cfg: HiMemConfig, store: EpisodeStore, submodules_fn: Callable | None = None):
    from himem.models.himem_wam import HiMemWAM, ModelSpec, default_submodules

    spec = ModelSpec(proprio_dim=store.proprio_dim, action_dim=store.action_dim, latent_dim=cfg.tokenizer.latent_dim,
                     skill_dim=cfg.skills.skill_dim)
    return HiMemWAM(cfg, spec, (submodules_fn or default_submodules)(cfg, spec))


def init_from_stage2(model, stage2_dir: str | os.PathLike) -> list[str]:
    """Copy encoder.* / planner.* / executor.* weights from the Stage II checkpoint by name; returns the keys loaded."""
    from himem.train.checkpoint import load_checkpoint

    state, _, _ = load_checkpoint(stage2_dir)
    own = model.state_dict()
    take = {k: v for k, v in state.items() if k.startswith(STAGE_PREFIXES)}
    missing = [k for k in own if k.startswith(STAGE_PREFIXES) and k not in take]
    if missing or not take:
        raise DataError(f"Stage II checkpoint {stage2_dir} does not match this model (missing {missing[:3] or 'all keys'}); "
                        "train Stage II with the same preset/overrides, or set memory.init_from_stage2=false")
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

    from himem.data.normalize import load_or_compute_stats
    from himem.stages.stage1 import require_store, split_episodes
    from himem.train.loop import Trainer
    from himem.train.resume import ResumeRules, run_data
    from himem.train.seed import seed_everything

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
    if cfg.memory.init_from_stage2 and s2.exists():  # a resumed checkpoint overwrites these weights
        init_from_stage2(model, s2)
        full["_stage3"]["initialised_from"] = str(s2)
    elif cfg.memory.freeze_encoder or cfg.memory.freeze_conv_stages:
        what = "freeze_encoder=true" if cfg.memory.freeze_encoder else f"freeze_conv_stages={cfg.memory.freeze_conv_stages}"
        off = "freeze_encoder=false" if cfg.memory.freeze_encoder else "freeze_conv_stages=0"
        raise DataError(f"memory.{what} keeps Stage II weights, but there is no Stage II checkpoint to take them from "
                        f"({s2}{' is not used: memory.init_from_stage2=false' if s2.exists() else ' does not exist'}); run Stage II "
                        f"first (or set memory.{off}, or memory.init_from_stage2=true)")
    else:  # no Stage II to take the encoder's palette from (a resumed checkpoint overwrites it)
        from himem.models.encoder import init_palette_from_store

        init_palette_from_store(model.encoder, store, cfg.data.cameras, cfg.data.image_size, train_eps, seed=cfg.seed)
    if point is not None and (use_feature_cache(cfg) or use_stem_cache(cfg)):
        from himem.train.checkpoint import load_safetensors
        from himem.train.resume import check_state

        # cache with the (frozen) encoder weights of the run being resumed (another shape: a named error)
        st = {k: v for k, v in load_safetensors(point.path / "model.safetensors").items() if k.startswith("encoder.")}
        check_state({k: v for k, v in model.state_dict().items() if k.startswith("encoder.")}, st, point, to_dict(cfg), out.name)
        model.load_state_dict(st, strict=False)
    full["_stage3"]["stem_cache"] = use_stem_cache(cfg)
    if use_feature_cache(cfg):  # encode every frame once with the frozen encoder; train without images
        feats = FeatureSource(model.encoder, store, cfg.data.cameras, cfg.data.image_size, stats, train_eps,
                              tokens=cfg.policy.planner_obs_tokens, progress=progress)
        sources.update(feats.sources())
    ds = build_dataset(cfg, store, stats, train_eps, sources, load_images=not use_feature_cache(cfg))
    if use_stem_cache(cfg):  # the frozen conv stages run once per frame (on the frames the dataset holds), not per step
        stem = StemSource(model.encoder, store, cfg.data.cameras, cfg.data.image_size, cfg.memory.freeze_conv_stages,
                          train_eps, progress=progress, frames_of=ds.frames,
                          cache_dir=Path(cache_dir or run / "cache") / "stem", order_seed=str(out))
        ds.sources.update(stem.sources())
    full["_stage3"]["window_length"] = ds.L
    trainer = Trainer(model, ds, cfg.train3, out, full, norm_stats=stats, seed=cfg.seed, progress=progress,
                      collate_fn=trim_collate(cfg.data.chunk), desc="stage3" if cfg.memory.enabled else "stage3_no_memory",
                      inputs=inputs, resume_rules=rules, batch_order=batch_order(cfg, ds))
    return trainer.fit(resume=point or False, stop_at=stop_at)
