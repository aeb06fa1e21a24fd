"""Object-token transformer actor and critic (PAIR Appendix B.3, the authors' stacking policy).

An observation arrives already cut into tokens by the env (``GoalEnv.object_tokens``):
the robot's features ``[..., R]``, one row per object slot ``[..., N, D]`` and a
presence mask ``[..., N]``. ``TokenEncoder`` embeds the tokens to ``width``, runs
``blocks`` post-LayerNorm self-attention blocks with absent objects masked out as
keys, and pools the tokens into one feature vector. The policy and the critic each
have their own encoder (not shared, as in the authors' code); the policy puts one
linear head per action dimension on the features (``action_size`` independent
categoricals of ``bins``, computed as one ``Dense(action_size * bins)``, which is the
same thing), the critic one linear layer with the two value heads (total, sparse).

Choices (``NetworkConfig.token_*``; defaults marked *):

* ``robot="concat"``\\*: each object token is ``[robot, object]`` and goes through one
  embedding (the authors' ``SelfAttentionExtractor``); ``"token"``: the robot is a
  token of its own with its own embedding, always present.
* ``pooling="masked_mean"``\\*: mean over present tokens only; ``"mean"``: mean over
  every slot (the authors' code; the same when every slot holds an object, which is
  the stacking env's default task distribution).
* ``ffn_residual=True``\\* (the transformer of Vaswani et al. the paper cites):
  ``x = LN(h + FFN(h))``; ``False``: ``x = LN(FFN(h))`` (the authors' code).

Embedding: ``Dense(width) - ReLU - Dense(width) - LayerNorm``; block: ``h = LN(x +
Attn(x))``, FFN ``Dense(width) - ReLU - Dense(width)``. The parameters do not depend
on the number of object slots, so one network runs on scenes of any size.
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

_MASKED = -1e9
"""attention logit of an absent key (its softmax weight is exactly 0 in float32)"""


class Embed(nn.Module):
    """``Dense(width) - ReLU - Dense(width) - LayerNorm`` over the last axis."""

    width: int

    @nn.compact
    def __call__(self, x):
        x = nn.relu(nn.Dense(self.width)(x))
        return nn.LayerNorm()(nn.Dense(self.width)(x))


class SelfAttention(nn.Module):
    """Multi-head scaled dot-product self-attention; ``mask [..., N]`` marks valid keys."""

    width: int
    heads: int

    @nn.compact
    def __call__(self, x, mask):
        depth = self.width // self.heads

        def split(y):  # [..., N, W] -> [..., H, N, depth]
            y = y.reshape(y.shape[:-1] + (self.heads, depth))
            return jnp.swapaxes(y, -2, -3)

        q, k, v = (split(nn.Dense(self.width, name=n)(x)) for n in ("query", "key", "value"))
        logits = jnp.einsum("...qd,...kd->...qk", q, k) / math.sqrt(depth)
        logits = jnp.where(mask[..., None, None, :], logits, _MASKED)
        out = jnp.einsum("...qk,...kd->...qd", jax.nn.softmax(logits, axis=-1), v)
        out = jnp.swapaxes(out, -2, -3)
        return nn.Dense(self.width, name="out")(out.reshape(out.shape[:-2] + (self.width,)))


class AttentionBlock(nn.Module):
    """``h = LN(x + Attn(x))``, then ``LN(h + FFN(h))`` (or ``LN(FFN(h))``)."""

    width: int
    heads: int
    ffn_residual: bool

    @nn.compact
    def __call__(self, x, mask):
        h = nn.LayerNorm()(x + SelfAttention(self.width, self.heads)(x, mask))
        ffn = nn.Dense(self.width)(nn.relu(nn.Dense(self.width)(h)))
        return nn.LayerNorm()(h + ffn if self.ffn_residual else ffn)


class TokenEncoder(nn.Module):
    """Tokens ``(robot [..., R], objects [..., N, D], present [..., N])`` -> ``[..., width]``."""

    width: int = 64
    blocks: int = 2
    heads: int = 1
    robot: str = "concat"
    pooling: str = "masked_mean"
    ffn_residual: bool = True

    @nn.compact
    def __call__(self, robot, objects, present):
        present = present.astype(bool)
        if self.robot == "concat":
            tiled = jnp.broadcast_to(robot[..., None, :], objects.shape[:-1] + robot.shape[-1:])
            x = Embed(self.width, name="embed")(jnp.concatenate([tiled, objects], axis=-1))
            mask = present
        elif self.robot == "token":
            r = Embed(self.width, name="embed_robot")(robot)[..., None, :]
            x = jnp.concatenate([r, Embed(self.width, name="embed")(objects)], axis=-2)
            mask = jnp.concatenate([jnp.ones(present.shape[:-1] + (1,), bool), present], -1)
        else:
            raise ValueError(f"unknown robot token mode {self.robot!r}")
        for i in range(self.blocks):
            x = AttentionBlock(self.width, self.heads, self.ffn_residual, name=f"block_{i}")(x, mask)
        if self.pooling == "mean":
            return x.mean(axis=-2)
        if self.pooling != "masked_mean":
            raise ValueError(f"unknown pooling {self.pooling!r}")
        m = mask[..., None].astype(x.dtype)
        return jnp.sum(x * m, axis=-2) / jnp.maximum(jnp.sum(m, axis=-2), 1.0)


class TokenCategoricalPolicy(nn.Module):
    """Independent categorical logits per action dimension, ``[..., A, bins]``."""

    encoder: TokenEncoder
    action_size: int
    bins: int

    @nn.compact
    def __call__(self, robot, objects, present):
        features = self.encoder(robot, objects, present)
        logits = nn.Dense(self.action_size * self.bins,
                          kernel_init=nn.initializers.orthogonal(0.01))(features)
        return logits.reshape(logits.shape[:-1] + (self.action_size, self.bins))


class TokenGaussianPolicy(nn.Module):
    """Mean from a linear head on the encoder's features, state-independent log-std."""

    encoder: TokenEncoder
    action_size: int
    init_log_std: float

    @nn.compact
    def __call__(self, robot, objects, present):
        features = self.encoder(robot, objects, present)
        mean = nn.Dense(self.action_size, kernel_init=nn.initializers.orthogonal(0.01))(features)
        log_std = self.param(
            "log_std", nn.initializers.constant(self.init_log_std), (self.action_size,)
        )
        return mean, jnp.broadcast_to(log_std, mean.shape)


class TokenValue(nn.Module):
    """The critic: its own encoder, then ``Dense(2)``: ``[..., 2]`` (total, sparse)."""

    encoder: TokenEncoder

    @nn.compact
    def __call__(self, robot, objects, present):
        return nn.Dense(2)(self.encoder(robot, objects, present))
