"""AntMaze's travel options (issue 42): ending unhealthy ants, rewarding every step inside
the goal region, the distance curriculum's levels, and the travel diagnostics.

One module-scoped env holds all three options at a short time limit, so the file compiles
one MJX step program (plus the AutoReset one); tests build the physical states they need
with ``restore`` from hand-made snapshots.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs_mjx
from envs_mjx.antmaze import AntMaze
from envs_mjx.maze import MAZE_LAYOUT, free_rectangles, maze_walls, xy_to_cell
from envs_mjx.wrappers import AutoReset
from pair_jax.blocks import ppo
from pair_jax.blocks.rollout import Transition
from pair_jax.config import NetworkConfig, PPOConfig
from pair_jax.hyper import PPOHyper
from pair_jax.nets.networks import make_networks
from tests.goal_contract import batched_fns
from tests.test_antmaze import B, _snapshot_batch as _snapshots

LIMIT = 6  # the options env's time limit (control steps)
RADII = (4.0, 8.0)


XY = np.array([[0.0, 0.0], [8.0, 0.0], [16.0, 0.0], [16.0, 8.0]] * 2, np.float32)


@pytest.fixture(scope="module")
def env() -> AntMaze:
    return envs_mjx.make("antmaze", episode_length=LIMIT, unhealthy_end=True,
                         on_success="continue", goal_radii=RADII)


@pytest.fixture(scope="module")
def fns(env):
    return batched_fns(env)


def _run(fns, state, steps, actions=None):
    states = [state]
    for t in range(steps):
        a = jnp.zeros((B, 8)) if actions is None else actions[t]
        states.append(fns.step(states[-1], a))
    return states


def test_unhealthy_end_is_a_terminal_failure(env, fns):
    """A flipped ant, or one above ``healthy_z``, ends its episode at once: done, neither
    success nor truncation (the terminal steps are ``done * (1 - truncation)``); an
    upright ant on the floor goes on."""
    flipped = np.arange(B) % 4 == 1
    high = np.arange(B) % 4 == 2
    quat = np.where(flipped[:, None], [0.0, 1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
    z = np.where(high, 1.6, 0.55)
    far = jnp.asarray(XY + np.array([3.0, 3.5], np.float32))  # no goal inside 2 m
    state = fns.restore(_snapshots(XY, quat, z), far)
    nxt = fns.step(state, jnp.zeros((B, 8)))
    bad = flipped | high
    np.testing.assert_array_equal(nxt.done, bad.astype(np.float32))
    np.testing.assert_array_equal(nxt.info["success"], 0.0)
    np.testing.assert_array_equal(nxt.info["truncation"], 0.0)
    ok = fns.restore(_snapshots(XY), far)
    assert not np.asarray(_run(fns, ok, LIMIT - 1)[-1].done).any()  # upright: no early end
    plain = envs_mjx.make("antmaze", episode_length=LIMIT)
    flat = jax.jit(jax.vmap(plain.step))(jax.jit(jax.vmap(plain.restore))(
        _snapshots(XY, quat, z), far), jnp.zeros((B, 8)))
    np.testing.assert_array_equal(flat.done, 0.0)  # the paper's env never ends them


def test_continue_rewards_every_step_inside_and_succeeds_at_the_limit(env, fns):
    """``on_success='continue'``: reward 1 on every step inside the goal region, no end
    before the time limit, and success at the limit exactly for the ants that reached
    their goal; the others truncate. The reward is no sparse success (PPO only)."""
    inside = np.arange(B) < B // 2
    goals = jnp.asarray(XY + np.where(inside[:, None], [0.8, 0.0], [4.0, 0.0]).astype(np.float32))
    states = _run(fns, fns.restore(_snapshots(XY), goals), LIMIT)
    for s in states[1:-1]:
        np.testing.assert_array_equal(s.reward, inside.astype(np.float32))
        np.testing.assert_array_equal(s.done, 0.0)
        np.testing.assert_array_equal(s.info["reached"], inside.astype(np.float32))
    last = states[-1]
    np.testing.assert_array_equal(last.done, 1.0)
    np.testing.assert_array_equal(last.info["success"], inside.astype(np.float32))
    np.testing.assert_array_equal(last.info["truncation"], (~inside).astype(np.float32))
    assert not env.sparse_reward and envs_mjx.make("antmaze", unhealthy_end=True).sparse_reward


def test_continue_success_counts_a_goal_reached_and_left(env, fns):
    """Success at the limit is "reached within the episode": an ant pushed through the
    goal region and out of it still succeeds, and its reward was 1 only while inside."""
    qvel = np.zeros((B, 14), np.float32)
    qvel[:, 0] = 15.0  # a fast slide along +x (about 1 m in 6 steps), away from a goal
    snap = _snapshots(XY).replace(qvel=jnp.asarray(qvel))
    goals = jnp.asarray(XY + np.array([-1.6, 0.0], np.float32))  # 1.6 m behind: inside
    states = _run(fns, fns.restore(snap, goals), LIMIT)
    rewards = np.stack([np.asarray(s.reward) for s in states[1:]])
    inside = np.stack([np.asarray(env.reward(s.info["achieved_goal"], goals)) for s in states[1:]])
    np.testing.assert_array_equal(rewards, inside)
    assert inside[0].all() and not inside[-1].any(), "the slide must leave the goal region"
    np.testing.assert_array_equal(states[-1].info["success"], inside.any(axis=0))


def test_goal_radii_draw_goals_within_the_levels_radius(env):
    """Level k draws goals within ``RADII[k-1]`` of the start (the nearest of the
    candidates when none is: a small share, measured 0.8% at 4 m); the last level is the
    paper's uniform task, what fresh-task evaluation draws by default."""
    n_levels = len(RADII) + 1
    np.testing.assert_array_equal(env.default_task_params(), np.eye(n_levels)[-1])
    keys = jax.random.split(jax.random.PRNGKey(0), 2048)
    sample = jax.jit(jax.vmap(env.sample_task, in_axes=(0, None)))
    dists = []
    for k in range(n_levels):
        start, goal = sample(keys, jnp.eye(n_levels)[k])
        d = np.linalg.norm(np.asarray(goal - start), axis=-1)
        dists.append(d)
        levels = np.asarray(env.task_level(start, goal))
        assert levels.min() >= 1 and levels.max() <= n_levels
        if k < len(RADII):
            assert (d <= RADII[k]).mean() > 0.97, (k, (d <= RADII[k]).mean())
            assert (levels <= k + 1).mean() > 0.97
    plain = envs_mjx.make("antmaze")
    start, goal = jax.jit(jax.vmap(plain.sample_task))(keys)
    uniform = np.linalg.norm(np.asarray(goal - start), axis=-1)
    assert abs(dists[-1].mean() - uniform.mean()) < 0.5  # the same distribution
    assert dists[0].mean() < dists[1].mean() < dists[2].mean()
    assert plain.episode_level(plain.reset(keys[0]).info) is None
    assert plain.default_task_params() == {}


def test_episode_level_is_the_tasks_distance_level(env, fns):
    goals = jnp.asarray(XY + np.array([[1.0, 0.0], [3.0, 2.0], [0.0, 6.0], [-7.0, 2.0]] * 2,
                                      np.float32))
    state = fns.restore(_snapshots(XY), goals)
    d = np.linalg.norm(np.asarray(goals) - XY, axis=-1)
    want = 1 + (d[:, None] > np.asarray(RADII)).sum(axis=1)
    np.testing.assert_array_equal(env.episode_level(state.info), want)


def test_travel_diagnostics_of_the_ended_episode(env):
    """Through ``AutoReset``, the diagnostics of an ended episode are of its own last state:
    ``travel`` its distance from the start, ``max_travel`` the farthest it got; the next
    episode starts at 0."""
    wrapped = AutoReset(env)
    reset, step = jax.jit(jax.vmap(wrapped.reset)), jax.jit(jax.vmap(wrapped.step))
    state = reset(jax.random.split(jax.random.PRNGKey(3), B))
    start = np.asarray(state.info["start_xy"])
    acts = jax.random.uniform(jax.random.PRNGKey(4), (LIMIT, B, 8), minval=-1, maxval=1)
    farthest = np.zeros(B)
    for t in range(LIMIT):
        state = step(state, acts[t])
        xy = np.asarray(state.info["final_achieved_goal"])
        farthest = np.maximum(farthest, np.linalg.norm(xy - start, axis=-1))
    done = np.asarray(state.done) > 0.5
    assert done.all()  # the time limit (or a flip)
    diag = jax.device_get(state.info["final_diagnostics"])
    np.testing.assert_allclose(diag["travel"], np.linalg.norm(xy - start, axis=-1), atol=1e-5)
    np.testing.assert_allclose(diag["max_travel"], farthest, atol=1e-5)
    assert (diag["max_travel"] >= diag["travel"] - 1e-6).all() and diag["max_travel"].max() > 0.01
    np.testing.assert_array_equal(state.info["max_travel"], 0.0)  # the new episodes


def test_options_pass_the_preflight_only_where_they_fit():
    """PAIR trains with ``unhealthy_end`` and ``goal_radii`` (with the curriculum's
    len + 1 levels); ``on_success=continue`` is PPO's alone."""
    from pair_jax import config, presets
    from pair_jax.trainers import checks

    base = presets.preset("antmaze", "cpu")
    radii = ("goal_radii=4,8", "unhealthy_end=true")
    cur = config.replace(base, env_options=radii,
                         curriculum=config.CurriculumConfig(enabled=True, n_levels=3))
    assert checks.problems(cur.validate(), envs_mjx.make("antmaze", goal_radii=RADII,
                                                        unhealthy_end=True)) == []
    wrong = config.replace(cur, curriculum=config.CurriculumConfig(enabled=True, n_levels=6))
    (problem,) = checks.problems(wrong.validate(), envs_mjx.make("antmaze", goal_radii=RADII))
    assert problem.startswith("curriculum.n_levels") and "len(goal_radii) + 1" in problem
    cont = config.replace(base, env_options=("on_success=continue",))
    (problem,) = checks.problems(cont.validate(), envs_mjx.make("antmaze", on_success="continue"))
    assert problem.startswith("env_options:") and "--algo ppo" in problem
    assert checks.problems(config.replace(cont, algo="ppo"),
                           envs_mjx.make("antmaze", on_success="continue")) == []
    for bad in ({"goal_radii": (8.0, 4.0)}, {"goal_radii": (0.0,)}, {"on_success": "stay"},
                {"healthy_z": (1.0, 0.2)}, {"goal_candidates": 0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            envs_mjx.make("antmaze", **bad)


def test_ppo_does_not_bootstrap_from_a_failure_end():
    """GAE's terminal steps are ``done * (1 - truncation)``: a failure end (done, neither
    success nor truncation) takes no value from the state it ended in, a truncation does."""
    nets = make_networks(NetworkConfig(kind="mlp", policy_hidden=(4,), value_hidden=(4,)), 2,
                         None)
    params = nets.init(jax.random.PRNGKey(0), 3)
    obs = jnp.ones((1, 1, 3))
    nxt = jnp.full((1, 1, 3), 2.0)
    _, v_next = nets.values(params, nxt)

    def ret(truncation):
        tr = Transition(obs=obs, action=jnp.zeros((1, 1, 2)), log_prob=jnp.zeros((1, 1)),
                        reward=jnp.zeros((1, 1)), success=jnp.zeros((1, 1)),
                        truncation=jnp.full((1, 1), truncation), done=jnp.ones((1, 1)),
                        next_obs=nxt, achieved_goal=jnp.zeros((1, 1, 2)))
        cfg = PPOConfig()
        batch, _ = ppo.ppo_batch(nets, params, tr, cfg, PPOHyper.of(cfg), intrinsic_on=False)
        return float(batch.return_sparse[0])

    gamma = PPOConfig().gamma
    assert ret(0.0) == 0.0  # failure: no bootstrap
    np.testing.assert_allclose(ret(1.0), gamma * float(v_next[0, 0]), rtol=1e-5)
    assert abs(float(v_next[0, 0])) > 1e-4  # so the two cases differ


def test_a_maze_of_4_m_cells_is_the_same_u_at_half_size():
    """``cell_size=4``: the wall boxes cover exactly the layout's wall cells at 4 m, the
    collided faces bound its free space, the samplers draw in it, and the hard task and
    the distance bands halve. No physics is stepped (the contact pairs are the same)."""
    cell = 4.0
    small = envs_mjx.make("antmaze", cell_size=cell)
    m = small.mj_model
    walls = maze_walls(MAZE_LAYOUT)

    def in_free_cell(xy):
        rc = xy_to_cell(xy, cell=cell)
        inside = ((rc >= 0) & (rc < 5)).all(-1)
        return inside & ~walls[np.clip(rc[..., 0], 0, 4), np.clip(rc[..., 1], 0, 4)]

    grid = np.stack(np.meshgrid(np.arange(-5.875, 14, 0.25), np.arange(-5.875, 14, 0.25)), -1)
    covered = np.zeros(grid.shape[:2], bool)
    for g in range(m.ngeom):
        if m.geom(g).name.startswith("wall_"):
            lo, hi = m.geom_pos[g, :2] - m.geom_size[g, :2], m.geom_pos[g, :2] + m.geom_size[g, :2]
            covered |= np.all((grid > lo) & (grid < hi), axis=-1)
    np.testing.assert_array_equal(covered, ~in_free_cell(grid))
    pts = np.random.default_rng(0).uniform(-6, 14, (20000, 2))
    free = in_free_cell(pts)
    for side in ("south", "north", "west", "east"):
        face = m.geom(f"face_{side}")
        normal = np.zeros(9)
        mujoco.mju_quat2Mat(normal, np.asarray(face.quat, np.float64))
        signed = (pts - face.pos[:2]) @ normal.reshape(3, 3)[:2, 2]
        assert np.all(signed[free] >= 0) and np.min(np.abs(signed[free])) < 0.05
    start, goal = jax.jit(jax.vmap(small.sample_task))(jax.random.split(jax.random.PRNGKey(0),
                                                                         4096))
    assert in_free_cell(np.asarray(start)).all() and in_free_cell(np.asarray(goal)).all()
    assert {tuple(c) for c in xy_to_cell(np.asarray(goal), cell=cell)} == {
        tuple(c) for c in np.argwhere(~walls)}
    rects = free_rectangles(0.5, cell=cell)
    area = np.prod(rects[:, 2:] - rects[:, :2], axis=-1).sum()
    assert area == pytest.approx(2 * (12 - 1) * (4 - 1) + (4 - 1) * (4 + 1), rel=1e-5)
    assert small.tasks["hard"] == ((0.0, 0.0), (0.0, 8.0)) and small.distance_bands == (2, 4, 8)
    assert envs_mjx.make("antmaze").distance_bands == (4, 8, 16)
    with pytest.raises(ValueError, match="cell_size"):
        envs_mjx.make("antmaze", cell_size=1.5)
