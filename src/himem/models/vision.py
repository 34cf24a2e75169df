"""Small convolutional image encoder shared by the Stage-I tokenizer and the Stage-II observation encoder.

``ConvEncoder(in_ch, widths, out_dim, image_size)`` maps (N, in_ch, H, W) -> (N, out_dim). Each entry of
``widths`` is one stride-2 stage (3x3 conv, GroupNorm, SiLU, then a 3x3 residual conv), so the final
feature map is (N, widths[-1], H / 2^len(widths), W / 2^len(widths)). The map is flattened (not
average-pooled) before the output projection: *where* something is in the frame matters for motion,
and global pooling would throw that away. ``feature_map(x)`` returns the map itself for decoders that
need spatial features (the Stage-I flow decoder builds it with ``out_dim=0``: no projection).
"""

from __future__ import annotations

import itertools

import torch
from torch import nn

from himem.errors import ConfigError, DataError


def _groups(ch: int) -> int:
    for g in (8, 4, 2):
        if ch % g == 0:
            return g
    return 1


class _Stage(nn.Module):
    """Stride-2 downsampling conv followed by one residual 3x3 conv block."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.down = nn.Sequential(nn.Conv2d(cin, cout, 3, stride=2, padding=1), nn.GroupNorm(_groups(cout), cout), nn.SiLU())
        self.res = nn.Sequential(nn.Conv2d(cout, cout, 3, padding=1), nn.GroupNorm(_groups(cout), cout), nn.SiLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.down(x)  # (N, cout, H/2, W/2)
        return x + self.res(x)


class ConvEncoder(nn.Module):
    """(N, in_ch, H, W) -> (N, out_dim); H = W = image_size."""

    def __init__(self, in_ch: int, widths: list[int], out_dim: int, image_size: int):
        super().__init__()
        widths = list(widths)
        if in_ch < 1:
            raise ConfigError(f"ConvEncoder.in_ch: expected >= 1, got {in_ch}")
        if not widths or any(w < 1 for w in widths):
            raise ConfigError(f"ConvEncoder.widths: expected a non-empty list of positive ints, got {widths}")
        if out_dim < 0:
            raise ConfigError(f"ConvEncoder.out_dim: expected >= 1 (or 0 for a feature-map-only encoder), got {out_dim}")
        down = 2 ** len(widths)
        if image_size % down != 0:
            raise ConfigError(
                f"ConvEncoder: image_size {image_size} is not divisible by 2^len(widths) = {down}; "
                f"use an image size that is a multiple of {down} or fewer widths"
            )
        self.in_ch, self.image_size, self.out_dim = in_ch, image_size, out_dim
        self.map_size = image_size // down  # side of the final feature map
        self.map_channels = widths[-1]
        chans = [in_ch] + widths
        self.stages = nn.Sequential(*[_Stage(a, b) for a, b in itertools.pairwise(chans)])
        # out_dim = 0: no projection (a decoder that only uses ``feature_map``)
        self.proj = nn.Sequential(nn.Flatten(), nn.Linear(widths[-1] * self.map_size**2, out_dim), nn.LayerNorm(out_dim)) if out_dim else None

    def _check(self, x: torch.Tensor) -> torch.Tensor:
        """Validate the input; on the CPU return it in channels-last layout, which oneDNN's convolutions and
        GroupNorm run faster on: 15-25% off a forward + backward pass of the cpu preset's encoder (1200 frames at
        32 px, one thread, interleaved medians; same numbers to 1e-5). The weights keep their layout."""
        if x.ndim != 4 or x.shape[1] != self.in_ch or x.shape[-2:] != (self.image_size, self.image_size):
            raise DataError(
                f"ConvEncoder: expected input (N, {self.in_ch}, {self.image_size}, {self.image_size}), got {tuple(x.shape)}; "
                "resize frames to the configured image size (data.image_size)"
            )
        return x.contiguous(memory_format=torch.channels_last) if x.device.type == "cpu" else x

    def feature_map(self, x: torch.Tensor) -> torch.Tensor:
        """(N, in_ch, S, S) -> (N, widths[-1], S / 2^L, S / 2^L)."""
        return self.stages(self._check(x))

    def freeze_stages(self, n: int, field: str = "freeze_stages") -> None:
        """The first ``n`` stages get no gradient: autograd records nothing below the first trainable stage (the
        input needs no grad), so their backward pass is skipped, not just their update."""
        if not 0 <= n <= len(self.stages):
            raise ConfigError(f"{field}: expected 0..{len(self.stages)} (the encoder has {len(self.stages)} stages, "
                              f"policy.image_widths), got {n}")
        for st in self.stages[:n]:
            st.requires_grad_(False)

    def stem_stages(self, shape) -> int:
        """How many stages a map of shape (C, h, w) has been through: the n of ``stem(frames, n)``."""
        for n in range(1, len(self.stages) + 1):
            if tuple(shape) == (self.stage_channels(n - 1), self.stage_size(n - 1), self.stage_size(n - 1)):
                return n
        raise DataError(f"ConvEncoder: a stem map must be (C, h, w) of one of the stages "
                        f"{[(self.stage_channels(i), self.stage_size(i), self.stage_size(i)) for i in range(len(self.stages))]}, "
                        f"got {tuple(shape)}; it must come from stem(frames, n) of this encoder at data.image_size")

    def stage_channels(self, stage: int) -> int:
        """Channels of the map after stage ``stage`` (Python index into ``widths``)."""
        return self.stages[stage].down[0].out_channels

    def stage_size(self, stage: int) -> int:
        """Side of the map after stage ``stage`` (Python index into ``widths``)."""
        return self.image_size // 2 ** (range(len(self.stages))[stage] + 1)

    def stem(self, x: torch.Tensor, n: int) -> torch.Tensor:
        """(N, in_ch, S, S) -> the map after the first ``n`` stages: (N, widths[n-1], S / 2^n, S / 2^n) (``n`` >= 1)."""
        if not 1 <= n <= len(self.stages):
            raise ConfigError(f"ConvEncoder.stem: expected 1..{len(self.stages)} stages, got {n}")
        return self.stages[:n](self._check(x))

    def _check_stem(self, x: torch.Tensor, start: int) -> torch.Tensor:
        c, s = self.stage_channels(start - 1), self.stage_size(start - 1)
        if x.ndim != 4 or x.shape[1:] != (c, s, s):
            raise DataError(f"ConvEncoder: a map after the first {start} stage(s) must be (N, {c}, {s}, {s}), got "
                            f"{tuple(x.shape)}; it must come from stem(frames, {start}) of this encoder at data.image_size")
        return x.contiguous(memory_format=torch.channels_last) if x.device.type == "cpu" else x

    def forward_with_map(self, x: torch.Tensor, stage: int, start: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, in_ch, S, S) -> (N, out_dim) and the map after stage ``stage``: (N, widths[stage], S', S').

        ``start`` > 0: ``x`` is already the map after the first ``start`` stages (``stem(frames, start)``, e.g. cached
        while those stages are frozen) and only the later stages run; ``stage`` must then be one of them.
        """
        if self.proj is None:
            raise ConfigError("ConvEncoder was built with out_dim=0 (feature map only); call feature_map(x)")
        keep = range(len(self.stages))[stage]
        if start and keep < start:
            raise ConfigError(f"ConvEncoder: the map of stage {keep} is inside the {start} stage(s) given as input; "
                              "use a later spatial stage or no stem input")
        x = self._check_stem(x, start) if start else self._check(x)
        mid = None
        for i, st in enumerate(self.stages):
            if i < start:
                continue
            x = st(x)
            if i == keep:
                mid = x
        return self.proj(x), mid

    def forward_from(self, x: torch.Tensor, start: int) -> torch.Tensor:
        """The map after the first ``start`` stages -> (N, out_dim): the rest of ``forward`` (``start`` = 0: frames)."""
        if self.proj is None:
            raise ConfigError("ConvEncoder was built with out_dim=0 (feature map only); call feature_map(x)")
        if not start:
            return self.forward(x)
        return self.proj(self.stages[start:](self._check_stem(x, start)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.proj is None:
            raise ConfigError("ConvEncoder was built with out_dim=0 (feature map only); call feature_map(x)")
        return self.proj(self.feature_map(x))  # (N, out_dim)
