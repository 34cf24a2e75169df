import numpy as np
import torch
from torch.utils.data import default_collate

from himem import constants as C
from himem.data.collate import trim_collate
from himem.data.sampler import EDGE_PADDED


def _item(rng, rows: int, valid: int) -> dict:
    inside = np.zeros(rows, bool)
    inside[:valid] = True
    return {
        C.OBS_PROPRIO: torch.from_numpy(rng.normal(size=(rows, 5)).astype(np.float32)),
        C.OBS_IMAGES: torch.from_numpy(rng.integers(0, 255, size=(rows, 2, 3, 4, 4), dtype=np.uint8)),
        C.IN_EPISODE_MASK: torch.from_numpy(inside),
        C.TIMESTEP: torch.arange(rows),
        C.LATENT_L: torch.from_numpy(rng.normal(size=(rows, 3)).astype(np.float32)),
        C.EPISODE_INDEX: torch.tensor(int(rng.integers(100))),
        C.OBS_INSTRUCTION: f"task {rows}",
    }


def pad_item(item: dict, L: int) -> dict:
    """An item padded to L rows as ``WindowDataset.__getitem__`` pads a window: ``EDGE_PADDED`` keys repeat their last
    row, every other (rows, ...) tensor gets zeros; scalars and strings are kept."""
    n = item[C.IN_EPISODE_MASK].shape[0]
    if n >= L:
        return item
    out = dict(item)
    for key, v in item.items():
        if not torch.is_tensor(v) or v.ndim == 0 or v.shape[0] != n:
            continue
        pad = v[-1:].expand(L - n, *v.shape[1:]) if key in EDGE_PADDED else v.new_zeros((L - n, *v.shape[1:]))
        out[key] = torch.cat([v, pad], 0)
    return out


def _reference(items: list[dict], chunk: int) -> dict:
    """What trim_collate computes: pad every item to the longest, stack, cut after the last valid step + chunk - 1."""
    L = max(it[C.IN_EPISODE_MASK].shape[0] for it in items)
    batch = default_collate([pad_item(it, L) for it in items])
    valid = batch[C.IN_EPISODE_MASK].any(0).nonzero()
    keep = min(L, int(valid.max()) + 1 + chunk - 1)
    return {k: (v[:, :keep] if torch.is_tensor(v) and v.ndim >= 2 and v.shape[1] == L else v) for k, v in batch.items()}


def test_trim_collate_equals_padding_stacking_and_cutting():
    """The batch is the same bytes as padding each item (pad_item), stacking and cutting: lengths that differ, items
    longer than the cut, a single item, every dtype; scalars are stacked and strings listed."""
    rng = np.random.default_rng(0)
    chunk = 4
    shapes = [[(12, 9), (8, 5), (15, 15)], [(10, 3)], [(6, 6), (6, 2)], [(20, 4), (7, 7), (9, 9), (5, 1)]]
    for group in shapes:
        items = [_item(rng, rows, valid) for rows, valid in group]
        got, want = trim_collate(chunk)(items), _reference(items, chunk)
        assert list(got) == list(want)
        for k in want:
            if torch.is_tensor(want[k]):
                assert got[k].dtype == want[k].dtype and torch.equal(got[k], want[k]), (group, k)
            else:
                assert got[k] == want[k]
    # the longest valid item decides the cut: 9 valid + chunk - 1 = 12 rows of 15
    items = [_item(rng, rows, valid) for rows, valid in shapes[0]]
    assert trim_collate(chunk)(items)[C.OBS_PROPRIO].shape == (3, 15, 5)
    items = [_item(rng, 20, 3), _item(rng, 6, 5)]
    assert trim_collate(chunk)(items)[C.LATENT_L].shape == (2, 8, 3)
