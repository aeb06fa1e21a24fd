"""One online iteration, written once (PureJaxRL's ``_update_step``): collect, learn, then
the tail every trainer shares (observation statistics, finiteness, curriculum, counters).

``Iteration(collect, learner, ...)`` is a pure ``(state, hp) -> (state, metrics)`` for any
state with the fields ``params``, ``opt_state``, ``env_state``, ``curriculum``, ``rng``,
``env_steps`` and ``iteration`` (``TrainState``, ``PhaseState``). What differs between
the trainers is passed in:

* ``collect(state, rng) -> (state, transitions [T, B])``: the envs stepped, and whatever
  the collection carries with them (PAIR's episodes in progress and stores) moved on in
  the returned state (``blocks.rollout.rollout``, ``blocks.collect.collect``).
* a ``Learner``: ``learner(state, transitions, hp, *keys) -> (state, metrics)`` updates what
  it trains with the numbers ``hp`` (``pair_jax.hyper.Hyper``; ``PPOLearner``: PPO,
  SIL's joined loss, or nothing for GCSL;
  ``trainers.awac.AWACLearner``: the replay buffer and AWAC steps), with ``keys`` PRNG
  keys of its own and ``stats_first`` saying whether the observation statistics move
  before its update (AWAC) or after it (PPO).

The metrics carry their kinds (``blocks.tree``: ``Sum``, ``Flag``, plain means).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any, Callable, Protocol

import jax

from pair_jax.blocks import ppo, sharding
from pair_jax.blocks.curriculum import curriculum_update
from pair_jax.blocks.rollout import Transition, episode_stats
from pair_jax.blocks.sil import JointBatch, joint_loss, sample_sl_batch
from pair_jax.blocks.tree import Flag, all_finite
from pair_jax.config import CurriculumConfig, PPOConfig
from pair_jax.hyper import Hyper

Collect = Callable[[Any, jax.Array], tuple[Any, Transition]]
"""``collect(state, rng) -> (state, transitions [T, B])``"""


class Learner(Protocol):
    """The update of an online iteration (see the module docstring)."""

    keys: int
    """PRNG keys it takes (split from the state's key with the collection's)"""
    stats_first: bool
    """the observation statistics move before the update (else after it)"""

    def __call__(self, state: Any, tr: Transition, hp: Hyper, *keys: jax.Array
                 ) -> tuple[Any, dict]:
        ...


@dataclass(frozen=True)
class PPOLearner:
    """PPO on the iteration's transitions (with the intrinsic reward unless ``intrinsic``
    is off); with ``joint`` SIL's SL loss on the dataset (``state.demos``) joined to it; no
    update at all with ``rl`` off (GCSL collects only)."""

    nets: Any
    cfg: PPOConfig
    intrinsic: bool = True
    joint: bool = False
    """SIL's SL loss joins PPO's (weights ``hp.sl_coef``, ``hp.sl_value_coef``)"""
    rl: bool = True
    keys: int = 1
    stats_first: bool = False

    def __call__(self, state, tr: Transition, hp: Hyper, k_update: jax.Array,
                 k_sl: jax.Array | None = None):
        if not self.rl:
            return state, {}
        cfg = self.cfg
        batch, reward_metrics = ppo.ppo_batch(self.nets, state.params, tr, cfg, hp.ppo,
                                              self.intrinsic)
        loss_fn = ppo.ppo_loss
        if self.joint:
            sl = sample_sl_batch(k_sl, state.demos, batch.obs.shape[0], hp.ppo.gamma)
            batch = JointBatch(rl=batch, sl=sl)
            loss_fn = partial(joint_loss, sl_coef=hp.sl_coef, sl_value_coef=hp.sl_value_coef,
                              log_prob_floor=hp.bc.log_prob_floor)
        params, opt_state, loss_metrics = ppo.update(
            state.params, state.opt_state, batch, k_update, self.nets,
            ppo.make_optimizer(cfg, hp.ppo), cfg, hp.ppo, loss_fn)
        return state.replace(params=params, opt_state=opt_state), {**reward_metrics,
                                                                   **loss_metrics}


@dataclass(frozen=True)
class Iteration:
    """One online iteration: ``(state, hp) -> (state, metrics)`` (see the module docstring)."""

    collect: Collect
    learner: Learner
    update_obs_stats: Callable[[Any, Any], Any]
    """``(params, obs [T, B, ...]) -> params`` (the networks' running statistics)"""
    curriculum: CurriculumConfig | None
    """the curriculum updated on the iteration's episodes (None: none)"""
    steps: int
    """env steps one iteration spends"""

    def __call__(self, state, hp: Hyper) -> tuple[Any, dict]:
        rng, k_collect, *k_learn = jax.random.split(state.rng, 2 + self.learner.keys)
        state, tr = self.collect(state, k_collect)
        tr = sharding.constrain(tr, axis=1)  # [T, B]: the envs' axis on the devices
        if self.learner.stats_first:
            state = state.replace(params=self.update_obs_stats(state.params, tr.obs))
        state, learned = self.learner(state, tr, hp, *k_learn)
        if not self.learner.stats_first:
            state = state.replace(params=self.update_obs_stats(state.params, tr.obs))
        metrics = {**episode_stats(tr), **learned,
                   "finite_params": Flag(all_finite(state.params))}
        cur_state, env_state = state.curriculum, state.env_state
        if self.curriculum is not None:
            cur_state, env_state = curriculum_update(self.curriculum, cur_state, env_state, tr,
                                                     hp.curriculum)
        state = state.replace(env_state=env_state, curriculum=cur_state, rng=rng,
                              env_steps=state.env_steps + self.steps,
                              iteration=state.iteration + 1)
        return state, metrics
