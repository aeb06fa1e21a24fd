"""Success on freshly sampled tasks and on an env's named tasks (e.g. AntMaze 'hard').

``python -m pair_jax.evaluate runs/<name>`` loads a run's last checkpoint and
prints its success rate; ``make_evaluate`` builds the jitted evaluation that the
trainer calls between phases.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs_mjx.base import GoalEnv
from pair_jax.networks import Networks


def start_states(env: GoalEnv, rng: jax.Array, num_episodes: int, task: str | None = None,
                 task_params=None):
    """First states of ``num_episodes`` episodes: fresh tasks (drawn with ``task_params``,
    default the env's own), or all on the named ``task``."""
    keys = jax.random.split(rng, num_episodes)
    if task is None:
        return jax.vmap(env.reset, in_axes=(0, None))(keys, task_params)
    start, goal = env.task(task)
    return jax.vmap(lambda k: env.reset_task(k, start, goal))(keys)


def play(env: GoalEnv, nets: Networks, params, state, rng, steps: int, deterministic: bool = True,
         record=None):
    """Steps a batch of episodes ``steps`` times without auto-reset.

    Returns ``(solved [E], length [E], recorded)``: whether each episode reached its
    goal before it ended, its length, and ``record(state)`` of every step stacked on
    a leading time axis (``None`` if ``record`` is None).
    """
    num_episodes = state.obs.shape[0]

    def body(carry, key):
        state, ended, solved, length = carry
        _, env_action, _ = nets.act(params, state.obs, key, deterministic)
        state = jax.vmap(env.step)(state, env_action)
        live = ~ended
        solved = solved | (live & (state.info["success"] > 0.5))
        length = length + live.astype(jnp.int32)
        ended = ended | (state.done > 0.5)
        return (state, ended, solved, length), (None if record is None else record(state))

    init = (
        state,
        jnp.zeros(num_episodes, bool),
        jnp.zeros(num_episodes, bool),
        jnp.zeros(num_episodes, jnp.int32),
    )
    (_, _, solved, length), recorded = jax.lax.scan(body, init, jax.random.split(rng, steps))
    return solved, length, recorded


def make_evaluate(env: GoalEnv, nets: Networks, num_episodes: int, deterministic: bool = True):
    """``evaluate(params, rng, task=None, task_params=None) -> {'success', 'episode_length'}``.

    Runs ``num_episodes`` episodes to their end (success or time limit) without
    auto-reset; ``task`` names one of ``env.tasks`` (every episode then starts on
    that task), ``None`` samples each episode's task afresh, from ``task_params``
    (e.g. one curriculum level's one-hot probabilities) or the env's default.
    """

    def evaluate(params, rng, task: str | None = None, task_params=None):
        k_reset, k_run = jax.random.split(rng)
        state = start_states(env, k_reset, num_episodes, task, task_params)
        solved, length, _ = play(env, nets, params, state, k_run, env.episode_length, deterministic)
        return {"success": solved.mean(), "episode_length": length.mean()}

    return evaluate


def main(argv: list[str] | None = None) -> None:
    """CLI: evaluate a run directory's latest checkpoint."""
    from pair_jax import cli

    cli.main(["evaluate", *(argv if argv is not None else __import__("sys").argv[1:])])


if __name__ == "__main__":
    main()
