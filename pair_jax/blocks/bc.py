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

from typing import Any, Callable

import optax

from pair_jax.blocks.episodes import EpisodeStore, store_valid_steps
from pair_jax.blocks.ppo import gae
from pair_jax.config import BCConfig
from pair_jax.hyper import BCHyper
from pair_jax.nets.networks import Networks


def episode_gae(
    rewards: jax.Array,
    values: jax.Array,
    mask: jax.Array,
    bootstrap: jax.Array,
    gamma: float,
    lam: float,
) -> tuple[jax.Array, jax.Array]:
    """GAE on stored episodes ``[C, L]``, by ``pair_jax.blocks.ppo.gae`` (time-major).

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
    advantages: jax.Array, beta: float, weight_clip: float | None = None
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
    ent_coef: float = 0.01,
    log_prob_floor: float | None = -14.0,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Advantage-weighted BC loss over a batch of transitions.

    Args:
      log_prob: ``log pi(a|s,g)`` of the stored actions, ``[N]`` (any shape).
      entropy: policy entropy at the same states, same shape.
      weights: ``bc_weights`` of the same transitions, same shape.
      mask: bool/0-1 validity, same shape; the means run over valid entries.
      ent_coef: entropy bonus coefficient.
      log_prob_floor: ``log_prob`` is floored here before weighting (None: no floor).

    Returns:
      ``(loss, metrics)``: scalar loss and a dict of scalars (``bc_loss``,
      ``bc_nll``, ``bc_entropy``, ``bc_weight_mean``, ``bc_weight_max``,
      ``bc_floored_frac``, ``bc_num_valid``).
    """
    m = mask.astype(jnp.float32)
    n = jnp.maximum(jnp.sum(m), 1.0)
    weights = jax.lax.stop_gradient(weights)
    floor = -jnp.inf if log_prob_floor is None else log_prob_floor
    floored = jnp.maximum(log_prob, floor)
    nll = -jnp.sum(m * weights * floored) / n
    ent = jnp.sum(m * entropy) / n
    loss = nll - ent_coef * ent
    metrics = {
        "bc_loss": loss,
        "bc_nll": nll,
        "bc_entropy": ent,
        "bc_weight_mean": jnp.sum(m * weights) / n,
        "bc_weight_max": jnp.max(jnp.where(m > 0, weights, -jnp.inf)),
        "bc_floored_frac": jnp.sum(m * (log_prob < floor)) / n,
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


# ------------------------------------------------------------- the offline phase
InputFn = Callable[[jax.Array], Any]
"""flat dataset step indices ``[m]`` -> the policy's input for those steps"""

_VALUE_CHUNK = 65536
"""observations per critic call when valuing a whole dataset (bounds memory)"""

_BC_STEP_METRICS = ("loss/bc", "bc/nll", "bc/entropy", "bc/grad_norm", "bc/floored_frac")
"""what ``bc_step`` reports (averaged over the offline phase)"""


# ----------------------------------------------------------------- offline phase
def dataset_values(nets: Networks, params, obs: jax.Array) -> jax.Array:
    """Sparse-head values ``V_s`` of a whole store's observations ``[C, L, O] -> [C, L]``,
    a bounded number of observations at a time."""
    per_call = max(1, min(obs.shape[0], _VALUE_CHUNK // obs.shape[1]))
    return jax.lax.map(lambda o: nets.values(params, o)[1], obs, batch_size=per_call)


def dataset_weights(nets: Networks, params, demos: EpisodeStore, cfg: BCConfig, gamma: float,
                    lam: float, weighted: bool, hp: BCHyper) -> jax.Array:
    """Per-step BC weights ``[C, L]``: ``exp((R - V_s) / beta)`` (GAE advantage of the
    frozen critic on each demonstration), or 1 for plain BC; 0 on invalid steps
    (``hp``: the numbers)."""
    valid = store_valid_steps(demos)
    if not weighted:
        return valid.astype(jnp.float32)
    values = dataset_values(nets, params, demos.data.obs)
    adv, _ = episode_gae(demos.data.reward, values, valid,
                            jnp.zeros((demos.capacity,), jnp.float32), gamma, lam)
    return jnp.where(valid, bc_weights(adv, hp.beta, hp.weight_clip), 0.0)


def make_bc_optimizer(cfg: BCConfig, hp: BCHyper) -> optax.GradientTransformation:
    """The offline phase's Adam (after global-norm clipping unless ``max_grad_norm`` is
    None), over policy parameters; ``hp``: the numbers."""
    adam = optax.adam(hp.learning_rate, eps=cfg.adam_eps)
    if hp.max_grad_norm is None:
        return optax.chain(optax.identity(), adam)  # the same state structure either way
    return optax.chain(optax.clip_by_global_norm(hp.max_grad_norm), adam)


def bc_step(nets: Networks, optimizer, params, opt_state, obs, action, weight, mask,
            hp: BCHyper):
    """One BC gradient step on a minibatch ``[m, ...]``; only ``params['policy']`` moves.

    Returns ``(params, opt_state, metrics)``.
    """

    def loss_fn(policy):
        out = nets.policy_out({**params, "policy": policy}, obs)
        log_prob = nets.dist.log_prob(out, action)
        entropy = nets.dist.entropy(out)
        return bc_loss(log_prob, entropy, weight, mask, hp.ent_coef, hp.log_prob_floor)

    grads, m = jax.grad(loss_fn, has_aux=True)(params["policy"])
    updates, opt_state = optimizer.update(grads, opt_state, params["policy"])
    policy = optax.apply_updates(params["policy"], updates)
    metrics = {"loss/bc": m["bc_loss"], "bc/nll": m["bc_nll"], "bc/entropy": m["bc_entropy"],
               "bc/grad_norm": optax.tree.norm(grads), "bc/floored_frac": m["bc_floored_frac"]}
    assert tuple(metrics) == _BC_STEP_METRICS
    return {**params, "policy": policy}, opt_state, metrics


def offline_bc(nets: Networks, optimizer, params, opt_state, demos: EpisodeStore,
               rng: jax.Array, cfg: BCConfig, gamma: float, lam: float, weighted: bool,
               hp: BCHyper, inputs: InputFn | None = None):
    """``cfg.epochs`` epochs of (advantage-weighted) BC over the dataset's valid steps.

    Each epoch visits the valid transitions in a fresh random order in minibatches of
    ``cfg.batch_size`` (the last one partial, masked); the number of minibatches
    follows the dataset's size (a ``fori_loop`` with a traced trip count), so an
    empty or small dataset costs no empty optimiser steps; ``cfg.unroll`` steps make one
    trip of it (the last ``steps % unroll`` a loop of their own). ``inputs`` gives the
    policy's input of flat step indices (default: the stored observations; phasic
    DT passes its contexts). ``hp``: the numbers.

    Returns ``(params, opt_state, metrics)``, metrics averaged over all steps.
    """
    m = cfg.batch_size
    weights = dataset_weights(nets, params, demos, cfg, gamma, lam, weighted, hp).reshape(-1)
    valid = store_valid_steps(demos).reshape(-1)
    obs = demos.data.obs.reshape((-1,) + demos.data.obs.shape[2:])
    action = demos.data.action.reshape((-1,) + demos.data.action.shape[2:])
    size = valid.shape[0]
    padded = -(-size // m) * m
    zero = {k: jnp.zeros((), jnp.float32) for k in _BC_STEP_METRICS}

    def epoch(carry, key):
        order, count = shuffled_valid_indices(key, valid)
        order = jnp.pad(order, (0, padded - size))

        def step(k, c):
            params, opt_state, sums = c
            idx = jax.lax.dynamic_slice(order, (k * m,), (m,))
            mask = k * m + jnp.arange(m) < count
            x = obs[idx] if inputs is None else inputs(idx)
            params, opt_state, met = bc_step(nets, optimizer, params, opt_state, x,
                                             action[idx], weights[idx], mask, hp)
            return params, opt_state, jax.tree.map(jnp.add, sums, met)

        def trip(j, c):  # steps j*u ... j*u + u - 1, one after the other
            for i in range(u):
                c = step(j * u + i, c)
            return c

        steps, u = (count + m - 1) // m, cfg.unroll
        if u == 1:
            params, opt_state, sums = jax.lax.fori_loop(0, steps, step, (*carry, zero))
        else:  # whole trips, then what is left (fewer than u steps) one at a time
            c = jax.lax.fori_loop(0, steps // u, trip, (*carry, zero))
            params, opt_state, sums = jax.lax.fori_loop(steps // u * u, steps, step, c)
        return (params, opt_state), (sums, steps)

    (params, opt_state), (sums, steps) = jax.lax.scan(
        epoch, (params, opt_state), jax.random.split(rng, cfg.epochs)
    )
    total = jnp.maximum(jnp.sum(steps), 1).astype(jnp.float32)
    metrics = jax.tree.map(lambda s: jnp.sum(s) / total, sums)
    n_valid = jnp.maximum(jnp.sum(valid), 1)
    metrics.update({
        "bc/steps": jnp.sum(steps),
        "bc/weight_mean": jnp.sum(weights) / n_valid,
        "bc/weight_max": jnp.max(jnp.where(valid, weights, 0.0)),
    })
    return params, opt_state, metrics
