"""Phasic AWAC (paper Sec. 6.1 and Appendix B.2.1): AWAC updates online and offline.

AWAC (Nair et al., 2020) trains an actor ``pi(a|s,g)`` and twin critics
``Q_1, Q_2(s, a, g)`` with Polyak-averaged targets:

- critics: ``0.5 sum_j (Q_j(s, a) - y)^2``, ``y = r + gamma (1 - term)
  E_{a' ~ pi(s')} min_j Q'_j(s', a')`` (no bootstrap on success, bootstrap on a
  time-limit end);
- actor: ``-mean(w * log pi(a|s))`` with ``w = exp(A / lambda)``, ``A = min_j
  Q_j(s, a) - E_{a' ~ pi(s)} min_j Q_j(s, a')``; by default the weights are a
  softmax over the minibatch times its size, as the reference implementation does
  (``pair.awac.normalize_weights``);
- targets: ``Q' <- tau Q + (1 - tau) Q'`` after every step.

``E_pi`` is exact for a categorical policy whose joint actions can be enumerated
(Push: 3 x 3 = 9), else a mean over ``pair.awac.num_action_samples`` samples.
Critics read the env action in ``[-1, 1]`` (bins mapped as the env maps them)
next to the normalised observation.

The phase loop around these updates (online rounds on a replay buffer, offline steps
on the dataset) is ``pair_jax.trainers.awac``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from pair_jax.blocks.replay import TransitionBatch
from pair_jax.config import AWACConfig
from pair_jax.hyper import AWACHyper
from pair_jax.nets.q import AWACNetworks


STEP_METRICS = ("loss/awac_critic", "loss/awac_actor", "awac/nll", "awac/q", "awac/target",
                "awac/advantage", "awac/weight_max", "awac/actor_grad_norm",
                "awac/critic_grad_norm")
"""what ``awac_update`` reports"""


def make_optimizers(cfg: AWACConfig, hp: AWACHyper) -> dict:
    """``{'actor', 'critic'}``: Adam after global-norm clipping, at the learning rates of
    ``hp``."""
    return {name: optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(lr))
            for name, lr in (("actor", hp.actor_lr), ("critic", hp.critic_lr))}


# --------------------------------------------------------------------- update
def awac_update(model: AWACNetworks, optimizers, params, opt_state, batch: TransitionBatch,
                rng: jax.Array, cfg: AWACConfig, gamma: float, hp: AWACHyper):
    """One AWAC step (critics, actor, Polyak targets) on a minibatch ``[N]``.

    ``optimizers`` and ``opt_state`` are ``{'actor', 'critic'}``; losses are means
    over ``batch.mask``; ``hp``: the numbers. Returns ``(params, opt_state,
    metrics)``.
    """
    k_next, k_v = jax.random.split(rng)
    mask = batch.mask.astype(jnp.float32)
    n = jnp.maximum(jnp.sum(mask), 1.0)
    obs_n = model.norm(params, batch.obs)
    next_n = model.norm(params, batch.next_obs)
    nets = model.nets  # the actor through Networks: normalised, and tokenised for tokens

    next_out = nets.policy_out(params, batch.next_obs)
    v_next = model.expected_q(params["q_target"], next_n, next_out, k_next)
    target = jax.lax.stop_gradient(
        batch.reward + gamma * (1.0 - batch.terminal.astype(jnp.float32)) * v_next)

    def critic_loss(q_params):
        q = model.q_values(q_params, obs_n, batch.action)  # [2, N]
        return 0.5 * jnp.sum(mask * jnp.sum((q - target) ** 2, axis=0)) / n, q

    out = nets.policy_out(params, batch.obs)
    q_data = model.q_values(params["q"], obs_n, batch.action).min(axis=0)
    v = model.expected_q(params["q"], obs_n, jax.lax.stop_gradient(out), k_v)
    adv = q_data - v
    if cfg.normalize_weights:
        logits = jnp.where(batch.mask, adv / hp.temperature, -1e30)
        weights = jax.nn.softmax(logits) * n
    else:
        weights = jnp.exp(adv / hp.temperature)
    if hp.weight_clip is not None:
        weights = jnp.minimum(weights, hp.weight_clip)
    weights = jax.lax.stop_gradient(jnp.where(batch.mask, weights, 0.0))

    def actor_loss(policy_params):
        log_prob = model.dist.log_prob(nets.policy_out({**params, "policy": policy_params},
                                                      batch.obs), batch.action)
        return -jnp.sum(weights * log_prob) / n, -jnp.sum(mask * log_prob) / n

    (l_critic, q), g_critic = jax.value_and_grad(critic_loss, has_aux=True)(params["q"])
    (l_actor, nll), g_actor = jax.value_and_grad(actor_loss, has_aux=True)(params["policy"])
    up_c, st_c = optimizers["critic"].update(g_critic, opt_state["critic"], params["q"])
    up_a, st_a = optimizers["actor"].update(g_actor, opt_state["actor"], params["policy"])
    new_q = optax.apply_updates(params["q"], up_c)
    new_target = optax.incremental_update(new_q, params["q_target"], hp.tau)
    params = {**params, "policy": optax.apply_updates(params["policy"], up_a), "q": new_q,
              "q_target": new_target}
    metrics = {
        "loss/awac_critic": l_critic,
        "loss/awac_actor": l_actor,
        "awac/nll": nll,
        "awac/q": jnp.sum(mask * q.mean(axis=0)) / n,
        "awac/target": jnp.sum(mask * target) / n,
        "awac/advantage": jnp.sum(mask * adv) / n,
        "awac/weight_max": jnp.max(weights),
        "awac/actor_grad_norm": optax.tree.norm(g_actor),
        "awac/critic_grad_norm": optax.tree.norm(g_critic),
    }
    assert tuple(metrics) == STEP_METRICS
    return params, {"actor": st_a, "critic": st_c}, metrics


def awac_losses(model: AWACNetworks, params, batch: TransitionBatch, rng: jax.Array,
                cfg: AWACConfig, gamma: float, hp: AWACHyper) -> dict:
    """The metrics ``awac_update`` would report on ``batch`` at ``params`` (no step)."""
    opt = optax.sgd(0.0)
    state = {"actor": opt.init(params["policy"]), "critic": opt.init(params["q"])}
    return awac_update(model, {"actor": opt, "critic": opt}, params, state, batch, rng, cfg,
                       gamma, hp)[2]
