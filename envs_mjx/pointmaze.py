"""Point Maze: a point mass in Ant Maze's U maze on MJX, cheap enough for a CPU.

The paper's AntMaze (B.1.2) without the ant: the same layout and scale
(``envs_mjx.maze.MAZE_LAYOUT``, 8 m cells, corridor (0,0) -> (16,0) -> (16,16) ->
(0,16), free space x, y in ``[-4, 20]``), the same task sampler (start and goal
uniform over the free space, ``start_margin`` / ``goal_margin`` from every wall), the
same success radius (2 m) and the same named task ``"hard"``: from the start cell
(0, 0) to the far end of the corridor (0, 16), behind the inner wall. What is gone
is the locomotion: a 0.5 m sphere slides on two joints (x, y) under velocity servos,
with 5 contact pairs (sphere vs the four outer wall planes and the inner wall box;
``assets/pointmaze.xml`` documents the speed settings). The structure task reduction
needs stays: a goal behind a wall, a long corridor, sub-goals in the free space
(the point's xy).

* Observation ``[x, y, vx, vy, goal (2)]``.
* Action 2-D, continuous, in ``[-1, 1]``: the commanded velocity
  ``action_scale * action`` (m/s) along x and y; at the default 10 m/s the point
  moves at most 1 m per 0.1 s control step, so the hard task (16 + 16 + 14 m of
  corridor to within 2 m of the goal, less where it cuts corners) takes about 45
  of the 60 steps of an episode: a point wandering, or pressing straight toward the
  goal against the inner wall, runs out of time.
* Goal: a 2-D xy position; achieved goal: the point's xy. Reward 1 and episode end
  when the two are less than 2 m apart; at most ``episode_length`` steps.
* Every episode starts at rest at the sampled start.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import mujoco

from envs_mjx import physics
from envs_mjx.maze import MazeEnv
from envs_mjx.base import State

_ASSET = os.path.join(os.path.dirname(__file__), "assets", "pointmaze.xml")


@dataclass(frozen=True)
class PointMazeConfig(physics.BackendOptions):
    """Point Maze task parameters (the maze, margins and success radius are Ant Maze's)."""

    episode_length: int = 60
    """time limit in control steps (0.1 s each): the hard task's ~45 m of corridor take
    at least 45 of them, so it needs a direct route"""
    success_threshold: float = 2.0
    """point-goal distance (m) under which the episode succeeds (Ant Maze's)"""
    action_scale: float = 10.0
    """commanded speed (m/s) along an axis for action +-1 (1 m per control step)"""
    substeps: int = 4
    """physics steps per control step (25 ms each: a 0.1 s control period)"""
    start_margin: float = 1.0
    """least L-inf distance (m) of the point's initial xy to any wall (its radius is 0.5)"""
    goal_margin: float = 0.5
    """least L-inf distance (m) of goals and projected sub-goals to any wall"""


class PointMaze(MazeEnv):
    """A point mass in the U maze; see the module docstring."""

    name = "pointmaze"

    def __init__(self, config: PointMazeConfig | None = None, **overrides):
        config = config or PointMazeConfig()
        if overrides:
            config = PointMazeConfig(**{**config.__dict__, **overrides})
        if config.substeps < 1 or config.episode_length < 1:
            raise ValueError("PointMazeConfig.substeps and episode_length must be >= 1")
        if config.action_scale <= 0:
            raise ValueError("PointMazeConfig.action_scale must be > 0")
        if config.success_threshold <= 0:
            raise ValueError("PointMazeConfig.success_threshold must be > 0")
        mj_model = mujoco.MjModel.from_xml_path(_ASSET)
        if mj_model.nu != 2 or mj_model.nq != 2:
            raise ValueError("pointmaze.xml must hold one point: nq 2, 2 actuators")
        self._setup(config, mj_model)  # the servos' ctrlrange (the XML's [-10, 10])

    @property
    def action_size(self) -> int:
        return 2

    def reset_task(self, rng, start, goal):
        """The point at rest at xy ``start`` (the task fully determines the state)."""
        del rng
        qpos = jnp.asarray(start, jnp.float32)
        return self._start(qpos, jnp.zeros_like(qpos), goal)

    def imagine(self, state: State, subgoal):
        """The observation with the point moved to ``subgoal`` (its velocity unchanged)."""
        d = state.pipeline_state
        return self._obs(jnp.asarray(subgoal, d.qpos.dtype), d.qvel, state.info["goal"])

    def achieved_goal(self, obs: jax.Array) -> jax.Array:
        """The point's xy: the first two entries of the observation."""
        return obs[..., :2]
