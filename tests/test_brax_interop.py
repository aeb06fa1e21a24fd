"""Our envs run unchanged under brax's own PPO trainer (brax.training.agents.ppo.train).

The envs follow brax's ``Env`` interface (``reset``, ``step``, ``observation_size``,
``action_size``, a brax ``State`` whose ``pipeline_state`` is an ``mjx.Data``), so
brax wraps them with its own episode / vmap / auto-reset wrappers and trains on
them. This is a smoke test at a tiny size: it must run and report finite metrics.
The fast case trains without brax's evaluator (``run_evals=False``, as
``benchmarks/brax_ppo.py`` runs it); the slow case adds the evaluator, one more compiled
MJX rollout: 112 CPU seconds with it, 70 without, from a cold compilation cache (AMD EPYC
2-core CPU, 2026-12-17, ``PAIR_JAX_COMPILES``).
"""

import functools
import math

import jax
import numpy as np
import pytest

import envs_mjx
from benchmarks.brax_ppo import _shim_removed_jax_apis


@pytest.mark.parametrize("evals", [
    False,
    # slow: the fast case covers brax's trainer on Push; this adds only brax's evaluator
    pytest.param(True, marks=pytest.mark.slow)])
def test_brax_ppo_trains_on_push(evals):
    _shim_removed_jax_apis()  # brax 0.14.2 calls jax.device_put_replicated (gone in jax 0.10)
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as ppo

    env = envs_mjx.make("push")
    reports = []
    make_inference, params, metrics = ppo.train(
        environment=env,
        num_timesteps=4096,
        num_envs=16,
        episode_length=env.episode_length,
        unroll_length=8,
        batch_size=8,  # trajectories per minibatch: 8 x 4 minibatches = 32 per update
        num_minibatches=4,
        num_updates_per_batch=2,
        learning_rate=1e-3,
        entropy_cost=0.01,
        discounting=0.99,
        normalize_observations=True,
        num_evals=2 if evals else 1,
        run_evals=evals,
        num_eval_envs=16,
        seed=0,
        progress_fn=lambda step, m: reports.append((step, dict(m))),
        network_factory=functools.partial(
            ppo_networks.make_ppo_networks,
            policy_hidden_layer_sizes=(16, 16), value_hidden_layer_sizes=(16, 16),
        ),
    )
    assert reports, "brax's progress_fn was never called"
    last_step, last = reports[-1]
    assert last_step >= 4096
    assert ("eval/episode_reward" if evals else "training/total_loss") in last, sorted(last)
    for key, value in last.items():
        assert math.isfinite(float(value)), (key, value)
    # the trained policy acts on our observations and gives actions in [-1, 1]
    policy = make_inference(params, deterministic=True)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    action, _ = policy(state.obs, jax.random.PRNGKey(1))
    assert action.shape == (env.action_size,)
    assert np.all(np.abs(np.asarray(action)) <= 1.0)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(params))
