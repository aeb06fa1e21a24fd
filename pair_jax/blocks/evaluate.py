"""Success on freshly sampled tasks and on an env's named tasks (e.g. AntMaze 'hard').

``make_evaluate`` builds the evaluation that the trainer jits and calls between calls
(``pair-jax evaluate`` runs it on a saved run). ``play`` is the one evaluation loop of every policy: it
steps an ``Actor`` (carry in, carry out), so a decision transformer plays with its
episode history as its carry and a feed-forward policy with none.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs_mjx.base import GoalEnv
from pair_jax.blocks.rollout import ENDED
from pair_jax.nets.actor import Actor, actor_of
from pair_jax.nets.networks import Networks


def start_states(env: GoalEnv, rng: jax.Array, num_episodes: int, task: str | None = None,
                 task_params=None):
    """First states of ``num_episodes`` episodes: fresh tasks (drawn with ``task_params``,
    default the env's own), or all on the named ``task``."""
    keys = jax.random.split(rng, num_episodes)
    if task is None:
        return jax.vmap(env.reset, in_axes=(0, None))(keys, task_params)
    start, goal = env.task(task)
    return jax.vmap(lambda k: env.reset_task(k, start, goal))(keys)


def play(env: GoalEnv, actor: Actor | Networks, params, state, rng, steps: int,
         deterministic: bool = True, record=None):
    """Steps a batch of episodes ``steps`` times without auto-reset.

    ``actor``: an ``Actor`` (carry in, carry out), or networks (``actor_of(nets,
    deterministic)``). Returns ``(solved [E], length [E], recorded)``: whether each
    episode reached its goal before it ended, its length, and ``record(state)`` of
    every step stacked on a leading time axis (``None`` if ``record`` is None).
    """
    actor = actor_of(actor, deterministic)
    num_episodes = state.obs.shape[0]

    def body(carry, key):
        state, ended, solved, length, policy_carry = carry
        policy_carry, env_action = actor.act(params, policy_carry, state, key)
        state = jax.vmap(env.step)(state, env_action)
        live = ~ended
        solved = solved | (live & (state.info["success"] > 0.5))
        length = length + live.astype(jnp.int32)
        ended = ended | (state.done > 0.5)
        return ((state, ended, solved, length, policy_carry),
                (None if record is None else record(state)))

    init = (
        state,
        jnp.zeros(num_episodes, bool),
        jnp.zeros(num_episodes, bool),
        jnp.zeros(num_episodes, jnp.int32),
        actor.init(params, state, steps),
    )
    (_, _, solved, length, _), recorded = jax.lax.scan(body, init, jax.random.split(rng, steps))
    return solved, length, recorded


def distance_band_names(edges: tuple[float, ...]) -> list[str]:
    """The bands ``edges`` cut start-goal distances into: ``['0_4', '4_8', '8_16',
    '16_inf']`` for ``(4, 8, 16)``; none for no edges."""
    if not edges:
        return []
    cuts = [0.0, *edges, float("inf")]
    return [f"{lo:g}_{hi:g}" for lo, hi in zip(cuts[:-1], cuts[1:])]


def band_success(env: GoalEnv, start_state, solved: jax.Array) -> dict[str, jax.Array]:
    """Success by the start-goal distance of each episode's first state, in the bands of
    ``env.distance_bands``: ``dist_<band>/success`` (0 where a band holds no episode) and
    ``dist_<band>/tasks`` (its share of the episodes)."""
    names = distance_band_names(env.distance_bands)
    if not names:
        return {}
    dist = env.goal_distance(start_state.info["achieved_goal"], start_state.info["goal"])
    band = jnp.searchsorted(jnp.asarray(env.distance_bands, dist.dtype), dist, side="right")
    out = {}
    for i, name in enumerate(names):
        inside = band == i
        count = inside.sum()
        out[f"dist_{name}/success"] = (solved & inside).sum() / jnp.maximum(count, 1)
        out[f"dist_{name}/tasks"] = count / dist.shape[0]
    return out


def make_evaluate(env: GoalEnv, nets, num_episodes: int, deterministic: bool = True):
    """``evaluate(params, rng, task=None, task_params=None) -> {'success', ...}``.

    Runs ``num_episodes`` episodes to their end (success or time limit) without
    auto-reset, the policy being ``actor_of(nets, deterministic)`` (every kind of
    network, phasic DT's included); ``task`` names one of ``env.tasks`` (every episode
    then starts on that task), ``None`` samples each episode's task afresh, from
    ``task_params`` (e.g. one curriculum level's one-hot probabilities) or the env's
    default. Returns the success rate, the mean ``episode_length``, the env's
    ``episode_diagnostics`` where each episode ended, averaged (``ended/<name>``), and
    success by start-goal distance (``band_success``).
    """
    actor = actor_of(nets, deterministic)

    def diagnostics(state):
        return jax.vmap(env.episode_diagnostics)(state)

    def evaluate(params, rng, task: str | None = None, task_params=None):
        k_reset, k_run = jax.random.split(rng)
        state = start_states(env, k_reset, num_episodes, task, task_params)
        solved, length, diag = play(env, actor, params, state, k_run, env.episode_length,
                                    record=diagnostics)
        last = jnp.maximum(length - 1, 0)  # each episode's last step
        ended = {f"{ENDED}{k}": jnp.take_along_axis(v, last[None], axis=0)[0].mean()
                 for k, v in diag.items()}
        return {"success": solved.mean(), "episode_length": length.mean(), **ended,
                **band_success(env, state, solved)}

    return evaluate
