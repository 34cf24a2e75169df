"""Plain functions shared by training and inference: raw frames/proprio -> model tensors.

The sampler (training) and the policy (inference) both call these, so a model never sees a
difference between the two paths.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from himem.errors import DataError


def frames_to_tensor(frames: np.ndarray, image_size: int) -> torch.Tensor:
    """(..., H, W, 3) uint8 -> (..., 3, S, S) float32 in [0, 1], resized (area) if H, W != S."""
    if frames.dtype != np.uint8 or frames.shape[-1] != 3:
        raise DataError(f"frames: expected (..., H, W, 3) uint8, got {frames.shape} {frames.dtype}")
    t = torch.from_numpy(np.ascontiguousarray(frames)).float().div_(255.0)
    t = t.movedim(-1, -3)  # (..., 3, H, W)
    H, W = t.shape[-2:]
    if (H, W) != (image_size, image_size):
        lead = t.shape[:-3]
        t = F.interpolate(t.reshape(-1, 3, H, W), size=(image_size, image_size), mode="area" if H >= image_size else "bilinear")
        t = t.reshape(*lead, 3, image_size, image_size)
    return t


def images_to_tensor(images: Mapping[str, np.ndarray], cameras: Sequence[str], image_size: int) -> torch.Tensor:
    """{camera: (..., H, W, 3) uint8} -> (..., V, 3, S, S) float in config camera order."""
    missing = [c for c in cameras if c not in images]
    if missing:
        raise DataError(
            f"observation: missing camera {missing[0]!r} (got {sorted(images)}, the policy was trained on {list(cameras)}); "
            "render that camera or retrain with data.cameras matching your robot"
        )
    return torch.stack([frames_to_tensor(np.asarray(images[c]), image_size) for c in cameras], dim=-4)


def check_proprio(proprio: np.ndarray, dim: int) -> np.ndarray:
    proprio = np.asarray(proprio, np.float32)
    if proprio.shape[-1] != dim:
        raise DataError(f"observation 'proprio': expected last dim {dim}, got shape {proprio.shape}; the policy was trained on another robot")
    if not np.all(np.isfinite(proprio)):
        raise DataError("observation 'proprio': contains NaN/inf; check the robot's state reader")
    return proprio
