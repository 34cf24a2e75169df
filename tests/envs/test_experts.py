"""The scripted experts' motion tolerances, under the execution noise `himem collect` records with."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
pytest.importorskip("mujoco")
pytest.importorskip("gymnasium")

from himem.envs import make_env
from himem.envs.experts import FINE_TOL, GRIP_TOL, HOME_TOL, PHASE_NAMES, RELEASE_TOL, make_expert
from himem.envs.memsuite import core
from himem.envs.record import DEFAULT_NOISE, DEFAULT_NOISE_PROB, perturb_action

pytestmark = pytest.mark.sim


def _noisy_rollouts(task: str, seeds: range, measure, what: str) -> list[float]:
    """Noisy rollouts of the expert (collection noise, none while the lamp is red): per seed, the first value that
    ``measure(expert, world, state)`` returns for an action about to be taken (``state``: a dict kept over the
    episode), which ends that rollout; ``what`` names the event in the error if an episode ends first."""
    env = make_env(task, image_size=24, render=False, delay=2)
    out = []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        ex = make_expert(env)
        ex.reset(seed)
        rng = np.random.default_rng(seed)
        state: dict = {}
        for _ in range(env.max_steps):
            a = ex.select_action(obs)
            value = measure(ex, env.world, state)
            if value is not None:
                out.append(float(value))
                break
            held = env.world.hold_left > 0
            obs, _, term, trunc, _ = env.step(a if held else perturb_action(a, rng, DEFAULT_NOISE, DEFAULT_NOISE_PROB))
            assert not (term or trunc), f"{task} seed {seed}: ended before {what}"
    env.close()
    return out


def _first_event_offsets(task: str, phase: str, target, seeds: range) -> list[float]:
    """At the expert's first action of ``phase``: the arm's xy distance (m) to the object ``target(world)``."""
    k = PHASE_NAMES.index(phase)

    def measure(ex, w, state):
        goal = state.setdefault("goal", ex.pos(target(w))[:2])  # where the object is at the start
        return np.linalg.norm(w.arms[0].pos[:2] - goal) if ex.phases[-1] == k else None

    return _noisy_rollouts(task, seeds, measure, f"the first {phase}")


def _departure_offsets(task: str, seeds: range) -> list[float]:
    """At the expert's first action after the return home and the delay that follows it (the departure to the next
    phase): the arm's distance (m) to its start pose."""
    home, wait = PHASE_NAMES.index("home"), PHASE_NAMES.index("wait")

    def measure(ex, w, state):
        if state.get("went_home") and ex.phases[-1] not in (home, wait):
            return np.linalg.norm(w.arms[0].pos - w.homes[0])
        state["went_home"] = state.get("went_home") or ex.phases[-1] == home
        return None

    return _noisy_rollouts(task, seeds, measure, "the departure after the return home")


def test_release_tolerance_wider_than_grasp():
    """A release happens once within RELEASE_TOL (1.5 cm) of its target, so the demonstrations show releases up to
    1.5 cm off the mat (where a learned policy comes down); a grasp still waits for GRIP_TOL (1 cm)."""
    assert GRIP_TOL < RELEASE_TOL < 0.02  # the world counts a block on a spot within 2 cm
    rel = _first_event_offsets("put_back_block", "release", lambda w: "mat", range(40))
    assert len(rel) == 40 and max(rel) <= RELEASE_TOL + 1e-6
    assert sum(o > GRIP_TOL for o in rel) >= 2, sorted(rel)[-5:]  # with GRIP_TOL for releases: none (max 0.71 cm)
    grasp = _first_event_offsets("pick_place", "grasp", lambda w: f"block{w.s.target}", range(20))
    assert max(grasp) <= GRIP_TOL + 1e-6


def test_the_return_home_ends_within_home_tol_so_departures_are_seen_off_the_exact_pose():
    """The return home ends once within HOME_TOL (1.5 cm), inside the world's 2 cm box that starts the delay, so some
    noisy demonstrations leave home from millimetres off the start pose, where a learned policy stands (with FINE_TOL
    for the return every departure began within 3.8 mm of it)."""
    assert FINE_TOL < HOME_TOL < core.HOME_TOL  # the world's home box (per axis) starts the delay
    off = _departure_offsets("put_back_block", range(60))
    assert len(off) == 60 and max(off) <= HOME_TOL + 1e-6
    assert sum(o > FINE_TOL for o in off) >= 3, sorted(off)[-8:]
