"""MJCF scene of the memory suite: a table, one or two mocap-driven parallel grippers, and objects.

Every movable thing (grippers, fingers, blocks, cups, button caps, cue marks, lamps) is a mocap body
without joints: the suite is *kinematic* (see ``core.py``), MuJoCo builds the scene, places the bodies
and renders the cameras. Nothing collides (``contype=0``), so a forward pass costs microseconds.

A hidden object is moved to ``HIDDEN`` (far below and behind the table, outside every camera's view),
which keeps rendered frames byte-identical whatever the hidden object's colour was.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

HIDDEN = np.array([0.0, -40.0, -20.0])  # where hidden objects go: outside every camera frustum

BLOCK_HALF = 0.02  # blocks are 4 cm cubes
CUP_RADIUS, CUP_HALF_H = 0.03, 0.032  # cups are opaque cylinders that enclose a block
SPOT_HALF = 0.03  # square floor marks (spots, slots, mats)
BUTTON_HALF, CAP_RADIUS = 0.03, 0.02
BIN_HALF, BIN_WALL_H = 0.06, 0.025

# name -> rgba; the names are the words used in instructions
COLORS: dict[str, tuple[float, float, float, float]] = {
    "red": (0.85, 0.15, 0.15, 1),
    "green": (0.15, 0.7, 0.2, 1),
    "blue": (0.15, 0.3, 0.9, 1),
    "yellow": (0.95, 0.85, 0.1, 1),
    "purple": (0.6, 0.2, 0.75, 1),
    "orange": (0.95, 0.5, 0.1, 1),
    "cyan": (0.1, 0.8, 0.85, 1),
}
GREY = (0.6, 0.6, 0.6, 1)
LAMP_OFF = (0.25, 0.25, 0.25, 1)
BUTTON_LATCHED = (0.2, 0.85, 0.9, 1)  # a latching button once pressed (put_back_block)
LAMP = {"hold": (0.95, 0.1, 0.1, 1), "go": (0.1, 0.9, 0.2, 1), "home": (0.95, 0.8, 0.1, 1), "distract": (0.15, 0.35, 1.0, 1)}
FEEDBACK = {"correct": (0.1, 0.9, 0.2, 1), "wrong": (0.9, 0.1, 0.8, 1)}


@dataclass(frozen=True)
class ObjSpec:
    name: str  # unique body name
    kind: str  # block | cup | spot | button | bin | lamp | mark | pedestal | card
    rgba: tuple = GREY  # initial colour (tasks recolour blocks per episode)


def _lookat_xyaxes(pos, target, up=(0.0, 0.0, 1.0)) -> str:
    f = np.asarray(target, float) - np.asarray(pos, float)
    z = -f / np.linalg.norm(f)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return " ".join(f"{v:.5f}" for v in (*x, *y))


def _rgba(c) -> str:
    return " ".join(f"{v:.3f}" for v in c)


def _obj_xml(o: ObjSpec) -> str:
    g = 'contype="0" conaffinity="0"'
    n, c = o.name, _rgba(o.rgba)
    if o.kind == "block":
        body = f'<geom name="{n}" type="box" size="{BLOCK_HALF} {BLOCK_HALF} {BLOCK_HALF}" rgba="{c}" {g}/>'
    elif o.kind == "cup":
        body = f'<geom name="{n}" type="cylinder" size="{CUP_RADIUS} {CUP_HALF_H}" rgba="{c}" {g}/>'
    elif o.kind == "spot":
        body = f'<geom name="{n}" type="box" size="{SPOT_HALF} {SPOT_HALF} 0.0005" rgba="{c}" {g}/>'
    elif o.kind == "button":  # base at the body origin (table level); the cap is its own body "<name>_cap"
        body = f'<geom name="{n}" type="box" size="{BUTTON_HALF} {BUTTON_HALF} 0.01" pos="0 0 0.01" rgba=".3 .3 .3 1" {g}/>'
        cap = (
            f'<body name="{n}_cap" mocap="true" pos="{_rgba(HIDDEN)}">'
            f'<geom name="{n}_cap" type="cylinder" size="{CAP_RADIUS} 0.01" rgba="{c}" {g}/></body>'
        )
        return f'<body name="{n}" mocap="true" pos="{_rgba(HIDDEN)}">{body}</body>{cap}'
    elif o.kind == "bin":
        h, w = BIN_HALF, 0.004
        body = f'<geom name="{n}" type="box" size="{h} {h} 0.002" pos="0 0 0.002" rgba="{c}" {g}/>' + "".join(
            f'<geom type="box" size="{sx if dx == 0 else w} {sy if dy == 0 else w} {BIN_WALL_H}" '
            f'pos="{dx} {dy} {BIN_WALL_H}" rgba="{c}" {g}/>'
            for dx, dy, sx, sy in [(0, h, h, w), (0, -h, h, w), (h, 0, w, h), (-h, 0, w, h)]
        )
    elif o.kind == "lamp":
        body = f'<geom name="{n}" type="cylinder" size="0.026 0.012" rgba="{c}" {g}/>'
    elif o.kind == "mark":  # a small square on the card's front face
        body = f'<geom name="{n}" type="box" size="0.012 0.002 0.012" rgba="{c}" {g}/>'
    elif o.kind == "card":  # an upright white card facing the front camera
        body = f'<geom name="{n}" type="box" size="0.09 0.004 0.045" rgba=".95 .95 .92 1" {g}/>'
    elif o.kind == "distractor":  # robustness clutter: never grasped, pressed or stood on (see envs/perturb.py)
        shape = ("sphere", "cylinder", "capsule")[int(n[-1]) % 3]
        size = {"sphere": "0.022", "cylinder": "0.02 0.025", "capsule": "0.014 0.018"}[shape]
        z = {"sphere": 0.022, "cylinder": 0.025, "capsule": 0.032}[shape]
        body = f'<geom name="{n}" type="{shape}" size="{size}" pos="0 0 {z}" rgba="{c}" {g}/>'
    elif o.kind == "pedestal":
        body = f'<geom name="{n}" type="box" size="0.03 0.03 0.02" pos="0 0 0.02" rgba=".35 .35 .4 1" {g}/>'
    else:  # pragma: no cover - programming error
        raise ValueError(f"unknown object kind {o.kind!r}")
    return f'<body name="{n}" mocap="true" pos="{_rgba(HIDDEN)}">{body}</body>'


def _arm_xml(a: int, wrist_cam: str, palm_rgba: str) -> str:
    g = 'contype="0" conaffinity="0"'
    cam_pos = np.array([0.0, -0.1, 0.12])
    xy = _lookat_xyaxes(cam_pos, (0.0, 0.05, -0.02), up=(0.0, 1.0, 0.0))
    return (
        f'<body name="ee{a}" mocap="true" pos="0 0 0.3">'
        f'<geom name="ee{a}_palm" type="box" size="0.058 0.014 0.008" pos="0 0 0.058" rgba="{palm_rgba}" {g}/>'
        f'<geom name="ee{a}_post" type="cylinder" size="0.01 0.06" pos="0 0 0.125" rgba="{palm_rgba}" {g}/>'
        f'<camera name="{wrist_cam}" pos="{cam_pos[0]} {cam_pos[1]} {cam_pos[2]}" xyaxes="{xy}" fovy="70"/>'
        f"</body>"
        + "".join(
            f'<body name="ee{a}_f{s}" mocap="true" pos="0 0 0.3">'
            f'<geom name="ee{a}_f{s}" type="box" size="0.005 0.012 0.026" pos="0 0 0.026" rgba=".2 .2 .22 1" {g}/></body>'
            for s in (0, 1)
        )
    )


def _texture(name: str, kind: str, rgba, repeat: str) -> tuple[str, str]:
    """A procedural 2d texture from ``rgba`` and a darker shade: (asset xml, material attribute)."""
    c1 = np.asarray(rgba, float)[:3]
    c2 = c1 * 0.55
    body = {
        "checker": 'builtin="checker"',
        "grid": f'builtin="flat" mark="edge" markrgb="{_rgba(c2)}"',
        "noise": f'builtin="flat" mark="random" random="0.35" markrgb="{_rgba(c2)}"',
    }[kind]
    px = 16 if kind == "noise" else 64  # coarse speckles stay visible at 64 px
    if kind == "noise":
        repeat = " ".join(str(max(1, int(r) // 3)) for r in repeat.split())
    xml = (f'<texture name="{name}_tex" type="2d" {body} rgb1="{_rgba(c1)}" rgb2="{_rgba(c2)}" width="{px}" height="{px}"/>'
           f'<material name="{name}_mat" texture="{name}_tex" texrepeat="{repeat}"/>')
    return xml, f'material="{name}_mat"'


def build_xml(objects: list[ObjSpec], arms: int, perturb: dict | None = None) -> str:
    """The whole scene as an MJCF string; ``perturb`` (see ``himem.envs.perturb.KEYS``) changes the front
    camera, the lights, the table and floor appearance."""
    p = perturb or {}
    cam_pos = np.array([0.0, -0.52, 0.46]) + np.asarray(p.get("camera_offset", (0.0, 0.0, 0.0)), float)
    cam_target = np.array([0.0, 0.05, -0.02]) + np.asarray(p.get("camera_target_offset", (0.0, 0.0, 0.0)), float)
    fovy = float(p.get("camera_fovy", 52.0))
    light = float(p.get("light_scale", 1.0))
    ldir = np.asarray(p.get("light_dir", (-0.1, 0.2, -1.0)), float)
    lrgb = np.asarray(p.get("light_rgb", (1.0, 1.0, 1.0)), float) * 0.5 * light
    table = p.get("table_rgba", (0.62, 0.5, 0.38, 1))
    floor = p.get("floor_rgba", (0.22, 0.23, 0.26, 1))
    assets, table_look, floor_look = [], f'rgba="{_rgba(table)}"', f'rgba="{_rgba(floor)}"'
    if p.get("table_texture"):
        xml, table_look = _texture("table", p["table_texture"], table, "10 7")
        assets.append(xml)
    if p.get("floor_texture"):
        xml, floor_look = _texture("floor", p["floor_texture"], floor, "24 24")
        assets.append(xml)
    asset = f"<asset>{''.join(assets)}</asset>" if assets else ""
    wrist = ["wrist"] if arms == 1 else ["wrist_left", "wrist_right"]
    palm = [".75 .75 .8 1"] if arms == 1 else [".55 .75 .95 1", ".95 .7 .55 1"]
    return f"""<mujoco model="memsuite">
  <compiler angle="radian"/>
  <option timestep="0.01"/>
  <statistic extent="1" center="0 0 0.1"/>
  <visual>
    <global offwidth="256" offheight="256"/>
    <map znear="0.01" zfar="40"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="{0.35 * light:.3f} {0.35 * light:.3f} {0.35 * light:.3f}" diffuse="{0.4 * light:.3f} {0.4 * light:.3f} {0.4 * light:.3f}" specular="0 0 0"/>
  </visual>
  {asset}
  <worldbody>
    <light name="top" pos="0.2 -0.3 1.5" dir="{ldir[0]:.3f} {ldir[1]:.3f} {ldir[2]:.3f}" directional="true" diffuse="{lrgb[0]:.3f} {lrgb[1]:.3f} {lrgb[2]:.3f}" specular="0 0 0" castshadow="false"/>
    <geom name="floor" type="plane" size="8 8 0.1" pos="0 0 -0.45" {floor_look} contype="0" conaffinity="0"/>
    <geom name="table" type="box" pos="0 0.03 -0.02" size="0.42 0.3 0.02" {table_look} contype="0" conaffinity="0"/>
    <camera name="front" pos="{cam_pos[0]:.4f} {cam_pos[1]:.4f} {cam_pos[2]:.4f}" xyaxes="{_lookat_xyaxes(cam_pos, cam_target)}" fovy="{fovy:g}"/>
    {"".join(_arm_xml(a, wrist[a], palm[a]) for a in range(arms))}
    {"".join(_obj_xml(o) for o in objects)}
  </worldbody>
</mujoco>"""
