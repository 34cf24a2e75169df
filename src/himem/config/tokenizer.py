"""Stage I tokenizer section. OWNED BY the Stage I work; placeholder fields."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class TokenizerConfig:
    latent_dim: int = 16  # D_l: size of z^l


PRESETS = {"tiny": TokenizerConfig(latent_dim=8), "cpu": TokenizerConfig(), "paper": TokenizerConfig(latent_dim=32)}
