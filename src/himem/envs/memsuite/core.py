"""The kinematic world and the gymnasium environment of the memory suite.

Mechanics (documented in docs/suite.md):
- Each arm is a mocap-driven parallel gripper. Action per arm: ``[dx, dy, dz, grip]``; the position
  delta is clipped to ``max_step`` per axis and the workspace box, and the new position is rounded to
  0.1 mm (so two runs that reach the same target by different paths hold byte-identical states).
  ``grip > 0`` closes, ``grip <= 0`` opens; the opening moves by 0.5 a step (closed after 2 steps).
- Grasping is a weld: when the gripper finishes closing with a block or cup centred between the
  fingers (2.2 cm in x/y, 3 cm in z), the object snaps to the grasp point and follows the gripper.
  When the gripper starts opening, the object drops straight down onto what is below it (the table, a
  block it is stacked on; a cup always lands on the table, covering whatever it is put over).
- Buttons are pressed by pushing the fingertips below the cap top (edge-triggered; lift 5 cm to re-arm).
- The status lamp is red during a hold (the observation phase and the delay): the arms stay frozen,
  and a motion command above ``hold_tolerance`` (1 cm a step) or a grip change fails the episode. It is yellow while the task waits
  for the robot to return to its start pose (the delay begins once it is back), blue during a
  distractor delay (``delay_mode="distractor"``: press the grey side button), green otherwise.
- Nothing collides; objects move only when held or dropped. Physics realism is traded for a clean,
  deterministic and fast benchmark (a step is a MuJoCo forward pass of mocap bodies plus rendering).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")  # llvmpipe in the calling thread (see himem.envs)

from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import gymnasium as gym
import numpy as np

from himem.envs import import_mujoco
from himem.envs import perturb as PT
from himem.envs.memsuite import scene as S
from himem.envs.memsuite.tasks import get_task
from himem.errors import ConfigError

mujoco = import_mujoco()  # one-line error when the GL stack for offscreen rendering is missing

QUANTUM = 1e-4  # positions live on a 0.1 mm grid
WORKSPACE_LO = np.array([-0.34, -0.26, 0.005])
WORKSPACE_HI = np.array([0.34, 0.3, 0.32])
GRASP_XY, GRASP_Z = 0.022, 0.03
PRESS_Z, REARM_Z = 0.028, 0.05  # fingertip height that presses a button / re-arms it
HOME_TOL = 0.02  # per axis: "back at the start pose" (the delay after a return home begins inside this box); wide
#                enough for where a learned policy at 32 px comes home (1-1.7 cm off on an axis is common)
GRASPABLE = ("block", "cup")
_CHARSET = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789 ,.;:'-!?()"


def quantize(x: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(x, float) / QUANTUM) * QUANTUM


@dataclass
class Arm:
    pos: np.ndarray  # (3,) grasp point (between the fingertips)
    opening: float = 1.0  # 1 open, 0 closed
    close: bool = False  # current grip command
    holding: str | None = None  # name of the welded object


@dataclass
class Obj:
    name: str
    kind: str
    pos: np.ndarray = field(default_factory=lambda: S.HIDDEN.copy())
    hidden: bool = True
    down: bool = False  # buttons: currently pressed (edge detection)

    @property
    def half_z(self) -> float:
        return {"block": S.BLOCK_HALF, "cup": S.CUP_HALF_H}.get(self.kind, 0.0)


class World:
    """Kinematic state of one episode: arms, objects, lamps, hold timer, success/failure."""

    def __init__(self, specs: list[S.ObjSpec], arms: int, homes: list[np.ndarray], delay: int = 0, delay_mode: str = "wait"):
        self.delay, self.delay_mode = int(delay), delay_mode  # what fills the delay: a hold, or the distractor press
        self.specs = {o.name: o for o in specs}
        self.homes = [quantize(h) for h in homes]
        self.arms = [Arm(pos=h.copy()) for h in self.homes]
        self.objs = {o.name: Obj(o.name, o.kind) for o in specs}
        self.rgba: dict[str, tuple] = {o.name: o.rgba for o in specs}
        self.t = 0  # steps taken so far (= index of the current observation)
        self.hold_left = 0  # remaining steps of the current hold (lamp red)
        self.hold_after_home = False  # waiting for the arms to return to their start poses, then the delay
        self.delay_after_hold = False  # when the current hold ends, the delay begins
        self.distract = False  # distractor delay: waiting for the side button to be pressed (lamp blue)
        self.events: list[str] = []  # what happened in the last step: "grasp:<obj>", "release:<obj>", "press:<button>"
        self.cue_hidden_step = -1  # observation index from which the cue is no longer visible
        self.feedback: str | None = None  # "correct" | "wrong" shown on the feedback lamp
        self.feedback_left = 0
        self.success = False
        self.failure = False
        self.failure_reason = ""
        self.s = SimpleNamespace()  # task-specific episode state
        self.shift = np.zeros(3)  # robustness: displacement of every task object placed while set (env.reset sets it)
        self.fixed = ("lamp", "feedback", "side")  # never displaced: the status lamps and the distractor-delay button

    # ---- helpers used by tasks and experts -----------------------------------------------------
    def place(self, name: str, pos) -> None:
        o = self.objs[name]
        pos = np.asarray(pos, float) + (0.0 if name in self.fixed else self.shift)
        o.pos, o.hidden = quantize(pos), False

    def hide(self, name: str) -> None:
        o = self.objs[name]
        o.pos, o.hidden = S.HIDDEN.copy(), True

    def start_hold(self, steps: int, hides_cue: bool = False) -> None:
        self.hold_left = int(steps)
        if hides_cue and self.cue_hidden_step < 0:
            self.cue_hidden_step = self.t

    def begin_delay(self) -> None:
        """The cue is hidden from now on; fill the delay with a hold (lamp red) or the distractor (lamp blue)."""
        if self.cue_hidden_step < 0:
            self.cue_hidden_step = self.t
        if self.delay_mode == "distractor":
            self.distract = True
        else:
            self.start_hold(self.delay)

    def hold_when_home(self) -> None:
        """Once the arms are back at their start poses (lamp yellow until then), the delay begins."""
        self.hold_after_home = True

    def hold_then_delay(self, steps: int) -> None:
        """Hold ``steps`` steps (e.g. while feedback shows), then the delay begins."""
        self.start_hold(steps)
        self.delay_after_hold = True

    def fail(self, reason: str) -> None:
        if not (self.success or self.failure):
            self.failure, self.failure_reason = True, reason

    def succeed(self) -> None:
        if not (self.success or self.failure):
            self.success = True

    def show_feedback(self, kind: str, steps: int) -> None:
        self.feedback, self.feedback_left = kind, int(steps)

    def on_spot(self, name: str, spot: str, tol: float = 0.02) -> bool:
        a, b = self.objs[name], self.objs[spot]
        return not a.hidden and not b.hidden and float(np.linalg.norm(a.pos[:2] - b.pos[:2])) < tol

    def held_by(self, name: str) -> int | None:
        for i, a in enumerate(self.arms):
            if a.holding == name:
                return i
        return None

    @property
    def waiting(self) -> bool:
        """True while the robot must not act on the task (hold, waiting for home, distractor)."""
        return self.hold_left > 0 or self.hold_after_home or self.distract

    @property
    def lamp(self) -> str:
        if self.hold_left > 0:
            return "hold"
        if self.distract:
            return "distract"
        return "home" if self.hold_after_home else "go"

    # ---- mechanics -----------------------------------------------------------------------------
    def _grasp(self, i: int) -> str | None:
        ee = self.arms[i].pos
        best, best_z = None, -1.0
        held = {a.holding for a in self.arms}
        for o in self.objs.values():
            if o.kind not in GRASPABLE or o.hidden or o.name in held:
                continue
            if np.linalg.norm(o.pos[:2] - ee[:2]) < GRASP_XY and abs(o.pos[2] - ee[2]) < GRASP_Z and o.pos[2] > best_z:
                best, best_z = o.name, o.pos[2]
        return best

    def _drop(self, name: str) -> None:
        o = self.objs[name]
        support = 0.0
        if o.kind == "block":  # stack on blocks/cups below; a cup always lands on the table
            for p in self.objs.values():
                if p is o or p.hidden or p.kind not in GRASPABLE or self.held_by(p.name) is not None:
                    continue
                if np.all(np.abs(p.pos[:2] - o.pos[:2]) < 0.03):
                    support = max(support, p.pos[2] + p.half_z)
        o.pos = quantize([o.pos[0], o.pos[1], support + o.half_z])


class MemSuiteEnv(gym.Env):
    """One task of the suite as a gymnasium environment (see ``himem.envs.make_env``)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}  # noqa: RUF012 (gymnasium convention)

    def __init__(
        self,
        task: str,
        image_size: int = 64,
        cameras: list[str] | None = None,
        delay: int | None = None,
        obs_steps: int = 5,
        render: bool = True,
        instruction_split: str = "train",
        max_steps: int | None = None,
        max_step: float = 0.1,
        perturb: dict | None = None,
        delay_mode: str = "wait",
        hold_tolerance: float = 0.01,
    ):
        self.task = get_task(task)
        if not (16 <= int(image_size) <= 256):
            raise ConfigError(f"env.image_size: expected 16..256 px, got {image_size}")
        if instruction_split not in ("train", "heldout", "all"):
            raise ConfigError(f"env.instruction_split: expected 'train', 'heldout' or 'all', got {instruction_split!r}")
        if delay_mode not in ("wait", "distractor"):
            raise ConfigError(f"env.delay_mode: expected 'wait' (hold still) or 'distractor' (press the side button), got {delay_mode!r}")
        if delay_mode == "distractor" and self.task.memory == "markov":
            raise ConfigError(f"env.delay_mode: task {task!r} has no cue to delay; use delay_mode='wait'")
        self.delay_mode = delay_mode
        self.hold_tolerance = float(hold_tolerance)  # |dx|,|dy|,|dz| up to this (m) count as "still" during a hold
        self.delay = self.task.default_delay if delay is None else int(delay)
        if self.delay < 0 or obs_steps < 1:
            raise ConfigError(f"env.delay must be >= 0 and obs_steps >= 1, got delay={self.delay}, obs_steps={obs_steps}")
        self.image_size, self.obs_steps, self.do_render = int(image_size), int(obs_steps), bool(render)
        self.instruction_split, self.max_step = instruction_split, float(max_step)
        self.max_steps = int(max_steps or self.task.max_steps(self.delay, delay_mode))
        self.perturb = PT.check(perturb or {})
        if "instruction_split" in self.perturb:  # the language perturbation: held-out paraphrases
            self.instruction_split = self.perturb["instruction_split"]
        self.arms = self.task.arms
        all_cams = ["front", "wrist"] if self.arms == 1 else ["front", "wrist_left", "wrist_right"]
        self.cameras = list(all_cams if cameras is None else cameras)
        for c in self.cameras:
            if c not in all_cams:
                raise ConfigError(f"env.cameras: unknown camera {c!r} for task {task!r}; available: {all_cams}")
        self.specs = self.task.objects() + [
            S.ObjSpec(f"distractor{i}", "distractor", PT.DISTRACTOR_COLORS[i]) for i in range(int(self.perturb.get("distractors", 0)))
        ]
        self.noise_cameras = set(self.perturb.get("noise_cameras", ["front"])) if PT.has_image_corruption(self.perturb) else set()
        self.model = mujoco.MjModel.from_xml_string(S.build_xml(self.specs, self.arms, self.perturb))
        self.model.vis.quality.shadowsize = 0
        self.model.vis.quality.offsamples = 0
        self.data = mujoco.MjData(self.model)
        self._renderer = None
        self._mocap: dict[str, int] = {}
        for b in range(self.model.nbody):
            mid = self.model.body_mocapid[b]
            if mid >= 0:
                self._mocap[mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_BODY, b)] = int(mid)
        self._geom = {o.name: mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, o.name) for o in self.specs}
        self._cap_geom = {
            o.name: mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, o.name + "_cap") for o in self.specs if o.kind == "button"
        }
        P, H = 5 * self.arms, self.image_size
        self.action_dim, self.proprio_dim = 4 * self.arms, P
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self.action_dim,), np.float32)  # dx,dy,dz in metres (clipped), grip
        self.action_space.low[:] = np.tile([-self.max_step] * 3 + [-1.0], self.arms)
        self.action_space.high[:] = np.tile([self.max_step] * 3 + [1.0], self.arms)
        self.observation_space = gym.spaces.Dict(
            {
                "images": gym.spaces.Dict({c: gym.spaces.Box(0, 255, (H, H, 3), np.uint8) for c in self.cameras}),
                "proprio": gym.spaces.Box(-np.inf, np.inf, (P,), np.float32),
                "instruction": gym.spaces.Text(max_length=256, charset=_CHARSET),
            }
        )
        self.world: World | None = None
        self.phase = -1  # set by a scripted expert driving this env (reported in info)
        self.seed_value: int | None = None
        self.cue: int | None = None
        self.instruction = ""

    # ---- gymnasium API ----------------------------------------------------------------------------
    def config(self) -> dict[str, Any]:
        """The settings that define this environment (stored with collected data and eval results)."""
        return {
            "task": self.task.name, "image_size": self.image_size, "cameras": self.cameras, "delay": self.delay,
            "delay_mode": self.delay_mode, "hold_tolerance": self.hold_tolerance,
            "obs_steps": self.obs_steps, "instruction_split": self.instruction_split, "max_steps": self.max_steps,
            "max_step": self.max_step, "perturb": self.perturb, "render": self.do_render,
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(0, 2**31 - 1))
        options = dict(options or {})
        self.seed_value = int(seed)
        layout_rng = np.random.default_rng([self.seed_value, 0])  # positions, colours, stated orders
        cue_rng = np.random.default_rng([self.seed_value, 1])  # the cue only
        text_rng = np.random.default_rng([self.seed_value, 2])  # which paraphrase
        self._noise_rng = np.random.default_rng([self.seed_value, 3])  # proprio noise (perturbations)
        pert_rng = np.random.default_rng([self.seed_value, 4])  # start pose, layout shift, distractors (perturbations)
        self._image_rng = np.random.default_rng([self.seed_value, 5])  # image noise (perturbations)
        self._blur_angle = float(self._image_rng.uniform(-45.0, 45.0))
        lang_rng = np.random.default_rng([self.seed_value, 6])  # instruction noise (perturbations)
        cue = options.get("cue")
        self.cue = int(cue_rng.integers(self.task.n_cues)) if cue is None else int(cue)
        if not 0 <= self.cue < self.task.n_cues:
            raise ConfigError(f"reset options 'cue': expected 0..{self.task.n_cues - 1} for {self.task.name}, got {cue}")
        homes = [np.array(h, float) for h in self.task.homes()]
        off = np.asarray(self.perturb.get("init_offset", (0.0, 0.0, 0.0)), float)
        jit = float(self.perturb.get("init_jitter", 0.0))
        offs = [off + pert_rng.uniform(-jit, jit, 3) if jit > 0 else off for _ in homes]  # one draw per arm
        self.world = w = World(self.specs, self.arms, [h + o for h, o in zip(homes, offs)], self.delay, self.delay_mode)
        w.start_hold(self.obs_steps)  # the observation phase: the robot must hold still
        r, ang = float(self.perturb.get("layout_shift", 0.0)), float(pert_rng.uniform(0.0, 2 * np.pi))
        w.shift = np.array([r * np.cos(ang), r * np.sin(ang), 0.0])  # displaced targets: the whole layout moves
        fields = self.task.setup(w, layout_rng, self.cue, self)
        w.shift = np.zeros(3)
        n_dis = int(self.perturb.get("distractors", 0))
        if n_dis:  # clutter at free places on the table, in seeded colours
            slots = pert_rng.choice(len(PT.DISTRACTOR_SLOTS), n_dis, replace=False)
            cols = pert_rng.permutation(len(PT.DISTRACTOR_COLORS))
            for i in range(n_dis):
                xy = PT.DISTRACTOR_SLOTS[slots[i]] + pert_rng.uniform(-0.01, 0.01, 2)
                w.place(f"distractor{i}", (xy[0], xy[1], 0.0))
                w.rgba[f"distractor{i}"] = PT.DISTRACTOR_COLORS[cols[i]]
        self.instruction = self.task.instruction(fields, text_rng, self.instruction_split)
        self.instruction = PT.noisy_instruction(self.instruction, int(self.perturb.get("instruction_noise", 0)), lang_rng)
        self.phase = -1
        self._sync()
        return self._obs(), self._info()

    def step(self, action):
        w = self.world
        if w is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, float).reshape(self.arms, 4)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action has NaN/inf: {action}")
        w.events = []
        if w.hold_left > 0:  # hold: the arms stay frozen; a real motion command or a grip change fails
            moved = any(np.max(np.abs(row[:3])) > self.hold_tolerance or bool(row[3] > 0) != arm.close for arm, row in zip(w.arms, a))
            if moved:
                w.fail("moved while the lamp was red (observation phase / delay)")
            w.hold_left -= 1
        else:
            for arm, row in zip(w.arms, a):
                arm.pos = quantize(np.clip(arm.pos + np.clip(row[:3], -self.max_step, self.max_step), WORKSPACE_LO, WORKSPACE_HI))
                arm.close = bool(row[3] > 0)
        if w.feedback_left > 0:
            w.feedback_left -= 1
        for i, arm in enumerate(w.arms):  # gripper
            if arm.close:
                arm.opening = max(0.0, arm.opening - 0.5)
                if arm.opening == 0.0 and arm.holding is None:
                    name = w._grasp(i)
                    if name is not None:
                        arm.holding = name
                        w.objs[name].pos = arm.pos.copy()
                        w.events.append(f"grasp:{name}")
                        self.task.on_grasp(w, i, name)
            else:
                if arm.holding is not None:
                    name, arm.holding = arm.holding, None
                    w._drop(name)
                    w.events.append(f"release:{name}")
                    self.task.on_release(w, i, name)
                arm.opening = min(1.0, arm.opening + 0.5)
            if arm.holding is not None:
                w.objs[arm.holding].pos = arm.pos.copy()
        for o in w.objs.values():  # buttons
            if o.kind != "button" or o.hidden:
                continue
            near = [np.linalg.norm(arm.pos[:2] - o.pos[:2]) < S.BUTTON_HALF and arm.pos[2] < PRESS_Z for arm in w.arms]
            if any(near) and not o.down:
                o.down = True
                w.events.append(f"press:{o.name}")
                if o.name != "side":
                    self.task.on_press(w, o.name)
                elif w.distract:
                    w.distract = False
                else:
                    w.fail("pressed the side button while the lamp was not blue")
            elif o.down and all(np.linalg.norm(arm.pos[:2] - o.pos[:2]) >= S.BUTTON_HALF or arm.pos[2] > REARM_Z for arm in w.arms):
                o.down = False
        w.t += 1
        if self.task.cue_at_start and w.t == self.obs_steps:  # end of the observation phase
            self.task.hide_cue(w)
            w.begin_delay()
        if w.delay_after_hold and w.hold_left == 0:
            w.delay_after_hold = False
            w.begin_delay()
        home = all(np.max(np.abs(arm.pos - h)) < HOME_TOL and arm.holding is None for arm, h in zip(w.arms, w.homes))
        if w.hold_after_home and home:
            w.hold_after_home = False
            w.begin_delay()
        self.task.on_step(w, self)
        self._sync()
        terminated = w.success or w.failure
        truncated = (not terminated) and w.t >= self.max_steps
        return self._obs(), float(w.success), terminated, truncated, self._info()

    def render(self):
        """The clean front camera frame (without sensor-noise perturbations, and drawing no noise)."""
        return self._render_cam("front", corrupt=False)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ---- internals --------------------------------------------------------------------------------
    def _info(self) -> dict[str, Any]:
        w = self.world
        return {
            "success": w.success, "is_success": w.success, "failure": w.failure, "failure_reason": w.failure_reason,
            "phase": self.phase, "step": w.t, "hold": w.hold_left > 0, "lamp": w.lamp, "distract": w.distract,
            "cue_hidden": 0 <= w.cue_hidden_step <= w.t, "cue_hidden_step": w.cue_hidden_step,
            "cue": self.cue, "seed": self.seed_value, "events": list(w.events),
        }

    def _sync(self) -> None:
        w, m, d = self.world, self.model, self.data
        for i, arm in enumerate(w.arms):
            d.mocap_pos[self._mocap[f"ee{i}"]] = arm.pos
            dx = 0.024 + 0.024 * arm.opening
            d.mocap_pos[self._mocap[f"ee{i}_f0"]] = arm.pos + (-dx, 0, 0)
            d.mocap_pos[self._mocap[f"ee{i}_f1"]] = arm.pos + (dx, 0, 0)
        for name, o in w.objs.items():
            d.mocap_pos[self._mocap[name]] = o.pos
            m.geom_rgba[self._geom[name]] = w.rgba[name]
            if o.kind == "button":  # the cap carries the colour, the base is dark grey
                m.geom_rgba[self._cap_geom[name]] = w.rgba[name]
                m.geom_rgba[self._geom[name]] = (0.3, 0.3, 0.32, 1)
                press = 0.018 if o.down else 0.028
                d.mocap_pos[self._mocap[name + "_cap"]] = S.HIDDEN if o.hidden else o.pos + (0, 0, press)
            elif o.kind == "lamp":
                if name == "lamp":
                    m.geom_rgba[self._geom[name]] = S.LAMP[w.lamp]
                elif name == "feedback":
                    m.geom_rgba[self._geom[name]] = S.FEEDBACK[w.feedback] if w.feedback_left > 0 and w.feedback else S.LAMP_OFF
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)

    def _render_cam(self, cam: str, corrupt: bool = True) -> np.ndarray:
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.image_size, self.image_size)
        self._renderer.update_scene(self.data, camera=cam)
        img = self._renderer.render()
        if corrupt and cam in self.noise_cameras:  # sensor noise: blurs and pixel noise (stream [seed, 5])
            img = PT.corrupt(img, self.perturb, self._image_rng, self._blur_angle)
        return img

    def proprio(self) -> np.ndarray:
        w = self.world
        p = np.concatenate([np.r_[a.pos, a.opening, float(a.holding is not None)] for a in w.arms]).astype(np.float32)
        sd = float(self.perturb.get("proprio_noise", 0.0))
        if sd > 0:
            p = p + self._noise_rng.normal(0.0, sd, p.shape).astype(np.float32)
        return p

    def _obs(self) -> dict[str, Any]:
        H = self.image_size
        images = {c: (self._render_cam(c) if self.do_render else np.zeros((H, H, 3), np.uint8)) for c in self.cameras}
        return {"images": images, "proprio": self.proprio(), "instruction": self.instruction}
