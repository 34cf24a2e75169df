"""Scripted experts of the memory suite: read the simulator state, act through the Policy protocol.

Every motion primitive is a speed-limited feedback controller: from offset ``d`` to its target it moves
``d / ceil(|d| / SPEED)`` (equal steps of at most 5 cm that land exactly), and ends once within a tolerance
(``COARSE_TOL`` for a waypoint such as the hover point above a block, ``GRIP_TOL`` for the descent to a grasp,
``RELEASE_TOL`` for the descent to a release, ``HOME_TOL`` for the return home, ``FINE_TOL`` where precision matters
more: a press).
So the action depends only on where the gripper is relative to its target, never on how long the primitive has
run, and the expert recovers from wherever a disturbance leaves it (``himem collect --noise`` relies on this, see
``himem.envs.record.record_episode``).
Two episodes that differ only in the cue act identically up to the first action that uses the cue. The
expert holds still (zero motion, unchanged grip) whenever the status lamp is red, and reads the cue from
the simulator only at the step that needs it.

Phases: ``PHASE_NAMES`` is one vocabulary for all tasks; ``expert.phases[t]`` is the phase of the
action at step t and ``expert.segments[t]`` a counter that increases at every new primitive (two
consecutive presses are two segments of the same phase). ``himem collect`` stores both in
``Episode.metadata`` ("phase", "phase_names", "segment").
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from himem.envs.memsuite import scene as S
from himem.envs.memsuite.core import quantize

PHASE_NAMES = ["observe", "wait", "reach", "grasp", "lift", "carry", "release", "retreat", "home", "press", "distract"]
HOVER = 0.12
TRANSIT, VERT = 20, 8  # step caps of a transit / a vertical move (undisturbed, reached after ceil(distance / SPEED))
SPEED = 0.05  # m per step of a move primitive
FINE_TOL = 0.005  # a move that must end precisely (a press): done within 5 mm
COARSE_TOL = 0.015  # a move to a waypoint (hover above a target, lift, retreat): done within 1.5 cm
GRIP_TOL = 0.01  # the descent before a grasp: done within 1 cm (the world grasps within 2.2 cm). At 5 mm (then
#                  also the release's tolerance) a learned policy that hovered 5-10 mm off never saw the gripper
#                  switch there and kept it closed until the time ran out (put_back_block, 32 px frames)
RELEASE_TOL = 0.015  # the descent before a release: done within 1.5 cm (a block counts on a spot within 2 cm). At 1 cm
#                  the noisy demonstrations released at most 0.71 cm off their target (90% within 0.30 cm), and a
#                  learned policy that came down 1.1 cm off the mat never saw a release there: it held the block
#                  until the time ran out (put_back_block)
HOME_TOL = 0.015  # the return home: done within 1.5 cm, inside the world's "back at the start pose" box (2 cm per
#                  axis), so the delay still begins there, and noisy demonstrations leave home after it from up to 1.5 cm
#                  off the start pose, where a learned policy stands (one that only saw departures from the exact pose
#                  stays there until the time runs out)


class ScriptedExpert:
    """Policy protocol: ``reset(seed)``, ``select_action(obs) -> (A,)``; reads ``env.world``."""

    def __init__(self, env):
        self.env = env.unwrapped if hasattr(env, "unwrapped") else env
        self.plan: Callable[[ScriptedExpert], Iterator[np.ndarray]] = PLANS[self.env.task.name]
        self.reset()

    # ---- Policy protocol -----------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        self._gen: Iterator[np.ndarray] | None = None
        self._phase, self._segment = -1, -1
        self.phases: list[int] = []
        self.segments: list[int] = []

    def select_action(self, obs: dict[str, Any] | None = None) -> np.ndarray:
        if self._gen is None:
            self._gen = self.plan(self)
        try:
            a = next(self._gen)
        except StopIteration:
            a = self.still()
        self.phases.append(self._phase)
        self.segments.append(self._segment)
        self.env.phase = self._phase
        return np.asarray(a, np.float32)

    # ---- primitives ----------------------------------------------------------------------------
    @property
    def w(self):
        return self.env.world

    def phase(self, name: str) -> None:
        self._phase = PHASE_NAMES.index(name)
        self._segment += 1

    def still(self) -> np.ndarray:
        return np.concatenate([np.r_[0.0, 0.0, 0.0, 1.0 if a.close else -1.0] for a in self.w.arms])

    def _act(self, arm: int, delta, close: bool | None) -> np.ndarray:
        a = self.still().reshape(-1, 4)
        a[arm, :3] = delta
        if close is not None:
            a[arm, 3] = 1.0 if close else -1.0
        return a.reshape(-1)

    def move(self, arm: int, target, n: int, close: bool | None = None, tol: float = FINE_TOL):
        """Go to ``target`` at up to ``SPEED`` m a step (the last step covers the rest): the action depends only on
        the offset target - position, never on the time spent in the primitive. Done once within ``tol`` (m); ``n``
        caps the steps. Undisturbed, every move ends exactly on its target (the last step covers the rest)."""
        target = quantize(target)
        steps = 0
        while steps < n:
            off = target - self.w.arms[arm].pos
            dist = float(np.linalg.norm(off))
            if dist <= tol:
                return
            if self.w.hold_left > 0:  # a delay began on the way (the world's home box): the arms are frozen while
                yield self.still()  # the lamp is red, so hold still and finish the move after it (not a step of n)
                continue
            steps += 1
            # equal steps of at most SPEED that land exactly: no intermediate point comes closer than SPEED / 2
            yield self._act(arm, off / np.ceil(dist / SPEED - 1e-6), close)

    def grip(self, arm: int, close: bool, n: int):
        for _ in range(n):
            yield self._act(arm, (0.0, 0.0, 0.0), close)

    def wait(self):
        """Hold still while the lamp is red; press the side button while it is blue (distractor delay)."""
        while self.w.hold_left > 0 or self.w.distract:
            if self.w.hold_left > 0:
                self.phase("wait")
                while self.w.hold_left > 0:
                    yield self.still()
            else:
                self.phase("distract")
                yield from self.press(0, self.pos("side"), phases=False)
                yield from self.move(0, self.w.homes[0], TRANSIT, close=False, tol=HOME_TOL)  # and back to the start pose

    def observe(self):
        self.phase("observe")
        while self.w.t < self.env.obs_steps:
            yield self.still()
        yield from self.wait()

    def pick(self, arm: int, pos, grasp_z: float | None = None):
        x, y, z = pos
        z = z if grasp_z is None else grasp_z
        self.phase("reach")
        yield from self.move(arm, (x, y, HOVER), TRANSIT, close=False, tol=COARSE_TOL)
        yield from self.move(arm, (x, y, z), VERT, close=False, tol=GRIP_TOL)
        self.phase("grasp")
        yield from self.grip(arm, True, 2)
        self.phase("lift")
        yield from self.move(arm, (x, y, HOVER), VERT, close=True, tol=COARSE_TOL)

    def place(self, arm: int, xy, z: float):
        self.phase("carry")
        yield from self.move(arm, (xy[0], xy[1], HOVER), TRANSIT, close=True, tol=COARSE_TOL)
        yield from self.move(arm, (xy[0], xy[1], z), VERT, close=True, tol=RELEASE_TOL)
        self.phase("release")
        yield from self.grip(arm, False, 2)
        yield from self.wait()  # e.g. feedback after a trial, then the delay (a home request is not waited for here)
        self.phase("retreat")
        yield from self.move(arm, (xy[0], xy[1], HOVER), VERT, close=False, tol=COARSE_TOL)

    def home(self, arm: int):
        self.phase("home")
        yield from self.move(arm, self.w.homes[arm], TRANSIT, close=False, tol=HOME_TOL)
        yield from self.wait()

    def press(self, arm: int, pos, times: int = 1, reach: bool = True, phases: bool = True):
        x, y, _ = pos
        if reach:
            if phases:
                self.phase("reach")
            yield from self.move(arm, (x, y, 0.1), TRANSIT, close=False, tol=COARSE_TOL)
        for _ in range(times):
            if phases:
                self.phase("press")
            yield from self.move(arm, (x, y, 0.015), VERT, close=False)
            yield from self.move(arm, (x, y, 0.1), VERT, close=False, tol=COARSE_TOL)

    def pos(self, name: str) -> np.ndarray:
        return self.w.objs[name].pos.copy()


BLOCK_Z = S.BLOCK_HALF + 0.004  # release height of a block on the table
CUP_Z = S.CUP_HALF_H + 0.004


# ---------------------------------------------------------------------------------------------- plans
def _observe_and_pick_up(x: ScriptedExpert):
    yield from x.observe()
    target = f"cand{x.w.s.target}"  # the cue, read when it is needed
    yield from x.pick(0, x.pos(target))
    x.phase("lift")
    yield from x.move(0, (*x.w.arms[0].pos[:2], 0.18), VERT, close=True)


def _put_back_block(x: ScriptedExpert):
    yield from x.observe()
    yield from x.pick(0, x.pos("block"))
    yield from x.place(0, x.pos("mat"), BLOCK_Z)
    yield from x.home(0)
    yield from x.press(0, x.pos("button"))
    yield from x.pick(0, x.pos("block"))
    yield from x.place(0, x.pos(f"spot{x.w.s.orig}"), BLOCK_Z)  # the cue, read when it is needed


def _swap(x: ScriptedExpert, bimanual: bool):
    yield from x.observe()
    for k, (name, dst) in enumerate(x.w.s.plan):  # the first move reads the (visible) start state; the rest is memory
        arm = (0 if name == "A" else 1) if bimanual else 0
        yield from x.pick(arm, x.pos(name))
        yield from x.place(arm, x.pos(f"spot{dst}"), BLOCK_Z)
        if k == 0:
            yield from x.home(arm)


def _rearrange_blocks(x: ScriptedExpert):
    yield from x.observe()
    for i in range(3):
        b = f"block{x.w.s.perm[i]}"
        yield from x.pick(0, x.pos(b))
        yield from x.place(0, x.pos(f"slot{i}"), BLOCK_Z)


def _press_button(x: ScriptedExpert):
    yield from x.observe()
    yield from x.press(0, x.pos("button"), times=1)
    for _ in range(x.w.s.n - 1):  # the cue, read when it is needed (after the first press)
        yield from x.press(0, x.pos("button"), times=1, reach=False)
    yield from x.press(0, x.pos("done"))


def _cover_blocks(x: ScriptedExpert):
    yield from x.observe()
    s = x.w.s
    for i in range(3):
        yield from x.pick(0, x.pos(f"cup{i}"))
        yield from x.place(0, x.pos(f"block{i}"), CUP_Z)
    yield from x.home(0)
    for color in s.stated:
        j = s.color_at.index(color)  # the cue, read when it is needed
        yield from x.pick(0, x.pos(f"cup{j}"))
        yield from x.place(0, s.cup_home[j], CUP_Z)


def _blocks_ranking_try(x: ScriptedExpert):
    yield from x.observe()
    s = x.w.s
    for c in range(3):
        for b in range(3):
            if b in s.filled or b in s.tried[c]:
                continue
            name = f"block{b}"
            yield from x.pick(0, x.pos(name))
            yield from x.place(0, x.pos(f"slot{c}"), BLOCK_Z)  # holds through the feedback
            if x.w.success or s.filled[c] == b:
                break
            yield from x.pick(0, x.pos(name))  # wrong: take it back to where it started
            yield from x.place(0, s.home[name], BLOCK_Z)


def _battery_try(x: ScriptedExpert):
    yield from x.observe()
    s = x.w.s
    for h in range(3):
        if h in s.tried:
            continue
        yield from x.pick(0, x.pos("battery"))
        yield from x.place(0, x.pos(f"holder{h}"), BLOCK_Z)  # holds through the feedback and the delay
        if s.found:  # what the feedback said, read when it is needed
            yield from x.press(0, x.pos("done"))
            return


def _pick_place(x: ScriptedExpert):
    yield from x.observe()
    yield from x.pick(0, x.pos(f"block{x.w.s.target}"))
    yield from x.place(0, x.pos("bin"), BLOCK_Z + 0.02)


def _press_single_button(x: ScriptedExpert):
    yield from x.observe()
    yield from x.press(0, x.pos(f"button{x.w.s.target}"))


PLANS: dict[str, Callable[[ScriptedExpert], Iterator[np.ndarray]]] = {
    "observe_and_pick_up": _observe_and_pick_up,
    "put_back_block": _put_back_block,
    "swap_blocks": lambda x: _swap(x, False),
    "swap_blocks_bimanual": lambda x: _swap(x, True),
    "rearrange_blocks": _rearrange_blocks,
    "press_button": _press_button,
    "cover_blocks": _cover_blocks,
    "blocks_ranking_try": _blocks_ranking_try,
    "battery_try": _battery_try,
    "pick_place": _pick_place,
    "press_single_button": _press_single_button,
}


def make_expert(env) -> ScriptedExpert:
    """The scripted expert of ``env``'s task (it reads ``env.unwrapped.world``)."""
    return ScriptedExpert(env)
