"""Collecting experience: a ``lax.scan`` over env steps of a batch of envs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from envs_mjx.base import State
from envs_mjx.physics import CONTACTS, OVERFLOW_KEY, ROWS
from envs_mjx.wrappers import AutoReset
from pair_jax.blocks.tree import Flag, Sum
from pair_jax.nets.networks import Networks


@struct.dataclass
class Transition:
    """One env step of every env; a rollout stacks them to ``[T, B, ...]``.

    ``next_obs`` is the true next observation (before an auto-reset), ``success``
    marks termination and ``truncation`` a time-limit end; ``done`` is their max.
    ``level`` is the episode's curriculum level (the env's ``episode_level`` of the
    state before the step, so an ended episode keeps its own), ``None`` for envs
    without one. ``physics_overflow`` is the physics' overflow bits of the step
    (``envs_mjx.physics``; ``None`` for envs whose physics cannot overflow, impl=jax).
    ``ended`` is the env's ``episode_diagnostics`` of the state the step reached, before
    any auto-reset (``[B]`` each; read where ``done``).
    """

    obs: jax.Array
    action: jax.Array
    log_prob: jax.Array
    reward: jax.Array
    success: jax.Array
    truncation: jax.Array
    done: jax.Array
    next_obs: jax.Array
    achieved_goal: jax.Array
    level: jax.Array | None = None
    physics_overflow: jax.Array | None = None
    ended: dict[str, jax.Array] | None = None


ENDED = "ended/"
"""prefix of the metrics averaged over the episodes that ended (``episode_stats``)"""


def ended_diagnostics(next_state: State) -> dict[str, jax.Array]:
    """The goal env's ``episode_diagnostics`` of a batch's step just taken, of the states
    before any auto-reset (``AutoReset``'s ``final_diagnostics``): ``[B]`` each."""
    return next_state.info["final_diagnostics"]


def env_step(env: AutoReset, nets: Networks, params, state: State, rng, deterministic=False):
    """One policy step in every env of the batch ``state``: ``(state, Transition)``."""
    action, env_action, log_prob = nets.act(params, state.obs, rng, deterministic)
    next_state = jax.vmap(env.step)(state, env_action)
    info = next_state.info
    transition = Transition(
        obs=state.obs,
        action=action,
        log_prob=log_prob,
        reward=next_state.reward,
        success=info["success"],
        truncation=info["truncation"],
        done=next_state.done,
        next_obs=info["final_obs"],
        achieved_goal=info["final_achieved_goal"],
        level=env.episode_level(state.info),
        physics_overflow=info.get(OVERFLOW_KEY),
        ended=ended_diagnostics(next_state),
    )
    return next_state, transition


def rollout(env: AutoReset, nets: Networks, params, state: State, rng, length: int):
    """``length`` steps of the batch: ``(final state, Transition [length, B, ...])``."""

    def body(state, key):
        return env_step(env, nets, params, state, key)

    return jax.lax.scan(body, state, jax.random.split(rng, length))


def episode_stats(tr: Transition) -> dict[str, Sum | Flag]:
    """Sums over a rollout: finished episodes, successes and, for each of the env's
    ``episode_diagnostics``, its sum over the finished episodes (``ended/<name>``: the run
    loop divides it by the episodes) (``Sum``s); a finite-observation flag (a ``Flag``;
    ``next_obs`` may be a pytree, e.g. phasic DT's contexts); under impl=warp also
    ``finite_contacts`` / ``finite_rows`` (``Flag``s): the physics stayed within Warp's
    capacities (``run.loop.check_finite`` stops on them)."""
    stats = {
        "episodes": Sum(tr.done.sum()),
        "successes": Sum((tr.success * tr.done).sum()),
        **{f"{ENDED}{name}": Sum((value * tr.done).sum())
           for name, value in (tr.ended or {}).items()},
        "finite_obs": Flag(jnp.stack([jnp.isfinite(x).all() for x in jax.tree.leaves(tr.next_obs)
                                      if jnp.issubdtype(x.dtype, jnp.inexact)]).all()),
    }
    if tr.physics_overflow is not None:
        stats["finite_contacts"] = Flag(~((tr.physics_overflow & CONTACTS) > 0).any())
        stats["finite_rows"] = Flag(~((tr.physics_overflow & ROWS) > 0).any())
    return stats
