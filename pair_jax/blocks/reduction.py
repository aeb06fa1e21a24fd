"""Task reduction (paper Sec. 4.2, Eq. 4): sub-goal search and two-segment execution.

For a failed task ``(s_0, g)``:

1. ``search_subgoal``: ``s_B* = argmax_{s_B} V(s_0, s_B) (+) V(s_B, g)`` with a
   jitted cross-entropy method over the env's sub-goal box (``cem_maximize``; one
   iteration of uniform samples is the authors' random shooting). ``V(s_0, s_B)``
   is the value of ``s_0``'s observation relabeled to goal ``s_B``; ``V(s_B, g)`` the
   value of ``env.imagine(s_0, s_B)`` (``s_0`` with its goal object moved to ``s_B``)
   under goal ``g``. ``(+)`` is "product" (paper) or "min" (authors' code).
2. ``execute_reduction``: restore ``s_0`` with goal ``s_B``, run the policy until
   ``s_B`` is reached, switch the goal to ``g`` and continue; one time limit, the
   restored task's own (``env.task_time_limit``), covers both segments. "Reached" is
   the env's own success under that goal (``env.success``: for stacking the cube in
   place, the hand away and the cube at rest), not the goal-position reward. The
   stitched trajectory, every observation relabeled to ``g``, is a demonstration for
   ``g`` when ``g`` is reached. Its env steps count toward the sample budget whether
   it succeeds or not.

Everything is for one task, with static shapes; ``reduce_tasks`` vmaps it over many.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from envs_mjx.base import GoalEnv, Snapshot, State
from pair_jax.config import COMPOSITIONS, ReductionConfig
from pair_jax.hyper import Hyper
from pair_jax.blocks.cem import cem_maximize
from pair_jax.blocks.episodes import REDUCTION, Episodes, zero_padding

ValueFn = Callable[[jax.Array], jax.Array]
"""``obs [..., O] -> V_s [...]`` (sparse-reward value, about [0, 1])"""
ActFn = Callable[[jax.Array, jax.Array], tuple[Any, jax.Array]]
"""``(obs [N, O], rng) -> (policy_action [N, ...], env_action [N, A])``"""


def compose(first: jax.Array, second: jax.Array, op: str) -> jax.Array:
    """Composed value ``V(s_0, s_B) (+) V(s_B, g)``: "product" (paper) or "min" (code).

    Both values are first clipped to ``[0, 1]``, the range of the sparse 0/1 value
    (a critic's raw estimates leave it, most often early in training; unclipped, two
    negative estimates would multiply to a high score).
    """
    first = jnp.clip(first, 0.0, 1.0)
    second = jnp.clip(second, 0.0, 1.0)
    if op == "product":
        return first * second
    if op == "min":
        return jnp.minimum(first, second)
    raise ValueError(f"unknown composition {op!r}; known: {COMPOSITIONS}")


# ------------------------------------------------------------ sub-goal search
def with_goal(env: GoalEnv, state: State, goal: jax.Array) -> State:
    """``state`` toward another desired ``goal`` (``info['goal']`` and obs rewritten)."""
    return state.replace(obs=env.relabel(state.obs, goal), info={**state.info, "goal": goal})


def composed_values(
    env: GoalEnv, value_fn: ValueFn, state: State, subgoals: jax.Array, composition: str
) -> jax.Array:
    """Eq. 4's score of candidate sub-goals ``[P, G]`` from ``state`` (goal g), ``[P]``.

    Candidates are first moved into the feasible set by ``env.project_subgoal``.
    """
    subgoals = jax.vmap(env.project_subgoal, in_axes=(None, 0))(state, subgoals)
    obs0 = jnp.broadcast_to(state.obs, (subgoals.shape[0],) + state.obs.shape)
    v_first = value_fn(env.relabel(obs0, subgoals))
    v_second = value_fn(jax.vmap(env.imagine, in_axes=(None, 0))(state, subgoals))
    return compose(v_first, v_second, composition)


def search_subgoal(
    env: GoalEnv,
    value_fn: ValueFn,
    start_state: State,
    goal: jax.Array,
    rng: jax.Array,
    cfg: ReductionConfig,
    hp: Hyper,
) -> tuple[jax.Array, jax.Array]:
    """The best sub-goal for the task ``(start_state, goal)`` (one task, unbatched).

    Args:
      env: the GoalEnv.
      value_fn: ``obs [..., O] -> [...]``, the sparse value ``V_s``.
      start_state: the task's first state (e.g. ``env.restore(snapshot, goal)``).
      goal: the final goal ``g`` ``[G]`` (written into the state before scoring).
      rng: PRNG key for the CEM.
      cfg: composition and CEM settings.
      hp: the numbers (``hp.cem_init_std``, the CEM's first-population noise).

    Returns:
      ``(subgoal [G], score [])``: the projected maximiser and its composed value.
    """
    state = with_goal(env, start_state, goal)
    low, high = env.subgoal_bounds(state)
    c = cfg.cem
    best, score = cem_maximize(
        lambda x: composed_values(env, value_fn, state, x, cfg.composition),
        low,
        high,
        rng,
        population=c.population,
        elite_frac=c.elite_frac,
        iterations=c.iterations,
        init_std=hp.cem_init_std,
    )
    return env.project_subgoal(state, best), score


# ------------------------------------------------------------------ execution
@struct.dataclass
class ReductionResult:
    """The outcome of executing one reduced task (leading ``[N]`` axis when vmapped).

    Attributes:
      episode: the stitched episode in the store format (``L = horizon``), relabeled
        to ``g`` on every step, provenance ``REDUCTION``.
      success: ``g`` was reached within the horizon, bool.
      reached_subgoal: the sub-goal was reached (on the way to ``g`` or at the start).
      env_steps: env steps consumed, int32 (count toward the sample budget).
    """

    episode: Episodes
    success: jax.Array
    reached_subgoal: jax.Array
    env_steps: jax.Array


@struct.dataclass
class _ExecCarry:
    state: State
    toward_goal: jax.Array  # second segment: heading for g
    finished: jax.Array
    success: jax.Array
    steps: jax.Array


def _switch_goal(env: GoalEnv, state: State, goal: jax.Array, switch: jax.Array) -> State:
    """Where ``switch``: the same physical state, now heading for ``goal`` and not done.

    Only the observation, goal, done and success fields are selected, never the
    (possibly large) physics state.
    """
    zero = jnp.zeros_like(state.done)
    info = {
        **state.info,
        "goal": jnp.where(switch, goal, state.info["goal"]),
        "success": jnp.where(switch, zero, state.info["success"]),
    }
    return state.replace(
        obs=jnp.where(switch, env.relabel(state.obs, goal), state.obs),
        done=jnp.where(switch, zero, state.done),
        info=info,
    )


def execute_reduction(
    env: GoalEnv,
    act_fn: ActFn,
    snapshot: Snapshot,
    subgoal: jax.Array,
    goal: jax.Array,
    rng: jax.Array,
    horizon: int,
) -> ReductionResult:
    """Runs the policy from ``snapshot`` to ``subgoal``, then to ``goal`` (one task).

    The env must be the bare GoalEnv (no auto-reset wrapper): its own ``done`` is
    ignored here; the episode ends when ``goal`` is reached (in either segment, by
    ``env.success``) or after the restored task's time limit
    (``env.task_time_limit``, at most ``horizon``) in all. Static shapes: a
    ``lax.scan`` of ``horizon`` steps; past the end the env keeps stepping, but those
    steps are masked out and not counted.

    Args:
      env: the GoalEnv.
      act_fn: ``(obs [N, O], rng) -> (policy_action [N, ...], env_action [N, A])``,
        called with ``N = 1``; the policy sees the goal of the current segment.
      snapshot: the task's first state (unbatched Snapshot).
      subgoal: ``s_B``, ``[G]``.
      goal: the final goal ``g``, ``[G]``.
      rng: PRNG key for the policy.
      horizon: the buffer length (static): at most this many steps for both
        segments together; to go into an ``EpisodeStore`` it must equal the store's
        episode length. The task's own time limit stops the episode earlier.

    Returns:
      A ``ReductionResult`` (reward 1 at the last step exactly when successful).
    """
    state0 = env.restore(snapshot, subgoal)
    # the achieved goal under g (stacking's names the goal's cube), for relabeling
    start_achieved = env.restore(snapshot, goal).info["achieved_goal"]
    limit = jnp.minimum(env.task_time_limit(state0), horizon)
    at_subgoal = env.success(state0, subgoal) > 0.5
    state0 = _switch_goal(env, state0, goal, at_subgoal)
    carry = _ExecCarry(
        state=state0,
        toward_goal=at_subgoal,
        finished=jnp.zeros((), bool),
        success=jnp.zeros((), bool),
        steps=jnp.zeros((), jnp.int32),
    )

    def step(c: _ExecCarry, key):
        active = ~c.finished
        policy_action, env_action = act_fn(c.state.obs[None], key)
        policy_action = jax.tree.map(lambda a: a[0], policy_action)
        nxt = env.step(c.state, env_action[0])
        reached_goal = env.success(nxt, goal) > 0.5
        switch = ~c.toward_goal & ~reached_goal & (env.success(nxt, subgoal) > 0.5)
        nxt = _switch_goal(env, nxt, goal, switch)
        achieved = nxt.info["achieved_goal"]
        steps = c.steps + active.astype(jnp.int32)
        record = (
            env.relabel(c.state.obs, goal),
            policy_action,
            achieved,
            reached_goal.astype(jnp.float32),
        )
        c = _ExecCarry(
            state=nxt,
            toward_goal=c.toward_goal | (active & switch),
            finished=c.finished | (active & (reached_goal | (steps >= limit))),
            success=c.success | (active & reached_goal),
            steps=steps,
        )
        return c, record

    keys = jax.random.split(rng, horizon)
    final, (obs, action, achieved, reward) = jax.lax.scan(step, carry, keys)
    episode = Episodes(
        obs=obs,
        action=action,
        achieved_goal=achieved,
        reward=reward,
        mask=jnp.arange(horizon) < final.steps,
        length=final.steps,
        goal=goal,
        success=final.success,
        start=snapshot,
        start_achieved_goal=start_achieved,
        provenance=jnp.asarray(REDUCTION, jnp.int32),
    )
    episode = jax.tree.map(lambda x: x[0], zero_padding(jax.tree.map(lambda x: x[None], episode)))
    return ReductionResult(
        episode=episode,
        success=final.success,
        reached_subgoal=final.toward_goal,
        env_steps=final.steps,
    )


def reduce_tasks(
    env: GoalEnv,
    act_fn: ActFn,
    value_fn: ValueFn,
    snapshots: Snapshot,
    goals: jax.Array,
    rng: jax.Array,
    cfg: ReductionConfig,
    hp: Hyper,
    valid: jax.Array | None = None,
) -> tuple[ReductionResult, jax.Array, jax.Array]:
    """Search and execute task reduction for ``N`` failed tasks at once.

    Args:
      snapshots: first states, Snapshot leaves ``[N, ...]`` (a failure store's
        ``data.start``).
      goals: ``[N, G]`` final goals (``data.goal``).
      valid: optional ``[N]`` bool; invalid tasks are computed but yield no success
        and consume no env steps.
      (others as in ``search_subgoal`` / ``execute_reduction``; the horizon is
      ``cfg.horizon`` or ``env.episode_length``.)

    Returns:
      ``(results, subgoals [N, G], scores [N])``; keep ``results.episode`` where
      ``results.success`` and add ``sum(results.env_steps)`` to the sample count.
    """
    horizon = cfg.horizon or env.episode_length
    num = goals.shape[0]
    rng_search, rng_exec = jax.random.split(rng)

    def one(snapshot, goal, key_search, key_exec):
        start = env.restore(snapshot, goal)
        subgoal, score = search_subgoal(env, value_fn, start, goal, key_search, cfg, hp)
        return (
            execute_reduction(env, act_fn, snapshot, subgoal, goal, key_exec, horizon),
            subgoal,
            score,
        )

    results, subgoals, scores = jax.vmap(one)(
        snapshots, goals, jax.random.split(rng_search, num), jax.random.split(rng_exec, num)
    )
    if valid is not None:
        valid = valid.astype(bool)
        results = results.replace(
            success=results.success & valid,
            reached_subgoal=results.reached_subgoal & valid,
            env_steps=jnp.where(valid, results.env_steps, 0),
            episode=results.episode.replace(success=results.episode.success & valid),
        )
    return results, subgoals, scores
