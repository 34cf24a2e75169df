"""Checkpoints: safetensors weights + JSON config + normalization stats + optimizer and RNG state.

A checkpoint is a directory written under a temporary name and renamed into place, so a killed
run never leaves a half checkpoint where a reader (or ``--resume``) would find it::

    RUN_DIR/checkpoints/step_000100/
        model.safetensors       model weights (no pickles anywhere)
        config.json             the full experiment config (+ himem version, stage, step)
        norm_stats.json         normalization statistics the model was trained with
        optimizer.safetensors   optimizer tensors, keyed by parameter name
        rng.safetensors         torch RNG states
        train_state.json        step, data position, optimizer hyper-parameters, numpy/python RNG
        <artifact>.safetensors  extra weights (e.g. Stage I's frozen flow decoder)
    RUN_DIR/checkpoints/LATEST  name of the newest complete checkpoint

``train_state.json`` also records what ``--resume`` checks (``himem.train.resume``): the effective TrainConfig
(``train``) and the data the run trains on (``inputs``: store fingerprint, episode lists). A checkpoint a disk
or a copy left incomplete is ``damaged`` (a missing file, JSON that does not parse, a safetensors file shorter than
its header says); ``--resume`` skips it for the newest intact one.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import torch

from himem.data.store import atomic_write_text
from himem.errors import DataError

CKPT_DIR = "checkpoints"
LATEST = "LATEST"


def save_safetensors(path: str | os.PathLike, tensors: dict[str, torch.Tensor], metadata: dict[str, str] | None = None) -> None:
    """Atomic safetensors write (tensors are copied to contiguous CPU memory first)."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    save_file({k: v.detach().cpu().contiguous().clone() for k, v in tensors.items()}, str(tmp), metadata=metadata)
    os.replace(tmp, path)


def load_safetensors(path: str | os.PathLike, device: str = "cpu") -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    path = Path(path)
    if not path.exists():
        raise DataError(f"checkpoint file {path} does not exist; train the stage that produces it first")
    try:
        return load_file(str(path), device=device)
    except Exception as e:  # noqa: BLE001 (any safetensors failure becomes the named error)
        raise DataError(f"checkpoint file {path} is corrupt ({type(e).__name__}: {e}); delete its directory {path.parent} "
                        "(`--resume` then continues from the newest intact checkpoint) or retrain") from None


# what every checkpoint directory holds (artifacts come on top), and the train_state.json keys a resume reads
CHECKPOINT_FILES = ("model.safetensors", "optimizer.safetensors", "rng.safetensors", "config.json", "norm_stats.json",
                    "train_state.json")
TRAIN_STATE_KEYS = ("step", "epoch", "offset", "optim", "sched_last_epoch", "numpy_rng", "python_rng")


def checkpoint_step(path: str | os.PathLike) -> int | None:
    """The step of a ``step_NNNNNN`` directory name (None for any other name)."""
    name = Path(path).name
    return int(name[5:]) if name.startswith("step_") and name[5:].isdigit() else None


def checkpoints(run_dir: str | os.PathLike) -> list[Path]:
    """Every ``step_*`` checkpoint directory of a run directory, newest (highest step) first."""
    d = Path(run_dir) / CKPT_DIR
    found = [x for x in d.glob("step_*") if x.is_dir() and checkpoint_step(x) is not None] if d.is_dir() else []
    return sorted(found, key=checkpoint_step, reverse=True)


def damage(ckpt_dir: str | os.PathLike) -> str | None:
    """Why a checkpoint directory cannot be resumed from (one phrase), or None when it is intact.

    Structural checks only, cheap enough to run on every checkpoint: each file exists, each JSON file parses
    (train_state.json with its keys), and each safetensors header parses and covers its file, which is what a
    truncated file fails. Tensor bytes are not read.
    """
    from safetensors import safe_open

    c = Path(ckpt_dir)
    for name in CHECKPOINT_FILES:
        if not (c / name).is_file():
            return f"{name} is missing"
    for name in ("config.json", "norm_stats.json", "train_state.json"):
        try:
            data = json.loads((c / name).read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            return f"{name} is truncated or corrupt ({type(e).__name__}: {e})"
        if name == "train_state.json":
            missing = [k for k in TRAIN_STATE_KEYS if not isinstance(data, dict) or k not in data]
            if missing:
                return f"train_state.json lacks {missing[0]!r}"
    for f in sorted(c.glob("*.safetensors")):
        try:
            with safe_open(str(f), "pt"):
                pass
        except Exception as e:  # noqa: BLE001 (any safetensors failure means this file cannot be loaded)
            return f"{f.name} is truncated or corrupt ({e})"
    return None


def latest_checkpoint(run_dir: str | os.PathLike) -> Path | None:
    """Newest complete checkpoint of a run directory (or None)."""
    d = Path(run_dir) / CKPT_DIR
    p = d / LATEST
    if p.exists():
        c = d / p.read_text().strip()
        if (c / "train_state.json").exists():
            return c
    cands = sorted(x for x in d.glob("step_*") if (x / "train_state.json").exists()) if d.exists() else []
    return cands[-1] if cands else None


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    """Accept a checkpoint dir or a run dir (newest checkpoint); clear error otherwise."""
    path = Path(path)
    if (path / "model.safetensors").exists():
        return path
    c = latest_checkpoint(path)
    if c is None:
        raise DataError(f"{path}: no checkpoint found (expected model.safetensors or {CKPT_DIR}/step_*); train it first or pass a checkpoint directory")
    return c


def load_checkpoint(ckpt_dir: str | os.PathLike, device: str = "cpu") -> tuple[dict[str, torch.Tensor], dict[str, Any], dict[str, Any] | None]:
    """(model state_dict, config dict, norm stats or None) of a checkpoint or run directory."""
    c = resolve_checkpoint(ckpt_dir)
    state = load_safetensors(c / "model.safetensors", device)
    try:
        config = json.loads((c / "config.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DataError(f"checkpoint {c}: config.json missing or corrupt ({e}); the checkpoint is incomplete") from None
    stats_p = c / "norm_stats.json"
    stats = json.loads(stats_p.read_text()) if stats_p.exists() else None
    return state, config, stats


def write_checkpoint(
    run_dir: Path,
    step: int,
    model_state: dict[str, torch.Tensor],
    config: dict[str, Any],
    norm_stats: dict[str, Any] | None,
    optim_tensors: dict[str, torch.Tensor],
    rng_tensors: dict[str, torch.Tensor],
    train_state: dict[str, Any],
    artifacts: dict[str, dict[str, torch.Tensor]] | None = None,
    keep_last: int = 2,
) -> Path:
    d = Path(run_dir) / CKPT_DIR
    d.mkdir(parents=True, exist_ok=True)
    # A run directory has one checkpoint writer (rank 0), so any other temporary checkpoint here is a killed write's
    # leftover (a whole model's size): remove it before writing the next.
    for left in d.glob(".step_*.tmp-*"):
        shutil.rmtree(left, ignore_errors=True)
    name = f"step_{step:06d}"
    tmp = d / f".{name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        save_safetensors(tmp / "model.safetensors", model_state)
        save_safetensors(tmp / "optimizer.safetensors", optim_tensors)
        save_safetensors(tmp / "rng.safetensors", rng_tensors)
        for k, v in (artifacts or {}).items():
            save_safetensors(tmp / f"{k}.safetensors", v)
        (tmp / "config.json").write_text(json.dumps(config, indent=2))
        (tmp / "norm_stats.json").write_text(json.dumps(norm_stats))
        (tmp / "train_state.json").write_text(json.dumps(train_state, indent=2))
        final = d / name
        if final.exists():
            shutil.rmtree(final)
        os.rename(tmp, final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    atomic_write_text(d / LATEST, name)
    olds = sorted(x for x in d.glob("step_*") if x.name != name)
    for x in olds[: max(0, len(olds) - (keep_last - 1))]:
        shutil.rmtree(x, ignore_errors=True)
    return final
