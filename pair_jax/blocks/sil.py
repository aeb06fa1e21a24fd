"""SIL's supervised loss on the dataset, joined to PPO's (the sil and sir baselines).

A batch of dataset steps (``sample_sl_batch``) is cloned with the SIL loss (``sil_loss``:
log-likelihood and value regression towards the discounted return, only where the
return beats the value), added to PPO's clipped loss with ``pair.sl_coef``
(``joint_loss``, the loss ``ppo.update`` minimises for a ``JointBatch``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from pair_jax.blocks.episodes import EpisodeStore, store_valid_steps
from pair_jax.blocks import bc, ppo
from pair_jax.config import PPOConfig
from pair_jax.nets.networks import Networks


# ------------------------------------------------------- SL joined to PPO (SIL)
@struct.dataclass
class SLBatch:
    """Demonstration transitions for the SL loss joined to PPO's, ``[N, ...]``.

    Attributes:
      obs, action: stored observation and action.
      ret: discounted Monte-Carlo return of the (successful) demonstration.
      mask: the transition is real (False when the dataset is empty).
    """

    obs: jax.Array
    action: jax.Array
    ret: jax.Array
    mask: jax.Array


@struct.dataclass
class JointBatch:
    """A PPO batch with as many demonstration transitions; ``ppo.update`` shuffles and
    splits both into the same minibatches."""

    rl: ppo.Batch
    sl: SLBatch

    @property
    def obs(self) -> jax.Array:
        return self.rl.obs

    def with_normalized_advantages(self) -> "JointBatch":
        """The PPO part's advantages standardised (the demonstrations have none)."""
        return self.replace(rl=self.rl.with_normalized_advantages())


def sample_sl_batch(rng: jax.Array, demos: EpisodeStore, num: int, gamma: float) -> SLBatch:
    """``num`` transitions drawn uniformly (with replacement) from the valid steps.

    Every stored demonstration succeeds at its last step, so the return of step ``t``
    of an episode of length ``n`` is ``gamma^(n - 1 - t)``.
    """
    valid = store_valid_steps(demos).reshape(-1)
    length = demos.data.max_length
    count = jnp.sum(valid.astype(jnp.int32))
    (index,) = jnp.nonzero(valid, size=valid.shape[0], fill_value=0)
    flat = index[jax.random.randint(rng, (num,), 0, jnp.maximum(count, 1))]
    episode, t = flat // length, flat % length
    ret = gamma ** (demos.data.length[episode] - 1 - t).astype(jnp.float32)
    return SLBatch(
        obs=demos.data.obs[episode, t],
        action=demos.data.action[episode, t],
        ret=ret,
        mask=jnp.broadcast_to(count > 0, (num,)),
    )


def sil_loss(params, nets: Networks, sl: SLBatch, value_coef: float,
             log_prob_floor: float | None):
    """Self-imitation loss (Oh et al., 2018) on demonstrations, ``[N]``.

    ``-mean(max(R - V_s, 0) * log pi) + value_coef * mean(0.5 * max(R - V_s, 0)^2)``
    with ``V_s`` the sparse-reward head. Returns ``(loss, metrics)``.
    """
    out = nets.policy_out(params, sl.obs)
    log_prob = nets.dist.log_prob(out, sl.action)
    _, value = nets.values(params, sl.obs)
    gap = jnp.maximum(sl.ret - value, 0.0)
    policy_loss, m = bc.bc_loss(log_prob, jnp.zeros_like(log_prob), gap, sl.mask, 0.0,
                                log_prob_floor)
    mask = sl.mask.astype(jnp.float32)
    value_loss = 0.5 * jnp.sum(mask * gap**2) / jnp.maximum(jnp.sum(mask), 1.0)
    loss = policy_loss + value_coef * value_loss
    return loss, {"loss/sl": loss, "loss/sl_value": value_loss,
                  "sl/weight_mean": m["bc_weight_mean"]}


def joint_loss(params, nets: Networks, mb: JointBatch, cfg: PPOConfig, hp, *,
               sl_coef, sl_value_coef, log_prob_floor):
    """PPO's loss (``hp``: its numbers, a ``PPOHyper``) plus ``sl_coef`` times
    ``sil_loss`` (``ppo.update``'s ``loss_fn``, the SL weights bound by keyword)."""
    rl, metrics = ppo.ppo_loss(params, nets, mb.rl, cfg, hp)
    sl, sl_metrics = sil_loss(params, nets, mb.sl, sl_value_coef, log_prob_floor)
    return rl + sl_coef * sl, {**metrics, **sl_metrics}
