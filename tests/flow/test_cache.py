import os

import numpy as np
import pytest

from himem.config.flow import FlowConfig
from himem.data.schema import Episode
from himem.data.store import EpisodeStore
from himem.data.synthetic import make_episode, make_synthetic_store
from himem.errors import DataError, StaleCacheError
from himem.flow import cache as flow_cache
from himem.flow.cache import FlowSource, check_cache, compute_cache, episode_path

REFRESH = "himem flow --store S --run R"


@pytest.fixture()
def store(tmp_path):
    return make_synthetic_store(tmp_path / "store", episodes=4, T=10, size=32, action_free=1)


def test_cache_shapes_dtype_and_source(store, tmp_path):
    cfg = FlowConfig(size=16, dis_preset="fast")
    m = compute_cache(store, tmp_path / "flow", cfg, progress=False)
    assert m["episodes"] == [0, 1, 2, 3] and m["size"] == 16 and m["cameras"] == ["front", "wrist"]
    with np.load(episode_path(tmp_path / "flow", 0)) as z:
        assert z["flow"].shape == (9, 2, 2, 16, 16) and z["flow"].dtype == np.float16
    src = FlowSource(tmp_path / "flow")
    assert src.read(0, 0, 4).shape == (4, 2, 2, 16, 16)
    assert src.read(0, 8, 10).shape == (1, 2, 2, 16, 16)  # T-1 rows: shorter near the end
    assert src.read(0, 9, 11).shape[0] == 0
    wrist = FlowSource(tmp_path / "flow", cameras=["wrist"])
    assert np.array_equal(wrist.read(1, 0, 3)[:, 0], src.read(1, 0, 3)[:, 1])
    with pytest.raises(DataError, match="camera 'side'"):
        FlowSource(tmp_path / "flow", cameras=["side"])
    check_cache(tmp_path / "flow", store, cfg, REFRESH)  # fresh: no error


class _ConstantPixelFlow:
    """A fake backend: every pixel moves (0.25 W, -0.125 H) pixels, whatever the frame size."""

    name = "const"

    def __call__(self, f0, f1):
        n, h, w = f0.shape[:3]
        out = np.empty((n, h, w, 2), np.float32)
        out[..., 0], out[..., 1] = 0.25 * w, -0.125 * h
        return out


def test_cached_flow_is_normalized_by_view_size(tmp_path, monkeypatch):
    st = EpisodeStore.create(tmp_path / "s", cameras={"a": (48, 64), "b": (32, 32)}, proprio_dim=4, action_dim=2)
    ep = make_episode(T=4, size=64, cameras=("a", "b"), seed=3)
    ep.images["a"] = ep.images["a"][:, :48]  # a non-square view: W=64, H=48
    ep.images["b"] = ep.images["b"][:, :32, :32]
    st.append(ep)
    monkeypatch.setattr(flow_cache, "make_backend", lambda c: _ConstantPixelFlow())
    with pytest.raises(DataError, match="set flow.size"):
        compute_cache(st, tmp_path / "bad", FlowConfig(size=0), progress=False)
    for compute, size in ((0, 16), (24, 8), (24, 0)):
        out = tmp_path / f"flow{compute}_{size}"
        compute_cache(st, out, FlowConfig(size=size, compute_size=compute), progress=False)
        flow = FlowSource(out).episode(0)  # (T-1, V, 2, S, S)
        assert flow.shape[:3] == (3, 2, 2)
        assert np.allclose(flow[:, :, 0], 0.25, atol=1e-3) and np.allclose(flow[:, :, 1], -0.125, atol=1e-3)


def test_dis_flow_in_the_cache_is_normalized(tmp_path):
    # A textured frame translated 3 px right per step: normalized x-flow = 3 / W at any resolution.
    import cv2

    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur(rng.integers(0, 255, (96, 128)).astype(np.uint8), (0, 0), 1.5)
    tex = np.repeat(cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX)[..., None], 3, 2)
    frames = np.stack([tex[16:80, 24 - 3 * t : 88 - 3 * t] for t in range(4)])  # (4, 64, 64, 3)
    st = EpisodeStore.create(tmp_path / "s", cameras={"front": (64, 64)}, proprio_dim=4, action_dim=2)
    st.append(Episode(images={"front": np.ascontiguousarray(frames)}, proprio=np.zeros((4, 4), np.float32), action=np.zeros((4, 2), np.float32)))
    for compute in (0, 32):
        out = tmp_path / f"flow{compute}"
        compute_cache(st, out, FlowConfig(size=8, compute_size=compute), progress=False)
        centre = FlowSource(out).episode(0)[:, 0, :, 2:6, 2:6]  # (3, 2, 4, 4)
        assert abs(np.median(centre[:, 0]) - 3 / 64) < 0.006, compute
        assert abs(np.median(centre[:, 1])) < 0.006


def test_stale_or_missing_cache_is_refused(store, tmp_path):
    cfg = FlowConfig(size=16, dis_preset="fast")
    with pytest.raises(StaleCacheError, match="missing.*himem flow --store S --run R"):
        check_cache(tmp_path / "flow", store, cfg, REFRESH)
    compute_cache(store, tmp_path / "flow", cfg, progress=False)
    with pytest.raises(StaleCacheError, match=r"stale \(it was computed with") as e:
        check_cache(tmp_path / "flow", store, FlowConfig(size=8, dis_preset="fast"), REFRESH)
    assert "\n" not in str(e.value) and str(e.value).endswith("`himem flow --store S --run R`")
    store.append(make_episode(T=10, size=32, seed=99))
    with pytest.raises(StaleCacheError, match="store's episodes changed"):
        check_cache(tmp_path / "flow", EpisodeStore(store.root), cfg, REFRESH)


class _Counting:
    """Wraps the real DIS backend: counts calls and can simulate a kill after n episodes."""

    def __init__(self, kill_after=None):
        from himem.flow.backends import DISBackend

        self.inner, self.calls, self.kill_after = DISBackend("fast"), 0, kill_after

    def __call__(self, f0, f1):
        # one call per camera (2 cameras per episode)
        if self.kill_after is not None and self.calls >= 2 * self.kill_after:
            raise KeyboardInterrupt  # the process is killed half way through the run
        self.calls += 1
        return self.inner(f0, f1)


def test_killed_run_resumes_without_recomputing_finished_episodes(store, tmp_path, monkeypatch):
    cfg = FlowConfig(size=16, dis_preset="fast")
    root = tmp_path / "flow"
    killer = _Counting(kill_after=2)
    monkeypatch.setattr(flow_cache, "make_backend", lambda c: killer)
    with pytest.raises(KeyboardInterrupt):
        compute_cache(store, root, cfg, progress=False)
    done = sorted(p.name for p in root.glob("[0-9]*.npz"))
    assert done == ["000000.npz", "000001.npz"]
    assert not (root / "manifest.json").exists()
    (root / ".tmp-deadbeef-000002.npz").write_bytes(b"half a file")  # a write cut off by the kill
    mtimes = {n: os.stat(root / n).st_mtime_ns for n in done}
    with pytest.raises(StaleCacheError):
        check_cache(root, store, cfg, REFRESH)

    counter = _Counting()
    monkeypatch.setattr(flow_cache, "make_backend", lambda c: counter)
    compute_cache(store, root, cfg, progress=False)
    assert counter.calls == 2 * 2  # only episodes 2 and 3 (2 cameras each)
    assert {n: os.stat(root / n).st_mtime_ns for n in done} == mtimes
    assert not list(root.glob(".tmp-*"))
    check_cache(root, store, cfg, REFRESH)

    # a store that grew: only the new episode is computed
    store.append(make_episode(T=10, size=32, seed=42))
    counter2 = _Counting()
    monkeypatch.setattr(flow_cache, "make_backend", lambda c: counter2)
    compute_cache(EpisodeStore(store.root), root, cfg, progress=False)
    assert counter2.calls == 2


def test_parallel_workers_match_serial(store, tmp_path):
    a = compute_cache(store, tmp_path / "a", FlowConfig(size=16, dis_preset="fast", workers=1), progress=False)
    b = compute_cache(store, tmp_path / "b", FlowConfig(size=16, dis_preset="fast", workers=2), progress=False)
    assert a["key"] == b["key"]
    for i in a["episodes"]:
        assert np.array_equal(FlowSource(tmp_path / "a").episode(i), FlowSource(tmp_path / "b").episode(i))


def test_visualize_writes_colour_wheel_images(store, tmp_path):
    compute_cache(store, tmp_path / "flow", FlowConfig(size=16, dis_preset="fast"), visualize=tmp_path / "vis",
                  visualize_episodes=1, progress=False)
    pngs = sorted((tmp_path / "vis" / "000000").glob("*.png"))
    assert len(pngs) == 2 * 9  # 2 cameras x (T-1) transitions
    import cv2

    img = cv2.imread(str(pngs[0]))
    assert img.shape == (32, 64, 3)  # frame | flow side by side
