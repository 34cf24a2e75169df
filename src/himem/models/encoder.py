"""Observation encoder x_t = E_theta(o_t, p_t, l), shared by planner, executor and memory (paper Sec. Method).

Per step, no mixing over time: every view goes through one ConvEncoder (shared weights) plus a
learned view embedding e_v; proprioception through a small MLP; the instruction through the
TextEncoder (once per sequence, broadcast over T). The tokens [view_1..view_V, proprio, instruction]
are fused by a linear layer on their concatenation into x_t (B, T, D). ``return_tokens=True`` also
gives the tokens (B, T, V+2, D), which the small planner may attend to (policy.planner_obs_tokens).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from himem.errors import DataError
from himem.models.text import TextEncoder
from himem.models.vision import ConvEncoder


class ObservationEncoder(nn.Module):
    def __init__(self, policy_cfg, cameras: int, proprio_dim: int, image_size: int):
        super().__init__()
        d = policy_cfg.hidden_dim
        self.cameras, self.proprio_dim, self.image_size, self.dim = cameras, proprio_dim, image_size, d
        self.vision = ConvEncoder(3, list(policy_cfg.image_widths), d, image_size)
        self.view_emb = nn.Parameter(torch.zeros(cameras, d))
        nn.init.normal_(self.view_emb, std=0.02)
        self.proprio = nn.Sequential(nn.Linear(proprio_dim, d), nn.SiLU(), nn.Linear(d, d), nn.LayerNorm(d))
        self.text = TextEncoder(d, kind=policy_cfg.text_kind)
        self.fuse = nn.Sequential(nn.Linear((cameras + 2) * d, d), nn.SiLU(), nn.Linear(d, d), nn.LayerNorm(d))

    @property
    def num_tokens(self) -> int:
        return self.cameras + 2

    def forward(self, images: Tensor, proprio: Tensor, instructions: list[str], return_tokens: bool = False):
        """images (B, T, V, 3, H, W) in [0, 1], proprio (B, T, P), instructions len B -> x (B, T, D) [, tokens (B, T, V+2, D)]."""
        if images.ndim != 6 or images.shape[2] != self.cameras:
            raise DataError(f"ObservationEncoder: images must be (B, T, V={self.cameras}, 3, H, W), got {tuple(images.shape)}; "
                            "data.cameras must list the views the policy was built with")
        B, T = images.shape[:2]
        if proprio.shape[:2] != (B, T) or proprio.shape[-1] != self.proprio_dim:
            raise DataError(f"ObservationEncoder: proprio must be (B={B}, T={T}, P={self.proprio_dim}), got {tuple(proprio.shape)}")
        if len(instructions) != B:
            raise DataError(f"ObservationEncoder: expected {B} instructions (one per sequence), got {len(instructions)}")
        v = self.vision(images.flatten(0, 2)).reshape(B, T, self.cameras, self.dim) + self.view_emb  # (B, T, V, D)
        p = self.proprio(proprio.float())[:, :, None]  # (B, T, 1, D)
        l = self.text(list(instructions))[:, None, None].expand(B, T, 1, self.dim)  # (B, T, 1, D)
        tokens = torch.cat([v, p, l], dim=2)  # (B, T, V+2, D)
        x = self.fuse(tokens.flatten(2))  # (B, T, D)
        return (x, tokens) if return_tokens else x
