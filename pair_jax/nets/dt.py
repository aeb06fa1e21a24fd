"""Phasic decision transformer (paper Sec. 6.1 and Appendix B.3, "DT baseline").

A decision transformer (Chen et al., 2021) reads the last ``K`` steps of the
episode (``K = pair.dt.context``, the paper's 5) as tokens ``(R_k, s_k, a_k)``:
the return-to-go, the observation and the action of each step, plus a learned
embedding of the step's time in the episode. Each observation goes through an MLP
feature extractor (the paper's Push: 300-300) before its token projection. A GPT
(pre-LayerNorm blocks of causal self-attention and a 4x MLP, no dropout: "we
remove all dropout layers") runs over the ``3K`` tokens, and only the output at
the *last* state token is read ("only the last token of the predicted action or
value sequence is used for updating the model"): the action distribution of the
current step and the two value heads (PAIR's ``total`` and sparse ``V_s``).

How the paper's sentences are implemented (choices where it is silent):

- *The DT policy is the acting policy.* "Since DT is proposed only for a single
  offline phase, we similarly adopt PPO for RL training in the online phase" and
  "the policy and value networks adopt the same GPT-2 architecture ... They output
  actions and values conditioning on desired return, past states, and past
  actions": the online phase is PAIR's PPO (intrinsic reward included) with the
  transformer as policy and critic, acting on the context of each env's episode in
  progress (rebuilt each step from the episode assembler, so nothing new is
  carried); the offline phase is DT's supervised learning, the negative
  log-likelihood of the dataset's actions given their contexts (plain BC, no
  weights; ``pair.bc``'s epochs, batch size, Adam and entropy bonus, the same SL
  settings as PAIR's).
- *Shared feature extractor.* For Push the paper writes "separate policy and value
  networks" and then "using shared or separate feature extractors ... leads to
  similar performances. Therefore we share parameters for them": ``pair.dt.shared``
  (default) is one transformer with both heads, ``False`` two transformers.
- *Returns-to-go.* ``R_k = target_return - (rewards before step k)``, undiscounted
  as in DT. With PAIR's 0/1 success reward and success ending an episode every
  demonstration has ``R = 1`` at every step and the online policy is conditioned
  on ``target_return = 1`` ("reach the goal"); the conditioning carries no
  information beyond that, as the paper's datasets contain successes only.
- Positions before an episode's first step are padding, masked out of attention;
  the action slot of the current step is zero (the causal mask hides it anyway).

Task reduction is not run with this policy (``phasic_dt`` relabels only, as PAIR
on Push does). ``pair-jax render`` plays an MLP policy and does not support DT runs;
``pair-jax evaluate`` and the trainer's evaluation do (``DTNetworks.actor``: the
transformer with its episode history as ``pair_jax.blocks.evaluate.play``'s carry).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from brax.training.acme import running_statistics
from flax import struct

from pair_jax.config import DTConfig, TrainConfig
from pair_jax.nets.actor import Actor
from pair_jax.nets.networks import MLP, ActionDist


@struct.dataclass
class Context:
    """The last ``K`` steps of an episode as the transformer reads them.

    Leaves have any leading batch shape ``[...]``; position ``K - 1`` is the current
    step. Attributes:
      obs: observations ``[..., K, O]`` (raw; normalised inside the network).
      action: actions taken at each step ``[..., K, A]`` (int bins or floats); the
        current step's is zero.
      rtg: returns-to-go ``[..., K]``.
      timestep: step index within the episode ``[..., K]`` int32.
      mask: the position holds a step of the episode ``[..., K]`` bool (padding
        before the first step is False).
    """

    obs: jax.Array
    action: jax.Array
    rtg: jax.Array
    timestep: jax.Array
    mask: jax.Array

    @property
    def shape(self) -> tuple[int, ...]:
        """The leading batch shape (``ppo.update`` reads ``batch.obs.shape[0]``)."""
        return self.mask.shape[:-1]

    @property
    def current_obs(self) -> jax.Array:
        """The current step's observation ``[..., O]``."""
        return self.obs[..., -1, :]


def episode_context(obs_hist: jax.Array, act_hist: jax.Array, rew_hist: jax.Array,
                    t: jax.Array, current_obs: jax.Array, context: int,
                    target_return: float) -> Context:
    """The context of step ``t`` of one episode (unbatched).

    Args:
      obs_hist, act_hist, rew_hist: the episode's observations ``[L, O]``, actions
        ``[L, ...]`` and rewards ``[L]``; only steps ``< t`` are read.
      t: steps already taken (int32 scalar), ``0 <= t <= L``.
      current_obs: the observation at step ``t`` ``[O]``.
      context: ``K`` (static); target_return: the return-to-go at step 0.
    """
    max_length = obs_hist.shape[0]
    steps = t - context + 1 + jnp.arange(context)
    valid = steps >= 0
    past = valid & (steps < t)
    idx = jnp.clip(steps, 0, max_length - 1)
    obs = jnp.where((steps == t)[:, None], current_obs[None, :], obs_hist[idx])
    obs = jnp.where(valid[:, None], obs, 0.0)
    act = act_hist[idx]
    act = jnp.where(past.reshape((context,) + (1,) * (act.ndim - 1)), act, jnp.zeros_like(act))
    cum = jnp.cumsum(rew_hist.astype(jnp.float32))
    before = jnp.where(steps > 0, cum[jnp.clip(steps - 1, 0, max_length - 1)], 0.0)
    return Context(
        obs=obs.astype(jnp.float32),
        action=act,
        rtg=jnp.where(valid, target_return - before, 0.0).astype(jnp.float32),
        timestep=jnp.where(valid, steps, 0).astype(jnp.int32),
        mask=valid,
    )


batch_context = jax.vmap(episode_context, in_axes=(0, 0, 0, 0, 0, None, None))
"""``episode_context`` over a leading batch axis of the first five arguments."""


# ------------------------------------------------------------------- networks
class Block(nn.Module):
    """Pre-LayerNorm transformer block: causal self-attention, then a 4x GELU MLP."""

    embed: int
    heads: int

    @nn.compact
    def __call__(self, x, mask):
        h = nn.LayerNorm()(x)
        x = x + nn.MultiHeadDotProductAttention(num_heads=self.heads, qkv_features=self.embed,
                                                out_features=self.embed)(h, mask=mask)
        h = nn.LayerNorm()(x)
        h = nn.Dense(self.embed)(nn.gelu(nn.Dense(4 * self.embed)(h)))
        return x + h


class DecisionTransformer(nn.Module):
    """GPT over ``(R, s, a)`` tokens; outputs at the last state token.

    Returns ``(policy_out, values)``: the action distribution's raw parameters
    (categorical logits ``[N, A, bins]`` or Gaussian ``(mean, log_std)``), or None
    without a policy head; values ``[N, 2]`` (total, sparse), or None without a
    value head. Inputs are ``[N, K, ...]`` (observations already normalised).
    """

    cfg: DTConfig
    activation: str
    action_size: int
    bins: int | None
    max_timestep: int
    policy_head: bool = True
    value_head: bool = True
    init_log_std: float = -0.5

    @nn.compact
    def __call__(self, obs, action, rtg, timestep, mask):
        c = self.cfg
        n, k = mask.shape
        if self.bins is None:
            act_in = action.astype(jnp.float32)
        else:
            act_in = jax.nn.one_hot(action, self.bins).reshape(n, k, -1)
        state_tok = MLP(c.extractor_hidden, c.embed, self.activation)(obs)
        action_tok = nn.Dense(c.embed)(act_in)
        return_tok = nn.Dense(c.embed)(rtg[..., None])
        time = nn.Embed(self.max_timestep, c.embed)(timestep)
        tokens = jnp.stack([return_tok, state_tok, action_tok], axis=2) + time[:, :, None]
        x = nn.LayerNorm()(tokens.reshape(n, 3 * k, c.embed))
        key_valid = jnp.repeat(mask, 3, axis=1)  # [N, 3K]
        causal = jnp.tril(jnp.ones((3 * k, 3 * k), bool))
        attn_mask = (causal[None] & key_valid[:, None, :])[:, None]  # [N, 1, 3K, 3K]
        for _ in range(c.layers):
            x = Block(c.embed, c.heads)(x, attn_mask)
        h = nn.LayerNorm()(x)[:, 3 * (k - 1) + 1]  # the current step's state token
        out = values = None
        if self.policy_head:
            if self.bins is None:
                mean = nn.Dense(self.action_size, kernel_init=nn.initializers.orthogonal(0.01))(h)
                log_std = self.param("log_std", nn.initializers.constant(self.init_log_std),
                                     (self.action_size,))
                out = (mean, jnp.broadcast_to(log_std, mean.shape))
            else:
                logits = nn.Dense(self.action_size * self.bins,
                                  kernel_init=nn.initializers.orthogonal(0.01))(h)
                out = logits.reshape(n, self.action_size, self.bins)
        if self.value_head:
            values = nn.Dense(2, kernel_init=nn.initializers.orthogonal(1.0))(h)
        return out, values


@dataclass(frozen=True)
class DTNetworks:
    """``pair_jax.nets.networks.Networks``' interface over ``Context`` inputs.

    ``params`` are ``{'policy', 'obs_stats'}`` with ``shared`` (one transformer with
    both heads under ``policy``), else ``{'policy', 'value', 'obs_stats'}``.
    """

    policy: DecisionTransformer
    value: DecisionTransformer | None
    dist: ActionDist
    normalize: bool
    cfg: DTConfig

    def init(self, rng: jax.Array, obs_size: int) -> dict[str, Any]:
        k = self.cfg.context
        shape, dtype = self.dist.action_shape_dtype()
        dummy = Context(obs=jnp.zeros((1, k, obs_size)), action=jnp.zeros((1, k) + shape, dtype),
                        rtg=jnp.zeros((1, k)), timestep=jnp.zeros((1, k), jnp.int32),
                        mask=jnp.ones((1, k), bool))
        args = (dummy.obs, dummy.action, dummy.rtg, dummy.timestep, dummy.mask)
        k_pi, k_v = jax.random.split(rng)
        params = {"policy": self.policy.init(k_pi, *args),
                  "obs_stats": running_statistics.init_state(
                      jax.ShapeDtypeStruct((obs_size,), jnp.float32))}
        if self.value is not None:
            params["value"] = self.value.init(k_v, *args)
        return params

    def _apply(self, module, variables, params, ctx: Context):
        if not isinstance(ctx, Context):
            raise TypeError(f"a decision transformer acts on pair_jax.nets.dt.Context, got "
                            f"{type(ctx).__name__} (pair-jax render does not support DT runs)")
        lead = ctx.shape
        flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[len(lead):]), ctx)
        obs = flat.obs
        if self.normalize:
            obs = running_statistics.normalize(obs, params["obs_stats"])
        out, values = module.apply(variables, obs, flat.action, flat.rtg, flat.timestep,
                                   flat.mask)
        unflat = partial(jax.tree.map, lambda x: x.reshape(lead + x.shape[1:]))
        return (None if out is None else unflat(out)), (None if values is None else
                                                         unflat(values))

    def policy_out(self, params, ctx: Context):
        """Raw distribution parameters for contexts ``[...]``."""
        return self._apply(self.policy, params["policy"], params, ctx)[0]

    def values(self, params, ctx: Context):
        """``(V_total, V_sparse)``, each ``[...]``."""
        if self.value is None:
            v = self._apply(self.policy, params["policy"], params, ctx)[1]
        else:
            v = self._apply(self.value, params["value"], params, ctx)[1]
        return v[..., 0], v[..., 1]

    def act(self, params, ctx: Context, rng, deterministic: bool = False):
        """``(policy_action, env_action, log_prob)`` for contexts ``[...]``."""
        out = self.policy_out(params, ctx)
        action = self.dist.mode(out) if deterministic else self.dist.sample(out, rng)
        return action, self.dist.to_env_action(action), self.dist.log_prob(out, action)

    def actor(self, deterministic: bool = True) -> Actor:
        """The transformer as ``pair_jax.blocks.evaluate.play`` steps it: its carry is each
        episode's history (observations, actions and rewards of the steps taken, and
        their count), from which every step's context is built."""
        cfg = self

        def init(params, state, steps: int):
            e = state.obs.shape[0]
            shape, dtype = cfg.dist.action_shape_dtype()
            return (jnp.zeros((e, steps) + state.obs.shape[1:], jnp.float32),
                    jnp.zeros((e, steps) + shape, dtype), jnp.zeros((e, steps), jnp.float32),
                    jnp.zeros(e, jnp.int32))

        def act(params, carry, state, rng):
            h_obs, h_act, h_rew, t = carry
            steps, slots = h_obs.shape[1], jnp.arange(h_obs.shape[0])
            # state.reward is the reward of the step just taken (step t - 1)
            h_rew = h_rew.at[slots, jnp.clip(t - 1, 0, steps - 1)].set(
                jnp.where(t > 0, state.reward, 0.0))
            ctx = batch_context(h_obs, h_act, h_rew, t, state.obs, cfg.cfg.context,
                                cfg.cfg.target_return)
            action, env_action, _ = cfg.act(params, ctx, rng, deterministic)
            i = jnp.minimum(t, steps - 1)
            carry = (h_obs.at[slots, i].set(state.obs), h_act.at[slots, i].set(action), h_rew,
                     jnp.minimum(t + 1, steps))
            return carry, env_action

        return Actor(init=init, act=act)

    def update_obs_stats(self, params, ctx):
        """Running statistics updated with the current observations of ``ctx`` ``[...]``."""
        if not self.normalize:
            return params
        obs = ctx.current_obs if isinstance(ctx, Context) else ctx
        stats = running_statistics.update(params["obs_stats"], obs.reshape(-1, obs.shape[-1]))
        return {**params, "obs_stats": stats}


def make_dt_networks(cfg: TrainConfig, action_size: int, action_bins: int | None,
                     episode_length: int) -> DTNetworks:
    """The decision transformer(s) of ``cfg.pair.dt`` for an env's action space."""
    dt, net = cfg.pair.dt, cfg.network
    make = partial(DecisionTransformer, dt, net.activation, action_size, action_bins,
                   episode_length + 1, init_log_std=net.init_log_std)
    if dt.shared:
        policy, value = make(), None
    else:
        policy, value = make(value_head=False), make(policy_head=False)
    return DTNetworks(policy, value, ActionDist(action_size, action_bins, net.log_std_bounds),
                      net.normalize_observations, dt)
