"""``StackingConfig`` and its validation: every parameter of the stacking env (scene,
physics, robot, action, tasks, success, sub-goals, arm) in a frozen dataclass whose
field docstrings the CLI shows. Why the physics defaults are what they are:
``PHYSICS.md``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from envs_mjx.physics import BackendOptions
from envs_mjx.stacking.geometry import COLORS


@dataclass(frozen=True)
class StackingConfig(BackendOptions):
    """Stacking parameters (defaults follow the authors' code unless noted)."""

    n_cubes: int = 6
    """cube slots (observation size, number of curriculum levels)"""
    variant: Literal["gripper", "arm"] = "gripper"
    """'gripper' (Cartesian hand on slide joints) or 'arm' (7-joint arm + IK)"""
    min_active: int | None = None
    """fewest cubes taking part in an episode (None: all n_cubes, as the original)"""
    shuffle_ids: bool = True
    """assign cube ids to roles (base, free, parked) by a random permutation"""

    # physics (PHYSICS.md says what was tried and why these defaults)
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
    cone: Literal["pyramidal", "elliptic"] = "pyramidal"
    """friction cone; 'elliptic' exploded at impratio 3 in the CPU trials"""
    tolerance: float = 1e-8
    """solver tolerance for early exit (MuJoCo's default); larger stops iterating sooner"""
    cube_condim: int = 3
    """contact dimension of cube-cube and cube-table pairs (4 adds torsional friction and
    shares the fingers' culling group)"""
    palm_condim: int = 4
    """contact dimension of palm-cube pairs; other than 4 puts them in a culling group
    apart from the fingers' (condim 4); 3 joins the cube-cube group"""
    cube_shape: Literal["box", "capsules"] = "box"
    """cube collision shape: 'box', or 'capsules' (four capsules, a cube with rounded
    edges: 1-2 contacts a pair instead of box-box's 4; max_geom_pairs then counts
    capsule pairs, 16 per cube pair)"""
    integrator: Literal["implicitfast", "euler"] = "implicitfast"
    """MuJoCo integrator: 'implicitfast' (servo damping implicit) or 'euler' (cheaper)"""
    eulerdamp: bool = False
    """'euler': integrate joint damping implicitly (off: MJX's float32 Euler step as is)"""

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
    task: Literal["stack", "pick_and_place"] = "stack"
    """'stack' (the paper's, a curriculum over n_to_stack) or 'pick_and_place' (the
    authors' BulletPickAndPlace-v1: the target within pick_place_threshold of a goal on
    the table or in the air; no clearance, no rest check)"""
    pick_place_threshold: float = 0.05
    """'pick_and_place': target-goal distance (m) under which it succeeds (the original's)"""
    pick_place_max_height: float = 0.425
    """'pick_and_place': highest goal (m) of the in-air half (the original's)"""
    pick_place_air_prob: float = 0.5
    """'pick_and_place': P(the goal is in the air) (the original's 0.5); in_gripper_prob
    is then P(the target starts in the gripper | the goal is in the air)"""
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
    cl_ratio: float = 0.0
    """the authors' ArmStack.cl_ratio: at n_to_stack = 1 the clearance is eef_clearance *
    (1 - cl_ratio) (0: the paper's); > 0 also lets task_params carry the episode's value
    as an extra last entry (a curriculum's schedule: --curriculum.cl-ratio-step)"""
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


def validate(cfg: StackingConfig) -> None:
    """Rejects configurations the env cannot honour (one line naming the field)."""
    if not 1 <= cfg.n_cubes <= len(COLORS):
        raise ValueError(f"StackingConfig.n_cubes must be in 1..{len(COLORS)}, got {cfg.n_cubes}")
    if cfg.min_active is not None and not 1 <= cfg.min_active <= cfg.n_cubes:
        raise ValueError("StackingConfig.min_active must be None or in 1..n_cubes")
    if cfg.variant not in ("gripper", "arm"):
        raise ValueError(f"StackingConfig.variant must be 'gripper' or 'arm', got {cfg.variant!r}")
    if cfg.rest_check not in ("velocity", "simulate"):
        raise ValueError("StackingConfig.rest_check must be 'velocity' or 'simulate'")
    if cfg.task not in ("stack", "pick_and_place"):
        raise ValueError(
            f"StackingConfig.task must be 'stack' or 'pick_and_place', got {cfg.task!r}"
        )
    if not 0.0 <= cfg.cl_ratio <= 1.0:
        raise ValueError(f"StackingConfig.cl_ratio must be in [0, 1], got {cfg.cl_ratio!r}")
    if cfg.cl_ratio > 0 and cfg.task != "stack":
        raise ValueError("StackingConfig.cl_ratio applies to task='stack' only")
    if cfg.subgoal_heights not in ("placeable", "box"):
        raise ValueError("StackingConfig.subgoal_heights must be 'placeable' or 'box'")
    if cfg.cone not in ("pyramidal", "elliptic"):
        raise ValueError(f"StackingConfig.cone must be 'pyramidal' or 'elliptic', got {cfg.cone!r}")
    for name in ("cube_condim", "palm_condim"):
        if getattr(cfg, name) not in (1, 3, 4, 6):
            raise ValueError(f"StackingConfig.{name} must be 1, 3, 4 or 6 (MuJoCo's condim), "
                             f"got {getattr(cfg, name)!r}")
    if cfg.cube_shape not in ("box", "capsules"):
        raise ValueError(
            f"StackingConfig.cube_shape must be 'box' or 'capsules', got {cfg.cube_shape!r}"
        )
    if cfg.integrator not in ("implicitfast", "euler"):
        raise ValueError(f"StackingConfig.integrator must be 'implicitfast' or 'euler', "
                         f"got {cfg.integrator!r}")
    if not isinstance(cfg.eulerdamp, bool):
        raise ValueError(f"StackingConfig.eulerdamp must be True or False, got {cfg.eulerdamp!r}")
    if not cfg.tolerance >= 0:
        raise ValueError(f"StackingConfig.tolerance must be >= 0, got {cfg.tolerance!r}")
    if cfg.substeps < 1 or cfg.action_bins < 2 or cfg.placement_candidates < 1:
        raise ValueError(
            "StackingConfig.substeps >= 1, action_bins >= 2, placement_candidates >= 1"
        )
