"""Panda kinematics (forward kinematics, damped-least-squares IK) for the arm variant,
quaternion helpers and the cube's 24 rotational symmetries (for the observation)."""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs_mjx.stacking.geometry import PALM_HALF, PALM_Z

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


def panda_links() -> list[tuple[np.ndarray, np.ndarray]]:
    """Fixed (rotation, translation) of each joint frame in its parent's (turned) frame."""
    return [
        (_rot_x(alpha), np.array([a, -d * math.sin(alpha), d * math.cos(alpha)]))
        for a, d, alpha in PANDA_DH
    ]


# the hand frame in the flange frame: turned upside down (hand z up while the flange
# z points down) and by 45 deg about z, so that at the Panda's ready posture the hand
# frame is the world frame (fingers open along y, as in the gripper variant); the
# eef point is HAND_DROP below the flange
HAND_R = _rot_x(math.pi) @ np.array(
    [
        [math.cos(math.pi / 4), -math.sin(math.pi / 4), 0],
        [math.sin(math.pi / 4), math.cos(math.pi / 4), 0],
        [0, 0, 1],
    ]
)
HAND_T = np.array([0.0, 0.0, PANDA_FLANGE + HAND_DROP])


def panda_fk(q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Eef position ``[3]`` and hand rotation ``[3, 3]`` (world) of joint angles ``q [7]``.

    The same kinematic chain as the arm's MJCF (``_xml_arm``), base at ``ARM_BASE``.
    """
    rot, pos = jnp.eye(3), jnp.asarray(ARM_BASE, jnp.float32)
    for (r_fix, t_fix), qi in zip(panda_links(), q, strict=True):
        pos = pos + rot @ jnp.asarray(t_fix, jnp.float32)
        c, s = jnp.cos(qi), jnp.sin(qi)
        rz = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        rot = rot @ jnp.asarray(r_fix, jnp.float32) @ rz
    pos = pos + rot @ jnp.asarray(HAND_T, jnp.float32)
    return pos, rot @ jnp.asarray(HAND_R, jnp.float32)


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
