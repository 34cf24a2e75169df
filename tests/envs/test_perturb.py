"""Robustness perturbations: the expert is unaffected, draws are deterministic, the memory property holds."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
pytest.importorskip("mujoco")
pytest.importorskip("gymnasium")

from expert_rollout import cue_blind_stretch, run_expert  # tests/envs is on sys.path under pytest

from himem.envs import make_env
from himem.envs.perturb import DIMENSIONS, PERTURBATIONS, corrupt, gaussian_blur, parse_spec, perturbation
from himem.errors import ConfigError

pytestmark = pytest.mark.sim
SIZE = 24
STRONGEST = {d: max(PERTURBATIONS[d]) for d in DIMENSIONS}




def _same(o1, o2) -> bool:
    return (np.array_equal(o1["proprio"], o2["proprio"]) and o1["instruction"] == o2["instruction"]
            and all(np.array_equal(o1["images"][c], o2["images"][c]) for c in o1["images"]))


@pytest.mark.parametrize("dim", DIMENSIONS)
@pytest.mark.parametrize("task", ["observe_and_pick_up", "press_button", "swap_blocks_bimanual"])
def test_expert_unaffected_at_strongest_level(task, dim):
    render = dim in ("noise", "camera")  # the rendered paths that could raise; the expert never reads images
    env = make_env(task, image_size=16, render=render, perturb=perturbation(dim, STRONGEST[dim]))
    ok = [run_expert(env, 1_000_000 + s)[2][-1]["success"] for s in range(4)]
    assert sum(ok) == 4, f"{task} under {dim}:{STRONGEST[dim]}: expert solved {sum(ok)}/4"


def test_deterministic_given_seed_and_seed_dependent():
    p = {**parse_spec("noise:3,layout:3,robot_init:3,language:3")}
    env = make_env("press_button", image_size=SIZE, perturb=p)
    a, _, _ = run_expert(env, 5)
    b, _, _ = run_expert(env, 5)
    assert len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    c, _ = env.reset(seed=6)
    assert not np.array_equal(c["images"]["front"], a[0]["images"]["front"]) and c["proprio"][0] != a[0]["proprio"][0]


@pytest.mark.parametrize("task", ["observe_and_pick_up", "put_back_block"])
def test_memory_property_survives_perturbations(task):
    """Cue-only variants stay byte-identical from the cue hiding to the first differing action, perturbed.

    Sensor noise is left out of the mix: its draws follow the absolute step, and with a displaced layout the two
    variants may hide the cue at different steps, so their frames would match only up to the noise."""
    p = parse_spec("layout:3,robot_init:2,light:2,background:3,camera:1")
    env = make_env(task, image_size=SIZE, delay=4, perturb=p)
    c0, c1 = env.task.test_cues
    a, b = run_expert(env, 3, c0), run_expert(env, 3, c1)
    (oa, _, ia), (ob, _, ib) = a, b
    assert ia[-1]["success"] and ib[-1]["success"]
    ha, hb, d = cue_blind_stretch(a, b)
    assert d is not None and d >= 4
    assert all(_same(oa[ha + k], ob[hb + k]) for k in range(d + 1))
    assert any(not _same(oa[t], ob[t]) for t in range(min(ha, hb)))


def test_each_dimension_changes_what_it_should():
    base = make_env("press_button", image_size=SIZE)
    o0, _ = base.reset(seed=0)
    pos0 = {k: o.pos.copy() for k, o in base.world.objs.items() if not o.hidden}
    for dim in ("camera", "light", "background", "noise"):
        env = make_env("press_button", image_size=SIZE, perturb=perturbation(dim, 2))
        o, _ = env.reset(seed=0)
        assert not np.array_equal(o["images"]["front"], o0["images"]["front"]), dim
        if dim in ("camera", "noise"):  # front camera only (LIBERO-Plus corrupts the agent view only)
            assert np.array_equal(o["images"]["wrist"], o0["images"]["wrist"]), dim
        assert np.array_equal(o["proprio"], o0["proprio"]) and o["instruction"] == o0["instruction"], dim
    env = make_env("press_button", image_size=SIZE, perturb=perturbation("layout", 3))
    env.reset(seed=0)
    objs = env.world.objs
    shift = {k: objs[k].pos - pos0[k] for k in pos0 if k not in ("lamp", "feedback", "side")}
    v = next(iter(shift.values()))
    assert 0.045 < np.linalg.norm(v[:2]) < 0.055 and all(np.allclose(s, v, atol=2e-4) for s in shift.values())
    assert np.array_equal(objs["lamp"].pos, pos0["lamp"])
    dis = [k for k in objs if k.startswith("distractor")]
    assert len(dis) == 5 and all(not objs[k].hidden for k in dis)
    env = make_env("press_button", image_size=SIZE, perturb=perturbation("robot_init", 3))
    o, _ = env.reset(seed=0)
    d = np.abs(o["proprio"][:3] - o0["proprio"][:3])
    assert d.max() > 0.005 and d.max() <= 0.06 + 1e-4
    env = make_env("press_button", image_size=SIZE, perturb=perturbation("language", 3))
    o, _ = env.reset(seed=0)
    assert o["instruction"] != o0["instruction"] and env.observation_space["instruction"].contains(o["instruction"])
    assert base.task.instruction({"color": "red"}, np.random.default_rng(0), "train") not in o["instruction"]


def test_blur_and_noise_math():
    img = np.zeros((16, 16, 3), np.uint8)
    img[8, 8] = 255
    b = gaussian_blur(img.astype(float), 1.5)
    assert b.sum() == pytest.approx(255 * 3, rel=1e-6) and b[8, 8, 0] < 255 and b[8, 9, 0] > 0
    rng = np.random.default_rng(0)
    out = corrupt(np.full((32, 32, 3), 128, np.uint8), {"image_noise": 8.0}, rng, 0.0)
    assert out.dtype == np.uint8 and 6 < out.astype(float).std() < 10
    flat = corrupt(np.full((32, 32, 3), 77, np.uint8), {"image_blur": 2.0, "motion_blur": 10.0}, rng, 30.0)
    assert np.all(flat == 77)  # blurs keep a flat image flat


def test_bad_perturbations_raise():
    with pytest.raises(ConfigError, match="did you mean"):
        perturbation("camra", 1)
    with pytest.raises(ConfigError, match="level"):
        perturbation("camera", 7)
    with pytest.raises(ConfigError, match="DIM:LEVEL"):
        parse_spec("camera")
    with pytest.raises(ConfigError, match="table_texture"):
        make_env("pick_place", perturb={"table_texture": "marble"})
    with pytest.raises(ConfigError, match="distractors"):
        make_env("pick_place", perturb={"distractors": 9})
    with pytest.raises(ConfigError, match="unknown keys"):
        make_env("pick_place", perturb={"camera_ofset": (0, 0, 0)})
    assert perturbation("noise", 0) == {}
