"""PPO: GAE with termination vs truncation, the clipped losses, and the update.

All functions are pure; shapes in docstrings use ``T`` (time) and ``B`` (envs).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from pair_jax.blocks import intrinsic
from pair_jax.blocks.rollout import Transition
from pair_jax.blocks.sharding import constrain
from pair_jax.config import PPOConfig
from pair_jax.hyper import PPOHyper
from pair_jax.nets.networks import Networks


def gae(rewards, values, next_values, terminations, dones, gamma: float, lam: float):
    """Generalised advantage estimation over a time-major batch.

    Args:
      rewards: ``[T, B]`` reward of each transition.
      values: ``[T, B]`` V(s_t).
      next_values: ``[T, B]`` V(s_{t+1}) of the true next state (before any reset).
      terminations: ``[T, B]`` 1 where s_{t+1} is terminal (success, or an env's
        failure end: ``done * (1 - truncation)``): no bootstrap.
      dones: ``[T, B]`` 1 where the episode ended at t (termination or truncation):
        the advantage recursion is cut there. A truncated step still bootstraps
        from ``next_values``.
      gamma, lam: discount and GAE lambda.

    Returns:
      ``(advantages, returns)``, each ``[T, B]``; returns = advantages + values.
    """
    deltas = rewards + gamma * (1.0 - terminations) * next_values - values

    def backward(carry, xs):
        delta, done = xs
        adv = delta + gamma * lam * (1.0 - done) * carry
        return adv, adv

    _, adv = jax.lax.scan(
        backward, jnp.zeros_like(rewards[0]), (deltas, dones), reverse=True
    )
    return adv, adv + values


@struct.dataclass
class Batch:
    """One PPO batch, flattened or ``[T, B]``-shaped."""

    obs: jax.Array
    action: jax.Array
    log_prob: jax.Array
    advantage: jax.Array
    return_total: jax.Array
    return_sparse: jax.Array
    value_total: jax.Array
    value_sparse: jax.Array

    def with_normalized_advantages(self) -> "Batch":
        """The batch with its advantages standardised over the whole batch (a batch that
        joins other data to a PPO batch, like ``sil.JointBatch``, has this method too)."""
        adv = self.advantage
        return self.replace(advantage=(adv - adv.mean()) / (adv.std() + 1e-8))


def ppo_batch(nets: Networks, params, tr: Transition, cfg: PPOConfig,
              hp: PPOHyper, intrinsic_on: bool = True) -> tuple[Batch, dict]:
    """GAE targets for both value heads, with the intrinsic reward on the total head.

    ``tr`` is ``[T, B]``; values are those of the current parameters (the ones
    that collected ``tr``). The intrinsic reward is ``intrinsic.value_difference`` of
    the sparse head, scaled by ``hp.intrinsic_alpha`` (0 with ``intrinsic_on`` off: an
    algorithm without it). ``hp``: the numbers (``PPOHyper``). Returns a flat
    ``Batch`` and reward metrics.
    """
    v_total, v_sparse = nets.values(params, tr.obs)
    nv_total, nv_sparse = nets.values(params, tr.next_obs)
    r_int = intrinsic.value_difference(
        v_sparse, nv_sparse, hp.intrinsic_alpha if intrinsic_on else 0.0,
        tr.done if cfg.intrinsic_zero_at_episode_end else None,
    )
    terminal = tr.done * (1.0 - tr.truncation)  # success, or an env's failure end
    adv, ret_total = gae(
        tr.reward + r_int, v_total, nv_total, terminal, tr.done, hp.gamma, hp.gae_lambda
    )
    _, ret_sparse = gae(
        tr.reward, v_sparse, nv_sparse, terminal, tr.done, hp.gamma, hp.gae_lambda
    )
    batch = Batch(
        obs=tr.obs,
        action=tr.action,
        log_prob=tr.log_prob,
        advantage=adv,
        return_total=ret_total,
        return_sparse=ret_sparse,
        value_total=v_total,
        value_sparse=v_sparse,
    )
    flat = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), batch)
    return flat, {"reward/env": tr.reward.mean(), "reward/intrinsic": r_int.mean(),
                  "value/sparse": v_sparse.mean()}


def ppo_loss(params, nets: Networks, batch: Batch, cfg: PPOConfig, hp: PPOHyper):
    """Clipped surrogate + clipped value losses (both heads) - entropy bonus.

    Args:
      batch: a minibatch of ``[N]`` transitions.
      hp: the numbers (``PPOHyper``).

    Returns:
      ``(loss, metrics)``.
    """
    if cfg.fuse_policy_value:
        out, (v_total, v_sparse) = nets.policy_and_values(params, batch.obs)
    else:
        out = nets.policy_out(params, batch.obs)
        v_total, v_sparse = nets.values(params, batch.obs)
    log_prob = nets.dist.log_prob(out, batch.action)
    entropy = nets.dist.entropy(out)
    adv = batch.advantage
    if cfg.normalize_advantages and cfg.advantage_norm_scope == "minibatch":
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    ratio = jnp.exp(log_prob - batch.log_prob)
    surrogate = jnp.minimum(
        ratio * adv, jnp.clip(ratio, 1.0 - hp.clip_eps, 1.0 + hp.clip_eps) * adv
    )
    policy_loss = -surrogate.mean()

    value_loss = value_loss_fn(v_total, batch.value_total, batch.return_total, hp.value_clip_eps)
    sparse_loss = value_loss_fn(
        v_sparse, batch.value_sparse, batch.return_sparse, hp.value_clip_eps
    )
    entropy_mean = entropy.mean()
    loss = (
        policy_loss
        + hp.value_coef * (value_loss + sparse_loss)
        - hp.entropy_coef * bonus_entropy(nets.dist, entropy_mean, cfg.entropy_reduction)
    )
    metrics = {
        "loss/total": loss,
        "loss/policy": policy_loss,
        "loss/value": value_loss,
        "loss/value_sparse": sparse_loss,
        "entropy": entropy_mean,
        "approx_kl": ((ratio - 1.0) - jnp.log(ratio)).mean(),
        "clip_frac": (jnp.abs(ratio - 1.0) > hp.clip_eps).mean(),
        **policy_std_metrics(nets.dist, out),
    }
    return loss, metrics


def bonus_entropy(dist, entropy, reduction: str) -> jax.Array:
    """The entropy the bonus weighs: ``entropy`` (summed over action dimensions) as it is,
    or, with ``reduction="mean"`` and a Gaussian policy, divided by the action dimensions
    (the authors' mean over batch and dimensions)."""
    if reduction == "mean" and dist.bins is None:
        return entropy / dist.action_size
    return entropy


def policy_std_metrics(dist, out) -> dict[str, jax.Array]:
    """A Gaussian policy's standard deviation per action dimension, as used (clamped),
    averaged over the minibatch: ``policy/std_<d>``; none for a discrete policy."""
    if dist.bins is not None:
        return {}
    std = jnp.exp(dist.gaussian(out)[1]).reshape(-1, dist.action_size).mean(axis=0)
    return {f"policy/std_{d}": std[d] for d in range(dist.action_size)}


def value_loss_fn(value, old_value, target, clip_eps):
    """0.5 * max((v - R)^2, (v_clipped - R)^2) averaged; no clipping if clip_eps <= 0."""
    unclipped = (value - target) ** 2
    clipped = old_value + jnp.clip(value - old_value, -clip_eps, clip_eps)
    loss = jnp.where(clip_eps > 0, jnp.maximum(unclipped, (clipped - target) ** 2), unclipped)
    return 0.5 * loss.mean()


def make_optimizer(cfg: PPOConfig, hp: PPOHyper) -> optax.GradientTransformation:
    """Adam after global-norm clipping (not element-wise ``optax.clip``); with
    ``cfg.flatten_adam`` on all parameters raveled into one vector (``optax.flatten``).
    ``hp``: the numbers; the state's structure does not depend on them, so a step builds
    the optimiser of its lane's numbers on the state ``init`` made."""
    opt = optax.chain(
        optax.clip_by_global_norm(hp.max_grad_norm),
        optax.adam(hp.learning_rate, eps=hp.adam_eps),
    )
    return optax.flatten(opt) if cfg.flatten_adam else opt


def normalize_batch_advantages(batch):
    """``batch`` with its advantages standardised over the whole batch: its own
    ``with_normalized_advantages`` (``Batch``'s, or ``sil.JointBatch``'s on its PPO part)."""
    return batch.with_normalized_advantages()


def update(params, opt_state, batch: Batch, rng, nets: Networks, optimizer, cfg: PPOConfig,
           hp: PPOHyper, loss_fn=ppo_loss):
    """``num_epochs`` x ``num_minibatches`` gradient steps on one batch.

    With ``normalize_advantages`` and ``advantage_norm_scope="batch"`` the advantages
    are standardised once over the whole batch (the authors'), else per minibatch in
    ``ppo_loss``.

    ``batch`` is a ``Batch`` or another struct with ``obs`` and
    ``with_normalized_advantages`` (``sil.JointBatch``); its leaves are ``[N, ...]`` with
    ``N`` divisible by ``num_minibatches``.
    ``hp``: the numbers (``PPOHyper``); ``loss_fn(params, nets, minibatch, cfg, hp) ->
    (loss, metrics)``.
    Returns ``(params, opt_state, metrics)`` with metrics averaged over all steps.
    """
    if cfg.normalize_advantages and cfg.advantage_norm_scope == "batch":
        batch = normalize_batch_advantages(batch)
    n = batch.obs.shape[0]
    mb = n // cfg.num_minibatches

    def sgd_step(carry, minibatch):
        params, opt_state = carry
        params, opt_state, metrics = gradient_step(
            params, opt_state, lambda p: loss_fn(p, nets, minibatch, cfg, hp), optimizer
        )
        return (params, opt_state), metrics

    def minibatch_step(carry, index):  # ppo.minibatch_gather == "minibatch"
        minibatch = constrain(jax.tree_util.tree_map(lambda x: x[index], batch))
        return sgd_step(carry, minibatch)

    def epoch(carry, key):
        perm = jax.random.permutation(key, n)
        if cfg.minibatch_gather == "minibatch":
            return jax.lax.scan(minibatch_step, carry, perm.reshape(cfg.num_minibatches, mb))
        shuffled = jax.tree_util.tree_map(
            lambda x: x[perm].reshape((cfg.num_minibatches, mb) + x.shape[1:]), batch
        )
        # each minibatch split over the devices (pair_jax.blocks.sharding); the loss means, and
        # so the gradients, are over the whole minibatch
        shuffled = constrain(shuffled, axis=1)
        return jax.lax.scan(sgd_step, carry, shuffled)

    (params, opt_state), metrics = jax.lax.scan(
        epoch, (params, opt_state), jax.random.split(rng, cfg.num_epochs)
    )
    return params, opt_state, jax.tree_util.tree_map(jnp.mean, metrics)


def trainable(params: dict[str, Any]) -> dict[str, Any]:
    """The learned part of ``params`` (everything but the observation statistics)."""
    return {k: v for k, v in params.items() if k != "obs_stats"}


def gradient_step(params, opt_state, loss_fn, optimizer):
    """One optimiser step on ``loss_fn(params) -> (loss, metrics)``.

    Only ``trainable(params)`` is differentiated and updated; ``opt_state`` belongs
    to that subset. Returns ``(params, opt_state, metrics)`` with ``grad_norm``.
    """
    learned = trainable(params)
    rest = {k: v for k, v in params.items() if k not in learned}
    grads, metrics = jax.grad(lambda p: loss_fn({**p, **rest}), has_aux=True)(learned)
    updates, opt_state = optimizer.update(grads, opt_state, learned)
    learned = optax.apply_updates(learned, updates)
    return {**learned, **rest}, opt_state, {**metrics, "grad_norm": optax.tree.norm(grads)}
