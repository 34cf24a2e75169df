"""Window sampler: padding masks at episode ends, action-free steps masked, normalization, chunks; consecutive windows
played in streams (StreamBatches)."""

import numpy as np
import pytest
import torch

from himem import constants as C
from himem.data.normalize import Normalizer, load_or_compute_stats
from himem.data.sampler import StreamBatches, WindowDataset, chunk_targets
from himem.data.synthetic import make_synthetic_store
from himem.errors import DataError


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return make_synthetic_store(tmp_path_factory.mktemp("s") / "syn", episodes=3, T=12, size=16, action_free=1)


class HalfSource:
    """A per-transition source with T-1 rows (like Z^l)."""

    def __init__(self, store):
        self.store = store

    def read(self, i, start, stop):
        T = self.store.info(i).length
        rows = np.arange(T - 1, dtype=np.float32)[:, None] + 100 * i
        return rows[start:stop]


def test_window_padding_and_masks(store):
    stats = load_or_compute_stats(store)
    ds = WindowDataset(store, ["front", "wrist"], length=5, image_size=16, stats=stats, sources={"z": HalfSource(store)})
    assert len(ds) == 36  # one window per start step
    item = ds[9]  # episode 0, start 9: steps 9, 10, 11 inside, 2 padded
    assert item[C.IN_EPISODE_MASK].tolist() == [True, True, True, False, False]
    assert item[C.ACTIONS_MASK].tolist() == [True, True, True, False, False]
    assert torch.all(item[C.ACTIONS][3:] == 0)
    assert item[C.OBS_IMAGES].shape == (5, 2, 3, 16, 16)
    assert torch.equal(item[C.OBS_IMAGES][3], item[C.OBS_IMAGES][2])  # edge padding
    assert item[C.TIMESTEP].tolist() == [9, 10, 11, 11, 11]
    # the T-1-row source: rows 9, 10 exist, 11 does not
    assert item["z_mask"].tolist() == [True, True, False, False, False]
    assert item["z"][:2, 0].tolist() == [9.0, 10.0]


def test_action_free_steps_are_masked(store):
    ds = WindowDataset(store, ["front"], length=4, image_size=16, stats=load_or_compute_stats(store), episodes=[2])
    for k in range(len(ds)):
        it = ds[k]
        assert not it[C.ACTIONS_MASK].any() and torch.all(it[C.ACTIONS] == 0)
        assert it[C.IN_EPISODE_MASK].any()


def test_normalization_uses_saved_stats(store):
    stats = load_or_compute_stats(store)
    assert (store.root / "stats.json").exists() and stats["fingerprint"] == store.fingerprint()
    ds = WindowDataset(store, ["front"], length=12, image_size=16, stats=stats, episodes=[0, 1], starts="episode")
    acts = torch.cat([ds[k][C.ACTIONS] for k in range(2)])
    np.testing.assert_allclose(acts.mean(0).numpy(), 0.0, atol=1e-5)  # labelled actions come from episodes 0, 1 only
    n = Normalizer(stats)
    x = np.array([[0.1, -0.2]], np.float32)
    np.testing.assert_allclose(n.unnormalize(C.ACTION, n.normalize(C.ACTION, x)), x, atol=1e-6)


def test_resize_and_camera_errors(store):
    ds = WindowDataset(store, ["wrist"], length=2, image_size=32, stats=None)
    assert ds[0][C.OBS_IMAGES].shape == (2, 1, 3, 32, 32)
    with pytest.raises(DataError, match="camera 'top' is not recorded"):
        WindowDataset(store, ["top"], length=2, image_size=16, stats=None)


def test_chunk_targets():
    seq = torch.arange(6.0).view(1, 6)
    mask = torch.tensor([[1, 1, 1, 1, 0, 0]], dtype=torch.bool)
    ch, m = chunk_targets(seq, mask, 3)
    assert ch.shape == (1, 4, 3)
    assert ch[0, 1].tolist() == [1.0, 2.0, 3.0]
    assert m[0, 2].tolist() == [True, True, False]


def test_cameras_of_different_frame_sizes(tmp_path):
    """A 32 px scene camera beside a 16 px wrist camera: training sees each view resized as inference resizes it."""
    from himem.data.sampler import stack_views
    from himem.data.store import EpisodeStore
    from himem.data.synthetic import make_episode
    from himem.data.transforms import images_to_tensor

    big, small = make_episode(T=6, size=32, seed=1), make_episode(T=6, size=16, seed=1)
    ep = big
    ep.images["wrist"] = small.images["wrist"]
    store = EpisodeStore.create(tmp_path / "mixed", cameras={"front": (32, 32), "wrist": (16, 16)}, proprio_dim=4, action_dim=2)
    store.append(ep)
    ds = WindowDataset(store, ["front", "wrist"], length=3, image_size=24, stats=load_or_compute_stats(store))
    item = ds[2]
    raw = store.read_episode(0)
    want = images_to_tensor({c: raw.images[c][2:5] for c in ("front", "wrist")}, ["front", "wrist"], 24)  # (3, 2, 3, 24, 24)
    assert item[C.OBS_IMAGES].shape == (3, 2, 3, 24, 24) and torch.equal(item[C.OBS_IMAGES], want)
    frames = ds.frames(0)  # uint8 (T, V, 24, 24, 3), used by the stages' per-episode passes
    assert frames.shape == (6, 2, 24, 24, 3)
    assert (torch.from_numpy(frames[2:5]).movedim(-1, -3).float() / 255 - want).abs().max() <= 0.5 / 255 + 1e-6
    with pytest.raises(DataError, match="frame sizes"):
        stack_views(raw, ["front", "wrist"])


def test_consecutive_windows_cut_each_episode_in_order(store):
    ds = WindowDataset(store, ["front"], length=5 + 3, image_size=16, stats=None, starts="consecutive", stride=5)
    assert [s for i, s in ds.index if i == 0] == [0, 5, 10]  # T = 12: windows at 0, 5, 10 (the last one padded)
    wins = ds.episode_windows()
    assert [[ds.index[k] for k in w] for w in wins][1] == [(1, 0), (1, 5), (1, 10)]
    item = ds[wins[0][2]]
    assert item[C.TIMESTEP][0] == 10 and int(item[C.IN_EPISODE_MASK].sum()) == 2
    with pytest.raises(DataError, match="stride"):
        WindowDataset(store, ["front"], length=8, image_size=16, stats=None, starts="consecutive", stride=0)


def _streams(windows, bs, seed=0, n=None, **kw):
    sb = StreamBatches(windows, bs, seed=seed, **kw)
    it = iter(sb)
    return [next(it) for _ in range(n or sb.batches_per_epoch())], sb


def test_stream_batches_play_each_episode_window_by_window_in_every_row():
    lengths = [3, 1, 2, 5, 2, 2, 1, 4]  # windows per episode
    starts = np.cumsum([0] + lengths)
    windows = [list(range(a, a + n)) for a, n in zip(starts, lengths)]
    episode_of = {k: e for e, w in enumerate(windows) for k in w}
    batches, sb = _streams(windows, 3)
    assert sb.batches_per_epoch() == 7  # 20 windows in 3 rows: the longest row plays 7
    played = []
    for r in range(3):
        row = [b[r] for b in batches]
        # a row holds whole episodes in step order: each window follows the previous one, or starts an episode
        for prev, k in zip([None] + row[:-1], row):
            assert k == windows[episode_of[k]][0] or prev == k - 1 and episode_of[prev] == episode_of[k]
        played += row
    assert set(played) == set(range(20))  # every episode is played whole once per epoch (plus cut replays)
    # deterministic, and (epoch, offset) is the whole position: a resumed sampler goes on with the same batches
    again, _ = _streams(windows, 3, n=10)
    resumed, _ = _streams(windows, 3, n=3, epoch=1, offset=0)
    assert again[:7] == batches and again[7:] == resumed
    other, _ = _streams(windows, 3, seed=1)
    assert other != batches  # another seed, another deal


def test_stream_batches_shard_episodes_across_ranks_with_equal_epochs():
    windows = [[2 * e, 2 * e + 1] for e in range(5)] + [list(range(10, 16))]  # one long episode
    b0, s0 = _streams(windows, 2, rank=0, world=2)
    b1, s1 = _streams(windows, 2, rank=1, world=2)
    assert s0.batches_per_epoch() == s1.batches_per_epoch()  # DDP: every rank runs as many batches
    first = {w[0]: e for e, w in enumerate(windows)}

    def started(bs):  # the episodes a rank starts (its deal, replays included)
        return {first[k] for b in bs for k in b if k in first}

    assert started(b0) | started(b1) == set(range(6)) and not started(b0) & started(b1)
