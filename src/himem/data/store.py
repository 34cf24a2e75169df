"""The native episode store: one zarr v3 group per episode, chunked in time and blosc-compressed.

Layout::

    ROOT/store.json                  format, version, cameras {name: [H, W]}, proprio_dim, action_dim
    ROOT/.store.lock                 flock-ed by a writer while it checks and commits (``EpisodeStore.lock``)
    ROOT/episodes/000000/            one zarr group per finished episode
        zarr.json                    attrs: length, instruction, task, fps, metadata, content_hash, chunk_crc32, key
        images/<camera>              (T, H, W, 3) uint8, chunks (chunk_steps, H, W, 3)
        proprio, action, action_mask, extras/<name>
    ROOT/episodes/.tmp-*/            episodes being written (never listed)
    ROOT/episodes/.tmp-*.lock        their owners: flock-ed by the live writer, holding its pid, host and start time

Appending is a commit, as in a database:

- The episode is written under a hidden temporary directory whose owner file the writer holds an ``flock`` on, so
  ``clean_tmp`` (``himem store clean``) removes only the directories of dead writers (the kernel drops a process's
  locks when it dies) and never one a live writer is filling.
- Before the commit the writer checks that every array and chunk file it wrote is still there; the commit itself is
  one ``os.rename`` to the next free index under the store lock. Only a rename collision (an older himem writing
  without the lock) is retried, a bounded number of times; any other OSError is a named DataError.
- ``append(episode, key=...)`` refuses to store a second episode with the same key (the check and the rename happen
  under the store lock), so concurrent ``himem collect --append`` runs store each (task, seed) once.
- Every array carries a CRC32 per time chunk (``chunk_crc32``) of the bytes written. Readers check the chunks they
  read, so a flipped byte, a truncated or deleted chunk file (which zarr would read back as its fill value: black
  frames, zero actions) or values written behind the store's back raise a DataError naming the episode, the field
  and the steps. ``check`` also recomputes each episode's ``content_hash``, looks for NaN/inf and reports episode
  directories that lost their ``zarr.json``.

Format compatibility: stores written before the checksums (no ``chunk_crc32`` attribute, no owner files) open and
read as before; for their episodes ``check`` recomputes the content hash, and readers still refuse NaN/inf in
proprio and action. The store version stays 1: the additions are attributes and files older readers ignore.
"""

from __future__ import annotations

import errno
import hashlib
import itertools
import json
import os
import shutil
import socket
import threading
import time
import uuid
import warnings
import zlib
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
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
STORE_LOCK = ".store.lock"
STALE_TMP_S = 3600.0  # a temporary directory without a usable owner is a leftover once it is this old (seconds)
STRAY_LOCK_S = 60.0  # an owner file without a directory and without an owner record is a leftover once this old
COMMIT_TRIES = 64  # renames that may collide with writers of an older himem (which take no store lock)
_COLLISION = (errno.EEXIST, errno.ENOTEMPTY)  # os.rename onto an existing, non-empty directory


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
    for f in Path(folder).glob(".tmp-*"):
        try:
            if older_than_s is None or time.time() - f.stat().st_mtime > older_than_s:
                f.unlink()
        except FileNotFoundError:  # renamed or removed meanwhile by its writer
            pass


# ---- locks and owners ----------------------------------------------------------------------------------------------
def _try_flock(fd: int) -> bool | None:
    """Take an exclusive flock on ``fd`` without waiting: True (taken), False (another open file holds it) or None
    (this filesystem has no flock; the caller falls back to the owner record)."""
    import fcntl

    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False
    except OSError as e:
        if e.errno in (errno.EAGAIN, errno.EACCES):
            return False
        return None


def _proc_start(pid: int) -> str | None:
    """The kernel's start time of process ``pid`` (field 22 of /proc/PID/stat), which tells a reused pid apart."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None


def _owner_record() -> dict[str, Any]:
    pid = os.getpid()
    return {"pid": pid, "host": socket.gethostname(), "proc_start": _proc_start(pid), "started": time.time()}


def _owner_alive(owner: dict[str, Any]) -> bool | None:
    """Whether the writer of an owner record still runs: True/False on its own host, None elsewhere (unknowable)."""
    if owner.get("host") != socket.gethostname() or not isinstance(owner.get("pid"), int):
        return None
    pid = owner["pid"]
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, as another user's process
        pass
    start = owner.get("proc_start")
    return start is None or _proc_start(pid) in (None, start)


def _read_owner(fd: int) -> dict[str, Any]:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        return json.loads(os.read(fd, 4096) or b"{}")
    except (OSError, ValueError):
        return {}


def _age_s(path: Path) -> float:
    """Seconds since anything under ``path`` last changed (a writer of an older himem touches files as it writes)."""
    newest = path.lstat().st_mtime
    for p in path.rglob("*"):
        try:
            newest = max(newest, p.lstat().st_mtime)
        except FileNotFoundError:
            pass
    return time.time() - newest


def _writer_dead(tmp: Path, fd: int | None, older_than_s: float) -> bool:
    """Whether the writer of temporary directory ``tmp`` (owner file open as ``fd``, None if there is none) is gone."""
    if fd is not None:
        got = _try_flock(fd)
        if got is False:  # held: a live writer
            return False
        owner = _read_owner(fd)
        if got and owner:  # free although its writer filled it in while holding it: that writer has died
            return True
        alive = _owner_alive(owner) if owner else None  # no flock here: the record decides where it can
        if alive is not None:
            return not alive
    # nothing tells: an older himem's directory, or an owner file not yet filled in; judge by age
    try:
        if tmp.exists():
            return _age_s(tmp) > older_than_s
        return fd is not None and time.time() - os.fstat(fd).st_mtime > min(older_than_s, STRAY_LOCK_S)
    except FileNotFoundError:
        return False


class _Owner:
    """A writer's claim on its temporary directory ``tmp``: the file ``tmp.lock`` beside it, created, flock-ed and
    filled with the owner record *before* the directory exists and removed after the directory is gone (renamed
    into the store or deleted). A live writer therefore always holds the lock of its directory."""

    def __init__(self, ep_dir: Path):
        for _ in range(16):
            name = f".tmp-{os.getpid()}-{uuid.uuid4().hex[:12]}"
            lock = ep_dir / f"{name}.lock"
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_RDWR, 0o644)
            got = _try_flock(fd)
            if got is False:  # a clean holds it, taking the new file for a leftover: leave that name to it
                os.close(fd)
                continue
            try:  # a clean may have removed the file between our open and our flock: then take a fresh name
                same = os.stat(lock).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            os.write(fd, json.dumps(_owner_record()).encode())
            self.fd, self.lock, self.tmp = fd, lock, ep_dir / name
            return
        raise DataError(f"store {ep_dir.parent}: could not claim a temporary episode directory in {ep_dir} (16 tries); "
                        "is another process removing files there? Stop it and retry")  # pragma: no cover

    def release(self) -> None:
        try:
            self.lock.unlink()
        except FileNotFoundError:
            pass
        os.close(self.fd)


class _ChunkFiles:
    """One array of an episode read straight from its chunk files, for the layout this store writes: zarr v3, a
    regular grid chunked in time only, the default ``c/<j>/0/...`` chunk keys, and the codecs bytes (little-endian)
    + blosc. ``shape``, ``chunks`` and ``[start:stop]`` as a zarr array (a missing chunk file reads as the fill value,
    as zarr reads it). Reading this way skips zarr's async machinery, which is most of the cost of reading a small
    episode (two cameras of 32 px frames, ~30 steps: 7.2 ms through zarr, 0.7 ms here, ``benchmarks/bench_store_read.py``);
    ``_EpisodeGroup`` uses zarr for anything else."""

    def __init__(self, path: Path, shape: tuple[int, ...], chunks: tuple[int, ...], dtype: np.dtype, fill):
        self.path, self.shape, self.chunks, self.dtype, self.fill = path, shape, chunks, dtype, fill

    @classmethod
    def from_meta(cls, path: Path, meta: dict) -> _ChunkFiles | None:
        """The reader for an array's zarr.json, or None where its layout is not the one this store writes."""
        try:
            if meta.get("zarr_format") != 3 or meta.get("node_type") != "array" or meta.get("storage_transformers"):
                return None
            grid, keys, codecs = meta["chunk_grid"], meta["chunk_key_encoding"], meta["codecs"]
            if grid["name"] != "regular" or keys["name"] != "default" or keys.get("configuration", {}).get("separator", "/") != "/":
                return None
            if [c["name"] for c in codecs] != ["bytes", "blosc"] or not isinstance(meta["data_type"], str):
                return None
            dtype = np.dtype(meta["data_type"])
            if dtype.itemsize > 1 and codecs[0].get("configuration", {}).get("endian", "little") != "little":
                return None
            shape, chunks = tuple(int(n) for n in meta["shape"]), tuple(int(n) for n in grid["configuration"]["chunk_shape"])
            if not shape or len(chunks) != len(shape) or chunks[1:] != shape[1:] or chunks[0] <= 0:
                return None
            fill = meta["fill_value"]
            fill = float(fill) if isinstance(fill, str) else fill  # "NaN", "Infinity"
            return cls(path, shape, chunks, dtype, fill)
        except (KeyError, TypeError, ValueError, AttributeError):
            return None

    def _chunk(self, j: int) -> np.ndarray:
        from numcodecs import blosc

        f = self.path.joinpath("c", str(j), *["0"] * (len(self.shape) - 1))
        try:
            buf = f.read_bytes()
        except FileNotFoundError:
            return np.full(self.chunks, self.fill, dtype=self.dtype)
        return np.frombuffer(blosc.decompress(buf), dtype=self.dtype).reshape(self.chunks)

    def __getitem__(self, sl: slice) -> np.ndarray:
        if not isinstance(sl, slice):
            raise TypeError("_ChunkFiles reads row ranges: arr[start:stop]")
        start, stop, step = sl.indices(self.shape[0])
        if step != 1:
            raise ValueError("_ChunkFiles reads contiguous row ranges")
        if stop <= start:
            return np.empty((0, *self.shape[1:]), dtype=self.dtype)
        c = self.chunks[0]
        j0, j1 = start // c, -(-stop // c)
        parts = [self._chunk(j) for j in range(j0, j1)]
        block = parts[0] if len(parts) == 1 else np.concatenate(parts)
        return np.array(block[start - j0 * c : stop - j0 * c])  # a writable copy, as zarr returns


class _EpisodeGroup:
    """An episode's group, opened from its zarr.json: ``attrs``, and ``g[key]`` an array (``_ChunkFiles``, or a zarr
    array where the layout is another)."""

    def __init__(self, path: Path):
        meta = json.loads((path / "zarr.json").read_text())
        if not isinstance(meta, dict) or meta.get("zarr_format") != 3 or meta.get("node_type") != "group":
            raise ValueError("zarr.json is not a zarr v3 group")
        self.path, self.attrs, self._zarr = path, meta.get("attributes", {}), None
        self._arrays: dict[str, Any] = {}  # key -> its reader, so an array's zarr.json is parsed once (episodes are immutable)

    def __getitem__(self, key: str):
        arr = self._arrays.get(key)
        if arr is None:
            arr = self._arrays[key] = self._open(key)
        return arr

    def _open(self, key: str):
        p = self.path / key
        try:
            meta = json.loads((p / "zarr.json").read_text())
        except FileNotFoundError:
            raise KeyError(key) from None
        arr = _ChunkFiles.from_meta(p, meta) if isinstance(meta, dict) else None
        if arr is not None:
            return arr
        if self._zarr is None:
            import zarr

            self._zarr = zarr.open_group(str(self.path), mode="r")
        return self._zarr[key]


@dataclass(frozen=True)
class EpisodeInfo:
    index: int  # episode index in the store
    length: int  # T
    task: str
    instruction: str
    fps: float
    content_hash: str  # blake2b over the episode's arrays and text
    metadata: dict[str, Any]
    key: str | None = None  # the unique key it was appended with (e.g. collect's task and seed), None if none


def _check_meta(root: Path, meta: dict) -> None:
    """Refuse a store.json that lacks a field readers need, naming the field (instead of a KeyError later)."""
    fix = "restore store.json from a copy, or re-create the store"
    cams = meta.get("cameras")
    if not isinstance(cams, dict) or not cams or not all(
        isinstance(v, (list, tuple)) and len(v) == 2 and all(isinstance(x, int) and x > 0 for x in v) for v in cams.values()
    ):
        raise DataError(f"store {root}: store.json field 'cameras' must map each camera name to [H, W], got {cams!r}; {fix}")
    for k in ("proprio_dim", "action_dim"):
        v = meta.get(k)
        if not isinstance(v, int) or isinstance(v, bool) or v < 0:
            raise DataError(f"store {root}: store.json field {k!r} must be an integer >= 0, got {v!r}; {fix}")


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
        if not isinstance(self.meta, dict) or self.meta.get("format") != FORMAT:
            fmt = self.meta.get("format") if isinstance(self.meta, dict) else type(self.meta).__name__
            raise DataError(f"store {self.root}: store.json format is {fmt!r}, expected {FORMAT!r}")
        _check_meta(self.root, self.meta)
        self._info_cache: dict[int, EpisodeInfo] = {}
        self._groups: dict[int, Any] = {}
        self._crcs: dict[int, dict[str, list[int]]] = {}
        self._verified: dict[int, set[tuple[str, int]]] = {}  # episode -> (field, chunk) whose checksum matched once
        self._warned_damaged: set[str] = set()
        self._lock_mutex = threading.RLock()
        self._lock_depth = 0

    def __getstate__(self) -> dict[str, Any]:
        # picklable, as before the lock (spawned DataLoader workers and pools receive stores): a copy holds no lock
        state = dict(self.__dict__)
        del state["_lock_mutex"]
        state["_lock_depth"] = 0
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._lock_mutex = threading.RLock()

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
        exists_fix: str | None = None,
    ) -> EpisodeStore:
        """Create an empty store. ``cameras`` maps camera name -> (H, W).

        ``exists_fix`` is the advice of the "already exists" error (a CLI passes its own flags, e.g. ``--append``);
        the default names this function's arguments.
        """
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
            if not exist_ok:
                fix = exists_fix or "open it with EpisodeStore(root), pass exist_ok=True to append to it, or choose another root"
                raise DataError(f"store {root}: already exists; {fix}")
            old = cls(root)  # a named error if its store.json is corrupt
            keys = ("cameras", "proprio_dim", "action_dim")
            if {k: old.meta.get(k) for k in keys} != {k: meta[k] for k in keys}:
                raise DataError(
                    f"store {root}: exists with cameras/proprio_dim/action_dim "
                    f"{old.meta.get('cameras')}/{old.meta.get('proprio_dim')}/{old.meta.get('action_dim')}, "
                    f"not {meta['cameras']}/{meta['proprio_dim']}/{meta['action_dim']}; write to another store directory"
                )
            return old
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

    def _scan(self) -> tuple[list[int], list[str]]:
        """(indices of finished episodes, names of episode directories that lost their zarr.json)."""
        d = self.root / EP_DIR
        if not d.exists():
            return [], []
        good, damaged = [], []
        for p in d.iterdir():
            if p.name.isdigit():
                if (p / "zarr.json").exists():
                    good.append(int(p.name))
                else:
                    damaged.append(p.name)
        return sorted(good), sorted(damaged)

    def episode_indices(self) -> list[int]:
        """Indices of finished episodes (temporary, in-progress directories are never listed).

        An episode directory without its ``zarr.json`` cannot be read, so it is not listed either, but never
        silently: a warning names it (once per store object) and ``check`` reports it.
        """
        good, damaged = self._scan()
        new = [n for n in damaged if n not in self._warned_damaged]
        if new:
            self._warned_damaged.update(new)
            warnings.warn(f"store {self.root}: episode directories {new} have no zarr.json and are skipped (damaged); "
                          "run `himem store check` and re-collect or re-import them", RuntimeWarning, stacklevel=2)
        return good

    def damaged_episodes(self) -> list[str]:
        """Names of the episode directories without a ``zarr.json`` (their metadata is lost; readers skip them)."""
        return self._scan()[1]

    def __len__(self) -> int:
        return len(self.episode_indices())

    def task_counts(self) -> dict[str, int]:
        """{task: number of finished episodes of it} (from the episodes' attributes; no arrays are read)."""
        return dict(Counter(self.info(i).task for i in self.episode_indices()))

    def fingerprint(self) -> str:
        """A hash of every episode's content hash: changes whenever episodes are added, removed or replaced.

        It reads no arrays (it keys every derived cache and is computed often). That an episode's arrays still match
        its content hash is what the per-chunk checksums guarantee on every read, and what ``check`` verifies.
        """
        h = hashlib.blake2b(digest_size=16)
        for i in self.episode_indices():
            h.update(f"{i}:{self.info(i).content_hash};".encode())
        return h.hexdigest()

    # ---- the store lock ------------------------------------------------------------------------
    @contextmanager
    def lock(self, timeout_s: float = 300.0) -> Iterator[None]:
        """Hold the store-wide writer lock (an flock on ``ROOT/.store.lock``) for a check-and-commit section.

        Re-entrant within this object (threads included); readers never take it. On a filesystem without flock the
        section runs unlocked (the commit's rename still gives every episode its own index).
        """
        with self._lock_mutex:
            if self._lock_depth:
                self._lock_depth += 1
                try:
                    yield
                finally:
                    self._lock_depth -= 1
                return
            path = self.root / STORE_LOCK
            try:
                fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o644)
            except OSError as e:
                raise DataError(f"store {self.root}: cannot open the writer lock {path} ({type(e).__name__}: {e}); "
                                "writing needs a writable store directory") from None
            try:
                deadline = time.monotonic() + timeout_s
                while _try_flock(fd) is False:
                    if time.monotonic() > deadline:
                        raise DataError(f"store {self.root}: the writer lock {path} has been held by another process for "
                                        f"{timeout_s:.0f} s; wait for that writer to finish (a lock dies with its process)")
                    time.sleep(0.005)
                self._lock_depth = 1
                try:
                    yield
                finally:
                    self._lock_depth = 0
            finally:
                os.close(fd)  # drops the flock

    # ---- writing -------------------------------------------------------------------------------
    def append(self, episode: Episode, key: str | None = None) -> int:
        """Validate and atomically append one episode; returns its index.

        With ``key`` (e.g. ``"collect/press_button/seed=3"``), an episode already stored under the same key is not
        stored again: its index is returned instead (the check and the commit hold the store lock, so concurrent
        writers of the same key store it once).
        """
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
        metadata = json.loads(json.dumps(ep.metadata))  # as the attributes hold it, so check recomputes the same hash

        T = ep.length
        cs = int(self.meta.get("chunk_steps", 16))
        hsh = hashlib.blake2b(digest_size=16)
        crcs: dict[str, list[int]] = {}
        files: list[str] = []  # every file the episode must have when it is committed
        ep_dir = self.root / EP_DIR
        try:
            ep_dir.mkdir(parents=True, exist_ok=True)
            owner = _Owner(ep_dir)
        except OSError as e:
            raise DataError(f"{name}: cannot write in {ep_dir} ({type(e).__name__}: {e}); check the store's permissions "
                            "and disk, or write to another store directory") from None
        tmp = owner.tmp
        try:
            try:
                g = zarr.open_group(str(tmp), mode="w")

                def put(k: str, arr: np.ndarray, chunk0: int):
                    arr = np.ascontiguousarray(arr)
                    c = min(chunk0, T)
                    # every chunk is written, even one equal to the fill value, so a missing chunk file is damage
                    a = g.create_array(k, shape=arr.shape, chunks=(c,) + arr.shape[1:], dtype=arr.dtype, compressors=_codec(),
                                       config={"write_empty_chunks": True})
                    a[...] = arr
                    hsh.update(k.encode())
                    hsh.update(arr.tobytes())
                    crcs[k] = [zlib.crc32(arr[j : j + c]) for j in range(0, T, c)]
                    files.append(f"{k}/zarr.json")
                    files.extend(f"{k}/{a.metadata.encode_chunk_key((j,) + (0,) * (arr.ndim - 1))}" for j in range(len(crcs[k])))

                for cam in self.cameras:
                    put(f"{C.IMAGES}/{cam}", ep.images[cam], cs)
                put(C.PROPRIO, ep.proprio, 1024)
                put(C.ACTION, ep.action, 1024)
                put(C.ACTION_MASK, ep.action_mask, 1024)
                for k in sorted(ep.extras):  # sorted: check recomputes the hash in this order
                    put(f"extras/{k}", ep.extras[k], 1024)
                text = json.dumps([ep.instruction, ep.task, ep.fps, metadata], sort_keys=True)
                hsh.update(text.encode())
                attrs = {
                    "length": T,
                    C.INSTRUCTION: ep.instruction,
                    C.TASK: ep.task,
                    C.FPS: ep.fps,
                    "metadata": metadata,
                    "extras": sorted(ep.extras),
                    "content_hash": hsh.hexdigest(),
                    "chunk_crc32": crcs,
                }
                if key is not None:
                    attrs["key"] = str(key)
                g.attrs.update(attrs)
            except OSError as e:
                raise DataError(f"{name}: writing it under {tmp} failed ({type(e).__name__}: {e}); nothing was stored. "
                                "Check the disk (space, permissions) and whether another process removes files there") from None
            missing = [f for f in ["zarr.json", *files] if not (tmp / f).is_file()]
            if missing:
                raise DataError(f"{name}: {len(missing)} of its files vanished while it was written (first: {tmp / missing[0]}); "
                                "nothing was stored. Another process removes files in the store; stop it and retry")
            with self.lock():
                if key is not None:
                    dup = self.find_key(key)
                    if dup is not None:
                        return dup
                return self._commit(tmp, name)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
            owner.release()

    def _commit(self, tmp: Path, name: str) -> int:
        """Rename ``tmp`` to the next free index (the caller holds the store lock)."""
        for _ in range(COMMIT_TRIES):
            idx = self._next_index()
            dst = self.root / EP_DIR / f"{idx:06d}"
            try:
                os.rename(tmp, dst)
                return idx
            except OSError as e:
                if e.errno in _COLLISION:  # a writer without the store lock (an older himem) took idx first
                    continue
                raise DataError(f"{name}: committing it ({tmp.name} -> {dst.name}) failed ({type(e).__name__}: "
                                f"{e.strerror or e}); nothing was stored. Check the store's permissions and disk") from None
        raise DataError(f"{name}: {COMMIT_TRIES} commits in a row lost the race for the next episode index to other "
                        "writers; nothing was stored. Retry, or use fewer parallel writers")

    def _next_index(self) -> int:
        """One past the highest index in use, damaged episode directories included (their index stays taken)."""
        good, damaged = self._scan()
        return max([*good, *(int(n) for n in damaged)], default=-1) + 1

    def find_key(self, key: str) -> int | None:
        """Index of the episode appended with ``key``, or None."""
        for i in self.episode_indices():
            try:
                if self.info(i).key == key:
                    return i
            except DataError:  # an unreadable episode's key is unknown; `store check` reports it
                continue
        return None

    def clean_tmp(self, older_than_s: float = STALE_TMP_S) -> int:
        """Remove the temporary directories of dead writers; returns how many were removed.

        A directory whose owner file is flock-ed belongs to a live writer and is kept. One whose lock is free was
        left by a dead one (the kernel drops a dead process's locks) and is removed. Without a usable lock (a
        directory of an older himem, or a filesystem without flock), a directory is removed only if its owner record
        names a dead process on this host, or if nothing in it changed for ``older_than_s`` seconds.
        """
        d = self.root / EP_DIR
        if not d.exists():
            return 0
        n = 0
        for p in sorted(d.glob(".tmp-*")):
            if p.name.endswith(".lock"):
                if not p.with_name(p.name[: -len(".lock")]).exists():
                    n += self._reap(p.with_name(p.name[: -len(".lock")]), p, older_than_s)
            elif p.is_dir():
                n += self._reap(p, p.with_name(p.name + ".lock"), older_than_s)
        return n

    def _reap(self, tmp: Path, lock: Path, older_than_s: float) -> bool:
        """Remove ``tmp`` and its owner file ``lock`` if their writer is dead; True if a directory was removed."""
        try:
            fd = os.open(lock, os.O_RDONLY)
        except FileNotFoundError:
            fd = None
        try:
            if not _writer_dead(tmp, fd, older_than_s):
                return False
            existed = tmp.exists()
            shutil.rmtree(tmp, ignore_errors=True)
            if fd is not None:  # still holding its flock, so no writer can be claiming this name now
                try:
                    lock.unlink()
                except FileNotFoundError:
                    pass
            return existed
        finally:
            if fd is not None:
                os.close(fd)

    # ---- reading -------------------------------------------------------------------------------
    def _path(self, i: int) -> Path:
        return self.root / EP_DIR / f"{i:06d}"

    def _group(self, i: int) -> _EpisodeGroup:
        g = self._groups.get(i)
        if g is None:
            path = self._path(i)
            if not (path / "zarr.json").exists():
                raise DataError(f"store {self.root}: episode {i} does not exist (have {len(self)} episodes)")
            try:
                g = _EpisodeGroup(path)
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
            try:
                inf = EpisodeInfo(
                    index=i,
                    length=int(a["length"]),
                    task=a[C.TASK],
                    instruction=a[C.INSTRUCTION],
                    fps=float(a[C.FPS]),
                    content_hash=a["content_hash"],
                    metadata=a.get("metadata", {}),
                    key=a.get("key"),
                )
            except (KeyError, TypeError, ValueError) as e:
                raise DataError(f"store {self.root}: episode {i} has incomplete attributes in zarr.json ({type(e).__name__}: "
                                f"{e}); delete {self._path(i)} and re-collect or re-import it") from None
            self._info_cache[i] = inf
            crcs = a.get("chunk_crc32")
            self._crcs[i] = crcs if isinstance(crcs, dict) else {}
        return inf

    def _forget(self, i: int) -> None:
        """Drop what this object cached about episode ``i`` (so the next read opens and verifies it afresh)."""
        self._groups.pop(i, None)
        self._info_cache.pop(i, None)
        self._crcs.pop(i, None)
        self._verified.pop(i, None)

    def _read(self, i: int, key: str, start: int | None = None, stop: int | None = None) -> np.ndarray:
        g = self._group(i)
        T = self.info(i).length
        try:
            arr = g[key]
        except KeyError:
            raise DataError(f"store {self.root}: episode {i} has no field {key!r}; the episode is incomplete, re-collect it") from None
        if arr.shape[0] != T:
            raise DataError(f"store {self.root}: episode {i} field {key!r} has {arr.shape[0]} rows, expected length {T}; the file is truncated, re-collect it")
        start, stop, _ = slice(start, stop).indices(T)
        stop = max(start, stop)
        crcs = self._crcs.get(i, {}).get(key)
        try:
            out = arr[start:stop] if crcs is None or start == stop else self._read_verified(i, key, arr, crcs, start, stop)
        except DataError:
            raise
        except Exception as e:  # noqa: BLE001 (any zarr failure becomes the named error)
            raise DataError(
                f"store {self.root}: episode {i} field {key!r} could not be read ({type(e).__name__}: {e}); "
                f"the file is corrupt or truncated: delete {self._path(i)} and re-collect it"
            ) from None
        if key in (C.PROPRIO, C.ACTION) and out.dtype.kind == "f" and out.size:
            bad = ~np.isfinite(out.reshape(len(out), -1)).all(axis=1)
            if bad.any():  # appends refuse these, so they were written into the store afterwards
                raise DataError(f"store {self.root}: episode {i} field {key!r} has NaN/inf at step {start + int(np.argmax(bad))}, "
                                f"written after the episode was stored; delete {self._path(i)} and re-collect or re-import it")
        return out

    def _read_verified(self, i: int, key: str, arr, crcs: list[int], start: int, stop: int) -> np.ndarray:
        """Rows [start, stop) of ``arr``, after checking the CRC32 of every chunk they touch (once per chunk and store
        object: zarr decodes whole chunks anyway, so the check costs a hash of bytes already in memory)."""
        T = arr.shape[0]
        c = int(arr.chunks[0])
        if len(crcs) != -(-T // c):
            raise DataError(f"store {self.root}: episode {i} field {key!r} has {-(-T // c)} chunks but {len(crcs)} "
                            f"checksums; its zarr.json was altered: delete {self._path(i)} and re-collect or re-import it")
        j0, j1 = start // c, -(-stop // c)
        seen = self._verified.setdefault(i, set())
        todo = [j for j in range(j0, j1) if (key, j) not in seen]
        if not todo:
            return arr[start:stop]
        lo = j0 * c
        block = arr[lo : min(T, j1 * c)]
        for j in todo:
            if zlib.crc32(np.ascontiguousarray(block[(j - j0) * c : (j - j0 + 1) * c])) != crcs[j]:
                raise DataError(
                    f"store {self.root}: episode {i} field {key!r} steps {j * c}-{min(T, (j + 1) * c) - 1} do not match "
                    "their checksum (a chunk file was changed, truncated or deleted after the episode was written); "
                    f"delete {self._path(i)} and re-collect or re-import it"
                )
            seen.add((key, j))
        out = block[start - lo : stop - lo]
        return out.copy() if len(out) < len(block) else out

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

    # ---- verification --------------------------------------------------------------------------
    def verify(self, i: int) -> None:
        """Check episode ``i`` end to end, or raise a DataError naming it: every array reads back (and matches its
        chunk checksums), float arrays hold no NaN/inf, and the recomputed content hash equals the stored one."""
        self._forget(i)
        inf = self.info(i)
        ep = self.read_episode(i)
        for k, v in [(C.PROPRIO, ep.proprio), (C.ACTION, ep.action), *((f"extras/{k}", v) for k, v in ep.extras.items())]:
            if v.dtype.kind == "f" and v.size:
                bad = ~np.isfinite(v.reshape(len(v), -1)).all(axis=1)
                if bad.any():
                    raise DataError(f"store {self.root}: episode {i} field {k!r} has NaN/inf at step {int(np.argmax(bad))}; "
                                    f"delete {self._path(i)} and re-collect or re-import it")
        if not self._hash_matches(i, ep, inf.content_hash):
            raise DataError(f"store {self.root}: episode {i} no longer matches its content_hash {inf.content_hash} (its arrays or "
                            f"attributes changed after it was written); delete {self._path(i)} and re-collect or re-import it")

    def _hash_matches(self, i: int, ep: Episode, want: str) -> bool:
        """Recompute the content hash as ``append`` did. Episodes written before the checksums hashed their extras in
        the order the caller gave them, which is not recorded: every order is tried (up to 7 extras)."""
        h = hashlib.blake2b(digest_size=16)
        for k, v in [*((f"{C.IMAGES}/{c}", ep.images[c]) for c in self.cameras), (C.PROPRIO, ep.proprio),
                     (C.ACTION, ep.action), (C.ACTION_MASK, ep.action_mask)]:
            h.update(k.encode())
            h.update(np.ascontiguousarray(v).tobytes())
        text = json.dumps([ep.instruction, ep.task, ep.fps, ep.metadata], sort_keys=True).encode()
        names = sorted(ep.extras)
        orders = [names] if self._crcs.get(i) else itertools.islice(itertools.permutations(names), 5040)
        for order in orders:
            h2 = h.copy()
            for k in order:
                h2.update(f"extras/{k}".encode())
                h2.update(np.ascontiguousarray(ep.extras[k]).tobytes())
            h2.update(text)
            if h2.hexdigest() == want:
                return True
        return False

    def check(self) -> list[str]:
        """Verify every episode (``verify``) and look for damaged episode directories; returns the problems, one line
        each naming the episode (empty if healthy)."""
        problems = [
            f"store {self.root}: episode directory {self.root / EP_DIR / n} has no zarr.json (its attributes are lost, so "
            "readers skip it); delete it and re-collect or re-import that episode"
            for n in self.damaged_episodes()
        ]
        for i in self._scan()[0]:
            try:
                self.verify(i)
            except DataError as e:
                problems.append(str(e))
        return problems
