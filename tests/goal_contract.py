"""Shared checks of the GoalEnv contract for envs whose success is the goal reward."""

from __future__ import annotations

import jax
import numpy as np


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
