"""The online phase's collection: env steps of the batch with whole episodes routed to
the stores (successes to the dataset, failures to the failure buffer).

``collect`` acts with a policy of the current observation; ``collect_dt`` with a
decision transformer on each env's episode context (rebuilt from the episode
assembler, so nothing new is carried). Both take and return a ``Collection``: the envs,
the episodes in progress and the two stores, which travel together.
"""

from __future__ import annotations

from typing import Any

import jax
from flax import struct

from pair_jax.blocks.episodes import EpisodeAssembler, EpisodeStore, record_env_step, route_finished
from pair_jax.blocks.rollout import Transition, ended_diagnostics, env_step
from pair_jax.nets.dt import DTNetworks, batch_context
from pair_jax.nets.networks import Networks


# ------------------------------------------------------------------ online phase
@struct.dataclass
class Collection:
    """What collection carries from step to step: the envs, the episode in progress in
    each, and the stores that ended episodes go to."""

    env_state: Any
    """batched env state ``[B]`` (of the auto-resetting env)"""
    assembler: EpisodeAssembler
    demos: EpisodeStore
    """the dataset: ended successes go here"""
    failures: EpisodeStore
    """the failure buffer: ended failures go here"""


def collect(env, nets: Networks, params, c: Collection, rng: jax.Array, length: int
            ) -> tuple[Collection, Transition]:
    """``length`` steps of every env, with whole episodes routed to the stores.

    Args:
      env: the auto-resetting env (``envs_mjx.wrappers.AutoReset``); snapshots come
        from the GoalEnv it wraps.
      nets, params: the policy that acts.
      c: the envs, their episodes in progress and the two stores.
      rng: PRNG key; length: steps (static).

    Returns:
      ``(collection, transitions [length, B])``.
    """
    goal_env = env.env

    def body(c, key):
        next_state, tr = env_step(env, nets, params, c.env_state, key)
        asm, finished, ended = record_env_step(goal_env, c.assembler, tr.obs, tr.action,
                                               next_state)
        demos, failures = route_finished(c.demos, c.failures, finished, ended)
        return Collection(next_state, asm, demos, failures), tr

    return jax.lax.scan(body, c, jax.random.split(rng, length))


# ------------------------------------------------------------------ rollouts
def collect_dt(env, nets: DTNetworks, params, c: Collection, rng: jax.Array, length: int
               ) -> tuple[Collection, Transition]:
    """``collect`` with the policy acting on each env's episode context.

    The context of every step is rebuilt from the episode assembler (the episode
    in progress), the next step's from the episode as it stands after the step and
    the true next observation (before an auto-reset). ``Transition.obs`` and
    ``next_obs`` are ``Context`` ``[length, B]``.
    """
    goal_env, cfg = env.env, nets.cfg

    def body(c, key):
        env_state, asm = c.env_state, c.assembler
        cur = asm.current
        ctx = batch_context(cur.obs, cur.action, cur.reward, cur.length, env_state.obs,
                            cfg.context, cfg.target_return)
        action, env_action, log_prob = nets.act(params, ctx, key)
        next_state = jax.vmap(env.step)(env_state, env_action)
        info = next_state.info
        asm, finished, ended = record_env_step(goal_env, asm, env_state.obs, action, next_state)
        next_ctx = batch_context(finished.obs, finished.action, finished.reward,
                                 cur.length + 1, info["final_obs"], cfg.context,
                                 cfg.target_return)
        demos, failures = route_finished(c.demos, c.failures, finished, ended)
        tr = Transition(obs=ctx, action=action, log_prob=log_prob, reward=next_state.reward,
                        success=info["success"], truncation=info["truncation"],
                        done=next_state.done, next_obs=next_ctx,
                        achieved_goal=info["final_achieved_goal"],
                        level=goal_env.episode_level(env_state.info),
                        ended=ended_diagnostics(next_state))
        return Collection(next_state, asm, demos, failures), tr

    return jax.lax.scan(body, c, jax.random.split(rng, length))
