"""Push env: the GoalEnv contract, physics invariants, success and time limit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx.wrappers import AutoReset
import envs_mjx
from tests.goal_contract import assert_success_is_reward

B = 32  # batch of envs for every compiled function


@pytest.fixture(scope="module")
def env():
    return envs_mjx.make("push")


@pytest.fixture(scope="module")
def fns(env):
    """Jitted, vmapped functions compiled once for the whole module."""
    return {
        "reset": jax.jit(jax.vmap(env.reset)),
        "reset_task": jax.jit(jax.vmap(env.reset_task)),
        "step": jax.jit(jax.vmap(env.step)),
        "restore": jax.jit(jax.vmap(env.restore)),
    }


def _task(env, hand, puck, goal):
    hand, puck, goal = (jnp.broadcast_to(jnp.asarray(x, jnp.float32), (B, 2)) for x in (hand, puck, goal))
    return jax.random.split(jax.random.PRNGKey(0), B), jnp.concatenate([hand, puck], -1), goal


def _random_rollout(env, fns, steps, seed=0):
    state = fns["reset"](jax.random.split(jax.random.PRNGKey(seed), B))
    states = [state]
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        action = jnp.asarray(rng.integers(0, 3, size=(B, 2)) - 1, jnp.float32)
        state = fns["step"](state, action)
        states.append(state)
    return states


@pytest.fixture(scope="module")
def random_states(env, fns):
    return _random_rollout(env, fns, 60)


def test_registry_and_unknown_name():
    assert "push" in envs_mjx.registry
    with pytest.raises(ValueError, match="known envs"):
        envs_mjx.make("no-such-env")


def test_spaces(env):
    assert env.observation_size == 6
    assert env.action_size == 2 and env.action_bins == 3
    assert env.goal_size == 2 and env.episode_length == 50


def test_reset_distribution(env, fns):
    state = fns["reset"](jax.random.split(jax.random.PRNGKey(1), 4096 // 8))
    q = np.asarray(state.pipeline_state.qpos)
    c = env.config
    assert np.all(np.abs(q[:, 0] - c.hand_center[0]) <= c.hand_half + 1e-6)
    assert np.all(np.abs(q[:, 1] - c.hand_center[1]) <= c.hand_half + 1e-6)
    assert np.all(np.abs(q[:, 2:4] - np.asarray(c.puck_center)) <= c.puck_half + 1e-6)
    goal = np.asarray(state.info["goal"])
    assert np.all(np.abs(goal) <= c.goal_half + 1e-6)
    # every episode draws a fresh task: goals spread over the whole square
    assert goal.min() < -0.15 and goal.max() > 0.15
    np.testing.assert_array_equal(np.asarray(state.obs[:, 4:]), goal)
    assert set(state.info) >= {"goal", "achieved_goal", "success", "steps", "truncation"}


def test_no_nan_and_info_consistent(env, random_states):
    for s in random_states[1:]:  # success describes a transition, not a reset
        assert np.isfinite(np.asarray(s.obs)).all()
        # achieved goal is the puck, reward and success agree with the distance rule
        np.testing.assert_allclose(s.info["achieved_goal"], s.pipeline_state.qpos[:, 2:4])
        dist = np.linalg.norm(np.asarray(s.info["achieved_goal"] - s.info["goal"]), axis=-1)
        np.testing.assert_array_equal(np.asarray(s.info["success"]) > 0, dist < 0.05)
        np.testing.assert_array_equal(s.reward, s.info["success"])
        np.testing.assert_array_equal(env.reward(s.info["achieved_goal"], s.info["goal"]),
                                      s.info["success"])


def test_success_threshold_exact(env, fns):
    # puck at rest, hand far away: success iff the puck starts within 5 cm of the goal
    for d, want in [(0.049, 1.0), (0.051, 0.0)]:
        keys, start, goal = _task(env, (0.25, 0.25), (0.0, 0.0), (d, 0.0))
        s = fns["step"](fns["reset_task"](keys, start, goal), jnp.zeros((B, 2)))
        assert np.all(np.asarray(s.info["success"]) == want), d
        assert np.all(np.asarray(s.done) == want)


def test_puck_moves_only_when_touched(env, random_states):
    touch = env.mj_model.geom_size[env.mj_model.geom("hand").id][0] + \
        env.mj_model.geom_size[env.mj_model.geom("puck").id][0]
    for before, after in zip(random_states[:-1], random_states[1:]):
        reset = np.asarray(after.info["steps"]) == 0
        moved = np.linalg.norm(np.asarray(after.pipeline_state.qpos[:, 2:4] -
                                          before.pipeline_state.qpos[:, 2:4]), axis=-1) > 1e-6
        gap = np.minimum(
            np.linalg.norm(np.asarray(before.pipeline_state.qpos[:, :2] - before.pipeline_state.qpos[:, 2:4]), axis=-1),
            np.linalg.norm(np.asarray(after.pipeline_state.qpos[:, :2] - after.pipeline_state.qpos[:, 2:4]), axis=-1),
        )
        still_sliding = np.linalg.norm(np.asarray(before.pipeline_state.qvel[:, 2:4]), axis=-1) > 1e-6
        # a puck at rest moves only if the hand comes within touching distance
        assert not np.any(moved & ~reset & ~still_sliding & (gap > touch + 0.035))


def test_straight_push_reaches_goal(env, fns):
    # hand behind the puck, goal 0.3 m ahead: pushing straight succeeds within ~20 steps
    keys, start, goal = _task(env, (0.2, 0.0), (0.1, 0.0), (-0.2, 0.0))
    s = fns["reset_task"](keys, start, goal)
    push = jnp.tile(jnp.asarray([[-1.0, 0.0]]), (B, 1))
    for t in range(20):
        s = fns["step"](s, push)
        if bool(s.done[0]):
            break
    assert float(s.info["success"][0]) == 1.0 and t + 1 <= 20
    # hand displacement per step is about hand_step when moving freely
    keys, start, goal = _task(env, (0.2, 0.2), (-0.2, -0.2), (0.0, 0.0))
    s0 = fns["reset_task"](keys, start, goal)
    s = s0
    for _ in range(5):
        s = fns["step"](s, push)
    per_step = float(s0.pipeline_state.qpos[0, 0] - s.pipeline_state.qpos[0, 0]) / 5
    assert abs(per_step - env.config.hand_step) < 0.25 * env.config.hand_step


def test_truncation_at_time_limit(env, fns):
    keys, start, goal = _task(env, (0.2, 0.0), (0.0, 0.0), (-0.2, -0.2))
    s = fns["reset_task"](keys, start, goal)
    for t in range(1, 51):
        s = fns["step"](s, jnp.zeros((B, 2)))
        assert np.all(np.asarray(s.info["steps"]) == t)
        assert np.all(np.asarray(s.info["truncation"]) == (1.0 if t == 50 else 0.0))
        assert np.all(np.asarray(s.done) == (1.0 if t == 50 else 0.0))


def test_snapshot_restore_round_trip(env, fns, random_states):
    s = random_states[10]
    snap = jax.vmap(env.snapshot)(s)
    r = fns["restore"](snap, s.info["goal"])
    np.testing.assert_array_equal(r.pipeline_state.qpos, s.pipeline_state.qpos)
    np.testing.assert_array_equal(r.pipeline_state.qvel, s.pipeline_state.qvel)
    np.testing.assert_array_equal(r.obs, s.obs)
    assert np.all(np.asarray(r.info["steps"]) == 0)
    a = jnp.tile(jnp.asarray([[1.0, -1.0]]), (B, 1))
    np.testing.assert_allclose(fns["step"](r, a).obs, fns["step"](s, a).obs, atol=1e-5)
    # restore toward another goal
    g = jnp.zeros((B, 2))
    np.testing.assert_array_equal(fns["restore"](snap, g).obs[:, 4:], g)


def test_relabel_imagine_bounds(env, random_states):
    s = random_states[5]
    g = jnp.full((B, 2), 0.1)
    relabeled = env.relabel(s.obs, g)
    np.testing.assert_array_equal(relabeled[:, :4], s.obs[:, :4])
    np.testing.assert_array_equal(relabeled[:, 4:], g)
    sub = jnp.full((2,), -0.05)
    img = env.imagine(jax.tree_util.tree_map(lambda x: x[0], s), sub)
    np.testing.assert_array_equal(img[:2], s.obs[0, :2])
    np.testing.assert_array_equal(img[2:4], sub)
    np.testing.assert_array_equal(img[4:], s.obs[0, 4:])
    low, high = env.subgoal_bounds(s)
    np.testing.assert_allclose(env.project_subgoal(s, jnp.asarray([1.0, -1.0])), [high[0], low[1]])


def test_auto_reset_starts_fresh_tasks(env):
    auto = AutoReset(env)
    reset = jax.jit(jax.vmap(auto.reset))
    step = jax.jit(jax.vmap(auto.step))
    s = reset(jax.random.split(jax.random.PRNGKey(3), B))
    first_goal = np.asarray(s.info["goal"])
    ended_early = np.zeros(B, bool)
    for t in range(50):
        s = step(s, jnp.zeros((B, 2)))
        done = np.asarray(s.done, bool)
        # before a reset, final_obs is the next observation itself
        np.testing.assert_array_equal(np.asarray(s.info["final_obs"])[~done], np.asarray(s.obs)[~done])
        if t < 49:
            ended_early |= done
    at_limit = done & ~ended_early  # episodes that ran the full 50 steps
    assert at_limit.sum() >= B // 2
    assert np.all(np.asarray(s.info["truncation"])[at_limit] == 1.0)
    assert np.all(np.asarray(s.info["steps"])[at_limit] == 0)
    # the pre-reset observation still shows the old goal; the new episode has a new one
    np.testing.assert_array_equal(np.asarray(s.info["final_obs"])[at_limit, 4:], first_goal[at_limit])
    np.testing.assert_array_equal(np.asarray(s.info["final_achieved_goal"]),
                                  np.asarray(s.info["final_obs"])[:, 2:4])
    assert np.all(np.any(np.asarray(s.info["goal"])[at_limit] != first_goal[at_limit], axis=-1))


def test_success_and_time_limit_are_the_reward_and_episode_length(env, random_states):
    assert_success_is_reward(env, random_states)
