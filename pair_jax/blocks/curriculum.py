"""The curriculum over the number of cubes to stack (PAIR Appendix B.1.3), in-graph.

Levels are ``n_to_stack = 1..n_levels``. The curriculum's output, the vector of
level probabilities, is the stacking env's ``task_params`` (pass it to
``env.reset`` / ``AutoReset``): the current level ``n`` gets ``current_prob`` (0.7)
and the other levels share the rest uniformly. Two advancement rules
(``CurriculumConfig.variant``):

* ``"paper"``: advance ``n -> n + 1`` when the average success rate reaches 0.6;
  when it advances and the success rate at ``n + 1`` is below 0.5, raise
  ``switch_offline`` (the trainer should switch to the offline SL phase).
* ``"code"`` (the authors' ``onpolicy/ppo/pair.py``): advance when the mean success
  over the last 1000 episodes is above 0.6 *and* the success over the last 500
  episodes at level ``n`` is above ``min(0.8, 1 - 1 / (n_levels + 1 - n))``
  (``1 - 1/(7 - n)`` for 6 cubes); ``switch_offline`` is computed the same way.

Windows are exact ring buffers (the code's ``deque(maxlen=...)``): the last
``window`` episodes over all levels and the last ``level_window`` episodes of each
level. By default the all-level window is emptied when the level advances and
``min_episodes`` fresh episodes are needed before the next decision, so that the
average describes the current task mixture (with a window that is never emptied, as
in the authors' code where one PPO iteration of 64 x 4096 steps refills it many
times over, a trainer updating more often could advance several levels on stale
statistics); ``clear_on_advance=False, min_episodes=1`` restores the code's rule.

Everything is a pure function of a ``CurriculumState`` pytree (checkpoint it with
the rest of the run) and static shapes; call ``update`` inside the compiled program
with the episodes that ended in a batch: their levels, successes and a validity
mask. Note for the trainer: read an ended episode's level from the state *before*
the step, since ``AutoReset`` replaces it with the new episode's (the env's
``GoalEnv.episode_level`` reads it; stacking's is ``info['n_to_stack']``).
This module is learning-side code; ``envs_mjx`` never imports it.

The hand-clearance relaxation (the stacking env's ``cl_ratio``, the authors'
``ArmStack.cl_ratio``): when the env's task parameters have ``n_levels + 1`` entries,
the last is the relaxation; ``init(cfg, cl_ratio)`` starts the schedule there
(``CurriculumState.cl_ratio``, None without one), the emitted task parameters end
with the current value, and while it is above 0 the level does not pass 1: where
the rule would advance, ``cl_ratio`` drops by ``cl_ratio_step`` (to 0 at the least)
and the all-level window is emptied as on an advance.

In training (``pair_jax.trainers``), ``CurriculumConfig.enabled`` turns it on: the
state lives in the run's state (checkpointed), every PPO iteration ends with one
``update`` on the episodes that ended in its rollout, whose level is the env's
``episode_level`` of the state before each step, and the new probabilities become
every env's ``task_params``.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from pair_jax.config import CurriculumConfig
from pair_jax.hyper import CurriculumHyper



@struct.dataclass
class Ring:
    """The last ``W`` values of a stream: ``values [W]``, ``count`` (<= W) and ``next``
    (the slot the next value goes to). Unfilled slots hold 0."""

    values: jax.Array
    count: jax.Array
    next: jax.Array


def ring_init(size: int, batch: tuple[int, ...] = ()) -> Ring:
    """An empty ring of ``size`` slots (with leading ``batch`` dims)."""
    zero = jnp.zeros(batch, jnp.int32)
    return Ring(values=jnp.zeros(batch + (size,), jnp.float32), count=zero, next=zero)


def ring_push(ring: Ring, values: jax.Array, valid: jax.Array) -> Ring:
    """Appends the valid entries of ``values [N]`` in order; the oldest fall out.

    Static shapes: each valid entry's rank among the valid ones picks its slot, and
    only the newest ``W`` of them are written (one scatter, no duplicate slots).
    """
    size = ring.values.shape[-1]
    valid = valid.astype(bool)
    n_valid = jnp.sum(valid, dtype=jnp.int32)
    rank = jnp.cumsum(valid, dtype=jnp.int32) - 1
    keep = valid & (rank >= n_valid - size)
    slot = jnp.where(keep, (ring.next + rank) % size, size)  # size: out of range, dropped
    return Ring(
        values=ring.values.at[slot].set(values.astype(jnp.float32), mode="drop"),
        count=jnp.minimum(ring.count + n_valid, size),
        next=(ring.next + n_valid) % size,
    )


def ring_mean(ring: Ring) -> jax.Array:
    """Mean of the values held (0 when empty)."""
    return jnp.sum(ring.values, axis=-1) / jnp.maximum(ring.count, 1)


@struct.dataclass
class CurriculumState:
    """The curriculum's state (a pytree; checkpoint it with the run).

    Attributes:
      level: current level ``n`` (1-based, int32).
      recent: the all-level success window.
      per_level: one success window per level (leading axis ``n_levels``).
      advanced: whether the last ``update`` advanced the level.
      switch_offline: the paper's signal, raised by the ``update`` that advanced when
        success at the new level was below ``offline_threshold``.
      cl_ratio: the current hand-clearance relaxation ``[]``, or None (no schedule).
    """

    level: jax.Array
    recent: Ring
    per_level: Ring
    advanced: jax.Array
    switch_offline: jax.Array
    cl_ratio: jax.Array | None = None


def init(cfg: CurriculumConfig, cl_ratio: float | None = None) -> CurriculumState:
    """The curriculum at ``start_level`` with empty windows (``cfg`` validated first);
    ``cl_ratio``: the relaxation's start (the env's task parameters' last entry), or None."""
    cfg.validate()
    false = jnp.zeros((), bool)
    return CurriculumState(
        level=jnp.asarray(cfg.start_level, jnp.int32),
        recent=ring_init(cfg.window),
        per_level=ring_init(cfg.level_window, (cfg.n_levels,)),
        advanced=false,
        switch_offline=false,
        cl_ratio=None if cl_ratio is None else jnp.asarray(cl_ratio, jnp.float32),
    )


def initial_cl_ratio(cfg: CurriculumConfig, default_task_params) -> float | None:
    """The relaxation's start from an env's default task parameters: their last entry
    when they have ``n_levels + 1`` whose first ``n_levels`` are probabilities summing to
    1 (None otherwise: no relaxation, or levels that do not match)."""
    if np.shape(default_task_params) != (cfg.n_levels + 1,):
        return None
    params = np.asarray(default_task_params, np.float64)
    return float(params[-1]) if abs(params[:-1].sum() - 1.0) < 1e-4 else None


def _task_params(state: CurriculumState, probs: jax.Array) -> jax.Array:
    """``probs``, followed by the relaxation when there is one."""
    if state.cl_ratio is None:
        return probs
    return jnp.append(probs, state.cl_ratio)


def level_probs(cfg: CurriculumConfig, level: jax.Array, hp: CurriculumHyper) -> jax.Array:
    """Level probabilities ``[n_levels]``: ``current_prob`` at ``level``, the rest uniform
    (``hp``: the numbers)."""
    n = cfg.n_levels
    if n == 1:
        return jnp.ones((1,), jnp.float32)
    current = jax.nn.one_hot(jnp.asarray(level) - 1, n)
    return current * hp.current_prob + (1.0 - current) * (1.0 - hp.current_prob) / (n - 1)


def probs(cfg: CurriculumConfig, state: CurriculumState, hp: CurriculumHyper) -> jax.Array:
    """The env's ``task_params``: the current level probabilities (and the relaxation)."""
    return _task_params(state, level_probs(cfg, state.level, hp))


def level_threshold(cfg: CurriculumConfig, level: jax.Array, hp: CurriculumHyper) -> jax.Array:
    """Code variant: success needed at ``level``: ``min(cap, 1 - 1 / (n_levels + 1 - level))``."""
    remaining = jnp.maximum(cfg.n_levels + 1 - jnp.asarray(level, jnp.float32), 1.0)
    return jnp.minimum(hp.level_threshold_cap, 1.0 - 1.0 / remaining)


def record(
    cfg: CurriculumConfig, state: CurriculumState, levels, successes, valid
) -> CurriculumState:
    """Adds finished episodes ``[N]`` (level 1-based, success 0/1, valid mask) to the windows."""
    levels = jnp.asarray(levels, jnp.int32)
    successes = jnp.asarray(successes, jnp.float32)
    valid = jnp.asarray(valid, bool) & (levels >= 1) & (levels <= cfg.n_levels)
    at_level = valid[None, :] & (levels[None, :] == jnp.arange(1, cfg.n_levels + 1)[:, None])
    per_level = jax.vmap(ring_push, in_axes=(0, None, 0))(state.per_level, successes, at_level)
    return state.replace(recent=ring_push(state.recent, successes, valid), per_level=per_level)


def update(
    cfg: CurriculumConfig, state: CurriculumState, levels, successes, valid,
    hp: CurriculumHyper,
) -> tuple[CurriculumState, jax.Array]:
    """Records a batch of finished episodes, advances the level if the rule says so.

    Args:
      levels: ``[N]`` int, each episode's ``n_to_stack``.
      successes: ``[N]`` 0/1.
      valid: ``[N]`` bool, which entries are real episodes.
      hp: the numbers (``CurriculumHyper``).

    Returns:
      the new state (``advanced`` / ``switch_offline`` describe this update) and the
      new task parameters: the level probabilities ``[n_levels]`` (then the relaxation,
      ``[n_levels + 1]``, with one: module docstring).
    """
    state = record(cfg, state, levels, successes, valid)
    n = state.level
    mean = ring_mean(state.recent)
    per_level = ring_mean(state.per_level)
    enough = state.recent.count >= cfg.min_episodes
    if cfg.variant == "paper":
        ready = mean >= hp.advance_threshold
    else:
        at_n = per_level[n - 1]
        counted = state.per_level.count[n - 1] >= cfg.min_level_episodes
        ready = (mean > hp.advance_threshold) & (at_n > level_threshold(cfg, n, hp)) & counted
    advance = enough & ready & (n < cfg.n_levels)
    cl_ratio, relax = state.cl_ratio, jnp.zeros((), bool)
    if cl_ratio is not None:  # no level past 1 while relaxed: lower the relaxation instead
        relax = enough & ready & (cl_ratio > 0)
        advance = advance & ~relax & ~((cl_ratio > 0) & (n == 1))
        cl_ratio = jnp.where(relax, jnp.maximum(cl_ratio - cfg.cl_ratio_step, 0.0), cl_ratio)
    level = n + advance.astype(jnp.int32)
    switch = advance & (per_level[level - 1] < hp.offline_threshold)
    recent = state.recent
    if cfg.clear_on_advance:
        empty = ring_init(cfg.window)
        recent = jax.tree.map(lambda e, r: jnp.where(advance | relax, e, r), empty, recent)
    state = state.replace(level=level, recent=recent, advanced=advance, switch_offline=switch,
                          cl_ratio=cl_ratio)
    return state, _task_params(state, level_probs(cfg, level, hp))


def metrics(cfg: CurriculumConfig, state: CurriculumState) -> dict[str, jax.Array]:
    """Scalars to log: ``curriculum/level``, the mean success and each level's success."""
    per_level = ring_mean(state.per_level)
    out = {
        "curriculum/level": state.level.astype(jnp.float32),
        "curriculum/success": ring_mean(state.recent),
        "curriculum/switch_offline": state.switch_offline.astype(jnp.float32),
    }
    for i in range(cfg.n_levels):
        out[f"curriculum/success_level_{i + 1}"] = per_level[i]
    if state.cl_ratio is not None:
        out["curriculum/cl_ratio"] = state.cl_ratio
    return out


# ------------------------------------------------------------ in a trainer
def with_task_params(env_state, task_params: jax.Array):
    """Every env of the batch ``env_state`` draws its next task with ``task_params``."""
    n = env_state.obs.shape[0]
    tiled = jnp.broadcast_to(task_params, (n,) + jnp.shape(task_params))
    return env_state.replace(info={**env_state.info, "task_params": tiled})


def curriculum_update(cfg: CurriculumConfig, state: CurriculumState, env_state,
                      tr: Any, hp: CurriculumHyper) -> tuple[CurriculumState, Any]:
    """One curriculum update on the episodes that ended in ``tr [T, B]`` (a ``Transition``).

    An ended episode's level is ``tr.level`` (read before the step, so the auto-reset's
    new episode does not overwrite it) and its success ``tr.success`` at its last
    step; they enter the windows in time order. Returns the new state and
    ``env_state`` with the new level probabilities as every env's ``task_params``.
    """
    state, probs = update(cfg, state, tr.level.reshape(-1), tr.success.reshape(-1),
                          tr.done.reshape(-1) > 0.5, hp)
    return state, with_task_params(env_state, probs)


def curriculum_metrics(cfg: CurriculumConfig | None, state: CurriculumState | None) -> dict:
    """The curriculum's scalars at the end of a call (none without a curriculum)."""
    if cfg is None:
        return {}
    out = metrics(cfg, state)
    del out["curriculum/switch_offline"]  # a flag of one update, not of a call
    return out
