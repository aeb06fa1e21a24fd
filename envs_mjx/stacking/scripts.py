"""The stacking scene's scripted controllers, acting through the env's 21-bin actions.

* ``script_step``: the scripted pick-and-place (above the target, down, close, lift,
  carry, lower, open, retreat), a state machine over ``Script``; ``script_init`` starts
  it, ``script_start`` starts it in LIFT when the target starts in the gripper
  (``target_held``);
* ``reactive_step``: a stateless scripted controller of any level (``obs -> bins``, so
  it can act as a policy: ``benchmarks/stacking_probe.py``, issue 43).

``envs_mjx.stacking.checks`` drives its acceptance checks with them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from envs_mjx.base import bins_to_action
from envs_mjx.stacking.env import Stacking
from envs_mjx.stacking.geometry import CUBE_DIM, HALF, ROBOT_DIM, WORKSPACE_HIGH, WORKSPACE_LOW
from envs_mjx.stacking.tasks import tower_height

# controller phases
APPROACH, DESCEND, CLOSE, LIFT, CARRY, LOWER, OPEN, RETREAT, DONE = range(9)


@struct.dataclass
class Script:
    """Scripted controller state: phase, steps spent in a timed phase, eef target."""

    phase: jax.Array
    timer: jax.Array
    target: jax.Array


def script_init(obs: jax.Array) -> Script:
    """The controller state at an episode start (the env's eef target is the eef)."""
    return Script(phase=jnp.zeros((), jnp.int32), timer=jnp.zeros((), jnp.int32), target=obs[:3])


def _waypoint(env: Stacking, obs: jax.Array, phase: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Where the eef should go in ``phase`` and whether the fingers are open."""
    goal = obs[-env.goal_size :]
    tid = env.goal_id(goal)
    cube = jax.lax.dynamic_slice(obs, (ROBOT_DIM + CUBE_DIM * tid,), (3,))
    safe = jnp.maximum(0.12, goal[2] + 0.07)
    way = jnp.stack(
        [
            jnp.array([cube[0], cube[1], safe]),  # APPROACH
            cube,  # DESCEND: eef at the cube centre
            cube,  # CLOSE
            jnp.array([cube[0], cube[1], safe]),  # LIFT
            jnp.array([goal[0], goal[1], safe]),  # CARRY
            goal[:3] + jnp.array([0.0, 0.0, 0.003]),  # LOWER
            goal[:3] + jnp.array([0.0, 0.0, 0.003]),  # OPEN
            goal[:3] + jnp.array([0.0, 0.0, 0.16]),  # RETREAT
            goal[:3] + jnp.array([0.0, 0.0, 0.16]),  # DONE
        ]
    )
    is_open = jnp.array([True, True, False, False, False, False, True, True, True])
    return way[phase], is_open[phase]


def script_step(env: Stacking, obs: jax.Array, s: Script) -> tuple[jax.Array, Script]:
    """One scripted action as integer bins ``[4]`` and the next controller state.

    Moves its own copy of the env's eef target toward the phase's waypoint (at most
    ``eef_step`` per axis, quantised to the action bins) and advances when the
    measured eef is within 6 mm of the waypoint, or after 4 steps in the timed
    CLOSE and OPEN phases. Phases: above the target cube (from below the safe height
    straight up first, fingers closed), down to its centre, close, lift, over the goal,
    down to 3 mm above the goal, open (to ``SCRIPT_OPEN``), up 16 cm, done.
    """
    nb = env.action_bins
    way, is_open = _waypoint(env, obs, s.phase)
    # APPROACH from below the safe height: straight up first, fingers closed (moving
    # across, or opening, beside a tall tower knocks its top cube off)
    safe = way[2]
    rising = ((s.phase == APPROACH) & (obs[2] < safe - 0.015)
              & (jnp.linalg.norm(obs[:2] - way[:2]) > 0.01))
    way = jnp.where(rising, jnp.concatenate([obs[:2], safe[None]]), way)
    is_open = is_open & ~rising
    delta = jnp.clip((way - s.target) / env.config.eef_step, -1.0, 1.0)
    move_bins = jnp.round((delta + 1.0) * (nb - 1) / 2.0).astype(jnp.int32)
    finger_bin = jnp.where(is_open, open_bin(env), 0)
    bins = jnp.concatenate([move_bins, finger_bin[None]])
    a = bins_to_action(bins, nb)
    target = jnp.clip(
        s.target + a[:3] * env.config.eef_step,
        jnp.asarray(WORKSPACE_LOW),
        jnp.asarray(WORKSPACE_HIGH),
    )
    reached = jnp.max(jnp.abs(obs[:3] - way)) < 0.006
    timed = (s.phase == CLOSE) | (s.phase == OPEN)
    advance = jnp.where(timed, s.timer >= 3, reached & ~rising) & (s.phase < DONE)
    phase = s.phase + advance.astype(jnp.int32)
    timer = jnp.where(advance, 0, s.timer + 1)
    return bins, Script(phase=phase, timer=timer, target=target)


SCRIPT_OPEN = 0.034
"""the scripted controllers' finger opening (m from the centre line): 9 mm of clearance
each side of a cube, and the finger pads' outer faces 6 mm nearer the centre than at
the full 0.04, which catch a tall neighbouring tower's top cube"""


def open_bin(env: Stacking) -> jax.Array:
    """The finger bin nearest ``SCRIPT_OPEN``."""
    nb = env.action_bins
    a = 2.0 * SCRIPT_OPEN / env.config.finger_max - 1.0
    return jnp.asarray(round((a + 1.0) * (nb - 1) / 2.0), jnp.int32)


def target_held(env: Stacking, obs: jax.Array) -> jax.Array:
    """Whether ``obs`` shows the target cube between closed fingers (the in-gripper
    start of ``tasks.sample_layout``: fingers at the cube's half width, the cube at
    the eef): the fingers closer than ``HELD_FINGER`` and the cube within
    ``HELD_RADIUS`` of the eef on every axis."""
    goal = obs[-env.goal_size :]
    cube = jax.lax.dynamic_slice(obs, (ROBOT_DIM + CUBE_DIM * env.goal_id(goal),), (3,))
    return (obs[9] < HELD_FINGER) & (obs[9] > 0.005) & (jnp.max(jnp.abs(cube - obs[:3])) < HELD_RADIUS)


def script_start(env: Stacking, obs: jax.Array) -> Script:
    """``script_init``, but in LIFT when the episode starts with the target in the
    gripper (``target_held``): the script then carries it instead of opening its
    fingers over the table in APPROACH and dropping it."""
    s = script_init(obs)
    return s.replace(phase=jnp.where(target_held(env, obs), LIFT, APPROACH).astype(jnp.int32))


HELD_FINGER = 0.03
"""a finger opening (m from the centre line) below which the fingers grip (on a cube:
0.025; the scripts' open: ``SCRIPT_OPEN``)"""
HELD_RADIUS = 0.015
"""a cube whose centre is this close (m, per axis) to the eef is between the fingers"""


def _move_bins(env: Stacking, eef: jax.Array, way: jax.Array, gain: float) -> jax.Array:
    """Movement bins ``[3]`` taking the eef ``gain`` of the way to ``way`` (at most
    ``eef_step`` per axis)."""
    nb = env.action_bins
    delta = jnp.clip(gain * (way - eef) / env.config.eef_step, -1.0, 1.0)
    return jnp.round((delta + 1.0) * (nb - 1) / 2.0).astype(jnp.int32)


def reactive_step(env: Stacking, obs: jax.Array, gain: float = 0.8,
                  release_height=0.0) -> jax.Array:
    """A stateless scripted pick-and-place of any level: integer bins ``[4]`` from the
    observation alone (so it can act as a policy, ``obs -> action``).

    The tower under the goal counts the present non-target cubes standing in its
    column below the goal (xy within ``HELD_RADIUS``, not held); while it is shorter
    than the goal needs, the next cube to move is the first other free cube, to the
    tower's top, else the target, to the goal. The moving cube is picked (up to a safe
    height with the fingers closed, over the cube, open to ``SCRIPT_OPEN``, down to its
    centre, close), carried (up, over its spot,
    down to 3 mm above its release point, ``release_height`` m above the spot) and
    released where it is within 12 mm of that point (open, no movement); a target
    within ``goal_threshold`` of the goal (or of its release point) and not held then sends the hand 16 cm above
    the goal (``release_height`` > 0 drops the cube: it is still falling or bouncing
    when the hand is clear, so the rest check decides). The eef moves ``gain`` of the
    way to each waypoint a step (the env's target integrates the moves, so the hand
    settles on the waypoint).
    """
    n = env.n_cubes
    goal = obs[-env.goal_size :]
    tid = env.goal_id(goal)
    eef, finger = obs[:3], obs[9]
    cubes = obs[ROBOT_DIM : ROBOT_DIM + CUBE_DIM * n].reshape(n, CUBE_DIM)
    pos = cubes[:, :3]
    present = Stacking.cube_mask_from_obs(obs, n)
    ids = jnp.arange(n)
    held = (jnp.max(jnp.abs(pos - eef), axis=-1) < HELD_RADIUS) & (finger < HELD_FINGER) & present
    column = (present & ~held & (ids != tid)
              & (jnp.linalg.norm(pos[:, :2] - goal[:2], axis=-1) < HELD_RADIUS)
              & (pos[:, 2] < goal[2] - HALF))
    count = jnp.sum(column)
    need = jnp.round((goal[2] - HALF) / (2 * HALF)).astype(count.dtype)
    free = present & ~column & (ids != tid)
    helper = jnp.argmax(jnp.where(free, jnp.where(held, 2, 1), 0))  # a held free cube first
    build = (count < need) & jnp.any(free)
    active = jnp.where(build, helper, tid)
    spot = jnp.where(build, jnp.concatenate([goal[:2], tower_height(count)[None]]), goal[:3])
    cube = pos[active]
    release = spot + jnp.array([0.0, 0.0, 1.0]) * release_height
    placed = jnp.linalg.norm(cube - release) < 0.012
    near = ((jnp.linalg.norm(cube - spot) < env.config.goal_threshold)
            | (jnp.linalg.norm(cube - release) < HELD_RADIUS))  # falling from its release
    safe = jnp.maximum(0.12, goal[2] + 0.07)

    def via_safe(xy, down):
        """Up first when low and off target, across at the safe height, then ``down``;
        and whether it is going up first."""
        off = jnp.linalg.norm(eef[:2] - xy) > 0.01
        low = eef[2] < safe - 0.015
        return jnp.where(off & low, jnp.concatenate([eef[:2], safe[None]]),
                         jnp.where(off, jnp.concatenate([xy, safe[None]]), down)), off & low

    carry, _ = via_safe(spot[:2], release + jnp.array([0.0, 0.0, 0.003]))
    pick, rising = via_safe(cube[:2], cube)
    at_cube = jnp.max(jnp.abs(eef - cube)) < 0.006
    retreat = goal[:3] + jnp.array([0.0, 0.0, 0.16])
    is_held = held[active]
    done = ~is_held & near & ~build
    way = jnp.where(is_held & placed, eef,
                    jnp.where(is_held, carry, jnp.where(done, retreat, pick)))
    close = (is_held & ~placed) | (~is_held & ~done & (at_cube | rising))  # up: closed
    return jnp.concatenate([_move_bins(env, eef, way, gain),
                            jnp.where(close, 0, open_bin(env))[None].astype(jnp.int32)])
