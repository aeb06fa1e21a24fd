"""A tiny deterministic goal-conditioned chain implementing the GoalEnv contract
without MJX, for fast tests of the PAIR components (and the chain MDP of the
paper's Appendix A).

States are the integers ``0 .. size-1``; the action is 1-D with 3 bins (left, stay,
right: env values -1, 0, +1); the observation is ``[position, goal]`` and the goal
and achieved goal are the 1-D position. Success when the position equals the goal
(``|p - g| < 0.5``); time limit ``episode_length``. ``pipeline_state`` is
``{"pos": [1]}``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs_mjx.base import GoalEnv, Snapshot, State, bins_to_action

LEFT, STAY, RIGHT = 0, 1, 2


class ChainEnv(GoalEnv):
    name = "chain"
    goal_size = 1
    start_size = 1
    action_bins = 3
    success_threshold = 0.5

    def __init__(self, size: int = 10, episode_length: int = 20):
        self.size = size
        self.episode_length = episode_length
        self.tasks = {"far": ((0.0,), (float(size - 1),))}

    @property
    def action_size(self) -> int:
        return 1

    def sample_task(self, rng, task_params=None):
        k_start, k_goal = jax.random.split(rng)
        start = jax.random.randint(k_start, (1,), 0, self.size).astype(jnp.float32)
        goal = jax.random.randint(k_goal, (1,), 0, self.size).astype(jnp.float32)
        return start, goal

    def reset_task(self, rng, start, goal):
        del rng
        return self._start(jnp.asarray(start, jnp.float32), jnp.asarray(goal, jnp.float32))

    def _start(self, pos, goal) -> State:
        return self.initial_state({"pos": pos}, jnp.concatenate([pos, goal]), goal, pos)

    def step(self, state: State, action: jax.Array) -> State:
        move = jnp.round(jnp.clip(action, -1.0, 1.0))
        pos = jnp.clip(state.pipeline_state["pos"] + move, 0.0, self.size - 1.0)
        obs = jnp.concatenate([pos, state.info["goal"]])
        return self.finish_step(state, {"pos": pos}, obs, pos)

    def snapshot(self, state: State) -> Snapshot:
        pos = state.pipeline_state["pos"]
        return Snapshot(qpos=pos, qvel=jnp.zeros_like(pos))

    def restore(self, snapshot: Snapshot, goal) -> State:
        return self._start(snapshot.qpos, jnp.asarray(goal, jnp.float32))

    def imagine(self, state: State, subgoal):
        return jnp.concatenate([subgoal, state.info["goal"]])

    def subgoal_bounds(self, state: State):
        return jnp.zeros((1,)), jnp.full((1,), self.size - 1.0)

    def project_subgoal(self, state: State, subgoal):
        low, high = self.subgoal_bounds(state)
        return jnp.clip(jnp.round(subgoal), low, high)


def toward_goal_act(reach: int | None = None):
    """A scripted ``act_fn`` that steps toward the goal in the observation.

    With ``reach`` set it only solves short tasks: when ``|goal - pos| > reach`` it
    stays put (a policy that has learned tasks of length <= reach only).
    """

    def act(obs, rng):
        del rng
        delta = obs[:, -1] - obs[:, 0]
        bins = (1 + jnp.sign(delta)).astype(jnp.int32)
        if reach is not None:
            bins = jnp.where(jnp.abs(delta) > reach, STAY, bins)
        bins = bins[:, None]
        return bins, bins_to_action(bins, 3)

    return act
