"""Stage I preprocessing: offline optical flow (backends, normalization, the per-episode cache)."""
