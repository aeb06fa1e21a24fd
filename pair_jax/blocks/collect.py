"""The online phase's collection: env steps of the batch with whole episodes routed to
the stores (successes to the dataset, failures to the failure buffer).

``collect`` acts with a policy of the current observation; ``collect_dt`` with a
decision transformer on each env's episode context (rebuilt from the episode
assembler, so nothing new is carried).
"""

from __future__ import annotations

import jax

from pair_jax.blocks.curriculum import LEVEL_KEY
from pair_jax.blocks.episodes import EpisodeAssembler, EpisodeStore, record_env_step, route_finished
from pair_jax.blocks.rollout import Transition, env_step
from pair_jax.nets.dt import DTNetworks, batch_context
from pair_jax.nets.networks import Networks


# ------------------------------------------------------------------ online phase
def collect(env, nets: Networks, params, env_state, asm: EpisodeAssembler,
            demos: EpisodeStore, failures: EpisodeStore, rng: jax.Array, length: int):
    """``length`` steps of every env, with whole episodes routed to the stores.

    Args:
      env: the auto-resetting env (``envs_mjx.wrappers.AutoReset``); snapshots come
        from the GoalEnv it wraps.
      nets, params: the policy that acts.
      env_state: batched env state ``[B]``.
      asm, demos, failures: episodes in progress and the two stores; ended
        successes go to ``demos`` and ended failures to ``failures``.
      rng: PRNG key; length: steps (static).

    Returns:
      ``(env_state, asm, demos, failures, transitions [length, B])``.
    """
    goal_env = env.env

    def body(carry, key):
        env_state, asm, demos, failures = carry
        next_state, tr = env_step(env, nets, params, env_state, key)
        asm, finished, ended = record_env_step(goal_env, asm, tr.obs, tr.action, next_state)
        demos, failures = route_finished(demos, failures, finished, ended)
        return (next_state, asm, demos, failures), tr

    (env_state, asm, demos, failures), tr = jax.lax.scan(
        body, (env_state, asm, demos, failures), jax.random.split(rng, length)
    )
    return env_state, asm, demos, failures, tr


# ------------------------------------------------------------------ rollouts
def collect_dt(env, nets: DTNetworks, params, env_state, asm, demos, failures, rng: jax.Array,
               length: int):
    """``collect`` with the policy acting on each env's episode context.

    The context of every step is rebuilt from the episode assembler (the episode
    in progress), the next step's from the episode as it stands after the step and
    the true next observation (before an auto-reset). ``Transition.obs`` and
    ``next_obs`` are ``Context`` ``[length, B]``.
    """
    goal_env, cfg = env.env, nets.cfg

    def body(carry, key):
        env_state, asm, demos, failures = carry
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
        demos, failures = route_finished(demos, failures, finished, ended)
        tr = Transition(obs=ctx, action=action, log_prob=log_prob, reward=next_state.reward,
                        success=info["success"], truncation=info["truncation"],
                        done=next_state.done, next_obs=next_ctx,
                        achieved_goal=info["final_achieved_goal"],
                        level=env_state.info.get(LEVEL_KEY))
        return (next_state, asm, demos, failures), tr

    (env_state, asm, demos, failures), tr = jax.lax.scan(
        body, (env_state, asm, demos, failures), jax.random.split(rng, length))
    return env_state, asm, demos, failures, tr
