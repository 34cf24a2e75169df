"""LIBERO's scripted experts: the demonstration import, the expert's goal parsing and geometry, collect's argument
checks (here, without LIBERO), and (in the LIBERO venv, `make env-libero`) one demonstration of LIBERO-Object task 0
collected and imported."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from himem.bench.libero import demo_key, import_demos
from himem.envclients import libero as L
from himem.envclients import libero_expert as X
from himem.errors import DataError

ROOT = Path(__file__).resolve().parents[2]
ENV_PY = ROOT / ".venv-libero" / "bin" / "python"
SOUP = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"
BOWL = "pick_up_the_black_bowl_on_the_stove_and_place_it_on_the_plate"


def _demo(path: Path, task: str, init: int, seed: int, T: int = 9, S: int = 16, suite: str = "libero_object", **change):
    rng = np.random.default_rng(seed)
    d = {"image_agentview": rng.integers(0, 255, (T, S, S, 3), dtype=np.uint8),
         "image_wrist": rng.integers(0, 255, (T, S, S, 3), dtype=np.uint8), "cameras": np.array(["agentview", "wrist"]),
         "proprio": rng.normal(size=(T, 8)).astype(np.float32), "action": rng.uniform(-1, 1, (T, 7)).astype(np.float32),
         "instruction": np.array(task.replace("_", " ")), "task": np.array(task), "suite": np.array(suite),
         "task_index": np.array(0), "episode": np.array(init), "init_state": np.array(init), "seed": np.array(seed),
         "success_step": np.array(T - 3), "settle": np.array(3), "fps": np.array(20.0), "noise": np.array(0.2),
         "noise_prob": np.array(0.5)}
    d.update(change)
    d = {k: v for k, v in d.items() if v is not None}
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **d)
    return d


def test_import_demos_keeps_every_array_under_the_clients_camera_names_and_resumes_by_task_init_and_seed(tmp_path):
    from himem.data.store import EpisodeStore

    demos = tmp_path / "demos"
    a = _demo(demos / SOUP / "0000.npz", SOUP, 0, 11000)
    _demo(demos / SOUP / "0001.npz", SOUP, 1, 11001)
    _demo(demos / BOWL / "0000.npz", BOWL, 0, 11000, suite="libero_spatial")
    assert import_demos(demos, tmp_path / "data") == {SOUP: 2, BOWL: 1}
    store = EpisodeStore(tmp_path / "data")
    assert store.cameras == {"agentview": (16, 16), "wrist": (16, 16)} and store.proprio_dim == 8 and store.action_dim == 7
    assert len(store) == 3 and store.task_counts() == {SOUP: 2, BOWL: 1}
    i = store.find_key(demo_key("libero_object", SOUP, 0, 11000))
    ep, info = store.read_episode(i), store.info(i)
    np.testing.assert_array_equal(ep.images["agentview"], a["image_agentview"])
    np.testing.assert_array_equal(ep.images["wrist"], a["image_wrist"])
    np.testing.assert_array_equal(ep.proprio, a["proprio"])
    np.testing.assert_array_equal(ep.action, a["action"])
    assert ep.instruction == SOUP.replace("_", " ") and ep.task == SOUP and ep.fps == 20.0
    assert {k: info.metadata[k] for k in ("suite", "init_state", "seed", "success_step", "settle")} == \
        {"suite": "libero_object", "init_state": 0, "seed": 11000, "success_step": 6, "settle": 3}
    _demo(demos / SOUP / "0002.npz", SOUP, 2, 11002)
    assert import_demos(demos, tmp_path / "data") == {SOUP: 3, BOWL: 1}  # a re-run appends only the new file
    assert len(EpisodeStore(tmp_path / "data")) == 4
    # the same init state under another seed is another demonstration
    _demo(demos / SOUP / "0050.npz", SOUP, 0, 11050)
    import_demos(demos, tmp_path / "data")
    assert len(EpisodeStore(tmp_path / "data")) == 5


def test_import_demos_names_a_bad_file_its_field_and_the_fix(tmp_path):
    with pytest.raises(DataError, match=r"no demonstrations.*collect --suite libero_object"):
        import_demos(tmp_path / "none", tmp_path / "data")
    _demo(tmp_path / "d1" / SOUP / "0000.npz", SOUP, 0, 11000, success_step=None)
    with pytest.raises(DataError, match=r"0000.npz: field 'success_step' missing.*re-run the same `collect` command"):
        import_demos(tmp_path / "d1", tmp_path / "data")
    _demo(tmp_path / "d2" / SOUP / "0000.npz", SOUP, 0, 11000, cameras=np.array(["front", "wrist"]))
    with pytest.raises(DataError, match=r"field 'cameras' is \['front', 'wrist'\], expected \['agentview', 'wrist'\]"):
        import_demos(tmp_path / "d2", tmp_path / "data")
    _demo(tmp_path / "d3" / SOUP / "0000.npz", SOUP, 0, 11000, success_step=np.array(0))
    with pytest.raises(DataError, match=r"'success_step' is 0, expected 1\.\.9"):
        import_demos(tmp_path / "d3", tmp_path / "data")
    _demo(tmp_path / "d4" / SOUP / "0000.npz", BOWL, 0, 11000)
    with pytest.raises(DataError, match=rf"field 'task' is '{BOWL}' but the file lies in {SOUP}/"):
        import_demos(tmp_path / "d4", tmp_path / "data")


def test_the_expert_reads_its_goal_from_the_bddl_predicates_and_refuses_others():
    sites = {"basket_1_contain_region": SimpleNamespace(parent_name="basket_1"),
             "floor_bin_region": SimpleNamespace(parent_name=None)}
    g = X.parse_goal({"goal_state": [["in", "alphabet_soup_1", "basket_1_contain_region"]],
                      "obj_of_interest": ["alphabet_soup_1", "basket_1"]}, sites, SOUP)
    assert g == [X.Goal("in", "alphabet_soup_1", "basket_1", "basket_1_contain_region")]
    g = X.parse_goal({"goal_state": [["On", "akita_black_bowl_1", "plate_1"]], "obj_of_interest": ["akita_black_bowl_1"]},
                     {}, BOWL)
    assert g == [X.Goal("on", "akita_black_bowl_1", "plate_1", None)]
    with pytest.raises(X.ExpertError, match=r"task t: goal predicate \(close microwave_1\) is not one the scripted expert"):
        X.parse_goal({"goal_state": [["close", "microwave_1"]]}, {}, "t")
    with pytest.raises(X.ExpertError, match="task t: no goal predicate"):
        X.parse_goal({"goal_state": []}, {}, "t")
    with pytest.raises(X.ExpertError, match="belongs to no object"):
        X.parse_goal({"goal_state": [["in", "a", "floor_bin_region"]]}, sites, "t")
    with pytest.raises(X.ExpertError, match="obj_of_interest starts with 'b'"):
        X.parse_goal({"goal_state": [["on", "a", "plate_1"]], "obj_of_interest": ["b", "a"]}, {}, "t")


def test_a_route_rises_over_what_lies_under_the_hand_and_comes_down_past_it():
    # a 4 cm tall box 20 cm along the route, under the open gripper; the fingertips reach 9.5 mm below the site
    box = X._box_surface(np.array([0.02, 0.02, 0.02])) + [0.2, 0.0, 0.02]
    fp = X.gripper_footprint(X.OPENINGS[0])
    r = X.Route(fp, box, np.array([0.0, 0.0]), np.array([0.4, 0.0]), yaw=0.0, clear=0.02)
    assert r.need[0] == -np.inf and r.need[-1] == -np.inf
    assert max(r.need) == pytest.approx(0.04 - X.FINGER_BOTTOM + 0.02, abs=1e-9)
    # below what the next stretch needs: up in place; high enough: on toward the end; past the box: down to end_z
    np.testing.assert_allclose(r.target(np.array([0.15, 0.0, 0.03]), end_z=0.0), [0.15, 0.0, max(r.need)])
    np.testing.assert_allclose(r.target(np.array([0.15, 0.0, 0.08]), end_z=0.0), [0.4, 0.0, max(r.need)])
    # the hand (its lowest point 3.1 cm above the site, 10.5 cm either side) still over the box: its need; then end_z
    np.testing.assert_allclose(r.target(np.array([0.3, 0.0, 0.08]), end_z=0.01), [0.4, 0.0, 0.04 - X.HAND[2] + 0.02])
    np.testing.assert_allclose(r.target(np.array([0.35, 0.0, 0.08]), end_z=0.01), [0.4, 0.0, 0.01])
    # the hand is 21 cm long along the closing axis: turned across the route (yaw 90) it meets the box sooner
    across = X.Route(fp, box, np.array([0.0, 0.0]), np.array([0.4, 0.0]), yaw=math.pi / 2)
    along = X.Route(fp, box, np.array([0.0, 0.0]), np.array([0.4, 0.0]), yaw=0.0)
    assert np.isfinite(along.need).sum() > np.isfinite(across.need).sum()
    # a vertical rise is blocked by a point over the footprint and above the object's top, not by what it stands on
    assert X.blocked_above(fp, np.array([[0.05, 0.0, 0.10]]), np.zeros(3), 0.0, above=0.05) == 1
    assert X.blocked_above(fp, np.array([[0.05, 0.0, 0.10]]), np.zeros(3), 0.0, above=0.12) == 0
    assert X.blocked_above(fp, np.array([[0.05, 0.0, -0.05]]), np.zeros(3), 0.0, above=-1.0) == 0


def test_rotations_and_the_symmetric_closing_axis():
    for axis, angle in (([0, 0, 1], 0.3), ([1, 1, 0], 2.0), ([0, 1, 0], math.pi - 1e-6), ([1, 0, 0], 0.0)):
        R = X.axis_angle(np.array(axis, float), angle)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        v = X.rotvec(R)
        assert np.linalg.norm(v) == pytest.approx(angle, abs=1e-5)
        np.testing.assert_allclose(X.axis_angle(v, np.linalg.norm(v)) if angle else np.eye(3), R, atol=1e-5)
    np.testing.assert_allclose(X.rot_z(0.4), X.axis_angle(np.array([0.0, 0.0, 1.0]), 0.4), atol=1e-12)
    # the fingers are symmetric: a closing axis at t or t + pi, whichever turns the wrist less
    assert X._nearest_yaw(math.radians(170), math.radians(-20)) == pytest.approx(math.radians(-10))
    assert X._nearest_yaw(math.radians(30), math.radians(10)) == pytest.approx(math.radians(30))
    # R_DOWN: the site's z points down and its x (the closing axis) along world y, LIBERO's starting pose
    np.testing.assert_array_equal(X.R_DOWN[:, 2], [0, 0, -1])
    np.testing.assert_array_equal(X.R_DOWN[:, 0], [0, 1, 0])
    assert np.linalg.det(X.R_DOWN) == pytest.approx(1.0)


def test_collect_refuses_bad_values_before_it_imports_libero(tmp_path):
    with pytest.raises(SystemExit, match=r"--seed: 7 is the eval's seed.*default 11"):
        L.collect("libero_object", None, 5, tmp_path, seed=7)
    with pytest.raises(SystemExit, match=r"--episodes: 0"):
        L.collect("libero_object", None, 0, tmp_path)
    with pytest.raises(SystemExit, match=r"--max-attempts: 3 is fewer than --episodes 5"):
        L.collect("libero_object", None, 5, tmp_path, max_attempts=3)
    with pytest.raises(SystemExit, match=r"--noise -1.0"):
        L.collect("libero_object", None, 5, tmp_path, noise=-1.0)
    with pytest.raises(SystemExit, match="unknown suite 'libero_9'"):
        L.main(["collect", "--suite", "libero_9", "--out", str(tmp_path)])
    # a resumed run must use the recipe the directory was collected with
    (tmp_path / "summary.json").write_text(json.dumps({"suite": "libero_object", "size": 64, "noise": 0.2, "noise_prob": 0.5,
                                                       "settle": 10, "seed": 11}))
    with pytest.raises(SystemExit, match=r"collected with size 64, not 32; resume with the same flags or collect into another --out"):
        L.collect("libero_object", None, 5, tmp_path, size=32)
    assert "libero" not in sys.modules and "libero.libero" not in sys.modules
    assert L.parse_policy("expert") == "expert"


def _env():
    # this tree's code first: the venv's editable install may point at another checkout
    return dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore",
                PYTHONPATH=os.pathsep.join([str(ROOT / "src"), *filter(None, [os.environ.get("PYTHONPATH")])]))


@pytest.mark.slow
@pytest.mark.libero
def test_in_the_libero_venv_one_expert_demonstration_of_libero_object_task_0(tmp_path):
    """Needs .venv-libero (`make env-libero`; `make test-libero` builds it and runs this test)."""
    if not ENV_PY.exists():
        pytest.fail(f"no LIBERO venv at {ENV_PY}: run `make env-libero` first (or `make test-libero`, which builds it "
                    "and runs this test)")
    out = tmp_path / "demos"
    cmd = [str(ENV_PY), "-m", "himem.envclients.libero", "collect", "--suite", "libero_object", "--tasks", "0",
           "--episodes", "1", "--size", "32", "--out", str(out), "--no-progress"]
    r = subprocess.run(cmd, env=_env(), capture_output=True, text=True, check=False, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    files = sorted((out / SOUP).glob("*.npz"))
    assert [f.name for f in files] == ["0000.npz"]  # the expert succeeds from init state 0 at its first attempt
    z = np.load(files[0])
    T = z["action"].shape[0]
    assert z["image_agentview"].shape == z["image_wrist"].shape == (T, 32, 32, 3)
    assert z["image_agentview"].dtype == np.uint8 and z["image_agentview"].std() > 5  # a scene, not a blank frame
    assert z["proprio"].shape == (T, 8) and z["proprio"].dtype == np.float32
    assert z["action"].shape == (T, 7) and z["action"].dtype == np.float32 and np.abs(z["action"]).max() <= 1.0
    assert list(z["cameras"]) == ["agentview", "wrist"]
    assert (str(z["task"]), str(z["suite"]), int(z["init_state"]), int(z["seed"])) == (SOUP, "libero_object", 0, 11000)
    assert str(z["instruction"]) == "pick up the alphabet soup and place it in the basket"
    # the settle tail: 10 steps recorded past the first success, which came inside the protocol's 280 steps
    assert int(z["settle"]) == 10 and 1 <= int(z["success_step"]) <= L.MAX_STEPS["libero_object"]
    assert T == int(z["success_step"]) + 10
    # the proprio's first three entries follow the commanded moves: the hand ends over the basket, not where it began
    assert np.linalg.norm(z["proprio"][-1, :3] - z["proprio"][0, :3]) > 0.2
    summary = json.loads((out / "summary.json").read_text())
    t = summary["tasks"][SOUP]
    assert (t["episodes"], t["attempts"], t["expert_success_rate"]) == (1, 1, 1.0)
    assert summary["size"] == 32 and summary["seed"] == 11 and summary["cameras"] == ["agentview", "wrist"]
    before = files[0].stat().st_mtime_ns
    r = subprocess.run(cmd, env=_env(), capture_output=True, text=True, check=False, timeout=600)  # resumes: nothing left
    assert r.returncode == 0, r.stderr[-3000:]
    assert files[0].stat().st_mtime_ns == before and len(list((out / SOUP).iterdir())) == 1
    from himem.data.store import EpisodeStore

    assert import_demos(out, tmp_path / "data") == {SOUP: 1}
    store = EpisodeStore(tmp_path / "data")
    assert len(store) == 1 and store.cameras == {"agentview": (32, 32), "wrist": (32, 32)}
    assert store.read_episode(store.episode_indices()[0]).length == T
