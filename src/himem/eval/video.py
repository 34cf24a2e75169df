"""Rollout videos: every camera side by side, upscaled, with an overlay of what the policy's memory did.

Drawn with numpy and Pillow only. Per frame t (the observation the action of step t was chosen from):
- a step counter, and on the last frame SUCCESS or FAILED with the reason;
- a coloured border on steps where the policy wrote a token to memory (``trace["memory_write"]``);
- two small gauges for the write and read gates (``write_gate``, ``read_gate``) and the bank size;
- a timeline strip under the frames over the whole episode: writes as orange ticks, new chunks or
  (for the scripted expert) phase changes as white ticks, ``boundary_prob`` as a cyan line, and a
  red cursor at the current step.

    from himem.eval.video import render_frames, write_mp4
    write_mp4(path, render_frames(frames, trace, success=True, reason=""), fps=10)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

WRITE_RGB = (255, 140, 0)
BOUNDARY_RGB = (235, 235, 235)
PROB_RGB = (0, 210, 230)
CURSOR_RGB = (230, 40, 40)
STRIP_H = 36
MIN_SIDE = 192  # each camera is upscaled (nearest, integer factor) to at least this many px


def _upscale(img: np.ndarray, side: int = MIN_SIDE) -> np.ndarray:
    f = max(1, int(np.ceil(side / img.shape[0])))
    return np.repeat(np.repeat(img, f, axis=0), f, axis=1)


def boundaries(trace: dict | None, T: int) -> np.ndarray:
    """(T,) bool: skill boundaries per step: ``new_chunk`` if the policy reports it, else phase changes."""
    out = np.zeros(T, bool)
    if not trace:
        return out
    if trace.get("new_chunk") and any(v is not None for v in trace["new_chunk"]):
        v = [bool(x) for x in trace["new_chunk"][:T]]
        out[: len(v)] = v
        return out
    ph = trace.get("phase") or []
    for t in range(1, min(T, len(ph))):
        out[t] = ph[t] != ph[t - 1] and ph[t] >= 0
    return out


def _series(trace: dict | None, key: str, T: int) -> np.ndarray:
    """(T,) float with NaN where the policy gave nothing."""
    out = np.full(T, np.nan)
    vals = (trace or {}).get(key) or []
    for t, v in enumerate(vals[:T]):
        if v is not None:
            out[t] = float(v)
    return out


def _strip(width: int, T: int, writes: np.ndarray, bounds: np.ndarray, prob: np.ndarray) -> np.ndarray:
    """The episode timeline (STRIP_H, width, 3) without the cursor."""
    s = np.full((STRIP_H, width, 3), 24, np.uint8)
    xs = (np.arange(T) + 0.5) / max(T, 1) * (width - 1)
    for t in np.flatnonzero(bounds):
        s[2:STRIP_H // 2, int(xs[t])] = BOUNDARY_RGB
    for t in np.flatnonzero(writes):
        s[STRIP_H // 2:STRIP_H - 2, int(xs[t])] = WRITE_RGB
    ok = ~np.isnan(prob)
    if ok.any():  # boundary probability as a line (top = 1)
        ys = np.clip(np.round((1 - np.nan_to_num(prob)) * (STRIP_H - 5)) + 2, 2, STRIP_H - 3).astype(int)
        px = np.arange(width)
        yi = np.interp(px, xs[ok], ys[ok]).round().astype(int)
        s[yi, px] = PROB_RGB
    return s


def render_frames(frames: list[dict[str, np.ndarray]], trace: dict | None = None, success: bool | None = None,
                  reason: str = "", title: str = "") -> list[np.ndarray]:
    """Overlayed RGB frames (uint8, height and width multiples of 16) of one episode.

    ``frames[t]``: {camera: (H, W, 3) uint8}; ``trace``: the episode's trace (see ``run_episode``)."""
    from PIL import Image, ImageDraw

    T = len(frames)
    steps = max(T - 1, 1)  # the last frame is the observation after the last action
    writes = np.array([bool(v) for v in ((trace or {}).get("memory_write") or [])[:steps]] + [False] * steps)[:steps]
    bounds = boundaries(trace, steps)
    prob = _series(trace, "boundary_prob", steps)
    wg, rg = _series(trace, "write_gate", steps), _series(trace, "read_gate", steps)
    bank = _series(trace, "bank_size", steps)
    cams = list(frames[0])
    top = np.concatenate([_upscale(frames[0][c]) for c in cams], axis=1)
    Hc, Wc = top.shape[:2]
    Hout, Wout = -(-(Hc + STRIP_H + 14) // 16) * 16, -(-Wc // 16) * 16
    strip = _strip(Wc, steps, writes, bounds, prob)
    out = []
    for t in range(T):
        k = min(t, steps - 1)
        canvas = np.zeros((Hout, Wout, 3), np.uint8)
        canvas[:Hc, :Wc] = np.concatenate([_upscale(frames[t][c]) for c in cams], axis=1)
        if t < steps and writes[k]:  # memory write: a coloured border around the camera frames
            b = 5
            canvas[:b, :Wc] = WRITE_RGB
            canvas[Hc - b:Hc, :Wc] = WRITE_RGB
            canvas[:Hc, :b] = WRITE_RGB
            canvas[:Hc, Wc - b:Wc] = WRITE_RGB
        y0 = Hc + 14
        canvas[y0:y0 + STRIP_H, :Wc] = strip
        cx = int((k + 0.5) / steps * (Wc - 1))
        canvas[y0:y0 + STRIP_H, max(cx - 1, 0):cx + 1] = CURSOR_RGB
        im = Image.fromarray(canvas)
        d = ImageDraw.Draw(im)
        label = f"t={t}"
        if title:
            label = f"{title}  {label}"
        d.text((6, Hc + 1), label, fill=(255, 255, 255))
        if t == T - 1 and success is not None:
            msg = "SUCCESS" if success else f"FAILED: {reason}"[:70]
            x = max(int(d.textlength(label)) + 16, Wc - int(d.textlength(msg)) - 6)
            d.text((x, Hc + 1), msg, fill=(60, 230, 60) if success else (255, 70, 70))
        for j, (name, series) in enumerate((("W", wg), ("R", rg))):  # gate gauges, top right
            if t < steps and not np.isnan(series[k]):
                x0, gy0, gh = Wc - 34 + 16 * j, 8, 40
                d.rectangle([x0, gy0, x0 + 10, gy0 + gh], outline=(255, 255, 255))
                fill = round(float(np.clip(series[k], 0, 1)) * gh)
                if fill > 0:
                    d.rectangle([x0 + 1, gy0 + gh - fill, x0 + 9, gy0 + gh - 1], fill=WRITE_RGB if name == "W" else PROB_RGB)
                d.text((x0 + 1, gy0 + gh + 2), name, fill=(255, 255, 255))
        if t < steps and not np.isnan(bank[k]):
            d.text((Wc - 70, 62), f"bank {int(bank[k])}", fill=(255, 255, 255))
        out.append(np.asarray(im))
    return out


def write_mp4(path: Path, frames: list[np.ndarray], fps: int = 10) -> Path:
    """H.264 (libx264, yuv420p) mp4, written to a temporary name and renamed."""
    import os
    import uuid

    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{uuid.uuid4().hex[:8]}.mp4")
    w = imageio.get_writer(tmp, fps=fps, codec="libx264", pixelformat="yuv420p", macro_block_size=16,
                           ffmpeg_log_level="error")
    try:
        for f in frames:
            w.append_data(f)
    finally:
        w.close()
    os.replace(tmp, path)
    return path
