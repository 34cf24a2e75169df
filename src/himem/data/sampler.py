"""Window sampler: fixed-length windows of L steps, padded and masked at episode ends.

One item per (episode, start step s): s in [0, T-1] ("all"), s = 0 ("episode"), or s = 0, W, 2W, ... < T
("consecutive", the windows an episode is cut into; ``StreamBatches`` plays them in order). Steps past the end of the episode are
padding: ``IN_EPISODE_MASK`` is False there, the arrays repeat the last valid row (images, proprio) or
are zero (actions, sources), and ``ACTIONS_MASK`` is False (so padding and action-free steps never
reach an action loss). Per-step sources (flow, latents, skill labels) may have fewer rows than
the episode (Z^l has T-1); each source gets its own row mask (``constants.mask_key(key)``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np
import torch
from torch.utils.data import Dataset

from himem import constants as C
from himem.data.normalize import Normalizer
from himem.data.store import EpisodeStore
from himem.data.transforms import frames_to_tensor, images_to_tensor
from himem.errors import DataError


class PerStepSource(Protocol):
    def read(self, episode_index: int, start: int, stop: int) -> np.ndarray:
        """Rows [start, stop) of this episode's per-step array (may be shorter near its end)."""


def _pad_rows(x: np.ndarray, L: int, mode: str) -> np.ndarray:
    n = x.shape[0]
    if n >= L:
        return x[:L]
    if mode == "edge" and n > 0:
        pad = np.repeat(x[-1:], L - n, axis=0)
    else:
        pad = np.zeros((L - n,) + x.shape[1:], x.dtype)
    return np.concatenate([x, pad], 0)


class WindowDataset(Dataset):
    def __init__(
        self,
        store: EpisodeStore,
        cameras: Sequence[str],
        length: int,
        image_size: int,
        stats: dict | None,
        episodes: Sequence[int] | None = None,
        sources: dict[str, PerStepSource] | None = None,
        in_memory: bool = True,
        starts: str = "all",
        load_images: bool = True,
        stride: int = 0,
        tail: int | None = None,
    ):
        """``starts``: "all" = every step s in [0, T-1]; "episode" = s = 0 only (whole-episode windows); "consecutive" =
        s = 0, stride, 2 stride, ... < T (an episode cut into windows of ``stride`` decision steps, each of length L =
        stride + K - 1 so the last chunk's targets reach the next window's first steps).

        ``tail``: None = every item has L rows. An int t = an item ends t rows after its last valid step (at most L
        rows): the rows a batch trimmed to its longest item keeps (``himem.data.collate.trim_collate`` pads the shorter
        items back, ``EDGE_PADDED`` keys with their last row), so whole-episode items of short episodes are not padded
        to the store's longest one and converted to floats only to be cut off again."""
        if length < 1:
            raise DataError(f"WindowDataset: length must be >= 1, got {length}")
        self.store, self.cameras, self.L, self.S = store, list(cameras), int(length), int(image_size)
        for c in self.cameras:
            if c not in store.cameras:
                raise DataError(
                    f"store {store.root}: camera {c!r} is not recorded (store cameras: {sorted(store.cameras)}); "
                    f"set data.cameras to a subset of them"
                )
        self.norm = Normalizer(stats)
        self.sources = dict(sources or {})
        self.load_images = load_images
        if tail is not None and tail < 0:
            raise DataError(f"WindowDataset: tail must be >= 0 rows (or None), got {tail}")
        self.tail = tail
        self.episodes = list(store.episode_indices() if episodes is None else episodes)
        if not self.episodes:
            raise DataError(f"store {store.root}: no episodes to sample from; collect some first")
        self.lengths = {i: store.info(i).length for i in self.episodes}
        if starts not in ("all", "episode", "consecutive"):
            raise DataError(f"WindowDataset: starts must be 'all', 'episode' or 'consecutive', got {starts!r}")
        if starts == "consecutive" and not 1 <= stride <= self.L:
            raise DataError(f"WindowDataset: starts='consecutive' needs 1 <= stride <= length={self.L}, got stride={stride}")
        self.index = [(i, s) for i in self.episodes for s in self._starts(self.lengths[i], starts, stride)]
        self._mem: dict[int, Any] = {}
        if in_memory:
            for i in self.episodes:
                self._mem[i] = self._load(i, 0, self.lengths[i])

    @staticmethod
    def _starts(T: int, starts: str, stride: int) -> range:
        return range(T) if starts == "all" else range(1) if starts == "episode" else range(0, T, stride)

    def episode_windows(self) -> list[list[int]]:
        """Per episode (in ``episodes`` order), the item indices of its windows, in step order."""
        by_episode: dict[int, list[int]] = {i: [] for i in self.episodes}
        for k, (i, _) in enumerate(self.index):
            by_episode[i].append(k)
        return [by_episode[i] for i in self.episodes]

    def frames(self, i: int) -> np.ndarray:
        """All frames of episode ``i``: (T, V, H, W, 3) uint8 in ``cameras`` order, from RAM when ``in_memory``."""
        ep = self._mem.get(i)
        if ep is None or not self.load_images:
            ep = self.store.read_episode(i, cameras=self.cameras)
        return stack_views(ep, self.cameras, self.S)

    def drop_images(self) -> None:
        """Stop loading frames (items carry no ``observation.images``) and free the ones held in RAM: for training on
        cached encoder passes that replace every read of the frames (Stage III's conv-stem and pixel-query caches)."""
        self.load_images = False
        self._mem = {i: dataclasses.replace(ep, images={}) for i, ep in self._mem.items()}

    def item_lengths(self) -> list[int]:
        """Valid (unpadded) steps of every item, in index order (for length-grouped batches)."""
        return [min(self.L, self.lengths[i] - s) for i, s in self.index]

    def _load(self, i: int, start: int, stop: int):
        ep = self.store.read_window(i, start, stop, cameras=self.cameras if self.load_images else [])
        return ep

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, k: int) -> dict[str, Any]:
        i, s = self.index[k]
        T = self.lengths[i]
        e = min(s + self.L, T)
        if i in self._mem:
            ep = self._mem[i]
            sl = slice(s, e)
        else:
            ep = self._load(i, s, e)
            sl = slice(0, e - s)
        n = e - s
        L = self.L if self.tail is None else min(self.L, n + self.tail)  # rows of this item
        inside = np.zeros(L, bool)
        inside[:n] = True
        proprio = _pad_rows(ep.proprio[sl], L, "edge")
        action = _pad_rows(ep.action[sl], L, "zero")
        amask = _pad_rows(ep.action_mask[sl], L, "zero") & inside
        item: dict[str, Any] = {
            C.OBS_PROPRIO: torch.from_numpy(self.norm.normalize(C.PROPRIO, proprio).astype(np.float32)),
            C.ACTIONS: torch.from_numpy((self.norm.normalize(C.ACTION, action) * amask[:, None]).astype(np.float32)),
            C.ACTIONS_MASK: torch.from_numpy(amask),
            C.IN_EPISODE_MASK: torch.from_numpy(inside),
            C.TIMESTEP: torch.from_numpy(np.minimum(np.arange(s, s + L), T - 1)),
            C.EPISODE_INDEX: torch.tensor(i),
            C.EPISODE_LENGTH: torch.tensor(T),
            C.OBS_INSTRUCTION: ep.instruction,
        }
        if self.load_images:
            views = {c: _pad_rows(ep.images[c][sl], L, "edge") for c in self.cameras}  # each (L, H_c, W_c, 3)
            item[C.OBS_IMAGES] = images_to_tensor(views, self.cameras, self.S)  # (L, V, 3, S, S), as at inference
        for key, src in self.sources.items():
            rows = np.asarray(src.read(i, s, e))
            r = min(rows.shape[0], L)
            m = np.zeros(L, bool)
            m[:r] = True
            padded = np.zeros((L, *rows.shape[1:]), np.float32)  # zero rows past the source's; converted as copied
            padded[:r] = rows[:r]
            item[key] = torch.from_numpy(padded)
            item[C.mask_key(key)] = torch.from_numpy(m)
        return item


# the rows an item gains when padded: a copy of its last row (observations, and the timestep, which stays at the
# episode's last step), zeros for everything else (actions, targets, masks)
EDGE_PADDED = (C.OBS_PROPRIO, C.OBS_IMAGES, C.TIMESTEP)


class EpochBatches:
    """Endless batches from a subclass's ``_epoch_batches(epoch)``, resumable at (epoch, offset): the position a
    checkpoint saves. Deterministic per epoch, so a resumed run yields exactly the batches an uninterrupted one would."""

    epoch: int
    offset: int

    def _epoch_batches(self, epoch: int) -> list[list[int]]:
        raise NotImplementedError

    def __iter__(self):
        while True:
            batches = self._epoch_batches(self.epoch)
            while self.offset < len(batches):
                b = batches[self.offset]
                self.offset += 1
                yield b
            self.epoch, self.offset = self.epoch + 1, 0


class StreamBatches(EpochBatches):
    """Endless seeded batches of item indices in which every batch row is a stream: row r of a batch holds the window
    that follows row r's window of the previous batch in the same episode, or, once that episode is done, the first
    window of the next episode (``memory.carry_across_windows`` carries the bank along a row; ``HiMemWAM``).

    Epoch e deals this rank's share of a permutation of the episodes, seeded by (seed, e), to the B rows: a row that
    finishes an episode takes the next one from the deal. Every row starts afresh at the epoch start, so (epoch, offset)
    is the whole position (saved in checkpoints, as ``ResumableBatches``'). The epoch lasts until every dealt
    episode is played to its end (and equally long on every rank, for DDP): a row with nothing left to take meanwhile
    replays episodes from the beginning of its rank's deal, in order, and what it has not finished when the epoch
    ends is cut. Every episode is played whole once per epoch; the replays are extra.

    ``windows``: per episode, the item indices of its windows in step order (``WindowDataset.episode_windows``).
    """

    def __init__(self, windows: Sequence[Sequence[int]], batch_size: int, seed: int, rank: int = 0, world: int = 1,
                 epoch: int = 0, offset: int = 0):
        self.windows = [list(w) for w in windows if len(w)]
        if not self.windows:
            raise DataError("StreamBatches: no episode has a window")
        if batch_size < 1 or world < 1 or not 0 <= rank < world:
            raise DataError(f"StreamBatches: bad batch_size={batch_size}, rank={rank} or world={world}")
        self.bs, self.seed, self.rank, self.world = int(batch_size), int(seed), int(rank), int(world)
        self.epoch, self.offset = epoch, offset

    def _deal(self, epoch: int) -> list[list[int]]:
        """Each rank's share of epoch ``epoch``'s episode permutation (the same on every rank)."""
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
        perm = torch.randperm(len(self.windows), generator=g).tolist()
        if len(perm) < self.world:  # fewer episodes than ranks: every rank plays them all
            return [perm for _ in range(self.world)]
        return [perm[r :: self.world] for r in range(self.world)]

    def _rows(self, deal: list[int], n_batches: int | None) -> tuple[list[list[int]], int]:
        """The B rows' streams of item indices for one rank's deal, and how many batches they need to play every dealt
        episode whole. With ``n_batches`` the streams are that long: replays of the deal fill them, then they are cut."""
        B = min(self.bs, len(deal))
        rows: list[list[int]] = [[] for _ in range(B)]

        def free_row() -> list[int]:  # the row that finishes its episodes first (the lowest on a tie)
            return rows[min(range(B), key=lambda j: (len(rows[j]), j))]

        for ep in deal:
            free_row().extend(self.windows[ep])
        need = max(len(r) for r in rows)
        n = need if n_batches is None else n_batches
        k = 0
        while min(len(r) for r in rows) < n:  # replays, in deal order
            free_row().extend(self.windows[deal[k % len(deal)]])
            k += 1
        return [r[:n] for r in rows], need

    def _epoch_batches(self, epoch: int) -> list[list[int]]:
        deals = self._deal(epoch)
        n = max(self._rows(d, None)[1] for d in deals)  # the longest rank's epoch: every rank runs as many batches
        rows, _ = self._rows(deals[self.rank], n)
        return [[row[b] for row in rows] for b in range(n)]

    def batches_per_epoch(self) -> int:
        return len(self._epoch_batches(self.epoch))



def stack_views(ep, cameras, image_size: int | None = None) -> np.ndarray:
    """An episode's frames of ``cameras``, view axis second: (T, V, H, W, 3) uint8.

    Views of different frame sizes (a LeRobot wrist camera beside a 640 x 480 scene camera) cannot share one array:
    each is then resized to ``image_size`` x ``image_size`` with the resize the model's input goes through
    (``frames_to_tensor``), so what follows sees the frames it would see at inference, up to uint8 rounding.
    """
    views = [np.asarray(ep.images[c]) for c in cameras]
    if len({v.shape[1:3] for v in views}) > 1:
        if image_size is None:
            raise DataError(f"cameras {list(cameras)} have frame sizes {[v.shape[1:3] for v in views]}; "
                            "pass image_size to bring them to one size (data.image_size)")
        views = [resize_view(v, image_size) for v in views]
    return np.stack(views, axis=1)


def resize_view(frames: np.ndarray, image_size: int) -> np.ndarray:
    """(T, H, W, 3) uint8 -> (T, S, S, 3) uint8 through ``frames_to_tensor`` (the model's own resize)."""
    if frames.shape[1:3] == (image_size, image_size):
        return frames
    t = frames_to_tensor(frames, image_size)  # (T, 3, S, S) in [0, 1]
    return t.mul_(255.0).round_().clamp_(0, 255).to(torch.uint8).movedim(-3, -1).numpy()


def chunk_targets(seq: torch.Tensor, mask: torch.Tensor, K: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-step chunks of K: (B, L, ...) , (B, L) -> (B, L-K+1, K, ...), (B, L-K+1, K).

    Chunk t holds seq[t : t+K]; the mask marks which of its entries are valid.
    """
    L = seq.shape[1]
    if L < K:
        raise DataError(f"chunk_targets: window length {L} is shorter than chunk K={K}")
    W = L - K + 1
    idx = torch.arange(W, device=seq.device)[:, None] + torch.arange(K, device=seq.device)[None, :]  # (W, K)
    return seq[:, idx], mask[:, idx]
