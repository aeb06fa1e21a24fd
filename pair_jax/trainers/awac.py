"""Phasic AWAC (paper Sec. 6.1 and Appendix B.2.1): AWAC updates online and offline.

AWAC (Nair et al., 2020): twin Q critics with Polyak targets and an advantage-weighted
actor; the updates are ``pair_jax.blocks.awac`` (see its docstring), the critics
``pair_jax.nets.q``.

"Original AWAC performs a single fine-tuning phase after offline pretraining ...
Following the phasic framework of PAIR, we alternate between offline and online
AWAC updates": a phase here is

1. online (``AWACLearner`` in the shared ``Iteration``, ``pair.awac.online_steps / (num_envs x
   unroll)`` rounds; B.2.1: "switches from online to offline training after
   collecting 200k online samples"): collect with the stochastic actor, every step
   into a replay buffer of ``replay_capacity`` transitions (a ring), ended
   episodes into the dataset / failure buffer as PAIR does, then
   ``updates_per_iteration`` AWAC steps on uniform replay minibatches;
2. augmentation: failed episodes relabeled into the dataset (PAIR's ``augment``);
3. offline (``awac_offline``): ``offline_updates`` AWAC steps on uniform
   minibatches of the dataset's transitions (the phase's successful
   demonstrations; a demonstration's last step is terminal).

The same actor, critics and Adam states carry through both kinds of update. The
replay buffer holds online transitions only (the dataset is not copied into it).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp

from pair_jax import hyper
from pair_jax.blocks.awac import STEP_METRICS, awac_update, make_optimizers
from pair_jax.blocks.episodes import EpisodeStore
from pair_jax.blocks.replay import (
    TransitionBatch,
    dataset_transitions,
    replay_add,
    replay_init,
    replay_sample,
)
from pair_jax.config import AWACConfig, TrainConfig
from pair_jax.hyper import Hyper
from pair_jax.nets.q import make_awac_networks
from pair_jax.trainers.phase import PhaseState


@dataclass(frozen=True)
class AWACLearner:
    """Phasic AWAC's online update (an ``Iteration``'s learner): the iteration's steps
    into the replay buffer, then ``updates_per_iteration`` AWAC steps on uniform replay
    minibatches (after the observation statistics moved)."""

    model: Any
    """AWAC's networks (``nets.q.make_awac_networks``)"""
    cfg: AWACConfig
    keys: int = 1
    stats_first: bool = True

    def __call__(self, ps: PhaseState, tr, hp: Hyper, k_update: jax.Array
                 ) -> tuple[PhaseState, dict]:
        cfg = self.cfg
        flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), tr)
        replay = replay_add(ps.replay, TransitionBatch(
            obs=flat.obs, action=flat.action, reward=flat.reward, next_obs=flat.next_obs,
            terminal=flat.success > 0.5, mask=jnp.ones_like(flat.reward, bool)))
        update = partial(awac_update, self.model, make_optimizers(cfg, hp.awac), cfg=cfg,
                         gamma=hp.ppo.gamma, hp=hp.awac)

        def step(carry, key):
            params, opt_state = carry
            k_sample, k_step = jax.random.split(key)
            batch = replay_sample(replay, k_sample, cfg.batch_size)
            params, opt_state, m = update(params=params, opt_state=opt_state, batch=batch,
                                          rng=k_step)
            return (params, opt_state), m

        (params, opt_state), m = jax.lax.scan(
            step, (ps.params, ps.opt_state),
            jax.random.split(k_update, cfg.updates_per_iteration))
        metrics = {**jax.tree.map(jnp.mean, m), "replay/size": replay.size}
        return ps.replace(params=params, opt_state=opt_state, replay=replay), metrics


class AWACOnline:
    """Phasic AWAC's online learner: AWAC steps on a replay buffer of online transitions.

    Holds AWAC's networks (the actor's ``Networks`` with twin Q critics) and its two
    Adam optimisers, shared with the offline step (``awac_offline``)."""

    def __init__(self, cfg: TrainConfig, env, nets, optimizer: Any = None):
        del optimizer  # PPO's: AWAC has its own two
        a = cfg.pair.awac
        self.env, self.nets, self.replay_capacity = env, nets, a.replay_capacity
        self.unroll_length = a.unroll_length
        self.model = make_awac_networks(nets, cfg)
        self.optimizers = make_optimizers(a, hyper.of(cfg).awac)
        """``{'actor', 'critic'}`` at the config's rates (a step builds its lane's own)"""
        self.learner = AWACLearner(self.model, a)

    def init(self, ps: PhaseState, rng: jax.Array) -> PhaseState:
        """The actor of a fresh ``PhaseState``, new twin critics (targets equal), empty
        replay buffer; ``opt_state`` is ``{'actor', 'critic'}`` (shared by online and
        offline updates)."""
        env = self.env
        q_params = self.model.q.init(jax.random.fold_in(rng, 1), jnp.zeros((1, env.observation_size)),
                                     jnp.zeros((1, env.action_size)))
        params = {"policy": ps.params["policy"], "q": q_params, "q_target": q_params,
                  "obs_stats": ps.params["obs_stats"]}
        opt_state = {"actor": self.optimizers["actor"].init(params["policy"]),
                     "critic": self.optimizers["critic"].init(q_params)}
        shape, dtype = self.nets.dist.action_shape_dtype()
        replay = replay_init(self.replay_capacity, ps.env_state.obs[0], jnp.zeros(shape, dtype))
        return ps.replace(params=params, opt_state=opt_state, replay=replay)


# ------------------------------------------------------------- offline step
@dataclass(frozen=True)
class AWACOffline:
    """AWAC's offline step: ``offline_updates`` AWAC steps on minibatches drawn
    uniformly from the dataset's transitions (skipped when the dataset is empty), with
    the online learner's networks and optimisers (its state has no ``bc_opt_state``)."""

    model: Any
    cfg: AWACConfig

    def init(self, params, hp: Hyper) -> tuple:
        return ()  # it trains with the online learner's optimisers

    def __call__(self, ps: PhaseState, demos: EpisodeStore, rng: jax.Array, hp: Hyper
                 ) -> tuple[PhaseState, dict]:
        cfg = self.cfg
        if cfg.offline_updates == 0:
            return ps, {}
        data = dataset_transitions(demos)
        valid = data.mask
        count = jnp.sum(valid.astype(jnp.int32))
        (index,) = jnp.nonzero(valid, size=valid.shape[0], fill_value=0)
        update = partial(awac_update, self.model, make_optimizers(cfg, hp.awac), cfg=cfg,
                         gamma=hp.ppo.gamma, hp=hp.awac)

        def step(carry, key):
            params, opt_state = carry
            k_idx, k_update = jax.random.split(key)
            i = index[jax.random.randint(k_idx, (cfg.batch_size,), 0, jnp.maximum(count, 1))]
            batch = jax.tree.map(lambda x: x[i], data)
            params, opt_state, m = update(params=params, opt_state=opt_state, batch=batch,
                                          rng=k_update)
            return (params, opt_state), m

        def run(carry):
            carry, m = jax.lax.scan(step, carry, jax.random.split(rng, cfg.offline_updates))
            return carry, jax.tree.map(jnp.mean, m)

        def skip(carry):
            return carry, {k: jnp.zeros((), jnp.float32) for k in STEP_METRICS}

        (params, opt_state), metrics = jax.lax.cond(count > 0, run, skip,
                                                    (ps.params, ps.opt_state))
        metrics = {k.replace("awac/", "awac_offline/").replace("loss/awac_", "loss/awac_offline_"): v
                   for k, v in metrics.items()}
        metrics["awac_offline/transitions"] = count
        return ps.replace(params=params, opt_state=opt_state), metrics


def awac_offline(cfg: TrainConfig, nets: Any, online: AWACOnline) -> AWACOffline:
    """Phasic AWAC's offline step, on the online learner's networks and optimiser states."""
    del nets  # AWAC's networks are the online learner's model
    return AWACOffline(online.model, cfg.pair.awac)
