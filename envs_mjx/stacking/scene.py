"""The stacking scene's MJCF: table, cubes, the Cartesian gripper or the 7-joint arm
carrying the same hand, explicit contact pairs, solver options (``stacking_xml``)."""

from __future__ import annotations

import itertools

import mujoco
import numpy as np

from envs_mjx.stacking.config import StackingConfig
from envs_mjx.stacking.geometry import (
    COLORS,
    FINGER_HALF,
    FINGER_Z,
    HALF,
    PALM_HALF,
    PALM_Z,
    PARK,
)
from envs_mjx.stacking.kinematics import HAND_R, HAND_T, ARM_BASE, PANDA_LIMITS, panda_links


def _xml_hand(cfg: StackingConfig, joints: str, pos: str) -> str:
    """The hand body (palm, two fingers, eef site), its frame z up from the eef point."""
    fx, fy, fz = FINGER_HALF
    px, py, pz = PALM_HALF
    finger = 'mass="0.1" rgba="0.3 0.3 0.3 1"'
    return f"""
    <body name="hand" {pos} gravcomp="1">{joints}
      <inertial pos="0 0 {PALM_Z}" mass="1.0" diaginertia="0.002 0.002 0.002"/>
      <site name="eef" pos="0 0 0" size="0.005" rgba="1 0 0 0.5"/>
      <geom name="palm" type="box" size="{px} {py} {pz}" pos="0 0 {PALM_Z}" rgba="0.9 0.9 0.9 1"/>
      <body name="finger_l" gravcomp="1">
        <joint name="finger_l" type="slide" axis="0 1 0" range="0 {cfg.finger_max}"/>
        <geom name="finger_l" type="box" size="{fx} {fy} {fz}" pos="0 {fy} {FINGER_Z}" {finger}/>
      </body>
      <body name="finger_r" gravcomp="1">
        <joint name="finger_r" type="slide" axis="0 -1 0" range="0 {cfg.finger_max}"/>
        <geom name="finger_r" type="box" size="{fx} {fy} {fz}" pos="0 {-fy} {FINGER_Z}" {finger}/>
      </body>
    </body>"""


def _xml_gripper(cfg: StackingConfig) -> tuple[str, str]:
    """Robot bodies and actuators of the Cartesian gripper: slide joints x, y, z."""
    joints = """
      <joint name="hand_x" type="slide" axis="1 0 0"/>
      <joint name="hand_y" type="slide" axis="0 1 0"/>
      <joint name="hand_z" type="slide" axis="0 0 1"/>"""
    act = "\n    ".join(
        f'<position name="hand_{a}" joint="hand_{a}" kp="{cfg.hand_kp}" kv="{cfg.hand_kv}" '
        f'forcerange="-{cfg.hand_force} {cfg.hand_force}"/>'
        for a in "xyz"
    )
    return _xml_hand(cfg, joints, 'pos="0 0 0"'), act


def _fmt(values) -> str:
    """Numbers as an MJCF attribute value."""
    return " ".join(f"{float(v):.8g}" for v in values)


def _xml_arm(cfg: StackingConfig) -> tuple[str, str]:
    """Robot bodies and actuators of the 7-joint arm carrying the hand (no arm contacts)."""
    links = panda_links()
    joint = f'armature="{cfg.arm_armature}" damping="{cfg.arm_damping}"'
    body = ""
    close = ""
    for i, ((r_fix, t_fix), (lo, hi)) in enumerate(zip(links, PANDA_LIMITS, strict=True), start=1):
        if i == 1:
            t_fix = t_fix + np.asarray(ARM_BASE)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, r_fix.ravel())
        body += f"""
    <body name="link{i}" pos="{_fmt(t_fix)}" quat="{_fmt(quat)}" gravcomp="1">
      <inertial pos="0 0 0" mass="{2.0 if i <= 4 else 1.0}" diaginertia="0.02 0.02 0.02"/>
      <joint name="j{i}" axis="0 0 1" range="{lo} {hi}" {joint}/>
      <geom type="capsule" fromto="0 0 -0.06 0 0 0.06" size="0.05" rgba="0.95 0.95 0.95 1"/>"""
        close += "\n    </body>"
    hand_quat = np.zeros(4)
    mujoco.mju_mat2Quat(hand_quat, HAND_R.ravel())
    pos = f'pos="{_fmt(HAND_T)}" quat="{_fmt(hand_quat)}"'
    body += _xml_hand(cfg, "", pos) + close
    act = "\n    ".join(
        f'<position name="j{i}" joint="j{i}" kp="{cfg.arm_kp}" kv="{cfg.arm_kv}" '
        f'forcerange="-{cfg.arm_force} {cfg.arm_force}"/>'
        for i in range(1, 8)
    )
    return body, act


_INTEGRATORS = {"implicitfast": "implicitfast", "euler": "Euler"}  # MJCF spellings
CAPSULE_RADIUS = HALF / 2
"""radius of the four capsules of a ``cube_shape="capsules"`` cube (m)"""


def cube_collision_geoms(cfg: StackingConfig, i: int) -> list[str]:
    """Names of cube ``i``'s collision geoms: the box, or its four capsules."""
    return [f"cube{i}"] if cfg.cube_shape == "box" else [f"cube{i}_c{k}" for k in range(4)]


def _xml_cube(cfg: StackingConfig, i: int) -> str:
    """Cube ``i``'s body, parked: a 0.1 kg box, or (``cube_shape="capsules"``) the box
    for show (no pairs) and four capsules of radius ``HALF / 2`` that collide: the
    bottom two along x, the top two along y, so that the cube's outline is the box's
    with rounded edges and a cube on a cube touches it at four crossings."""
    head = f"""    <body name="cube{i}" pos="{PARK[0] + 0.2 * i} {PARK[1]} {PARK[2]}">
      <freejoint name="cube{i}"/>"""
    box = _fmt((HALF, HALF, HALF))
    rgba = f"{_fmt(COLORS[i])} 1"
    if cfg.cube_shape == "box":
        return f"""{head}
      <geom name="cube{i}" type="box" size="{box}" mass="0.1" rgba="{rgba}"/>
    </body>"""
    r = CAPSULE_RADIUS
    c, e = HALF - r, HALF - r  # capsule axis offset from the centre, segment half length
    axes = [((-e, y, -c), (e, y, -c)) for y in (-c, c)] + [((x, -e, c), (x, e, c)) for x in (-c, c)]
    caps = "".join(
        f"""
      <geom name="cube{i}_c{k}" type="capsule" size="{r:g}" fromto="{_fmt(a + b)}" group="3"
            rgba="{rgba}"/>"""
        for k, (a, b) in enumerate(axes)
    )
    inertia = 0.1 * (2 * HALF) ** 2 / 6
    return f"""{head}
      <inertial pos="0 0 0" mass="0.1" diaginertia="{inertia:.8g} {inertia:.8g} {inertia:.8g}"/>
      <geom name="cube{i}" type="box" size="{box}" rgba="{rgba}"/>{caps}
    </body>"""


def stacking_xml(cfg: StackingConfig) -> str:
    """The MJCF of the stacking scene for ``cfg`` (``n_cubes`` cubes, one robot).

    Speed choices: every geom has ``contype = conaffinity = 0`` and the only
    collisions are explicit ``<pair>`` entries (cube-table, cube-cube, finger-cube,
    palm-cube, finger-table); the table is a plane (plane-box is the cheapest box
    collider and the plane is never culled); MJX's ``max_geom_pairs`` keeps only the
    closest box-box pairs each step and ``max_contact_points`` the deepest contacts;
    Newton with few iterations, implicitfast (servo damping integrated implicitly),
    eulerdamp off. ``StackingConfig``'s physics fields change these (``PHYSICS.md``). The hand and fingers have gravity compensation so the servos
    hold them without sag.
    """
    n = cfg.n_cubes
    timeconst = max(cfg.solref_timeconst, 2 * cfg.timestep)  # MuJoCo's own floor
    solref = f'solref="{timeconst:g} 1" solimp="{" ".join(f"{v:g}" for v in cfg.solimp)}"'
    cubes = "\n".join(_xml_cube(cfg, i) for i in range(n))
    cf, ff = cfg.cube_friction, cfg.finger_friction
    cc, pc = cfg.cube_condim, cfg.palm_condim
    # condim decides MJX's collision groups and max_geom_pairs caps each group
    # separately: hand-cube pairs (condim 4) never crowd cube-cube pairs (condim 3,
    # a tower's supports) out of the cap; a palm_condim other than 4 gives the palm's
    # pairs a group of their own, apart from the fingers'
    fric = lambda mu: f'friction="{mu} {mu} 0.005 0.0001 0.0001"'  # noqa: E731
    shapes = [cube_collision_geoms(cfg, i) for i in range(n)]
    pairs = [
        f'<pair geom1="table" geom2="{g}" condim="{cc}" {fric(cf)} {solref}/>'
        for i in range(n)
        for g in shapes[i]
    ]
    pairs += [
        f'<pair geom1="{a}" geom2="{b}" condim="{cc}" {fric(cf)} {solref}/>'
        for i, j in itertools.combinations(range(n), 2)
        for a in shapes[i]
        for b in shapes[j]
    ]
    pairs += [
        f'<pair geom1="{f}" geom2="{g}" condim="{pc if f == "palm" else 4}" {fric(ff)} {solref}/>'
        for i in range(n)
        for f in ("finger_l", "finger_r", "palm")
        for g in shapes[i]
    ]
    pairs += [
        f'<pair geom1="table" geom2="{f}" condim="3" {solref}/>' for f in ("finger_l", "finger_r")
    ]
    pairs_xml = "\n    ".join(pairs)
    culling = []
    if cfg.max_geom_pairs > -1:
        culling.append(f'<numeric name="max_geom_pairs" data="{cfg.max_geom_pairs}"/>')
    if cfg.max_contact_points > -1:
        culling.append(f'<numeric name="max_contact_points" data="{cfg.max_contact_points}"/>')
    custom = f"<custom>{''.join(culling)}</custom>" if culling else ""
    robot, robot_act = _xml_arm(cfg) if cfg.variant == "arm" else _xml_gripper(cfg)
    fkp, fkv, ffr = cfg.finger_kp, cfg.finger_kv, cfg.finger_force
    return f"""<mujoco model="stacking">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{cfg.timestep}" iterations="{cfg.solver_iterations}"
          ls_iterations="{cfg.ls_iterations}"
          tolerance="{cfg.tolerance:g}" solver="Newton" integrator="{_INTEGRATORS[cfg.integrator]}"
          cone="{cfg.cone}" impratio="{cfg.impratio:g}">
    <flag eulerdamp="{'enable' if cfg.eulerdamp else 'disable'}"/>
  </option>
  {custom}
  <default>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <light pos="0.4 0 1.5" dir="0 0 -1" directional="true"/>
    <camera name="side" pos="1.3 0 0.6" xyaxes="0 1 0 -0.4 0 0.9"/>
    <geom name="table" type="plane" size="0.6 0.6 0.01" pos="0.4 0 0" rgba="0.6 0.5 0.4 1"/>
    <site name="goal" pos="0.4 0 0.025" size="0.025" rgba="0 0.8 0 0.3"/>
{robot}
{cubes}
  </worldbody>
  <contact>
    {pairs_xml}
  </contact>
  <actuator>
    {robot_act}
    <position name="finger_l" joint="finger_l" kp="{fkp}" kv="{fkv}" forcerange="-{ffr} {ffr}"/>
    <position name="finger_r" joint="finger_r" kp="{fkp}" kv="{fkv}" forcerange="-{ffr} {ffr}"/>
  </actuator>
</mujoco>
"""
