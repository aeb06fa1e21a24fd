"""What tells a learning policy from a stalled one: the env's episode diagnostics summed
over ended episodes (``ended/<name>``), success by start-goal distance in the evaluation,
and both reaching a run's metrics.csv."""

from __future__ import annotations

import csv
import io
from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx.base import GoalEnv
from pair_jax import config, presets
from pair_jax.blocks.evaluate import band_success, distance_band_names
from pair_jax.blocks.rollout import Transition, episode_stats
from pair_jax.run import loop


class _Bands:
    distance_bands = (4.0, 8.0, 16.0)
    goal_distance = GoalEnv.goal_distance


def test_distance_band_names():
    assert distance_band_names((4.0, 8.0, 16.0)) == ["0_4", "4_8", "8_16", "16_inf"]
    assert distance_band_names((0.5,)) == ["0_0.5", "0.5_inf"]
    assert distance_band_names(()) == []


def test_band_success_hand_computed():
    goals = jnp.array([[1.0, 0.0], [5.0, 0.0], [0.0, 6.0], [20.0, 0.0], [3.0, 4.0]])
    start = SimpleNamespace(info={"achieved_goal": jnp.zeros((5, 2)), "goal": goals})
    solved = jnp.array([True, False, True, True, False])
    # distances 1, 5, 6, 20, 5: bands 0-4 (one, solved), 4-8 (three, one solved), 8-16
    # (none), 16+ (one, solved); a distance on an edge belongs to the band above it
    out = band_success(_Bands(), start, solved)
    want = {"0_4": (1.0, 0.2), "4_8": (1 / 3, 0.6), "8_16": (0.0, 0.0), "16_inf": (1.0, 0.2)}
    assert set(out) == {f"dist_{b}/{k}" for b in want for k in ("success", "tasks")}
    for band, (success, share) in want.items():
        np.testing.assert_allclose(out[f"dist_{band}/success"], success, rtol=1e-6)
        np.testing.assert_allclose(out[f"dist_{band}/tasks"], share, rtol=1e-6)
    edge = SimpleNamespace(info={"achieved_goal": jnp.zeros((1, 2)), "goal": jnp.array([[4.0, 0.0]])})
    assert float(band_success(_Bands(), edge, jnp.array([True]))["dist_4_8/success"]) == 1.0
    assert band_success(SimpleNamespace(distance_bands=()), start, solved) == {}


def test_episode_stats_sum_the_diagnostics_over_ended_episodes():
    z = jnp.zeros((3, 2))
    done = jnp.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    flipped = jnp.array([[1.0, 1.0], [0.0, 0.0], [0.0, 1.0]])  # read only where done
    dist = jnp.array([[2.0, 9.0], [9.0, 4.0], [6.0, 8.0]])
    tr = Transition(obs=z, action=z, log_prob=z, reward=z, success=z, truncation=z,
                    done=done, next_obs=z, achieved_goal=z,
                    ended={"upside_down": flipped, "goal_distance": dist})
    stats = episode_stats(tr)
    assert float(stats["episodes"].value) == 4
    assert float(stats["ended/upside_down"].value) == 2.0  # (0, 0) and (2, 1)
    assert float(stats["ended/goal_distance"].value) == 2.0 + 4.0 + 6.0 + 8.0
    # the run loop's row: the mean over the ended episodes; other metrics as they are
    m = {"episodes": 4.0, "successes": 1.0, "finite_obs": True, "entropy": 3.5,
         "ended/goal_distance": 20.0}
    assert loop.row_metrics(m) == {"entropy": 3.5, "ended/goal_distance": 5.0}
    # a call in which no episode ended has no mean to show (an empty cell, not 0)
    assert loop.row_metrics({**m, "episodes": 0.0}) == {"entropy": 3.5}
    assert "ended/upside_down" not in episode_stats(tr.replace(ended=None))


@pytest.fixture(scope="module")
def pointmaze_rows(tmp_path_factory):
    """A tiny PPO run on PointMaze (the maze's distance bands), its metrics.csv rows."""
    runs = tmp_path_factory.mktemp("diag")
    cfg = config.replace(presets.preset("pointmaze", "cpu"), **{
        "algo": "ppo", "ppo.num_envs": 8, "ppo.unroll_length": 25, "ppo.num_minibatches": 2,
        "ppo.num_epochs": 1, "network.policy_hidden": (16,), "network.value_hidden": (16,),
        "run.total_env_steps": 400, "run.iterations_per_call": 1, "run.eval_every": 1,
        "run.eval_episodes": 16, "run.runs_dir": str(runs), "run.name": "diag",
        "env_options": ("episode_length=25",)})
    loop.train(cfg, out=io.StringIO())
    with open(runs / "diag" / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_a_run_logs_the_diagnostics(pointmaze_rows):
    rows = pointmaze_rows
    assert len(rows) == 2
    for r in rows:
        for key in ("ended/goal_distance", "eval_ended/goal_distance", "policy/std_0",
                    "policy/std_1"):
            assert float(r[key]) >= 0.0, key
        shares = [float(r[f"eval_dist_{b}/tasks"]) for b in ("0_4", "4_8", "8_16", "16_inf")]
        np.testing.assert_allclose(sum(shares), 1.0, rtol=1e-5)
        for b in ("0_4", "4_8", "8_16", "16_inf"):
            assert 0.0 <= float(r[f"eval_dist_{b}/success"]) <= 1.0
        assert "eval_success_dist_0_4" not in r  # no band reads as a named task
    # the policy's std as it acts: near the preset's initial log-std -0.5 after one call
    np.testing.assert_allclose([float(rows[0][f"policy/std_{d}"]) for d in (0, 1)],
                               np.exp(-0.5), atol=0.02)
    # episodes of 25 steps, 8 envs x 25 steps a call: every env ended one episode a call
    assert all(float(r["ended/goal_distance"]) > 0.0 for r in rows)
