"""PointMaze: the maze it shares with AntMaze, the GoalEnv contract, the physics, and
one PAIR phase (task reduction included) at tiny size.

One module-scoped fixture builds the env and its jitted, vmapped functions once, at
one batch size, so the file compiles a single MJX step program; tests that need a
particular physical state build it with ``restore`` from a hand-made snapshot.
"""

from __future__ import annotations


import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs_mjx
from envs_mjx.maze import MAZE_LAYOUT, free_rectangles, maze_free_cells, xy_to_cell
from envs_mjx.base import Snapshot
from envs_mjx.pointmaze import PointMaze
from pair_jax import config, hyper, presets
from pair_jax.blocks.episodes import ONLINE, REDUCTION
from pair_jax.run.build import make_trainer
from tests import one_lane
from tests.goal_contract import (
    assert_imagine_moves_only_the_xy,
    assert_success_is_reward,
    batched_fns,
    random_rollout,
    tiny_pair_config,
)

B = 8  # every jitted physics call in this file runs at this batch size
OBS_SIZE = 6
RADIUS = 0.5
MAX_SINK = 0.05  # held against a wall at full push the sphere rests about 0.01 m deep
MAX_TRANSIENT = 0.25 + 0.01  # arriving at 10 m/s it may first sink one 25 ms step's travel


# ------------------------------------------------------------------ helpers
def _in_free_cell(xy: np.ndarray) -> np.ndarray:
    """Whether each point ``[..., 2]`` lies in a free cell of MAZE_LAYOUT (written from
    the layout alone: cell (i, j) spans x in [8 j - 12, 8 j - 4), y in [8 i - 12, 8 i - 4))."""
    walls = np.array([[c == 1 for c in row] for row in MAZE_LAYOUT])
    col = np.floor((xy[..., 0] + 12.0) / 8.0).astype(int)
    row = np.floor((xy[..., 1] + 12.0) / 8.0).astype(int)
    inside = (row >= 0) & (row < 5) & (col >= 0) & (col < 5)
    return inside & ~walls[np.clip(row, 0, 4), np.clip(col, 0, 4)]


def _clear_of_walls(xy: np.ndarray, margin: float) -> np.ndarray:
    """Whether the square of half side ``margin`` around each point is wall-free."""
    h = margin * (1.0 - 1e-5)
    corners = [np.asarray(xy) + np.array([sx * h, sy * h]) for sx in (-1, 1) for sy in (-1, 1)]
    return np.all([_in_free_cell(c) for c in corners], axis=0)


def _wall_distance(xy: np.ndarray) -> np.ndarray:
    """Signed distance (m) of each point ``[..., 2]`` to the walls: negative inside."""
    walls = np.array([[c == 1 for c in row] for row in MAZE_LAYOUT])
    xy = np.asarray(xy)[..., None, :]

    def to_cells(mask):
        lows = np.array([(8.0 * j - 12.0, 8.0 * i - 12.0) for i, j in np.argwhere(mask)])
        return np.linalg.norm(np.clip(xy, lows, lows + 8.0) - xy, axis=-1).min(axis=-1)

    return to_cells(walls) - to_cells(~walls)


def _snapshot(xy, qvel=None) -> Snapshot:
    xy = jnp.asarray(np.broadcast_to(np.asarray(xy, np.float32), (B, 2)))
    qvel = jnp.zeros((B, 2)) if qvel is None else jnp.asarray(qvel, jnp.float32)
    return Snapshot(qpos=xy, qvel=qvel)


def _random_actions(key, n):
    return jax.random.uniform(key, (n, B, 2), minval=-1.0, maxval=1.0)


# ------------------------------------------------------------------ fixture
@pytest.fixture(scope="module")
def env() -> PointMaze:
    return envs_mjx.make("pointmaze")


@pytest.fixture(scope="module")
def fns(env):
    """Jitted, vmapped env functions, built once for the whole module."""
    return batched_fns(env)


@pytest.fixture(scope="module")
def rollout(fns):
    """A reset batch and 60 random-action steps from it."""
    return random_rollout(fns, _random_actions(jax.random.PRNGKey(1), 60))


# ------------------------------------------------------------ the model
def test_xml_walls_and_contacts(env):
    m = env.mj_model
    walls = [g for g in range(m.ngeom) if m.geom(g).name.startswith("wall_")]
    grid = np.stack(np.meshgrid(np.arange(-11.75, 28, 0.5), np.arange(-11.75, 28, 0.5)), -1)
    inside = np.zeros(grid.shape[:2], bool)
    for g in walls:
        lo, hi = m.geom_pos[g, :2] - m.geom_size[g, :2], m.geom_pos[g, :2] + m.geom_size[g, :2]
        inside |= np.all((grid > lo) & (grid < hi), axis=-1)
    np.testing.assert_array_equal(inside, ~_in_free_cell(grid))
    # collisions: only the point against the four outer faces and the inner box
    assert not m.geom_contype.any() and not m.geom_conaffinity.any()
    pairs = {frozenset((m.geom(a).name, m.geom(b).name)) for a, b in zip(m.pair_geom1, m.pair_geom2)}
    faces = ("face_south", "face_north", "face_west", "face_east", "wall_inner")
    assert pairs == {frozenset(("point", f)) for f in faces} and m.npair == 5
    for side in ("south", "north", "west", "east"):  # each face is its wall box's inner side
        face = m.geom(f"face_{side}")
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, face.quat)
        normal = mat.reshape(3, 3)[:2, 2]
        pts = np.random.default_rng(0).uniform(-12, 28, (5000, 2))
        assert np.all((pts[_in_free_cell(pts)] - face.pos[:2]) @ normal >= 0)
    assert m.nq == m.nv == m.nu == 2 and m.geom("point").size[0] == RADIUS


def test_shapes_info_and_velocity_command(env, rollout):
    assert env.observation_size == OBS_SIZE and env.action_size == 2
    assert env.action_bins is None and env.goal_size == 2 and env.start_size == 2
    assert env.episode_length == 60 and env.success_threshold == 2.0
    assert env.dt == pytest.approx(0.1)
    for state in (rollout[0], rollout[-1]):
        d = state.pipeline_state
        assert state.obs.shape == (B, OBS_SIZE) and state.obs.dtype == jnp.float32
        np.testing.assert_array_equal(state.obs[:, :2], d.qpos)
        np.testing.assert_array_equal(state.obs[:, 2:4], d.qvel)
        np.testing.assert_array_equal(state.obs[:, -2:], state.info["goal"])
        np.testing.assert_array_equal(state.info["achieved_goal"], d.qpos)
        np.testing.assert_array_equal(env.achieved_goal(state.obs), d.qpos)
    np.testing.assert_array_equal(rollout[0].pipeline_state.qvel, 0.0)  # starts at rest
    assert int(rollout[-1].info["steps"][0]) == 60
    last = _random_actions(jax.random.PRNGKey(1), 60)[-1]
    np.testing.assert_allclose(rollout[-1].pipeline_state.ctrl, 10.0 * last, rtol=1e-6)


def test_free_space_speed_is_the_command(env, fns):
    # the deadbeat servo: away from walls the point moves action_scale * action * dt
    state = fns.restore(_snapshot([8.0, 0.0]), jnp.zeros((B, 2)))
    action = jnp.tile(jnp.array([0.3, -0.2]), (B, 1))
    s1 = fns.step(state, action)
    s2 = fns.step(s1, action)
    np.testing.assert_allclose(s2.pipeline_state.qvel, np.tile([3.0, -2.0], (B, 1)), atol=1e-5)
    np.testing.assert_allclose(s2.obs[:, :2] - s1.obs[:, :2], np.tile([0.3, -0.2], (B, 1)),
                               atol=1e-5)


def test_config_overrides_and_refusals():
    env = envs_mjx.make("pointmaze", episode_length=7, goal_margin=1.0, action_scale=2.0)
    assert env.episode_length == 7 and env.config.action_scale == 2.0
    np.testing.assert_allclose(env.mj_model.actuator_ctrlrange, [[-2.0, 2.0]] * 2)
    np.testing.assert_allclose(env.subgoal_bounds(None)[0], [-3.0, -3.0])
    with pytest.raises(TypeError):
        envs_mjx.make("pointmaze", no_such_field=1)
    for bad, match in (({"goal_margin": 4.0}, "margin"), ({"action_scale": 0.0}, "action_scale"),
                       ({"substeps": 0}, "substeps"), ({"success_threshold": 0.0},
                                                       "success_threshold")):
        with pytest.raises(ValueError, match=match):
            envs_mjx.make("pointmaze", **bad)


# ---------------------------------------------------------------- samplers
def test_samplers_never_place_point_or_goal_in_a_wall(env, fns):
    start, goal = fns.sample(jax.random.split(jax.random.PRNGKey(3), 20000))
    start, goal = np.asarray(start), np.asarray(goal)
    assert _clear_of_walls(start, env.config.start_margin).all()
    assert _clear_of_walls(goal, env.config.goal_margin).all()
    assert not _clear_of_walls(start, env.config.start_margin + 0.2).all()  # margin is tight
    for xy in (start, goal):  # every free cell gets samples
        assert {tuple(c) for c in xy_to_cell(xy)} == {tuple(c) for c in maze_free_cells()}
    np.testing.assert_array_equal(np.asarray(env._goal_rects), free_rectangles(0.5))


def test_reset_is_the_sampled_start_at_rest(env, rollout):
    state = rollout[0]
    assert _clear_of_walls(np.asarray(state.pipeline_state.qpos), env.config.start_margin).all()
    assert len({tuple(g) for g in np.asarray(state.info["goal"]).round(4)}) == B


# ---------------------------------------------------------------- contract
def test_random_steps_stay_finite_and_in_the_maze(rollout):
    for state in rollout:
        assert np.isfinite(np.asarray(state.obs)).all()
        assert _wall_distance(np.asarray(state.pipeline_state.qpos)).min() > RADIUS - MAX_TRANSIENT
    moved = np.linalg.norm(rollout[-1].obs[:, :2] - rollout[0].obs[:, :2], axis=-1)
    assert moved.max() > 1.0
    s = rollout[-1]
    dist = np.linalg.norm(np.asarray(s.info["achieved_goal"] - s.info["goal"]), axis=-1)
    np.testing.assert_array_equal(np.asarray(s.reward), (dist < 2.0).astype(np.float32))


def test_time_limit_truncates_and_success_terminates(env, fns, rollout):
    state = rollout[-1]
    far_goal = state.info["achieved_goal"] + jnp.array([0.0, 12.0])
    info = {**state.info, "goal": far_goal,
            "steps": jnp.full((B,), env.episode_length - 2, jnp.int32)}
    zeros = jnp.zeros((B, 2))
    s1 = fns.step(state.replace(info=info), zeros)
    assert np.all(np.asarray(s1.done) == 0)
    s2 = fns.step(s1, zeros)
    np.testing.assert_array_equal(np.asarray(s2.info["truncation"]), 1.0)
    np.testing.assert_array_equal(np.asarray(s2.done), 1.0)
    np.testing.assert_array_equal(np.asarray(s2.reward), 0.0)
    s3 = fns.step(s1.replace(info={**s1.info, "goal": s1.info["achieved_goal"]}), zeros)
    np.testing.assert_array_equal(np.asarray(s3.reward), 1.0)
    np.testing.assert_array_equal(np.asarray(s3.info["truncation"]), 0.0)


def test_success_threshold_is_exact(env):
    goal = jnp.array([16.0, 8.0])
    for dist, expect in ((1.99, 1.0), (2.01, 0.0), (0.0, 1.0)):
        for direction in (jnp.array([1.0, 0.0]), jnp.array([0.6, -0.8])):
            assert float(env.reward(goal + dist * direction, goal)) == expect


def test_hard_task_is_the_far_end_behind_the_wall(env, fns):
    start, goal = env.task("hard")
    np.testing.assert_array_equal(start, [0.0, 0.0])
    np.testing.assert_array_equal(goal, [0.0, 16.0])
    state = fns.reset_task(jax.random.split(jax.random.PRNGKey(5), B),
                           jnp.tile(start, (B, 1)), jnp.tile(goal, (B, 1)))
    np.testing.assert_array_equal(state.obs[:, :4], 0.0)
    # straight at the goal the point is stopped by the inner wall (y = 4 - radius)
    for _ in range(30):
        state = fns.step(state, jnp.tile(jnp.array([0.0, 1.0]), (B, 1)))
    np.testing.assert_allclose(state.obs[:, 1], 4.0 - RADIUS, atol=MAX_SINK)
    assert not np.asarray(state.info["success"]).any()
    # along the corridor (waypoints at 1 m a step) it arrives within the time limit
    state = fns.reset_task(jax.random.split(jax.random.PRNGKey(5), B),
                           jnp.tile(start, (B, 1)), jnp.tile(goal, (B, 1)))
    for target in np.array([[16.0, 0.0], [16.0, 16.0], [0.0, 16.0]]):
        while not bool(state.done.all()) and np.abs(np.asarray(state.obs[0, :2]) - target).max() > 0.05:
            act = jnp.clip(jnp.asarray(target) - state.obs[:, :2], -1.0, 1.0)
            state = fns.step(state, act)
    assert bool(state.info["success"].all()) and int(state.info["steps"][0]) < env.episode_length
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
    a = restored
    for act in _random_actions(jax.random.PRNGKey(1), 60)[30:40]:
        a = fns.step(a, act)
    np.testing.assert_allclose(a.obs[:, :-2], rollout[40].obs[:, :-2], atol=1e-5)


def test_relabel_imagine_and_bounds(env, fns, rollout):
    state = rollout[-1]
    achieved = state.info["achieved_goal"]
    obs = env.relabel(state.obs, achieved + 1.0)
    np.testing.assert_array_equal(obs[:, :-2], state.obs[:, :-2])
    np.testing.assert_array_equal(obs[:, -2:], achieved + 1.0)
    np.testing.assert_array_equal(env.reward(achieved, env.relabel(state.obs, achieved)[:, -2:]),
                                  1.0)
    assert_imagine_moves_only_the_xy(env, state, jnp.tile(jnp.array([16.0, 8.0]), (B, 1)))
    low, high = env.subgoal_bounds(None)
    np.testing.assert_allclose(low, [-3.5, -3.5])
    np.testing.assert_allclose(high, [19.5, 19.5])
    # sub-goals in walls move to the nearest goal-region point; free ones stay
    np.testing.assert_allclose(fns.project(jnp.array([[4.0, 6.0], [-6.0, 0.0], [30.0, 30.0]])),
                               [[4.0, 3.5], [-3.5, 0.0], [19.5, 19.5]], atol=1e-5)
    _, goals = fns.sample(jax.random.split(jax.random.PRNGKey(9), 512))
    np.testing.assert_array_equal(fns.project(goals), goals)


def test_success_and_time_limit_are_the_reward_and_episode_length(env, rollout):
    assert_success_is_reward(env, rollout)


# ----------------------------------------------------------------- physics
def test_point_cannot_cross_a_wall(env, fns):
    # full speed into each outer face, both sides of the inner wall, its end and a corner
    setups = [((-2.0, 0.0), (-1, 0.3)), ((0.0, -2.0), (0.3, -1)), ((2.0, 2.0), (0.2, 1)),
              ((2.0, 14.0), (-0.2, -1)), ((18.0, 8.0), (1, 0.5)), ((8.0, 18.0), (0.1, 1)),
              ((14.0, 8.0), (-1, 0.1)), ((18.0, -2.0), (1, -1))]
    xy = np.array([s[0] for s in setups], np.float32)
    push = jnp.asarray(np.array([s[1] for s in setups], np.float32))
    state = fns.restore(_snapshot(xy), jnp.zeros((B, 2)))
    cells = xy_to_cell(xy)
    noise = 0.3 * _random_actions(jax.random.PRNGKey(4), 80)
    dist = []
    for a in noise:
        state = fns.step(state, jnp.clip(push + a, -1.0, 1.0))
        pos = np.asarray(state.pipeline_state.qpos)
        assert np.isfinite(pos).all()
        dist.append(_wall_distance(pos))
        new = xy_to_cell(pos)  # sliding along a wall, only ever into a neighbour cell
        assert np.all(np.abs(new - cells).sum(-1) <= 1) and _in_free_cell(pos).all()
        cells = new
    dist = np.array(dist)
    assert np.all(dist.min(0) <= RADIUS)  # every point reached its wall
    assert dist.min() > RADIUS - MAX_TRANSIENT  # arriving: at most one step's travel deep
    assert np.all(np.median(dist[-40:], 0) >= RADIUS - MAX_SINK)  # pushed on: at the surface


# ------------------------------------------------------------------ presets
def test_presets_validate_and_the_cli_takes_the_env():
    from pair_jax import algorithms, cli

    for scale in ("cpu", "gpu"):
        c = presets.preset("pointmaze", scale)
        assert c.env == "pointmaze" and c.algo == "pair" and c.ppo.intrinsic_alpha == 0.5
        assert algorithms.plan(c).algo.reduction and algorithms.plan(c).algo.relabel
        for name in algorithms.ALGORITHMS:
            config.replace(c, algo=name).validate()
    assert "pointmaze" not in presets.CPU_SMOKE_PRESETS  # the CPU preset is a real run
    cfg = cli.parse_train_args(["--env", "pointmaze", "--scale", "cpu"])
    assert cfg == presets.preset("pointmaze", "cpu")
    assert cli.scale_line(cfg, "cpu", gpu_found=False).startswith(
        "[pointmaze] pair | no GPU found: the CPU preset (64 envs x 32 steps")


# ---------------------------------------------- task reduction on the maze, tiny
def _greedy_act(obs, rng):
    """A scripted policy that runs at the goal in the observation (1 m a step at most),
    sliding along any wall in its way; it is stuck where the goal is straight behind one."""
    del rng
    action = jnp.clip(obs[..., -2:] - obs[..., :2], -1.0, 1.0)
    return action, action


def _exact_value(env, gamma=0.97):
    """The greedy policy's true value: V(obs) = gamma^t, t the steps it takes from the
    observed point (and velocity) to the observed goal, 0 if it fails within the limit."""
    def value_fn(obs):
        snap = Snapshot(qpos=obs[..., :2], qvel=obs[..., 2:4])

        def one(snapshot, goal):
            def body(carry, _):
                state, t = carry
                done = state.info["success"] > 0.5
                nxt = env.step(state, _greedy_act(state.obs, None)[1])
                return (jax.tree.map(lambda a, b: jnp.where(done, a, b), state, nxt),
                        t + (1 - done.astype(jnp.int32))), None

            (state, t), _ = jax.lax.scan(body, (env.restore(snapshot, goal), 0), None,
                                         length=env.episode_length)
            return jnp.where(state.info["success"] > 0.5, gamma ** t, 0.0)

        flat = jax.tree.map(lambda x: x.reshape(-1, x.shape[-1]), (snap, obs[..., -2:]))
        return jax.vmap(one)(*flat).reshape(obs.shape[:-1])

    return value_fn


def test_reduction_solves_the_hard_task_for_a_greedy_policy(env):
    """Task reduction on the maze itself: a policy that runs at the goal fails the hard
    task (pressed against the inner wall), and with its exact value the sub-goal search
    picks a point in the east arm that splits the task into two runs it can do."""
    from pair_jax.blocks import reduction

    cfg = config.ReductionConfig(cem=config.CEMConfig(population=64))
    starts = jnp.array([[0.0, 0.0], [16.0, 0.0]])
    goals = jnp.array([[0.0, 16.0], [16.0, 16.0]])  # the hard task; one it already solves
    snaps = Snapshot(qpos=starts, qvel=jnp.zeros_like(starts))
    value_fn = _exact_value(env)
    start_obs = jax.vmap(env.restore)(snaps, goals).obs
    np.testing.assert_allclose(jax.jit(value_fn)(start_obs), [0.0, 0.97 ** 15], rtol=1e-5)  # 15 steps up the east arm
    run = jax.jit(reduction.reduce_tasks, static_argnums=(0, 1, 2, 6))
    res, subgoals, scores = jax.device_get(run(env, _greedy_act, value_fn, snaps, goals,
                                               jax.random.PRNGKey(0), cfg,
                                               hyper.of(config.TrainConfig(
                                                   pair=config.PAIRConfig(reduction=cfg))),
                                               None))
    np.testing.assert_array_equal(res.success, [True, True])
    assert subgoals[0, 0] > 12.0 and 0.0 < scores[0] < 0.97 ** 20  # the east arm, the long way
    ep = res.episode
    n = int(ep.length[0])
    assert n == int(res.env_steps[0]) <= env.episode_length and ep.reward[0].sum() == 1
    assert float(env.reward(ep.achieved_goal[0, n - 1], goals[0])) == 1.0
    np.testing.assert_array_equal(ep.obs[0, :n, -2:], np.broadcast_to(goals[0], (n, 2)))
    assert _wall_distance(ep.achieved_goal[0, :n]).min() > RADIUS - MAX_TRANSIENT
    assert bool(res.reached_subgoal[0])


# ------------------------------------------------- PAIR with task reduction, tiny
@pytest.mark.slow
def test_one_pair_phase_reduces_failed_tasks(tmp_path):
    cfg = tiny_pair_config(presets.preset("pointmaze", "cpu"), tmp_path, episode_length=25)
    trainer = make_trainer(cfg)
    ps, m = jax.device_get(one_lane.step(trainer, one_lane.start(trainer, 0)))
    assert bool(m["finite_obs"]) and bool(m["finite_params"])
    fails = ps.failures
    n_fail = int(m["episodes"] - m["successes"])
    assert int(fails.valid.sum()) == min(n_fail, 16) > 0
    assert "qacc_warmstart" in fails.data.start.extra
    steps = int(m["reduction/env_steps"])
    assert 0 < steps <= int(fails.valid.sum()) * 25 and int(ps.env_steps) == 400 + steps
    counts = np.bincount(ps.demos.data.provenance[ps.demos.valid], minlength=3)
    np.testing.assert_array_equal(counts, [m["data/online"], m["data/relabeled"],
                                           m["data/reduction"]])
    assert counts[ONLINE] == int(m["successes"])
    d = ps.demos.data
    for i in np.flatnonzero(ps.demos.valid & (d.provenance == REDUCTION)):
        n = int(d.length[i])  # a reduced task: from a failed task's start to its goal
        assert float(trainer.env.reward(d.achieved_goal[i, n - 1], d.goal[i])) == 1.0
        same = (fails.data.start.qpos == d.start.qpos[i]).all(-1) & \
            (fails.data.goal == d.goal[i]).all(-1)
        assert (same & fails.valid).any()


# ------------------------------------------ PAIR on the CPU preset: the hard task
# pointmaze-fig7's PAIR run at CPU scale (2 seeds in one program), measured on this
# project's 2-core CPU: see experiments/results/pointmaze.md for the seeds' curves (hard
# task 0 at 52k / 54k samples, solved at 90k / 92k; reduction succeeded on 63-100% of the
# failed tasks of phases 2-4). This test passed in 333 s (nice 10, warm compile cache).
HARD_SAMPLES = 100_000  # samples per seed: both seeds solved the hard task by 92k
FIRST_PHASES = 1  # phases before reduction must succeed in every phase


@pytest.mark.slow
def test_pair_cpu_preset_reaches_the_hard_task(tmp_path):
    import csv
    import io

    from pair_jax.run import loop

    cfg = config.replace(presets.preset("pointmaze", "cpu"), **{
        "run.num_seeds": 2, "run.total_env_steps": HARD_SAMPLES,
        "run.runs_dir": str(tmp_path), "run.name": "hard"})
    loop.train(cfg, out=io.StringIO())
    with open(tmp_path / "hard" / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    for seed in ("0", "1"):
        mine = [r for r in rows if (r.get("seed") or "0") == seed]
        hard = [float(r["eval_success_hard"]) for r in mine if r.get("eval_success_hard")]
        assert max(hard) > 0.0, f"seed {seed}: hard-task success stayed 0: {hard}"
        # every phase after the first few that had failed tasks to reduce solved some
        for r in mine:
            if int(float(r["phase"])) > FIRST_PHASES and float(r["reduction/tasks"]) > 0:
                assert float(r["reduction/successes"]) > 0, f"seed {seed}, phase {r['phase']}"
