"""LeRobot datasets out: the schema against golden files, the round trip through our importer, resume after a kill,
action-free episodes, file rotation and errors by name (``himem.data.lerobot_export``)."""

import json
from pathlib import Path

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow", reason="the lerobot extra (pyarrow, av) is part of make test's extras")
pq = pytest.importorskip("pyarrow.parquet")
pytest.importorskip("av")

from himem.cli.main import main as cli
from himem.data.lerobot import LeRobotDataset, LeRobotMapping, import_lerobot
from himem.data.lerobot_export import MASK_FEATURE, ExportOptions, export_lerobot, image_stats, vector_stats
from himem.data.schema import Episode
from himem.data.store import EpisodeStore
from himem.errors import ConfigError, DataError

GOLDEN = Path(__file__).resolve().parent / "golden"
LENGTHS = (12, 9, 15)
FRONT, WRIST = "observation.images.front", "observation.images.wrist"


def frames(T: int, h: int, w: int, seed: int) -> np.ndarray:
    """A yellow square crossing a gradient, 2 px right and 1 px down a step: every frame differs from the others by
    more than AV1's error, so "closest to its own original" is a real test."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([xx * 200 // w, yy * 200 // h, np.full_like(xx, 50)], -1).astype(np.uint8)
    x0, y0 = rng.integers(0, min(h, w) // 2, 2)
    out = []
    for t in range(T):
        f = base.copy()
        x, y = (x0 + 2 * t) % (w - w // 4), (y0 + t) % (h - h // 4)
        f[y : y + h // 4, x : x + w // 4] = (230, 200, 40)
        out.append(f)
    return np.stack(out)


def episode(e: int, T: int, action_free: bool = False, fps: float = 10.0) -> Episode:
    rng = np.random.default_rng(e)
    return Episode(images={"front": frames(T, 32, 32, e), "wrist": frames(T, 24, 32, e + 10)},
                   proprio=rng.normal(size=(T, 3)).astype(np.float32),
                   action=None if action_free else rng.normal(size=(T, 2)).astype(np.float32),
                   instruction=f"pick {e % 2}", task="pick", fps=fps,
                   extras={"next.reward": (np.arange(T) == T - 1).astype(np.float32)[:, None]},
                   metadata={"proprio_names": ["x", "y", "z"], "seed": e})


def make_store(root: Path, lengths=LENGTHS, action_free=(), fps: float = 10.0) -> EpisodeStore:
    st = EpisodeStore.create(root, cameras={"front": (32, 32), "wrist": (24, 32)}, proprio_dim=3, action_dim=2, fps=fps)
    for e, T in enumerate(lengths):
        st.append(episode(e, T, action_free=e in action_free, fps=fps))
    return st


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """One store and its export, made once (about half a second): the tests that change them copy first."""
    base = tmp_path_factory.mktemp("export")
    st = make_store(base / "store")
    summary = export_lerobot(st, base / "ds", ExportOptions(robot_type="test_arm"), progress=False)
    return st, base / "ds", summary


def schema(path: Path) -> list[list[str]]:
    return [[f.name, str(f.type)] for f in pq.read_schema(path)]


def test_the_layout_is_lerobots_as_the_golden_files_say(exported):
    _, root, summary = exported
    # info.json: every field and value (golden/README.md says where each comes from in LeRobot 0.6.1's writer)
    assert json.loads((root / "meta" / "info.json").read_text()) == json.loads((GOLDEN / "lerobot_v30_info.json").read_text())
    assert (root / "meta" / "info.json").read_text().startswith('{\n    "codebase_version": "v3.0",')  # indent 4
    golden = json.loads((GOLDEN / "lerobot_v30_tables.json").read_text())
    assert schema(root / "meta" / "episodes" / "chunk-000" / "file-000.parquet") == golden["episodes_columns"]
    data = root / "data" / "chunk-000" / "file-000.parquet"
    assert schema(data) == golden["data_columns"]
    hf = json.loads(pq.read_schema(data).metadata[b"huggingface"])
    assert hf["info"] == {"features": golden["data_hf_features"]} and len(hf["fingerprint"]) == 16
    tasks = root / "meta" / "tasks.parquet"
    assert schema(tasks) == golden["tasks_columns"]
    assert json.loads(pq.read_schema(tasks).metadata[b"pandas"])["index_columns"] == golden["tasks_pandas_index"]
    files = sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())
    assert files == ["data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet", "meta/info.json",
                     "meta/stats.json", "meta/tasks.parquet", f"videos/{FRONT}/chunk-000/file-000.mp4",
                     f"videos/{WRIST}/chunk-000/file-000.mp4"]
    assert not root.with_name(root.name + ".partial").exists()
    assert summary["episodes"] == 3 and summary["frames"] == 36 and summary["extras"] == ["next.reward"]


def test_offsets_timestamps_tasks_and_stats(exported):
    st, root, _ = exported
    eps = pq.read_table(root / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    data = pq.read_table(root / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    assert [r["length"] for r in eps] == list(LENGTHS) and [r["tasks"] for r in eps] == [["pick 0"], ["pick 1"], ["pick 0"]]
    assert pq.read_table(root / "meta" / "tasks.parquet").to_pydict() == {"task_index": [0, 1], "task": ["pick 0", "pick 1"]}
    start = 0
    for r, T in zip(eps, LENGTHS, strict=True):
        assert (r["dataset_from_index"], r["dataset_to_index"]) == (start, start + T)
        start += T
        for key in (FRONT, WRIST):  # the episodes lie end to end in one file, each as long as its frames
            assert r[f"videos/{key}/to_timestamp"] - r[f"videos/{key}/from_timestamp"] == pytest.approx(T / 10)
    for key in (FRONT, WRIST):
        assert eps[0][f"videos/{key}/from_timestamp"] == 0.0
        assert [r[f"videos/{key}/from_timestamp"] for r in eps[1:]] == [r[f"videos/{key}/to_timestamp"] for r in eps[:-1]]
    assert data["index"] == list(range(36)) and data["episode_index"] == [0] * 12 + [1] * 9 + [2] * 15
    assert data["frame_index"][:13] == [*range(12), 0] and data["task_index"][12:22] == [1] * 9 + [0]
    assert data["timestamp"][:3] == [0.0, pytest.approx(0.1), pytest.approx(0.2)]
    # stats.json: LeRobot's keys; vectors over every frame, images per channel (3, 1, 1) in [0, 1] over sampled frames
    stats = json.loads((root / "meta" / "stats.json").read_text())
    assert list(stats) == ["action", "observation.state", FRONT, WRIST, "next.reward", "timestamp", "frame_index",
                           "episode_index", "index", "task_index"]
    for s in stats.values():
        assert list(s) == ["min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"]
    state = np.concatenate([st.read_episode(i).proprio for i in st.episode_indices()])
    assert stats["observation.state"]["count"] == [36]
    np.testing.assert_array_equal(stats["observation.state"]["min"], state.min(0))
    np.testing.assert_allclose(stats["observation.state"]["mean"], state.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats["observation.state"]["std"], state.std(0), rtol=1e-4)
    q = np.asarray(stats["observation.state"]["q50"])  # histogram quantiles, within a bin or two of numpy's
    assert np.all(np.abs(q - np.median(state, 0)) < 0.25 * state.std(0))
    img = np.asarray(stats[FRONT]["mean"])
    front = np.concatenate([st.read_episode(i).images["front"] for i in st.episode_indices()])
    assert img.shape == (3, 1, 1) and stats[FRONT]["count"] == [36]  # fewer than 100 frames: all are sampled
    np.testing.assert_allclose(img[:, 0, 0], front.reshape(-1, 3).mean(0) / 255, rtol=1e-5)
    assert 0 <= np.min(stats[WRIST]["min"]) and np.max(stats[WRIST]["max"]) <= 1
    assert eps[1]["stats/frame_index/max"] == [8.0] and eps[2]["stats/index/min"] == [21.0]
    assert np.asarray(eps[0][f"stats/{FRONT}/std"]).shape == (3, 1, 1)


def test_image_stats_sample_frames_and_subsample_large_ones():
    """LeRobot's sampling: every frame below 100, then T**0.75 of them; sides of 300 px or more read every k-th pixel."""
    big = np.random.default_rng(0).integers(0, 256, (150, 310, 320, 3), dtype=np.uint8)
    s = image_stats(big)
    assert s["count"].tolist() == [100] and s["mean"].shape == (3, 1, 1) and s["mean"].dtype == np.float32
    sub = big[np.round(np.linspace(0, 149, 100)).astype(int)][:, ::2, ::2].reshape(-1, 3)
    np.testing.assert_array_equal(s["max"][:, 0, 0], sub.max(0) / np.float32(255.0))
    v = vector_stats(np.arange(10))  # integers are promoted (float64), a (T,) feature has stats of shape (1,)
    assert v["mean"].tolist() == [4.5] and v["min"].dtype == np.float64 and v["count"].tolist() == [10]


def test_the_export_round_trips_through_our_importer(exported, tmp_path):
    st, root, _ = exported
    ds = LeRobotDataset(root)
    assert ds.version == "v3.0" and ds.fps == 10.0 and ds.default_cameras() == {"front": FRONT, "wrist": WRIST}
    import_lerobot(root, tmp_path / "back", LeRobotMapping(task="pick"), progress=False)
    back = EpisodeStore(tmp_path / "back")
    assert len(back) == 3 and back.cameras == st.cameras
    worst = 0.0
    for i, j in zip(st.episode_indices(), back.episode_indices(), strict=True):
        a, b = st.read_episode(i), back.read_episode(j)
        np.testing.assert_array_equal(a.proprio, b.proprio)  # float32 through parquet: bit for bit
        np.testing.assert_array_equal(a.action, b.action)
        assert b.instruction == a.instruction and b.task == a.task and b.fps == a.fps
        assert b.metadata["lerobot"]["tasks"] == [a.instruction] and b.metadata["lerobot"]["state_names"] == ["x", "y", "z"]
        np.testing.assert_array_equal(b.extras["next.reward"], a.extras["next.reward"])
        for cam in ("front", "wrist"):
            orig, dec = a.images[cam].astype(np.float32), b.images[cam].astype(np.float32)
            err = np.abs(dec[:, None] - orig[None]).mean(axis=(2, 3, 4))  # (decoded, original) mean abs error
            assert np.array_equal(err.argmin(axis=1), np.arange(len(orig)))  # every frame closest to its own
            worst = max(worst, float(np.diag(err).max()))
    assert worst < 8.0  # AV1 at crf 30 on 32 px frames: about 3-5 grey levels of 255 on average


class Killed(Exception):
    pass


def kill_at(stage: str, n: int):
    def hook(what, k):
        if (what, k) == (stage, n):
            raise Killed(f"{what} {k}")
    return hook


def same_dataset(a: Path, b: Path) -> None:
    for rel in ("meta/info.json", "meta/stats.json"):
        assert (a / rel).read_text() == (b / rel).read_text(), rel
    for rel in ("data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet", "meta/tasks.parquet"):
        assert pq.read_table(a / rel).equals(pq.read_table(b / rel)), rel


def test_a_killed_export_resumes_where_it_stopped(exported, tmp_path):
    st, clean, _ = exported
    out, opts = tmp_path / "ds", ExportOptions(robot_type="test_arm")
    partial = tmp_path / "ds.partial"
    with pytest.raises(Killed):  # killed while encoding episode 1's second camera: its folder is half written
        export_lerobot(st, out, opts, progress=False, hook=kill_at("encoded", 1))
    names = sorted(p.name for p in (partial / "episodes").iterdir())
    assert not out.exists() and names[1:] == ["000000"] and names[0].startswith(".tmp-")
    with pytest.raises(Killed):  # re-run, killed again after staging one more episode
        export_lerobot(st, out, opts, progress=False, hook=kill_at("staged", 1))
    assert sorted(p.name for p in (partial / "episodes").iterdir()) == ["000000", "000001"]  # the leftover is gone
    with pytest.raises(Killed):  # re-run, killed while assembling the dataset
        export_lerobot(st, out, opts, progress=False, hook=kill_at("videos", 0))
    assert not out.exists()
    summary = export_lerobot(st, out, opts, progress=False)
    assert summary["staged_now"] == 0 and summary["resumed_already_staged"] == 3  # all staged before the last kill
    assert not partial.exists()
    same_dataset(out, clean)


def test_a_kill_after_the_final_rename_only_tidies_up(exported, tmp_path):
    st, clean, _ = exported
    out, opts = tmp_path / "ds", ExportOptions(robot_type="test_arm")
    with pytest.raises(Killed):
        export_lerobot(st, out, opts, progress=False, hook=kill_at("renamed", 0))
    assert out.is_dir() and (tmp_path / "ds.partial").exists()
    assert export_lerobot(st, out, opts, progress=False)["staged_now"] == 0
    assert not (tmp_path / "ds.partial").exists()
    same_dataset(out, clean)
    with pytest.raises(DataError, match="already exists"):
        export_lerobot(st, out, opts, progress=False)


def test_a_resume_with_a_changed_store_or_options_is_refused(tmp_path):
    st = make_store(tmp_path / "store", lengths=(6, 5))
    with pytest.raises(Killed):
        export_lerobot(st, tmp_path / "ds", progress=False, hook=kill_at("staged", 1))
    with pytest.raises(DataError, match="unfinished export with other cameras, options"):
        export_lerobot(st, tmp_path / "ds", ExportOptions(cameras=("front",)), progress=False)
    st.append(episode(7, 4))
    with pytest.raises(DataError, match="unfinished export with other episodes, fingerprint"):
        export_lerobot(st, tmp_path / "ds", progress=False)


def test_action_free_episodes_are_skipped_or_written_with_a_mask(tmp_path):
    st = make_store(tmp_path / "store", lengths=(6, 5, 7), action_free=(1,))
    with pytest.warns(RuntimeWarning, match="1 episodes with unlabelled steps were not exported"):
        s = export_lerobot(st, tmp_path / "skip", progress=False)
    assert s["episodes"] == 2 and s["skipped_action_free"] == [1] and not s["action_mask_feature"]
    info = json.loads((tmp_path / "skip" / "meta" / "info.json").read_text())
    assert info["total_frames"] == 13 and MASK_FEATURE not in info["features"]
    s = export_lerobot(st, tmp_path / "mask", ExportOptions(action_free="mask"), progress=False)
    assert s["episodes"] == 3 and s["action_mask_feature"]
    info = json.loads((tmp_path / "mask" / "meta" / "info.json").read_text())
    assert info["features"][MASK_FEATURE] == {"dtype": "bool", "shape": [1], "names": None}
    data = pq.read_table(tmp_path / "mask" / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    assert data[MASK_FEATURE] == [True] * 6 + [False] * 5 + [True] * 7
    assert data["action"][6:11] == [[0.0, 0.0]] * 5
    ep = LeRobotDataset(tmp_path / "mask").read_episode(1)  # our importer keeps the mask as an extra
    assert not ep.extras[MASK_FEATURE].any() and not ep.action.any()
    st2 = make_store(tmp_path / "free", lengths=(4,), action_free=(0,))
    with pytest.raises(DataError, match="were skipped; LeRobot trains on every frame's action. Pass --action-free mask"):
        export_lerobot(st2, tmp_path / "none", progress=False)


def test_files_rotate_at_their_size_limits(tmp_path):
    """Tiny limits: each episode gets its own data file and mp4 (its video from t = 0), three files to a chunk folder
    of two; our importer still reads every episode."""
    st = make_store(tmp_path / "store", lengths=(5, 4, 6))
    opts = ExportOptions(data_files_size_in_mb=1e-6, video_files_size_in_mb=1e-6, chunks_size=2)
    export_lerobot(st, tmp_path / "ds", opts, progress=False)
    metas = sorted((tmp_path / "ds" / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    assert [p.relative_to(tmp_path / "ds").as_posix() for p in metas] == [  # the episodes table rotates alike
        "meta/episodes/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-001.parquet",
        "meta/episodes/chunk-001/file-000.parquet"]
    eps = [r for p in metas for r in pq.read_table(p).to_pylist()]
    assert [(r["meta/episodes/chunk_index"], r["meta/episodes/file_index"]) for r in eps] == [(0, 0), (0, 1), (1, 0)]
    assert [(r["data/chunk_index"], r["data/file_index"]) for r in eps] == [(0, 0), (0, 1), (1, 0)]
    assert [(r[f"videos/{FRONT}/chunk_index"], r[f"videos/{FRONT}/file_index"]) for r in eps] == [(0, 0), (0, 1), (1, 0)]
    assert [r[f"videos/{FRONT}/from_timestamp"] for r in eps] == [0.0, 0.0, 0.0]
    assert (tmp_path / "ds" / "videos" / FRONT / "chunk-001" / "file-000.mp4").is_file()
    ds = LeRobotDataset(tmp_path / "ds")
    for e, T in enumerate((5, 4, 6)):
        ep = ds.read_episode(e)
        assert ep.images["front"].shape == (T, 32, 32, 3)
        np.testing.assert_array_equal(ep.action, st.read_episode(e).action)


def test_cameras_episodes_and_fps_override(tmp_path):
    st = make_store(tmp_path / "store", lengths=(5, 4, 6), fps=12.5)
    with pytest.raises(DataError, match=r"12.5 fps; LeRobot's fps is an integer. Pass --fps-override 12"):
        export_lerobot(st, tmp_path / "ds", progress=False)
    s = export_lerobot(st, tmp_path / "ds", ExportOptions(cameras=("wrist",), episodes=(2, 0), fps_override=12),
                       progress=False)
    assert s["cameras"] == [WRIST] and s["frames"] == 11 and s["fps"] == 12
    info = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())
    assert info["fps"] == 12 and FRONT not in info["features"] and info["features"][WRIST]["info"]["video.fps"] == 12
    data = pq.read_table(tmp_path / "ds" / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    assert data["timestamp"][:2] == [0.0, pytest.approx(1 / 12)] and data["episode_index"] == [0] * 6 + [1] * 5
    np.testing.assert_array_equal(LeRobotDataset(tmp_path / "ds").read_episode(0).proprio, st.read_episode(2).proprio)


def test_errors_name_the_problem(tmp_path, capsys):
    st = make_store(tmp_path / "store", lengths=(4, 4))
    with pytest.raises(ConfigError, match=r"no camera 'frnt' \(did you mean 'front'\?\)"):
        export_lerobot(st, tmp_path / "a", ExportOptions(cameras=("frnt",)), progress=False)
    with pytest.raises(ConfigError, match=r"--episodes names episode 5, which store .* does not have \(2 episodes: 0..1\)"):
        export_lerobot(st, tmp_path / "a", ExportOptions(episodes=(0, 5)), progress=False)
    with pytest.raises(ConfigError, match="action_free 'drop'"):
        export_lerobot(st, tmp_path / "a", ExportOptions(action_free="drop"), progress=False)
    with pytest.raises(ConfigError, match="--fps-override 0"):
        export_lerobot(st, tmp_path / "a", ExportOptions(fps_override=0), progress=False)
    with pytest.raises(DataError, match="no store.json found"):
        export_lerobot(tmp_path / "nothing", tmp_path / "a", progress=False)
    (tmp_path / "taken").mkdir()
    with pytest.raises(DataError, match="taken already exists; export to a new folder"):
        export_lerobot(st, tmp_path / "taken", progress=False)
    assert not (tmp_path / "a").exists() and not (tmp_path / "a.partial").exists()
    # the CLI: one line naming the problem, exit status 1; and a working run prints its summary
    assert cli(["export-lerobot", str(tmp_path / "store"), "--out", str(tmp_path / "c"), "--cameras", "frnt"]) == 1
    assert "himem export-lerobot: error: --cameras: the store has no camera 'frnt'" in capsys.readouterr().err
    assert cli(["export-lerobot", str(tmp_path / "store"), "--out", str(tmp_path / "c"), "--episodes", "1:2",
                "--no-progress"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["episodes"] == 1 and out["frames"] == 4 and out["out"] == str(tmp_path / "c")
    assert json.loads((tmp_path / "c" / "meta" / "info.json").read_text())["data_files_size_in_mb"] == 100


def test_trailing_unlabelled_steps_are_trimmed_by_default(tmp_path):
    """himem collect records the final observation after the last action (its action_mask False): the default export
    writes such an episode without it; one with an unlabelled step elsewhere is left out; skip leaves out both."""
    st = EpisodeStore.create(tmp_path / "store", cameras={"front": (32, 32), "wrist": (24, 32)}, proprio_dim=3,
                             action_dim=2, fps=10.0)
    tail, middle = episode(0, 8), episode(1, 7)
    tail.action_mask = np.array([True] * 7 + [False])
    middle.action_mask = np.array([True] * 3 + [False] + [True] * 3)
    st.append(tail)
    st.append(middle)
    st.append(episode(2, 6))
    with pytest.warns(RuntimeWarning, match="1 episodes with unlabelled steps"):
        s = export_lerobot(st, tmp_path / "trim", progress=False)
    assert s["episodes"] == 2 and s["skipped_action_free"] == [1] and s["trimmed_trailing_steps"] == {0: 1}
    info = json.loads((tmp_path / "trim" / "meta" / "info.json").read_text())
    assert info["total_frames"] == 7 + 6
    back = LeRobotDataset(tmp_path / "trim").read_episode(0)
    np.testing.assert_array_equal(back.action, tail.action[:7])
    np.testing.assert_array_equal(back.proprio, tail.proprio[:7])
    assert back.images["front"].shape[0] == 7
    with pytest.warns(RuntimeWarning, match="2 episodes with unlabelled steps"):
        s = export_lerobot(st, tmp_path / "skip", ExportOptions(action_free="skip"), progress=False)
    assert s["episodes"] == 1 and s["skipped_action_free"] == [0, 1]
