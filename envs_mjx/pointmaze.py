"""Point Maze: a point mass in Ant Maze's U maze on MJX, cheap enough for a CPU.

The paper's AntMaze (B.1.2) without the ant: the same layout and scale
(``envs_mjx.antmaze.MAZE_LAYOUT``, 8 m cells, corridor (0,0) -> (16,0) -> (16,16) ->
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
from mujoco import mjx

from envs_mjx.antmaze import free_rectangles, project_to_rectangles, sample_in_rectangles
from envs_mjx.base import GoalEnv, Snapshot, State, load_mjx_model, local_device

_ASSET = os.path.join(os.path.dirname(__file__), "assets", "pointmaze.xml")


@dataclass(frozen=True)
class PointMazeConfig:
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


class PointMaze(GoalEnv):
    """A point mass in the U maze; see the module docstring."""

    name = "pointmaze"
    goal_size = 2
    start_size = 2
    action_bins = None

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
        self.config = config
        self.episode_length = config.episode_length
        self.success_threshold = config.success_threshold
        self.mj_model, _ = load_mjx_model(_ASSET)
        if self.mj_model.nu != 2 or self.mj_model.nq != 2:
            raise ValueError("pointmaze.xml must hold one point: nq 2, 2 actuators")
        # the servos' ctrlrange (the XML's [-10, 10]) follows action_scale
        self.mj_model.actuator_ctrlrange[:] = [-config.action_scale, config.action_scale]
        self.sys = mjx.put_model(self.mj_model, impl="jax", device=local_device())
        self._data0 = mjx.make_data(self.sys, impl="jax", device=local_device())
        self._start_rects = jnp.asarray(free_rectangles(config.start_margin))
        self._goal_rects = jnp.asarray(free_rectangles(config.goal_margin))
        self.tasks = {"hard": ((0.0, 0.0), (0.0, 16.0))}

    @property
    def action_size(self) -> int:
        return 2

    @property
    def dt(self) -> float:
        """Seconds of simulated time per control step."""
        return float(self.mj_model.opt.timestep * self.config.substeps)

    # ------------------------------------------------------------------ tasks
    def sample_task(self, rng, task_params=None):
        del task_params  # one fixed task distribution
        k_start, k_goal = jax.random.split(rng)
        return (sample_in_rectangles(k_start, self._start_rects),
                sample_in_rectangles(k_goal, self._goal_rects))

    def reset_task(self, rng, start, goal):
        """The point at rest at xy ``start`` (the task fully determines the state)."""
        del rng
        qpos = jnp.asarray(start, jnp.float32)
        return self._start(qpos, jnp.zeros_like(qpos), goal)

    def _start(self, qpos, qvel, goal) -> State:
        data = self._data0.replace(qpos=qpos, qvel=qvel)
        goal = jnp.asarray(goal, jnp.float32)
        return self.initial_state(data, self._obs(qpos, qvel, goal), goal, qpos)

    # ------------------------------------------------------------------- step
    def step(self, state: State, action: jax.Array) -> State:
        ctrl = jnp.clip(action, -1.0, 1.0) * self.config.action_scale
        data = state.pipeline_state.replace(ctrl=ctrl)
        data = jax.lax.fori_loop(
            0, self.config.substeps, lambda _, d: mjx.step(self.sys, d), data
        )
        obs = self._obs(data.qpos, data.qvel, state.info["goal"])
        return self.finish_step(state, data, obs, data.qpos)

    @staticmethod
    def _obs(qpos, qvel, goal):
        return jnp.concatenate([qpos, qvel, goal])

    # --------------------------------------------------------------- contract
    def snapshot(self, state: State) -> Snapshot:
        """qpos and qvel, plus the solver's warm start (``extra['qacc_warmstart']``),
        so that a restored episode replays the original one exactly."""
        d = state.pipeline_state
        return Snapshot(qpos=d.qpos, qvel=d.qvel, extra={"qacc_warmstart": d.qacc_warmstart})

    def restore(self, snapshot: Snapshot, goal) -> State:
        """Restarts from ``snapshot``; a snapshot without a warm start gets zeros."""
        state = self._start(snapshot.qpos, snapshot.qvel, goal)
        warmstart = snapshot.extra.get("qacc_warmstart") if snapshot.extra else None
        if warmstart is None:
            return state
        return state.replace(pipeline_state=state.pipeline_state.replace(qacc_warmstart=warmstart))

    def imagine(self, state: State, subgoal):
        """The observation with the point moved to ``subgoal`` (its velocity unchanged)."""
        d = state.pipeline_state
        return self._obs(jnp.asarray(subgoal, d.qpos.dtype), d.qvel, state.info["goal"])

    def subgoal_bounds(self, state: State):
        """Bounding box of the goal region (free space ``goal_margin`` from walls)."""
        del state
        return self._goal_rects[:, :2].min(axis=0), self._goal_rects[:, 2:].max(axis=0)

    def project_subgoal(self, state: State, subgoal):
        """The nearest point of the goal region (where ``sample_task`` draws goals):
        sub-goals in or near a wall move out, free ones are unchanged; any batch shape."""
        del state
        return project_to_rectangles(jnp.asarray(subgoal, jnp.float32), self._goal_rects)

    def achieved_goal(self, obs: jax.Array) -> jax.Array:
        """The point's xy: the first two entries of the observation."""
        return obs[..., :2]
