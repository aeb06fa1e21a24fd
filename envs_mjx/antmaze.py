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

``MazeEnv`` holds what any body in this maze shares (the task sampler, stepping,
snapshots, sub-goal bounds and projection); ``envs_mjx.pointmaze`` is the other one.
"""

from __future__ import annotations

import os
from collections import deque
from dataclasses import dataclass
from typing import Literal

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs_mjx import physics
from envs_mjx.base import GoalEnv, Snapshot, State, local_device

_ASSET = os.path.join(os.path.dirname(__file__), "assets", "antmaze.xml")

#: Nachum et al.'s U maze, row i / column j: 1 wall, 0 free, "r" the start cell.
#: Row index grows with y (cell (i, j) is centred at ``cell_center(i, j)``).
MAZE_LAYOUT: tuple[tuple[int | str, ...], ...] = (
    (1, 1, 1, 1, 1),
    (1, "r", 0, 0, 1),
    (1, 1, 1, 0, 1),
    (1, 0, 0, 0, 1),
    (1, 1, 1, 1, 1),
)
#: side of one maze cell (m); the walls in assets/antmaze.xml are built for it
CELL_SIZE = 8.0


# ------------------------------------------------------------------ the layout
def maze_walls(layout=MAZE_LAYOUT) -> np.ndarray:
    """Boolean ``[rows, cols]`` array, True where the layout has a wall."""
    return np.array([[cell == 1 for cell in row] for row in layout], dtype=bool)


def start_cell(layout=MAZE_LAYOUT) -> tuple[int, int]:
    """``(row, col)`` of the layout's start cell ``"r"``, centred at world (0, 0)."""
    for i, row in enumerate(layout):
        for j, cell in enumerate(row):
            if cell == "r":
                return i, j
    raise ValueError("layout has no start cell 'r'")


def maze_free_cells(layout=MAZE_LAYOUT) -> np.ndarray:
    """``[n, 2]`` int array of the ``(row, col)`` of every free cell, row-major."""
    return np.argwhere(~maze_walls(layout))


def cell_center(row, col, layout=MAZE_LAYOUT, cell: float = CELL_SIZE) -> np.ndarray:
    """World xy of the centre of cell ``(row, col)``: column -> x, row -> y (cells of
    side ``cell`` m)."""
    r0, c0 = start_cell(layout)
    return np.array([(col - c0) * cell, (row - r0) * cell])


def xy_to_cell(xy, layout=MAZE_LAYOUT, cell: float = CELL_SIZE) -> np.ndarray:
    """``(row, col)`` of the cell containing world point(s) ``xy`` ``[..., 2]``."""
    r0, c0 = start_cell(layout)
    xy = np.asarray(xy, dtype=np.float64)
    col = np.floor(xy[..., 0] / cell + 0.5).astype(int) + c0
    row = np.floor(xy[..., 1] / cell + 0.5).astype(int) + r0
    return np.stack([row, col], axis=-1)


def free_rectangles(margin: float, layout=MAZE_LAYOUT, cell: float = CELL_SIZE) -> np.ndarray:
    """The free space kept ``margin`` away from every wall, as disjoint boxes.

    Returns ``[K, 4]`` rows ``(x_low, y_low, x_high, y_high)`` whose union is the
    set of points of the free cells at L-infinity distance at least ``margin`` from
    every wall cell (the free space eroded by a square of half side ``margin``; at
    a convex wall corner this keeps a square, not a quarter disc, clear). Each free
    cell is split into 3 x 3 parts (a ``margin`` band along each side, the interior
    between); a part is kept unless it lies within ``margin`` of a wall, which for
    walls on the cell grid happens exactly when one of the cells it borders is a
    wall. Parts of zero area are dropped. ``cell``: the cells' side (m).
    """
    half = cell / 2
    if not 0.0 <= margin < half:
        raise ValueError(f"margin must be in [0, {half}), got {margin}")
    walls = maze_walls(layout)
    bands = {  # offset toward a neighbour -> the part's span relative to the centre
        -1: (-half, -half + margin),
        0: (-half + margin, half - margin),
        1: (half - margin, half),
    }
    rects = []
    for i, j in maze_free_cells(layout):
        cx, cy = cell_center(i, j, layout, cell)
        for di in (-1, 0, 1):  # row offset: y direction
            for dj in (-1, 0, 1):  # column offset: x direction
                blocked = any(
                    walls[i + a, j + b] for a in {0, di} for b in {0, dj} if (a, b) != (0, 0)
                )
                (x0, x1), (y0, y1) = bands[dj], bands[di]
                if not blocked and x1 > x0 and y1 > y0:
                    rects.append((cx + x0, cy + y0, cx + x1, cy + y1))
    return np.array(rects, dtype=np.float32)


def free_cells_connected(layout=MAZE_LAYOUT) -> bool:
    """Whether every free cell is reachable from the start cell (4-neighbour BFS)."""
    walls = maze_walls(layout)
    seen, queue = {start_cell(layout)}, deque([start_cell(layout)])
    while queue:
        i, j = queue.popleft()
        for a, b in ((i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)):
            inside = 0 <= a < walls.shape[0] and 0 <= b < walls.shape[1]
            if inside and not walls[a, b] and (a, b) not in seen:
                seen.add((a, b))
                queue.append((a, b))
    return len(seen) == len(maze_free_cells(layout))


def scale_maze(mj_model: mujoco.MjModel, cell: float) -> None:
    """Scales the maze of ``mj_model`` (built for ``CELL_SIZE`` cells) in place to cells of
    ``cell`` m: the xy positions and half sizes of the floor, the wall boxes and the wall
    faces, the goal marker's position and the lights' and cameras' xy (heights, the
    ant and the goal marker's radius unchanged)."""
    s = cell / CELL_SIZE
    for g in range(mj_model.ngeom):
        name = mj_model.geom(g).name
        if name == "floor" or name.startswith(("wall_", "face_")):
            mj_model.geom_pos[g, :2] *= s
            mj_model.geom_size[g, :2] *= s
    mj_model.site_pos[:, :2] *= s
    mj_model.light_pos[:, :2] *= s
    mj_model.cam_pos[:, :2] *= s


def torso_up_z(quat: jax.Array) -> jax.Array:
    """World z of the body's up axis for orientation quaternion ``quat [..., 4]``
    (MuJoCo's ``w, x, y, z``): 1 upright, -1 upside down."""
    _, x, y, _ = jnp.moveaxis(quat, -1, 0)
    return 1.0 - 2.0 * (x * x + y * y)


# ------------------------------------------------ sampling and projection (jnp)
def sample_in_rectangles(rng: jax.Array, rects: jax.Array) -> jax.Array:
    """A point uniform over the union of disjoint boxes ``rects [K, 4]``: ``[2]``."""
    k_box, k_pos = jax.random.split(rng)
    low, high = rects[:, :2], rects[:, 2:]
    area = jnp.prod(high - low, axis=-1)
    box = jax.random.choice(k_box, rects.shape[0], p=area / area.sum())
    return jax.random.uniform(k_pos, (2,), minval=low[box], maxval=high[box])


def project_to_rectangles(xy: jax.Array, rects: jax.Array) -> jax.Array:
    """The point of the union of boxes ``rects [K, 4]`` nearest to ``xy [..., 2]``.

    Points already inside a box come back unchanged.
    """
    low, high = rects[:, :2], rects[:, 2:]
    candidates = jnp.clip(xy[..., None, :], low, high)  # [..., K, 2]
    dist = jnp.sum(jnp.square(candidates - xy[..., None, :]), axis=-1)
    best = jnp.argmin(dist, axis=-1)
    return jnp.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]


class MazeEnv(GoalEnv):
    """What every body in the U maze shares: the task sampler over the free space, the
    named hard task, MJX stepping at ``config.substeps`` physics steps per control
    step, observations ``[qpos, qvel, goal]`` whose first two entries are the body's xy
    (the achieved goal), snapshots with the solver's warm start, and sub-goals in the
    goal region. A subclass loads its model, calls ``_setup`` and defines
    ``reset_task``, ``imagine`` and ``action_size``."""

    goal_size = 2
    start_size = 2
    action_bins = None
    distance_bands = (4.0, 8.0, 16.0)

    def _setup(self, config, mj_model) -> None:
        """Keeps ``config`` (``episode_length``, ``success_threshold``, ``action_scale``,
        ``substeps``, ``start_margin``, ``goal_margin``, and ``cell_size`` where it has one)
        and builds the MJX model; the actuators' ctrlrange follows ``action_scale``. The
        hard task and the distance bands scale with the cells."""
        cell = getattr(config, "cell_size", CELL_SIZE)
        self.cell_size = cell
        self.config = config
        self.episode_length = config.episode_length
        self.success_threshold = config.success_threshold
        self.mj_model = mj_model
        self.mj_model.actuator_ctrlrange[:] = [-config.action_scale, config.action_scale]
        self.physics = physics.build(self.mj_model, config, local_device())
        self.sys, self._data0 = self.physics.sys, self.physics.data0
        self._start_rects = jnp.asarray(free_rectangles(config.start_margin, cell=cell))
        self._goal_rects = jnp.asarray(free_rectangles(config.goal_margin, cell=cell))
        self.tasks = {"hard": ((0.0, 0.0), (0.0, 2.0 * cell))}
        self.distance_bands = tuple(b * cell / CELL_SIZE for b in MazeEnv.distance_bands)

    @property
    def dt(self) -> float:
        """Seconds of simulated time per control step."""
        return float(self.mj_model.opt.timestep * self.config.substeps)

    # ------------------------------------------------------------------ tasks
    def sample_task(self, rng, task_params=None):
        del task_params  # one fixed task distribution
        k_start, k_goal = jax.random.split(rng)
        start = sample_in_rectangles(k_start, self._start_rects)
        goal = sample_in_rectangles(k_goal, self._goal_rects)
        return start, goal

    def _start(self, qpos, qvel, goal) -> State:
        # no mjx.forward: mjx.step recomputes every derived quantity from qpos/qvel
        data = self._data0.replace(qpos=qpos, qvel=qvel)
        goal = jnp.asarray(goal, jnp.float32)
        state = self.initial_state(data, self._obs(qpos, qvel, goal), goal, qpos[:2])
        return state.replace(info={**state.info, **self.physics.info()})

    # ------------------------------------------------------------------- step
    def step(self, state: State, action: jax.Array) -> State:
        ctrl = jnp.clip(action, -1.0, 1.0) * self.config.action_scale
        data = state.pipeline_state.replace(ctrl=ctrl)
        data, overflow = self.physics.substeps(data, self.config.substeps)
        obs = self._obs(data.qpos, data.qvel, state.info["goal"])
        return self.finish_step(state, data, obs, data.qpos[:2],
                                info=self.physics.info(overflow))

    @staticmethod
    def _obs(qpos, qvel, goal):
        return jnp.concatenate([qpos, qvel, goal])

    # --------------------------------------------------------------- contract
    def snapshot(self, state: State) -> Snapshot:
        """qpos and qvel, plus the solver's warm start (``extra['qacc_warmstart']``).

        With one Newton iteration the contact solution depends on the warm start, so
        restoring it makes a restored episode replay the original one exactly.
        """
        d = state.pipeline_state
        return Snapshot(qpos=d.qpos, qvel=d.qvel, extra={"qacc_warmstart": d.qacc_warmstart})

    def restore(self, snapshot: Snapshot, goal) -> State:
        """Restarts from ``snapshot``; a snapshot without a warm start gets zeros."""
        state = self._start(snapshot.qpos, snapshot.qvel, goal)
        warmstart = snapshot.extra.get("qacc_warmstart") if snapshot.extra else None
        if warmstart is None:
            return state
        data = state.pipeline_state.replace(qacc_warmstart=warmstart)
        return state.replace(pipeline_state=data)

    def subgoal_bounds(self, state: State):
        """Bounding box of the goal region (free space ``goal_margin`` from walls)."""
        del state
        return self._goal_rects[:, :2].min(axis=0), self._goal_rects[:, 2:].max(axis=0)

    def project_subgoal(self, state: State, subgoal):
        """The nearest point of the goal region: sub-goals in or near a wall move out.

        Points of the goal region (where ``sample_task`` draws goals: free space at
        least ``goal_margin`` from every wall) are returned unchanged; any batch shape.
        """
        del state
        return project_to_rectangles(jnp.asarray(subgoal, jnp.float32), self._goal_rects)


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
        ctrl = jnp.clip(action, -1.0, 1.0) * c.action_scale
        data = state.pipeline_state.replace(ctrl=ctrl)
        data, overflow = self.physics.substeps(data, c.substeps)
        goal, xy = state.info["goal"], data.qpos[:2]
        inside = self.reward(xy, goal)
        reached = jnp.maximum(state.info["reached"], inside)
        success = None  # the base's: inside the goal region now
        if c.on_success == "continue":
            at_limit = state.info["steps"] + 1 >= self.episode_length
            success = reached * at_limit.astype(jnp.float32)
        failure = None
        if c.unhealthy_end:
            z = data.qpos[2]
            failure = ((z < c.healthy_z[0]) | (z > c.healthy_z[1])
                       | (torso_up_z(data.qpos[3:7]) < 0.0)).astype(jnp.float32)
        travel = jnp.linalg.norm(xy - state.info["start_xy"])
        info = {**self.physics.info(overflow), "reached": reached,
                "max_travel": jnp.maximum(state.info["max_travel"], travel)}
        obs = self._obs(data.qpos, data.qvel, goal)
        next_state = self.finish_step(state, data, obs, xy, success=success, info=info,
                                      failure=failure)
        reward = inside if c.on_success == "continue" else next_state.reward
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

