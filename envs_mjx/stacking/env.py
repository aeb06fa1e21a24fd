"""Stacking: cube stacking with a parallel-jaw gripper on MJX (PAIR, Appendix B.1.3).

A gripper pointing down moves in Cartesian space above a table with up to
``n_cubes`` coloured 5 cm cubes. A goal names one cube (one-hot id) and a position
on top of a tower; the robot must build the base of that tower from the other
cubes and leave the named cube there, at rest, with its hand at least 10 cm away.
The scene follows the authors' PyBullet env (``IrisLi17/stacking_env``,
``ArmStack``): table top at z = 0, workspace x in [0.25, 0.6], y in [-0.25, 0.25],
z in [0, 0.4], 5 cm cubes of 0.1 kg, about 12 Hz control.

Robot. The default ``variant="gripper"`` drives the hand's position directly: three
slide joints (x, y, z) carry the hand, position servos pull it toward the
end-effector target, the way the authors' arm follows inverse-kinematics targets.
Two fingers slide on the hand (each 0 to 4 cm from the centre line), each with a
force-limited position servo. ``variant="arm"`` puts the same hand on a 7-joint
Panda-like arm (the Panda's kinematics, simplified inertias, no arm contacts, base
10 cm behind the original's: ``ARM_BASE``) whose joint position servos track the
damped-least-squares IK solution (``dls_ik`` on ``panda_fk``) of the same
end-effector target with the hand pointing down; observation and action spaces are
identical, and the eef euler entries then hold the hand's small tilt.

Action (4-D in ``[-1, 1]``, ``action_bins = 21`` per dimension): ``a[:3] * 0.05`` m
is added to the end-effector target (clipped to the workspace, and to within
``target_lead`` of the hand so a blocked hand cannot wind its target up), and
``(a[3] + 1) / 2 * 0.04`` m is the target opening of each finger.

Observation (as the original; velocities are per control step, i.e. multiplied by
the control period, as the original does):

* robot, 11: eef position 3, eef euler 3 (relative to pointing down: constant 0 in
  the gripper variant), eef linear velocity 3, finger position 1, finger velocity 1;
* per cube slot, 16: position 3, position relative to the eef 3, euler 3 (of the
  cube's orientation reduced by its 24 rotational symmetries), linear velocity 3,
  angular velocity 3 (world frame), is-target flag 1; an absent cube's slot is all
  ``-1``;
* achieved goal ``[target cube position 3, one-hot id n_cubes]``;
* desired goal ``[goal position 3, one-hot id n_cubes]`` (last, as the contract asks).

``goal_size = 3 + n_cubes``. ``Stacking.tokens(obs, n_cubes)`` cuts an observation
into the policy's object tokens (robot token 17 = robot 11 + achieved position +
goal position; cube tokens 16; presence mask); ``state.info['cube_mask']`` holds the
same presence mask.

Tasks (``sample_task(rng, task_params)``; ``task_params`` is the vector of level
probabilities over ``n_to_stack = 1..n_cubes``, what ``pair_jax.curriculum`` emits):
``n_to_stack`` from ``task_params``; ``n_active ~ U{max(min_active, n_to_stack) ..
n_cubes}`` cubes take part (all of them by default, as in the original; the others
are parked far away, cost no contacts and are masked); ``n_base ~ U{0 .. n_active -
n_to_stack}`` of them stand pre-stacked at a random base xy; the rest lie on the
table at random non-overlapping positions; the target is one of the non-base cubes;
the goal is ``(base_xy, 0.025 + 0.05 (n_base + n_to_stack - 1))``. The hand starts
at height 0.15 at a random xy at least 5 cm from the base (and clear of the base
tower). With ``n_to_stack = 1`` and ``n_base > 0`` half the episodes start with the
target in the gripper; with ``n_to_stack > 2`` half start with the target 5-10 cm
from the base (per axis). Which slot plays which role is a random permutation
(``shuffle_ids``): the original always used the lowest ids for the base.

Success: the target cube is within 3 cm of the goal position, the eef is more than
10 cm from the goal, and the cube is at rest. The original decides rest by
simulating 50 more physics steps on a copy of the state (moves < 1 mm);
``rest_check="simulate"`` does exactly that (costing 26 more physics steps per control
step), the default ``"velocity"`` asks that the cube's linear and angular speed
stayed below ``rest_lin_speed`` / ``rest_ang_speed`` throughout the last control
step. The tests show the two agree on resting towers, falling cubes and held cubes;
looking back rather than ahead, the velocity check fires 0-2 control steps later
when a cube comes to rest. ``info['at_rest']`` holds it. Reward 0/1; the episode ends on
success. ``reward(achieved_goal, goal)`` is the position (3 cm) and id part only:
the eef-distance and rest conditions are conditions on the state, outside the goal,
so a relabelled transition's reward is 1 when the named cube was in place.
``success(state, goal)`` is the full success under any goal (each cube's rest flag is
kept in ``info['cube_rest']``); task reduction judges sub-goals and goals by it.
Task reduction's sub-goals (``project_subgoal``) name a present non-base cube and lie
on the table, or on top of the goal's tower when their xy is within
``subgoal_tower_radius`` of the goal's (``subgoal_heights="box"``: anywhere in the box).

Time limit: 100 steps for ``n_to_stack <= 2``, else ``50 n_to_stack``;
``info['time_limit']`` holds the episode's own limit and truncation uses it;
``episode_length`` is the largest (for wrappers that need one number).

Physics settings (``StackingConfig``, ``stacking_xml``), measured on the CPU with MJX
3.17 (scripts not kept; numbers from the tests and the development log):

* 8 ms x 10 substeps, Newton capped at 8 iterations, impratio 3, contact solref
  time constant 2 timesteps (0.016 s), solimp (0.95, 0.99, 0.001), implicitfast,
  eulerdamp off, explicit contact pairs only, ``max_geom_pairs = 8``, no
  ``max_contact_points``. A grasped cube slips 0.4 mm on a fast lift and creeps
  0.45 mm/s; a settled 6-cube tower moves < 0.02 mm in 10 s, a tower with random
  6 mm offsets and yaws 0.2-0.3 mm; the scripted pick-and-place succeeds; random
  play keeps cube-cube penetration under 4 mm (99th percentile < 1 mm).
* Tried: 2 iterations (as the facts file's 4 ms tower) drops grasped cubes and
  collapses towers in this scene, at 4 ms and 8 ms, culling on or off; 4 iterations
  holds aligned towers but lets offset ones collapse (6 suffice at 4 ms, 8 at 8 ms);
  ls_iterations 10 changes nothing. solref 0.02 (MuJoCo's default) lets towers creep
  1 mm in 10 s; impratio 1 doubles grasp slip, 5 or elliptic cones explode;
  MuJoCo's default solimp (0.9, 0.95) doubles grasp slip and offset-tower creep; a
  time constant below 2 timesteps (refsafe off) and a 20-30 N hand did not reduce
  random-play penetration.
* ``max_contact_points = 48`` (a top-k over a whole condim group, planes included)
  dropped a tower's support contacts while a cube was placed on it, and the tower
  imploded; without it no such event was seen. ``max_geom_pairs`` ranks pairs by
  bounding spheres within a collision group, so the large palm and the fingers
  could crowd cube-cube supports out of the cap: hand-cube pairs therefore have
  condim 4 (torsional friction), which makes them a group of their own.
* 4 ms x 20 substeps with 6 iterations is the higher-fidelity alternative: about 1.7x
  the CPU cost (63 vs 109 env steps/s at batch 64), half the random-play
  penetration, 1.4 mm instead of ~6.5 mm of transient finger penetration into a
  cube during fast carries, and far fewer cube-table wedging events (a cube pinched
  by closing fingers and pushed into the table by the hand: up to 2 cm at 8 ms).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace
from typing import Literal

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from envs_mjx.base import GoalEnv, Snapshot, State, local_device

HALF = 0.025
"""half side of a cube (m)"""
ROBOT_DIM = 11
"""robot features in the observation"""
CUBE_DIM = 16
"""features per cube slot in the observation"""
COLORS = (
    (1.0, 0.0, 0.0),
    (1.0, 1.0, 0.0),
    (0.2, 0.8, 0.8),
    (0.8, 0.2, 0.8),
    (0.1, 0.1, 0.1),
    (0.0, 0.0, 1.0),
    (0.5, 0.2, 0.0),
    (0.2, 0.7, 0.2),
)
"""cube colours by id (the original's palette, then green)"""


# --------------------------------------------------------------------- config
@dataclass(frozen=True)
class StackingConfig:
    """Stacking parameters (defaults follow the authors' code unless noted)."""

    n_cubes: int = 6
    """cube slots (observation size, number of curriculum levels)"""
    variant: Literal["gripper", "arm"] = "gripper"
    """'gripper' (Cartesian hand on slide joints) or 'arm' (7-joint arm + IK)"""
    min_active: int | None = None
    """fewest cubes taking part in an episode (None: all n_cubes, as the original)"""
    shuffle_ids: bool = True
    """assign cube ids to roles (base, free, parked) by a random permutation"""

    # physics (see the module docstring's "Physics settings" for what was tried)
    timestep: float = 0.008
    """physics step (s); the original is 1/240"""
    substeps: int = 10
    """physics steps per control step (8 ms x 10 = 80 ms, 12.5 Hz; original 83 ms)"""
    solver_iterations: int = 8
    """cap on Newton iterations per physics step (4 lets offset towers collapse)"""
    ls_iterations: int = 4
    """line-search iterations per Newton iteration (10 changed nothing)"""
    max_geom_pairs: int = 8
    """MJX culling: pairs kept per collision group (cube-cube, hand-cube) (-1: all)"""
    max_contact_points: int = -1
    """MJX culling: deepest contacts kept per condim group; 48 dropped towers' supports (-1: all)"""
    cube_friction: float = 0.8
    """sliding friction of cube-cube and cube-table contacts"""
    finger_friction: float = 1.0
    """sliding friction of finger-cube and palm-cube contacts"""
    solref_timeconst: float = 0.01
    """contact time constant (s), raised to 2 timesteps (0.016 at 8 ms); 0.02 creeps"""
    solimp: tuple[float, float, float] = (0.95, 0.99, 0.001)
    """contact impedance (dmin, dmax, width); MuJoCo's (0.9, 0.95) doubles slip and creep"""
    impratio: float = 3.0
    """friction-to-normal impedance ratio: 3 halves grasp slip and tower creep; 5 explodes"""

    # robot
    hand_kp: float = 4000.0
    """hand position servo stiffness (N/m) per Cartesian axis"""
    hand_kv: float = 130.0
    """hand position servo damping (N s/m)"""
    hand_force: float = 60.0
    """hand servo force limit (N) per axis"""
    finger_kp: float = 400.0
    """finger position servo stiffness (N/m)"""
    finger_kv: float = 12.0
    """finger position servo damping (N s/m)"""
    finger_force: float = 10.0
    """finger servo force limit (N), as the original's Panda fingers"""

    # action
    action_bins: int = 21
    """bins per action dimension (bin k of 21 -> k / 10 - 1)"""
    eef_step: float = 0.05
    """end-effector target displacement (m) per control step for action +-1"""
    finger_max: float = 0.04
    """largest finger target (m from the centre line) for action +1"""
    target_lead: float = 0.1
    """largest distance (m) the eef target may lead the measured eef"""

    # tasks
    eef_height: float = 0.15
    """initial eef height (m)"""
    eef_base_min_dist: float = 0.05
    """least initial xy distance (m) of the eef from the base"""
    in_gripper_prob: float = 0.5
    """P(target starts in the gripper | n_to_stack = 1, n_base > 0)"""
    near_base_prob: float = 0.5
    """P(target starts 5-10 cm from the base | n_to_stack > 2)"""
    near_base_range: tuple[float, float] = (0.05, 0.1)
    """per-axis offset range (m) of a near-base target"""
    placement_candidates: int = 32
    """candidate positions drawn per cube when placing cubes without overlap"""
    placement_margin: float = 0.002
    """extra gap (m) between cubes placed on the table"""

    # success and horizon
    goal_threshold: float = 0.03
    """target-goal distance (m) under which the cube is in place"""
    eef_clearance: float = 0.1
    """the eef must be farther than this (m) from the goal for success"""
    rest_check: Literal["velocity", "simulate"] = "velocity"
    """'velocity' (speeds over the last control step) or 'simulate' (the original)"""
    rest_lin_speed: float = 0.005
    """'velocity': largest linear speed (m/s) of a cube at rest"""
    rest_ang_speed: float = 0.1
    """'velocity': largest angular speed (rad/s) of a cube at rest"""
    rest_sim_time: float = 50 / 240
    """'simulate': simulated look-ahead (s), the original's 50 steps of 1/240 s"""
    rest_sim_tol: float = 1e-3
    """'simulate': largest displacement (m) over the look-ahead"""
    horizon_short: int = 100
    """time limit (steps) for n_to_stack <= 2"""
    horizon_per_cube: int = 50
    """time limit per cube to stack (steps) for n_to_stack > 2"""

    # task reduction's sub-goal space
    subgoal_heights: Literal["placeable", "box"] = "placeable"
    """'placeable': a sub-goal lies on the table or on top of the goal's tower (the
    authors'); 'box': any height in the box, the cube may float"""
    subgoal_tower_radius: float = 0.05
    """'placeable': sub-goals with xy this close (m) to the goal's go on its tower"""

    # arm variant
    ik_damping: float = 0.05
    """'arm': damping (lambda) of the damped-least-squares IK"""
    ik_iterations: int = 3
    """'arm': IK iterations per control step, warm-started at the last joint targets"""
    ik_reset_iterations: int = 60
    """'arm': IK iterations from the home posture at reset"""
    arm_kp: float = 1500.0
    """'arm': joint position servo stiffness (N m/rad)"""
    arm_kv: float = 150.0
    """'arm': joint position servo damping (N m s/rad)"""
    arm_force: float = 87.0
    """'arm': joint torque limit (N m), the Panda's"""
    arm_armature: float = 0.5
    """'arm': reflected rotor inertia per joint (kg m^2), keeps the servos stable at 8 ms"""
    arm_damping: float = 1.0
    """'arm': joint viscous damping (N m s/rad)"""


# ----------------------------------------------------------------------- scene
WORKSPACE_LOW = (0.25, -0.25, 0.0)
"""lower corner of the end-effector workspace (m)"""
WORKSPACE_HIGH = (0.6, 0.25, 0.4)
"""upper corner of the end-effector workspace (m)"""

FINGER_HALF = (0.01, 0.006, 0.025)
"""finger pad half sizes (x, thickness y, length z) (m)"""
FINGER_Z = 0.015
"""finger pad centre height above the eef point (m): tips 1 cm below it"""
PALM_HALF = (0.02, 0.06, 0.01)
"""palm half sizes (m)"""
PALM_Z = 0.05
"""palm centre height above the eef point (m)"""
PARK = (10.0, 10.0, 5.0)
"""where absent cubes are parked (slot i at x + 0.2 i): nothing is near it"""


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


# ----------------------------------------------------------------- arm variant
PANDA_DH = (
    # (a_{i-1}, d_i, alpha_{i-1}) of the Franka Panda, modified DH (Craig)
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
)
"""Panda joint frames: joint i turns about z of the frame Rx(alpha) Tx(a) Tz(d) of i-1"""
PANDA_FLANGE = 0.107
"""flange offset along joint 7's z axis (m)"""
PANDA_LIMITS = (
    (-2.8973, 2.8973),
    (-1.7628, 1.7628),
    (-2.8973, 2.8973),
    (-3.0718, -0.0698),
    (-2.8973, 2.8973),
    (-0.0175, 3.7525),
    (-2.8973, 2.8973),
)
"""Panda joint ranges (rad)"""
PANDA_HOME = (0.0, -0.3, 0.0, -2.2, 0.0, 2.0, math.pi / 4)
"""IK seed: elbow up, hand pointing down over the table"""
HAND_DROP = PALM_Z + PALM_HALF[2]
"""distance from the flange to the eef point (the palm's top sits on the flange)"""
ARM_BASE = (-0.1, 0.0, 0.0)
"""the arm's base (m): 10 cm behind the original's, so that the hand reaches the whole
workspace pointing down (its eef point hangs 6 cm lower under the flange than the
Panda hand's); at the origin, targets near x = 0.25 need postures DLS from the home
seed does not find"""


def _rot_x(alpha: float) -> np.ndarray:
    c, s = math.cos(alpha), math.sin(alpha)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _panda_links() -> list[tuple[np.ndarray, np.ndarray]]:
    """Fixed (rotation, translation) of each joint frame in its parent's (turned) frame."""
    return [
        (_rot_x(alpha), np.array([a, -d * math.sin(alpha), d * math.cos(alpha)]))
        for a, d, alpha in PANDA_DH
    ]


# the hand frame in the flange frame: turned upside down (hand z up while the flange
# z points down) and by 45 deg about z, so that at the Panda's ready posture the hand
# frame is the world frame (fingers open along y, as in the gripper variant); the
# eef point is HAND_DROP below the flange
_HAND_R = _rot_x(math.pi) @ np.array(
    [
        [math.cos(math.pi / 4), -math.sin(math.pi / 4), 0],
        [math.sin(math.pi / 4), math.cos(math.pi / 4), 0],
        [0, 0, 1],
    ]
)
_HAND_T = np.array([0.0, 0.0, PANDA_FLANGE + HAND_DROP])


def panda_fk(q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Eef position ``[3]`` and hand rotation ``[3, 3]`` (world) of joint angles ``q [7]``.

    The same kinematic chain as the arm's MJCF (``_xml_arm``), base at ``ARM_BASE``.
    """
    rot, pos = jnp.eye(3), jnp.asarray(ARM_BASE, jnp.float32)
    for (r_fix, t_fix), qi in zip(_panda_links(), q, strict=True):
        pos = pos + rot @ jnp.asarray(t_fix, jnp.float32)
        c, s = jnp.cos(qi), jnp.sin(qi)
        rz = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        rot = rot @ jnp.asarray(r_fix, jnp.float32) @ rz
    pos = pos + rot @ jnp.asarray(_HAND_T, jnp.float32)
    return pos, rot @ jnp.asarray(_HAND_R, jnp.float32)


def _pose_error(q: jax.Array, target: jax.Array, target_rot: jax.Array) -> jax.Array:
    """Position error and rotation error (0.5 sum of column cross products), ``[6]``."""
    pos, rot = panda_fk(q)
    rot_err = 0.5 * jnp.sum(jnp.cross(rot.T, target_rot.T), axis=0)
    return jnp.concatenate([target - pos, rot_err])


def dls_ik(
    q: jax.Array, target: jax.Array, target_rot: jax.Array, iterations: int, damping: float
) -> jax.Array:
    """Damped-least-squares IK: ``iterations`` steps ``dq = J^T (J J^T + l^2 I)^-1 e``
    from ``q``, clipped to the joint limits."""
    lo, hi = (jnp.asarray(v, jnp.float32) for v in zip(*PANDA_LIMITS, strict=True))

    def one(_, qq):
        err = _pose_error(qq, target, target_rot)
        jac = -jax.jacfwd(_pose_error)(qq, target, target_rot)  # d(pose)/dq
        dq = jac.T @ jnp.linalg.solve(jac @ jac.T + damping**2 * jnp.eye(6), err)
        return jnp.clip(qq + dq, lo, hi)

    return jax.lax.fori_loop(0, iterations, one, q)


def _fmt(values) -> str:
    """Numbers as an MJCF attribute value."""
    return " ".join(f"{float(v):.8g}" for v in values)


def _xml_arm(cfg: StackingConfig) -> tuple[str, str]:
    """Robot bodies and actuators of the 7-joint arm carrying the hand (no arm contacts)."""
    links = _panda_links()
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
    mujoco.mju_mat2Quat(hand_quat, _HAND_R.ravel())
    pos = f'pos="{_fmt(_HAND_T)}" quat="{_fmt(hand_quat)}"'
    body += _xml_hand(cfg, "", pos) + close
    act = "\n    ".join(
        f'<position name="j{i}" joint="j{i}" kp="{cfg.arm_kp}" kv="{cfg.arm_kv}" '
        f'forcerange="-{cfg.arm_force} {cfg.arm_force}"/>'
        for i in range(1, 8)
    )
    return body, act


def stacking_xml(cfg: StackingConfig) -> str:
    """The MJCF of the stacking scene for ``cfg`` (``n_cubes`` cubes, one robot).

    Speed choices: every geom has ``contype = conaffinity = 0`` and the only
    collisions are explicit ``<pair>`` entries (cube-table, cube-cube, finger-cube,
    palm-cube, finger-table); the table is a plane (plane-box is the cheapest box
    collider and the plane is never culled); MJX's ``max_geom_pairs`` keeps only the
    closest box-box pairs each step and ``max_contact_points`` the deepest contacts;
    Newton with few iterations, implicitfast (servo damping integrated implicitly),
    eulerdamp off. The hand and fingers have gravity compensation so the servos
    hold them without sag.
    """
    n = cfg.n_cubes
    timeconst = max(cfg.solref_timeconst, 2 * cfg.timestep)  # MuJoCo's own floor
    solref = f'solref="{timeconst:g} 1" solimp="{" ".join(f"{v:g}" for v in cfg.solimp)}"'
    box = _fmt((HALF, HALF, HALF))
    cubes = "\n".join(
        f"""    <body name="cube{i}" pos="{PARK[0] + 0.2 * i} {PARK[1]} {PARK[2]}">
      <freejoint name="cube{i}"/>
      <geom name="cube{i}" type="box" size="{box}" mass="0.1" rgba="{_fmt(COLORS[i])} 1"/>
    </body>"""
        for i in range(n)
    )
    cf, ff = cfg.cube_friction, cfg.finger_friction
    # condim decides MJX's collision groups and max_geom_pairs caps each group
    # separately: hand-cube pairs (condim 4) never crowd cube-cube pairs (condim 3,
    # a tower's supports) out of the cap
    fric = lambda mu: f'friction="{mu} {mu} 0.005 0.0001 0.0001"'  # noqa: E731
    pairs = [
        f'<pair geom1="table" geom2="cube{i}" condim="3" {fric(cf)} {solref}/>' for i in range(n)
    ]
    pairs += [
        f'<pair geom1="cube{i}" geom2="cube{j}" condim="3" {fric(cf)} {solref}/>'
        for i, j in itertools.combinations(range(n), 2)
    ]
    pairs += [
        f'<pair geom1="{f}" geom2="cube{i}" condim="4" {fric(ff)} {solref}/>'
        for i in range(n)
        for f in ("finger_l", "finger_r", "palm")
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
          solver="Newton" integrator="implicitfast" cone="pyramidal" impratio="{cfg.impratio:g}">
    <flag eulerdamp="disable"/>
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


# ------------------------------------------------------------------ rotations
def _cube_symmetries() -> np.ndarray:
    """The 24 rotations mapping a cube onto itself, as unit quaternions ``[24, 4]``."""
    quats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            mat = np.zeros((3, 3))
            mat[np.arange(3), perm] = signs
            if np.linalg.det(mat) > 0:
                q = np.zeros(4)
                mujoco.mju_mat2Quat(q, mat.ravel())
                quats.append(q)
    return np.asarray(quats, np.float32)


CUBE_SYMMETRIES = _cube_symmetries()
"""the cube's rotational symmetry group (w, x, y, z quaternions)"""


def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product of (w, x, y, z) quaternions, broadcasting."""
    aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_rotate(q: jax.Array, v: jax.Array) -> jax.Array:
    """Rotates vectors ``v [..., 3]`` by unit quaternions ``q [..., 4]``."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def quat_to_euler(q: jax.Array) -> jax.Array:
    """Roll, pitch, yaw (PyBullet's ``getEulerFromQuaternion`` convention)."""
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    roll = jnp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = jnp.arcsin(jnp.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return jnp.stack([roll, pitch, yaw], axis=-1)


def canonical_cube_quat(q: jax.Array) -> jax.Array:
    """The cube orientation closest to the identity among its 24 symmetric twins.

    ``q s`` for every symmetry ``s`` (a symmetry relabels the cube's own axes, so it
    multiplies on the body side), keeping the one with the largest ``|w|``, sign
    fixed to ``w >= 0``. The original does the same with the symmetry on the world
    side, which agrees for cubes that stand upright.
    """
    twins = quat_mul(q[..., None, :], jnp.asarray(CUBE_SYMMETRIES))
    best = jnp.argmax(jnp.abs(twins[..., 0]), axis=-1)
    pick = jnp.take_along_axis(twins, best[..., None, None], axis=-2)[..., 0, :]
    return pick * jnp.where(pick[..., :1] < 0, -1.0, 1.0)


# ----------------------------------------------------------------------- tasks
def time_limit(n_to_stack: jax.Array, cfg: StackingConfig) -> jax.Array:
    """The episode's own time limit: 100 for ``n_to_stack <= 2``, else 50 per cube."""
    n = jnp.asarray(n_to_stack, jnp.int32)
    return jnp.where(n <= 2, cfg.horizon_short, cfg.horizon_per_cube * n).astype(jnp.int32)


def tower_height(level: jax.Array) -> jax.Array:
    """Centre height of the cube at tower level ``level`` (0 = on the table)."""
    return HALF + 2 * HALF * jnp.asarray(level, jnp.float32)


@struct.dataclass
class Layout:
    """An initial scene, from which ``Stacking.compose`` makes ``(start, goal)``.

    Attributes:
      eef: initial end-effector position ``[3]``.
      finger: initial finger position (m from the centre line) ``[]``.
      cube_pos: cube centres ``[n, 3]`` (ignored for absent cubes).
      cube_mask: 1 for cubes taking part ``[n]``.
      base_mask: 1 for cubes of the pre-built base tower ``[n]``.
      target: id of the cube to place ``[]`` (int32).
      n_to_stack: cubes still to stack, target included ``[]`` (int32).
      base_xy: xy of the tower (and the goal) ``[2]``.
    """

    eef: jax.Array
    finger: jax.Array
    cube_pos: jax.Array
    cube_mask: jax.Array
    base_mask: jax.Array
    target: jax.Array
    n_to_stack: jax.Array
    base_xy: jax.Array


def _first_valid(candidates: jax.Array, valid: jax.Array) -> jax.Array:
    """The first candidate whose ``valid`` flag is set (the first one if none is)."""
    return candidates[jnp.argmax(valid)]


def _overlaps(a: jax.Array, b: jax.Array, gap: float) -> jax.Array:
    """Whether upright cubes centred at xy ``a [..., 2]`` and ``b [..., 2]`` overlap."""
    return jnp.all(jnp.abs(a - b) < 2 * HALF + gap, axis=-1)


def _uniform_xy(rng: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    lo = jnp.asarray(WORKSPACE_LOW[:2])
    hi = jnp.asarray(WORKSPACE_HIGH[:2])
    return jax.random.uniform(rng, shape + (2,), minval=lo, maxval=hi)


def _in_workspace_xy(xy: jax.Array) -> jax.Array:
    lo = jnp.asarray(WORKSPACE_LOW[:2])
    hi = jnp.asarray(WORKSPACE_HIGH[:2])
    return jnp.all((xy >= lo) & (xy <= hi), axis=-1)


def place_on_table(
    rng: jax.Array, base_xy: jax.Array, near_base: jax.Array, cfg: StackingConfig
) -> jax.Array:
    """Table positions ``[n + 1, 2]``: the base xy, then ``n`` non-overlapping cubes.

    Sequential placement with a fixed number of candidates per cube (static
    shapes, no rejection loop): cube ``j`` takes the first of
    ``placement_candidates`` uniform draws that overlaps none of the base and the
    cubes before it. With 7 footprints on the 0.35 x 0.5 m workspace a candidate is
    rejected with probability < 0.35, so all fail with probability < 1e-14. Slot 1
    is drawn 5-10 cm (per axis, random sign) from the base when ``near_base``.
    """
    n, k = cfg.n_cubes, cfg.placement_candidates
    keys = jax.random.split(rng, n + 2)
    placed = [base_xy]
    lo, hi = cfg.near_base_range
    for j in range(1, n + 1):
        cand = _uniform_xy(keys[j], (k,))
        if j == 1:
            k_off, k_sign = jax.random.split(keys[n + 1])
            off = jax.random.uniform(k_off, (k, 2), minval=lo, maxval=hi)
            sign = jnp.where(jax.random.bernoulli(k_sign, 0.5, (k, 2)), 1.0, -1.0)
            cand = jnp.where(near_base, base_xy + off * sign, cand)
        prev = jnp.stack(placed)
        free = ~jnp.any(_overlaps(cand[:, None], prev[None], cfg.placement_margin), axis=1)
        placed.append(_first_valid(cand, free & _in_workspace_xy(cand)))
    return jnp.stack(placed)


def _eef_start(
    rng: jax.Array, base_xy: jax.Array, n_base: jax.Array, holding: jax.Array, cfg: StackingConfig
) -> jax.Array:
    """Initial eef position: height ``eef_height``, xy uniform, away from the tower.

    At least ``eef_base_min_dist`` from the base xy (the original), and, where the
    tower reaches the gripper's height, with the gripper's footprint (a held cube
    included) clear of the tower, so that no episode starts interpenetrating.
    """
    xy = _uniform_xy(rng, (cfg.placement_candidates,))
    top = 2 * HALF * n_base.astype(jnp.float32)
    bottom = cfg.eef_height - jnp.where(holding, HALF, FINGER_Z - FINGER_HALF[2])
    hx = jnp.where(holding, HALF, PALM_HALF[0])
    d = jnp.abs(xy - base_xy)
    clash = (
        (top > bottom - 0.005)
        & (d[:, 0] < hx + HALF + 0.005)
        & (d[:, 1] < PALM_HALF[1] + HALF + 0.005)
    )
    far = jnp.linalg.norm(xy - base_xy, axis=-1) >= cfg.eef_base_min_dist
    return jnp.append(_first_valid(xy, far & ~clash), cfg.eef_height)


def sample_layout(rng: jax.Array, level_probs: jax.Array, cfg: StackingConfig) -> Layout:
    """Draws an initial scene as the authors' ``ArmStack`` reset does (module docstring)."""
    n = cfg.n_cubes
    ks = jax.random.split(rng, 10)
    logits = jnp.log(jnp.asarray(level_probs, jnp.float32))
    n_to_stack = jax.random.categorical(ks[0], logits).astype(jnp.int32) + 1
    min_active = n if cfg.min_active is None else cfg.min_active
    n_active = jax.random.randint(ks[1], (), jnp.maximum(min_active, n_to_stack), n + 1)
    n_base = jax.random.randint(ks[2], (), 0, n_active - n_to_stack + 1)
    n_free = n_active - n_base
    target_free = jax.random.randint(ks[3], (), 0, n_free)  # target among the free cubes
    role = jax.random.permutation(ks[4], n) if cfg.shuffle_ids else jnp.arange(n)

    base_xy = _uniform_xy(ks[5], ())
    near = (n_to_stack > 2) & jax.random.bernoulli(ks[6], cfg.near_base_prob)
    table = place_on_table(ks[7], base_xy, near, cfg)  # slot 1 = the target's
    holding = (n_to_stack == 1) & (n_base > 0) & jax.random.bernoulli(ks[8], cfg.in_gripper_prob)
    eef = _eef_start(ks[9], base_xy, n_base, holding, cfg)

    free_idx = role - n_base
    is_base = role < n_base
    is_active = role < n_active
    is_target = is_active & ~is_base & (free_idx == target_free)
    slot = jnp.where(is_target, 1, 2 + free_idx - (free_idx > target_free))
    slot = jnp.clip(slot, 0, n)
    on_table = jnp.concatenate([table[slot], jnp.full((n, 1), HALF)], axis=-1)
    in_tower = jnp.concatenate(
        [jnp.broadcast_to(base_xy, (n, 2)), tower_height(role)[:, None]], axis=-1
    )
    pos = jnp.where(is_base[:, None], in_tower, on_table)
    pos = jnp.where((is_target & holding)[:, None], eef, pos)
    pos = jnp.where(is_active[:, None], pos, jnp.asarray(PARK))
    return Layout(
        eef=eef,
        finger=jnp.where(holding, HALF, 0.0),
        cube_pos=pos,
        cube_mask=is_active.astype(jnp.float32),
        base_mask=is_base.astype(jnp.float32),
        target=jnp.argmax(is_target).astype(jnp.int32),
        n_to_stack=n_to_stack,
        base_xy=base_xy,
    )


# ------------------------------------------------------------------------- env
class Stacking(GoalEnv):
    """Cube stacking; see the module docstring."""

    name = "stacking"

    def __init__(self, config: StackingConfig | None = None, **overrides):
        config = config or StackingConfig()
        if overrides:
            config = replace(config, **overrides)
        _validate(config)
        self.config = config
        n = config.n_cubes
        self.n_cubes = n
        self.goal_size = 3 + n
        self.start_size = 5 + 5 * n
        self.action_bins = config.action_bins
        self.success_threshold = config.goal_threshold
        self.episode_length = int(time_limit(n, config))
        self.xml = stacking_xml(config)
        self.mj_model = mujoco.MjModel.from_xml_string(self.xml)
        self.sys = mjx.put_model(self.mj_model, impl="jax", device=local_device())
        self._data0 = mjx.make_data(self.sys, impl="jax", device=local_device())
        self._arm = config.variant == "arm"
        # robot joints come first: (hand x, y, z | arm joints 1-7), finger l, finger r
        self._finger = 7 if self._arm else 3
        self._robot_nq = self._robot_nv = self._finger + 2
        park = np.zeros((n, 7), np.float32)
        park[:, :3] = np.asarray(PARK) + np.outer(np.arange(n), [0.2, 0.0, 0.0])
        park[:, 3] = 1.0
        self._park = jnp.asarray(park)
        self._rest_sim_steps = max(1, math.ceil(config.rest_sim_time / config.timestep))
        self.tasks = {"stack_all": self._stack_all_task()}

    # -------------------------------------------------------------- sizes
    @property
    def action_size(self) -> int:
        return 4

    @property
    def dt(self) -> float:
        """Seconds of simulated time per control step."""
        return float(self.config.timestep * self.config.substeps)

    @property
    def observation_size(self) -> int:
        return ROBOT_DIM + CUBE_DIM * self.n_cubes + 2 * self.goal_size

    # -------------------------------------------------------------- tasks
    def default_task_params(self) -> jax.Array:
        """Level probabilities over ``n_to_stack = 1..n_cubes``: uniform.

        Training passes the curriculum's probabilities instead.
        """
        return jnp.full((self.n_cubes,), 1.0 / self.n_cubes, jnp.float32)

    def sample_task(self, rng, task_params=None):
        probs = self.default_task_params() if task_params is None else task_params
        return self.compose(sample_layout(rng, probs, self.config))

    def compose(self, layout: Layout) -> tuple[jax.Array, jax.Array]:
        """``(start, goal)`` of a layout; the goal tops the base tower by ``n_to_stack``.

        ``start = [eef 3, finger 1, cube_pos 3n, cube_mask n, base_mask n,
        n_to_stack 1]``; ``goal = [base_xy, height, one-hot target]``.
        """
        n_base = jnp.sum(layout.base_mask).astype(jnp.int32)
        height = tower_height(n_base + layout.n_to_stack - 1)
        goal = jnp.concatenate(
            [layout.base_xy, height[None], jax.nn.one_hot(layout.target, self.n_cubes)]
        )
        start = jnp.concatenate(
            [
                layout.eef,
                jnp.reshape(layout.finger, (1,)),
                jnp.reshape(layout.cube_pos, (-1,)),
                layout.cube_mask,
                layout.base_mask,
                jnp.reshape(layout.n_to_stack, (1,)).astype(jnp.float32),
            ]
        ).astype(jnp.float32)
        return start, goal.astype(jnp.float32)

    def _parse_start(self, start: jax.Array) -> dict:
        n = self.n_cubes
        return {
            "eef": start[:3],
            "finger": start[3],
            "cube_pos": start[4 : 4 + 3 * n].reshape(n, 3),
            "cube_mask": start[4 + 3 * n : 4 + 4 * n],
            "base_mask": start[4 + 4 * n : 4 + 5 * n],
            "n_to_stack": jnp.round(start[4 + 5 * n]).astype(jnp.int32),
        }

    def reset_task(self, rng, start, goal):
        del rng  # the task fully determines the initial state
        s = self._parse_start(jnp.asarray(start, jnp.float32))
        mask = s["cube_mask"]
        cubes = jnp.concatenate(
            [s["cube_pos"], jnp.tile(jnp.array([1.0, 0, 0, 0]), (self.n_cubes, 1))], -1
        )
        cubes = jnp.where(mask[:, None] > 0.5, cubes, self._park)
        finger = s["finger"]
        finger_ctrl = jnp.maximum(finger - 0.005, 0.0)  # a held cube stays squeezed
        if self._arm:
            home = jnp.asarray(PANDA_HOME, jnp.float32)
            joints = dls_ik(
                home, s["eef"], jnp.eye(3), self.config.ik_reset_iterations, self.config.ik_damping
            )
        else:
            joints = s["eef"]
        qpos = jnp.concatenate([joints, jnp.stack([finger, finger]), cubes.ravel()])
        ctrl = jnp.concatenate([joints, jnp.stack([finger_ctrl, finger_ctrl])])
        extra = {
            "ctrl": ctrl,
            "eef_target": s["eef"],
            "qacc_warmstart": jnp.zeros(self.sys.nv),
            "cube_mask": mask,
            "base_mask": s["base_mask"],
            "n_to_stack": s["n_to_stack"],
        }
        return self._start(qpos, jnp.zeros(self.sys.nv), extra, goal)

    def _start(self, qpos, qvel, extra: dict, goal) -> State:
        goal = jnp.asarray(goal, jnp.float32)
        data = self._data0.replace(
            qpos=qpos, qvel=qvel, ctrl=extra["ctrl"], qacc_warmstart=extra["qacc_warmstart"]
        )
        obs = self._obs(data, goal, extra["cube_mask"])
        state = self.initial_state(data, obs, goal, self.achieved_goal(obs))
        # at rest at the start: the cubes' speeds (a reset's are 0), as the velocity test
        v = qvel[self._robot_nv :].reshape(self.n_cubes, 6)
        cube_rest = (
            (jnp.linalg.norm(v[:, :3], axis=-1) < self.config.rest_lin_speed)
            & (jnp.linalg.norm(v[:, 3:], axis=-1) < self.config.rest_ang_speed)
        ).astype(jnp.float32)
        info = {
            **state.info,
            "cube_mask": extra["cube_mask"],
            "base_mask": extra["base_mask"],
            "n_to_stack": extra["n_to_stack"],
            "time_limit": time_limit(extra["n_to_stack"], self.config),
            "eef_target": extra["eef_target"],
            "at_rest": cube_rest[self.goal_id(goal)],
            "cube_rest": cube_rest,
        }
        return state.replace(info=info)

    def _stack_all_task(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """The hardest task: all cubes on the table, to be stacked at (0.45, 0)."""
        n = self.n_cubes
        base = np.array([0.45, 0.0])
        grid = [np.array([x, y]) for y in (-0.18, 0.18, -0.06, 0.06) for x in (0.3, 0.42, 0.54)]
        spots = [g for g in grid if np.max(np.abs(g - base)) > 0.06][:n]
        layout = Layout(
            eef=jnp.array([0.3, 0.0, self.config.eef_height]),
            finger=jnp.zeros(()),
            cube_pos=jnp.asarray([[x, y, HALF] for x, y in spots], jnp.float32),
            cube_mask=jnp.ones(n),
            base_mask=jnp.zeros(n),
            target=jnp.asarray(n - 1, jnp.int32),
            n_to_stack=jnp.asarray(n, jnp.int32),
            base_xy=jnp.asarray(base, jnp.float32),
        )
        start, goal = self.compose(layout)
        return tuple(np.asarray(start).tolist()), tuple(np.asarray(goal).tolist())

    # ---------------------------------------------------------------- step
    def step(self, state: State, action: jax.Array) -> State:
        cfg = self.config
        data = state.pipeline_state
        ctrl, eef_target = self._control(
            data, state.info["eef_target"], jnp.clip(action, -1.0, 1.0)
        )
        data = data.replace(ctrl=ctrl)
        state = state.replace(info={**state.info, "eef_target": eef_target})
        target = self.goal_id(state.info["goal"])

        def substep(_, carry):
            d, lin, ang = carry
            d = mjx.step(self.sys, d)
            v = d.qvel[self._robot_nv :].reshape(self.n_cubes, 6)
            return (
                d,
                jnp.maximum(lin, jnp.linalg.norm(v[:, :3], axis=-1)),
                jnp.maximum(ang, jnp.linalg.norm(v[:, 3:], axis=-1)),
            )

        zero = jnp.zeros((self.n_cubes,), jnp.float32)
        data, lin, ang = jax.lax.fori_loop(0, cfg.substeps, substep, (data, zero, zero))
        data = self._park_absent(data, state.info["cube_mask"])
        obs = self._obs(data, state.info["goal"], state.info["cube_mask"])
        achieved = self.achieved_goal(obs)
        if cfg.rest_check == "simulate":
            cube_rest = self.rests_by_simulation_all(data)
        else:
            cube_rest = (lin < cfg.rest_lin_speed) & (ang < cfg.rest_ang_speed)
        cube_rest = cube_rest.astype(jnp.float32)
        return self.finish_step(state, data, obs, achieved, at_rest=cube_rest[target],
                                cube_rest=cube_rest)

    def _control(self, data: mjx.Data, eef_target: jax.Array, action: jax.Array):
        """Actuator targets and the new eef target (moved, kept near the eef, clipped).

        The gripper's hand servos take the eef target itself; the arm's joint servos
        take its damped-least-squares IK solution (hand pointing down), warm-started
        at the previous joint targets.
        """
        cfg = self.config
        eef = self.robot_state(data)[0]
        target = eef_target + action[:3] * cfg.eef_step
        target = jnp.clip(target, eef - cfg.target_lead, eef + cfg.target_lead)
        target = jnp.clip(target, jnp.asarray(WORKSPACE_LOW), jnp.asarray(WORKSPACE_HIGH))
        finger = (action[3] + 1.0) / 2.0 * cfg.finger_max
        if self._arm:
            joints = dls_ik(data.ctrl[:7], target, jnp.eye(3), cfg.ik_iterations, cfg.ik_damping)
        else:
            joints = target
        return jnp.concatenate([joints, jnp.stack([finger, finger])]), target

    def robot_state(self, data: mjx.Data) -> tuple[jax.Array, ...]:
        """``(eef position, eef euler, eef velocity, finger position, finger velocity)``.

        The gripper's hand joints are the eef position; the arm's come from its
        forward kinematics (exact at the current ``qpos``, unlike MJX's site
        positions, which are those of the last substep's start).
        """
        f = self._finger
        if self._arm:
            q, dq = data.qpos[:7], data.qvel[:7]
            (eef, rot), (vel, _) = jax.jvp(panda_fk, (q,), (dq,))
            euler = jnp.stack(
                [
                    jnp.arctan2(rot[2, 1], rot[2, 2]),
                    jnp.arcsin(jnp.clip(-rot[2, 0], -1, 1)),
                    jnp.arctan2(rot[1, 0], rot[0, 0]),
                ]
            )
        else:
            eef, vel, euler = data.qpos[:3], data.qvel[:3], jnp.zeros(3)
        return eef, euler, vel, data.qpos[f], data.qvel[f]

    def _park_absent(self, data: mjx.Data, cube_mask: jax.Array) -> mjx.Data:
        """Puts absent cubes back at their parking spots, at rest (they fall meanwhile)."""
        r, n = self._robot_nq, self.n_cubes
        cubes = jnp.where(cube_mask[:, None] > 0.5, data.qpos[r:].reshape(n, 7), self._park)
        vel = data.qvel[self._robot_nv :].reshape(n, 6) * cube_mask[:, None]
        return data.replace(
            qpos=data.qpos.at[r:].set(cubes.ravel()),
            qvel=data.qvel.at[self._robot_nv :].set(vel.ravel()),
        )

    def rests_by_simulation(self, data: mjx.Data, target: jax.Array) -> jax.Array:
        """The original's rest test: the target moves < ``rest_sim_tol`` over the look-ahead.

        Simulates ``rest_sim_time`` further on a copy of ``data`` with the same
        controls and compares the target cube's position.
        """
        return self.rests_by_simulation_all(data)[target]

    def rests_by_simulation_all(self, data: mjx.Data) -> jax.Array:
        """``rests_by_simulation`` for every cube at once (one look-ahead), ``[n]`` bool."""

        def pos(d):
            return d.qpos[self._robot_nq :].reshape(self.n_cubes, 7)[:, :3]

        future = jax.lax.fori_loop(
            0, self._rest_sim_steps, lambda _, d: mjx.step(self.sys, d), data
        )
        return jnp.linalg.norm(pos(future) - pos(data), axis=-1) < self.config.rest_sim_tol

    def _success(self, obs: jax.Array, goal: jax.Array, rest: jax.Array) -> jax.Array:
        """In place (position and id), eef clear of the goal and at rest (float 0/1).

        ``obs`` must be seen under ``goal`` (its achieved goal names the goal's cube).
        """
        in_place = self.reward(self.achieved_goal(obs), goal)
        eef_clear = (jnp.linalg.norm(obs[:3] - goal[:3]) > self.config.eef_clearance).astype(
            jnp.float32
        )
        return in_place * eef_clear * rest

    def finish_step(self, state, data, obs, achieved_goal, *, at_rest=None,
                    cube_rest=None) -> State:
        """Success (in place, eef clear, at rest), reward, own time limit and done.

        ``at_rest``: the target's rest flag (default 1); ``cube_rest``: every cube's
        ``[n]`` (default: ``at_rest`` for all), kept in ``info['cube_rest']`` for
        ``success`` under other goals.
        """
        goal = state.info["goal"]
        rest = jnp.ones((), jnp.float32) if at_rest is None else at_rest
        if cube_rest is None:
            cube_rest = jnp.full((self.n_cubes,), rest, jnp.float32)
        return super().finish_step(state, data, obs, achieved_goal,
                                   self._success(obs, goal, rest), state.info["time_limit"],
                                   {"at_rest": rest, "cube_rest": cube_rest})

    def success(self, state: State, goal: jax.Array) -> jax.Array:
        """The env's success of ``state`` under ``goal``: ``goal``'s cube in place, the eef
        more than ``eef_clearance`` from the goal and that cube at rest (its
        ``info['cube_rest']``); equals ``info['success']`` under the state's own goal."""
        rest = state.info["cube_rest"][self.goal_id(goal)]
        return self._success(self.relabel(state.obs, goal), goal, rest)

    def task_time_limit(self, state: State) -> jax.Array:
        """The episode's own limit (``info['time_limit']``: by its ``n_to_stack``)."""
        return state.info["time_limit"]

    # --------------------------------------------------------- observation
    def _obs(self, data: mjx.Data, goal: jax.Array, cube_mask: jax.Array) -> jax.Array:
        n, r, cdt = self.n_cubes, self._robot_nq, self.dt
        eef, euler, eef_vel, finger, finger_vel = self.robot_state(data)
        robot = jnp.concatenate([eef, euler, eef_vel * cdt, finger[None], finger_vel[None] * cdt])
        cq = data.qpos[r:].reshape(n, 7)
        cv = data.qvel[self._robot_nv :].reshape(n, 6)
        pos, quat = cq[:, :3], cq[:, 3:]
        target = self.goal_id(goal)
        cubes = jnp.concatenate(
            [
                pos,
                pos - eef,
                quat_to_euler(canonical_cube_quat(quat)),
                cv[:, :3] * cdt,
                quat_rotate(quat, cv[:, 3:]) * cdt,  # MuJoCo's free-joint omega is local
                jax.nn.one_hot(target, n)[:, None],
            ],
            axis=-1,
        )
        cubes = jnp.where(cube_mask[:, None] > 0.5, cubes, -1.0)
        achieved = jnp.concatenate([pos[target], goal[3:]])
        return jnp.concatenate([robot, cubes.ravel(), achieved, goal])

    def goal_id(self, goal: jax.Array) -> jax.Array:
        """The cube id a goal names (argmax of its one-hot part); any batch shape."""
        return jnp.argmax(goal[..., 3:], axis=-1).astype(jnp.int32)

    def achieved_goal(self, obs: jax.Array) -> jax.Array:
        """The achieved-goal slice of an observation; any batch shape."""
        return obs[..., -2 * self.goal_size : -self.goal_size]

    @staticmethod
    def tokens(obs: jax.Array, n_cubes: int) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Object tokens for the attention policy, as the original's ``ObsParser``.

        Returns ``(robot [..., 17], cubes [..., n, 16], present [..., n])``: the robot
        token is robot 11 + achieved position 3 + goal position 3; ``present`` is
        True where a cube slot holds a cube (absent slots are all -1).
        """
        g = 3 + n_cubes
        robot = jnp.concatenate(
            [obs[..., :ROBOT_DIM], obs[..., -2 * g : -2 * g + 3], obs[..., -g : -g + 3]], axis=-1
        )
        cubes = obs[..., ROBOT_DIM : ROBOT_DIM + CUBE_DIM * n_cubes]
        cubes = cubes.reshape(cubes.shape[:-1] + (n_cubes, CUBE_DIM))
        return robot, cubes, Stacking.cube_mask_from_obs(obs, n_cubes)

    def object_tokens(self, obs: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """The contract's object tokens: ``tokens(obs, self.n_cubes)``."""
        return self.tokens(obs, self.n_cubes)

    @staticmethod
    def cube_mask_from_obs(obs: jax.Array, n_cubes: int) -> jax.Array:
        """Which cube slots are present (not all -1), ``[..., n]`` bool."""
        cubes = obs[..., ROBOT_DIM : ROBOT_DIM + CUBE_DIM * n_cubes]
        cubes = cubes.reshape(cubes.shape[:-1] + (n_cubes, CUBE_DIM))
        return jnp.any(jnp.abs(cubes + 1.0) > 1e-6, axis=-1)

    @staticmethod
    def cube_mask(state: State) -> jax.Array:
        """Which cube slots take part in ``state``'s episode, ``[..., n]`` float 0/1."""
        return state.info["cube_mask"]

    # ------------------------------------------------------------- contract
    def goal_distance(self, achieved_goal, goal):
        """Position distance, plus 1 m when the goals name different cubes."""
        pos = jnp.linalg.norm(achieved_goal[..., :3] - goal[..., :3], axis=-1)
        other = jnp.argmax(achieved_goal[..., 3:], -1) != jnp.argmax(goal[..., 3:], -1)
        return pos + other.astype(pos.dtype)

    def relabel(self, obs, goal):
        """``obs`` under another goal: desired goal, is-target flags and achieved goal.

        A goal naming another cube changes which slot is flagged as the target and
        whose position is the achieved goal (as the original's ``relabel_obs``).
        """
        n = self.n_cubes
        robot = obs[..., :ROBOT_DIM]
        cubes = obs[..., ROBOT_DIM : ROBOT_DIM + CUBE_DIM * n]
        cubes = cubes.reshape(cubes.shape[:-1] + (n, CUBE_DIM))
        present = self.cube_mask_from_obs(obs, n)
        flag = jax.nn.one_hot(self.goal_id(goal), n)
        cubes = cubes.at[..., -1].set(jnp.where(present, flag, -1.0))
        pos = jnp.take_along_axis(cubes[..., :3], self.goal_id(goal)[..., None, None], axis=-2)[
            ..., 0, :
        ]
        achieved = jnp.concatenate([pos, goal[..., 3:]], axis=-1)
        flat = cubes.reshape(cubes.shape[:-2] + (n * CUBE_DIM,))
        return jnp.concatenate([robot, flat, achieved, goal], axis=-1)

    def snapshot(self, state: State) -> Snapshot:
        d, info = state.pipeline_state, state.info
        extra = {
            "ctrl": d.ctrl,
            "eef_target": info["eef_target"],
            "qacc_warmstart": d.qacc_warmstart,
            "cube_mask": info["cube_mask"],
            "base_mask": info["base_mask"],
            "n_to_stack": info["n_to_stack"],
        }
        return Snapshot(qpos=d.qpos, qvel=d.qvel, extra=extra)

    def restore(self, snapshot: Snapshot, goal) -> State:
        """A new episode from ``snapshot`` toward ``goal``; its time limit is the snapshot's."""
        return self._start(snapshot.qpos, snapshot.qvel, snapshot.extra, goal)

    def imagine(self, state: State, subgoal):
        """``state.obs`` with the sub-goal's cube moved to the sub-goal position.

        Position and position relative to the eef change; orientation, velocities,
        robot and desired goal do not. If the moved cube is the goal's cube, the
        achieved goal moves with it.
        """
        n = self.n_cubes
        obs = state.obs
        sid = self.goal_id(subgoal)
        pos = subgoal[:3]
        cubes = obs[ROBOT_DIM : ROBOT_DIM + CUBE_DIM * n].reshape(n, CUBE_DIM)
        row = jnp.concatenate([pos, pos - obs[:3], cubes[sid, 6:]])
        cubes = cubes.at[sid].set(row)
        achieved = self.achieved_goal(obs)
        moved_target = sid == self.goal_id(state.info["goal"])
        achieved = achieved.at[:3].set(jnp.where(moved_target, pos, achieved[:3]))
        return jnp.concatenate([obs[:ROBOT_DIM], cubes.ravel(), achieved, state.info["goal"]])

    def subgoal_bounds(self, state: State):
        """Workspace xy, heights from the table to the top tower level, ids in [0, 1]."""
        n = self.n_cubes
        low = jnp.concatenate([jnp.asarray(WORKSPACE_LOW[:2]), tower_height(0)[None], jnp.zeros(n)])
        high = jnp.concatenate(
            [jnp.asarray(WORKSPACE_HIGH[:2]), tower_height(n - 1)[None], jnp.ones(n)]
        )
        return low, high

    def project_subgoal(self, state: State, subgoal):
        """Snaps the id to a present non-base cube and the position to a placeable one.

        With ``subgoal_heights="placeable"`` (the authors' sub-goal space): a sub-goal
        whose xy lies within ``subgoal_tower_radius`` of the goal's goes on top of the
        goal's tower (xy the goal's, z the level above the other cubes standing within
        a half cube of the goal's xy); any other sits on the table (z = 0.025) at its
        clipped xy. The box's z is then unused. ``"box"``: the position clipped to
        the bounds (the cube may float). Overlap with other cubes is not checked.
        """
        low, high = self.subgoal_bounds(state)
        pos = jnp.clip(subgoal[:3], low[:3], high[:3])
        movable = (state.info["cube_mask"] > 0.5) & (state.info["base_mask"] < 0.5)
        scores = jnp.where(movable, subgoal[3:], -jnp.inf)
        sid = jnp.argmax(scores)
        if self.config.subgoal_heights == "placeable":
            goal_xy = state.info["goal"][:2]
            cubes = self.tokens(state.obs, self.n_cubes)[1][:, :3]
            others = (state.info["cube_mask"] > 0.5) & (jnp.arange(self.n_cubes) != sid)
            column = others & (jnp.linalg.norm(cubes[:, :2] - goal_xy, axis=-1) < HALF)
            near = jnp.linalg.norm(pos[:2] - goal_xy) < self.config.subgoal_tower_radius
            level = jnp.where(near, jnp.sum(column), 0)
            xy = jnp.where(near, goal_xy, pos[:2])
            pos = jnp.concatenate([xy, tower_height(level)[None]])
        return jnp.concatenate([pos, jax.nn.one_hot(sid, self.n_cubes)])


def _validate(cfg: StackingConfig) -> None:
    """Rejects configurations the env cannot honour."""
    if not 1 <= cfg.n_cubes <= len(COLORS):
        raise ValueError(f"StackingConfig.n_cubes must be in 1..{len(COLORS)}, got {cfg.n_cubes}")
    if cfg.min_active is not None and not 1 <= cfg.min_active <= cfg.n_cubes:
        raise ValueError("StackingConfig.min_active must be None or in 1..n_cubes")
    if cfg.variant not in ("gripper", "arm"):
        raise ValueError(f"StackingConfig.variant must be 'gripper' or 'arm', got {cfg.variant!r}")
    if cfg.rest_check not in ("velocity", "simulate"):
        raise ValueError("StackingConfig.rest_check must be 'velocity' or 'simulate'")
    if cfg.subgoal_heights not in ("placeable", "box"):
        raise ValueError("StackingConfig.subgoal_heights must be 'placeable' or 'box'")
    if cfg.substeps < 1 or cfg.action_bins < 2 or cfg.placement_candidates < 1:
        raise ValueError(
            "StackingConfig.substeps >= 1, action_bins >= 2, placement_candidates >= 1"
        )
