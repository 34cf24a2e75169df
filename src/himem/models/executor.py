"""Executor pi_exec(x~_t, z^h_t) -> Zhat^l_{t:t+K-1} (paper Sec. Method, Eq. app_exec_loss).

Per step (no mixing over time): an MLP on [x~_t, z^h_t] produces a shared code, and K learned
chunk-position embeddings added to it are decoded by a small shared head into the K latents, so
every position of the chunk has its own output but the parameters do not grow with K * D_l.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from himem.errors import DataError


class Executor(nn.Module):
    def __init__(self, policy_cfg, state_dim: int, skill_dim: int, latent_dim: int, chunk: int):
        super().__init__()
        hid = policy_cfg.executor_hidden
        self.state_dim, self.skill_dim, self.latent_dim, self.chunk = state_dim, skill_dim, latent_dim, chunk
        layers: list[nn.Module] = [nn.Linear(state_dim + skill_dim, hid), nn.SiLU()]
        for _ in range(policy_cfg.executor_layers - 1):
            layers += [nn.Linear(hid, hid), nn.SiLU()]
        self.trunk = nn.Sequential(*layers)
        self.pos = nn.Parameter(torch.zeros(chunk, hid))
        nn.init.normal_(self.pos, std=0.02)
        self.head = nn.Sequential(nn.LayerNorm(hid), nn.Linear(hid, hid), nn.SiLU(), nn.Linear(hid, latent_dim))

    def forward(self, x_tilde: Tensor, z_h: Tensor) -> Tensor:
        """x_tilde (B, T, D), z_h (B, T, D_h) -> (B, T, K, D_l)."""
        if x_tilde.shape[-1] != self.state_dim or z_h.shape[-1] != self.skill_dim or x_tilde.shape[:2] != z_h.shape[:2]:
            raise DataError(f"Executor: expected x~ (B, T, {self.state_dim}) and z_h (B, T, {self.skill_dim}), "
                            f"got {tuple(x_tilde.shape)} and {tuple(z_h.shape)}")
        h = self.trunk(torch.cat([x_tilde, z_h], dim=-1))  # (B, T, H)
        return self.head(h[:, :, None] + self.pos)  # (B, T, K, D_l)
