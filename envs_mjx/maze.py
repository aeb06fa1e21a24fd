"""The U maze of Nachum et al. (2018) that AntMaze and PointMaze share: the layout and its
geometry (free cells, the free space eroded by a margin as boxes, cells of any side),
uniform sampling in and projection onto that space, and ``MazeEnv``, what any body in
the maze shares (the task sampler, stepping, snapshots, sub-goal bounds and projection).

The layout has 8 m cells by default (``CELL_SIZE``; free space 24 m x 24 m, x and y in
``[-4, 20]``); its corridor runs (0,0) -> (16,0) -> (16,16) -> (0,16). ``scale_maze``
makes a model built for 8 m cells one of another side (AntMaze's ``cell_size``).
"""

from __future__ import annotations

from collections import deque

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs_mjx import physics
from envs_mjx.base import GoalEnv, Snapshot, State, local_device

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
        data, obs, info = self._advance(state, action)
        return self.finish_step(state, data, obs, data.qpos[:2], info=info)

    def _advance(self, state: State, action: jax.Array):
        """One control step's physics: ``(data, obs, physics info)``, before the episode's
        bookkeeping (``finish_step``)."""
        ctrl = jnp.clip(action, -1.0, 1.0) * self.config.action_scale
        data = state.pipeline_state.replace(ctrl=ctrl)
        data, overflow = self.physics.substeps(data, self.config.substeps)
        obs = self._obs(data.qpos, data.qvel, state.info["goal"])
        return data, obs, self.physics.info(overflow)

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
