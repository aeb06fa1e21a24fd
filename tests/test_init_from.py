"""``run.init_from`` (``--init-from``): a new run starting from another run's networks, and
the portable files committed under experiments/results/ still loading.

A run initialised from a portable file has the file's parameters (policy, value net and
their observation statistics) at iteration 0, a fresh optimiser state and counters at 0; a
net the file holds and the run lacks is ignored; a path that does not exist and networks
of other shapes are refused with one line naming ``init_from``.
"""

from __future__ import annotations

import io
import os

import jax
import numpy as np
import pytest

import envs_mjx
from pair_jax import cli, config
from pair_jax.errors import ConfigError
from pair_jax.run import ckpt, loop
from pair_jax.run.build import make_trainer
from pair_jax.run.ckpt import load, portable
from tests.probe_env import LineReach
from tests.test_portable import probe_cfg

envs_mjx.registry.setdefault("line_reach", LineReach)
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COMMITTED = os.path.join(ROOT, "experiments", "results", "antmaze-fig7", "ckpt",
                         "ppo.seed0.pair")


def _same(a, b):
    jax.tree_util.tree_map(np.testing.assert_array_equal, jax.device_get(a), jax.device_get(b))


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """A portable file of a seed-1 PPO run's state (its params differ from seed 0's), with
    an extra net ``q`` that a PPO run lacks."""
    root = tmp_path_factory.mktemp("init_from")
    cfg = probe_cfg(root / "runs", algo="ppo", **{"run.seed": 1})
    state = make_trainer(cfg).program.init()
    extra = state.replace(params={**state.params, "q": {"w": np.ones((3,), np.float32)}})
    path = str(root / "source.pair")
    ckpt.export(path, extra, cfg, {"calls": 7, "env_steps": 7000, "seed_env_steps": [7000]})
    return path, state, root


def _prepare(cfg):
    trainer = make_trainer(cfg)
    run_dir = os.path.join(cfg.run.runs_dir, cfg.run_name())
    os.makedirs(run_dir, exist_ok=True)
    checkpointer = ckpt.Checkpointer(os.path.join(run_dir, "checkpoints"), 3)
    try:
        run, ts = loop.prepare(cfg, trainer, checkpointer, run_dir, io.StringIO(), None)
    finally:
        checkpointer.close()
    return trainer, run, ts


def test_a_run_starts_from_the_files_params_with_fresh_optimiser_and_counters(source):
    path, src, root = source
    cfg = probe_cfg(root / "target", algo="ppo", **{"run.init_from": path})
    cfg.validate()
    trainer, run, ts = _prepare(cfg)
    _same(ts.params, src.params)  # the file's nets; its "q" ignored
    fresh = trainer.program.init()
    _same(ts.opt_state, fresh.opt_state)
    assert int(ts.env_steps) == int(ts.iteration) == run.calls == 0
    assert not jax.tree_util.tree_all(jax.tree_util.tree_map(  # not the run's own init
        lambda a, b: bool(np.array_equal(a, b)), jax.device_get(fresh.params["policy"]),
        jax.device_get(src.params["policy"])))
    # the CLI's --init-from is run.init_from
    assert cli.train_config(["--env", "push", "--scale", "cpu", "--init-from", path]
                            ).run.init_from == path


def test_several_lanes_start_from_a_one_lane_file(source):
    path, src, root = source
    cfg = probe_cfg(root / "lanes", algo="ppo", **{"run.init_from": path, "run.num_seeds": 2})
    _, _, ts = _prepare(cfg)
    for k in range(2):
        _same(jax.tree.map(lambda x: x[k], ts.params), src.params)


def test_a_missing_path_and_other_shapes_are_refused_naming_init_from(source, tmp_path):
    path, _, root = source
    missing = probe_cfg(tmp_path, algo="ppo", **{"run.init_from": str(tmp_path / "no.pair")})
    with pytest.raises(ConfigError, match=r"^run.init_from: .*no.pair.* does not exist"):
        missing.validate()
    other = probe_cfg(tmp_path, algo="ppo", **{"run.init_from": path,
                                                "network.policy_hidden": (16,)})
    with pytest.raises(ConfigError, match=r"^init_from: .*source.pair has shape .* this run "
                                          r"needs .*leave run.init_from empty") as e:
        loop.train(other, out=io.StringIO())
    assert len(str(e.value).splitlines()) == 1
    assert not os.path.exists(tmp_path / "probe" / "config.json")  # nothing written


def test_a_resumed_run_ignores_init_from(source):
    """Once the run has a checkpoint it resumes from it; init_from only starts it."""
    path, src, root = source
    cfg = probe_cfg(root / "resumed", algo="ppo", **{"run.init_from": path,
                                                     "run.total_env_steps": 8 * 32 * 32})
    first = loop.train(cfg, out=io.StringIO())["state"]
    trainer, run, ts = _prepare(config.replace(cfg, **{"run.total_env_steps": 2 * 8 * 32 * 32}))
    assert run.calls == 1
    _same(ts.params, first.params)


def test_a_committed_portable_file_still_loads():
    """A file a GPU run committed (antmaze-fig7's PPO seed 0) passes ``verify`` and
    loads with this pair-jax: its config, counters and every lane's parameters."""
    assert ckpt.verify(COMMITTED) == []
    header, leaves = portable.load(COMMITTED)
    cfg = config.TrainConfig.from_dict(header["config"])
    portable.check_config(COMMITTED, header, cfg)
    trainer, params, meta = load.load_policy(COMMITTED)
    assert meta["env_steps"] == header["counters"]["env_steps"] > 0
    for p, x in jax.tree_util.tree_flatten_with_path(params)[0]:
        np.testing.assert_array_equal(x, leaves[".params" + jax.tree_util.keystr(p)])
    again, fresh = load.init_params(params, COMMITTED, trainer.stacked)  # run.init_from
    assert fresh == []
    _same(again, params)


def test_a_committed_portable_file_resumes_as_resume_from_does():
    """``--resume-from``'s state of that file (at 8 envs: the file holds no per-env data, so
    the batch is free): every leaf the file holds, its counters, fresh env tasks."""
    header, leaves = portable.load(COMMITTED)
    cfg = config.replace(config.TrainConfig.from_dict(header["config"]),
                         **{"ppo.num_envs": 8, "ppo.num_minibatches": 1})
    ts = portable.resume_state(make_trainer(cfg), COMMITTED, header, leaves)
    held = {jax.tree_util.keystr(p): x for p, x in jax.tree_util.tree_flatten_with_path(ts)[0]}
    for k, v in leaves.items():
        np.testing.assert_array_equal(held[k], v, err_msg=k)
    assert int(np.min(ts.env_steps)) == header["counters"]["env_steps"]

