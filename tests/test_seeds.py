"""Several seeds in one program (``run.num_seeds``): seed k of a several-seed run equals
the one-seed run with seed ``run.seed + k``, for PPO on Push and for PAIR (whose seeds
spend different sample counts); per-seed CSV rows and TensorBoard runs; resume; the
plot's mean and spread over the seeds of one run."""

import io
import os

import jax
import numpy as np
import pytest

import envs_mjx
from pair_jax import plotting
from pair_jax.run import loop
from pair_jax.run.ckpt import store
from tests.probe_env import LineReach
from tests.test_phase import tiny_line
from tests.test_train import tiny_push

envs_mjx.registry.setdefault("line_reach", LineReach)

PER_CALL = 2 * 8 * 8  # tiny_push: 2 iterations of 8 envs x 8 steps


def _read_csv(path):
    import csv

    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _assert_close_trees(a, b, rtol=1e-5, atol=1e-6, what=""):
    """Leaves equal to float tolerance, but the physics fields that a checkpoint leaves out
    (``store.derived_physics``: the next step recomputes them; a restored state has
    zeros there)."""
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves(b),
                            strict=True):
        if store.derived_physics(jax.tree_util.keystr(path)):
            continue
        x, y = np.asarray(x), np.asarray(y)
        if np.issubdtype(x.dtype, np.inexact):
            np.testing.assert_allclose(x, y, rtol=rtol, atol=atol,
                                       err_msg=what + jax.tree_util.keystr(path))
        else:
            np.testing.assert_array_equal(x, y, err_msg=what + jax.tree_util.keystr(path))


@pytest.fixture(scope="module")
def push_seeds(tmp_path_factory):
    """Two one-seed runs (seeds 3 and 4) and the two-seed run (seed 3), 3 calls each; the
    two-seed run is stopped after 2 calls and resumed."""
    root = tmp_path_factory.mktemp("seeds")
    steps = 3 * PER_CALL
    singles = [loop.train(tiny_push(root / f"s{s}", **{"run.seed": s, "run.total_env_steps": steps}),
                           out=io.StringIO())["state"] for s in (3, 4)]
    many = {"run.seed": 3, "run.num_seeds": 2, "run.eval_every": 3, "run.name": "",
            "run.progress": True}
    loop.train(tiny_push(root / "m", **many, **{"run.total_env_steps": 2 * PER_CALL}),
                out=io.StringIO())
    log = io.StringIO()
    result = loop.train(tiny_push(root / "m", **many, **{"run.total_env_steps": steps}), out=log)
    return singles, result, log.getvalue(), root / "m" / "push-ppo-s3-4"


def test_seed_k_equals_the_one_seed_run(push_seeds):
    singles, result, log, _ = push_seeds
    assert "resuming" in log and "2 seeds" in log
    state = result["state"]
    assert np.asarray(state.env_steps).tolist() == [3 * PER_CALL] * 2
    for k, single in enumerate(singles):
        seed_k = jax.tree.map(lambda x, k=k: x[k], state)
        _assert_close_trees(single, seed_k, what=f"seed {k}: ")
    # the seeds are different runs
    kernel = max(jax.tree_util.tree_leaves(state.params["policy"]), key=lambda x: x.size)
    assert not np.allclose(kernel[0], kernel[1])


def test_per_seed_rows_and_tensorboard_runs(push_seeds):
    _, _, _, run = push_seeds
    rows = _read_csv(run / "metrics.csv")
    assert [(int(r["env_steps"]), int(r["seed"])) for r in rows] == [
        (c * PER_CALL, s) for c in (1, 2, 3) for s in (3, 4)]
    for s in (3, 4):
        single = _read_csv(run.parent.parent / f"s{s}" / "tiny" / "metrics.csv")
        mine = [r for r in rows if r["seed"] == str(s)]
        for key in ("train_success", "loss/total", "reward/intrinsic"):
            np.testing.assert_allclose([float(r[key]) for r in mine],
                                       [float(r[key]) for r in single], rtol=1e-4, atol=1e-6)
    assert rows[-1]["eval_success"] != "" and rows[0]["eval_success"] == ""
    for s in (3, 4):
        events = [f for f in os.listdir(run / f"seed_{s}") if f.startswith("events.out")]
        assert len(events) == 2  # the first run's and the resumed one's


def test_plot_averages_the_seeds_of_one_run(push_seeds, tmp_path):
    _, _, _, run = push_seeds
    rows = _read_csv(run / "metrics.csv")
    got = plotting.curves([str(run)], "loss/total")
    assert list(got) == ["push-ppo"] and got["push-ppo"]["seeds"] == 2
    c = got["push-ppo"]
    by_seed = np.asarray([[float(r["loss/total"]) for r in rows if r["seed"] == s]
                          for s in ("3", "4")])
    np.testing.assert_array_equal(c["x"], [PER_CALL, 2 * PER_CALL, 3 * PER_CALL])
    np.testing.assert_allclose(c["mean"], by_seed.mean(0))
    np.testing.assert_allclose(c["min"], by_seed.min(0))
    np.testing.assert_allclose(c["max"], by_seed.max(0))


@pytest.mark.slow  # over a minute on 2 cores: make test-all runs it
def test_pair_seeds_stop_where_their_own_runs_stop(tmp_path):
    # a phase spends 256 online steps plus what reduction spends, different for each seed
    steps = 700
    singles = [loop.train(tiny_line(tmp_path / f"s{s}", **{"run.seed": s,
                                                            "run.total_env_steps": steps}),
                           out=io.StringIO())["state"] for s in (0, 1)]
    cfg = tiny_line(tmp_path / "m", **{"run.num_seeds": 2, "run.total_env_steps": steps})
    state = loop.train(cfg, out=io.StringIO())["state"]
    assert int(singles[0].env_steps) != int(singles[1].env_steps)  # the freeze was needed
    for k, single in enumerate(singles):
        _assert_close_trees(single, jax.tree.map(lambda x, k=k: x[k], state), what=f"seed {k}: ")
    rows = _read_csv(tmp_path / "m" / "tiny" / "metrics.csv")
    for s, single in enumerate(singles):
        assert [int(float(r["phase"])) for r in rows if r["seed"] == str(s)] == list(
            range(1, int(single.phase) + 1))
