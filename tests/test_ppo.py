"""GAE and the PPO losses against hand computations and plain-Python references."""

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from pair_jax.blocks import ppo
from pair_jax.config import NetworkConfig, PPOConfig
from pair_jax.hyper import PPOHyper
from pair_jax.nets.networks import ActionDist, make_networks


def test_gae_hand_computed_termination():
    # gamma 0.9, lambda 0.8; the episode terminates (success) at t = 2
    r = jnp.array([[1.0], [0.0], [1.0]])
    v = jnp.array([[0.5], [0.4], [0.3]])
    nv = jnp.array([[0.4], [0.3], [0.2]])
    term = jnp.array([[0.0], [0.0], [1.0]])
    adv, ret = ppo.gae(r, v, nv, term, term, 0.9, 0.8)
    # deltas: 1 + .9*.4 - .5 = .86 ; 0 + .9*.3 - .4 = -.13 ; 1 - .3 = .7 (no bootstrap)
    want = [0.86 + 0.72 * (-0.13 + 0.72 * 0.7), -0.13 + 0.72 * 0.7, 0.7]
    np.testing.assert_allclose(adv[:, 0], want, rtol=1e-6)
    np.testing.assert_allclose(ret, adv + v, rtol=1e-6)


def test_gae_truncation_bootstraps_but_cuts_recursion():
    r = jnp.zeros((3, 1))
    v = jnp.array([[0.5], [0.4], [0.3]])
    nv = jnp.array([[0.4], [0.9], [0.2]])  # V of the true final obs of the truncated episode
    term = jnp.zeros((3, 1))
    done = jnp.array([[0.0], [1.0], [0.0]])  # truncated at t = 1, new episode at t = 2
    adv, _ = ppo.gae(r, v, nv, term, done, 0.9, 0.8)
    d2 = 0.9 * 0.2 - 0.3
    d1 = 0.9 * 0.9 - 0.4  # bootstraps from the final obs, ignores the next episode
    d0 = 0.9 * 0.4 - 0.5
    np.testing.assert_allclose(adv[:, 0], [d0 + 0.72 * d1, d1, d2], rtol=1e-6)


def _gae_loop(r, v, nv, term, done, gamma, lam):
    T, B = r.shape
    adv = np.zeros((T, B))
    for b in range(B):
        carry = 0.0
        for t in reversed(range(T)):
            delta = r[t, b] + gamma * (1 - term[t, b]) * nv[t, b] - v[t, b]
            carry = delta + gamma * lam * (1 - done[t, b]) * carry
            adv[t, b] = carry
    return adv


def test_gae_matches_python_loop():
    rng = np.random.default_rng(0)
    T, B = 17, 5
    r = rng.integers(0, 2, (T, B)).astype(np.float32) * (rng.random((T, B)) < 0.2)
    v, nv = rng.random((T, B)).astype(np.float32), rng.random((T, B)).astype(np.float32)
    term = (rng.random((T, B)) < 0.1).astype(np.float32)
    done = np.maximum(term, (rng.random((T, B)) < 0.1).astype(np.float32))
    adv, _ = jax.jit(ppo.gae, static_argnums=(5, 6))(r, v, nv, term, done, 0.97, 0.9)
    np.testing.assert_allclose(adv, _gae_loop(r, v, nv, term, done, 0.97, 0.9), rtol=1e-5, atol=1e-6)


@dataclass(frozen=True)
class FixedNets:
    """Stands in for ``Networks``: fixed logits and values, no parameters."""

    logits: jnp.ndarray
    v_total: jnp.ndarray
    v_sparse: jnp.ndarray
    dist: ActionDist = ActionDist(1, 2)

    def policy_out(self, params, obs):
        return self.logits * params["scale"]

    def values(self, params, obs):
        return self.v_total, self.v_sparse


def test_ppo_loss_hand_computed():
    # two transitions, one action dimension with 2 bins
    logits = jnp.array([[[0.0, np.log(3.0)]], [[0.0, 0.0]]])  # p(1) = 0.75 ; 0.5
    nets = FixedNets(logits, v_total=jnp.array([0.5, 0.1]), v_sparse=jnp.array([0.2, 0.0]))
    batch = ppo.Batch(
        obs=jnp.zeros((2, 1)),
        action=jnp.array([[1], [0]]),
        log_prob=jnp.log(jnp.array([0.5, 0.5])),  # ratios 1.5 and 1.0
        advantage=jnp.array([2.0, -1.0]),
        return_total=jnp.array([1.0, 0.0]),
        return_sparse=jnp.array([1.0, 0.0]),
        value_total=jnp.array([0.2, 0.1]),
        value_sparse=jnp.array([0.1, 0.0]),
    )
    cfg = PPOConfig(clip_eps=0.2, value_clip_eps=0.2, value_coef=0.5, entropy_coef=0.01,
                    normalize_advantages=False)
    loss, m = ppo.ppo_loss({"scale": 1.0}, nets, batch, cfg, PPOHyper.of(cfg))
    # policy: min(1.5*2, 1.2*2) = 2.4 ; min(1*-1, 1*-1) = -1 -> loss -(2.4 - 1)/2
    policy = -(2.4 - 1.0) / 2
    # value (total): v 0.5 vs old 0.2 clipped to 0.4: max(.25, .36) = .36 ; second 0.01 -> .5*mean
    value = 0.5 * (0.36 + 0.01) / 2
    # value (sparse): v 0.2, old 0.1, clip within range: (0.2-1)^2 = .64 ; 0 -> .5*mean
    sparse = 0.5 * (0.64 + 0.0) / 2
    ent = (-(0.25 * np.log(0.25) + 0.75 * np.log(0.75)) + np.log(2.0)) / 2
    np.testing.assert_allclose(m["loss/policy"], policy, rtol=1e-5)
    np.testing.assert_allclose(m["loss/value"], value, rtol=1e-5)
    np.testing.assert_allclose(m["loss/value_sparse"], sparse, rtol=1e-5)
    np.testing.assert_allclose(m["entropy"], ent, rtol=1e-5)
    np.testing.assert_allclose(loss, policy + 0.5 * (value + sparse) - 0.01 * ent, rtol=1e-5)
    np.testing.assert_allclose(m["clip_frac"], 0.5)


@dataclass(frozen=True)
class GaussianNets:
    """Stands in for ``Networks``: a fixed Gaussian (state-independent log-std) and values."""

    mean: jnp.ndarray
    log_std: jnp.ndarray
    dist: ActionDist

    def policy_out(self, params, obs):
        n = obs.shape[0]
        return (jnp.broadcast_to(self.mean, (n,) + self.mean.shape),
                jnp.broadcast_to(self.log_std * params["scale"], (n,) + self.log_std.shape))

    def values(self, params, obs):
        return jnp.zeros(obs.shape[0]), jnp.zeros(obs.shape[0])


def test_entropy_reduction_mean_is_the_authors_bonus():
    """ppo.entropy_reduction='mean': the bonus weighs the Gaussian's entropy averaged over
    action dimensions (torch's ``Normal(...).entropy().mean()``), 1/4 of the sum for 4 dims;
    the logged ``entropy`` stays the sum, and ``policy/std_<d>`` is each dimension's std
    as used (clamped)."""
    log_std = jnp.array([0.0, np.log(0.5), -1.0, -3.0])
    nets = GaussianNets(jnp.zeros(4), log_std, ActionDist(4, None, (-2.0, 0.0)))
    n = 3
    batch = ppo.Batch(obs=jnp.zeros((n, 1)), action=jnp.zeros((n, 4)),
                      log_prob=jnp.zeros(n), advantage=jnp.zeros(n),
                      return_total=jnp.zeros(n), return_sparse=jnp.zeros(n),
                      value_total=jnp.zeros(n), value_sparse=jnp.zeros(n))
    used = [1.0, 0.5, np.exp(-1.0), np.exp(-2.0)]  # the last clamped at -2
    ent = sum(0.5 * np.log(2 * np.pi * np.e * s**2) for s in used)
    losses = {}
    for reduction in ("sum", "mean"):
        cfg = PPOConfig(entropy_coef=0.1, entropy_reduction=reduction, normalize_advantages=False)
        loss, m = ppo.ppo_loss({"scale": 1.0}, nets, batch, cfg, PPOHyper.of(cfg))
        np.testing.assert_allclose(m["entropy"], ent, rtol=1e-5)
        for d in range(4):
            np.testing.assert_allclose(m[f"policy/std_{d}"], used[d], rtol=1e-5)
        losses[reduction] = loss - (m["loss/policy"] + 0.5 * (m["loss/value"]
                                                              + m["loss/value_sparse"]))
    np.testing.assert_allclose(losses["sum"], -0.1 * ent, rtol=1e-5)
    np.testing.assert_allclose(losses["mean"], -0.1 * ent / 4, rtol=1e-5)
    # discrete heads: always the sum over heads, and no std metrics
    disc = FixedNets(jnp.zeros((n, 1, 2)), jnp.zeros(n), jnp.zeros(n))
    discrete = batch.replace(action=jnp.zeros((n, 1), jnp.int32))
    for reduction in ("sum", "mean"):
        cfg = PPOConfig(entropy_reduction=reduction, normalize_advantages=False)
        _, m = ppo.ppo_loss({"scale": 1.0}, disc, discrete, cfg, PPOHyper.of(cfg))
        np.testing.assert_allclose(m["entropy"], np.log(2.0), rtol=1e-5)
        assert not any(k.startswith("policy/std") for k in m)


def test_entropy_reduction_is_validated():
    import pytest

    from pair_jax import presets
    from pair_jax.config import ConfigError, replace

    cfg = presets.preset("push", "cpu")
    with pytest.raises(ConfigError, match="ppo.entropy_reduction"):
        replace(cfg, **{"ppo.entropy_reduction": "max"}).validate()


def test_gaussian_log_prob_and_entropy():
    d = ActionDist(2, None)
    mean, log_std = jnp.array([0.1, -0.2]), jnp.array([0.0, np.log(2.0)])
    a = jnp.array([0.5, 1.0])
    want = sum(
        -0.5 * ((x - m) / s) ** 2 - np.log(s) - 0.5 * np.log(2 * np.pi)
        for x, m, s in zip([0.5, 1.0], [0.1, -0.2], [1.0, 2.0])
    )
    np.testing.assert_allclose(d.log_prob((mean, log_std), a), want, rtol=1e-6)
    np.testing.assert_allclose(d.entropy((mean, log_std)),
                               sum(0.5 * np.log(2 * np.pi * np.e * s**2) for s in [1.0, 2.0]), rtol=1e-6)
    np.testing.assert_allclose(d.to_env_action(jnp.array([2.0, -0.3])), [1.0, -0.3], rtol=1e-6)


def test_gaussian_log_std_bounds_clamp_every_use():
    """The authors' MLP policy clamps its log-std (torch.clamp(-5, 0)): sampling, log-prob
    and entropy see the clamped value, and the entropy bonus cannot push it further."""
    bounded, free = ActionDist(2, None, (-2.0, -1.0)), ActionDist(2, None)
    mean, log_std = jnp.zeros(2), jnp.array([0.5, -3.0])  # above the max, below the min
    clamped = jnp.array([-1.0, -2.0])
    a = jnp.array([0.3, -0.1])
    np.testing.assert_allclose(bounded.log_prob((mean, log_std), a),
                               free.log_prob((mean, clamped), a), rtol=1e-6)
    np.testing.assert_allclose(bounded.entropy((mean, log_std)),
                               free.entropy((mean, clamped)), rtol=1e-6)
    rng = jax.random.PRNGKey(0)
    np.testing.assert_allclose(bounded.sample((mean, log_std), rng),
                               free.sample((mean, clamped), rng), rtol=1e-6)
    grad = jax.grad(lambda ls: bounded.entropy((mean, ls)))(log_std)
    np.testing.assert_array_equal(grad, [0.0, 0.0])  # outside the bounds: no gradient
    inside = jax.grad(lambda ls: bounded.entropy((mean, ls)))(jnp.array([-1.5, -1.5]))
    np.testing.assert_array_equal(inside, [1.0, 1.0])


def test_log_std_bounds_reach_the_networks_and_are_validated():
    import pytest

    from pair_jax.config import ConfigError

    nets = make_networks(NetworkConfig(log_std_bounds=(-8.4, -3.4)), 3, None)
    assert nets.dist.log_std_bounds == (-8.4, -3.4)
    for bad in [(-1.0, -2.0), (0.0, 0.0)]:
        with pytest.raises(ConfigError, match="network.log_std_bounds"):
            NetworkConfig(log_std_bounds=bad).validate()


def test_categorical_bins_to_env_actions():
    d = ActionDist(2, 3)
    np.testing.assert_array_equal(d.to_env_action(jnp.array([0, 2])), [-1.0, 1.0])
    np.testing.assert_array_equal(d.to_env_action(jnp.array([1, 1])), [0.0, 0.0])
    np.testing.assert_allclose(ActionDist(1, 21).to_env_action(jnp.array([15])), [0.5], atol=1e-6)


def test_update_lowers_loss_and_leaves_obs_stats():
    nets = make_networks(NetworkConfig(policy_hidden=(16,), value_hidden=(16,)), 2, 3)
    params = nets.init(jax.random.PRNGKey(0), 4)
    rng = np.random.default_rng(0)
    n = 64
    batch = ppo.Batch(
        obs=jnp.asarray(rng.normal(size=(n, 4)), jnp.float32),
        action=jnp.asarray(rng.integers(0, 3, (n, 2)), jnp.int32),
        log_prob=jnp.full((n,), np.log(1 / 9), jnp.float32),
        advantage=jnp.asarray(rng.normal(size=n), jnp.float32),
        return_total=jnp.ones(n), return_sparse=jnp.ones(n),
        value_total=jnp.zeros(n), value_sparse=jnp.zeros(n),
    )
    cfg = PPOConfig(num_minibatches=4, num_epochs=4, learning_rate=1e-2)
    hp = PPOHyper.of(cfg)
    opt = ppo.make_optimizer(cfg, hp)
    loss0, _ = ppo.ppo_loss(params, nets, batch, cfg, hp)
    new, _, metrics = jax.jit(
        lambda p, s: ppo.update(p, s, batch, jax.random.PRNGKey(1), nets, opt, cfg, hp))(
        params, opt.init(ppo.trainable(params)))
    loss1, _ = ppo.ppo_loss(new, nets, batch, cfg, hp)
    assert float(loss1) < float(loss0)
    assert metrics["grad_norm"].shape == ()
    jax.tree_util.tree_map(np.testing.assert_array_equal, new["obs_stats"], params["obs_stats"])


def test_advantages_standardised_over_the_batch_not_the_minibatch():
    """The authors normalise per batch: a minibatch of uniformly good advantages stays
    positive (per minibatch it would be centred to 0)."""
    batch = ppo.Batch(
        obs=jnp.zeros((4, 1)), action=jnp.zeros((4, 1), jnp.int32), log_prob=jnp.zeros(4),
        advantage=jnp.array([1.0, 1.0, 3.0, 3.0]),
        return_total=jnp.zeros(4), return_sparse=jnp.zeros(4),
        value_total=jnp.zeros(4), value_sparse=jnp.zeros(4),
    )
    np.testing.assert_allclose(ppo.normalize_batch_advantages(batch).advantage,
                               [-1.0, -1.0, 1.0, 1.0], rtol=1e-6)
    # the loss leaves batch-normalised advantages alone (scope "batch"), so a minibatch
    # of two equal advantages is not centred to zero
    nets = make_networks(NetworkConfig(policy_hidden=(4,), value_hidden=(4,)), 1, 3)
    params = nets.init(jax.random.PRNGKey(0), 1)
    own = nets.dist.log_prob(nets.policy_out(params, batch.obs), batch.action)  # ratio 1
    mb = jax.tree_util.tree_map(lambda x: x[2:], ppo.normalize_batch_advantages(
        batch.replace(log_prob=own)))
    def loss(cfg):
        return ppo.ppo_loss(params, nets, mb, cfg, PPOHyper.of(cfg))

    scoped = loss(PPOConfig())[1]["loss/policy"]
    raw = loss(PPOConfig(normalize_advantages=False))[1]["loss/policy"]
    per_mb = loss(PPOConfig(advantage_norm_scope="minibatch"))
    np.testing.assert_allclose(scoped, raw, rtol=1e-6)
    assert float(scoped) < -0.5 and abs(float(per_mb[1]["loss/policy"])) < 1e-6

