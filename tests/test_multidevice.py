"""Data parallelism on 4 devices (``pair_jax.run.parallel``): the sharded run equals the
one-device run on the same global batch (PPO on Push, a PAIR run on LineReach),
checkpoints move between device counts (4 -> 1, 1 -> 2), and batch sizes the devices
do not divide are refused.

Needs 4 devices: on the CPU, ``tests/test_parallel.py`` runs this module in a
subprocess with ``XLA_FLAGS=--xla_force_host_platform_device_count=4`` (the flag must
be set before JAX starts); on a machine with 4 GPUs it runs as it is.
"""

import io

import jax
import numpy as np
import pytest
from jax.sharding import PartitionSpec

import envs_mjx
from pair_jax import config
from pair_jax.run import loop
from pair_jax.run.ckpt import store
from pair_jax.run.build import make_trainer
from tests.probe_env import LineReach
from tests.test_phase import tiny_line
from tests.test_train import tiny_push

pytestmark = pytest.mark.skipif(jax.device_count() < 4, reason="needs 4 devices (see docstring)")
envs_mjx.registry.setdefault("line_reach", LineReach)

PER_CALL = 2 * 8 * 8  # tiny_push: 2 iterations of 8 envs x 8 steps


def assert_close(a, b, what=""):
    """Leaves equal to float tolerance, but the physics fields a checkpoint leaves out (the
    next step recomputes them; ``store.derived_physics``)."""
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves(b),
                            strict=True):
        if store.derived_physics(jax.tree_util.keystr(path)):
            continue
        x, y = np.asarray(x), np.asarray(y)
        msg = what + jax.tree_util.keystr(path)
        if np.issubdtype(x.dtype, np.inexact):
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6, err_msg=msg)
        else:
            np.testing.assert_array_equal(x, y, err_msg=msg)


def push(root, devices, calls=3):
    cfg = tiny_push(root, **{"run.total_env_steps": calls * PER_CALL,
                             "parallel.num_devices": devices})
    return cfg, loop.train(cfg, out=io.StringIO())["state"]


@pytest.fixture(scope="module")
def one_device(tmp_path_factory):
    return push(tmp_path_factory.mktemp("one"), 1)[1]


def test_ppo_on_four_devices_equals_one_device(one_device, tmp_path):
    cfg, four = push(tmp_path, 4)
    assert_close(one_device, four)
    # the envs are split over the 4 devices, the parameters replicated on each
    obs = four.env_state.obs
    assert len(obs.sharding.device_set) == 4 and obs.sharding.spec == PartitionSpec("data")
    assert {s.data.shape[0] for s in obs.addressable_shards} == {2}
    kernel = max(jax.tree_util.tree_leaves(four.params), key=lambda x: x.size)
    assert kernel.sharding.is_fully_replicated and len(kernel.sharding.device_set) == 4
    # and the program reduces the gradients and statistics across them
    program = make_trainer(cfg).program
    hlo = program.jit_step.lower(*program.step_args(four)).compile().as_text()
    assert "all-reduce" in hlo


def test_checkpoints_move_between_device_counts(one_device, tmp_path):
    # written on 4 devices, resumed on 1
    push(tmp_path / "a", 4, calls=2)
    log = io.StringIO()
    cfg = tiny_push(tmp_path / "a", **{"run.total_env_steps": 3 * PER_CALL,
                                       "parallel.num_devices": 1})
    resumed = loop.train(cfg, out=log)["state"]
    assert "resuming" in log.getvalue()
    assert len(resumed.env_state.obs.sharding.device_set) == 1
    assert_close(one_device, resumed, "4 -> 1: ")
    # written on 1 device, resumed on 2
    push(tmp_path / "b", 1, calls=2)
    cfg = tiny_push(tmp_path / "b", **{"run.total_env_steps": 3 * PER_CALL,
                                       "parallel.num_devices": 2})
    resumed = loop.train(cfg, out=io.StringIO())["state"]
    assert len(resumed.env_state.obs.sharding.device_set) == 2
    assert_close(one_device, resumed, "1 -> 2: ")


def test_pair_on_four_devices_equals_one_device(tmp_path):
    states = {}
    for n in (1, 4):
        cfg = tiny_line(tmp_path / str(n), **{"run.total_env_steps": 600,
                                              "parallel.num_devices": n})
        states[n] = loop.train(cfg, out=io.StringIO())["state"]
    assert int(states[4].phase) == 2 and int(states[4].reduction_steps) > 0
    assert states[4].demos.data.obs.sharding.spec == PartitionSpec("data")
    assert_close(states[1], states[4])


@pytest.mark.parametrize("changes,match", [
    ({"ppo.num_envs": 6, "ppo.num_minibatches": 3}, r"ppo.num_envs: 6 is not divisible by the 4"),
    ({"ppo.num_minibatches": 32}, r"ppo.num_minibatches \(the minibatch size\): 2 is not"),
    ({"algo": "pair", "pair.stores.failure_capacity": 18, "pair.reduction.chunk": 0},
     r"pair.stores.failure_capacity: 18 is not divisible"),
])
def test_batches_the_devices_do_not_divide_are_refused(changes, match, tmp_path):
    cfg = tiny_push(tmp_path, **{"pair.online_steps": 128, **changes})
    cfg.validate()  # static: the devices are the pre-flight's
    with pytest.raises(config.ConfigError, match=match):
        make_trainer(cfg)
    make_trainer(config.replace(cfg, **{"parallel.num_devices": 1}))
