"""The native episode store: one zarr v3 group per episode, chunked in time and blosc-compressed.

Layout::

    ROOT/store.json                  format, version, cameras {name: [H, W]}, proprio_dim, action_dim
    ROOT/episodes/000000/            one zarr group per finished episode
        zarr.json                    attrs: length, instruction, task, fps, metadata, content_hash
        images/<camera>              (T, H, W, 3) uint8, chunks (chunk_steps, H, W, 3)
        proprio, action, action_mask, extras/<name>
    ROOT/episodes/.tmp-*/            episodes being written (never listed)

Appending is atomic: an episode is written under a hidden temporary directory and renamed into
place only when complete, so a writer killed mid-append leaves nothing a reader can see. Parallel
writers (e.g. ``himem collect`` workers) race for the next index; a lost race retries the next one.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from himem import constants as C
from himem.data.schema import Episode
from himem.errors import DataError

FORMAT = "himem-store"
VERSION = 1
EP_DIR = "episodes"


def _codec():
    from zarr.codecs import BloscCodec

    return BloscCodec(cname="lz4", clevel=5, shuffle="bitshuffle")


def atomic_write_text(path: Path, text: str) -> None:
    """Write text to ``path`` through a temporary file and rename (readers never see half a file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def atomic_savez(path: Path, fsync: bool = True, **arrays) -> None:
    """``np.savez`` into ``path`` through ``.tmp-<id>-<name>`` in the same folder and a rename: a killed write leaves
    no file under ``path``, only a temporary one (``remove_tmp_leftovers``). ``fsync=False`` for caches whose reader
    checks what it reads (it costs ~40 ms a file on our VM)."""
    import numpy as np

    path = Path(path)
    tmp = path.with_name(f".tmp-{uuid.uuid4().hex[:8]}-{path.name}")
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def remove_tmp_leftovers(folder: Path, older_than_s: float | None = None) -> None:
    """Delete the ``.tmp-*`` files killed ``atomic_savez`` writes left in ``folder``: all of them, or with
    ``older_than_s`` only those older (a younger one may be another process's write in progress)."""
    import time

    for f in Path(folder).glob(".tmp-*"):
        try:
            if older_than_s is None or time.time() - f.stat().st_mtime > older_than_s:
                f.unlink()
        except FileNotFoundError:  # renamed or removed meanwhile by its writer
            pass


@dataclass(frozen=True)
class EpisodeInfo:
    index: int  # episode index in the store
    length: int  # T
    task: str
    instruction: str
    fps: float
    content_hash: str  # blake2b over the episode's arrays and text
    metadata: dict[str, Any]


class EpisodeStore:
    """Append-only store of episodes. Open an existing store, or create one with ``create``."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        meta_path = self.root / "store.json"
        if not meta_path.exists():
            raise DataError(
                f"store {self.root}: no store.json found; is this a himem store? Create one with "
                "EpisodeStore.create(root, ...) or `himem collect --out DIR`"
            )
        try:
            self.meta = json.loads(meta_path.read_text())
        except json.JSONDecodeError as e:
            raise DataError(f"store {self.root}: store.json is corrupt ({e}); restore it or re-collect the store") from None
        if self.meta.get("format") != FORMAT:
            raise DataError(f"store {self.root}: store.json format is {self.meta.get('format')!r}, expected {FORMAT!r}")
        self._info_cache: dict[int, EpisodeInfo] = {}
        self._groups: dict[int, Any] = {}

    # ---- creation ------------------------------------------------------------------------------
    @classmethod
    def create(
        cls,
        root: str | os.PathLike,
        cameras: dict[str, Sequence[int]],
        proprio_dim: int,
        action_dim: int,
        fps: float = 10.0,
        chunk_steps: int = 16,
        exist_ok: bool = False,
        info: dict[str, Any] | None = None,
    ) -> EpisodeStore:
        """Create an empty store. ``cameras`` maps camera name -> (H, W)."""
        root = Path(root)
        meta_path = root / "store.json"
        meta = {
            "format": FORMAT,
            "version": VERSION,
            "cameras": {k: [int(v[0]), int(v[1])] for k, v in cameras.items()},
            "proprio_dim": int(proprio_dim),
            "action_dim": int(action_dim),
            "fps": float(fps),
            "chunk_steps": int(chunk_steps),
            "info": info or {},
        }
        if meta_path.exists():
            old = json.loads(meta_path.read_text())
            same = {k: old.get(k) for k in ("cameras", "proprio_dim", "action_dim")} == {
                k: meta[k] for k in ("cameras", "proprio_dim", "action_dim")
            }
            if not exist_ok:
                raise DataError(f"store {root}: already exists; pass exist_ok=True to append, or choose another --out")
            if not same:
                raise DataError(
                    f"store {root}: exists with cameras/proprio_dim/action_dim "
                    f"{old.get('cameras')}/{old.get('proprio_dim')}/{old.get('action_dim')}, "
                    f"not {meta['cameras']}/{meta['proprio_dim']}/{meta['action_dim']}; use another --out"
                )
            return cls(root)
        (root / EP_DIR).mkdir(parents=True, exist_ok=True)
        atomic_write_text(meta_path, json.dumps(meta, indent=2))
        return cls(root)

    # ---- properties ----------------------------------------------------------------------------
    @property
    def cameras(self) -> dict[str, tuple[int, int]]:
        return {k: tuple(v) for k, v in self.meta["cameras"].items()}

    @property
    def proprio_dim(self) -> int:
        return int(self.meta["proprio_dim"])

    @property
    def action_dim(self) -> int:
        return int(self.meta["action_dim"])

    def episode_indices(self) -> list[int]:
        """Indices of finished episodes (temporary, in-progress directories are never listed)."""
        d = self.root / EP_DIR
        if not d.exists():
            return []
        out = []
        for p in d.iterdir():
            if p.name.isdigit() and (p / "zarr.json").exists():
                out.append(int(p.name))
        return sorted(out)

    def __len__(self) -> int:
        return len(self.episode_indices())

    def task_counts(self) -> dict[str, int]:
        """{task: number of finished episodes of it} (from the episodes' attributes; no arrays are read)."""
        return dict(Counter(self.info(i).task for i in self.episode_indices()))

    def fingerprint(self) -> str:
        """A hash of every episode's content hash: changes whenever episodes are added or altered."""
        h = hashlib.blake2b(digest_size=16)
        for i in self.episode_indices():
            h.update(f"{i}:{self.info(i).content_hash};".encode())
        return h.hexdigest()

    # ---- writing -------------------------------------------------------------------------------
    def append(self, episode: Episode) -> int:
        """Validate and atomically append one episode; returns its index."""
        import zarr

        name = f"store {self.root}: new episode (task {episode.task!r})"
        ep = episode.validated(name=name, action_dim=self.action_dim)
        for cam, (h, w) in self.cameras.items():
            if cam not in ep.images:
                raise DataError(
                    f"{name}: missing camera {cam!r} (store cameras: {sorted(self.cameras)}); record every camera or use another store"
                )
            if ep.images[cam].shape[1:3] != (h, w):
                raise DataError(
                    f"{name}: field 'images[{cam!r}]' has frame size {ep.images[cam].shape[1:3]}, the store expects {(h, w)}; resize before writing"
                )
        extra_cams = set(ep.images) - set(self.cameras)
        if extra_cams:
            raise DataError(f"{name}: unknown cameras {sorted(extra_cams)} (store cameras: {sorted(self.cameras)})")
        if ep.proprio.shape[1] != self.proprio_dim:
            raise DataError(f"{name}: field 'proprio' has dim {ep.proprio.shape[1]}, the store expects {self.proprio_dim}")

        T = ep.length
        cs = int(self.meta.get("chunk_steps", 16))
        hsh = hashlib.blake2b(digest_size=16)
        tmp = self.root / EP_DIR / f".tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        try:
            g = zarr.open_group(str(tmp), mode="w")

            def put(key: str, arr: np.ndarray, chunk0: int):
                arr = np.ascontiguousarray(arr)
                a = g.create_array(key, shape=arr.shape, chunks=(min(chunk0, T),) + arr.shape[1:], dtype=arr.dtype, compressors=_codec())
                a[...] = arr
                hsh.update(key.encode())
                hsh.update(arr.tobytes())

            for cam in self.cameras:
                put(f"{C.IMAGES}/{cam}", ep.images[cam], cs)
            put(C.PROPRIO, ep.proprio, 1024)
            put(C.ACTION, ep.action, 1024)
            put(C.ACTION_MASK, ep.action_mask, 1024)
            for k, v in ep.extras.items():
                put(f"extras/{k}", v, 1024)
            text = json.dumps([ep.instruction, ep.task, ep.fps, ep.metadata], sort_keys=True)
            hsh.update(text.encode())
            g.attrs.update(
                {
                    "length": T,
                    C.INSTRUCTION: ep.instruction,
                    C.TASK: ep.task,
                    C.FPS: ep.fps,
                    "metadata": ep.metadata,
                    "extras": sorted(ep.extras),
                    "content_hash": hsh.hexdigest(),
                }
            )
            # Commit: rename into the first free index. os.rename onto an existing non-empty dir fails.
            idx = (max(self.episode_indices(), default=-1)) + 1
            for _ in range(10000):
                dst = self.root / EP_DIR / f"{idx:06d}"
                try:
                    os.rename(tmp, dst)
                    return idx
                except OSError:
                    idx += 1
            raise DataError(f"store {self.root}: could not find a free episode index")  # pragma: no cover
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)

    def clean_tmp(self) -> int:
        """Remove leftovers of killed writers; returns how many were removed."""
        n = 0
        for p in (self.root / EP_DIR).glob(".tmp-*"):
            shutil.rmtree(p, ignore_errors=True)
            n += 1
        return n

    # ---- reading -------------------------------------------------------------------------------
    def _group(self, i: int):
        import zarr

        g = self._groups.get(i)
        if g is None:
            path = self.root / EP_DIR / f"{i:06d}"
            if not (path / "zarr.json").exists():
                raise DataError(f"store {self.root}: episode {i} does not exist (have {len(self)} episodes)")
            try:
                g = zarr.open_group(str(path), mode="r")
                _ = dict(g.attrs)["length"]
            except Exception as e:  # noqa: BLE001 (any zarr failure becomes the named error)
                raise DataError(
                    f"store {self.root}: episode {i} is corrupt ({type(e).__name__}: {e}); "
                    f"delete {path} and re-collect or re-import it"
                ) from None
            self._groups[i] = g
        return g

    def info(self, i: int) -> EpisodeInfo:
        inf = self._info_cache.get(i)
        if inf is None:
            a = dict(self._group(i).attrs)
            inf = EpisodeInfo(
                index=i,
                length=int(a["length"]),
                task=a[C.TASK],
                instruction=a[C.INSTRUCTION],
                fps=float(a[C.FPS]),
                content_hash=a["content_hash"],
                metadata=a.get("metadata", {}),
            )
            self._info_cache[i] = inf
        return inf

    def _read(self, i: int, key: str, start: int | None = None, stop: int | None = None) -> np.ndarray:
        g = self._group(i)
        T = self.info(i).length
        try:
            arr = g[key]
        except KeyError:
            raise DataError(f"store {self.root}: episode {i} has no field {key!r}; the episode is incomplete, re-collect it") from None
        if arr.shape[0] != T:
            raise DataError(f"store {self.root}: episode {i} field {key!r} has {arr.shape[0]} rows, expected length {T}; the file is truncated, re-collect it")
        try:
            return arr[slice(start, stop)]
        except Exception as e:  # noqa: BLE001 (any zarr failure becomes the named error)
            raise DataError(
                f"store {self.root}: episode {i} field {key!r} could not be read ({type(e).__name__}: {e}); "
                f"the file is corrupt or truncated: delete {self.root / EP_DIR / f'{i:06d}'} and re-collect it"
            ) from None

    def read_episode(self, i: int, cameras: Iterable[str] | None = None) -> Episode:
        """Read a whole episode back into an ``Episode``."""
        return self.read_window(i, 0, self.info(i).length, cameras)

    def read_window(self, i: int, start: int, stop: int, cameras: Iterable[str] | None = None) -> Episode:
        """Read steps [start, stop) of episode ``i`` (clipped to the episode)."""
        inf = self.info(i)
        cams = list(self.cameras) if cameras is None else list(cameras)
        for cam in cams:
            if cam not in self.cameras:
                raise DataError(f"store {self.root}: camera {cam!r} not in store cameras {sorted(self.cameras)}; fix the config's cameras list")
        start, stop = max(0, start), min(inf.length, stop)
        g = self._group(i)
        extras = {k: self._read(i, f"extras/{k}", start, stop) for k in dict(g.attrs).get("extras", [])}
        return Episode(
            images={c: self._read(i, f"{C.IMAGES}/{c}", start, stop) for c in cams},
            proprio=self._read(i, C.PROPRIO, start, stop),
            action=self._read(i, C.ACTION, start, stop),
            action_mask=self._read(i, C.ACTION_MASK, start, stop).astype(bool),
            instruction=inf.instruction,
            task=inf.task,
            fps=inf.fps,
            extras=extras,
            metadata=inf.metadata,
        )

    def check(self) -> list[str]:
        """Read every array of every episode; returns a list of problems (empty if healthy)."""
        problems = []
        for i in self.episode_indices():
            try:
                self._groups.pop(i, None)
                self._info_cache.pop(i, None)
                self.read_episode(i)
            except DataError as e:
                problems.append(str(e))
        return problems
