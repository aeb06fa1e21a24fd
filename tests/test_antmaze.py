"""AntMaze: the maze geometry, the task samplers, the GoalEnv contract and the physics.

One module-scoped fixture builds the env and its jitted, vmapped functions once, at
one batch size, so the whole file compiles a single MJX step program; tests that
need a particular physical state build it with ``restore`` from a hand-made
snapshot and step it with that same program.
"""

from __future__ import annotations

from collections import deque

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs_mjx
from envs_mjx.antmaze import AntMaze, torso_up_z
from envs_mjx.maze import (
    CELL_SIZE,
    MAZE_LAYOUT,
    cell_center,
    free_cells_connected,
    free_rectangles,
    maze_free_cells,
    maze_walls,
    xy_to_cell,
)
from envs_mjx.base import Snapshot
from tests.goal_contract import assert_success_is_reward, batched_fns, random_rollout

B = 8  # every jitted physics call in this file runs at this batch size
OBS_SIZE = 15 + 14 + 2
TORSO_RADIUS = 0.25
FOOT_RADIUS = 0.08
MAX_SINK = 0.15  # soft contacts may let a sphere sink this far (m) into a wall
MIN_CLEARANCE = TORSO_RADIUS - MAX_SINK  # least torso-centre distance to a wall


# ------------------------------------------------------------------ helpers
def _in_free_cell(xy: np.ndarray) -> np.ndarray:
    """Whether each point ``[..., 2]`` lies in a free cell of MAZE_LAYOUT.

    Written from the layout alone (cell (i, j) spans x in [8 j - 12, 8 j - 4) and
    y in [8 i - 12, 8 i - 4), the start cell (1, 1) centred at the origin), not from
    envs_mjx.antmaze's helpers, so it checks them.
    """
    walls = np.array([[c == 1 for c in row] for row in MAZE_LAYOUT])
    col = np.floor((xy[..., 0] + 12.0) / 8.0).astype(int)
    row = np.floor((xy[..., 1] + 12.0) / 8.0).astype(int)
    inside = (row >= 0) & (row < walls.shape[0]) & (col >= 0) & (col < walls.shape[1])
    return inside & ~walls[np.clip(row, 0, 4), np.clip(col, 0, 4)]


def _clear_of_walls(xy: np.ndarray, margin: float) -> np.ndarray:
    """Whether the square of half side ``margin`` around each point is wall-free.

    A wall cell (8 m) is larger than the square, so it meets the square only if it
    holds one of the square's corners; the tiny shrink keeps boundary points in.
    """
    h = margin * (1.0 - 1e-5)
    corners = [np.asarray(xy) + np.array([sx * h, sy * h]) for sx in (-1, 1) for sy in (-1, 1)]
    return np.all([_in_free_cell(c) for c in corners], axis=0)


def _wall_distance(xy: np.ndarray) -> np.ndarray:
    """Signed distance (m) of each point ``[..., 2]`` to the walls: negative inside."""
    walls = np.array([[c == 1 for c in row] for row in MAZE_LAYOUT])
    xy = np.asarray(xy)[..., None, :]

    def to_cells(mask):  # distance to the nearest cell of the mask
        lows = np.array([(8.0 * j - 12.0, 8.0 * i - 12.0) for i, j in np.argwhere(mask)])
        return np.linalg.norm(np.clip(xy, lows, lows + 8.0) - xy, axis=-1).min(axis=-1)

    return to_cells(walls) - to_cells(~walls)


def _snapshot_batch(xy, quat=(1.0, 0.0, 0.0, 0.0), z=0.55, qvel=None) -> Snapshot:
    """A batch of ant states at torso positions ``xy [B, 2]`` in the home pose, the torso
    at height ``z`` with orientation ``quat`` (shared, or one per ant)."""
    home = np.array([0, 0, 0.55, 1, 0, 0, 0, 0, 1, 0, -1, 0, -1, 0, 1], np.float32)
    qpos = np.tile(home, (B, 1))
    qpos[:, :2] = xy
    qpos[:, 2] = z
    qpos[:, 3:7] = quat
    qvel = np.zeros((B, 14), np.float32) if qvel is None else np.asarray(qvel, np.float32)
    return Snapshot(qpos=jnp.asarray(qpos), qvel=jnp.asarray(qvel))


def _zaxis(quat) -> np.ndarray:
    """The z axis of the frame rotated by unit quaternion ``quat`` (w, x, y, z)."""
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, np.float64))
    return mat.reshape(3, 3)[:, 2]


def _torso_xy(state) -> np.ndarray:
    return np.asarray(state.pipeline_state.qpos[:, :2])


def _feet_xy(env, state) -> np.ndarray:
    ids = [env.mj_model.geom(f"foot_{i}").id for i in range(1, 5)]
    return np.asarray(state.pipeline_state.geom_xpos[:, ids, :2])


def _no_active_contact_dropped(state) -> bool:
    """Whether MJX's max_contact_points cap kept every touching contact.

    The cap keeps the deepest contacts; if the shallowest one kept is not touching
    (distance >= 0), none of the dropped (shallower) ones was either.
    """
    dist = np.asarray(state.pipeline_state._impl.contact.dist)
    return bool(np.all(dist.max(axis=-1) >= 0))


def _random_actions(key, n):
    return jax.random.uniform(key, (n, B, 8), minval=-1.0, maxval=1.0)


# ------------------------------------------------------------------ fixture
@pytest.fixture(scope="module")
def env() -> AntMaze:
    return envs_mjx.make("antmaze")


@pytest.fixture(scope="module")
def fns(env):
    """Jitted, vmapped env functions, built once for the whole module."""
    return batched_fns(env)


@pytest.fixture(scope="module")
def rollout(fns):
    """A reset batch and 60 random-action steps from it (shared by several tests)."""
    return random_rollout(fns, _random_actions(jax.random.PRNGKey(1), 60))


# ------------------------------------------------------------ maze geometry
def test_layout_free_cells_form_the_u_corridor():
    assert CELL_SIZE == 8.0 and maze_walls().shape == (5, 5)
    centres = {tuple(cell_center(i, j)) for i, j in maze_free_cells()}
    assert centres == {(0, 0), (8, 0), (16, 0), (16, 8), (16, 16), (8, 16), (0, 16)}
    assert maze_walls().sum() == 18
    for i, j in maze_free_cells():
        assert tuple(xy_to_cell(cell_center(i, j) + 3.9)) == (i, j)
        assert _in_free_cell(cell_center(i, j) - 3.9)
    # the test's own wall distance: 4 m from the start cell's centre, negative in walls
    np.testing.assert_allclose(_wall_distance(np.array([[0, 0], [-5, 0], [13, 3], [8, 8]])),
                               [4.0, -1.0, np.sqrt(2.0), -4.0])


def test_free_cells_connected_by_bfs():
    assert free_cells_connected()
    # the check can fail: wall off the corridor's turn and the far arm is cut off
    blocked = tuple(tuple(1 if (i, j) == (2, 3) else c for j, c in enumerate(row))
                    for i, row in enumerate(MAZE_LAYOUT))
    assert not free_cells_connected(blocked)
    # an independent BFS over the layout reaches every free cell from the start
    walls = maze_walls()
    seen, queue = {(1, 1)}, deque([(1, 1)])
    while queue:
        i, j = queue.popleft()
        for a, b in ((i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)):
            if not walls[a, b] and (a, b) not in seen:
                seen.add((a, b))
                queue.append((a, b))
    assert len(seen) == 7


def test_xml_walls_cover_exactly_the_wall_cells(env):
    m = env.mj_model
    walls = [g for g in range(m.ngeom) if m.geom(g).name.startswith("wall_")]
    assert len(walls) == 5
    # a grid of points off the cell boundaries: inside some wall box iff in a wall cell
    grid = np.stack(np.meshgrid(np.arange(-11.75, 28, 0.5), np.arange(-11.75, 28, 0.5)), -1)
    inside = np.zeros(grid.shape[:2], bool)
    for g in walls:
        lo, hi = m.geom_pos[g, :2] - m.geom_size[g, :2], m.geom_pos[g, :2] + m.geom_size[g, :2]
        inside |= np.all((grid > lo) & (grid < hi), axis=-1)
        assert m.geom_size[g, 2] * 2 == pytest.approx(4.0)  # 4 m tall, on the floor
    np.testing.assert_array_equal(inside, ~_in_free_cell(grid))


def test_wall_faces_are_half_spaces_bounding_the_free_space(env):
    m = env.mj_model
    pts = np.random.default_rng(0).uniform(-12, 28, (20000, 2))
    free = _in_free_cell(pts)
    for side in ("south", "north", "west", "east"):
        face, box = m.geom(f"face_{side}"), m.geom(f"wall_{side}")
        assert face.type == mujoco.mjtGeom.mjGEOM_PLANE
        normal = _zaxis(face.quat)
        signed = (pts - face.pos[:2]) @ normal[:2]
        assert abs(normal[2]) < 1e-9 and np.all(signed[free] >= 0)  # free space in front
        lo, hi = box.pos[:2] - box.size[:2], box.pos[:2] + box.size[:2]
        in_box = np.all((pts > lo) & (pts < hi), axis=-1)
        assert in_box.any() and np.all(signed[in_box] < 0)  # the wall behind
        assert np.min(np.abs(signed[in_box])) < 0.1  # the plane is the box's inner face


def test_contacts_are_the_explicit_pairs_only(env):
    m = env.mj_model
    assert not m.geom_contype.any() and not m.geom_conaffinity.any()
    name = lambda g: m.geom(g).name  # noqa: E731
    pairs = [frozenset((name(a), name(b))) for a, b in zip(m.pair_geom1, m.pair_geom2)]
    body = ["torso"] + [f"foot_{i}" for i in range(1, 5)]
    walls = ["face_south", "face_north", "face_west", "face_east", "wall_inner"]
    expected = {frozenset(("floor", g)) for g in body}
    expected |= {frozenset((g, w)) for g in body for w in walls}
    assert len(pairs) == len(expected) and set(pairs) == expected


# ---------------------------------------------------------------- samplers
def test_free_rectangles_are_the_eroded_free_space():
    pts = np.random.default_rng(0).uniform(-12, 28, (20000, 2))
    for margin in (0.0, 0.5, 1.0, 2.0):
        rects = free_rectangles(margin)
        lo, hi = rects[None, :, :2], rects[None, :, 2:]
        in_union = np.any(np.all((pts[:, None] >= lo) & (pts[:, None] <= hi), -1), -1)
        np.testing.assert_array_equal(in_union, _clear_of_walls(pts, margin))
        # disjoint boxes: their areas add up to the free area
        area = np.prod(rects[:, 2:] - rects[:, :2], axis=-1).sum()
        expected = 2 * (24 - 2 * margin) * (8 - 2 * margin) + (8 - 2 * margin) * (8 + 2 * margin)
        assert area == pytest.approx(expected, rel=1e-5)


def test_samplers_never_place_ant_or_goal_in_a_wall(env, fns):
    start, goal = fns.sample(jax.random.split(jax.random.PRNGKey(3), 20000))
    start, goal = np.asarray(start), np.asarray(goal)
    assert _clear_of_walls(start, env.config.start_margin).all()
    assert _clear_of_walls(goal, env.config.goal_margin).all()
    assert not _clear_of_walls(start, env.config.start_margin + 0.2).all()  # margin is tight
    # uniform over the free space: every free cell gets its share of the samples
    for xy, margin in ((start, env.config.start_margin), (goal, env.config.goal_margin)):
        cells = xy_to_cell(xy)
        share_corner = np.mean((cells == [3, 1]).all(-1))  # dead end of the far arm
        area_corner = (8 - 2 * margin) * (8 - margin)
        area_total = 2 * (24 - 2 * margin) * (8 - 2 * margin) + (8 - 2 * margin) * (8 + 2 * margin)
        assert share_corner == pytest.approx(area_corner / area_total, abs=0.01)
        assert {tuple(c) for c in cells} == {tuple(c) for c in maze_free_cells()}


def test_reset_is_a_fresh_upright_ant_at_the_sampled_start(env, rollout):
    state = rollout[0]
    qpos = np.asarray(state.pipeline_state.qpos)
    assert _clear_of_walls(qpos[:, :2], env.config.start_margin).all()
    np.testing.assert_allclose(qpos[:, 2], 0.55)
    np.testing.assert_allclose(qpos[:, 3:7], np.tile([1.0, 0, 0, 0], (B, 1)))
    home = np.array([0, 1, 0, -1, 0, -1, 0, 1])
    assert 0 < np.abs(qpos[:, 7:] - home).max() <= env.config.joint_noise + 1e-6
    assert len({tuple(g) for g in np.asarray(state.info["goal"]).round(4)}) == B


# ---------------------------------------------------------------- contract
def test_reset_and_step_shapes_and_info(env, rollout):
    assert env.observation_size == OBS_SIZE and env.action_size == 8
    assert env.action_bins is None and env.goal_size == 2 and env.start_size == 2
    assert env.episode_length == 500 and env.success_threshold == 2.0
    for state in (rollout[0], rollout[-1]):
        assert state.obs.shape == (B, OBS_SIZE) and state.obs.dtype == jnp.float32
        assert set(state.info) >= {"goal", "achieved_goal", "success", "steps", "truncation"}
        d = state.pipeline_state
        np.testing.assert_array_equal(state.obs[:, :15], d.qpos)
        np.testing.assert_array_equal(state.obs[:, 15:29], d.qvel)
        np.testing.assert_array_equal(state.obs[:, -2:], state.info["goal"])
        np.testing.assert_array_equal(state.info["achieved_goal"], d.qpos[:, :2])
        assert state.reward.shape == state.done.shape == (B,)
    assert int(rollout[-1].info["steps"][0]) == 60
    assert env.dt == pytest.approx(0.1)
    # the action is a torque command: 30 * action N m on each joint (gear 1)
    d = rollout[-1].pipeline_state
    last_action = _random_actions(jax.random.PRNGKey(1), 60)[-1]
    np.testing.assert_allclose(d.ctrl, 30.0 * last_action, rtol=1e-6)
    np.testing.assert_allclose(d.actuator_force, d.ctrl, rtol=1e-6)
    assert d._impl.contact.dist.shape == (B, 12)  # the max_contact_points cap


def test_config_overrides():
    env = envs_mjx.make("antmaze", episode_length=3, goal_margin=1.0, action_scale=10.0)
    assert env.episode_length == 3 and env.config.action_scale == 10.0
    np.testing.assert_allclose(env.subgoal_bounds(None)[0], [-3.0, -3.0])
    with pytest.raises(TypeError):
        envs_mjx.make("antmaze", no_such_field=1)
    with pytest.raises(ValueError):
        envs_mjx.make("antmaze", goal_margin=4.0)


def test_random_steps_stay_finite_and_in_the_maze(env, rollout):
    for state in rollout:
        assert np.isfinite(np.asarray(state.obs)).all()
        assert _wall_distance(_torso_xy(state)).min() >= MIN_CLEARANCE
        assert _no_active_contact_dropped(state)
    moved = np.linalg.norm(_torso_xy(rollout[-1]) - _torso_xy(rollout[0]), axis=-1)
    assert moved.max() > 0.05  # the torques do move the ant
    # reward and success agree with the distance to the goal
    s = rollout[-1]
    dist = np.linalg.norm(np.asarray(s.info["achieved_goal"] - s.info["goal"]), axis=-1)
    np.testing.assert_array_equal(np.asarray(s.reward), (dist < 2.0).astype(np.float32))
    np.testing.assert_array_equal(np.asarray(s.info["success"]), np.asarray(s.reward))


def test_time_limit_truncates_and_success_terminates(env, fns, rollout):
    state = rollout[-1]
    far_goal = state.info["achieved_goal"] + jnp.array([0.0, 12.0])
    limit = env.episode_length
    info = {**state.info, "goal": far_goal, "steps": jnp.full((B,), limit - 2, jnp.int32)}
    state = state.replace(info=info)
    zeros = jnp.zeros((B, 8))
    s1 = fns.step(state, zeros)
    assert np.all(np.asarray(s1.done) == 0) and np.all(np.asarray(s1.info["truncation"]) == 0)
    s2 = fns.step(s1, zeros)
    np.testing.assert_array_equal(np.asarray(s2.info["steps"]), limit)
    np.testing.assert_array_equal(np.asarray(s2.info["truncation"]), 1.0)
    np.testing.assert_array_equal(np.asarray(s2.done), 1.0)
    np.testing.assert_array_equal(np.asarray(s2.reward), 0.0)
    # a goal under the ant: success ends the episode, which is then no truncation
    at_goal = s1.replace(info={**s1.info, "goal": s1.info["achieved_goal"]})
    s3 = fns.step(at_goal, zeros)
    np.testing.assert_array_equal(np.asarray(s3.reward), 1.0)
    np.testing.assert_array_equal(np.asarray(s3.done), 1.0)
    np.testing.assert_array_equal(np.asarray(s3.info["truncation"]), 0.0)


def test_success_threshold_is_exact(env):
    goal = jnp.array([16.0, 8.0])
    for dist, expect in ((1.99, 1.0), (2.01, 0.0), (0.0, 1.0), (5.0, 0.0)):
        for direction in (jnp.array([1.0, 0.0]), jnp.array([0.6, -0.8])):
            achieved = goal + dist * direction
            assert float(env.reward(achieved, goal)) == expect
    # the same through the env's bookkeeping on a constructed state
    state = env.reset_task(jax.random.PRNGKey(0), jnp.array([16.0, 6.0]), goal)
    data = state.pipeline_state
    for dist, expect in ((1.99, 1.0), (2.01, 0.0)):
        achieved = goal + jnp.array([0.0, -dist])
        out = env.finish_step(state, data, state.obs, achieved)
        assert float(out.info["success"]) == expect and float(out.done) == expect


def test_hard_task_reset_is_exact(env, fns):
    start, goal = env.task("hard")
    np.testing.assert_array_equal(start, [0.0, 0.0])
    np.testing.assert_array_equal(goal, [0.0, 16.0])
    rngs = jax.random.split(jax.random.PRNGKey(5), B)
    state = fns.reset_task(rngs, jnp.tile(start, (B, 1)), jnp.tile(goal, (B, 1)))
    np.testing.assert_array_equal(state.obs[:, :2], 0.0)
    np.testing.assert_array_equal(state.obs[:, -2:], np.tile([0.0, 16.0], (B, 1)))
    np.testing.assert_array_equal(state.info["achieved_goal"], 0.0)
    distance = env.goal_distance(state.info["achieved_goal"], state.info["goal"])
    np.testing.assert_array_equal(distance, 16.0)
    with pytest.raises(KeyError, match="hard"):
        env.task("easy")


def test_snapshot_restore_round_trip(env, fns, rollout):
    state = rollout[30]
    snap = jax.vmap(env.snapshot)(state)
    new_goal = jnp.tile(jnp.array([8.0, 16.0]), (B, 1))
    restored = fns.restore(snap, new_goal)
    np.testing.assert_array_equal(restored.obs[:, :-2], state.obs[:, :-2])
    np.testing.assert_array_equal(restored.obs[:, -2:], new_goal)
    np.testing.assert_array_equal(restored.info["steps"], 0)
    np.testing.assert_array_equal(restored.done, 0.0)
    # the restored episode replays the original physics (the solver's warm start is
    # part of the snapshot); without it, it is still deterministic
    actions = _random_actions(jax.random.PRNGKey(1), 60)[30:40]
    a = restored
    cold = fns.restore(Snapshot(qpos=snap.qpos, qvel=snap.qvel), new_goal)
    cold_again = fns.restore(Snapshot(qpos=snap.qpos, qvel=snap.qvel), new_goal)
    for act in actions:
        a, cold, cold_again = fns.step(a, act), fns.step(cold, act), fns.step(cold_again, act)
    np.testing.assert_allclose(a.obs[:, :-2], rollout[40].obs[:, :-2], atol=1e-5)
    np.testing.assert_array_equal(cold.obs, cold_again.obs)


def test_relabel_and_reward_agree(env, rollout):
    state = rollout[-1]
    new_goal = state.info["achieved_goal"] + jnp.array([1.0, 1.0])
    obs = env.relabel(state.obs, new_goal)
    np.testing.assert_array_equal(obs[:, :-2], state.obs[:, :-2])
    np.testing.assert_array_equal(obs[:, -2:], new_goal)
    # relabelled to the achieved goal, the transition is a success; far away, it is not
    achieved = state.info["achieved_goal"]
    relabelled_goal = env.relabel(state.obs, achieved)[:, -2:]
    np.testing.assert_array_equal(env.reward(achieved, relabelled_goal), 1.0)
    np.testing.assert_array_equal(env.reward(achieved, achieved + 2.5), 0.0)
    np.testing.assert_array_equal(env.reward(achieved, new_goal), 1.0)  # sqrt(2) < 2


def test_imagine_replaces_only_the_torso_xy(env, rollout):
    state = rollout[-1]
    sub = jnp.tile(jnp.array([16.0, 8.0]), (B, 1))
    obs = jax.vmap(env.imagine)(state, sub)
    assert obs.shape == state.obs.shape
    np.testing.assert_array_equal(obs[:, :2], sub)
    np.testing.assert_array_equal(obs[:, 2:], state.obs[:, 2:])


def test_subgoal_bounds_and_projection(env, fns):
    low, high = env.subgoal_bounds(None)
    np.testing.assert_allclose(low, [-3.5, -3.5])
    np.testing.assert_allclose(high, [19.5, 19.5])
    margin = env.config.goal_margin
    # points in walls (and outside the maze) move to the nearest free point
    # (in walls, in the margin band along the inner wall's end and at its corner, outside)
    inside = jnp.array([[4.0, 6.0], [4.0, 10.0], [-6.0, 0.0], [10.0, 6.5],
                        [12.2, 5.0], [12.3, 3.8], [30.0, 30.0]])
    expect = np.array([[4.0, 4 - margin], [4.0, 12 + margin], [-4 + margin, 0.0],
                       [12 + margin, 6.5], [12 + margin, 5.0], [12 + margin, 3.8],
                       [20 - margin, 20 - margin]])
    np.testing.assert_allclose(fns.project(inside), expect, atol=1e-5)
    # nearest: no point of a dense grid over the goal region is closer
    axis = np.linspace(-4, 20, 241)
    grid = np.stack(np.meshgrid(axis, axis), -1).reshape(-1, 2)
    grid = grid[_clear_of_walls(grid, margin)]
    pts = np.random.default_rng(1).uniform(-8, 24, (100, 2)).astype(np.float32)
    proj = np.asarray(fns.project(jnp.asarray(pts)))
    assert _clear_of_walls(proj, margin * 0.999).all()
    nearest = np.sqrt(((pts[:, None] - grid[None]) ** 2).sum(-1)).min(1)
    assert np.all(np.linalg.norm(proj - pts, axis=-1) <= nearest + 1e-4)
    # free points are left alone, under vmap too
    _, goals = fns.sample(jax.random.split(jax.random.PRNGKey(9), 512))
    np.testing.assert_array_equal(jax.vmap(lambda g: env.project_subgoal(None, g))(goals), goals)


# ----------------------------------------------------------------- physics
def test_flipped_ant_stays_finite(env, fns):
    xy = np.array([[0.0, 0.0], [8.0, 0.0], [16.0, 0.0], [16.0, 8.0]] * 2)
    snap = _snapshot_batch(xy, quat=(0.0, 1.0, 0.0, 0.0), z=0.6)  # upside down
    state = fns.restore(snap, jnp.zeros((B, 2)))
    sign = jnp.where(jnp.arange(B)[:, None] % 2 == 0, 1.0, -1.0)
    actions = _random_actions(jax.random.PRNGKey(2), 80)
    for t, a in enumerate(actions):
        a = jnp.where(jnp.arange(B)[:, None] < 4, sign * (-1.0) ** (t // 5), a)  # max torques
        state = fns.step(state, a)
        assert np.isfinite(np.asarray(state.obs)).all()
        assert _no_active_contact_dropped(state)
    z = np.asarray(state.pipeline_state.qpos[:, 2])
    assert np.all(z > MIN_CLEARANCE) and np.all(z < 2.0)  # on the floor


def test_torso_up_z_is_mujocos_rotated_z_axis():
    rng = np.random.default_rng(0)
    for q in [(1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0), *rng.normal(size=(20, 4))]:
        q = np.asarray(q, np.float64) / np.linalg.norm(q)
        np.testing.assert_allclose(torso_up_z(jnp.asarray(q, jnp.float32)), _zaxis(q)[2],
                                   atol=1e-6)


def test_episode_diagnostics_tell_a_flipped_ant(env, fns):
    """``upside_down`` is 1 for ants laid on their backs and left to settle (zero torque),
    0 for upright ones; ``goal_distance`` is the torso's distance to the goal."""
    xy = np.array([[0.0, 0.0], [8.0, 0.0], [16.0, 0.0], [16.0, 8.0]] * 2, np.float32)
    up, down = _snapshot_batch(xy), _snapshot_batch(xy, quat=(0.0, 1.0, 0.0, 0.0), z=0.6)
    flipped = np.arange(B) % 2 == 1
    snap = Snapshot(qpos=jnp.where(flipped[:, None], down.qpos, up.qpos), qvel=up.qvel)
    state = fns.restore(snap, jnp.asarray(xy + np.array([3.0, 4.0], np.float32)))
    for _ in range(20):
        state = fns.step(state, jnp.zeros((B, 8)))
    diag = jax.vmap(env.episode_diagnostics)(state)
    np.testing.assert_array_equal(diag["upside_down"], flipped.astype(np.float32))
    torso = _torso_xy(state)
    np.testing.assert_allclose(diag["goal_distance"],
                               np.linalg.norm(torso - (xy + [3.0, 4.0]), axis=-1), rtol=1e-5)
    assert np.all(np.abs(diag["goal_distance"] - 5.0) < 1.0)  # they stayed where they were


def test_dense_reward_adds_the_progress_toward_the_goal():
    """``reward=dense`` (a diagnosis setting): the reward is the sparse success plus the
    step's progress toward the goal; success and done stay the sparse ones. PPO only."""
    from pair_jax import config, presets
    from pair_jax.trainers import checks

    dense = envs_mjx.make("antmaze", reward="dense")
    step = jax.jit(dense.step)
    goal = jnp.array([2.5, 0.0])
    state = jax.jit(dense.reset_task)(jax.random.PRNGKey(0), jnp.zeros(2), goal)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (12, 8), minval=-1.0, maxval=1.0)
    progress = []
    for a in actions:
        before = np.linalg.norm(np.asarray(state.info["achieved_goal"]) - goal)
        state = step(state, a)
        after = np.linalg.norm(np.asarray(state.info["achieved_goal"]) - goal)
        success = float(dense.reward(state.info["achieved_goal"], goal))
        assert float(state.info["success"]) == success == float(state.done) * success
        np.testing.assert_allclose(float(state.reward), success + before - after, atol=1e-5)
        progress.append(before - after)
    assert np.abs(progress).max() > 1e-3  # the ant moved: the test is not passed by zeros
    with pytest.raises(ValueError, match="reward"):
        envs_mjx.make("antmaze", reward="shaped")
    assert not dense.sparse_reward and envs_mjx.make("antmaze").sparse_reward
    cfg = config.replace(presets.preset("antmaze", "cpu"), env_options=("reward=dense",))
    (problem,) = checks.problems(cfg.validate(), dense)
    assert problem.startswith("env_options:") and "--algo ppo" in problem
    assert checks.problems(config.replace(cfg, algo="ppo"), dense) == []


def _push_into_walls(env, fns, steps: int, force: float, seed: int, max_sink=MAX_SINK):
    """Drives eight ants at walls (5 m/s, a torso force, random torques) for ``steps``.

    Every step, the torso and the feet must sink at most ``max_sink`` into a wall;
    every ant must have touched its wall (so the test is not passed by falling short).
    """
    # torso xy, push direction: each wall face, the inner wall's end and a corner
    setups = [((-2.5, 0.0), (-1, 0)), ((0.0, -2.5), (0, -1)), ((2.0, 2.5), (0, 1)),
              ((2.0, 13.5), (0, -1)), ((18.5, 8.0), (1, 0)), ((8.0, 18.5), (0, 1)),
              ((13.5, 8.0), (-1, 0)), ((18.5, -2.5), (0.7071, -0.7071))]
    xy = np.array([s[0] for s in setups], np.float32)
    direction = np.array([s[1] for s in setups], np.float32)
    qvel = np.zeros((B, 14), np.float32)
    qvel[:, :2] = 5.0 * direction  # 5 m/s toward the wall
    state = fns.restore(_snapshot_batch(xy, qvel=qvel), jnp.zeros((B, 2)))
    xfrc = np.zeros((B, env.mj_model.nbody, 6), np.float32)
    xfrc[:, 1, :2] = force * direction  # body 1 is the torso
    data = state.pipeline_state.replace(xfrc_applied=jnp.asarray(xfrc))
    state = state.replace(pipeline_state=data)
    cells = xy_to_cell(xy)
    names = ("face_south", "face_north", "face_west", "face_east", "wall_inner")
    wall_ids = [env.mj_model.geom(n).id for n in names]
    touched = np.zeros(B, bool)
    for a in _random_actions(jax.random.PRNGKey(seed), steps):
        state = fns.step(state, a)
        contact = state.pipeline_state._impl.contact
        on_wall = np.isin(np.asarray(contact.geom), wall_ids).any(-1)
        touched |= ((np.asarray(contact.dist) < 0) & on_wall).any(-1)
        assert np.isfinite(np.asarray(state.obs)).all()
        assert _wall_distance(_torso_xy(state)).min() >= TORSO_RADIUS - max_sink
        new = xy_to_cell(_torso_xy(state))
        assert np.all(np.abs(new - cells).sum(-1) <= 1)  # only ever into a neighbour cell
        cells = new
        assert _wall_distance(_feet_xy(env, state)).min() >= FOOT_RADIUS - max_sink
        assert _no_active_contact_dropped(state)
    assert touched.all()
    return xy, _torso_xy(state)


def test_ant_cannot_cross_a_wall(env, fns):
    start, end = _push_into_walls(env, fns, steps=40, force=30.0, seed=4)
    assert np.all(xy_to_cell(end) == xy_to_cell(start))


@pytest.mark.slow
def test_ant_cannot_cross_a_wall_under_long_hard_pushes(env, fns):
    # forces of about 1, 11 and 33 times the ant's weight (0.91 kg)
    for seed, force, max_sink in ((5, 10.0, 0.2), (6, 100.0, 0.2), (7, 300.0, 0.35)):
        _push_into_walls(env, fns, steps=500, force=force, seed=seed, max_sink=max_sink)


@pytest.mark.slow
def test_long_random_episodes_stay_finite_and_in_the_maze(env, fns):
    state = fns.reset(jax.random.split(jax.random.PRNGKey(11), B))
    cells = xy_to_cell(_torso_xy(state))
    for a in _random_actions(jax.random.PRNGKey(12), 1000):
        state = fns.step(state, a)
        assert np.isfinite(np.asarray(state.obs)).all()
        xy = _torso_xy(state)
        assert _wall_distance(xy).min() >= MIN_CLEARANCE
        assert _no_active_contact_dropped(state)
        new = xy_to_cell(xy)
        assert np.all(np.abs(new - cells).sum(-1) <= 1)  # moves only to a neighbour cell
        cells = new


def test_success_and_time_limit_are_the_reward_and_episode_length(env, rollout):
    assert_success_is_reward(env, rollout)
