"""Collate functions for the Trainer's DataLoader."""

from __future__ import annotations

from collections.abc import Callable

import torch

from himem import constants as C


def trim_collate(chunk: int) -> Callable[[list[dict]], dict]:
    """Stack items into a batch cut after its last valid step + chunk - 1 (every (B, L, ...) tensor).

    Items are padded to the longest episode of the store, or (``WindowDataset(tail=chunk - 1)``) end where this cut
    would end them and are padded here to the batch's longest (the rows ``WindowDataset`` would pad); a batch of short
    episodes (length-grouped batches, ``train3.group_by_length``) then costs its own length. Every valid step stays a
    decision step with all its chunk targets, and padded steps are masked out of every loss and never written to memory
    (causal model), so the loss is the same as on the untrimmed batch (tested).

    Each row tensor is copied once, straight into its place in the batch (not padded, then stacked: the conv-stem
    cache makes a Stage III batch ~14 MB); everything else goes through ``default_collate``.
    """
    from torch.utils.data import default_collate

    from himem.data.sampler import EDGE_PADDED

    def collate(items: list[dict]) -> dict:
        rows = [it[C.IN_EPISODE_MASK].shape[0] for it in items]
        L = max(rows)
        last = max((int(nz.max()) + 1 for it in items for nz in [it[C.IN_EPISODE_MASK].nonzero()] if nz.numel()), default=1)
        keep = min(L, last + chunk - 1)
        row_keys = [k for k, v in items[0].items()
                    if torch.is_tensor(v) and v.ndim > 0 and all(torch.is_tensor(it[k]) and it[k].ndim > 0
                                                                 and it[k].shape[0] == n for it, n in zip(items, rows))]
        batch = default_collate([{k: v for k, v in it.items() if k not in row_keys} for it in items])
        out: dict = {}
        for k in items[0]:
            if k not in row_keys:
                out[k] = batch[k]
                continue
            v0 = items[0][k]
            t = torch.empty((len(items), keep, *v0.shape[1:]), dtype=v0.dtype)
            for j, (it, n) in enumerate(zip(items, rows)):
                v, r = it[k], min(n, keep)
                t[j, :r] = v[:r]
                if r < keep:  # the last row again for observations and the timestep, else zeros
                    t[j, r:] = v[-1] if k in EDGE_PADDED else 0
            out[k] = t
        return out

    return collate
