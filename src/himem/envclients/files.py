"""What both benchmark clients write: atomic files, the resumable episode log, and mp4 rollouts (numpy and imageio only)."""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np


def atomic_savez(path: Path, **arrays) -> None:
    """Written to a temporary name in the same folder and renamed: a kill leaves no half-written file."""
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}.npz")
    try:
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def atomic_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def append_row(path: Path, row: dict[str, Any]) -> None:
    """One JSON line, flushed and synced: a kill leaves at most a cut last line, which ``done_keys`` skips."""
    with path.open("a") as f:
        f.write(json.dumps(row) + "\n")
        f.flush()
        os.fsync(f.fileno())


def done_keys(path: Path, key: Callable[[dict[str, Any]], tuple]) -> set[tuple]:
    """``key(row)`` of every episode already in the log ``path``; a line cut by a kill is ignored (that episode reruns)."""
    if not path.exists():
        return set()
    out = set()
    for line in path.read_text().splitlines():
        try:
            out.add(key(json.loads(line)))
        except (ValueError, KeyError, TypeError):
            continue
    return out


def write_video(path: Path, frames: list[np.ndarray], fps: float, scale: int) -> Path:
    """Every second frame, each pixel repeated ``scale`` times a side, as an mp4 renamed into place."""
    import imageio.v2 as imageio  # lazy: imageio-ffmpeg is only needed where videos are asked for

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}.mp4")
    with imageio.get_writer(tmp, fps=fps, macro_block_size=1) as w:
        for f in frames[::2]:
            w.append_data(np.repeat(np.repeat(f, scale, 0), scale, 1) if scale > 1 else f)
    os.replace(tmp, path)
    return path
