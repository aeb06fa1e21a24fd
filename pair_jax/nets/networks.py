"""Goal-conditioned actor and critic networks and their action distributions.

The policy maps an observation (state features + goal) to an action distribution:
a factorised categorical (``bins`` per action dimension, independent heads, as
the paper does for Push and stacking) or a diagonal Gaussian with a
state-independent log-std (AntMaze). The critic is a separate network with two
value heads: ``total`` fits the return of env + intrinsic reward (PPO's critic)
and ``sparse`` fits the sparse env reward only (``V_s``, used for the intrinsic
reward and for task reduction).

Policy actions are what the distribution samples (int32 bins, or unclipped
floats); ``to_env_action`` turns them into the env's ``[-1, 1]`` actions.

``NetworkConfig.kind`` picks the modules: MLPs on the flat observation, or the
object-token transformer of ``pair_jax.nets.token_net`` on the env's ``object_tokens``.
Either way every caller goes through ``Networks`` (``policy_out``, ``values``,
``act``) with flat observations ``[..., O]``: the token networks cut them inside,
after normalisation, and take the presence mask from the raw observation (an
absent slot's ``-1`` entries are no longer ``-1`` once normalised).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from brax.training.acme import running_statistics

from envs_mjx.base import bins_to_action
from pair_jax.nets import token_net
from pair_jax.config import NetworkConfig

_ACTIVATIONS: dict[str, Callable] = {"tanh": nn.tanh, "relu": nn.relu, "silu": nn.silu}


class MLP(nn.Module):
    """Dense layers with an activation between them; orthogonal init."""

    hidden: Sequence[int]
    out: int
    activation: str = "tanh"
    out_scale: float = 1.0
    dtype: Any = None
    """matmul dtype (None: the input's); params and the output stay float32"""

    @nn.compact
    def __call__(self, x):
        act = _ACTIVATIONS[self.activation]
        for width in self.hidden:
            x = act(nn.Dense(width, kernel_init=nn.initializers.orthogonal(math.sqrt(2)),
                             dtype=self.dtype)(x))
        x = nn.Dense(self.out, kernel_init=nn.initializers.orthogonal(self.out_scale),
                     dtype=self.dtype)(x)
        return x.astype(jnp.float32)


class GaussianPolicy(nn.Module):
    """Mean from an MLP, log-std a free parameter (state independent)."""

    hidden: Sequence[int]
    action_size: int
    activation: str
    init_log_std: float
    dtype: Any = None

    @nn.compact
    def __call__(self, x):
        mean = MLP(self.hidden, self.action_size, self.activation, out_scale=0.01,
                   dtype=self.dtype)(x)
        log_std = self.param(
            "log_std", nn.initializers.constant(self.init_log_std), (self.action_size,)
        )
        return mean, jnp.broadcast_to(log_std, mean.shape)


class CategoricalPolicy(nn.Module):
    """Independent categorical logits per action dimension: ``[..., A, bins]``."""

    hidden: Sequence[int]
    action_size: int
    bins: int
    activation: str
    dtype: Any = None

    @nn.compact
    def __call__(self, x):
        logits = MLP(self.hidden, self.action_size * self.bins, self.activation, out_scale=0.01,
                     dtype=self.dtype)(x)
        return logits.reshape(logits.shape[:-1] + (self.action_size, self.bins))


# --------------------------------------------------------------- distributions
@dataclass(frozen=True)
class ActionDist:
    """Pure functions of a policy's raw output; ``bins=None`` means Gaussian."""

    action_size: int
    bins: int | None
    log_std_bounds: tuple[float, float] | None = None
    """a Gaussian's log-std is clamped to this (min, max) before every use (its gradient is
    zero outside, as ``torch.clamp``'s in the authors' policy); None: no clamp"""

    def gaussian(self, out: Any) -> tuple[jax.Array, jax.Array]:
        """A Gaussian head's ``(mean, log_std)`` as used: the log-std clamped."""
        mean, log_std = out
        if self.log_std_bounds is not None:
            log_std = jnp.clip(log_std, *self.log_std_bounds)
        return mean, log_std

    def sample(self, out: Any, rng: jax.Array) -> jax.Array:
        if self.bins is None:
            mean, log_std = self.gaussian(out)
            return mean + jnp.exp(log_std) * jax.random.normal(rng, mean.shape)
        return jax.random.categorical(rng, out, axis=-1).astype(jnp.int32)

    def mode(self, out: Any) -> jax.Array:
        if self.bins is None:
            return out[0]
        return jnp.argmax(out, axis=-1).astype(jnp.int32)

    def log_prob(self, out: Any, action: jax.Array) -> jax.Array:
        """Log-probability summed over action dimensions: ``[...]``."""
        if self.bins is None:
            mean, log_std = self.gaussian(out)
            z = (action - mean) * jnp.exp(-log_std)
            return jnp.sum(-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi), axis=-1)
        logp = jax.nn.log_softmax(out, axis=-1)
        return jnp.sum(jnp.take_along_axis(logp, action[..., None], axis=-1)[..., 0], axis=-1)

    def entropy(self, out: Any) -> jax.Array:
        """Entropy summed over action dimensions: ``[...]``."""
        if self.bins is None:
            _, log_std = self.gaussian(out)
            return jnp.sum(log_std + 0.5 * math.log(2 * math.pi * math.e), axis=-1)
        logp = jax.nn.log_softmax(out, axis=-1)
        return -jnp.sum(jnp.exp(logp) * logp, axis=(-2, -1))

    def to_env_action(self, action: jax.Array) -> jax.Array:
        """Policy action -> env action in ``[-1, 1]``."""
        if self.bins is None:
            return jnp.clip(action, -1.0, 1.0)
        return bins_to_action(action, self.bins)

    def action_shape_dtype(self) -> tuple[tuple[int, ...], Any]:
        return (self.action_size,), (jnp.float32 if self.bins is None else jnp.int32)


# -------------------------------------------------------------------- networks
@dataclass(frozen=True)
class Networks:
    """The policy and critic modules, the distribution and the normaliser.

    ``tokenize`` (token networks only) cuts observations ``[..., O]`` into the
    modules' inputs ``(robot, objects, present)``; ``None``: the modules take the
    observation itself.
    """

    policy: nn.Module
    value: nn.Module
    dist: ActionDist
    normalize: bool
    tokenize: Callable[[jax.Array], tuple[jax.Array, jax.Array, jax.Array]] | None = None

    def init(self, rng: jax.Array, obs_size: int) -> dict[str, Any]:
        """Fresh parameters: ``{'policy', 'value', 'obs_stats'}``."""
        k_pi, k_v = jax.random.split(rng)
        dummy = self._inputs(None, jnp.zeros((1, obs_size), jnp.float32))
        return {
            "policy": self.policy.init(k_pi, *dummy),
            "value": self.value.init(k_v, *dummy),
            "obs_stats": running_statistics.init_state(
                jax.ShapeDtypeStruct((obs_size,), jnp.float32)
            ),
        }

    def _norm(self, params, obs):
        if not self.normalize or params is None:
            return obs
        return running_statistics.normalize(obs, params["obs_stats"])

    def _inputs(self, params, obs) -> tuple[jax.Array, ...]:
        """The modules' arguments for ``obs [..., O]`` (``params=None``: unnormalised)."""
        x = self._norm(params, obs)
        if self.tokenize is None:
            return (x,)
        robot, objects, _ = self.tokenize(x)
        return robot, objects, self.tokenize(obs)[2]

    def policy_out(self, params, obs):
        """Raw distribution parameters for ``obs [..., O]``."""
        return self.policy.apply(params["policy"], *self._inputs(params, obs))

    def values(self, params, obs):
        """``(V_total, V_sparse)``, each ``[...]``."""
        v = self.value.apply(params["value"], *self._inputs(params, obs))
        return v[..., 0], v[..., 1]

    def policy_and_values(self, params, obs):
        """``(policy_out, (V_total, V_sparse))`` with the two MLPs' first layers as one
        matmul (``ppo.fuse_policy_value``); two calls for the token networks."""
        if self.tokenize is not None:
            return self.policy_out(params, obs), self.values(params, obs)
        x = self._norm(params, obs)
        pol = params["policy"]["params"]
        pi = pol["MLP_0"]
        v = params["value"]["params"]
        act = _ACTIVATIONS[self.value.activation]
        dtype = self.value.dtype or x.dtype
        width = pi["Dense_0"]["kernel"].shape[1]
        kernel = jnp.concatenate([pi["Dense_0"]["kernel"], v["Dense_0"]["kernel"]], axis=1)
        bias = jnp.concatenate([pi["Dense_0"]["bias"], v["Dense_0"]["bias"]])
        h = act(x.astype(dtype) @ kernel.astype(dtype) + bias.astype(dtype))
        out_pi = _mlp_rest(pi, h[..., :width], act, dtype)
        out_v = _mlp_rest(v, h[..., width:], act, dtype)
        if self.dist.bins is None:
            log_std = jnp.broadcast_to(pol["log_std"], out_pi.shape)
            out = (out_pi, log_std)
        else:
            out = out_pi.reshape(out_pi.shape[:-1] + (self.dist.action_size, self.dist.bins))
        return out, (out_v[..., 0], out_v[..., 1])

    def act(self, params, obs, rng, deterministic: bool = False):
        """``(policy_action, env_action, log_prob)`` for ``obs [..., O]``."""
        out = self.policy_out(params, obs)
        action = self.dist.mode(out) if deterministic else self.dist.sample(out, rng)
        return action, self.dist.to_env_action(action), self.dist.log_prob(out, action)

    def update_obs_stats(self, params, obs):
        """Running mean / std updated with a batch of observations ``[..., O]``."""
        if not self.normalize:
            return params
        stats = running_statistics.update(params["obs_stats"], obs.reshape(-1, obs.shape[-1]))
        return {**params, "obs_stats": stats}


def _mlp_rest(p: dict, h: jax.Array, act: Callable, dtype) -> jax.Array:
    """``MLP``'s layers after the first (params ``p``, first hidden activations ``h``)."""
    n = len(p)
    for i in range(1, n):
        d = p[f"Dense_{i}"]
        h = h @ d["kernel"].astype(dtype) + d["bias"].astype(dtype)
        if i < n - 1:
            h = act(h)
    return h.astype(jnp.float32)


def make_networks(cfg: NetworkConfig, action_size: int, action_bins: int | None,
                  tokenize: Callable | None = None) -> Networks:
    """Builds the networks for an env's action space.

    ``cfg.kind == "tokens"`` needs ``tokenize``, the env's ``object_tokens``.
    """
    if cfg.kind == "tokens":
        if tokenize is None:
            raise ValueError("network.kind 'tokens' needs the env's object_tokens")
        return _token_networks(cfg, action_size, action_bins, tokenize)
    dtype = None if cfg.compute_dtype == "float32" else jnp.dtype(cfg.compute_dtype)
    if action_bins is None:
        policy = GaussianPolicy(cfg.policy_hidden, action_size, cfg.activation, cfg.init_log_std,
                                dtype)
    else:
        policy = CategoricalPolicy(cfg.policy_hidden, action_size, action_bins, cfg.activation,
                                   dtype)
    value = MLP(cfg.value_hidden, 2, cfg.activation, out_scale=1.0, dtype=dtype)
    return Networks(policy, value, ActionDist(action_size, action_bins, cfg.log_std_bounds),
                    cfg.normalize_observations)


def _token_networks(cfg: NetworkConfig, action_size: int, action_bins: int | None,
                    tokenize: Callable) -> Networks:
    def encoder():  # policy and critic each get their own (not shared)
        return token_net.TokenEncoder(cfg.token_width, cfg.token_blocks, cfg.token_heads,
                                      cfg.token_robot, cfg.token_pooling, cfg.token_ffn_residual)

    if action_bins is None:
        policy = token_net.TokenGaussianPolicy(encoder(), action_size, cfg.init_log_std)
    else:
        policy = token_net.TokenCategoricalPolicy(encoder(), action_size, action_bins)
    value = token_net.TokenValue(encoder())
    return Networks(policy, value, ActionDist(action_size, action_bins, cfg.log_std_bounds),
                    cfg.normalize_observations, tokenize)
