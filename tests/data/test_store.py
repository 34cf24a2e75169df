"""The native episode store: round trips, atomic appends, and clear errors on bad input."""

import multiprocessing as mp
import os
import shutil
import signal

import numpy as np
import pytest
from gated_writer import start_gated_writer  # tests/data is on sys.path under pytest

from himem.data.schema import Episode
from himem.data.store import EpisodeStore
from himem.data.synthetic import make_episode, make_synthetic_store
from himem.errors import DataError


def _store(tmp_path, **kw):
    return EpisodeStore.create(tmp_path / "s", cameras={"front": (16, 16), "wrist": (16, 16)}, proprio_dim=4, action_dim=2, **kw)


def _ep(T=10, seed=0, **kw):
    return make_episode(T=T, size=16, seed=seed, **kw)


def test_round_trip_and_windows(tmp_path):
    s = _store(tmp_path)
    ep = _ep(T=20)
    i = s.append(ep)
    assert i == 0 and len(s) == 1
    back = s.read_episode(0)
    for c in ("front", "wrist"):
        np.testing.assert_array_equal(back.images[c], ep.images[c])
    np.testing.assert_array_equal(back.proprio, ep.proprio)
    np.testing.assert_array_equal(back.action, ep.action)
    assert back.action_mask.all() and back.instruction == ep.instruction and back.metadata["phase"] == ep.metadata["phase"]
    w = s.read_window(0, 15, 30, cameras=["front"])
    assert w.proprio.shape == (5, 4) and list(w.images) == ["front"]
    # reopening sees the same content; the fingerprint changes when an episode is added
    fp = s.fingerprint()
    assert EpisodeStore(s.root).fingerprint() == fp
    s.append(_ep(seed=1))
    assert s.fingerprint() != fp


def test_action_free_episode_is_first_class(tmp_path):
    s = _store(tmp_path)
    s.append(_ep(action_free=True))
    back = s.read_episode(0)
    assert not back.action_mask.any() and np.all(back.action == 0)


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda e: e.images.pop("wrist"), r"missing camera 'wrist'"),
        (lambda e: e.images.__setitem__("front", e.images["front"][:, :8]), r"images\['front'\].*frame size"),
        (lambda e: e.images.__setitem__("front", e.images["front"][..., 0]), r"images\['front'\].*\(T, H, W, 3\)"),
        (lambda e: e.action.__setitem__((3, 0), np.nan), r"'action' has NaN/inf at step 3"),
        (lambda e: e.images.__setitem__("front", e.images["front"].astype(np.float32)), r"must be uint8"),
    ],
)
def test_bad_episode_errors_name_field_and_fix(tmp_path, mutate, match):
    s = _store(tmp_path)
    ep = _ep()
    mutate(ep)
    with pytest.raises(DataError, match=match):
        s.append(ep)
    assert len(s) == 0


def test_empty_episode_error(tmp_path):
    s = _store(tmp_path)
    ep = Episode(images={"front": np.zeros((0, 16, 16, 3), np.uint8), "wrist": np.zeros((0, 16, 16, 3), np.uint8)},
                 proprio=np.zeros((0, 4), np.float32), action=np.zeros((0, 2), np.float32), task="t")
    with pytest.raises(DataError, match="empty"):
        s.append(ep)


def test_truncated_and_corrupt_episode_errors(tmp_path):
    s = _store(tmp_path)
    s.append(_ep(T=40))
    s.append(_ep(T=40, seed=1))
    # corrupt: overwrite a compressed chunk of episode 0's front camera with garbage
    chunk_dir = s.root / "episodes" / "000000" / "images" / "front" / "c"
    chunk = min(p for p in chunk_dir.rglob("*") if p.is_file())
    chunk.write_bytes(b"\x00garbage" * 10)
    s2 = EpisodeStore(s.root)
    with pytest.raises(DataError, match=r"episode 0 field 'images/front'.*corrupt"):
        s2.read_episode(0)
    # truncated: delete the proprio array of episode 1
    shutil.rmtree(s.root / "episodes" / "000001" / "proprio")
    with pytest.raises(DataError, match=r"episode 1 has no field 'proprio'"):
        EpisodeStore(s.root).read_episode(1)
    assert len(EpisodeStore(s.root).check()) == 2
    # a corrupt store.json
    (s.root / "store.json").write_text("{not json")
    with pytest.raises(DataError, match="store.json is corrupt"):
        EpisodeStore(s.root)


def test_task_counts_per_finished_episode(tmp_path):
    s = _store(tmp_path)
    assert s.task_counts() == {}
    for k, task in enumerate(["a", "b", "a"]):
        s.append(_ep(seed=k, task=task))
    (s.root / "episodes" / ".tmp-unfinished").mkdir()  # a killed writer's leftover is not an episode
    assert s.task_counts() == {"a": 2, "b": 1}


def test_killed_append_is_never_visible(tmp_path):
    s = _store(tmp_path)
    s.append(_ep())
    # the writer stops at its first array, inside its temporary episode directory, and is never released: the kill
    # lands mid-write however fast or loaded the machine is
    p = start_gated_writer(s.root, tmp_path / "gate", seed=3, T=4000)
    assert [q for q in (s.root / "episodes").glob(".tmp-*") if q.is_dir()], "the writer's temporary directory is missing"
    os.kill(p.pid, signal.SIGKILL)
    p.join()
    # the writer must have died by the kill, mid-write; a writer that ended by itself (an error in it, or a finished
    # write) tests nothing here, and its exit code says which
    assert p.exitcode == -signal.SIGKILL, f"writer ended by itself (exit code {p.exitcode}) before the kill"
    left = sorted(q.name for q in (s.root / "episodes").iterdir())
    reader = EpisodeStore(s.root)
    assert reader.episode_indices() == [0]  # the partial episode is invisible
    assert reader.read_episode(0).length == 10
    assert reader.clean_tmp() >= 1, f"the killed writer's directory was kept; episodes/ held {left}"
    assert not list((s.root / "episodes").glob(".tmp-*"))  # its directory and its owner file are gone


def test_concurrent_writers_get_distinct_indices(tmp_path):
    s = _store(tmp_path)
    ctx = mp.get_context("spawn")
    ps = [ctx.Process(target=_append_small, args=(str(s.root), k)) for k in range(3)]
    [p.start() for p in ps]
    [p.join() for p in ps]
    assert EpisodeStore(s.root).episode_indices() == [0, 1, 2]


def _append_small(root, seed):
    EpisodeStore(root).append(make_episode(T=8, size=16, seed=seed))


def test_store_create_refuses_mismatch(tmp_path):
    _store(tmp_path)
    with pytest.raises(DataError, match="already exists"):
        _store(tmp_path)
    with pytest.raises(DataError, match="exists with"):
        EpisodeStore.create(tmp_path / "s", cameras={"front": (32, 32)}, proprio_dim=4, action_dim=2, exist_ok=True)
    with pytest.raises(DataError, match="no store.json"):
        EpisodeStore(tmp_path / "nothing")


def test_synthetic_store(tmp_path):
    s = make_synthetic_store(tmp_path / "syn", episodes=3, T=12, size=16, action_free=1)
    assert len(s) == 3 and not s.read_episode(2).action_mask.any() and s.read_episode(0).action_mask.all()


def test_direct_chunk_reads_equal_zarrs_and_other_layouts_go_through_zarr(tmp_path):
    """Episodes are read straight from their chunk files (the layout the store writes); every window of every field
    equals what zarr reads, edge chunks and empty windows included; an array of another layout (zstd, say) is read
    by zarr itself."""
    import zarr

    from himem.data import store as S

    s = _store(tmp_path)
    ep = _ep(T=37, seed=3)
    i = s.append(ep)
    g = s._group(i)
    z = zarr.open_group(str(s._path(i)), mode="r")
    keys = ["images/front", "images/wrist", "proprio", "action", "action_mask"]
    for key in keys:
        arr = g[key]
        assert isinstance(arr, S._ChunkFiles), key
        ref = z[key]
        assert arr.shape == ref.shape and arr.chunks == ref.chunks and arr.dtype == ref.dtype
        for a, b in [(0, 37), (0, 1), (15, 17), (16, 32), (30, 37), (36, 40), (5, 5), (20, 3)]:
            got, want = arr[a:b], ref[a:b]
            assert got.dtype == want.dtype and got.shape == want.shape and np.array_equal(got, want), (key, a, b)
            assert got.flags.writeable
    # another codec: zarr reads it
    other = zarr.create_array(str(s._path(i) / "extras" / "zstd_field"), shape=(37, 2), chunks=(10, 2), dtype="float32",
                              compressors=zarr.codecs.ZstdCodec())
    other[:] = np.ones((37, 2), np.float32)
    arr = S._EpisodeGroup(s._path(i))["extras/zstd_field"]
    assert not isinstance(arr, S._ChunkFiles) and np.array_equal(arr[:], np.ones((37, 2), np.float32))
    with pytest.raises(KeyError):
        S._EpisodeGroup(s._path(i))["no_such_field"]
    # an array's zarr.json is parsed once per group: a second lookup reads no file and returns the same reader
    want = z["proprio"][0:37]
    (s._path(i) / "proprio" / "zarr.json").rename(s._path(i) / "proprio" / "moved.json")
    assert g["proprio"] is g["proprio"] and np.array_equal(g["proprio"][0:37], want)
    with pytest.raises(KeyError):  # a new group parses it again, and finds it gone
        S._EpisodeGroup(s._path(i))["proprio"]
