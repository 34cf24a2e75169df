"""Image augmentation for training: random shifts (DrQ's pad-and-crop) and colour jitter.

``Augment`` draws one set of parameters per sequence and view and applies it to every step of that sequence: a camera
moved for the whole episode, a light that stays changed, which are the perturbations the robustness grid applies
(``himem.eval.perturb``), and a memory task's cue keeps the colour it had when it is needed again.

- **shift** (pixels): each view is padded by ``shift`` pixels (edge replicated) and cropped back to its size at a
  random integer offset in [-shift, shift]^2. Pixels move; their 8-bit colours stay exact.
- **brightness** b: x * U[1 - b, 1 + b].
- **contrast** c: the frame's mean luma + (x - mean) * U[1 - c, 1 + c].
- **saturation** s: luma + (x - luma) * U[1 - s, 1 + s].
- **hue** h: the chroma (I, Q in YIQ) rotated by U[-h, h] turns; the luma is kept.

Applied in that order, then clamped to [0, 1]. ``data.aug_*`` configure it (all 0 = off, the default). It is a
training transform only: ``batch_transform`` wraps it for the Trainer, which calls it on every batch of Stage II's
policy pretraining and of Stage III with a generator seeded by (seed, step, micro-batch, rank), so a resumed run draws
what an uninterrupted one draws. The grounding warmup (whose targets are colours and positions), Stage I (flow) and
inference never see it.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from himem import constants as C
from himem.errors import DataError

_RGB2YIQ = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
_LUMA = _RGB2YIQ[0]


@dataclass(frozen=True)
class Augment:
    shift: int = 0
    brightness: float = 0.0
    contrast: float = 0.0
    saturation: float = 0.0
    hue: float = 0.0

    @classmethod
    def from_config(cls, data_cfg) -> Augment | None:
        """The data section's ``aug_*`` fields; None when every one is 0."""
        a = cls(shift=data_cfg.aug_shift, brightness=data_cfg.aug_brightness, contrast=data_cfg.aug_contrast,
                saturation=data_cfg.aug_saturation, hue=data_cfg.aug_hue)
        return a if a.active else None

    @property
    def active(self) -> bool:
        return bool(self.shift) or self.colour

    @property
    def colour(self) -> bool:
        return bool(self.brightness or self.contrast or self.saturation or self.hue)

    def __call__(self, images: Tensor, generator: torch.Generator) -> Tensor:
        """images (B, T, V, 3, H, W) or (B, V, 3, H, W) in [0, 1] -> the same shape, augmented per (sequence, view).

        The parameters are drawn from ``generator`` (a CPU generator) and moved to the images' device, so the same
        generator state gives the same augmentation on any device."""
        squeeze = images.ndim == 5
        x = images[:, None] if squeeze else images
        if x.ndim != 6 or x.shape[3] != 3:
            raise DataError(f"Augment: images must be (B, T, V, 3, H, W) or (B, V, 3, H, W), got {tuple(images.shape)}")
        B, T, V, _, H, W = x.shape
        x = x.permute(0, 2, 1, 3, 4, 5).reshape(B * V, T, 3, H, W).float()  # (N, T, 3, H, W), N = B*V
        if self.shift:
            x = _shift(x, self.shift, generator)
        if self.colour:
            x = self._jitter(x, generator)
        x = x.reshape(B, V, T, 3, H, W).permute(0, 2, 1, 3, 4, 5)
        out = x[:, 0] if squeeze else x
        return out.to(images.dtype).contiguous()

    def _jitter(self, x: Tensor, g: torch.Generator) -> Tensor:
        N = x.shape[0]

        def u(r: float) -> Tensor:  # (N, 1, 1, 1, 1) factor in [1 - r, 1 + r]
            return (1 + r * (2 * torch.rand(N, generator=g) - 1)).reshape(N, 1, 1, 1, 1).to(x)

        luma = _LUMA.to(x)[None, None, :, None, None]  # (1, 1, 3, 1, 1)
        if self.brightness:
            x = x * u(self.brightness)
        if self.contrast:
            mean = (x * luma).sum(2, keepdim=True).mean((3, 4), keepdim=True)  # (N, T, 1, 1, 1) each frame's mean luma
            x = mean + (x - mean) * u(self.contrast)
        if self.saturation:
            y = (x * luma).sum(2, keepdim=True)  # (N, T, 1, H, W)
            x = y + (x - y) * u(self.saturation)
        if self.hue:
            theta = 2 * math.pi * self.hue * (2 * torch.rand(N, generator=g) - 1)  # (N,)
            c, s = torch.cos(theta), torch.sin(theta)
            rot = torch.zeros(N, 3, 3)
            rot[:, 0, 0] = 1
            rot[:, 1, 1], rot[:, 1, 2], rot[:, 2, 1], rot[:, 2, 2] = c, -s, s, c
            m = torch.linalg.inv(_RGB2YIQ) @ rot @ _RGB2YIQ  # (N, 3, 3) RGB -> RGB
            x = torch.einsum("ncd,ntdhw->ntchw", m.to(x), x)
        return x.clamp(0, 1)


def _shift(x: Tensor, pad: int, g: torch.Generator) -> Tensor:
    """x (N, T, 3, H, W) -> the same, each of the N sequences moved by one random integer offset in [-pad, pad]^2."""
    N, T, _, H, W = x.shape
    p = F.pad(x.reshape(N, T * 3, H, W), (pad, pad, pad, pad), mode="replicate")  # (N, T*3, H+2p, W+2p)
    dev = x.device
    oy = torch.randint(0, 2 * pad + 1, (N,), generator=g).to(dev)
    ox = torch.randint(0, 2 * pad + 1, (N,), generator=g).to(dev)
    rows = (oy[:, None] + torch.arange(H, device=dev))[:, :, None]  # (N, H, 1)
    cols = (ox[:, None] + torch.arange(W, device=dev))[:, None, :]  # (N, 1, W)
    out = p[torch.arange(N, device=dev)[:, None, None], :, rows, cols]  # (N, H, W, T*3)
    return out.permute(0, 3, 1, 2).reshape(N, T, 3, H, W)


def batch_transform(aug: Augment, seed: int) -> Callable[..., dict]:
    """The Trainer's ``batch_transform(batch, step=, micro=, rank=)``: the batch with its frames augmented, from a
    generator seeded by (seed, step, micro, rank)."""

    def apply(batch: dict, step: int, micro: int = 0, rank: int = 0) -> dict:
        if C.OBS_IMAGES not in batch:
            raise DataError(f"data.aug_*: the batch has no {C.OBS_IMAGES!r} to augment (features or a conv stem cached "
                            "from the frames cannot be augmented); set the data.aug_* fields to 0")
        key = hashlib.blake2b(f"{int(seed)},{int(step)},{int(micro)},{int(rank)}".encode(), digest_size=8).digest()
        g = torch.Generator().manual_seed(int.from_bytes(key, "little") >> 1)
        return {**batch, C.OBS_IMAGES: aug(batch[C.OBS_IMAGES], g)}

    return apply


def training_transform(cfg) -> Callable[..., dict] | None:
    """The Trainer's batch transform for a HiMemConfig's ``data.aug_*`` (None when augmentation is off)."""
    aug = Augment.from_config(cfg.data)
    return None if aug is None else batch_transform(aug, cfg.seed)
