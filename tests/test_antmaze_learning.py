"""AntMaze on the CPU: does the ant learn at all with the preset's exploration?

PPO with the AntMaze network on the dense diagnosis reward (``--env-options
reward=dense``: each step's progress toward the goal added to the sparse success), 64
envs x 64 steps, 1.5M samples, evaluated once at the end (deterministic policy, 128 fresh
tasks). Measured on this project's 2-core CPU (AMD EPYC), seeds 0 / 1 / 2, in
``MEASURED`` (seed 0's evaluation there on 64 tasks): with the preset's exploration the
ant walks toward its goals in every seed; with the first GPU run's (log-std -0.5
unclamped, the entropy bonus summed over the 8 dimensions) its noise grows, flips ants and
leaves it farther from its goals, though on this shaped reward one seed of three still
reached 0.2. So the test asks the preset's exploration for success well above an
untrained policy's (0.02-0.03), and of the old one the stall's signature: the entropy
rising, the episodes ending farther from the goal.
"""

from __future__ import annotations

import csv
import io

import pytest

from pair_jax import config, presets
from pair_jax.run import loop

SAMPLES = 1_500_000
OLD_EXPLORATION = {"network.init_log_std": -0.5, "network.log_std_bounds": None,
                   "ppo.entropy_reduction": "sum", "ppo.entropy_coef": 0.01}
"""the exploration of the first AntMaze GPU run (experiments/results/antmaze.md)"""
MEASURED = {
    # exploration: (eval success, eval distance to the goal at the end (m), entropy at the
    # first -> last call) for seeds 0, 1, 2
    "preset": ((0.344, 7.15, 3.34, 3.02), (0.242, 8.49, 3.35, 3.24), (0.203, 8.76, 3.34, 2.99)),
    "old": ((0.062, 11.06, 7.36, 8.63), (0.039, 11.59, 7.37, 8.62), (0.203, 10.08, 7.36, 8.83)),
}
LEARNS = 0.12
"""the preset's exploration must beat this eval success (measured: 0.20 at the least)"""
GROWS = 0.5
"""the old exploration's entropy rises by more than this (measured: 1.26 at the least)"""


def _train(tmp_path, name: str, changes: dict, seed: int = 0) -> list[dict]:
    cfg = config.replace(presets.preset("antmaze", "cpu"), **{
        "algo": "ppo", "env_options": ("reward=dense",), "ppo.num_envs": 64,
        "ppo.unroll_length": 64, "run.iterations_per_call": 4, "run.eval_every": 10**6,
        "run.eval_episodes": 128, "run.total_env_steps": SAMPLES, "run.seed": seed,
        "run.runs_dir": str(tmp_path), "run.name": name, **changes})
    loop.train(cfg, out=io.StringIO())
    with open(tmp_path / name / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_ppo_learns_antmaze_with_the_preset_exploration_and_stalls_with_the_old(tmp_path):
    preset = presets.preset("antmaze", "cpu")
    chosen = {"network.init_log_std": preset.network.init_log_std,
              "network.log_std_bounds": preset.network.log_std_bounds,
              "ppo.entropy_reduction": preset.ppo.entropy_reduction,
              "ppo.entropy_coef": preset.ppo.entropy_coef}
    assert chosen != OLD_EXPLORATION
    new, old = _train(tmp_path, "chosen", chosen), _train(tmp_path, "old", OLD_EXPLORATION)

    def entropy(rows, i):
        return float(rows[i]["entropy"])

    assert float(new[-1]["eval_success"]) > LEARNS, new[-1]
    assert entropy(new, -1) < entropy(new, 0)  # the clamp holds the noise; it shrinks
    assert entropy(old, -1) > entropy(old, 0) + GROWS  # the summed bonus grows it
    assert float(new[-1]["eval_ended/goal_distance"]) < float(old[-1]["eval_ended/goal_distance"])
