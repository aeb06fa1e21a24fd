"""Stacking tasks: the initial scene (``Layout``) drawn as the authors' ``ArmStack``
reset does, table placement without overlap, the eef start, tower heights and the
episode's own time limit.

``sample_layout(rng, level_probs, cfg)``: ``n_to_stack`` from the level probabilities
(what ``pair_jax.curriculum`` emits); ``n_active ~ U{max(min_active, n_to_stack) ..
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

Time limit: 100 steps for ``n_to_stack <= 2``, else ``50 n_to_stack``.

``task="pick_and_place"`` (the authors' ``BulletPickAndPlace-v1``, ``ArmPickAndPlace``):
``sample_pick_place`` draws ``n_active ~ U{max(min_active, 1) .. n_cubes}`` cubes, all on
the table (no base), clear of the goal's footprint; the goal is uniform in the
workspace's xy, on the table (z = 0.025) half the time (``pick_place_air_prob``), else
at a height uniform in ``[0.025, pick_place_max_height]``; when it is in the air, half
the episodes (``in_gripper_prob``) start with the target in the gripper.
``n_to_stack = 1`` (100 steps, the original's limit).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from envs_mjx.stacking.config import StackingConfig
from envs_mjx.stacking.geometry import (
    FINGER_HALF,
    FINGER_Z,
    HALF,
    PALM_HALF,
    PARK,
    WORKSPACE_HIGH,
    WORKSPACE_LOW,
)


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
      goal_height: the goal's height ``[]`` (pick-and-place), or None: the tower's top.
    """

    eef: jax.Array
    finger: jax.Array
    cube_pos: jax.Array
    cube_mask: jax.Array
    base_mask: jax.Array
    target: jax.Array
    n_to_stack: jax.Array
    base_xy: jax.Array
    goal_height: jax.Array | None = None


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
    bottom = cfg.eef_height - jnp.where(holding, HALF, FINGER_HALF[2] - FINGER_Z)  # tips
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
    return _scene(eef, holding, pos, is_active, is_target,
                  base_mask=is_base.astype(jnp.float32), n_to_stack=n_to_stack, base_xy=base_xy)


def _scene(eef, holding, pos, is_active, is_target, **rest) -> Layout:
    """The ``Layout`` of a drawn scene: a held target at the hand, absent cubes parked."""
    pos = jnp.where((is_target & holding)[:, None], eef, pos)
    pos = jnp.where(is_active[:, None], pos, jnp.asarray(PARK))
    return Layout(eef=eef, finger=jnp.where(holding, HALF, 0.0), cube_pos=pos,
                  cube_mask=is_active.astype(jnp.float32),
                  target=jnp.argmax(is_target).astype(jnp.int32), **rest)


def sample_pick_place(rng: jax.Array, cfg: StackingConfig) -> Layout:
    """A pick-and-place scene as the authors' ``ArmPickAndPlace`` reset (module docstring):
    no base tower; the goal's xy is ``base_xy`` (the table placement keeps every cube off
    its footprint), its height ``goal_height``."""
    n = cfg.n_cubes
    ks = jax.random.split(rng, 9)
    min_active = 1 if cfg.min_active is None else cfg.min_active
    n_active = jax.random.randint(ks[0], (), min_active, n + 1)
    target_free = jax.random.randint(ks[1], (), 0, n_active)
    role = jax.random.permutation(ks[2], n) if cfg.shuffle_ids else jnp.arange(n)
    goal_xy = _uniform_xy(ks[3], ())
    in_air = jax.random.bernoulli(ks[4], cfg.pick_place_air_prob)
    height = jnp.where(
        in_air,
        jax.random.uniform(ks[5], (), minval=HALF, maxval=cfg.pick_place_max_height),
        HALF,
    )
    table = place_on_table(ks[6], goal_xy, jnp.zeros((), bool), cfg)  # slot 1: the target's
    holding = in_air & jax.random.bernoulli(ks[7], cfg.in_gripper_prob)
    eef = _eef_start(ks[8], goal_xy, jnp.zeros((), jnp.int32), holding, cfg)
    is_active = role < n_active
    is_target = is_active & (role == target_free)
    slot = jnp.clip(jnp.where(is_target, 1, 2 + role - (role > target_free)), 0, n)
    pos = jnp.concatenate([table[slot], jnp.full((n, 1), HALF)], axis=-1)
    return _scene(eef, holding, pos, is_active, is_target, base_mask=jnp.zeros((n,), jnp.float32),
                  n_to_stack=jnp.ones((), jnp.int32), base_xy=goal_xy, goal_height=height)
