"""Whole episodes as fixed-shape arrays: an in-graph assembler and a ring-buffer store.

An episode of at most ``L`` steps (``L`` = the env's ``episode_length``) is held as
``Episodes``: per-step fields ``[..., L, ...]`` with a validity ``mask``, plus what is
needed to restart or relabel it (the snapshot and achieved goal of its first state,
its goal). Step ``t`` holds the observation *before* action ``t``, the action, and
the achieved goal and reward *after* it, so ``reward[t] = env.reward(
achieved_goal[t], goal)`` and, for a finished successful episode, the reward is 1
exactly at the last valid step ``length - 1``.

* ``EpisodeAssembler`` keeps one episode in progress per env slot ``[B, L, ...]``,
  filled one step at a time inside a ``lax.scan`` rollout; ``assembler_step`` returns
  the episodes that ended at this step (with a mask), which ``store_add`` writes into
  an ``EpisodeStore``. ``route_finished`` sends successes to the demonstration store
  and failures to the failure store.
* ``EpisodeStore`` is a ring buffer of ``C`` episodes; ``store_add`` writes a variable
  number of episodes per call with static shapes (cumsum ranks + one scatter), the
  newest overwriting the oldest. Memory is O(C), never O(number of phases).
"""

from __future__ import annotations

from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from envs_mjx.base import GoalEnv, Snapshot, State

# provenance codes of stored episodes
ONLINE = 0
"""collected by the policy on its own task (success or failure)"""
RELABELED = 1
"""a failed online episode relabeled to a reached goal (Eq. 3)"""
REDUCTION = 2
"""a stitched two-segment episode from task reduction (Eq. 4)"""
NUM_PROVENANCES = 3


def tree_where(cond: jax.Array, x: Any, y: Any) -> Any:
    """Leafwise ``where(cond, x, y)``; ``cond`` ``[N]`` broadcasts over trailing axes."""

    def pick(a, b):
        c = jnp.reshape(cond, cond.shape + (1,) * (a.ndim - cond.ndim))
        return jnp.where(c, a, b)

    return jax.tree.map(pick, x, y)


@struct.dataclass
class EpisodeStart:
    """How an episode began (per env slot: leading ``[B]`` axis when batched).

    Attributes:
      snapshot: ``envs_mjx.base.Snapshot`` of the first state.
      goal: the episode's desired goal, ``[G]``.
      achieved_goal: the achieved goal of the first state, ``[G]``.
    """

    snapshot: Snapshot
    goal: jax.Array
    achieved_goal: jax.Array


def episode_start(env: GoalEnv, state: State) -> EpisodeStart:
    """The ``EpisodeStart`` of ``state`` (an episode's first state; unbatched)."""
    return EpisodeStart(
        snapshot=env.snapshot(state),
        goal=state.info["goal"],
        achieved_goal=state.info["achieved_goal"],
    )


@struct.dataclass
class Episodes:
    """A batch of ``N`` episodes of at most ``L`` steps.

    Attributes:
      obs: observation before each step, ``[N, L, O]`` (goal slice = ``goal``).
      action: the policy's action (int bins or floats), ``[N, L, ...]``.
      achieved_goal: achieved goal after each step, ``[N, L, G]``.
      reward: sparse reward after each step under ``goal``, ``[N, L]``.
      mask: step is part of the episode, ``[N, L]`` bool (``t < length``).
      length: number of valid steps, ``[N]`` int32.
      goal: desired goal, ``[N, G]``.
      success: the episode reached ``goal`` at its last step, ``[N]`` bool.
      start: snapshot of the first state (pytree, leaves ``[N, ...]``).
      start_achieved_goal: achieved goal of the first state, ``[N, G]``.
      provenance: ``ONLINE``, ``RELABELED`` or ``REDUCTION``, ``[N]`` int32.
    """

    obs: jax.Array
    action: jax.Array
    achieved_goal: jax.Array
    reward: jax.Array
    mask: jax.Array
    length: jax.Array
    goal: jax.Array
    success: jax.Array
    start: Snapshot
    start_achieved_goal: jax.Array
    provenance: jax.Array

    @property
    def num(self) -> int:
        return self.length.shape[0]

    @property
    def max_length(self) -> int:
        return self.mask.shape[1]


def empty_episodes(
    num: int,
    length: int,
    obs: jax.Array,
    action: jax.Array,
    goal: jax.Array,
    snapshot: Snapshot,
) -> Episodes:
    """``num`` all-zero episodes of ``length`` steps, shaped after unbatched examples.

    Args:
      num, length: static sizes ``N`` and ``L``.
      obs, action, goal: example arrays (or ShapeDtypeStructs) ``[O]``, ``[...]``,
        ``[G]``; only shape and dtype are used.
      snapshot: an unbatched example Snapshot.
    """

    def zeros(x, lead):
        return jnp.zeros(lead + tuple(x.shape), x.dtype)

    return Episodes(
        obs=zeros(obs, (num, length)),
        action=zeros(action, (num, length)),
        achieved_goal=zeros(goal, (num, length)),
        reward=jnp.zeros((num, length), jnp.float32),
        mask=jnp.zeros((num, length), bool),
        length=jnp.zeros((num,), jnp.int32),
        goal=zeros(goal, (num,)),
        success=jnp.zeros((num,), bool),
        start=jax.tree.map(lambda x: zeros(x, (num,)), snapshot),
        start_achieved_goal=zeros(goal, (num,)),
        provenance=jnp.zeros((num,), jnp.int32),
    )


def step_mask(length: jax.Array, max_length: int) -> jax.Array:
    """``[N, L]`` bool: ``t < length[n]``."""
    return jnp.arange(max_length)[None, :] < length[:, None]


def zero_padding(episodes: Episodes) -> Episodes:
    """Sets every per-step field to 0 past each episode's ``length``; fixes ``mask``."""
    mask = step_mask(episodes.length, episodes.max_length)

    def clean(x):
        return jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 2)), x, jnp.zeros_like(x))

    return episodes.replace(
        obs=clean(episodes.obs),
        action=clean(episodes.action),
        achieved_goal=clean(episodes.achieved_goal),
        reward=clean(episodes.reward),
        mask=mask,
    )


# --------------------------------------------------------------------- store
@struct.dataclass
class EpisodeStore:
    """A ring buffer of ``C`` whole episodes.

    Attributes:
      data: the episodes, leaves ``[C, ...]``.
      valid: slot holds an episode, ``[C]`` bool.
      next_index: slot the next episode goes to, int32 scalar.
      added: episodes added so far per provenance (cumulative, for logging),
        ``[NUM_PROVENANCES]`` int32.
    """

    data: Episodes
    valid: jax.Array
    next_index: jax.Array
    added: jax.Array

    @property
    def capacity(self) -> int:
        return self.valid.shape[0]


def store_init(
    capacity: int,
    length: int,
    obs: jax.Array,
    action: jax.Array,
    goal: jax.Array,
    snapshot: Snapshot,
) -> EpisodeStore:
    """An empty store of ``capacity`` episodes of ``length`` steps (see ``empty_episodes``)."""
    return EpisodeStore(
        data=empty_episodes(capacity, length, obs, action, goal, snapshot),
        valid=jnp.zeros((capacity,), bool),
        next_index=jnp.zeros((), jnp.int32),
        added=jnp.zeros((NUM_PROVENANCES,), jnp.int32),
    )


def ring_slots(next_index: jax.Array, keep: jax.Array, capacity: int) -> jax.Array:
    """Ring slot of each kept row, ``[N]`` int32; ``capacity`` (out of bounds) where
    the row is not written.

    Kept rows take consecutive slots from ``next_index`` in batch order; when more
    than ``capacity`` are kept only the last ``capacity`` get a slot, so the written
    slots are distinct (a scatter with duplicate indices has no defined order).
    """
    keep = keep.astype(bool)
    rank = jnp.cumsum(keep.astype(jnp.int32)) - 1
    count = jnp.sum(keep.astype(jnp.int32))
    written = keep & (rank >= count - capacity)
    return jnp.where(written, (next_index + rank) % capacity, capacity).astype(jnp.int32)


def store_add(store: EpisodeStore, episodes: Episodes, keep: jax.Array) -> EpisodeStore:
    """Writes the kept episodes of a batch, newest overwriting oldest.

    Kept episodes take consecutive ring slots in batch order starting at
    ``next_index``; if more than ``C`` are kept only the last ``C`` are written.
    Static shapes: ranks by cumsum, one out-of-bounds-dropping scatter per leaf.

    Args:
      store: ``EpisodeStore`` of capacity ``C`` and episode length ``L``.
      episodes: ``Episodes`` ``[N, L, ...]`` (same ``L``).
      keep: ``[N]`` bool, which episodes to write.

    Returns:
      The updated store.
    """
    if episodes.max_length != store.data.max_length:
        raise ValueError(
            f"episode length {episodes.max_length} != store length {store.data.max_length}"
        )
    cap = store.capacity
    keep = keep.astype(bool)
    index = ring_slots(store.next_index, keep, cap)
    count = jnp.sum(keep.astype(jnp.int32))
    data = jax.tree.map(lambda s, e: s.at[index].set(e, mode="drop"), store.data, episodes)
    added = store.added + jnp.zeros((NUM_PROVENANCES,), jnp.int32).at[episodes.provenance].add(
        keep.astype(jnp.int32), mode="drop"
    )
    return store.replace(
        data=data,
        valid=store.valid.at[index].set(True, mode="drop"),
        next_index=((store.next_index + count) % cap).astype(jnp.int32),
        added=added,
    )


def store_clear(store: EpisodeStore) -> EpisodeStore:
    """Marks every slot empty (the cumulative ``added`` counters are kept)."""
    return store.replace(
        valid=jnp.zeros_like(store.valid), next_index=jnp.zeros_like(store.next_index)
    )


def provenance_counts(store: EpisodeStore) -> jax.Array:
    """Valid episodes now in the store per provenance, ``[NUM_PROVENANCES]`` int32."""
    return (
        jnp.zeros((NUM_PROVENANCES,), jnp.int32)
        .at[store.data.provenance]
        .add(store.valid.astype(jnp.int32), mode="drop")
    )


def store_valid_steps(store: EpisodeStore) -> jax.Array:
    """``[C, L]`` bool: valid steps of valid episodes (what BC trains on)."""
    return store.valid[:, None] & store.data.mask


# ----------------------------------------------------------------- assembler
@struct.dataclass
class EpisodeAssembler:
    """The episode in progress in each of ``B`` env slots.

    Attributes:
      current: ``Episodes`` ``[B, L, ...]``; ``length`` is the number of steps
        recorded so far, ``goal``/``start``/``start_achieved_goal`` describe the
        episode's first state. Entries past ``length`` are stale and ignored.
    """

    current: Episodes


def assembler_init(
    start: EpisodeStart, length: int, obs: jax.Array, action: jax.Array
) -> EpisodeAssembler:
    """An assembler whose slots begin the episodes described by ``start``.

    Args:
      start: ``EpisodeStart`` with leaves ``[B, ...]`` (e.g. ``jax.vmap(partial(
        episode_start, env))(states)``).
      length: ``L``, the env's episode length (static).
      obs, action: unbatched examples (shape/dtype only) of one observation and one
        policy action.
    """
    num = start.goal.shape[0]
    snap0 = jax.tree.map(lambda x: x[0], start.snapshot)
    current = empty_episodes(num, length, obs, action, start.goal[0], snap0)
    current = current.replace(
        goal=start.goal, start=start.snapshot, start_achieved_goal=start.achieved_goal
    )
    return EpisodeAssembler(current=current)


def assembler_step(
    asm: EpisodeAssembler,
    obs: jax.Array,
    action: jax.Array,
    achieved_goal: jax.Array,
    success: jax.Array,
    done: jax.Array,
    next_start: EpisodeStart,
) -> tuple[EpisodeAssembler, Episodes, jax.Array]:
    """Records one env step in every slot and emits the episodes that ended.

    Args:
      asm: the assembler, ``B`` slots of length ``L``.
      obs: observation before the step, ``[B, O]``.
      action: policy action taken, ``[B, ...]``.
      achieved_goal: achieved goal after the step (before any auto-reset), ``[B, G]``.
      success: 0/1 success after the step (= the sparse reward), ``[B]``.
      done: the episode ended at this step (success or time limit), ``[B]``. A slot
        that reaches ``L`` steps is ended too.
      next_start: ``EpisodeStart`` ``[B]`` of the state each slot continues from
        after the step; read only where the episode ended (the auto-reset state).

    Returns:
      ``(asm, finished, ended)``: the updated assembler; ``finished``, ``Episodes``
      ``[B, L, ...]`` holding each slot's episode as it stands after this step
      (zero-padded, ``success`` and ``provenance = ONLINE`` filled in); and
      ``ended`` ``[B]`` bool, which of them really ended (the only ones to store).
    """
    cur = asm.current
    slots = jnp.arange(cur.num)
    t = cur.length
    success = success.astype(jnp.float32)
    cur = cur.replace(
        obs=cur.obs.at[slots, t].set(obs),
        action=cur.action.at[slots, t].set(action),
        achieved_goal=cur.achieved_goal.at[slots, t].set(achieved_goal),
        reward=cur.reward.at[slots, t].set(success),
        length=t + 1,
    )
    ended = done.astype(bool) | (t + 1 >= cur.max_length)
    finished = zero_padding(cur).replace(
        success=success > 0.5, provenance=jnp.full_like(cur.provenance, ONLINE)
    )
    # per-step buffers are left as they are: entries past ``length`` are ignored
    new = cur.replace(
        length=jnp.where(ended, 0, cur.length),
        goal=tree_where(ended, next_start.goal, cur.goal),
        start=tree_where(ended, next_start.snapshot, cur.start),
        start_achieved_goal=tree_where(ended, next_start.achieved_goal, cur.start_achieved_goal),
    )
    return asm.replace(current=new), finished, ended


def record_env_step(env: GoalEnv, asm: EpisodeAssembler, obs: jax.Array, action: jax.Array,
                    next_state: State) -> tuple[EpisodeAssembler, Episodes, jax.Array]:
    """``assembler_step`` for one step of the auto-resetting envs: ``obs`` and
    ``action`` before it, ``next_state`` ``[B]`` after it (its ``final_achieved_goal``,
    ``success`` and ``done``, and the starts of the states the slots continue from).
    ``env`` is the GoalEnv that ``AutoReset`` wraps (its snapshots)."""
    info = next_state.info
    starts = jax.vmap(partial(episode_start, env))(next_state)
    return assembler_step(asm, obs, action, info["final_achieved_goal"], info["success"],
                          next_state.done, starts)


def route_finished(
    demos: EpisodeStore, failures: EpisodeStore, finished: Episodes, ended: jax.Array
) -> tuple[EpisodeStore, EpisodeStore]:
    """Adds the ended successful episodes to ``demos`` and the ended failed ones to
    ``failures`` (``finished``/``ended`` as returned by ``assembler_step``)."""
    ended = ended.astype(bool)
    demos = store_add(demos, finished, ended & finished.success)
    failures = store_add(failures, finished, ended & ~finished.success)
    return demos, failures
