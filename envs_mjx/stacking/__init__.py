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

Modules, each importing only those below it:

* ``checks``: the physics acceptance checks (scripted pick-and-place, resting
  tower, penetration) as batched rollouts over an env, shared by the tests and
  ``benchmarks/stacking_physics.py`` (not imported here: ``from envs_mjx.stacking
  import checks``);
* ``scripts``: the scripted controllers (the pick-and-place state machine and a
  stateless one of any level) that the checks and ``benchmarks/stacking_probe.py`` drive;
* ``env``: the ``Stacking`` GoalEnv (step, observation, success, goal operations);
* ``tasks``: task sampling (``Layout``, placement, time limits, tower heights);
* ``scene``: the MJCF (``stacking_xml``);
* ``kinematics``: Panda FK / DLS IK, quaternions, the cube's symmetries;
* ``config``: ``StackingConfig`` and its validation; ``geometry``: sizes and constants.

``PHYSICS.md`` beside this file records why the physics defaults are what they are.
"""

from envs_mjx.stacking.config import StackingConfig
from envs_mjx.stacking.env import Stacking
from envs_mjx.stacking.geometry import (
    COLORS,
    CUBE_DIM,
    FINGER_HALF,
    FINGER_Z,
    HALF,
    PALM_HALF,
    PALM_Z,
    PARK,
    ROBOT_DIM,
    WORKSPACE_HIGH,
    WORKSPACE_LOW,
)
from envs_mjx.stacking.kinematics import (
    ARM_BASE,
    CUBE_SYMMETRIES,
    HAND_DROP,
    PANDA_DH,
    PANDA_FLANGE,
    PANDA_HOME,
    PANDA_LIMITS,
    canonical_cube_quat,
    dls_ik,
    panda_fk,
    quat_mul,
    quat_rotate,
    quat_to_euler,
)
from envs_mjx.stacking.scene import stacking_xml
from envs_mjx.stacking.tasks import Layout, place_on_table, sample_layout, time_limit, tower_height

__all__ = [
    "ARM_BASE", "COLORS", "CUBE_DIM", "CUBE_SYMMETRIES", "FINGER_HALF", "FINGER_Z", "HALF",
    "HAND_DROP", "Layout", "PALM_HALF", "PALM_Z", "PANDA_DH", "PANDA_FLANGE", "PANDA_HOME",
    "PANDA_LIMITS", "PARK", "ROBOT_DIM", "Stacking", "StackingConfig", "WORKSPACE_HIGH",
    "WORKSPACE_LOW", "canonical_cube_quat", "dls_ik", "panda_fk", "place_on_table", "quat_mul",
    "quat_rotate", "quat_to_euler", "sample_layout", "stacking_xml", "time_limit", "tower_height",
]
