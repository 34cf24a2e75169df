"""Stand-in Stage I latents: RUN/latents as ``stage1.extract_latents`` writes it, without a tokenizer."""

from __future__ import annotations

import json
from pathlib import Path


def write_fake_latents(run: str | Path, store, latent_dim: int, seed: int = 0) -> Path:
    """RUN/latents: per episode z (T-1, latent_dim), two regimes (the first and second half of the episode, each a
    random vector plus small noise), and a manifest that matches ``store``. Returns RUN/latents."""
    import numpy as np
    import torch

    from himem.train.checkpoint import save_safetensors

    rng = np.random.default_rng(seed)
    root = Path(run) / "latents"
    root.mkdir(parents=True)
    eps = store.episode_indices()
    for i in eps:
        T = store.info(i).length
        a, b = rng.normal(size=latent_dim), rng.normal(size=latent_dim)
        z = np.stack([a if t < T // 2 else b for t in range(T - 1)]) + 0.05 * rng.normal(size=(T - 1, latent_dim))
        save_safetensors(root / f"{i:06d}.safetensors", {"z": torch.from_numpy(z.astype(np.float32))})
    (root / "manifest.json").write_text(json.dumps({
        "format": "himem-latents", "version": 1, "store_fingerprint": store.fingerprint(), "latent_dim": latent_dim,
        "episodes": eps, "tokenizer_hash": "x", "lengths": {str(i): store.info(i).length - 1 for i in eps}}))
    return root
