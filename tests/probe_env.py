"""A tiny goal-reaching env without physics, with a known answer, for learning tests.

A point on a line moves by ``step`` per action (3 bins: left, stay, right) and must
come within ``threshold`` of a goal; start and goal are uniform on [-1, 1]. The
optimal policy (move toward the goal) succeeds on every task within the time
limit; a uniformly random policy rarely does.
"""

import jax
import jax.numpy as jnp

from envs_mjx.base import GoalEnv, Snapshot


class LineReach(GoalEnv):
    name = "line_reach"
    goal_size = 1
    start_size = 1
    action_bins = 3
    episode_length = 30
    success_threshold = 0.1
    step_size = 0.1

    def __init__(self, **overrides):
        for k, v in overrides.items():
            setattr(self, k, v)
        self.tasks = {"far": ((-1.0,), (1.0,))}

    @property
    def action_size(self):
        return 1

    def sample_task(self, rng, task_params=None):
        k1, k2 = jax.random.split(rng)
        return (jax.random.uniform(k1, (1,), minval=-1, maxval=1),
                jax.random.uniform(k2, (1,), minval=-1, maxval=1))

    def reset_task(self, rng, start, goal):
        pos = jnp.asarray(start, jnp.float32)
        goal = jnp.asarray(goal, jnp.float32)
        return self.initial_state({"pos": pos}, jnp.concatenate([pos, goal]), goal, pos)

    def step(self, state, action):
        pos = jnp.clip(state.pipeline_state["pos"] + self.step_size * jnp.clip(action, -1, 1), -1.2, 1.2)
        obs = jnp.concatenate([pos, state.info["goal"]])
        return self.finish_step(state, {"pos": pos}, obs, pos)

    def snapshot(self, state):
        return Snapshot(qpos=state.pipeline_state["pos"], qvel=jnp.zeros(1))

    def restore(self, snapshot, goal):
        return self.reset_task(None, snapshot.qpos, goal)

    def imagine(self, state, subgoal):
        return jnp.concatenate([subgoal, state.info["goal"]])

    def subgoal_bounds(self, state):
        return -jnp.ones(1), jnp.ones(1)
