"""Tests of the stacking probe (benchmarks/stacking_probe.py, issue 43) and of what the
trainer's rollout reads from the stacking env.

The probe's bookkeeping (which episode, which failed condition, the table's rows) is
checked on hand-made outputs, eagerly. The physics tests compile one MJX program each
(about a minute on a 2-core CPU): the stacking GPU preset's env at level 1, stepped by
``pair_jax.blocks.rollout.env_step`` (the step the trainer's rollout and collection
take) with the stateless scripted controller (``scripts.reactive_step``) as the policy;
the ``Transition`` fields the PPO loss reads (reward, success, done) must equal the env's
own success test (``env.success`` on the state before any auto-reset), with the rest
check deciding some steps (cubes dropped onto the goal). Under ``rest_check=simulate``
(the original's look-ahead) the same, slow.
"""

from __future__ import annotations

import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Wrapper

from envs_mjx.base import bins_to_action
from envs_mjx.stacking import CUBE_DIM, HALF, ROBOT_DIM, scripts
from envs_mjx.wrappers import AutoReset
from pair_jax.blocks.rollout import env_step

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(__file__)), "benchmarks"))
import stacking_probe  # noqa: E402

B = 8  # envs of the rollout tests
T = 100  # control steps: level 1's time limit, every env ends an episode
DROP = 0.02  # release height (m) of the dropping half of the batch


# ------------------------------------------------------------------ helpers
class EnvSays(Wrapper):
    """The env's own verdict on every state it returns, in ``state.metrics`` (which
    ``AutoReset`` leaves as the step left it, before any reset): ``success``
    (``env.success`` under the state's goal), ``in_place``, ``clear`` (eef beyond the
    clearance) and ``rest`` (the target's rest flag)."""

    def _says(self, state):
        env, goal = self.env, state.info["goal"]
        return {"success": env.success(state, goal),
                "in_place": env.reward(env.achieved_goal(state.obs), goal),
                "clear": (jnp.linalg.norm(state.obs[:3] - goal[:3])
                          > env.config.eef_clearance).astype(jnp.float32),
                "rest": state.info["cube_rest"][env.goal_id(goal)]}

    def reset(self, rng, task_params=None):
        state = self.env.reset(rng, task_params)
        return state.replace(metrics=self._says(state))

    def step(self, state, action):
        state = self.env.step(state, action)
        return state.replace(metrics=self._says(state))


class ReactiveNets:
    """``scripts.reactive_step`` as the trainer's networks: ``act(params, obs, rng,
    deterministic) -> (bins, env_action, log_prob)``; ``params`` is each env's release
    height ``[B]``."""

    def __init__(self, env):
        self.env = env

    def act(self, params, obs, rng, deterministic=False):
        del rng, deterministic
        bins = jax.vmap(lambda o, h: scripts.reactive_step(self.env, o, release_height=h))(
            obs, params)
        return bins, bins_to_action(bins, self.env.action_bins), jnp.zeros(obs.shape[0])


def level_one_rollout(env_options=()):
    """``T`` steps of ``B`` envs of the GPU preset's env at level 1 through ``env_step``,
    the first half placing, the second dropping from ``DROP``: ``(Transition, metrics)``
    ``[T, B]`` as numpy."""
    env, _ = stacking_probe.probe_env(tuple(env_options))
    auto = AutoReset(EnvSays(env))
    nets = ReactiveNets(env)
    heights = jnp.where(jnp.arange(B) < B // 2, 0.0, DROP)
    task_params = jnp.tile(jax.nn.one_hot(0, env.n_cubes), (B, 1))

    @jax.jit
    def go(key):
        state = jax.vmap(auto.reset)(jax.random.split(key, B), task_params)

        def body(s, k):
            s, tr = env_step(auto, nets, heights, s, k)
            return s, (tr, s.metrics)

        return jax.lax.scan(body, state, jax.random.split(key, T))[1]

    tr, says = go(jax.random.PRNGKey(7))
    return env, jax.tree.map(np.asarray, tr), jax.tree.map(np.asarray, says)


def check_rollout_reads_the_env(tr, says):
    """The assertions of both rollout tests (see the module docstring)."""
    np.testing.assert_array_equal(tr.success, says["success"])
    np.testing.assert_array_equal(tr.reward, says["success"])  # the sparse reward is success
    np.testing.assert_array_equal(tr.done, np.maximum(tr.success, tr.truncation))
    np.testing.assert_array_equal(says["success"],
                                  says["in_place"] * says["clear"] * says["rest"])
    assert np.all(tr.level == 1)
    # the test can fail: the controller succeeds, and the rest check decides some steps
    assert tr.success.sum() >= B // 2, tr.success.sum(axis=0)
    decisive = (says["in_place"] * says["clear"] > 0.5) & (says["rest"] < 0.5)
    assert decisive.any()


# ------------------------------------------------------------------ fast tests
def test_open_up_bins():
    env, _ = stacking_probe.probe_env()
    nb, mid = env.action_bins, (env.action_bins - 1) // 2
    for steps, up in ((0, mid), (stacking_probe.OPEN_STEPS - 1, mid),
                      (stacking_probe.OPEN_STEPS, nb - 1), (50, nb - 1)):
        np.testing.assert_array_equal(stacking_probe.open_up_bins(env, jnp.asarray(steps)),
                                      [mid, mid, up, nb - 1])


def _obs(env, eef, cube, goal_pos, finger=0.0, target=0):
    """An observation with the eef at ``eef``, the target cube at ``cube`` and the goal
    at ``goal_pos`` (the other cubes absent)."""
    n = env.n_cubes
    obs = np.full(env.observation_size, -1.0, np.float32)
    obs[:ROBOT_DIM] = 0.0
    obs[:3], obs[9] = eef, finger
    row = ROBOT_DIM + CUBE_DIM * target
    obs[row : row + CUBE_DIM] = 0.0
    obs[row : row + 3] = cube
    goal = np.concatenate([goal_pos, np.eye(n)[target]])
    obs[-env.goal_size :] = goal
    obs[-2 * env.goal_size : -env.goal_size] = np.concatenate([cube, np.eye(n)[target]])
    return obs


def test_first_episodes_charge_the_first_failed_condition():
    """Four envs, each with its first episode ending at another step: a success, a cube
    off the goal, a cube in place under the hand, a cube in place with the hand clear
    (so the rest check failed); one env never ends."""
    env, _ = stacking_probe.probe_env()
    goal = np.array([0.4, 0.0, 0.075])
    last = [_obs(env, goal + [0, 0, 0.2], goal, goal),           # success
            _obs(env, goal + [0, 0, 0.2], goal + [0.05, 0, 0], goal),  # place
            _obs(env, goal + [0, 0, 0.03], goal, goal, 0.025),   # eef
            _obs(env, goal + [0, 0, 0.2], goal + [0, 0, 0.01], goal),  # rest
            _obs(env, goal + [0, 0, 0.2], goal, goal)]           # never ends
    t, b = 6, len(last)
    done = np.zeros((t, b), np.float32)
    success = np.zeros((t, b), np.float32)
    final = np.zeros((t, b, env.observation_size), np.float32)
    for i, step in enumerate((2, 4, 5, 1)):
        done[step, i] = 1.0
        final[step, i] = last[i]
        done[step + 1 :, i] = 1.0  # later episodes must not count
        final[step + 1 :, i] = last[0]
        success[step + 1 :, i] = 1.0
    success[2, 0] = 1.0
    start = np.stack([_obs(env, [0.3, 0.1, 0.15], [0.3, 0.1, 0.15], goal, 0.025),
                      *[_obs(env, [0.3, 0.1, 0.15], [0.5, 0.1, HALF], goal)] * 4])
    ep = stacking_probe.first_episodes(env, {"done": done, "success": success,
                                             "final_obs": final}, jnp.asarray(start))
    np.testing.assert_array_equal(ep["success"], [True, False, False, False, False])
    np.testing.assert_array_equal(ep["ended"], [True, True, True, True, False])
    np.testing.assert_array_equal(ep["fail"], [-1, 0, 1, 2, -1])
    np.testing.assert_array_equal(ep["held"], [True, False, False, False, False])
    rows = stacking_probe.summarize(ep, np.zeros(b, np.int32), np.ones(b, np.int32))
    assert [(r["start"], r["episodes"], r["successes"]) for r in rows] == \
        [("gripper", 1, 1), ("table", 4, 0)]
    table = rows[1]
    assert (table["fail_place"], table["fail_eef"], table["fail_rest"], table["not_ended"]) \
        == (1, 1, 1, 1)
    assert "| 1 | table | scripted | 4 | 0 | 0.00 | 1 | 1 | 1 | 1 |" in \
        stacking_probe.markdown(rows)


def test_reactive_controller_phases():
    """The stateless controller's decisions on hand-made observations: over a cube on
    the table it descends (fingers open), at it it closes, holding it it rises, over
    the goal with the cube it lowers, at the release point it opens without moving, and
    with the cube in place it retreats upward; at level 2 it fetches another cube first."""
    env, _ = stacking_probe.probe_env()
    nb, mid, op = env.action_bins, (env.action_bins - 1) // 2, int(scripts.open_bin(env))
    assert op < nb - 1 and scripts.SCRIPT_OPEN > scripts.HELD_FINGER  # open is not a grip
    goal = np.array([0.4, 0.0, HALF])
    cube = np.array([0.3, 0.1, HALF])

    def act(obs, h=0.0):
        return np.asarray(scripts.reactive_step(env, jnp.asarray(obs), release_height=h))

    above = act(_obs(env, cube + [0, 0, 0.1], cube, goal))
    assert above[2] < mid and above[3] == op  # down, open
    low = act(_obs(env, [0.5, -0.1, 0.05], cube, goal))
    assert low[2] > mid and low[0] == mid and low[3] == 0  # low and off: up, closed
    assert act(_obs(env, cube, cube, goal, 0.04))[3] == 0  # at the cube: close
    lift = act(_obs(env, cube, cube, goal, 0.025))
    assert lift[2] > mid and lift[3] == 0  # held and low: up first
    lower = act(_obs(env, goal + [0, 0, 0.1], goal + [0, 0, 0.1], goal, 0.025))
    assert lower[2] < mid and lower[3] == 0
    release = act(_obs(env, goal + [0, 0, 0.004], goal + [0, 0, 0.004], goal, 0.025))
    np.testing.assert_array_equal(release, [mid, mid, mid, op])
    assert act(_obs(env, goal + [0, 0, 0.004], goal + [0, 0, 0.004], goal, 0.025),
               h=DROP)[2] > mid  # dropping: not low enough to release, keeps over the goal
    retreat = act(_obs(env, goal + [0, 0, 0.01], goal, goal, 0.04))
    assert retreat[2] > mid and retreat[3] == op
    # level 2 (the goal one cube up): cube 1 first, onto the table at the goal's xy
    two = _obs(env, goal + [0, 0, 0.175], cube, goal + [0, 0, 2 * HALF])
    other = np.array([0.5, -0.1, HALF])
    two[ROBOT_DIM + CUBE_DIM : ROBOT_DIM + 2 * CUBE_DIM] = 0.0
    two[ROBOT_DIM + CUBE_DIM : ROBOT_DIM + CUBE_DIM + 3] = other
    fetch = act(two)
    assert fetch[0] > mid and fetch[1] < mid  # toward cube 1 at (0.5, -0.1), not the target


def test_script_rises_first_with_closed_fingers():
    """The scripted controller below the safe height of a tall tower's goal goes straight
    up with its fingers closed, and stays in APPROACH; at the safe height it moves
    across with the fingers open (to ``SCRIPT_OPEN``). It used to move across and open
    at once, and a finger pad caught the tower's top cube (probe env 6)."""
    env, _ = stacking_probe.probe_env()
    mid = (env.action_bins - 1) // 2
    goal = np.array([0.489, -0.113, 0.225])  # on a 4-cube tower: safe height 0.295
    cube = np.array([0.416, 0.042, HALF])
    obs = jnp.asarray(_obs(env, [0.5, -0.186, 0.15], cube, goal))
    bins, s = scripts.script_step(env, obs, scripts.script_start(env, obs))
    np.testing.assert_array_equal(np.asarray(bins), [mid, mid, env.action_bins - 1, 0])
    assert int(s.phase) == scripts.APPROACH
    high = jnp.asarray(_obs(env, [0.5, -0.186, 0.295], cube, goal))
    bins, s = scripts.script_step(env, high, scripts.script_start(env, high))
    assert bins[0] < mid and bins[1] > mid and int(bins[3]) == int(scripts.open_bin(env))
    # the in-gripper start begins with the lift, fingers closed
    held = jnp.asarray(_obs(env, [0.3, 0.1, 0.15], [0.3, 0.1, 0.15], goal, HALF))
    assert int(scripts.script_start(env, held).phase) == scripts.LIFT
    assert int(scripts.script_step(env, held, scripts.script_start(env, held))[0][3]) == 0


# ------------------------------------------------------------------ physics
def test_rollout_reads_the_envs_success_at_level_one():
    """The ``Transition`` the PPO loss reads equals the env's success (rest_check =
    velocity, the preset's)."""
    env, tr, says = level_one_rollout()
    assert env.config.rest_check == "velocity"
    check_rollout_reads_the_env(tr, says)


@pytest.mark.slow
def test_rollout_reads_the_envs_success_with_the_simulated_rest_check():
    """The same under ``rest_check=simulate`` (the original's 50-step look-ahead)."""
    env, tr, says = level_one_rollout(("rest_check=simulate",))
    assert env.config.rest_check == "simulate"
    check_rollout_reads_the_env(tr, says)


@pytest.mark.slow
def test_probe_scripted_controllers_solve_level_one():
    """The probe's level-1 scripted rows of experiments/results/stacking.md (``--envs 32``,
    seed 0: its first 64 envs, the same tasks, replayed alone): both controllers
    succeed on every in-gripper start and on all but 1 (script) and 2 (reactive) of the
    table starts (the measured misses are tasks no straight-down grasp reaches: the palm lands on
    the base tower, or a pad on a neighbour 4 mm from the target), and every miss is
    charged to ``place``."""
    rows, meta, episodes = stacking_probe.run_probe(envs=32, levels=(1, 2),
                                                    select=list(range(64)))
    assert meta["batch"] == 64 and set(episodes["mode"]) == {stacking_probe.SCRIPTED,
                                                             stacking_probe.REACTIVE}
    by = {(r["start"], r["mode"]): r for r in rows}
    assert set(by) == {(s, m) for s in ("gripper", "table") for m in ("scripted", "reactive")}
    for mode, misses in (("scripted", 1), ("reactive", 2)):
        assert by["gripper", mode]["success_rate"] == 1.0, by["gripper", mode]
        table = by["table", mode]
        assert table["episodes"] - table["successes"] <= misses, table
        assert table["fail_place"] == table["episodes"] - table["successes"], table
    # env 6: the script used to cross beside its 4-cube tower while opening and knock
    # the top cube off (test_script_rises_first_with_closed_fingers)
    assert episodes["success"][6] and not episodes["held"][6]
