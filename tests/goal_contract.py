"""Shared checks of the GoalEnv contract for envs whose success is the goal reward."""

from __future__ import annotations

from types import SimpleNamespace

import jax
import numpy as np


def batched_fns(env) -> SimpleNamespace:
    """Jitted, vmapped env functions (reset, reset_task, step, restore, sample, project),
    built once per test module."""
    return SimpleNamespace(
        reset=jax.jit(jax.vmap(env.reset)),
        reset_task=jax.jit(jax.vmap(env.reset_task)),
        step=jax.jit(jax.vmap(env.step)),
        restore=jax.jit(jax.vmap(env.restore)),
        sample=jax.jit(jax.vmap(env.sample_task)),
        project=jax.jit(lambda sub: env.project_subgoal(None, sub)),
    )


def random_rollout(fns, actions) -> list:
    """A reset batch (``PRNGKey(0)``) and one state per action of ``actions [n, B, A]``."""
    state = fns.reset(jax.random.split(jax.random.PRNGKey(0), actions.shape[1]))
    states = [state]
    for a in actions:
        state = fns.step(state, a)
        states.append(state)
    return states


def assert_success_is_reward(env, states) -> None:
    """Task reduction judges by ``env.success`` and stops at ``env.task_time_limit``; for
    an env whose success is the goal reward they must be ``reward(achieved, goal)`` under
    any goal and ``episode_length``, so that its reduction is as before. ``states``: batched
    states, the first skipped (a reset)."""
    for s in states[1:]:
        achieved = s.info["achieved_goal"]
        for goal in (s.info["goal"], achieved, achieved + 0.04, achieved + 1.0):
            np.testing.assert_array_equal(jax.vmap(env.success)(s, goal),
                                          env.reward(achieved, goal))
        np.testing.assert_array_equal(jax.vmap(env.success)(s, s.info["goal"]), s.info["success"])
        assert int(env.task_time_limit(s)) == env.episode_length


def assert_imagine_moves_only_the_xy(env, state, subgoal) -> None:
    """``imagine`` of a body whose observation starts with its xy (the achieved goal):
    the sub-goal written there, every other entry as it was (batched ``state``)."""
    img = jax.vmap(env.imagine)(state, subgoal)
    np.testing.assert_array_equal(img[:, :2], subgoal)
    np.testing.assert_array_equal(img[:, 2:], state.obs[:, 2:])


def tiny_pair_config(cfg, runs_dir, episode_length: int):
    """An env preset's PAIR at tiny sizes: 8 envs, an online phase of two episodes of
    ``episode_length`` steps each (the env option), 16-unit networks, small stores and CEM."""
    from pair_jax import config

    return config.replace(cfg, **{
        "ppo.num_envs": 8, "ppo.unroll_length": episode_length, "ppo.num_minibatches": 2,
        "ppo.num_epochs": 1, "network.policy_hidden": (16,), "network.value_hidden": (16,),
        "pair.online_steps": 2 * 8 * episode_length, "pair.stores.demo_capacity": 64,
        "pair.stores.failure_capacity": 16, "pair.reduction.cem.population": 32,
        "pair.bc.epochs": 1, "pair.bc.batch_size": 32, "run.runs_dir": str(runs_dir),
        "env_options": (f"episode_length={episode_length}",)})
