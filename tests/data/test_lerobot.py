"""LeRobot datasets in: v3.0 and v2.1 roots read into episodes, imported into a store (resumably), errors by name."""

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pyarrow", reason="the lerobot extra (pyarrow, av) is part of make test's extras")
pytest.importorskip("av")

sys.path.insert(0, str(Path(__file__).resolve().parent))
from lerobot_fixture import ACTION, FRONT, make_episodes, write_v3, write_v21

from himem.cli.main import main as cli
from himem.data.lerobot import LeRobotDataset, LeRobotMapping, import_lerobot, parse_cameras
from himem.data.store import EpisodeStore
from himem.errors import DataError

WRITERS = {"v3.0": write_v3, "v2.1": write_v21}


@pytest.fixture(scope="module")
def episodes():
    return make_episodes()


@pytest.fixture(scope="module", params=sorted(WRITERS))
def dataset(request, tmp_path_factory, episodes):
    root = tmp_path_factory.mktemp("lerobot") / f"demo_{request.param.replace('.', '')}"
    return request.param, WRITERS[request.param](root, episodes)


def test_episodes_read_back(dataset, episodes):
    version, root = dataset
    ds = LeRobotDataset(root)
    assert ds.version == version and ds.fps == 10.0 and sorted(ds.episodes) == [0, 1, 2]
    assert ds.default_cameras() == {"front": FRONT, "wrist": "observation.images.wrist"}
    for e, ref in enumerate(episodes):
        ep = ds.read_episode(e)
        T = len(ref["state"])
        assert ep.images["front"].shape == (T, 64, 64, 3) and ep.images["wrist"].shape == (T, 32, 32, 3)
        np.testing.assert_array_equal(ep.images["wrist"], ref["wrist"])  # parquet PNGs are lossless
        np.testing.assert_array_equal(ep.proprio, ref["state"])
        np.testing.assert_array_equal(ep.action, ref["action"])
        # AV1 is lossy but every decoded frame is closest to its own original: no frame is shifted or repeated
        dec, orig = ep.images["front"].astype(np.float32), ref["front"].astype(np.float32)
        err = np.abs(dec[:, None] - orig[None]).mean(axis=(2, 3, 4))  # (T decoded, T original)
        assert np.array_equal(err.argmin(axis=1), np.arange(T)) and np.diag(err).max() < 6.0
        assert ep.instruction == ref["task"] and ep.task == root.name and ep.fps == 10.0
        np.testing.assert_array_equal(ep.extras["next.reward"][:, 0], ref["reward"])
        assert "task_index" in ep.extras and "timestamp" not in ep.extras and "frame_index" not in ep.extras
        lr = ep.metadata["lerobot"]
        assert lr["episode_index"] == e and lr["codebase_version"] == version and lr["robot_type"] == "test_arm"
        assert lr["state_names"] == ["j0", "j1", "j2"] and lr["action_names"] == ["a0", "a1"]


def test_import_resizes_resumes_and_refuses_another_dataset(dataset, episodes, tmp_path):
    _, root = dataset
    out = tmp_path / "store"
    m = LeRobotMapping(cameras=parse_cameras("top=observation.images.front,hand=observation.images.wrist"), size=(32, 32),
                       task="insert")
    first = import_lerobot(root, out, m, episodes=[1], progress=False)  # as if killed after one episode
    assert first["written"] == 1
    s = import_lerobot(root, out, m, progress=False)
    assert s["written"] == 2 and s["skipped_already_there"] == 1 and s["episodes_in_store"] == 3
    again = import_lerobot(root, out, m, progress=False)
    assert again["written"] == 0 and again["skipped_already_there"] == 3
    store = EpisodeStore(out)
    assert store.cameras == {"top": (32, 32), "hand": (32, 32)} and store.proprio_dim == 3 and store.action_dim == 2
    assert store.meta["info"]["lerobot"]["mapping"]["size"] == [32, 32] and store.task_counts() == {"insert": 3}
    by_source = {store.info(i).metadata["lerobot"]["episode_index"]: i for i in store.episode_indices()}
    assert sorted(by_source) == [0, 1, 2]
    for e, ref in enumerate(episodes):
        ep = store.read_episode(by_source[e])
        np.testing.assert_array_equal(ep.action, ref["action"])
        assert ep.images["top"].shape == (len(ref["state"]), 32, 32, 3) and ep.action_mask.all()
    other = tmp_path / "other"
    shutil.copytree(root, other)
    with pytest.raises(DataError, match="holds an import of"):
        import_lerobot(other, out, m, progress=False)


def test_action_free_import(dataset, tmp_path):
    _, root = dataset
    with pytest.raises(DataError, match="--action-dim"):
        import_lerobot(root, tmp_path / "a", LeRobotMapping(action_key=None), progress=False)
    import_lerobot(root, tmp_path / "b", LeRobotMapping(action_key=None), action_dim=7, progress=False)
    store = EpisodeStore(tmp_path / "b")
    ep = store.read_episode(store.episode_indices()[0])
    assert store.action_dim == 7 and not ep.action_mask.any()


def test_bad_input_is_named(dataset, tmp_path):
    _, root = dataset
    bad = tmp_path / "bad"
    shutil.copytree(root, bad)
    with pytest.raises(DataError, match="no meta/info.json"):
        LeRobotDataset(tmp_path)
    ds = LeRobotDataset(bad)
    with pytest.raises(DataError, match=r"camera 'observation.images.frnt' is not a feature \(did you mean 'observation.images.front'"):
        ds.read_episode(0, LeRobotMapping(cameras={"front": "observation.images.frnt"}))
    with pytest.raises(DataError, match="state key"):
        ds.read_episode(0, LeRobotMapping(state_key="observation.joints"))
    with pytest.raises(DataError, match="no episode 9"):
        ds.read_episode(9)
    for mp4 in bad.glob("videos/**/*.mp4"):
        mp4.unlink()
    with pytest.raises(DataError, match=r"episode 0, camera 'observation.images.front': video .* is missing"):
        ds.read_episode(0)
    for f in bad.glob("data/**/*.parquet"):
        f.write_bytes(b"not a parquet file")
    with pytest.raises(DataError, match=r"episode 0: cannot read .*corrupt"):
        LeRobotDataset(bad).read_episode(0, LeRobotMapping(cameras={"wrist": "observation.images.wrist"}))
    info = json.loads((bad / "meta/info.json").read_text())
    (bad / "meta/info.json").write_text(json.dumps({**info, "codebase_version": "v1.6"}))
    with pytest.raises(DataError, match="codebase_version 'v1.6'"):
        LeRobotDataset(bad)


def test_nan_action_is_refused_by_the_store(tmp_path, episodes):
    eps = [dict(e) for e in episodes[:1]]
    eps[0]["action"] = eps[0]["action"].copy()
    eps[0]["action"][3, 1] = np.nan
    root = write_v3(tmp_path / "nan", eps)
    with pytest.raises(DataError, match=r"field 'action' has NaN/inf at step 3"):
        import_lerobot(root, tmp_path / "store", progress=False)


def test_cli_lists_and_imports(dataset, tmp_path, capsys):
    _, root = dataset
    assert cli(["import-lerobot", str(root), "--out", str(tmp_path / "s"), "--list"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert listed["cameras"]["front"] == FRONT and listed["features"][ACTION]["shape"] == [2]
    assert cli(["import-lerobot", str(root), "--out", str(tmp_path / "s"), "--size", "32", "--episodes", "0:2", "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out)["written"] == 2
    assert cli(["store", "info", str(tmp_path / "s")]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["episodes"] == 2 and info["source"]["lerobot"]["root"] == str(root.resolve())
    assert cli(["import-lerobot", str(root), "--out", str(tmp_path / "s"), "--episodes", "0:x"]) == 1
    assert "expected A:B" in capsys.readouterr().err


def test_imported_store_trains_stage1(dataset, tmp_path):
    """The imported store (cameras of two frame sizes) goes through the pipeline like a collected one: flow cache, then
    Stage I trains and resumes."""
    import torch

    from himem.config import apply_overrides, get_preset
    from himem.flow.cache import compute_cache
    from himem.stages import stage1

    torch.set_num_threads(1)
    _, root = dataset
    import_lerobot(root, tmp_path / "store", progress=False)  # front 64 px, wrist 32 px: views of two sizes
    store = EpisodeStore(tmp_path / "store")
    cfg = apply_overrides(get_preset("tiny"), [f"data.store={store.root}", "data.cameras=front,wrist", "train1.steps=2",
                                                "train1.save_every=1", "train1.batch_size=4", "data.val_fraction=0.34"])
    compute_cache(store, tmp_path / "run" / "flow", cfg.flow, progress=False)
    assert stage1.train(cfg, tmp_path / "run", progress=False, stop_at=1).name == "step_000001"
    assert stage1.train(cfg, tmp_path / "run", resume=True, progress=False).name == "step_000002"
