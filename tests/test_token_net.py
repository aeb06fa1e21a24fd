"""The object-token transformer (pair_jax/token_net.py) and its plumbing in Networks:
masking, slot-permutation symmetry, head shapes, and the config / env checks."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx.stacking import CUBE_DIM, ROBOT_DIM, Stacking
from pair_jax import config, presets
from pair_jax.nets import token_net
from pair_jax.nets.networks import make_networks
from pair_jax.run.build import make_trainer

N = 4  # cube slots
OBS = ROBOT_DIM + CUBE_DIM * N + 2 * (3 + N)


def _tokens(seed: int, n: int = N, batch: int = 5):
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    robot = jax.random.normal(k1, (batch, ROBOT_DIM + 6))
    objects = jax.random.normal(k2, (batch, n, CUBE_DIM))
    return robot, objects


def _encoder(**kw):
    return token_net.TokenEncoder(**{"width": 16, "blocks": 2, "heads": 2, **kw})


@pytest.mark.parametrize("robot_mode", ["concat", "token"])
def test_masked_slots_do_not_matter(robot_mode):
    robot, objects = _tokens(0)
    present = jnp.asarray([[True, False, True, False]] * 5)
    enc = _encoder(robot=robot_mode)
    params = enc.init(jax.random.PRNGKey(1), robot, objects, present)
    out = enc.apply(params, robot, objects, present)
    junk = objects.at[:, 1].set(1e3).at[:, 3].set(jax.random.normal(jax.random.PRNGKey(2),
                                                                     (5, CUBE_DIM)))
    np.testing.assert_array_equal(enc.apply(params, robot, junk, present), out)
    # the same scene without the absent slots gives the same features (parameters do
    # not depend on the number of slots)
    np.testing.assert_allclose(enc.apply(params, robot, objects[:, ::2], present[:, ::2]), out,
                               rtol=1e-5, atol=1e-6)
    # a present slot does matter
    moved = objects.at[:, 2].add(1.0)
    assert np.abs(np.asarray(enc.apply(params, robot, moved, present) - out)).max() > 1e-3
    # the authors' plain mean over slots does see absent slots
    mean = _encoder(robot=robot_mode, pooling="mean")
    p_mean = mean.init(jax.random.PRNGKey(1), robot, objects, present)
    assert np.abs(np.asarray(mean.apply(p_mean, robot, junk, present)
                             - mean.apply(p_mean, robot, objects, present))).max() > 1e-4


def _permute_obs(obs, perm):
    """Cube slots permuted, with the one-hot ids of achieved and desired goal alike."""
    g = 3 + N
    cubes = obs[..., ROBOT_DIM:ROBOT_DIM + CUBE_DIM * N].reshape(obs.shape[:-1] + (N, CUBE_DIM))
    ach, goal = obs[..., -2 * g:-g], obs[..., -g:]

    def ids(x):
        return jnp.concatenate([x[..., :3], x[..., 3:][..., perm]], axis=-1)

    return jnp.concatenate([obs[..., :ROBOT_DIM], cubes[..., perm, :].reshape(obs.shape[:-1]
                            + (N * CUBE_DIM,)), ids(ach), ids(goal)], axis=-1)


@pytest.fixture(scope="module")
def nets_and_params():
    cfg = config.NetworkConfig(kind="tokens", token_width=32, normalize_observations=True)
    nets = make_networks(cfg, 4, 21, lambda o: Stacking.tokens(o, N))
    params = nets.init(jax.random.PRNGKey(0), OBS)
    # a realistic scene: slot 2 absent (all -1), slot 0 the target; statistics updated on
    # random observations so that normalisation moves the -1 entries away from -1
    obs = jax.random.uniform(jax.random.PRNGKey(3), (6, OBS), minval=-0.5, maxval=0.5)
    cube = slice(ROBOT_DIM + 2 * CUBE_DIM, ROBOT_DIM + 3 * CUBE_DIM)
    obs = obs.at[:, cube].set(-1.0)
    params = nets.update_obs_stats(params, jax.random.normal(jax.random.PRNGKey(4), (64, OBS)))
    return nets, params, obs


def test_heads_and_networks_interface(nets_and_params):
    nets, params, obs = nets_and_params
    logits = nets.policy_out(params, obs)
    assert logits.shape == (6, 4, 21)  # 4 independent 21-way heads
    v_total, v_sparse = nets.values(params, obs)
    assert v_total.shape == v_sparse.shape == (6,)
    action, env_action, log_prob = nets.act(params, obs, jax.random.PRNGKey(5))
    assert action.shape == (6, 4) and action.dtype == jnp.int32 and log_prob.shape == (6,)
    np.testing.assert_allclose(env_action, action / 10.0 - 1.0, atol=1e-6)
    # policy and critic have separate encoders
    assert "encoder" in params["policy"]["params"] and "encoder" in params["value"]["params"]
    # the presence mask comes from the raw observation, not the normalised one
    inputs = nets._inputs(params, obs)
    np.testing.assert_array_equal(inputs[2], np.tile([True, True, False, True], (6, 1)))
    assert not np.allclose(inputs[1][:, 2], -1.0)


def test_slot_permutation_with_ids_gives_the_same_outputs(nets_and_params):
    nets, params, obs = nets_and_params
    perm = jnp.asarray([2, 0, 3, 1])
    permuted = _permute_obs(obs, perm)
    # normalisation statistics per entry would not be permuted with the slots: compare
    # without them (the symmetry is the network's)
    plain = {**params, "obs_stats": nets.init(jax.random.PRNGKey(0), OBS)["obs_stats"]}
    np.testing.assert_allclose(nets.policy_out(plain, permuted), nets.policy_out(plain, obs),
                               rtol=1e-5, atol=1e-6)
    for a, b in zip(nets.values(plain, permuted), nets.values(plain, obs)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_token_config_is_checked():
    with pytest.raises(config.ConfigError, match="network.token_heads: 3 does not divide"):
        config.NetworkConfig(kind="tokens", token_heads=3).validate()
    with pytest.raises(config.ConfigError, match="network.token_blocks"):
        config.NetworkConfig(kind="tokens", token_blocks=0).validate()
    with pytest.raises(config.ConfigError, match="network.kind: 'tokens' needs object tokens"):

        make_trainer(config.replace(presets.preset("push", "cpu"), algo="ppo", **{"network.kind": "tokens"}))
