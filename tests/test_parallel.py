"""``pair_jax.run.parallel`` on one device: which state fields are split on the data axis,
``constrain`` outside a program, the multi-process settings from the environment; and
``tests/test_multidevice.py`` run in a subprocess on 4 CPU host devices."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import pytest
from jax.sharding import PartitionSpec as P

import envs_mjx
from pair_jax.blocks import sharding
from pair_jax import config
from pair_jax.run import parallel
from pair_jax.run.build import make_trainer
from tests.probe_env import LineReach
from tests.test_memory import tiny_pair

envs_mjx.registry.setdefault("line_reach", LineReach)
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _specs(tree):
    return {jax.tree_util.keystr(p): s.spec
            for p, s in jax.tree_util.tree_leaves_with_path(tree)}


def test_batch_fields_are_split_the_rest_replicated():
    for seeds, axis in ((1, 0), (3, 1)):
        trainer = make_trainer(tiny_pair(**{"run.num_seeds": seeds}))
        abstract = trainer.program.abstract_state()
        specs = _specs(trainer.program.state_sharding())
        split = P(*([None] * axis), "data")
        for key, spec in specs.items():
            batched = key.startswith((".env_state", ".assembler", ".demos.data", ".demos.valid",
                                      ".failures.data", ".failures.valid"))
            assert spec == (split if batched else P()), key
        assert specs[".env_state.obs"] == split and specs[".params['obs_stats'].mean"] == P()
        assert specs[".demos.next_index"] == P() and specs[".rng"] == P()
        # the restore target carries the shardings
        assert abstract.env_state.obs.sharding.spec == split
        assert abstract.env_state.obs.shape[: axis + 1] == (seeds, 8)[-(axis + 1):]
    ppo = make_trainer(tiny_pair(algo="ppo"))
    specs = _specs(ppo.program.state_sharding())
    assert {k for k, s in specs.items() if s != P()} == {
        k for k in specs if k.startswith(".env_state")}


def test_constrain_outside_a_program_is_the_identity():
    x = {"a": jnp.ones((4, 3)), "b": jnp.ones(())}
    assert sharding.constrain(x) is x
    mesh = sharding.make_mesh(tiny_pair().parallel)
    with sharding.using(mesh):
        assert sharding.active_mesh() is mesh
        y = jax.jit(lambda t: sharding.constrain(t, axis=1))(x)
    assert sharding.active_mesh() is None
    assert y["a"].shape == (4, 3) and float(y["b"]) == 1.0


def test_distributed_settings_from_config_and_environment(monkeypatch):
    for name in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        monkeypatch.delenv(name, raising=False)
    assert parallel.distributed_settings(config.ParallelConfig()) is None
    assert parallel.distributed_settings(config.ParallelConfig(distributed=True)) == {
        "coordinator_address": None, "num_processes": None, "process_id": None}
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "10.0.0.1:1234")
    monkeypatch.setenv("JAX_NUM_PROCESSES", "2")
    monkeypatch.setenv("JAX_PROCESS_ID", "1")
    assert parallel.distributed_settings(None) == {
        "coordinator_address": "10.0.0.1:1234", "num_processes": 2, "process_id": 1}
    p = config.ParallelConfig(coordinator_address="h:9", num_processes=4, process_id=0)
    assert parallel.distributed_settings(p) == {
        "coordinator_address": "h:9", "num_processes": 4, "process_id": 0}


def test_more_devices_than_visible_are_refused():
    with pytest.raises(config.ConfigError, match=r"parallel.num_devices: 64 devices asked for"):
        make_trainer(tiny_pair(**{"parallel.num_devices": 64}))


@pytest.mark.slow  # over a minute on 2 cores: make test-all runs it
def test_four_host_devices():
    """``tests/test_multidevice.py`` on 4 CPU devices (a fresh process: XLA_FLAGS must
    be set before JAX starts)."""
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4",
           "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider",
         os.path.join("tests", "test_multidevice.py")],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=1800, check=False)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert "skipped" not in proc.stdout.splitlines()[-1], proc.stdout[-1000:]
