"""The memory suite: the memory property, expert success, determinism, rules, spaces."""

from __future__ import annotations

import itertools
import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
pytest.importorskip("mujoco")
pytest.importorskip("gymnasium")

from expert_rollout import cue_blind_stretch, run_expert, same_obs  # tests/envs is on sys.path under pytest

from himem.envs import MEMORY_TASKS, TASKS, make_env
from himem.envs.experts import make_expert
from himem.errors import ConfigError

pytestmark = pytest.mark.sim
SIZE = 24




_same = same_obs


@pytest.mark.parametrize("mode", ["wait", "distractor"])
@pytest.mark.parametrize("task", MEMORY_TASKS)
def test_memory_property(task, mode):
    """Cue-only variants, aligned at the cue hiding: identical frames + proprio up to the first differing action,
    for at least the delay. With the distractor delay, the delay is the cue-independent side-button press."""
    delay = 4 if mode == "wait" else 8  # the distractor: press the side button and come back, >= 8 steps
    env = make_env(task, image_size=SIZE, delay=delay, delay_mode=mode)
    c0, c1 = env.task.test_cues
    a, b = run_expert(env, 3, c0), run_expert(env, 3, c1)
    (oa, _, ia), (ob, _, ib) = a, b
    assert ia[-1]["success"] and ib[-1]["success"]
    ha, hb, d = cue_blind_stretch(a, b)
    assert ha > 0 and hb > 0
    assert any(not _same(oa[t], ob[t]) for t in range(min(ha, hb))), "the cue never showed: the variants look the same before hiding"
    assert d is not None, "the expert acts the same for both cues"
    assert d >= delay, f"identical stretch {d} shorter than the delay {delay}"
    for k in range(d + 1):
        assert _same(oa[ha + k], ob[hb + k]), f"observation {k} steps after the cue was hidden differs between cues"


@pytest.mark.parametrize("task", list(TASKS))
def test_expert_succeeds(task):
    env = make_env(task, image_size=SIZE, render=False)
    ok = [run_expert(env, seed)[2][-1]["success"] for seed in range(10)]
    assert sum(ok) >= 9, f"{task}: expert solved {sum(ok)}/10"


@pytest.mark.parametrize("task", MEMORY_TASKS)
def test_expert_succeeds_with_distractor(task):
    env = make_env(task, image_size=SIZE, render=False, delay_mode="distractor")
    ok = [run_expert(env, seed)[2][-1]["success"] for seed in range(10)]
    assert sum(ok) >= 9, f"{task}: expert solved {sum(ok)}/10"


def test_deterministic_and_cue_keeps_layout():
    env = make_env("observe_and_pick_up", image_size=SIZE)
    o1, a1, _ = run_expert(env, 7)
    o2, a2, _ = run_expert(env, 7)
    assert len(o1) == len(o2) and all(_same(x, y) for x, y in zip(o1, o2))
    assert all(np.array_equal(x, y) for x, y in zip(a1, a2))
    oa, _ = env.reset(seed=11, options={"cue": 0})
    la = {k: o.pos.copy() for k, o in env.world.objs.items() if k != "target"}
    ia = oa["instruction"]
    ob, _ = env.reset(seed=11, options={"cue": 1})
    lb = {k: o.pos.copy() for k, o in env.world.objs.items() if k != "target"}
    assert all(np.array_equal(la[k], lb[k]) for k in la) and ia == ob["instruction"]
    assert env.world.s.target != 0 or env.world.s.n == 1


def test_distractor_rules():
    env = make_env("observe_and_pick_up", image_size=SIZE, render=False, delay_mode="distractor")
    _, _, infos = run_expert(env, 2)
    assert infos[-1]["success"] and any(i["distract"] for i in infos) and not infos[-1]["distract"]
    env.reset(seed=2)  # pressing the side button when the lamp is not blue fails
    x = make_expert(env)
    for a in itertools.chain(x.grip(0, False, env.obs_steps), x.move(0, (0, 0, 0.16), 1)):
        env.step(a)  # observation phase, then the lamp turns blue: press the side button twice
    for a in itertools.chain(x.press(0, x.pos("side")), x.press(0, x.pos("side"), reach=False)):
        _, _, term, _, info = env.step(a)
        if term:
            break
    assert info["failure"] and "side button" in info["failure_reason"]
    with pytest.raises(ConfigError, match="delay_mode"):
        make_env("pick_place", delay_mode="distractor")


def test_moving_during_observation_fails():
    env = make_env("press_button", image_size=SIZE)
    env.reset(seed=0)
    p0 = env.world.arms[0].pos.copy()
    _, _, term, _, info = env.step(np.array([0.004, -0.003, 0, -1], np.float32))  # within hold_tolerance: frozen, no failure
    assert not term and np.array_equal(env.world.arms[0].pos, p0)
    _, _, term, _, info = env.step(np.array([0.02, 0, 0, -1], np.float32))
    assert term and info["failure"] and "lamp was red" in info["failure_reason"]
    env.reset(seed=0)
    _, _, term, _, info = env.step(np.array([0, 0, 0, 1], np.float32))  # closing the gripper is a motion too
    assert term and info["failure"]


def test_wrong_object_fails_at_once():
    env = make_env("observe_and_pick_up", image_size=SIZE, render=False, delay=2)
    env.reset(seed=1)
    x = make_expert(env)
    wrong = f"cand{(env.world.s.target + 1) % env.world.s.n}"
    for a in itertools.chain(x.observe(), x.pick(0, x.pos(wrong))):
        _, _, term, _, info = env.step(a)
        if term:
            break
    assert info["failure"] and "wrong block" in info["failure_reason"]


def test_too_many_presses_fail():
    env = make_env("press_button", image_size=SIZE, render=False, delay=2)
    env.reset(seed=0, options={"cue": 1})  # n = 2
    x = make_expert(env)
    for a in itertools.chain(x.observe(), x.press(0, x.pos("button"), times=3)):
        _, _, term, _, info = env.step(a)
        if term:
            break
    assert info["failure"] and "more than 2" in info["failure_reason"]


def test_put_back_block_button_latches_when_pressed():
    """The stage is visible (the button stays lit once pressed); the start spot is the only thing to remember."""
    from himem.envs.memsuite.scene import BUTTON_LATCHED

    env = make_env("put_back_block", image_size=SIZE, delay=2)
    obs, _ = env.reset(seed=1)
    ex = make_expert(env)
    ex.reset(1)
    lit = []
    for _ in range(env.max_steps):
        obs, _, term, trunc, info = env.step(ex.select_action(obs))
        lit.append(tuple(env.world.rgba["button"]) == BUTTON_LATCHED)
        if term or trunc:
            break
    env.close()
    assert info["success"]
    k = lit.index(True)  # the press
    assert not any(lit[:k]) and all(lit[k:])  # unlit before, lit from the press to the end


def test_swap_needs_memory_middle_state_is_shared():
    """Both cue variants of swap_blocks pass through the same middle state (A on p, B on q)."""
    env = make_env("swap_blocks", image_size=SIZE, render=False, delay=2)
    mids = []
    for cue in (0, 1):
        _, _, infos = run_expert(env, 5, cue, max_steps=None)
        h = infos[-1]["cue_hidden_step"]
        env.reset(seed=5, options={"cue": cue})
        ex = make_expert(env)
        for _ in range(h):
            env.step(ex.select_action(None))
        mids.append({k: env.world.objs[k].pos.copy() for k in ("A", "B")})
    assert all(np.array_equal(mids[0][k], mids[1][k]) for k in ("A", "B"))


def test_spaces_instructions_and_bimanual():
    env = make_env("swap_blocks_bimanual", image_size=SIZE)
    obs, info = env.reset(seed=0)
    assert set(obs["images"]) == {"front", "wrist_left", "wrist_right"}
    assert env.action_space.shape == (8,) and obs["proprio"].shape == (10,)
    assert env.observation_space.contains(obs)
    assert {"success", "failure", "phase", "is_success"} <= set(info)
    tr = make_env("pick_place", image_size=SIZE, render=False, instruction_split="train")
    ho = make_env("pick_place", image_size=SIZE, render=False, instruction_split="heldout")
    def template_of(env, seed):  # the instruction with the colour word blanked out
        obs, _ = env.reset(seed=seed)
        return obs["instruction"].replace(obs["instruction"].split(" block")[0].split()[-1], "X")

    t_set = {template_of(tr, s) for s in range(60)}
    h_set = {template_of(ho, s) for s in range(60)}
    assert len(t_set) == 4 and len(h_set) == 2 and not (t_set & h_set)
    with pytest.raises(ConfigError, match="did you mean"):
        make_env("press_buton")
    with pytest.raises(ConfigError, match="camera"):
        make_env("press_button", cameras=["front", "top"])


def test_gymnasium_registration():
    import gymnasium as gym

    env = gym.make("himem/press_single_button-v0", image_size=SIZE)
    obs, _ = env.reset(seed=0)
    assert obs["images"]["front"].shape == (SIZE, SIZE, 3)
    env.close()


def test_perturb_hook():
    base = make_env("pick_place", image_size=SIZE)
    moved = make_env("pick_place", image_size=SIZE, perturb={"camera_offset": (0.05, 0.0, 0.0), "proprio_noise": 0.01})
    o1, _ = base.reset(seed=0)
    o2, _ = moved.reset(seed=0)
    assert not np.array_equal(o1["images"]["front"], o2["images"]["front"])
    assert np.array_equal(o1["images"]["wrist"], o2["images"]["wrist"])
    assert not np.array_equal(o1["proprio"], o2["proprio"]) and np.allclose(o1["proprio"], o2["proprio"], atol=0.1)
    with pytest.raises(ConfigError, match="perturb"):
        make_env("pick_place", perturb={"camera_ofset": (0, 0, 0)})
