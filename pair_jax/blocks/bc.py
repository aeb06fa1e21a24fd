"""Advantage-weighted behaviour cloning of the offline phase (paper Sec. 4.3).

``loss = -mean_valid(w * max(log pi(a|s,g), floor)) - ent_coef * mean_valid(entropy)``
with ``w = exp((R - V) / beta)`` (optionally clipped above), ``R - V`` the GAE(lambda)
advantage on the demonstration episode computed with the critic frozen as it stood
after the online phase (Appendix B.3). The loss takes log-probabilities and
entropies as arrays, so it does not depend on the network.

Demonstrations carry the sparse env reward, so ``values`` here should come from the
sparse-reward head ``V_s``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from pair_jax.ppo import gae

def episode_gae(
    rewards: jax.Array,
    values: jax.Array,
    mask: jax.Array,
    bootstrap: jax.Array,
    gamma: float | jax.Array,
    lam: float | jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """GAE on stored episodes ``[C, L]``, by ``pair_jax.ppo.gae`` (time-major).

    Each episode's steps are ``t < length`` (``mask``); it terminates at its last
    step if the reward there is positive (success ends an episode) and is truncated
    otherwise, bootstrapping from ``bootstrap``. Padding steps get advantage 0.

    Args:
      rewards: ``[C, L]`` sparse rewards.
      values: ``[C, L]`` ``V(s_t, g)`` of the stored observations.
      mask: ``[C, L]`` bool validity.
      bootstrap: ``[C]`` value of the state after the last step (used only for
        episodes that did not succeed; pass zeros for demonstrations).
      gamma, lam: discount and GAE lambda.

    Returns:
      ``(advantages [C, L], returns [C, L])``, zero on padding steps.
    """
    mask = mask.astype(bool)
    max_length = mask.shape[1]
    length = jnp.sum(mask, axis=1)
    last = jnp.arange(max_length)[None, :] == (length - 1)[:, None]
    rewards = jnp.where(mask, rewards, 0.0).astype(jnp.float32)
    values = jnp.where(mask, values, 0.0).astype(jnp.float32)
    shifted = jnp.concatenate([values[:, 1:], jnp.zeros_like(values[:, :1])], axis=1)
    next_values = jnp.where(last, bootstrap[:, None], shifted)
    terminations = (last & (rewards > 0)) | ~mask
    dones = last | ~mask

    def time_major(x):  # [C, L] -> [T = L, B = C]
        return x.astype(jnp.float32).T

    adv, ret = gae(
        time_major(rewards),
        time_major(values),
        time_major(next_values),
        time_major(terminations),
        time_major(dones),
        gamma,
        lam,
    )
    return jnp.where(mask, adv.T, 0.0), jnp.where(mask, ret.T, 0.0)


def bc_weights(
    advantages: jax.Array, beta: float | jax.Array, weight_clip: float | None = None
) -> jax.Array:
    """``w = exp(advantages / beta)``, clipped above at ``weight_clip`` if given (any shape).

    ``advantages`` is ``R - V``; no gradient flows through the weight.
    """
    w = jnp.exp(jax.lax.stop_gradient(advantages) / beta)
    if weight_clip is not None:
        w = jnp.minimum(w, weight_clip)
    return w


def bc_loss(
    log_prob: jax.Array,
    entropy: jax.Array,
    weights: jax.Array,
    mask: jax.Array,
    ent_coef: float | jax.Array = 0.01,
    log_prob_floor: float = -14.0,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Advantage-weighted BC loss over a batch of transitions.

    Args:
      log_prob: ``log pi(a|s,g)`` of the stored actions, ``[N]`` (any shape).
      entropy: policy entropy at the same states, same shape.
      weights: ``bc_weights`` of the same transitions, same shape.
      mask: bool/0-1 validity, same shape; the means run over valid entries.
      ent_coef: entropy bonus coefficient.
      log_prob_floor: ``log_prob`` is floored here before weighting.

    Returns:
      ``(loss, metrics)``: scalar loss and a dict of scalars (``bc_loss``,
      ``bc_nll``, ``bc_entropy``, ``bc_weight_mean``, ``bc_weight_max``,
      ``bc_floored_frac``, ``bc_num_valid``).
    """
    m = mask.astype(jnp.float32)
    n = jnp.maximum(jnp.sum(m), 1.0)
    weights = jax.lax.stop_gradient(weights)
    floored = jnp.maximum(log_prob, log_prob_floor)
    nll = -jnp.sum(m * weights * floored) / n
    ent = jnp.sum(m * entropy) / n
    loss = nll - ent_coef * ent
    metrics = {
        "bc_loss": loss,
        "bc_nll": nll,
        "bc_entropy": ent,
        "bc_weight_mean": jnp.sum(m * weights) / n,
        "bc_weight_max": jnp.max(jnp.where(m > 0, weights, -jnp.inf)),
        "bc_floored_frac": jnp.sum(m * (log_prob < log_prob_floor)) / n,
        "bc_num_valid": jnp.sum(m),
    }
    return loss, metrics


def shuffled_valid_indices(rng: jax.Array, valid: jax.Array) -> tuple[jax.Array, jax.Array]:
    """One epoch's order over flattened transitions, with static shapes.

    Args:
      rng: PRNG key.
      valid: ``[M]`` bool (e.g. ``store_valid_steps(store).reshape(-1)``).

    Returns:
      ``(order [M] int32, num_valid [])``: the valid indices in random order, then
      the invalid ones. Minibatch ``k`` of size ``m`` is ``order[k*m:(k+1)*m]`` with
      mask ``position < num_valid``; skip batches whose mask is all False (an
      optimiser step on a zero gradient still moves Adam's moments).
    """
    keys = jax.random.uniform(rng, valid.shape)
    keys = jnp.where(valid, keys, 2.0)  # invalid last
    return jnp.argsort(keys).astype(jnp.int32), jnp.sum(valid.astype(jnp.int32))
