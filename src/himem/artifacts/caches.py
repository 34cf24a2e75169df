"""Stage III's encoder caches: the frozen pass over every frame, run once before training instead of at every step.

    FeatureSource   x_t = E(o_t, p_t, l) (and the encoder tokens) of every step, in RAM (finetune.freeze_encoder)
    StemSource      the frozen conv stages' output of every frame (finetune.freeze_conv_stages), in RAM and, with a
                    cache directory, on disk: RUN/cache/stem/<key>/<episode>-<content hash>.npz
    ReadoutSource   the frozen pixel query's readout of every frame (policy.ground_freeze), in RAM

All are PerStepSources a WindowDataset takes (``sources()``). The on-disk stem cache is keyed by the frozen weights
(``stem_cache_key``) and each episode's content hash, so a file is only read back for the same weights and frames;
it is safe to delete between runs.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from himem import constants as C
from himem.data.normalize import Normalizer
from himem.data.sampler import stack_views
from himem.data.store import EpisodeStore, atomic_savez, remove_tmp_leftovers
from himem.data.transforms import frames_to_tensor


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
        out = {C.OBS_FEATURES: _ArraySource(self.x)}
        if self.tok:
            out[C.OBS_FEATURE_TOKENS] = _ArraySource(self.tok)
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
    """Cached output of the frozen first stages of the encoder's ConvEncoder (finetune.freeze_conv_stages = n) for every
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
        return {C.OBS_CONV_STEM: _ArraySource(self.rows)}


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


def readout_cacheable(cfg) -> bool:
    """Whether the pixel query's readout is fixed per frame, so ``ReadoutSource`` may stand in for it: the attention and
    the text encoder are frozen (policy.ground_freeze, which needs the grounding warmup), the frames are not augmented,
    and caching is on (finetune.cache_features)."""
    from himem.data.augment import Augment

    p = cfg.policy
    return (cfg.finetune.cache_features and p.ground_freeze and p.spatial_queries > 0 and p.spatial_source == "pixels"
            and Augment.from_config(cfg.data) is None)


class ReadoutSource:
    """The frozen pixel query's readout (``PixelQuery.readout``: per query the soft-argmax (x, y) and the attended RGB)
    of every frame under its episode's instruction: a PerStepSource of (T, V, Q*5) float32 rows, in RAM.

    With policy.ground_freeze the text encoder and the pixel query's attention keep the grounding warmup's weights,
    so what the attention reads is a fixed function of the frame and the instruction; only the readout MLP after it
    trains. Stage III (and Stage II's pretraining, after the warmup) computes it once per frame here instead of at every
    step, as ``StemSource`` does for the frozen conv stages; with both caches a Stage III batch needs no frames. Frames go through the sampler's own
    ``frames_to_tensor``, so the rows are what the live encoder computes on a batch (tested). A pass costs about one
    training epoch's pixel-query forward, and is redone by each process (it is not kept on disk).
    """

    def __init__(self, encoder, store: EpisodeStore, cameras, image_size: int, episodes, batch_steps: int = 64,
                 progress: bool = False, frames_of: Callable[[int], np.ndarray] | None = None,
                 desc: str = "stage3/pixel query"):
        """``frames_of(i) -> (T, V, H, W, 3)`` uint8 supplies an episode's frames (by default read from ``store``);
        ``desc`` names the progress bar."""
        import torch

        if frames_of is None:
            def frames_of(i):
                return stack_views(store.read_episode(i, cameras=cameras), cameras, image_size)

        query, text = encoder.spatial, encoder.text
        device = next(encoder.parameters()).device
        self.rows: dict[int, np.ndarray] = {}
        modes = (query.training, text.training)
        query.eval()
        text.eval()
        with torch.no_grad():
            conds: dict[str, torch.Tensor] = {}
            for i in _episode_bar([int(i) for i in episodes], desc, progress):
                instruction = store.info(i).instruction
                if instruction not in conds:
                    conds[instruction] = text([instruction])  # (1, D)
                frames = frames_of(i)  # (T, V, H, W, 3)
                out = []
                for a in range(0, len(frames), batch_steps):
                    img = frames_to_tensor(frames[a : a + batch_steps], image_size).to(device).flatten(0, 1)  # (n*V, 3, S, S)
                    r = query.readout(img, conds[instruction].expand(img.shape[0], -1))  # (n*V, Q*5)
                    out.append(r.reshape(-1, len(cameras), r.shape[-1]).float().cpu().numpy())
                self.rows[i] = np.concatenate(out)  # (T, V, Q*5)
        query.train(modes[0])
        text.train(modes[1])

    def sources(self) -> dict:
        return {C.OBS_SPATIAL_READOUT: _ArraySource(self.rows)}


class _ArraySource:
    """PerStepSource over per-episode arrays held in RAM: ``read(episode, start, stop)`` slices rows."""

    def __init__(self, arrays: dict[int, np.ndarray]):
        self.arrays = arrays

    def read(self, episode_index: int, start: int, stop: int) -> np.ndarray:
        return self.arrays[int(episode_index)][max(0, start) : max(0, stop)]
