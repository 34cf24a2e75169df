"""The store as a database (issue 27): live writers survive `clean`, commits retry only collisions, keys are unique,
damage is noticed by readers and `check`, and bad input is refused with a named error."""

import errno
import hashlib
import json
import multiprocessing as mp
import os
import time

import numpy as np
import pytest
from gated_writer import release, start_gated_writer  # tests/data is on sys.path under pytest

from himem.data.store import EpisodeStore
from himem.data.synthetic import make_episode
from himem.errors import DataError


def _store(tmp_path, **kw):
    return EpisodeStore.create(tmp_path / "s", cameras={"front": (16, 16), "wrist": (16, 16)}, proprio_dim=4, action_dim=2, **kw)


def _ep(T=40, seed=0, **kw):
    return make_episode(T=T, size=16, seed=seed, **kw)


def _tmp_dirs(s):
    return [p for p in (s.root / "episodes").glob(".tmp-*") if p.is_dir()]


# ---- live writers and `clean` ----------------------------------------------------------------------------------------
def test_clean_never_removes_a_live_writers_directory(tmp_path):
    s = _store(tmp_path)
    s.append(_ep())
    gate = tmp_path / "gate"
    p = start_gated_writer(s.root, gate, seed=3, T=400)  # it waits, mid-write, until released
    try:
        assert _tmp_dirs(s), "the writer's temporary directory is missing while it writes"
        removed = [s.clean_tmp() for _ in range(5)]
        assert removed == [0] * 5 and _tmp_dirs(s)  # a live writer's directory stays
    finally:
        release(gate)
        p.join()
    assert p.exitcode == 0
    r = EpisodeStore(s.root)
    assert r.episode_indices() == [0, 1] and r.check() == []
    np.testing.assert_array_equal(r.read_episode(1).images["front"], make_episode(T=400, size=16, seed=3).images["front"])


def test_clean_removes_dead_writers_and_only_old_ownerless_leftovers(tmp_path):
    s = _store(tmp_path)
    eps = s.root / "episodes"
    young, old = eps / ".tmp-young", eps / ".tmp-old"  # ownerless: an older himem's directories
    for d in (young, old):
        (d / "images").mkdir(parents=True)
        (d / "images" / "x").write_bytes(b"x")
    past = time.time() - 7200
    for p in (old, old / "images", old / "images" / "x"):
        os.utime(p, (past, past))
    dead = eps / ".tmp-dead"  # a writer that died: its owner record names it, nobody holds its lock
    dead.mkdir()
    (eps / ".tmp-dead.lock").write_text(json.dumps({"pid": 2**22 + 12345, "host": "h", "proc_start": None}))
    assert s.clean_tmp() == 2
    assert young.exists() and not old.exists() and not dead.exists() and not (eps / ".tmp-dead.lock").exists()
    assert s.clean_tmp(older_than_s=0) == 1 and not young.exists()


# ---- commits --------------------------------------------------------------------------------------------------------
def test_append_retries_only_rename_collisions(tmp_path, monkeypatch):
    s = _store(tmp_path)
    s.append(_ep(T=8))
    real, calls = os.rename, []

    def refuse(src, dst):
        calls.append(dst)
        raise PermissionError(errno.EACCES, "Permission denied", str(dst))

    monkeypatch.setattr(os, "rename", refuse)
    with pytest.raises(DataError, match=r"committing it .* failed \(PermissionError: Permission denied\)"):
        s.append(_ep(T=8, seed=1))
    assert len(calls) == 1 and not _tmp_dirs(s)

    def collide_twice(src, dst):  # a writer without the store lock (an older himem) takes the index first, twice
        calls.append(dst)
        if len(calls) <= 2:
            os.makedirs(dst)
            open(os.path.join(dst, "zarr.json"), "w").close()
            raise OSError(errno.ENOTEMPTY, "Directory not empty", str(dst))
        return real(src, dst)

    calls.clear()
    monkeypatch.setattr(os, "rename", collide_twice)
    assert s.append(_ep(T=8, seed=2)) == 3 and len(calls) == 3


def _append_keyed(root, seed):
    EpisodeStore(root).append(make_episode(T=8, size=16, seed=seed), key="collect/t/seed=7")


def test_same_key_is_stored_once_by_concurrent_writers(tmp_path):
    s = _store(tmp_path)
    ctx = mp.get_context("spawn")
    ps = [ctx.Process(target=_append_keyed, args=(str(s.root), k)) for k in range(3)]
    [p.start() for p in ps]
    [p.join() for p in ps]
    assert [p.exitcode for p in ps] == [0, 0, 0]
    r = EpisodeStore(s.root)
    assert len(r) == 1 and r.info(0).key == "collect/t/seed=7" and r.find_key("collect/t/seed=7") == 0
    assert r.append(_ep(T=8, seed=9), key="collect/t/seed=7") == 0 and len(r) == 1  # a duplicate returns the stored one
    assert r.append(_ep(T=8, seed=9)) == 1  # without a key nothing is deduplicated


# ---- damage ---------------------------------------------------------------------------------------------------------
def _chunk(s, i, key, t_chunk):
    return s.root / "episodes" / f"{i:06d}" / key / "c" / str(t_chunk)


def _delete_image_chunk(s):
    p = _chunk(s, 1, "images/front", 1)
    for f in p.rglob("*"):
        if f.is_file():
            f.unlink()


def _delete_action_chunk(s):
    (_chunk(s, 1, "action", 0) / "0").unlink()


def _write_nan(s):
    import zarr

    zarr.open_array(str(s.root / "episodes" / "000001" / "proprio"), mode="r+")[26, 0] = np.nan


def _flip_a_byte(s):
    """Flip the first byte of a chunk that zarr still decodes (silently wrong pixels, not a codec error)."""
    import zarr

    path = s.root / "episodes" / "000001" / "images" / "front"
    good = zarr.open_array(str(path), mode="r")[...]
    chunk = next(f for f in _chunk(s, 1, "images/front", 1).rglob("*") if f.is_file())
    data = bytearray(chunk.read_bytes())
    for off in range(len(data) // 2, len(data)):
        data[off] ^= 0x10
        chunk.write_bytes(bytes(data))
        try:
            if np.any(zarr.open_array(str(path), mode="r")[...] != good):
                return
        except Exception:  # noqa: BLE001, S110 (a flip the codec notices is not the case tested)
            pass
        data[off] ^= 0x10
    raise AssertionError("no silently-decoding flip found")


@pytest.mark.parametrize("damage, field", [(_delete_image_chunk, "images/front"), (_delete_action_chunk, "action"),
                                           (_write_nan, "proprio"), (_flip_a_byte, "images/front")])
def test_readers_and_check_notice_damage(tmp_path, damage, field):
    s = _store(tmp_path)
    for k in range(3):
        s.append(_ep(seed=k))
    damage(s)
    with pytest.raises(DataError, match=rf"episode 1 field '{field}' steps .* do not match their checksum"):
        EpisodeStore(s.root).read_episode(1)
    r = EpisodeStore(s.root)
    r.read_window(0, 0, 40)  # the other episodes read as before
    problems = r.check()
    assert len(problems) == 1 and "episode 1 " in problems[0]


def _as_old_episode(s, i, extras_order=()):
    """Turn episode ``i`` into one written before the checksums: no chunk_crc32 in its zarr.json, and its content hash
    computed over the extras in ``extras_order`` (the caller's order, as an older himem did)."""
    path = s.root / "episodes" / f"{i:06d}" / "zarr.json"
    meta = json.loads(path.read_text())
    ep = EpisodeStore(s.root).read_episode(i)
    h = hashlib.blake2b(digest_size=16)
    for k, v in [*((f"images/{c}", ep.images[c]) for c in s.cameras), ("proprio", ep.proprio), ("action", ep.action),
                 ("action_mask", ep.action_mask), *((f"extras/{k}", ep.extras[k]) for k in extras_order)]:
        h.update(k.encode())
        h.update(v.tobytes())
    h.update(json.dumps([ep.instruction, ep.task, ep.fps, ep.metadata], sort_keys=True).encode())
    del meta["attributes"]["chunk_crc32"]
    meta["attributes"]["content_hash"] = h.hexdigest()
    path.write_text(json.dumps(meta))


def test_check_recomputes_the_content_hash_of_old_episodes(tmp_path):
    import zarr

    s = _store(tmp_path)
    ep = _ep(seed=0)
    ep.extras = {"reward": np.linspace(0, 1, 40, dtype=np.float32), "done": np.arange(40) == 39}
    s.append(ep)
    s.append(_ep(seed=1))
    _as_old_episode(s, 0, extras_order=["reward", "done"])  # not sorted: the order is found again
    _as_old_episode(s, 1)
    assert EpisodeStore(s.root).check() == []
    zarr.open_array(str(s.root / "episodes" / "000001" / "action"), mode="r+")[5] = 0.5  # no checksums to catch it
    EpisodeStore(s.root).read_episode(1)  # an old episode reads without its checksums...
    problems = EpisodeStore(s.root).check()  # ...but check recomputes its content hash
    assert len(problems) == 1 and "episode 1 no longer matches its content_hash" in problems[0]
    zarr.open_array(str(s.root / "episodes" / "000001" / "proprio"), mode="r+")[26, 0] = np.inf
    with pytest.raises(DataError, match=r"episode 1 field 'proprio' has NaN/inf at step 26"):
        EpisodeStore(s.root).read_window(1, 20, 30)


def test_episode_without_zarr_json_is_reported_not_dropped(tmp_path):
    s = _store(tmp_path)
    for k in range(3):
        s.append(_ep(T=8, seed=k))
    (s.root / "episodes" / "000001" / "zarr.json").unlink()
    r = EpisodeStore(s.root)
    with pytest.warns(RuntimeWarning, match=r"\['000001'\] have no zarr.json"):
        assert r.episode_indices() == [0, 2]
    assert r.damaged_episodes() == ["000001"]
    problems = r.check()
    assert len(problems) == 1 and "000001 has no zarr.json" in problems[0]
    assert r.append(_ep(T=8, seed=5)) == 3  # the damaged episode's index stays taken


# ---- bad input ------------------------------------------------------------------------------------------------------
def _nan_extra(ep):
    r = np.zeros(ep.length, np.float64)
    r[3] = np.nan
    ep.extras["reward"] = r


@pytest.mark.parametrize("mutate, match", [
    (_nan_extra, r"field 'extras\['reward'\]' has NaN/inf at step 3"),
    (lambda ep: ep.extras.__setitem__("label", np.array(["a"] * ep.length, dtype=object)),
     r"field 'extras\['label'\]' has dtype object, allowed are bool, integer and float"),
    (lambda ep: ep.extras.__setitem__("name", np.array(["ab"] * ep.length)), r"'extras\['name'\]' has dtype <U2"),
])
def test_bad_extras_are_refused_by_name(tmp_path, mutate, match):
    s = _store(tmp_path)
    ep = _ep(T=8)
    mutate(ep)
    with pytest.raises(DataError, match=match):
        s.append(ep)
    assert len(s) == 0 and not _tmp_dirs(s)


@pytest.mark.parametrize("field, value", [("cameras", None), ("cameras", {"front": [16]}), ("action_dim", "2")])
def test_store_json_without_a_field_is_a_named_error(tmp_path, field, value):
    s = _store(tmp_path)
    meta = json.loads((s.root / "store.json").read_text())
    if value is None:
        del meta[field]
    else:
        meta[field] = value
    (s.root / "store.json").write_text(json.dumps(meta))
    with pytest.raises(DataError, match=rf"store.json field '{field}' must"):
        EpisodeStore(s.root)


def test_exists_error_names_the_python_argument(tmp_path):
    _store(tmp_path)
    with pytest.raises(DataError, match=r"already exists; open it with EpisodeStore\(root\), pass exist_ok=True"):
        _store(tmp_path)
    with pytest.raises(DataError, match=r"already exists; pass --append"):
        _store(tmp_path, exists_fix="pass --append")


def test_store_still_pickles(tmp_path):
    """Spawned DataLoader workers and pools receive the store pickled: its writer lock must not get in the way."""
    import pickle

    s = _store(tmp_path)
    s.append(_ep(T=8))
    s.read_episode(0)
    with s.lock():
        t = pickle.loads(pickle.dumps(s))
    assert t.read_episode(0).length == 8 and t.append(_ep(T=8, seed=1)) == 1
