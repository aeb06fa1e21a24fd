"""Wrappers over a single (unbatched) GoalEnv; vmap the wrapped functions to batch.

``AutoReset`` starts a *fresh* task from the env's task distribution whenever an
episode ends (brax's ``AutoResetWrapper`` replays the first state instead, which
PAIR cannot use: every episode must be a new task). It keeps the true last
observation of the ended episode in ``info['final_obs']`` so that a learner can
bootstrap a truncated episode from it and compute value differences on it.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from brax.envs.base import Wrapper

from envs_mjx.base import GoalEnv, State
from envs_mjx.physics import OVERFLOW_KEY, select


class AutoReset(Wrapper):
    """On ``done``, replace the state with a fresh task's first state.

    ``state.info`` gains ``rng`` (the key for future resets), ``task_params`` (the
    task distribution's parameters, which a curriculum may change between calls)
    ``final_obs`` / ``final_achieved_goal`` (before any reset) and ``final_diagnostics``
    (the env's ``episode_diagnostics`` of the state before any reset). ``reward``, ``done``,
    ``success`` and ``truncation`` still describe the transition that just ended;
    ``obs``, ``goal``, ``steps`` and the physics describe the new episode.
    """

    env: GoalEnv

    def reset(self, rng: jax.Array, task_params: Any = None) -> State:
        if task_params is None:
            task_params = self.env.default_task_params()
        rng, key = jax.random.split(rng)
        state = self.env.reset(key, task_params)
        info = {**state.info, "rng": rng, "task_params": task_params, "final_obs": state.obs,
                "final_achieved_goal": state.info["achieved_goal"],
                "final_diagnostics": self.env.episode_diagnostics(state)}
        return state.replace(info=info)

    def step(self, state: State, action: jax.Array) -> State:
        state = self.env.step(state, action)
        rng, key = jax.random.split(state.info["rng"])
        fresh = self.env.reset(key, state.info["task_params"])
        done = state.done > 0.5  # a scalar: this wrapper runs per env, under vmap

        def pick(new, old):
            return jnp.where(done, new, old)

        # the data's own where: under impl=warp its contact pool is shared by all envs
        physics = select(done, fresh.pipeline_state, state.pipeline_state)
        info = dict(state.info)
        for name in set(fresh.info) - _TRANSITION_KEYS:
            info[name] = jax.tree_util.tree_map(pick, fresh.info[name], state.info[name])
        info.update(rng=rng, final_obs=state.obs, final_achieved_goal=state.info["achieved_goal"],
                    final_diagnostics=self.env.episode_diagnostics(state))
        return state.replace(pipeline_state=physics, obs=pick(fresh.obs, state.obs), info=info)


# info fields that describe the transition just taken, not the episode in progress
_TRANSITION_KEYS = {"success", "truncation", "rng", "task_params", "final_obs",
                    "final_achieved_goal", "final_diagnostics", OVERFLOW_KEY}
