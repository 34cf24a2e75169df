"""Collate functions for the Trainer's DataLoader."""

from __future__ import annotations

from collections.abc import Callable

from himem import constants as C


def trim_collate(chunk: int) -> Callable[[list[dict]], dict]:
    """default_collate, then cut every (B, L, ...) tensor after the batch's last valid step + chunk - 1.

    Items are padded to the longest episode of the store, or (``WindowDataset(tail=chunk - 1)``) end where this cut
    would end them and are padded here to the batch's longest (``pad_item``: the same rows); a batch of short episodes
    (length-grouped batches, ``train3.group_by_length``) then costs its own length. Every valid step stays a decision step with all its
    chunk targets, and padded steps are masked out of every loss and never written to memory (causal model),
    so the loss is the same as on the untrimmed batch (tested).
    """
    from torch.utils.data import default_collate

    from himem.data.sampler import pad_item

    def collate(items: list[dict]) -> dict:
        L = max(it[C.IN_EPISODE_MASK].shape[0] for it in items)
        batch = default_collate([pad_item(it, L) for it in items])
        inside = batch[C.IN_EPISODE_MASK]  # (B, L)
        L = inside.shape[1]
        valid = inside.any(0).nonzero()
        keep = min(L, (int(valid.max()) + 1 if valid.numel() else 1) + chunk - 1)
        if keep < L:
            batch = {k: (v[:, :keep] if hasattr(v, "ndim") and v.ndim >= 2 and v.shape[1] == L else v) for k, v in batch.items()}
        return batch

    return collate
