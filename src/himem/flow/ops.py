"""Flow array operations: normalization (Eq. app_flow_norm), area downsampling, colour-wheel rendering.

Conventions: a raw flow field is (H, W, 2) float32 in pixels of the frame it was computed on, channel 0
= horizontal (x, towards increasing column), channel 1 = vertical (y, towards increasing row). The
normalized flow divides x by the view width W and y by the view height H, so it is a displacement in
fractions of the frame and does not depend on the resolution the flow was computed at.
"""

from __future__ import annotations

import numpy as np

from himem.errors import DataError


def normalize_flow(flow: np.ndarray, width: int, height: int) -> np.ndarray:
    """Eq. app_flow_norm: (..., H, W, 2) pixels -> (..., H, W, 2) with x / W and y / H."""
    flow = np.asarray(flow, np.float32)
    if flow.shape[-1] != 2:
        raise DataError(f"normalize_flow: expected a last axis of size 2 (x, y), got shape {flow.shape}")
    if width <= 0 or height <= 0:
        raise DataError(f"normalize_flow: width and height must be positive, got {width}x{height}")
    return flow / np.array([width, height], np.float32)


def resize_flow(flow: np.ndarray, size: int) -> np.ndarray:
    """Area-average a *normalized* (H, W, 2) flow to (size, size, 2).

    Normalized flow is resolution independent, so its values are averaged, not rescaled.
    """
    import cv2

    h, w = flow.shape[:2]
    if size == 0 or (h, w) == (size, size):
        return np.ascontiguousarray(flow, np.float32)
    interp = cv2.INTER_AREA if size < min(h, w) else cv2.INTER_LINEAR
    return cv2.resize(np.ascontiguousarray(flow, np.float32), (size, size), interpolation=interp)


def resize_frames(frames: np.ndarray, size: int) -> np.ndarray:
    """(N, H, W, 3) uint8 -> (N, size, size, 3) uint8 (area interpolation when shrinking); size 0 = unchanged."""
    import cv2

    h, w = frames.shape[1:3]
    if size == 0 or (h, w) == (size, size):
        return frames
    interp = cv2.INTER_AREA if size < min(h, w) else cv2.INTER_LINEAR
    return np.stack([cv2.resize(f, (size, size), interpolation=interp) for f in frames])


def flow_to_color(flow: np.ndarray, max_mag: float | None = None) -> np.ndarray:
    """(H, W, 2) flow -> (H, W, 3) uint8 RGB on the usual colour wheel (hue = direction, brightness = magnitude)."""
    import cv2

    fx, fy = flow[..., 0].astype(np.float32), flow[..., 1].astype(np.float32)
    mag, ang = cv2.cartToPolar(fx, fy)  # ang in radians [0, 2 pi)
    m = float(max_mag) if max_mag else float(mag.max())
    hsv = np.zeros(flow.shape[:2] + (3,), np.uint8)
    hsv[..., 0] = (ang * 180 / np.pi / 2).astype(np.uint8)  # OpenCV hue is [0, 180)
    hsv[..., 1] = 255
    hsv[..., 2] = np.clip(mag / max(m, 1e-12) * 255, 0, 255).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
