"""Ant Maze: an ant robot navigating the U-shaped maze of Nachum et al. (2018) on MJX
(PAIR paper, Appendix B.1.2).

The maze has 8 m cells (``MAZE_LAYOUT``; free space 24 m x 24 m, x and y in
``[-4, 20]``); its corridor runs (0,0) -> (16,0) -> (16,16) -> (0,16). The ant is
brax's / gym's: a sphere torso on a free joint and four two-hinge capsule legs,
driven by 8 torque motors.

* Observation ``[qpos (15), qvel (14), goal (2)]``: qpos holds the torso's xyz
  position and orientation quaternion, then the 8 joint angles.
* Action 8-D, continuous, in ``[-1, 1]``; the env sends the torque command
  ``action_scale * action`` (N m, gear 1). The paper clips raw policy outputs to
  ``[-30, 30]``: the same torque range, but not the same exploration (a Gaussian
  over ``[-1, 1]`` with log-std -0.5 explores with about 18 N m; see
  docs/departures.md).
* Goal: a 2-D xy position; achieved goal: the torso's xy (its centre of mass).
  Reward 1 and episode end when the two are less than 2 m apart; at most 500 steps
  (0.1 s each, 50 s of simulated time).
* Every episode draws a fresh task: the ant and the goal each uniformly over the
  free space, at least ``start_margin`` / ``goal_margin`` from every wall. The
  named task ``"hard"`` starts at (0, 0) with the goal at (0, 16), the other end of
  the maze.

The ant may fall over; nothing rights it (it is physics, and a policy must learn
to stay up).

Options that help the sparse-reward ant travel (each off by default; the paper's env
is the default, docs/departures.md and experiments/results/antmaze-diagnosis.md):

* ``unhealthy_end``: an episode ends as a failure when the torso leaves
  ``healthy_z`` or turns upside down (gym's Ant, JaxGCRL);
* ``on_success="continue"``: the episode runs to its time limit with reward 1 on every
  step inside the goal region; success ("reached within the episode") is reported at
  its end. The reward is then no sparse success: PPO only;
* ``goal_radii``: curriculum levels by start-goal distance (level ``k`` draws the goal
  within ``goal_radii[k-1]`` m of the start, the last level is the paper's uniform
  task; ``--curriculum.enabled``).

``cell_size=4`` is the same U at half size (OGBench's and JaxGCRL's 4 m cells), a
diagnosis maze that tells exploration distance from the algorithm, never a preset.

Episode diagnostics (``ended/<name>`` in the metrics): ``goal_distance``,
``upside_down``, ``travel`` (the torso's distance from its start at the episode's end)
and ``max_travel`` (the farthest it got from its start).

The maze itself (layout, samplers, ``MazeEnv``: what any body in it shares) is
``envs_mjx.maze``; ``envs_mjx.pointmaze`` is the other body.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Literal

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs_mjx import physics
from envs_mjx.base import State
from envs_mjx.maze import CELL_SIZE, MazeEnv, sample_in_rectangles, scale_maze

_ASSET = os.path.join(os.path.dirname(__file__), "assets", "antmaze.xml")


def torso_up_z(quat: jax.Array) -> jax.Array:
    """World z of the body's up axis for orientation quaternion ``quat [..., 4]``
    (MuJoCo's ``w, x, y, z``): 1 upright, -1 upside down."""
    _, x, y, _ = jnp.moveaxis(quat, -1, 0)
    return 1.0 - 2.0 * (x * x + y * y)


@dataclass(frozen=True)
class AntMazeConfig(physics.BackendOptions):
    """Ant Maze task parameters (defaults follow the paper and Nachum et al.'s env)."""

    episode_length: int = 500
    """time limit in control steps"""
    success_threshold: float = 2.0
    """torso-goal distance (m) under which the episode succeeds"""
    action_scale: float = 30.0
    """joint torque (N m) commanded by action +-1; the paper clips raw outputs to [-30, 30]"""
    substeps: int = 5
    """physics steps per control step (20 ms each: a 0.1 s control period)"""
    start_margin: float = 1.0
    """least L-inf distance (m) of the ant's initial xy to any wall (legs reach ~0.95 m)"""
    goal_margin: float = 0.5
    """least L-inf distance (m) of goals and projected sub-goals to any wall"""
    joint_noise: float = 0.1
    """half width (rad) of the uniform noise on the 8 initial joint angles"""
    velocity_noise: float = 0.1
    """standard deviation of the Gaussian noise on the 14 initial velocities"""
    unhealthy_end: bool = False
    """end an episode as a failure (no success, no bootstrap) when the torso's height
    leaves healthy_z or its up axis points below the horizon (gym's Ant, JaxGCRL)"""
    healthy_z: tuple[float, float] = (0.2, 1.0)
    """torso heights (m) of a healthy ant, for unhealthy_end"""
    on_success: Literal["end", "continue"] = "end"
    """'end': success ends the episode (the paper's metric, one rewarded step);
    'continue': the episode runs to its time limit with reward 1 on every step inside
    the goal region, and succeeds at its end if it was ever reached (PPO only)"""
    goal_radii: tuple[float, ...] = ()
    """curriculum levels by distance (a departure): level k draws goals within
    goal_radii[k-1] m of the start, level len+1 the paper's uniform task; train with
    --curriculum.enabled --curriculum.n-levels len+1; () for no levels"""
    cell_size: float = CELL_SIZE
    """side (m) of the maze's cells: 8 the paper's (24 m of free space); 4 the same U at
    half size (OGBench's and JaxGCRL's scale), a diagnosis maze that tells exploration
    distance from the algorithm, never a preset; the hard task and the distance bands
    scale with it"""
    goal_candidates: int = 64
    """uniform goals drawn per task under goal_radii: the first within the level's radius
    is taken (the nearest if none is)"""
    reward: Literal["sparse", "dense"] = "sparse"
    """'dense' adds each step's progress toward the goal (m) to the sparse reward: a
    diagnosis setting for PPO on the CPU (does the ant learn at all?), never a preset;
    the algorithms that relabel or reduce tasks assume the sparse reward and refuse it"""


class AntMaze(MazeEnv):
    """Ant navigation in the U maze; see the module docstring."""

    name = "antmaze"

    def __init__(self, config: AntMazeConfig | None = None, **overrides):
        config = config or AntMazeConfig()
        if overrides:
            config = AntMazeConfig(**{**config.__dict__, **overrides})
        if config.substeps < 1 or config.episode_length < 1:
            raise ValueError("AntMazeConfig.substeps and episode_length must be >= 1")
        if config.action_scale <= 0:
            raise ValueError("AntMazeConfig.action_scale must be > 0")
        if config.reward not in ("sparse", "dense"):
            raise ValueError(f"AntMazeConfig.reward must be 'sparse' or 'dense', got "
                             f"{config.reward!r}")
        if config.on_success not in ("end", "continue"):
            raise ValueError(f"AntMazeConfig.on_success must be 'end' or 'continue', got "
                             f"{config.on_success!r}")
        radii = tuple(config.goal_radii)
        if any(r <= 0 for r in radii) or list(radii) != sorted(set(radii)):
            raise ValueError(f"AntMazeConfig.goal_radii must be positive and increasing, got "
                             f"{radii}")
        if not 2 * max(config.start_margin, config.goal_margin) < config.cell_size:
            raise ValueError(f"AntMazeConfig.cell_size must exceed twice the start and goal "
                             f"margins, got {config.cell_size}")
        if config.goal_candidates < 1:
            raise ValueError("AntMazeConfig.goal_candidates must be >= 1")
        low, high = config.healthy_z
        if not 0 <= low < high:
            raise ValueError(f"AntMazeConfig.healthy_z must be (low, high) with 0 <= low < "
                             f"high, got {config.healthy_z}")
        mj_model = mujoco.MjModel.from_xml_path(_ASSET)
        if mj_model.nu != 8 or mj_model.nq != 15:
            raise ValueError("antmaze.xml must hold one ant: nq 15, 8 actuators")
        if config.cell_size != CELL_SIZE:
            scale_maze(mj_model, config.cell_size)
        self._setup(config, mj_model)  # the motors' ctrlrange (the XML's [-30, 30])
        self._home_qpos = jnp.asarray(self.mj_model.key_qpos[0], jnp.float32)
        self.sparse_reward = config.reward == "sparse" and config.on_success == "end"
        # the levels' radii; the last level (inf) is the paper's uniform task
        self._radii = jnp.asarray([*radii, np.inf], jnp.float32)

    @property
    def action_size(self) -> int:
        return 8

    def reset_task(self, rng, start, goal):
        """Stands the ant upright at xy ``start`` with small joint and velocity noise."""
        c = self.config
        k_joint, k_vel = jax.random.split(rng)
        joints = self._home_qpos[7:] + jax.random.uniform(
            k_joint, (8,), minval=-c.joint_noise, maxval=c.joint_noise
        )
        start = jnp.asarray(start, jnp.float32)
        qpos = jnp.concatenate([start, self._home_qpos[2:7], joints])
        qvel = c.velocity_noise * jax.random.normal(k_vel, (self.sys.nv,))
        return self._start(qpos, qvel, goal)

    # ------------------------------------------------- the distance curriculum
    def default_task_params(self):
        """Without ``goal_radii``: none. With them: level probabilities, all on the last
        level (the paper's uniform task, what fresh-task evaluation draws)."""
        if not self.config.goal_radii:
            return {}
        return jax.nn.one_hot(len(self.config.goal_radii), self._radii.shape[0])

    def sample_task(self, rng, task_params=None):
        """The paper's uniform start and goal; under ``goal_radii`` the level is drawn from
        ``task_params`` and the goal is the first of ``goal_candidates`` uniform goals
        within the level's radius of the start (the nearest if none is)."""
        if not self.config.goal_radii:
            return super().sample_task(rng, task_params)
        probs = self.default_task_params() if task_params is None else task_params
        k_start, k_level, k_goal = jax.random.split(rng, 3)
        start = sample_in_rectangles(k_start, self._start_rects)
        level = jax.random.choice(k_level, probs.shape[0], p=probs)
        keys = jax.random.split(k_goal, self.config.goal_candidates)
        goals = jax.vmap(sample_in_rectangles, in_axes=(0, None))(keys, self._goal_rects)
        dist = jnp.linalg.norm(goals - start, axis=-1)
        inside = dist <= self._radii[level]
        pick = jnp.where(inside.any(), jnp.argmax(inside), jnp.argmin(dist))
        return start, goals[pick]

    def task_level(self, start_xy, goal):
        """The level of a task (int32, 1-based): 1 + the radii its start-goal distance
        exceeds (any batch shape). A level-k draw may land in a lower level."""
        dist = jnp.linalg.norm(jnp.asarray(goal) - jnp.asarray(start_xy), axis=-1)
        return 1 + jnp.sum(dist[..., None] > self._radii[:-1], axis=-1, dtype=jnp.int32)

    def episode_level(self, info):
        """The episode's distance level (``info['level']``); None without ``goal_radii``."""
        return info["level"] if self.config.goal_radii else None

    # ------------------------------------------------------------- episodes
    def _start(self, qpos, qvel, goal) -> State:
        """The maze's first state, with the episode's start xy, its farthest travel so
        far (0), whether the goal was reached (``on_success='continue'``) and its level."""
        state = super()._start(qpos, qvel, goal)
        xy = qpos[:2]
        zero = jnp.zeros((), jnp.float32)
        return state.replace(info={**state.info, "start_xy": xy, "max_travel": zero,
                                   "reached": zero, "level": self.task_level(xy, goal)})

    def imagine(self, state: State, subgoal):
        """The observation with the torso's xy moved to ``subgoal`` (pose unchanged)."""
        d = state.pipeline_state
        qpos = jnp.concatenate([jnp.asarray(subgoal, d.qpos.dtype), d.qpos[2:]])
        return self._obs(qpos, d.qvel, state.info["goal"])

    def step(self, state: State, action: jax.Array) -> State:
        """The maze's step, with the options: ``unhealthy_end`` ends a fallen or flipped
        ant's episode as a failure; ``on_success='continue'`` rewards every step inside
        the goal region and reports success at the time limit if the goal was reached;
        ``reward="dense"`` adds the step's progress toward the goal (m) to the reward."""
        c = self.config
        data, obs, physics_info = self._advance(state, action)
        goal, xy = state.info["goal"], data.qpos[:2]
        inside = self.reward(xy, goal)
        reached = jnp.maximum(state.info["reached"], inside)
        success = inside  # the base's default: inside the goal region now
        if c.on_success == "continue":
            at_limit = state.info["steps"] + 1 >= self.episode_length
            success = reached * at_limit.astype(jnp.float32)
        failure = None
        if c.unhealthy_end:
            z = data.qpos[2]
            failure = ((z < c.healthy_z[0]) | (z > c.healthy_z[1])
                       | (torso_up_z(data.qpos[3:7]) < 0.0)).astype(jnp.float32)
        travel = jnp.linalg.norm(xy - state.info["start_xy"])
        info = {**physics_info, "reached": reached,
                "max_travel": jnp.maximum(state.info["max_travel"], travel)}
        next_state = self.finish_step(state, data, obs, xy, success=success, info=info,
                                      failure=failure)
        reward = inside  # also under "continue", where success waits for the time limit
        if c.reward == "dense":
            reward = reward + (self.goal_distance(state.info["achieved_goal"], goal)
                               - self.goal_distance(xy, goal))
        return next_state.replace(reward=reward)

    def episode_diagnostics(self, state):
        """The base's ``goal_distance``, ``upside_down`` (1.0 when the torso's up axis
        points below the horizon: nothing rights a flipped ant unless ``unhealthy_end``),
        ``travel`` (m from the episode's start xy) and ``max_travel`` (the farthest)."""
        return {**super().episode_diagnostics(state),
                "upside_down": (torso_up_z(state.obs[3:7]) < 0.0).astype(jnp.float32),
                "travel": jnp.linalg.norm(state.info["achieved_goal"] - state.info["start_xy"]),
                "max_travel": state.info["max_travel"]}

