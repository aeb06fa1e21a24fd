"""AWAC's networks: twin Q critics ``Q_1, Q_2(s, a, g)`` beside the run's actor.

``AWACNetworks`` pairs the actor's ``Networks`` (its policy and observation
normalisation) with ``TwinQ``; ``expected_q`` is exact for a categorical policy whose
joint actions can be enumerated (``joint_action_table``), else a sample mean.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from pair_jax.config import TrainConfig
from pair_jax.nets.networks import MLP, ActionDist, Networks


MAX_ENUMERATED_ACTIONS = 256
"""joint discrete actions up to which E_pi Q is computed exactly"""


# -------------------------------------------------------------------- critics
class TwinQ(nn.Module):
    """Two independent MLP critics ``Q_j(s, a)``: ``[..., O] x [..., A] -> [2, ...]``."""

    hidden: tuple[int, ...]
    activation: str

    @nn.compact
    def __call__(self, obs, action):
        x = jnp.concatenate([obs, action.astype(obs.dtype)], axis=-1)
        twin = nn.vmap(MLP, variable_axes={"params": 0}, split_rngs={"params": True},
                       in_axes=None, out_axes=0, axis_size=2)
        return twin(self.hidden, 1, self.activation)(x)[..., 0]


def joint_action_table(dist: ActionDist) -> np.ndarray | None:
    """Every joint action ``[J, A]`` (int bins) of a small categorical space, else None."""
    if dist.bins is None or dist.bins ** dist.action_size > MAX_ENUMERATED_ACTIONS:
        return None
    return np.asarray(list(itertools.product(range(dist.bins), repeat=dist.action_size)),
                      np.int32)


@dataclasses.dataclass(frozen=True)
class AWACNetworks:
    """The actor (``pair_jax.nets.networks.Networks``' policy), the twin critics and how to
    take expectations over the policy. ``params``: ``{'policy', 'q', 'q_target',
    'obs_stats'}``."""

    nets: Networks
    q: TwinQ
    table: Any  # np.ndarray [J, A] | None
    num_samples: int

    @property
    def dist(self) -> ActionDist:
        return self.nets.dist

    def norm(self, params, obs):
        return self.nets._norm(params, obs)

    def q_values(self, q_params, obs_n, action):
        """``[2, ...]`` of normalised observations and *policy* actions."""
        return self.q.apply(q_params, obs_n, self.dist.to_env_action(action))

    def expected_q(self, q_params, obs_n, out, rng):
        """``E_{a ~ pi} min_j Q_j(s, a)`` ``[N]`` for policy outputs ``out`` at ``obs_n [N, O]``."""
        n = obs_n.shape[0]
        if self.table is not None:
            table = jnp.asarray(self.table)  # [J, A]
            logp = jax.nn.log_softmax(out, axis=-1)  # [N, A, bins]
            dims = jnp.arange(table.shape[1])[None, :]
            lp = jnp.sum(logp[:, dims, table], axis=-1)  # [N, J]
            j = table.shape[0]
            obs = jnp.broadcast_to(obs_n[:, None], (n, j, obs_n.shape[-1]))
            q = self.q_values(q_params, obs, jnp.broadcast_to(table[None], (n,) + table.shape))
            return jnp.sum(jnp.exp(lp) * q.min(axis=0), axis=-1)
        keys = jax.random.split(rng, self.num_samples)
        actions = jax.vmap(lambda k: self.dist.sample(out, k))(keys)  # [S, N, ...]
        obs = jnp.broadcast_to(obs_n[None], (self.num_samples,) + obs_n.shape)
        return self.q_values(q_params, obs, actions).min(axis=0).mean(axis=0)


def make_awac_networks(nets: Networks, cfg: TrainConfig) -> AWACNetworks:
    net = cfg.network
    return AWACNetworks(nets, TwinQ(tuple(net.value_hidden), net.activation),
                        joint_action_table(nets.dist), cfg.pair.awac.num_action_samples)
