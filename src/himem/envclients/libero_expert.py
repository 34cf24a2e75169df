"""A scripted expert for LIBERO from privileged simulator state (numpy only; no LIBERO import).

It solves the tasks whose goal predicates it has a skill for, in the order of the BDDL goal (LIBERO flattens
``(And ...)`` into a list; ``parse_goal``), one goal after the other (LIBERO-10's two-step tasks): ``(In obj region)``
and ``(On obj target)`` by pick and place, the target an object (LIBERO-Spatial's ``(On akita_black_bowl_1
plate_1)``), a region site of an object or fixture (LIBERO-Object's ``basket_1_contain_region``, LIBERO-Goal's
``flat_stove_1_cook_region``, ``wooden_cabinet_1_top_side``, ``wine_rack_1_top_region``) or a table region
(LIBERO-10's ``living_room_table_plate_right_region``); several objects onto one region site each go to their own
slot (LIBERO-10's two moka pots on the stove); ``(Open drawer-region)`` by pinching the drawer's handle and pulling
along its slide (an ``In`` whose region is a drawer's opens that drawer first); ``(Close drawer-region)`` by pushing
the handle along the slide with the closed fingers, after whatever goes into the drawer; ``(TurnOn fixture)`` by
grasping the knob's grip and turning the wrist about the knob's axis; an ``On`` onto a table region, when the
instruction says push, by pushing the object along the table (LIBERO-Goal's plate; this one does not yet reach the
region, docs/libero.md). Anything else (``TurnOff``, ``Close`` of a hinged door such as LIBERO-10's microwave) is an
``ExpertError`` naming the task and the predicate, raised when the expert is built; so is an object it has no grasp
for. Joint axes, ranges and site positions come from the model each episode; the predicate's own test (LIBERO's
fixture's ``is_open`` / ``is_close`` / ``turn_on``, and its ``default_open_ranges`` / ``default_close_ranges`` /
``default_turnon_ranges``) says when a drawer is open or shut and a knob on. What it reads, every step, from the
simulator (``env.sim.data`` through the client's ``LiberoEnv``): the pose of every collision geom of every LIBERO
object and fixture (their bodies come from the env's ``objects_dict`` / ``fixtures_dict`` and ``obj_body_id``), the
grip site's pose (the frame robosuite's OSC controller moves), the finger joints and the goal's joints. It writes
LIBERO's 7-D OSC_POSE delta action (dx, dy, dz, droll, dpitch, dyaw, gripper), which the env's controller executes.

**How it moves.** Phases, each a closed-loop move of the grip site toward a target (a proportional step, scaled so
that no component passes the action's range: straight moves): ``approach`` (above the grasp point along a route at
the height its way needs, the wrist turning the fingers' closing axis to the grasp's and the fingers opening to the
grasp's width), ``descend``, ``close``, ``slide`` (only when something hangs over the object, as the top drawer's
board does: a short lift and a slide out from under it), ``carry`` (the object, not the hand, over the target at
the height its way needs, then down until it is just above what it lands on), ``release``, ``retreat``, ``hold``.
Targets follow the object as it moves (a nudged object is still grasped where planned, an object held off centre
still lands on target). A grasp that closes on nothing, an object that slips out or is not lifted, or one that
drops on the way sends it back to plan again from where the hand is (``MAX_TRIES`` tries).

**Where it grasps.** An object narrow enough for the fingers (at most ``MAX_GRASP_WIDTH`` across, between the
fingers' reach) is grasped at its centre across a direction where it is narrow (boxes across their short side),
as deep as the hand allows (tall bottles: the top 3 cm) or with the fingertips just above its support (flat boxes).
A wider one with a knob on its top (what lies within ``KNOB_DEPTH`` of its top at most ``KNOB_WIDTH`` across:
LIBERO-10's lidded moka pots, 8 cm across, 68 g) is grasped by the knob, the fingertips just over the rest of it.
A wider one without (LIBERO's bowls, 10.7 cm across) is grasped by its rim: the grasp point on the wall, the fingers
closing across it, one inside the bowl and one outside. Candidates (directions every 10 / 15 degrees, finger
openings ``OPENINGS``) are ranked by: the descent passes through no other geom, the arm is not stretched past
``MAX_REACH``, the most room to spare, the widest opening, the least wrist turn. An object going into a drawer whose
best grasp would, over the region's centre, leave it above the region (the hand over the cabinet's overhang:
LIBERO-10's bottom drawer) is taken by the grasp whose hand comes lowest there instead (the same ranking, that height
second), and released where in the region the hand comes lowest. A grasp far from the shoulder is
made with the fingers tipped up to 30 degrees away from it, which keeps the arm out of its stretched singularity.

**Safe heights.** The hand (21 cm long along the closing axis), the fingers and the carried object are rasterized
into a 5 mm grid in the hand's frame, each cell with its lowest point relative to the grip site; every other
object's and fixture's collision geoms are sampled into points on their bounding boxes (``model.geom_aabb``, in the
geom's own frame). A straight horizontal route needs, at each of its points, the highest obstacle point under an
occupied cell (the footprint grown by 1 cm) plus ``CLEAR``; the hand rises in place while the next 8 cm need more
than it has, and heads for the end at the height the rest of the route needs, so it comes down as soon as the way
allows. The table and the floor are not obstacles: grasp heights keep the fingertips above the object's support.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

# The Panda gripper in its grip site's frame (robosuite's OSC controls this frame; x: the axis the fingers close
# along, z: out of the fingertips, pointing down in every pose the expert uses), from the collision geoms
FINGER_BOTTOM = -0.0095  # the fingertips' lowest point below the grip site
FINGER_THICK = 0.027  # a finger's extent along the closing axis (pad to back)
FINGER_HALF_WIDTH = 0.011  # a finger's half extent across the closing axis
HAND = (0.105, 0.033, 0.031)  # the hand's half length (along the closing axis), half width, lowest point above the site
FINGER_REACH = HAND[2] - 0.003  # how far above the site an object may reach between the fingers (the hand starts there)
CLOSED_EMPTY = 0.003  # the fingers' width below which they hold nothing (0.0015 fully closed; a bowl's wall: 0.0045-0.008)
# The finger opening (pad to pad) for the descent: robosuite's Panda gripper integrates the sign of its action
# (0.25 of its range a step), so k steps of "close" from fully open leave the pads 0.0786 - 0.01 k apart, and an
# action of 0 holds them there. A partly open hand fits where an open one does not (a bowl in a drawer: 5 cm between
# its rim and the drawer's side wall, where an open finger needs 6.6 cm).
OPENINGS = (0.0786, 0.0618, 0.0518, 0.0418, 0.0318)
OPENING_STEPS = (0, 2, 3, 4, 5)
MAX_GRASP_WIDTH = 0.068  # widest an object may be across the closing axis at the fingers (they open to 8 cm)
POS_SCALE, ROT_SCALE = 0.05, 0.5  # OSC_POSE's output_max: an action of 1 moves the setpoint 5 cm / 0.5 rad
KP, KR = 1.4, 1.0  # proportional gains (per POS_SCALE / ROT_SCALE of error)
CLEAR = 0.02  # clearance kept over obstacles on horizontal moves
GRID = 0.005  # rasterization of the hand, fingers and carried object (m)
MARGIN = 2  # cells the footprint is grown by on routes (1 cm)
ROUTE_STEP = 0.01  # spacing of a route's points (m)
SPACING = 0.008  # obstacle points on geom bounding boxes (m)
# the grip site pointing down, the fingers closing along world y (the pose LIBERO's init states start in)
R_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
MAX_REACH = 0.66  # shoulder (link 2) to wrist (link 6) beyond which the fingers are tipped; the arm is straight at 0.72
TILTS = tuple(math.radians(d) for d in (0, 10, 20, 30))
PHASES = ("approach", "descend", "close", "slide", "carry", "release", "retreat", "hold")  # pick and place, in order
# expert.phase of the other goals: a drawer reach, insert, close, pull (a drawer shut: the same, "close" one step, the
# fingers closed throughout); a knob approach, descend, grip, twist (both then release, retreat, hold); a push
# approach, descend, push (lift between lines), retreat, hold
MAX_TRIES = 3
PINCH_TIP = math.radians(20)  # a drawer's handle is pinched with the fingers this far below horizontal
PRE_PULL = 0.07  # the hand lines up this far in front of a drawer's handle before it moves in
PUSH_TIP = math.radians(35)  # a drawer is pushed shut with the fingers this far from vertical, toward the drawer
GRIP_DEPTH = 0.025  # a knob's grip: its points within this of its top
OPEN_SHORT = 0.01  # a drawer opened for an In goal stops this short of its open range (metres)
PUSH_TOL = 0.008  # a push ends with the object's centre this close to the region's
REPUSH = 0.05  # a push is planned again after the object has moved this far
RIM_MIN = 0.006  # a dish's rim stands this far over its floor, or more (LIBERO's plate: 1 cm)
KNOB_DEPTH, KNOB_WIDTH = 0.015, 0.03  # a knob on an object's top: what lies within 1.5 cm of its top, at most 3 cm across


class ExpertError(RuntimeError):
    """A task this expert does not solve (a goal predicate it has no skill for), or a goal it cannot resolve."""


PICK_KINDS = ("in", "on")  # the goals done by pick and place
ARTICULATED = ("open", "close", "turnon")  # the goals done by moving a fixture's joint
SUPPORTED = "(In obj region), (On obj target), (Open drawer-region), (Close drawer-region), (TurnOn knob-fixture)"


@dataclass(frozen=True)
class Goal:
    """One step of the task, from a BDDL goal predicate. ``kind``: "in" (into a region site), "on" (onto an object,
    or onto a region site), "push" (an object slid onto a table region), "open" (a drawer pulled open), "close" (a
    drawer pushed shut), "turnon" (a knob turned)."""

    kind: str
    obj: str  # the object moved ("alphabet_soup_1"), or the fixture worked ("wooden_cabinet_1", "flat_stove_1")
    target: str | None  # the object or fixture it goes into / onto ("basket_1", "plate_1", "flat_stove_1"); None: none
    region: str | None  # the region site ("basket_1_contain_region", "wooden_cabinet_1_middle_region"); None: none
    joints: tuple[str, ...] = ()  # "open" / "close" / "turnon": the joints the predicate reads


def parse_goal(parsed_problem: dict[str, Any], sites: dict[str, Any], task: str,
               joints: dict[str, Any] | None = None) -> list[Goal]:
    """The goals of a parsed LIBERO problem (``env.parsed_problem``; ``sites``: ``object_sites_dict``; ``joints``:
    object / fixture name -> its joint names, for ``TurnOn`` and ``Close``), in the order the expert does them.

    LIBERO flattens ``(And ...)`` into the list ``goal_state``; each predicate becomes one goal, in order:
    ``["in", obj, region]`` (a region site of an object or fixture; one whose site moves on joints, a drawer's,
    is opened first: an "open" goal comes before it), ``["on", obj, target]`` (an object, or a region site: of a
    fixture such as ``flat_stove_1_cook_region``, or of the table, which belongs to no object and is pushed onto
    when the instruction says "push", else placed onto), ``["open", region]`` (a drawer's region site, with the
    joints it moves on), ``["close", region]`` (the same; it goes after every goal that puts something into that
    fixture, since LIBERO-10 lists "close the drawer" before "the bowl in the drawer"), ``["turnon", fixture]``.
    The first object of ``obj_of_interest`` that no goal moves onto or into must be one that a goal moves."""
    goal = [list(map(str, g)) for g in parsed_problem.get("goal_state", [])]
    if not goal:
        raise ExpertError(f"task {task}: no goal predicate; the scripted expert solves {SUPPORTED} goals")
    words = [str(w).lower() for w in parsed_problem.get("language_instruction", [])] or task.lower().split("_")
    push = bool(words) and words[0] == "push"
    joints = joints or {}
    out: list[Goal] = []
    for g in goal:
        name = g[0].lower()
        if name in PICK_KINDS and len(g) == 3:
            obj, where = g[1], g[2]
            if name == "in" or where in sites:
                if where not in sites:
                    raise ExpertError(f"task {task}: goal region {where!r} of ({' '.join(g)}) is not one of the env's "
                                      f"sites ({', '.join(sites)})")
                parent = getattr(sites[where], "parent_name", None)
                if not parent:
                    if name == "on":  # a table region: pushed onto when the instruction says so, else placed onto
                        out.append(Goal("push" if push else "on", obj, None, where))
                        continue
                    raise ExpertError(f"task {task}: goal region {where!r} of ({' '.join(g)}) belongs to no object (a "
                                      "table region?); the expert places into an object's region, as LIBERO-Object's "
                                      "basket_1_contain_region, and onto (On) a table region")
                moves = tuple(getattr(sites[where], "joints", None) or ())
                if name == "in" and moves:  # a drawer's region: the drawer is opened first
                    out.append(Goal("open", str(parent), None, where, moves))
                out.append(Goal(name, obj, str(parent), where))
            else:
                out.append(Goal(name, obj, where, None))
        elif name in ("open", "close") and len(g) == 2 and g[1] in sites:
            site = sites[g[1]]
            moves = tuple(getattr(site, "joints", None) or ())
            if not getattr(site, "parent_name", None) or not moves:
                raise ExpertError(f"task {task}: goal ({name.capitalize()} {g[1]}): the expert {name}s a drawer named "
                                  "by its region site (a site of a fixture that moves on a joint, as "
                                  "wooden_cabinet_1_middle_region)")
            out.append(Goal(name, str(site.parent_name), None, g[1], moves))
        elif name == "close" and len(g) == 2 and joints.get(g[1]):  # a fixture by name (LIBERO-10's microwave_1)
            out.append(Goal("close", g[1], None, None, tuple(joints[g[1]])))
        elif name == "open" and len(g) == 2:
            raise ExpertError(f"task {task}: goal (Open {g[1]}): the expert opens a drawer named by its region "
                              "site (a site of a fixture that moves on a joint, as wooden_cabinet_1_middle_region)")
        elif name == "turnon" and len(g) == 2:
            moves = tuple(joints.get(g[1]) or ())
            if not moves:
                raise ExpertError(f"task {task}: goal (TurnOn {g[1]}): {g[1]!r} has no joint to turn")
            out.append(Goal("turnon", g[1], None, None, moves))
        else:
            why = f": {g[1]!r} has no joint to close" if name == "close" and len(g) == 2 else ""
            raise ExpertError(f"task {task}: goal predicate ({' '.join(g)}) is not one the scripted expert solves{why}; it "
                              f"solves {SUPPORTED} goals (LIBERO-Object, LIBERO-Spatial, LIBERO-Goal, LIBERO-10), not this one")
    for c in [g for g in out if g.kind == "close"]:  # shut after whatever goes into the fixture
        last = max([i for i, g in enumerate(out) if g.kind in PICK_KINDS and g.target == c.obj], default=-1)
        if last > out.index(c):
            out.remove(c)
            out.insert(last, c)
    moved = [g.obj for g in out if g.kind in (*PICK_KINDS, "push")]
    targets = {g.target for g in out} | {g.region for g in out}
    interest = [n for n in parsed_problem.get("obj_of_interest", []) if n not in targets]
    if moved and interest and interest[0] not in moved:
        raise ExpertError(f"task {task}: the goal moves {', '.join(map(repr, moved))} but obj_of_interest starts with "
                          f"{interest[0]!r}; expected an object the goal moves first (after what things go onto), as "
                          "every LIBERO task has it")
    return out


# ---- geometry ------------------------------------------------------------------------------------------------------------
def _box_surface(half: np.ndarray, spacing: float = SPACING) -> np.ndarray:
    """Points on the surface of a box of half extents ``half`` centred at the origin (at most ``spacing`` apart)."""
    axes = [np.linspace(-h, h, max(2, math.ceil(2 * h / spacing) + 1)) for h in half]
    out = []
    for k in range(3):
        i, j = [a for a in range(3) if a != k]
        g = np.stack(np.meshgrid(axes[i], axes[j], indexing="ij"), -1).reshape(-1, 2)
        for s in (-half[k], half[k]):
            p = np.zeros((len(g), 3))
            p[:, i], p[:, j], p[:, k] = g[:, 0], g[:, 1], s
            out.append(p)
    return np.concatenate(out)


def _corners(half: np.ndarray) -> np.ndarray:
    return np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float) * half


def rotvec(R: np.ndarray) -> np.ndarray:
    """The axis-angle vector (axis times angle) of rotation matrix ``R``."""
    c = float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))
    angle = math.acos(c)
    if angle < 1e-8:
        return np.zeros(3)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if math.pi - angle < 1e-4:  # near 180 degrees the antisymmetric part vanishes: take the axis from R + I
        M = (R + np.eye(3)) / 2.0
        axis = M[int(np.argmax(np.diag(M)))]
        return axis / np.linalg.norm(axis) * angle
    return v / (2.0 * math.sin(angle)) * angle


def axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """The rotation matrix of ``angle`` radians about ``axis`` (Rodrigues)."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * K @ K


def rot_z(t: float) -> np.ndarray:
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class Scene:
    """The privileged state the expert reads: collision geoms of every LIBERO object and fixture, by object."""

    def __init__(self, model, data, objects: dict[str, int]):
        """``objects``: LIBERO object / fixture name -> its root body id (``env.obj_body_id``)."""
        self.m, self.d = model, data
        root_of = {b: n for n, b in objects.items()}
        self.geoms: dict[str, list[int]] = {n: [] for n in objects}
        for g in range(model.ngeom):
            if not (model.geom_contype[g] or model.geom_conaffinity[g]):
                continue  # visual only
            b = int(model.geom_bodyid[g])
            while b > 0 and b not in root_of:
                b = int(model.body_parentid[b])
            if b in root_of:
                self.geoms[root_of[b]].append(g)
        self.body = dict(objects)
        aabb = np.asarray(model.geom_aabb).reshape(-1, 6)  # (centre, half size) in the geom's frame
        self._local = {g: aabb[g, :3] + _box_surface(aabb[g, 3:]) for gs in self.geoms.values() for g in gs}
        self._local_corners = {g: aabb[g, :3] + _corners(aabb[g, 3:]) for gs in self.geoms.values() for g in gs}

    def _world(self, g: int, local: np.ndarray) -> np.ndarray:
        return self.d.geom_xpos[g] + local @ self.d.geom_xmat[g].reshape(3, 3).T

    def points(self, names) -> np.ndarray:
        """World points on the collision geoms' bounding boxes of objects ``names`` (N, 3)."""
        pts = [self._world(g, self._local[g]) for n in names for g in self.geoms[n]]
        return np.concatenate(pts) if pts else np.zeros((0, 3))

    def corners(self, name: str) -> np.ndarray:
        """World corners of object ``name``'s collision geoms' bounding boxes (8 per geom)."""
        return np.concatenate([self._world(g, self._local_corners[g]) for g in self.geoms[name]])

    def pos(self, name: str) -> np.ndarray:
        return np.array(self.d.xpos[self.body[name]])


class Footprint:
    """The hand, the fingers and (once grasped) the carried object as a grid in the hand's frame: each occupied cell
    holds the lowest point over it, relative to the grip site (z up). The frame's x is the closing axis."""

    def __init__(self, half: float = 0.16):
        self.n = round(2 * half / GRID)
        self.half = half
        self.low = np.full((self.n, self.n), np.inf)

    def _cells(self, x0, x1, y0, y1):
        i0, i1 = self._index(x0), self._index(x1)
        j0, j1 = self._index(y0), self._index(y1)
        return slice(max(i0, 0), min(i1 + 1, self.n)), slice(max(j0, 0), min(j1 + 1, self.n))

    def _index(self, v):
        return math.floor((v + self.half) / GRID)

    def box(self, x0, x1, y0, y1, low) -> Footprint:
        sx, sy = self._cells(x0, x1, y0, y1)
        self.low[sx, sy] = np.minimum(self.low[sx, sy], low)
        return self

    def points(self, local: np.ndarray) -> Footprint:
        """Add points (N, 3) given in the hand's frame (x along the closing axis, z up from the site)."""
        i = np.floor((local[:, 0] + self.half) / GRID).astype(int)
        j = np.floor((local[:, 1] + self.half) / GRID).astype(int)
        ok = (i >= 0) & (i < self.n) & (j >= 0) & (j < self.n)
        np.minimum.at(self.low, (i[ok], j[ok]), local[ok, 2])
        return self

    def dilated(self, cells: int = MARGIN) -> Footprint:
        """Grown by ``cells`` on every side (a cell's lowest point spreads to its neighbours): a margin."""
        out = Footprint(self.half)
        out.low = self.low.copy()
        for _ in range(cells):
            p = np.pad(out.low, 1, constant_values=np.inf)
            out.low = np.min([p[1 + di:1 + di + self.n, 1 + dj:1 + dj + self.n] for di in (-1, 0, 1) for dj in (-1, 0, 1)], axis=0)
        return out

    def under(self, pts: np.ndarray, centre: np.ndarray, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        """The points (world) over an occupied cell with the site at ``centre`` (xy) and closing axis at ``yaw``: their
        z, and the lowest point of their cell (relative to the site)."""
        c, s = math.cos(yaw), math.sin(yaw)
        dx, dy = pts[:, 0] - centre[0], pts[:, 1] - centre[1]
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        i = np.floor((lx + self.half) / GRID).astype(int)
        j = np.floor((ly + self.half) / GRID).astype(int)
        ok = (i >= 0) & (i < self.n) & (j >= 0) & (j < self.n)
        low = np.full(len(pts), np.inf)
        low[ok] = self.low[i[ok], j[ok]]
        hit = np.isfinite(low)
        return pts[hit, 2], low[hit]


def gripper_footprint(width: float) -> Footprint:
    """The hand and both fingers, their pads ``width`` apart (open: ``OPENINGS[0]``; closed on an object: its width)."""
    f = Footprint().box(-HAND[0], HAND[0], -HAND[1], HAND[1], HAND[2])
    x0, x1 = width / 2, width / 2 + FINGER_THICK
    for sgn in (-1, 1):
        lo, hi = sorted((sgn * x0, sgn * x1))
        f.box(lo, hi, -FINGER_HALF_WIDTH, FINGER_HALF_WIDTH, FINGER_BOTTOM)
    return f


def blocked_above(fp: Footprint, pts: np.ndarray, site: np.ndarray, yaw: float, above: float, tol: float = 0.003) -> int:
    """How many points lie over the footprint at ``site``, higher than the lowest point of their cell and than
    ``above`` (the carried object's top less a little: what it rests on or nests in is left out): a vertical rise
    would hit them."""
    z, low = fp.under(pts, site[:2], yaw)
    return int(np.sum((z > site[2] + low + tol) & (z > above)))


class Route:
    """A straight horizontal route of a footprint from ``a`` to ``b`` (xy) at ``yaw``, with the site height each of its
    points needs over ``pts``. ``lift`` raises the need of its first ``lift_len`` metres (a grasped object leaves its
    support upward before it moves)."""

    def __init__(self, fp: Footprint, pts: np.ndarray, a: np.ndarray, b: np.ndarray, yaw: float,
                 lift: float | None = None, lift_len: float = 0.06, clear: float = CLEAR):
        self.a, self.b = np.asarray(a[:2], float), np.asarray(b[:2], float)
        self.length = float(np.linalg.norm(self.b - self.a))
        self.n = max(2, math.ceil(self.length / ROUTE_STEP) + 1)
        self.s = np.linspace(0.0, self.length, self.n)
        self.xy = self.a + np.outer(self.s / max(self.length, 1e-9), self.b - self.a)
        need = np.full(self.n, -np.inf)
        for k, c in enumerate(self.xy):
            z, low = fp.under(pts, c, yaw)
            if len(z):
                need[k] = float(np.max(z - low)) + clear
        if lift is not None:
            need[self.s <= lift_len] = np.maximum(need[self.s <= lift_len], lift)
        self.need = need
        self.rest = np.maximum.accumulate(need[::-1])[::-1]  # the most any point from here on needs

    def index(self, xy: np.ndarray) -> int:
        if self.length < 1e-9:
            return self.n - 1
        t = float(np.clip((np.asarray(xy[:2]) - self.a) @ (self.b - self.a) / self.length ** 2, 0.0, 1.0))
        return round(t * (self.n - 1))

    def ahead(self, k: int, dist: float = 0.08) -> float:
        """The most the route needs over the next ``dist`` metres from point ``k``."""
        return float(np.max(self.need[k:k + int(dist / ROUTE_STEP) + 2]))

    def target(self, site: np.ndarray, end_z: float, b: np.ndarray | None = None) -> np.ndarray:
        """Where to head now: up in place while the next stretch needs more height than the site has, else toward
        the end (``b``, default the route's) at the height the rest of the route needs (``end_z`` at the least)."""
        end = self.b if b is None else np.asarray(b[:2], float)
        if np.linalg.norm(np.asarray(site[:2]) - end) < 0.015:  # there: the end height is the caller's to choose
            return np.array([end[0], end[1], end_z])
        k = self.index(site)
        z = max(float(self.rest[k]), end_z)
        xy = self.xy[k] if site[2] < self.ahead(k) - 0.005 else end
        return np.array([xy[0], xy[1], z])


# ---- the expert -------------------------------------------------------------------------------------------------------
@dataclass
class Grasp:
    point: np.ndarray  # the site's grasp position (world)
    offset: np.ndarray  # point - object position at planning time (world), followed as the object moves
    yaw: float  # the closing axis's direction (world, radians, mod pi)
    width: float  # the object's extent across the closing axis at the fingers
    rim: bool  # a rim grasp (a bowl's wall) or a centre grasp
    hits: int  # obstacle points the descent would touch
    top: float  # the object's top (world z)
    opening: int = 0  # index into OPENINGS: how far the fingers open for the descent


OPEN, CLOSED = -1.0, 1.0


@dataclass
class Articulation:
    """The joints an "open" / "close" / "turnon" goal moves (a drawer's slide, a knob's hinge), read from the model,
    and the predicate's own test of them: LIBERO's fixture decides, from a joint's qpos, whether it is open / closed /
    on (``is_open`` / ``is_close`` / ``turn_on``; ``WoodenCabinet``: open below -0.14 m, ``WhiteCabinet``: closed
    above 0 m, ``FlatStove``: on from 0.5 rad)."""

    joints: list[int]  # joint ids
    qadr: list[int]  # their qpos addresses
    body: int  # the body the first joint moves (the drawer, the knob)
    slide: bool  # a slide joint (metres) or a hinge (radians)
    lo: float  # the predicate's range of the first joint ("default_open_ranges", "default_turnon_ranges")
    hi: float
    test: Any  # qpos -> bool: the fixture's is_open / is_close / turn_on
    every: bool = False  # the predicate holds when every joint passes the test (LIBERO's is_close), else any one

    @classmethod
    def of(cls, model, problem, goal: Goal, task: str) -> Articulation:
        fixture = problem.get_object(goal.obj)
        method, key = {"open": ("is_open", "default_open_ranges"), "close": ("is_close", "default_close_ranges"),
                       "turnon": ("turn_on", "default_turnon_ranges")}[goal.kind]
        test = getattr(fixture, method, None)
        ranges = list((getattr(fixture, "object_properties", {}) or {}).get("articulation", {}).get(key, []))
        if test is None or len(ranges) != 2:
            raise ExpertError(f"task {task}: goal ({goal.kind} {goal.region or goal.obj}): {goal.obj!r} has no {method} "
                              f"test with a {key} range; the expert opens and closes drawers and turns knobs that have them")
        ids = [model.joint(n).id for n in goal.joints]
        kind = int(model.jnt_type[ids[0]])
        if kind not in (2, 3):  # mjJNT_SLIDE, mjJNT_HINGE
            raise ExpertError(f"task {task}: joint {goal.joints[0]!r} of {goal.obj!r} is neither a slide nor a hinge")
        if goal.kind == "close" and kind != 2:
            raise ExpertError(f"task {task}: goal (Close {goal.region or goal.obj}): {goal.joints[0]!r} is a hinge (a "
                              "door); the expert closes drawers (slides) only")
        return cls(ids, [int(model.jnt_qposadr[j]) for j in ids], int(model.jnt_bodyid[ids[0]]), kind == 2,
                   float(min(ranges)), float(max(ranges)), test, goal.kind == "close")

    def qpos(self, data) -> float:
        return float(data.qpos[self.qadr[0]])

    def holds(self, data) -> bool:
        """The goal's predicate as LIBERO evaluates it: any of the joints in the fixture's range (every one, for
        ``is_close``)."""
        hold = (bool(self.test(float(data.qpos[a]))) for a in self.qadr)
        return all(hold) if self.every else any(hold)

    def want(self, data, short: bool = False) -> float:
        """Where the expert drives the first joint: past the range's nearer end by half the range, at most 0.3; or,
        ``short`` (a drawer opened only so that something goes in: no Open predicate to meet), ``OPEN_SHORT`` short
        of that end, which leaves the drawer's front clear of a bowl standing in front of it."""
        q = self.qpos(data)
        if self.lo <= q <= self.hi and not short:
            return q
        margin = -OPEN_SHORT if short else min(0.5 * (self.hi - self.lo), 0.3)
        return self.lo + margin if q < self.lo else self.hi - margin

    def axis(self, model, data) -> np.ndarray:
        """The first joint's axis in the world (unit)."""
        a = data.xmat[self.body].reshape(3, 3) @ model.jnt_axis[self.joints[0]]
        return a / np.linalg.norm(a)


class PickPlaceExpert:
    """The expert of one task: its goals (``parse_goal``) done in order, each by its skill (pick and place, a drawer
    opened, a knob turned, a push). ``reset()`` at each episode's start, then ``act() -> (7,)`` every step; it plans
    at its first ``act()``, so the settle steps may come between.

    ``env`` is the client's ``LiberoEnv`` (``env.env.env`` is LIBERO's problem env; ``env.model`` / ``env.data``
    its MuJoCo model and data)."""

    def __init__(self, env, task: str = ""):
        self.env = env
        self.task = task
        problem = env.env.env
        self.problem = problem
        names = {**{n: problem.obj_body_id[n] for n in problem.objects_dict},
                 **{n: problem.obj_body_id[n] for n in problem.fixtures_dict}}
        joints = {n: [str(j) for j in (getattr(problem.get_object(n), "joints", None) or []) if isinstance(j, str)]
                  for n in names} if hasattr(problem, "get_object") else {}
        self.goals = parse_goal(problem.parsed_problem, problem.object_sites_dict, task, joints)
        for goal in self.goals:
            for n in (goal.obj, goal.target):
                if n is not None and n not in names:
                    raise ExpertError(f"task {task}: goal object {n!r} is not among the env's objects ({', '.join(names)})")
        self.names = list(names)
        self.scene = Scene(env.model, env.data, names)
        self.site = env.model.site("gripper0_grip_site").id
        self.shoulder_body = env.model.body("robot0_link2").id
        self.wrist_body = env.model.body("robot0_link6").id
        self.articulations = [Articulation.of(env.model, problem, g, task) if g.kind in ARTICULATED else None
                              for g in self.goals]
        # an object with no grasp at all (its shape alone decides, not where it stands) is refused here, not mid-episode
        self.wrist_local = self.eef_rot().T @ (np.array(env.data.xpos[self.wrist_body]) - self.eef())
        for k, goal in enumerate(self.goals):
            if goal.kind in PICK_KINDS:
                self._set_goal(k)
                self._plan_grasp()
        self.reset()

    def _set_goal(self, k: int) -> None:
        """Work on goal ``k`` from here: the object it moves, what stands in the way, its region site."""
        self.k = k
        self.goal = self.goals[k]
        self.others = [n for n in self.names if n != self.goal.obj]
        self.region_site = self.env.model.site(self.goal.region).id if self.goal.region else None
        self.art = self.articulations[k]

    # -- state ------------------------------------------------------------------------------------------------------
    def eef(self) -> np.ndarray:
        return np.array(self.env.data.site_xpos[self.site])

    def eef_rot(self) -> np.ndarray:
        return np.array(self.env.data.site_xmat[self.site]).reshape(3, 3)

    def yaw_now(self) -> float:
        """The closing axis's direction now (the grip site's x axis projected on the table)."""
        R = self.eef_rot()
        return math.atan2(R[1, 0], R[0, 0])

    def finger_width(self) -> float:
        q = np.asarray(self.env._obs["robot0_gripper_qpos"], float)
        return float(q[0] - q[1])

    def obj(self) -> np.ndarray:
        return self.scene.pos(self.goal.obj)

    def reset(self) -> None:
        """Forget the last episode; the next ``act()`` plans from the scene as it is then."""
        self._set_goal(0)
        self.steps = 0
        self._restart()

    def _restart(self) -> None:
        """The state of a goal not yet begun."""
        self.phase, self.t_phase, self.tries = "approach", 0, 0
        self.grasp: Grasp | None = None
        self.route: Route | None = None
        self.hold_at: np.ndarray | None = None
        self.yaw, self.tilt = self.yaw_now(), 0.0
        self.reach_dir = np.array([1.0, 0.0])
        self.carry_fp: Footprint | None = None
        self.release_off = np.zeros(2)  # the object's release point from the region's centre (world xy)
        self.drawer_room = False  # the grasp was chosen for the room over a drawer's region (``_plan_grasp``)
        self.rot: np.ndarray | None = None  # an orientation other than fingers-down (the drawer's pinch)
        self.waypoints: list[np.ndarray] = []
        self.history: list[np.ndarray] = []
        self.log: list[str] = [] if self.steps == 0 else self.log
        self._planned = False

    def _next_goal(self) -> None:
        """On to the next goal (planned at the next ``act()``)."""
        self.log.append(f"{self.steps}:goal({self.k + 1})")
        self._set_goal(self.k + 1)
        self._restart()

    def _go(self, phase: str) -> None:
        self.log.append(f"{self.steps}:{phase}")
        self.phase, self.t_phase, self.history = phase, 0, []

    def _obstacles(self) -> np.ndarray:
        return self.scene.points(self.others)

    # -- planning ---------------------------------------------------------------------------------------------------
    def _plan_grasp(self) -> Grasp:
        """The grasp with the fewest obstacle points on its descent, then the shortest stretch of the arm past
        ``MAX_REACH``, then the least wrist turn, then the narrowest."""
        sc = self.scene
        corners = sc.corners(self.goal.obj)
        top, bottom = float(corners[:, 2].max()), float(corners[:, 2].min())
        centre = self.obj()
        obstacles = self._obstacles()
        now = self.yaw_now()
        cands: list[tuple] = []
        # a centre grasp: as deep as the hand allows (tall objects), or the fingertips just above the support (flat)
        z = max(top - FINGER_REACH, bottom - FINGER_BOTTOM + 0.0025)
        band = corners[(corners[:, 2] > z + FINGER_BOTTOM) & (corners[:, 2] < z + FINGER_REACH)]
        if len(band) < 3:
            band = corners
        for deg in range(0, 180, 10):
            t = math.radians(deg)
            u, v = np.array([math.cos(t), math.sin(t)]), np.array([-math.sin(t), math.cos(t)])
            pu, pv = band[:, :2] @ u, band[:, :2] @ v
            width = float(pu.max() - pu.min())
            if width <= MAX_GRASP_WIDTH:
                p2 = u * (pu.max() + pu.min()) / 2 + v * (pv.max() + pv.min()) / 2
                cands.append((np.array([p2[0], p2[1], z]), t, width, False))
        if not cands:  # too wide everywhere: a knob standing out of its top (a lidded pot's), the fingertips over the rest
            knob = corners[:, 2] > top - KNOB_DEPTH
            rest = float(corners[~knob, 2].max()) if np.any(~knob) else bottom
            z = rest - FINGER_BOTTOM + 0.004
            for deg in range(0, 180, 10):
                t = math.radians(deg)
                u, v = np.array([math.cos(t), math.sin(t)]), np.array([-math.sin(t), math.cos(t)])
                pu, pv = corners[knob, :2] @ u, corners[knob, :2] @ v
                width = float(pu.max() - pu.min())
                if width <= KNOB_WIDTH and float(pv.max() - pv.min()) <= KNOB_WIDTH and top - (z + FINGER_BOTTOM) > 0.008:
                    p2 = u * (pu.max() + pu.min()) / 2 + v * (pv.max() + pv.min()) / 2
                    cands.append((np.array([p2[0], p2[1], z]), t, width, False))
        if not cands:  # too wide everywhere: grasp the rim, the fingers closing across the wall
            z = top - 0.018
            wall = corners[corners[:, 2] > z - 0.01]
            for deg in range(0, 360, 15):
                t = math.radians(deg)
                u = np.array([math.cos(t), math.sin(t)])
                r = float(((wall[:, :2] - centre[:2]) @ u).max()) - 0.005
                p2 = centre[:2] + r * u
                cands.append((np.array([p2[0], p2[1], z]), t, 0.01, True))
        own = self.scene.points([self.goal.obj])
        # into a drawer: the grasp whose hand, the object over the region's centre, stays lowest (off the cabinet), if
        # the best grasp otherwise would leave the object above the region there (its hand over the cabinet's overhang)
        into = self._region_box() if self._into_drawer() else None
        low_best = None
        # the descent is checked from 5 cm over its start; after an earlier goal (a drawer opened beside the object,
        # its front wall under the hand) from any height, so a grasp under a part that moved is not taken
        window = 0.05 if self.k == 0 else np.inf
        best = None
        for point, t, width, rim in cands:
            yaw = _nearest_yaw(t, now)
            stretch = max(0.0, self._reach(point, yaw, 0.0) - MAX_REACH)
            hover = self._hover(point[2], top)
            for k, opening in enumerate(OPENINGS):
                fp = gripper_footprint(opening)
                zs, low = fp.under(own, point[:2], yaw)
                if np.any((zs > point[2] + low - 0.002) & (zs < point[2] + FINGER_REACH)):
                    break  # the object itself is under a finger: narrower only gets worse
                hits, near = (self._hits(f, obstacles, point, yaw, hover + window) for f in (fp, fp.dilated(1)))
                key = (hits, round(stretch / 0.02), round(near / 20), k, round(abs(_wrap(yaw - now)) / math.radians(20)), width)
                grasp = Grasp(point, point - centre, yaw, width, rim, hits, top, k)
                if into is not None:
                    z, low = fp.under(obstacles, into[0][:2] + (point - centre)[:2], yaw)
                    need = float(np.max(z - low, initial=0.0))  # the site's height there; the object's bottom under it:
                    lands = need + 0.012 - (point[2] - bottom) <= into[0][2] + into[1][2]
                    z, low = fp.dilated().under(obstacles, into[0][:2] + (point - centre)[:2], yaw)  # with the margin
                    low_key = (hits, round(float(np.max(z - low, initial=0.0)) / 0.01), *key[1:])
                    if low_best is None or low_key < low_best[0]:
                        low_best = (low_key, grasp)
                if best is None or key < best[0]:
                    best = (key, grasp, lands if into is not None else True)
                if near == 0:
                    break  # a wider opening with room to spare beats any narrower one
        if best is None:
            g = self.goal
            raise ExpertError(f"task {self.task}: goal ({g.kind} {g.obj} {g.region or g.target}): {g.obj!r} has no grasp "
                              f"that leaves the fingers clear of the object itself (nothing at most {MAX_GRASP_WIDTH} m "
                              "across at the fingers, no knob on its top and no open rim)")
        self.drawer_room = not best[2]
        return best[1] if best[2] else low_best[1]

    @staticmethod
    def _hits(fp: Footprint, pts: np.ndarray, point: np.ndarray, yaw: float, top: float) -> int:
        """Obstacle points the footprint passes through on a vertical descent from ``top`` to ``point``."""
        zs, low = fp.under(pts, point[:2], yaw)
        return int(np.sum((zs > point[2] + low) & (zs < top)))

    @staticmethod
    def _hover(grasp_z: float, top: float) -> float:
        """Where the descent onto the object starts: the fingertips clear of its top."""
        return max(grasp_z + 0.03, top - FINGER_BOTTOM + 0.015)

    def _want_rot(self, yaw: float, tilt: float) -> np.ndarray:
        """The site's orientation: the closing axis (site x) at ``yaw``, the fingers down, tipped ``tilt`` radians
        away from the shoulder (about the horizontal axis across the shoulder-to-grasp direction)."""
        R = rot_z(yaw - math.pi / 2) @ R_DOWN
        if tilt:
            R = axis_angle(np.cross(np.append(self.reach_dir, 0.0), [0.0, 0.0, 1.0]), tilt) @ R
        return R

    def _reach(self, point: np.ndarray, yaw: float, tilt: float) -> float:
        """The arm's stretch at a site pose: the distance from the shoulder (link 2) to the wrist (link 6), whose
        offset from the site, in the site's frame, is read off the arm now."""
        shoulder = np.array(self.env.data.xpos[self.shoulder_body])
        return float(np.linalg.norm(point + self._want_rot(yaw, tilt) @ self.wrist_local - shoulder))

    def _plan(self) -> None:
        """Plan the current goal from the scene as it is now."""
        if self.goal.kind in PICK_KINDS:
            self._plan_pick()
        elif self.goal.kind == "push":
            self._plan_push()
        else:
            self._plan_articulation()

    def _plan_pick(self) -> None:
        """Plan the grasp and the route above it from the scene as it is now."""
        self._planned = True
        self.wrist_local = self.eef_rot().T @ (np.array(self.env.data.xpos[self.wrist_body]) - self.eef())
        shoulder = np.array(self.env.data.xpos[self.shoulder_body])
        self.grasp = g = self._plan_grasp()
        self.yaw = g.yaw
        # a far grasp stretches the arm to where the OSC controller loses the pose (its singularity, about 0.72 m
        # from shoulder to wrist): tip the fingers away from the shoulder, which brings the wrist back
        d = g.point[:2] - shoulder[:2]
        self.reach_dir = d / max(float(np.linalg.norm(d)), 1e-6)
        for tilt in TILTS:
            self.tilt = tilt
            if self._reach(g.point, self.yaw, tilt) <= MAX_REACH:
                break
        self.route = Route(gripper_footprint(OPENINGS[g.opening]).dilated(), self._obstacles(), self.eef(), g.point, self.yaw)
        self.log.append(f"plan(rim={int(g.rim)},yaw={math.degrees(g.yaw):.0f},hits={g.hits},open={OPENINGS[g.opening]:.3f},"
                        f"reach={self._reach(g.point, self.yaw, 0.0):.3f},tilt={math.degrees(self.tilt):.0f})")
        self._go("approach")

    def _carried_footprint(self) -> Footprint:
        """The closed gripper plus the object in it, in the hand's frame (relative to the site now)."""
        fp = gripper_footprint(self.grasp.width if not self.grasp.rim else 0.01)
        pts = self.scene.points([self.goal.obj]) - self.eef()
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        local = np.stack([c * pts[:, 0] + s * pts[:, 1], -s * pts[:, 0] + c * pts[:, 1], pts[:, 2]], 1)
        return fp.points(local).dilated()

    def _release_xy(self) -> np.ndarray:
        """Where the object's centre goes: the target region's centre (moved by ``release_off`` where the centre has
        no room), or the target object's."""
        if self.region_site is not None:
            return np.array(self.env.data.site_xpos[self.region_site])[:2] + self.release_off
        return self.scene.pos(self.goal.target)[:2]

    def _region_box(self) -> tuple[np.ndarray, np.ndarray]:
        """The goal region's centre and half extents in the world, as LIBERO's ``in_box`` takes them."""
        m, d = self.env.model, self.env.data
        mat = np.asarray(d.site_xmat[self.region_site]).reshape(3, 3)
        return np.array(d.site_xpos[self.region_site]), np.abs(mat @ np.asarray(m.site_size[self.region_site]))

    def _slot(self) -> None:
        """Objects that several goals put onto one region site (LIBERO-10's two moka pots onto the stove) each go to
        their own slot (``release_off``), spread along the region's longer side 3 cm inside its ends, the first
        farthest along the side's axis; a region with one object goes to its centre."""
        same = [i for i, g in enumerate(self.goals) if g.kind == "on" and g.region is not None and g.region == self.goal.region]
        if len(same) < 2:
            return
        _, half = self._region_box()
        axis = 0 if half[0] >= half[1] else 1
        self.release_off = np.zeros(2)
        self.release_off[axis] = (half[axis] - 0.03) * (1.0 - 2.0 * same.index(self.k) / (len(same) - 1))
        self.log.append(f"slot(off={np.round(self.release_off, 3).tolist()})")

    def _into_drawer(self) -> bool:
        """The goal puts the object into a drawer's region (one that an "open" goal opens)."""
        return self.goal.kind == "in" and any(g.kind == "open" and g.region == self.goal.region for g in self.goals)

    def _roomier_release(self, fp: Footprint, obstacles: np.ndarray, z_release: float) -> float:
        """An object going into a drawer, grasped for the room over the region (``drawer_room``), that the release at
        the region's centre would leave above the region (the hand over the cabinet's overhang: LIBERO-10's bottom
        drawer) is released where in the region the hand comes lowest instead, the whole object 5 mm
        inside it (``release_off``); the release height there."""
        if not (self._into_drawer() and self.drawer_room):
            return z_release
        eef, obj = self.eef(), self.obj()
        bottom = float(self.scene.corners(self.goal.obj)[:, 2].min()) - eef[2]  # the object's bottom below the site
        centre, half = self._region_box()
        if z_release + bottom <= centre[2] + half[2]:
            return z_release
        # the object's own extent inside the region (a bowl over the drawer's side wall would land on it, tilted)
        ext = np.abs(self.scene.corners(self.goal.obj)[:, :2] - obj[:2]).max(axis=0)
        room = np.maximum(half[:2] - ext - 0.005, 0.0)
        best = None
        for dx in np.linspace(-room[0], room[0], 2 * math.ceil(room[0] / 0.01) + 1):
            for dy in np.linspace(-room[1], room[1], 2 * math.ceil(room[1] / 0.01) + 1):
                off = np.array([dx, dy])
                z, low = fp.under(obstacles, centre[:2] + off + (eef[:2] - obj[:2]), self.yaw)
                zr = float(np.max(z - low)) + 0.012 if len(z) else eef[2]
                key = (round(zr, 3), float(np.linalg.norm(off)))
                if best is None or key < best[0]:
                    best = (key, off, zr)
        _, self.release_off, zr = best
        self.log.append(f"room(off={np.round(self.release_off, 3).tolist()},release={zr:.3f})")
        return zr

    def _site_over_target(self) -> np.ndarray:
        """The site's xy that puts the object's centre over the target (the grasp's offset as it is now)."""
        return self._release_xy() + (self.eef()[:2] - self.obj()[:2])

    def _plan_carry(self) -> None:
        """After the grasp: a slide out first if something hangs over the object (a drawer's top board), then the
        route to the target and the release height (the object just above what it lands on, the hand clear)."""
        eef, obstacles = self.eef(), self._obstacles()
        self.carry_fp = fp = self._carried_footprint()
        self.slide = None
        above = float(self.scene.corners(self.goal.obj)[:, 2].max()) - 0.01
        if blocked_above(fp, obstacles, eef, self.yaw, above):
            for dist in (0.03, 0.05, 0.07, 0.09):
                free = [np.array([math.cos(t), math.sin(t)]) * dist for t in np.radians(np.arange(0, 360, 30))
                        if not blocked_above(fp, obstacles, eef + np.array([dist * math.cos(t), dist * math.sin(t), 0.015]),
                                             self.yaw, above + 0.015)]
                if free:
                    self.slide = free[0]
                    break
        start = eef.copy()
        if self.slide is not None:
            start[:2] += self.slide
        self._slot()
        dest = self._site_over_target()
        z, low = fp.under(obstacles, dest, self.yaw)
        self.z_release = self._roomier_release(fp, obstacles, float(np.max(z - low)) + 0.012 if len(z) else eef[2])
        dest = self._site_over_target()
        self.route = Route(fp, obstacles, start, dest, self.yaw, lift=eef[2] + 0.05)
        self.log.append(f"carry(slide={None if self.slide is None else np.round(self.slide, 2).tolist()},"
                        f"release={self.z_release:.3f},top={float(np.max(self.route.need)):.3f})")

    # -- control ----------------------------------------------------------------------------------------------------
    def _move(self, target: np.ndarray, vmax: float = 1.0) -> np.ndarray:
        a = KP * (np.asarray(target, float) - self.eef()) / POS_SCALE
        m = float(np.max(np.abs(a)))
        return a * (vmax / m) if m > vmax else a  # scaled, not clipped: straight moves

    def _turn(self) -> np.ndarray:
        want = self.rot if self.rot is not None else self._want_rot(self.yaw, self.tilt)
        err = rotvec(want @ self.eef_rot().T)
        return np.clip(KR * err / ROT_SCALE, -1.0, 1.0)

    def _command(self) -> float:
        """The gripper's integrated command, -1 fully open, +1 fully closed (robosuite's ``current_action``, whose
        first entry runs the other way: +1 open)."""
        return -float(self.env.env.env.robots[0].gripper.current_action[0])

    def _open_to(self) -> float:
        """The gripper action that brings the command to the grasp's opening: open, close, or hold (0). Fully open
        is always "open" (-1), as in LIBERO's human demonstrations; only a partly open hand is held with 0."""
        if self.grasp.opening == 0:
            return OPEN
        want = -1.0 + 0.25 * OPENING_STEPS[self.grasp.opening]
        c = self._command()
        return OPEN if c > want + 0.01 else CLOSED if c < want - 0.01 else 0.0

    def _opened(self) -> bool:
        return self._open_to() == 0.0 or (self.grasp.opening == 0 and self._command() <= -0.99)

    def _stuck(self, window: int = 6, eps: float = 0.0015) -> bool:
        """True once the site has moved less than ``eps`` over the last ``window`` steps (blocked, or arrived)."""
        self.history.append(self.eef())
        return len(self.history) > window and float(np.linalg.norm(self.history[-1] - self.history[-1 - window])) < eps

    def act(self) -> np.ndarray:
        """The next action (7,): xyz and rotation deltas in [-1, 1], gripper -1 open / +1 closed."""
        if not self._planned:
            self._plan()
        self.steps += 1
        self.t_phase += 1
        a = self._step()
        return np.concatenate([np.clip(a[:3], -1.0, 1.0), self._turn(), [a[3]]])

    def _step(self) -> np.ndarray:
        """This step's (dx, dy, dz, gripper), by the current goal's kind."""
        if self.goal.kind in PICK_KINDS:
            return self._step_pick()
        if self.goal.kind == "push":
            return self._step_push()
        return self._step_articulation()

    def _step_pick(self) -> np.ndarray:
        """This step's (dx, dy, dz, gripper), by phase."""
        g, eef, obj = self.grasp, self.eef(), self.obj()
        if self.phase == "approach":  # above the grasp point, at the height the way there needs
            p = obj + g.offset
            hover = self._hover(g.point[2], g.top)
            tgt = self.route.target(eef, hover, b=p)
            near = np.linalg.norm(p[:2] - eef[:2]) < 0.008 and eef[2] < hover + 0.02
            turned = abs(_wrap(self.yaw_now() - self.yaw)) < math.radians(6)
            if (near and turned and self._opened()) or self.t_phase > 100:
                self._go("descend")
            return np.append(self._move(tgt), self._open_to())
        if self.phase == "descend":
            tgt = np.array([*(obj + g.offset)[:2], g.point[2]])
            if np.linalg.norm(tgt - eef) < 0.006 or self._stuck() or self.t_phase > 60:
                self.grasp_z, self.obj_z0 = eef[2], obj[2]
                self._go("close")
            return np.append(self._move(tgt, vmax=1.0 if np.linalg.norm(tgt - eef) > 0.04 else 0.6), self._open_to())
        if self.phase == "close":
            if self.t_phase == 1:
                self.hold_at = np.array([eef[0], eef[1], self.grasp_z])
            w = self.finger_width()
            self.history.append(np.array([w, 0.0, 0.0]))
            settled = len(self.history) > 3 and abs(self.history[-1][0] - self.history[-3][0]) < 0.0005
            if (self.t_phase >= 6 and settled) or self.t_phase > 15:
                if w < CLOSED_EMPTY:
                    return self._retry("closed on nothing")
                self.grasp = Grasp(g.point, g.offset, g.yaw, max(w - 0.004, 0.005), g.rim, g.hits, g.top)
                self._plan_carry()
                self._go("slide" if self.slide is not None else "carry")
            return np.append(self._move(self.hold_at), CLOSED)
        if self.phase in ("slide", "carry"):
            if self.finger_width() < CLOSED_EMPTY - 0.0005:
                return self._retry("slipped out")
            rose = eef[2] - self.grasp_z
            if rose > 0.03 and obj[2] - self.obj_z0 < 0.4 * rose:  # a bowl held by its rim tilts: its centre rises less
                return self._retry("not lifted")
        if self.phase == "slide":  # off the support, then out from under what hangs over the object
            if self.t_phase == 1:
                self.waypoints = [eef + np.array([0.0, 0.0, 0.012]), eef + np.array([*self.slide, 0.015])]
            wp = self.waypoints[0]
            if np.linalg.norm(wp - eef) < 0.006 or self._stuck():
                self.waypoints.pop(0)
                self.history = []
                if not self.waypoints:
                    self._go("carry")
            return np.append(self._move(wp, vmax=0.6), CLOSED)
        if self.phase == "carry":  # the object over the target at the height the way needs, then down onto it
            if self.t_phase == 1:
                self.rel_z = obj[2] - eef[2]
            elif obj[2] - eef[2] < self.rel_z - 0.03:
                return self._retry("dropped")
            dest = self._site_over_target()
            tgt = self.route.target(eef, self.z_release, b=dest)
            off = float(np.linalg.norm(self._release_xy() - obj[:2]))
            low = eef[2] - self.z_release
            if (off < 0.01 and low < 0.006) or (off < 0.03 and low < 0.02 and self._stuck()) or self.t_phase > 150:
                self._go("release")
            return np.append(self._move(tgt, vmax=1.0 if np.linalg.norm(tgt - eef) > 0.04 else 0.6), CLOSED)
        if self.phase == "release":
            return self._release(eef, steps=8)
        if self.phase == "retreat":
            if self.t_phase == 1:
                self.hold_at = eef + np.array([0.0, 0.0, 0.08])
            if np.linalg.norm(self.hold_at - eef) < 0.01:
                self._go("hold")
            return np.append(self._move(self.hold_at, vmax=0.6), OPEN)
        return self._hold_or_next(eef)

    def _release(self, eef: np.ndarray, steps: int) -> np.ndarray:
        """The "release" phase: the fingers open with the hand held where the phase began, then "retreat" after
        ``steps`` steps."""
        if self.t_phase == 1:
            self.hold_at = eef.copy()
        if self.t_phase >= steps:
            self._go("retreat")
        return np.append(self._move(self.hold_at), OPEN)

    def _hold_or_next(self, eef: np.ndarray, done: bool = True) -> np.ndarray:
        """The "hold" phase: on to the next goal once this one is done, else keep the hand where it stopped."""
        if self.k + 1 < len(self.goals) and done:
            self._next_goal()
            return np.append(self._move(eef), OPEN)
        if self.hold_at is None:
            self.hold_at = eef.copy()
        return np.append(self._move(self.hold_at), OPEN)

    # -- articulations: a drawer pulled open, a knob turned ----------------------------------------------------------
    def _body_corners(self, body: int) -> np.ndarray:
        """World corners of the collision geoms' boxes of one body (a drawer, a knob), by geom: (G, 8, 3)."""
        m, d = self.env.model, self.env.data
        aabb = np.asarray(m.geom_aabb).reshape(-1, 6)
        out = [d.geom_xpos[g] + (aabb[g, :3] + _corners(aabb[g, 3:])) @ d.geom_xmat[g].reshape(3, 3).T
               for g in range(m.ngeom) if int(m.geom_bodyid[g]) == body and (m.geom_contype[g] or m.geom_conaffinity[g])]
        if not out:
            raise ExpertError(f"task {self.task}: {self.goal.obj!r}'s moving part has no collision geom to take hold of")
        return np.stack(out)

    def _for_next(self) -> bool:
        """A drawer opened with a goal after it (so that something goes in): opened only as far as that needs."""
        return self.goal.kind == "open" and self.k + 1 < len(self.goals)

    def _plan_articulation(self) -> None:
        self._planned = True
        art, d = self.art, self.env.data
        self.want_q = art.want(d, short=self._for_next())
        self.q0 = art.qpos(d)
        if art.slide:
            self._plan_drawer()
        else:
            self._plan_knob()

    def _plan_drawer(self) -> None:
        """Open: the drawer's handle (its part that stands out furthest along the pull) is pinched across its height,
        the fingers pointing into the drawer, tipped ``PINCH_TIP`` below horizontal: the hand (21 cm along the closing
        axis) then stands clear of the cabinet above the handle and of the table below it. From ``PRE_PULL`` in
        front of the handle the hand moves in, closes, and pulls along the joint's axis until the predicate holds.
        Close: the closed fingers push the handle's front face along the slide, pointing down and tipped
        ``PUSH_TIP`` toward the drawer, the closing axis across the slide: the fingers then lead the hand, which stays
        clear of the cabinet's front when the drawer is in (a bottom drawer's handle is 4 cm over the table, too low
        for the pinch's upright hand). The hand comes over the point in front of the handle before it goes down."""
        m, d = self.env.model, self.env.data
        a = self.art.axis(m, d) * (1.0 if self.want_q > self.q0 else -1.0)
        u = np.array([a[0], a[1], 0.0])
        if np.linalg.norm(u) < 0.5:
            raise ExpertError(f"task {self.task}: {self.goal.joints[0]!r} does not slide horizontally; the expert pulls "
                              "and pushes drawers")
        self.u = u = u / np.linalg.norm(u)  # the way the drawer moves
        self.out = out = -u if self.goal.kind == "close" else u  # the drawer's front: the way it opens
        geoms = self._body_corners(self.art.body)
        handle = geoms[int(np.argmax((geoms @ out).max(axis=1)))]
        self.grasp_at = (handle.min(axis=0) + handle.max(axis=0)) / 2.0
        z = np.array([0.0, 0.0, 1.0])
        self.waypoints = []
        if self.goal.kind == "close":
            t = PUSH_TIP
            p = u * math.sin(t) - z * math.cos(t)  # out of the fingertips: down, tipped toward the drawer
            c = np.cross(z, u)  # the closing axis: horizontal, across the slide
            if abs(_wrap(math.atan2(c[1], c[0]) - self.yaw_now())) > math.pi / 2:
                c = -c
            # the fingers' leading point, ahead of the site along the push (their half width and their tips)
            lead = FINGER_HALF_WIDTH * math.cos(t) - FINGER_BOTTOM * math.sin(t)
            depth = float((handle.max(axis=0) - handle.min(axis=0)) @ np.abs(u)) / 2.0  # the handle's half depth
            self.grasp_at -= u * (depth + lead + 0.003)  # the fingers 3 mm in front of the handle's front face
            self.pre = self.grasp_at + out * PRE_PULL
            top = float(geoms[..., 2].max()) - FINGER_BOTTOM + 0.04
            self.waypoints = [np.array([*self.pre[:2], max(top, self.eef()[2])])]
        else:
            t = PINCH_TIP
            p = -u * math.cos(t) - z * math.sin(t)  # out of the fingertips: into the drawer, tipped down
            c = u * math.sin(t) - z * math.cos(t)  # the closing axis, across the handle's height
            self.pre = self.grasp_at + u * PRE_PULL
        self.rot = np.stack([c, np.cross(p, c), p], axis=1)
        self.log.append(f"drawer(q={self.q0:.3f},want={self.want_q:.3f},handle={np.round(self.grasp_at, 3).tolist()})")
        self._go("reach")

    def _plan_knob(self) -> None:
        """The knob's raised grip (its collision geoms' points within ``GRIP_DEPTH`` of its top) is grasped at its
        middle across its narrowest direction, the fingertips just clear of the rest of the knob; the wrist then
        turns about the vertical by the angle the joint still needs."""
        m, d = self.env.model, self.env.data
        axis = self.art.axis(m, d)
        if abs(axis[2]) < 0.9:
            raise ExpertError(f"task {self.task}: {self.goal.joints[0]!r} does not turn about the vertical; the expert "
                              "turns knobs on a horizontal panel")
        self.turn_sign = 1.0 if (self.want_q > self.q0) == (axis[2] > 0) else -1.0
        pts = self._body_corners(self.art.body).reshape(-1, 3)
        top = float(pts[:, 2].max())
        grip = pts[pts[:, 2] > top - GRIP_DEPTH]
        best = None
        for deg in range(0, 180, 5):
            th = math.radians(deg)
            e = np.array([math.cos(th), math.sin(th)])
            w = float(np.ptp(grip[:, :2] @ e))
            if best is None or w < best[0]:
                best = (w, th)
        width, th = best
        e, f = np.array([math.cos(th), math.sin(th)]), np.array([-math.sin(th), math.cos(th)])
        pe, pf = grip[:, :2] @ e, grip[:, :2] @ f
        centre = e * (pe.max() + pe.min()) / 2 + f * (pf.max() + pf.min()) / 2
        yaw = _nearest_yaw(th, self.yaw_now())
        k = next((i for i in range(len(OPENINGS) - 1, -1, -1) if OPENINGS[i] >= width + 0.014), 0)
        own = self.scene.points([self.goal.obj])
        zs, low = gripper_footprint(OPENINGS[k]).under(own, centre, yaw)
        z = float(np.max(zs - low)) + 0.004 if len(zs) else top
        point = np.array([centre[0], centre[1], z])
        self.grasp = Grasp(point, point - self.scene.pos(self.goal.obj), yaw, width, False, 0, top, k)
        self.yaw = yaw
        self.route = Route(gripper_footprint(OPENINGS[k]).dilated(), self._obstacles(), self.eef(), point, yaw)
        self.log.append(f"knob(q={self.q0:.3f},want={self.want_q:.3f},width={width:.3f},open={OPENINGS[k]:.3f},z={z:.3f})")
        self._go("approach")

    def _step_articulation(self) -> np.ndarray:
        art, d, eef = self.art, self.env.data, self.eef()
        done = art.holds(d)
        if self._for_next() and self._planned:  # opened for the next goal: as far as planned
            done = done or (art.qpos(d) - self.want_q) * (self.want_q - self.q0) > -0.005
        if self.phase in ("reach", "insert", "approach", "descend") and done:  # already open / on: nothing to do
            self.waypoints = []
            self._go("retreat")
        shut = self.goal.kind == "close"  # a push with the fingers closed, not a pinch
        hand = CLOSED if shut else OPEN
        if self.phase == "reach" and self.waypoints:  # over the point in front of the handle first (a push)
            if np.linalg.norm(self.waypoints[0] - eef) < 0.02 or self.t_phase > 80:
                self.waypoints.pop(0)
                self.t_phase = 1
            return np.append(self._move(self.waypoints[0] if self.waypoints else self.pre), hand)
        if self.phase == "reach":  # in front of the handle, the wrist turned to the pinch
            aligned = float(np.linalg.norm(rotvec(self.rot @ self.eef_rot().T))) < math.radians(8)
            far = np.linalg.norm(self.pre - eef) > 0.01
            if (not far and aligned) or self.t_phase > 120:
                self._go("insert")
            return np.append(self._move(self.pre, vmax=1.0 if far else 0.5), hand)
        if self.phase == "insert":
            if np.linalg.norm(self.grasp_at - eef) < 0.005 or (self.t_phase > 8 and self._stuck()) or self.t_phase > 60:
                self.hold_at = eef.copy()
                self._go("close")
                if shut:  # nothing to grip: the push starts from here
                    self.t_phase = 10
            return np.append(self._move(self.grasp_at, vmax=0.5), hand)
        if self.phase == "close":
            if self.t_phase >= 10:
                self.q_close = art.qpos(d)
                self.pull_to = eef + self.u * abs(self.want_q - self.q_close) + self.u * 0.01
                self._go("pull")
            return np.append(self._move(self.hold_at), CLOSED)
        if self.phase == "pull":  # along the joint's axis until the predicate holds
            if done:
                self._go("release")
            elif self.t_phase > 20 and self._stuck(window=10, eps=0.002):
                return self._retry_articulation("pull stalled")
            elif not shut and self.finger_width() < CLOSED_EMPTY - 0.0005:
                return self._retry_articulation("lost the handle")
            return np.append(self._move(self.pull_to, vmax=0.6), CLOSED)
        if self.phase == "approach":  # above the knob's grip
            g = self.grasp
            hover = self._hover(g.point[2], g.top)
            tgt = self.route.target(eef, hover, b=g.point)
            near = np.linalg.norm(g.point[:2] - eef[:2]) < 0.006 and eef[2] < hover + 0.02
            turned = abs(_wrap(self.yaw_now() - self.yaw)) < math.radians(6)
            if (near and turned and self._opened()) or self.t_phase > 100:
                self._go("descend")
            return np.append(self._move(tgt), self._open_to())
        if self.phase == "descend":
            tgt = self.grasp.point
            if np.linalg.norm(tgt - eef) < 0.004 or self._stuck() or self.t_phase > 60:
                self.hold_at = eef.copy()
                self._go("grip")
            return np.append(self._move(tgt, vmax=0.6), self._open_to())
        if self.phase == "grip":
            if self.t_phase >= 8:
                self.q_close, self.yaw_close = art.qpos(d), self.yaw
                self._go("twist")
            return np.append(self._move(self.hold_at), CLOSED)
        if self.phase == "twist":  # the wrist about the vertical by what the joint still needs, the hand in place
            if done:
                self._go("release")
            elif self.t_phase > 40 and self._stuck(window=10, eps=0.0005) and abs(self.yaw_now() - self.yaw) < 0.05:
                return self._retry_articulation("knob did not turn")
            self.yaw = self.yaw_close + self.turn_sign * (self.want_q - self.q_close)
            return np.append(self._move(self.hold_at), CLOSED)
        if self.phase == "release":
            return self._release(eef, steps=6)
        if self.phase == "retreat":  # out of the handle along the pull (a drawer), then up
            if self.t_phase <= 1 and not self.waypoints:  # (a goal found done before it began enters at 0)
                back = self.out * 0.06 if self.art.slide and self.rot is not None else np.zeros(3)
                self.waypoints = [eef + back, eef + back + np.array([0.0, 0.0, 0.08])]
            wp = self.waypoints[0]
            if np.linalg.norm(wp - eef) < 0.01 or self.t_phase > 60:
                self.waypoints.pop(0)
                self.t_phase = 1 if self.waypoints else self.t_phase
                if not self.waypoints:
                    self._go("hold")
                    self.hold_at = eef.copy()
            return np.append(self._move(wp, vmax=0.6), OPEN)
        return self._hold_or_next(eef, done)

    def _retry_articulation(self, why: str) -> np.ndarray:
        """Open, back off and plan again (``MAX_TRIES`` tries); then hold."""
        self.tries += 1
        self.log.append(f"{self.steps}:retry({why})")
        if self.tries >= MAX_TRIES:
            self._go("retreat")
            self.t_phase = 1
            self.waypoints = [self.eef() + np.array([0.0, 0.0, 0.05])]
        else:
            self._planned = False
        back = self.out * 0.03 if self.art.slide else np.array([0.0, 0.0, 0.03])
        return np.append(self._move(self.eef() + back), OPEN)

    # -- push: an object slid along the table onto a region ----------------------------------------------------------
    def _plan_push(self) -> None:
        """The closed fingers side by side (the closing axis across the push) push the object along the line to the
        region's centre. A dish (its rim ``RIM_MIN`` or more above its floor, as LIBERO's plate) is pushed from
        inside, the fingers against the rim on the side it moves to, the fingertips just above its floor: the hand
        then stays on the robot's side of the object, where the far side is out of the arm's reach. Anything else
        is pushed from behind, the fingertips just above the table. Of the lines turned by up to 60 degrees from the
        direct one, the nearest whose start leaves the hand clear of other objects is taken; it is planned again
        every ``REPUSH`` of travel."""
        self._planned = True
        goal_xy = np.array(self.env.data.site_xpos[self.region_site])[:2]
        o = self.obj()
        corners = self.scene.corners(self.goal.obj)
        top, bottom = float(corners[:, 2].max()), float(corners[:, 2].min())
        r = np.linalg.norm(corners[:, :2] - o[:2], axis=1)
        rim = corners[corners[:, 2] > top - 0.003]
        r_in = float(np.linalg.norm(rim[:, :2] - o[:2], axis=1).min()) if len(rim) else 0.0
        inner = corners[r < r_in - 0.01]
        floor = float(inner[:, 2].max()) if len(inner) else top
        self.push_inside = top - floor >= RIM_MIN and r_in > 0.04
        self.push_z = (floor if self.push_inside else bottom) - FINGER_BOTTOM + 0.003
        d0 = goal_xy - o[:2]
        base = math.atan2(d0[1], d0[0])
        obstacles = self._obstacles()
        fp = gripper_footprint(0.0)
        best = None
        for turn in (0, 15, -15, 30, -30, 45, -45, 60, -60):
            th = base + math.radians(turn)
            dirn = np.array([math.cos(th), math.sin(th)])
            reach = float(((corners[:, :2] - o[:2]) @ dirn).max())
            for spin in (0, 30, -30, 60, -60, 90):  # the closing axis across the push, or turned toward along it
                yaw = _nearest_yaw(th + math.pi / 2 + math.radians(spin), self.yaw_now())
                c, s_ = abs(math.cos(yaw - th)), abs(math.sin(yaw - th))
                depth = (FINGER_THICK + 0.001) * c + FINGER_HALF_WIDTH * s_  # the closed fingers' half extent along the push
                if self.push_inside:  # the contact face this far behind the leading rim's inside
                    lead = r_in - depth
                    start = o[:2] + dirn * (lead - 0.006)
                else:
                    lead = -(reach + depth)
                    start = o[:2] + dirn * (lead - 0.004)
                zs, low = fp.under(obstacles, start, yaw)
                hits = int(np.sum(zs > self.push_z + low - 0.004))
                key = (hits, abs(turn), abs(spin))
                if best is None or key < best[0]:
                    best = (key, dirn, start, yaw, lead, turn)
            if best[0][0] == 0:
                break
        (hits, _, _), self.push_dir, start, self.yaw, self.push_lead, turn = best
        self.push_from = o[:2].copy()
        self.push_start = np.array([start[0], start[1], self.push_z])
        self.route = Route(gripper_footprint(0.0).dilated(), obstacles, self.eef(), start, self.yaw)
        self.grasp = Grasp(self.push_start, np.zeros(3), self.yaw, 0.0, False, hits, top, 0)
        self.log.append(f"push(inside={int(self.push_inside)},turn={turn},hits={hits},"
                        f"start={np.round(self.push_start, 3).tolist()})")
        self._go("approach")

    def _step_push(self) -> np.ndarray:
        eef, o = self.eef(), self.obj()
        goal_xy = np.array(self.env.data.site_xpos[self.region_site])[:2]
        if self.phase == "approach":  # above the start behind the object, the fingers closed
            hover = self.grasp.top - FINGER_BOTTOM + 0.02
            tgt = self.route.target(eef, hover, b=self.push_start)
            near = np.linalg.norm(self.push_start[:2] - eef[:2]) < 0.008 and eef[2] < hover + 0.02
            turned = abs(_wrap(self.yaw_now() - self.yaw)) < math.radians(8)
            if (near and turned) or self.t_phase > 100:
                self._go("descend")
            return np.append(self._move(tgt), CLOSED)
        if self.phase == "descend":
            if np.linalg.norm(self.push_start - eef) < 0.005 or self._stuck() or self.t_phase > 40:
                self._go("push")
            return np.append(self._move(self.push_start, vmax=0.6), CLOSED)
        if self.phase == "push":  # along the line, the hand kept behind the object's centre
            left = goal_xy - o[:2]
            dist = float(np.linalg.norm(left))
            dirn = self.push_dir
            if dist < PUSH_TOL or float(left @ dirn) < 0.0:
                self._go("retreat")
                return np.append(self._move(eef), CLOSED)
            moved = float(np.linalg.norm(o[:2] - self.push_from))
            side = float((eef[:2] - o[:2]) @ np.array([-dirn[1], dirn[0]]))
            if moved > REPUSH or abs(side) > 0.025 or (self.t_phase > 20 and self._stuck(window=10, eps=0.002)):
                self.log.append(f"{self.steps}:repush(moved={moved:.3f},side={side:.3f})")
                self.phase, self.t_phase = "lift", 0
                return np.append(self._move(eef + np.array([0.0, 0.0, 0.03])), CLOSED)
            contact = o[:2] + dirn * (self.push_lead + 0.004)
            step = min(float(left @ dirn), 0.04)
            tgt = np.array([*(contact + dirn * step), self.push_z])
            return np.append(self._move(tgt, vmax=0.5), CLOSED)
        if self.phase == "lift":  # up off the object before the next line
            if eef[2] > self.push_z + 0.03 or self.t_phase > 15:
                self._planned = False
            return np.append(self._move(np.array([eef[0], eef[1], self.push_z + 0.04]), vmax=0.6), CLOSED)
        if self.phase == "retreat":
            if self.t_phase == 1:
                self.hold_at = eef + np.array([0.0, 0.0, 0.08])
            if np.linalg.norm(self.hold_at - eef) < 0.01:
                self._go("hold")
            return np.append(self._move(self.hold_at, vmax=0.6), CLOSED)
        if self.hold_at is None:
            self.hold_at = eef.copy()
        return np.append(self._move(self.hold_at), CLOSED)

    def _retry(self, why: str) -> np.ndarray:
        """Open and plan again from here (the route up and over comes with the plan), at most ``MAX_TRIES`` tries;
        then back off and hold."""
        self.tries += 1
        self.log.append(f"{self.steps}:retry({why})")
        if self.tries >= MAX_TRIES:
            self._go("retreat")
            self.hold_at = self.eef() + np.array([0.0, 0.0, 0.08])
            self.t_phase = 1
        else:
            self._planned = False  # the next act() plans again from where the hand is
        return np.append(self._move(self.eef() + np.array([0.0, 0.0, 0.03])), OPEN)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _nearest_yaw(t: float, now: float) -> float:
    """The closing-axis direction ``t`` or ``t + pi`` (the fingers are symmetric), whichever is nearer ``now``."""
    a, b = _wrap(t), _wrap(t + math.pi)
    return a if abs(_wrap(a - now)) <= abs(_wrap(b - now)) else b
