"""The memory estimate of ``TrainConfig.validate()``: its parts against the real buffers
of a run's state, a config too large for a (faked) device refused with the fields
that dominate, a configured cap, and no check where the device's memory is unknown."""

import jax
import numpy as np
import pytest

import envs_mjx
from pair_jax import config, memory, train
from tests.probe_env import LineReach

envs_mjx.registry.setdefault("line_reach", LineReach)

ENVS = "ppo.num_envs (env states)"
ROLLOUT = "ppo.num_envs x ppo.unroll_length (rollout and PPO batch)"
DEMOS = "pair.stores.demo_capacity x env episode_length (demonstration dataset)"
FAILURES = "pair.stores.failure_capacity x env episode_length (failure buffer)"
CEM = "pair.reduction.cem.population x pair.reduction.chunk (CEM population)"
PARAMS = "network.policy_hidden / value_hidden (parameters, gradients, Adam)"


def _bytes(tree):
    return sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(tree))


def fake_device(monkeypatch, gib: float):
    monkeypatch.setattr(memory, "device_memory_limit",
                        lambda device=None: (int(gib * memory.GiB), "Fake GPU"))


def tiny_pair(**changes):
    base = config.TrainConfig(
        env="line_reach", algo="pair",
        ppo=config.PPOConfig(num_envs=8, unroll_length=16, num_minibatches=2),
        network=config.NetworkConfig(policy_hidden=(16,), value_hidden=(16,)),
        pair=config.PAIRConfig(online_steps=256,
                               stores=config.StoreConfig(demo_capacity=48, failure_capacity=16),
                               reduction=config.ReductionConfig(
                                   cem=config.CEMConfig(population=32), chunk=8)))
    return config.replace(base, **changes)


def test_parts_match_the_state_of_a_run():
    cfg = tiny_pair()
    state = jax.eval_shape(train.Trainer(cfg).init, jax.random.PRNGKey(0))
    parts = memory.estimate(cfg)
    # line_reach: obs 2, goal 1, one int32 action bin, 30-step episodes, value MLP (16,)
    assert parts[ROLLOUT] == 128 * ((2 * 2 * 4 + 4 + 4 + 20) + 2 * (8 + 4 + 24) + 2 * 16 * 4)
    assert parts[ENVS] == 2 * _bytes(state.env_state)
    assert parts[CEM] == 8 * 32 * (2 * 2 + 2 * 16) * 4
    # the stores' parts are the stores (+ the dataset's BC weights and values, and the
    # failure buffer's relabeled copy), within the few bytes of their counters
    np.testing.assert_allclose(parts[DEMOS], _bytes(state.demos) + 2 * 48 * 30 * 4, rtol=0.02)
    np.testing.assert_allclose(parts[FAILURES], 2 * _bytes(state.failures), rtol=0.02)
    n_params = sum(x.size for x in jax.tree_util.tree_leaves(state.params))
    n_policy = sum(x.size for x in jax.tree_util.tree_leaves(state.params["policy"]))
    assert parts[PARAMS] == (4 * n_params + 3 * n_policy) * 4
    four = memory.estimate(config.replace(cfg, **{"run.num_seeds": 4}))
    assert four == {k: 4 * v for k, v in parts.items()}
    ppo_parts = memory.estimate(config.replace(cfg, algo="ppo"))
    assert DEMOS not in ppo_parts and CEM not in ppo_parts


def test_absurd_config_is_refused_naming_the_fields(monkeypatch):
    fake_device(monkeypatch, 80)
    for env in ("push", "antmaze"):  # the paper's GPU presets fit
        for algo in ("ppo", "pair"):
            config.replace(config.preset(env, "gpu"), algo=algo).validate()
    huge = config.replace(config.preset("push", "gpu"), algo="ppo", **{"ppo.num_envs": 2**20,
                                                         "ppo.unroll_length": 512})
    with pytest.raises(config.ConfigError,
                       match=r"memory: .* more than the memory of the device \(Fake GPU\) "
                             r"\(80.00 GiB\); the largest parts: ppo.num_envs x "
                             r"ppo.unroll_length \(rollout and PPO batch\)"):
        huge.validate()
    cem = config.replace(config.preset("antmaze", "gpu"), algo="pair",
                         **{"pair.reduction.cem.population": 2**16})
    with pytest.raises(config.ConfigError, match=r"largest parts: pair.reduction.cem.population "
                                                 r"x pair.reduction.chunk"):
        cem.validate()
    seeds = config.replace(config.preset("antmaze", "gpu"), algo="pair", **{"run.num_seeds": 8})
    with pytest.raises(config.ConfigError, match="for run.num_seeds = 8 seeds"):
        seeds.validate()
    # a configured cap replaces the device's limit (here: a larger one)
    config.replace(huge, **{"run.memory_limit_gb": 10_000.0}).validate()


def test_configured_cap_and_unknown_device():
    assert memory.device_memory_limit() is None  # the CPU reports no limit: no check
    cfg = tiny_pair()
    cfg.validate()
    with pytest.raises(config.ConfigError, match=r"more than run.memory_limit_gb \(0.00 GiB\)"):
        config.replace(cfg, **{"run.memory_limit_gb": 1e-6}).validate()
    with pytest.raises(config.ConfigError, match="run.memory_limit_gb: must be >= 0"):
        config.replace(cfg, **{"run.memory_limit_gb": -1.0}).validate()
