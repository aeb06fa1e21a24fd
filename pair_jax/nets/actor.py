"""A policy as the evaluation loop steps it: ``Actor`` (a carry per batch of episodes).

A feed-forward policy has no carry (``policy_actor``); a decision transformer carries
its episode history (``pair_jax.nets.dt.DTNetworks.actor``). ``actor_of(nets)`` picks.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import jax

from pair_jax.nets.networks import Networks


@dataclass(frozen=True)
class Actor:
    """A policy as ``play`` steps it: a carry per batch of episodes (None for a policy of
    the current observation; a decision transformer's episode history).

    ``init(params, state [E], steps) -> carry`` before the first step of episodes of at
    most ``steps`` steps; ``act(params, carry, state [E], rng) -> (carry, env_action [E, A])``
    at every step (``state.reward`` is the previous step's reward).
    """

    init: Callable[[Any, Any, int], Any]
    act: Callable[[Any, Any, Any, jax.Array], tuple[Any, jax.Array]]


def policy_actor(nets: Networks, deterministic: bool = True) -> Actor:
    """The actor of networks that read the current observation (MLP, object tokens)."""
    return Actor(init=lambda params, state, steps: None,
                 act=lambda params, carry, state, rng: (
                     carry, nets.act(params, state.obs, rng, deterministic)[1]))


def actor_of(nets, deterministic: bool = True) -> Actor:
    """``nets.actor(deterministic)`` where the networks define their own (phasic DT's),
    else ``policy_actor``; an ``Actor`` is returned as is."""
    if isinstance(nets, Actor):
        return nets
    if hasattr(nets, "actor"):
        return nets.actor(deterministic)
    return policy_actor(nets, deterministic)
