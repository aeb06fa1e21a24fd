"""One phase as one compiled program: online phase -> augmentation -> offline phase.

A phase of PAIR (Algorithm 1, Appendix B.3):

1. **Online** (``online_phase``: ``PPOOnline.iteration`` scanned ``N_online / batch``
   times): collect
   ``num_envs x unroll_length`` transitions, assembling whole episodes on the way
   (successes into the dataset, failures into the failure buffer), then one PPO
   update with the intrinsic reward (``blocks.ppo.ppo_batch``).
2. **Augment** (``blocks.augment.augment``): relabel the failed episodes to reached goals, reduce the
   failed tasks (CEM sub-goal search, two-segment execution from the restored first
   state) and add the results to the dataset. Reduction's env steps count toward
   ``env_steps`` and are also counted apart (``reduction_steps``).
3. **Offline** (``trainer.offline_step``, by default ``awbc_offline`` =
   ``blocks.bc.offline_bc``): ``M_epoch`` epochs of advantage-weighted BC in minibatches of
   ``m`` transitions, weight ``exp((R - V) / beta)`` with ``R - V`` the GAE
   advantage of the critic as it stood after the online phase; only the policy is
   trained, with its own Adam state.

The trainer is composed of parts that ``pair_jax.trainers.parts`` picks from the
algorithm's switches: the networks with their collection (``collect``, or phasic DT's
``collect_dt`` on episode contexts), the online learner (``PPOOnline`` here, or
``pair_jax.trainers.awac.AWACOnline`` with its replay buffer) and the offline step
(``step(trainer, state, dataset, rng) -> (state, metrics)``: ``awbc_offline`` here,
AWAC's or DT's). With ``pair.warm_start`` the run's initial state already holds a random policy's
demonstrations and the policy after one offline step on them
(``pair_jax.blocks.warm_start``).

The dataset is rebuilt every phase (only the latest phase's data) unless the
algorithm or ``pair.keep_dataset`` keeps it. With a curriculum and
``pair.offline_start_level`` > 1, augmentation and the offline phase are skipped
(``lax.cond``; metric ``offline/active``) while the level is below it. The
algorithms of ``pair_jax.algorithms`` switch these blocks on and off: GCSL collects
without PPO updates and clones without weights; SIL / SIR have no offline phase but
join an SL loss on the dataset to PPO's, and their "phase" is a single PPO iteration
followed by augmentation.

Everything that evolves lives in ``PhaseState`` (parameters, both optimisers, env
states, the episodes in progress, both stores, RNG, counters), so the run resumes
exactly from a checkpoint of it. Shapes are static: the stores have fixed
capacities with validity masks, and memory does not grow with the number of phases.
"""

from __future__ import annotations

from functools import partial
from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from pair_jax import algorithms
from pair_jax.blocks import ppo, sharding, warm_start
from pair_jax.blocks.augment import ActFn, ValueFn, augment
from pair_jax.blocks.bc import make_bc_optimizer, offline_bc
from pair_jax.blocks.curriculum import CurriculumState, curriculum_metrics
from pair_jax.blocks.episodes import (
    EpisodeAssembler,
    EpisodeStore,
    assembler_init,
    episode_start,
    store_clear,
    store_init,
)
from pair_jax.blocks.rollout import episode_stats
from pair_jax.blocks.sil import JointBatch, joint_loss, sample_sl_batch
from pair_jax.blocks.tree import all_finite, strong_types, summarize
from pair_jax.config import TrainConfig
from pair_jax.trainers.base import Trainer


@struct.dataclass
class PhaseState:
    """Everything a phasic run carries from one phase to the next.

    Attributes:
      params, opt_state: networks and PPO's optimiser state (as ``TrainState``).
      bc_opt_state: the offline phase's own Adam state (policy parameters only).
      env_state: the ``num_envs`` auto-resetting envs.
      assembler: the episode in progress in each env slot.
      demos: the demonstration dataset (``EpisodeStore``).
      failures: the failure buffer (``EpisodeStore``).
      rng: PRNG key.
      env_steps: samples spent so far, reduction's included (int32).
      iteration: PPO iterations (online collection rounds) so far (int32).
      phase: phases so far (int32).
      reduction_steps: samples spent by task reduction so far (int32).
      curriculum: the curriculum's state (None without one).
      replay: phasic AWAC's replay buffer (None for the other algorithms).
    """

    params: Any
    opt_state: Any
    bc_opt_state: Any
    env_state: Any
    assembler: EpisodeAssembler
    demos: EpisodeStore
    failures: EpisodeStore
    rng: jax.Array
    env_steps: jax.Array
    iteration: jax.Array
    phase: jax.Array
    reduction_steps: jax.Array
    curriculum: CurriculumState | None = None
    replay: Any = None
    """the online learner's replay buffer (phasic AWAC's ``blocks.replay.Replay``; None)"""


def awbc_offline(trainer: "PhaseTrainer", ps: PhaseState, demos: EpisodeStore, rng: jax.Array
                 ) -> tuple[PhaseState, dict]:
    """The offline step of PAIR and its ablations: ``offline_bc`` on ``demos`` (weighted
    unless the algorithm clones plainly), the policy and ``bc_opt_state`` updated."""
    cfg = trainer.cfg
    params, bc_opt_state, metrics = offline_bc(
        trainer.nets, trainer.bc_optimizer, ps.params, ps.bc_opt_state, demos, rng, cfg.pair.bc,
        cfg.ppo.gamma, cfg.ppo.gae_lambda, trainer.algo.weighted_bc,
    )
    return ps.replace(params=params, bc_opt_state=bc_opt_state), metrics


OfflineStep = Callable[["PhaseTrainer", PhaseState, EpisodeStore, jax.Array],
                       tuple[PhaseState, dict]]
"""``step(trainer, state, dataset, rng) -> (state, metrics)``: one offline phase on the
dataset, returning the state with whatever it trained"""


Collect = Callable[..., tuple]
"""``collect(auto_env, nets, params, env_state, asm, demos, failures, rng, length) ->
(env_state, asm, demos, failures, transitions [length, B])`` (``blocks.collect``)"""


class PPOOnline:
    """The online learner of PAIR and the baselines but phasic AWAC: PPO with the
    intrinsic reward (with SIL's SL loss joined for sil / sir; no update for gcsl)."""

    def __init__(self, cfg: TrainConfig, nets: Any):
        del cfg, nets  # nothing of its own: it trains with the trainer's optimizer

    def init(self, trainer: "PhaseTrainer", ps: PhaseState, rng: jax.Array) -> PhaseState:
        """The fresh state as it is (PPO's parameters and optimiser)."""
        return ps

    def iteration(self, trainer: "PhaseTrainer", ps: PhaseState) -> tuple[PhaseState, dict]:
        """One online round: collect ``num_envs x unroll_length``, route episodes, then
        a PPO update (with the joined SL loss for sil / sir; none for gcsl)."""
        cfg, algo = trainer.cfg.ppo, trainer.algo
        rng, k_roll, k_update, k_sl = jax.random.split(ps.rng, 4)
        env_state, asm, demos, failures, tr = trainer.collect(ps, k_roll, cfg.unroll_length)
        tr = sharding.constrain(tr, axis=1)  # [T, B]: the envs' axis on the devices
        params, opt_state = ps.params, ps.opt_state
        metrics = episode_stats(tr)
        if algo.online_rl:
            batch, reward_metrics = ppo.ppo_batch(trainer.nets, params, tr, cfg, trainer.alpha)
            loss_fn = ppo.ppo_loss
            if algo.joint_sl:
                p = trainer.cfg.pair
                sl = sample_sl_batch(k_sl, demos, batch.obs.shape[0], cfg.gamma)
                batch = JointBatch(rl=batch, sl=sl)
                loss_fn = partial(joint_loss, sl_coef=p.sl_coef, sl_value_coef=p.sl_value_coef,
                                  log_prob_floor=p.bc.log_prob_floor)
            params, opt_state, loss_metrics = ppo.update(
                params, opt_state, batch, k_update, trainer.nets, trainer.optimizer, cfg, loss_fn
            )
            metrics.update({**reward_metrics, **loss_metrics})
        params = trainer.nets.update_obs_stats(params, tr.obs)
        metrics["finite_params"] = all_finite(params)
        cur_state, env_state = trainer.advance_curriculum(ps.curriculum, env_state, tr)
        ps = ps.replace(
            params=params,
            opt_state=opt_state,
            env_state=env_state,
            curriculum=cur_state,
            assembler=asm,
            demos=demos,
            failures=failures,
            rng=rng,
            env_steps=ps.env_steps + trainer.steps_per_iteration,
            iteration=ps.iteration + 1,
        )
        return ps, metrics


# ----------------------------------------------------------------------- trainer
class PhaseTrainer(Trainer):
    """The trainer of every algorithm but ppo: a compiled call is a whole phase.

    Same interface as ``Trainer`` (``init``, ``train_call``, ``evaluate``,
    ``abstract_state``); the state is a ``PhaseState``. ``collect``, ``online`` and
    ``offline`` are the parts (see the module docstring).
    """

    sharded_fields = ("env_state", "assembler", "demos.data", "demos.valid", "failures.data",
                      "failures.valid")

    def __init__(self, cfg: TrainConfig, env, nets, collect: Collect, online: Any,
                 offline: OfflineStep):
        super().__init__(cfg, env, nets)
        self.algo = algorithms.resolve(cfg)
        self.alpha = algorithms.intrinsic_alpha(cfg)
        self.online_iterations = algorithms.online_iterations(cfg)
        self.bc_optimizer = make_bc_optimizer(cfg.pair.bc)
        self._collect = collect
        self.online = online
        self._offline_step = offline

    # ------------------------------------------------------------ pure parts
    def init(self, rng: jax.Array) -> PhaseState:
        """A fresh run (``initial_state``), warm-started if ``pair.warm_start.enabled``."""
        state = self.initial_state(rng)
        if self.cfg.pair.warm_start.enabled:
            state = self.warm_start(state)
        return strong_types(state)  # as train_call's outputs and restored checkpoints

    def warm_start(self, ps: PhaseState) -> PhaseState:
        """The dataset replaced by a random policy's demonstrations (``blocks.warm_start``),
        then one offline step on it (the run "starts from the offline phase")."""
        cfg = self.cfg
        rng, k_build, k_offline = jax.random.split(ps.rng, 3)
        demos, metrics = warm_start.build(self.env, self.auto_env, self.nets.dist,
                                          store_clear(ps.demos), k_build, cfg.pair.warm_start,
                                          algorithms.warm_start_transitions(cfg),
                                          cfg.pair.relabel.strategy)
        ps, _ = self.offline_step(ps.replace(demos=demos, rng=rng), demos, k_offline)
        if cfg.pair.warm_start.count_samples:
            ps = ps.replace(env_steps=ps.env_steps + metrics["warm_start/env_steps"])
        return ps

    def offline_step(self, ps: PhaseState, demos: EpisodeStore, rng: jax.Array
                     ) -> tuple[PhaseState, dict]:
        """The algorithm's offline step on ``demos``."""
        return self._offline_step(self, ps, demos, rng)

    def initial_state(self, rng: jax.Array) -> PhaseState:
        """A fresh run: new parameters and envs (``Trainer.fresh``), empty stores, then
        whatever the online learner adds (AWAC: critics, replay buffer)."""
        ts = self.fresh(rng)
        env, caps = self.env, self.cfg.pair.stores
        start = jax.vmap(partial(episode_start, env))(ts.env_state)
        shape, dtype = self.nets.dist.action_shape_dtype()
        obs, action = ts.env_state.obs[0], jnp.zeros(shape, dtype)
        goal, snapshot = start.goal[0], jax.tree.map(lambda x: x[0], start.snapshot)
        length = env.episode_length

        def store(capacity):
            return store_init(capacity, length, obs, action, goal, snapshot)

        zero = jnp.zeros((), jnp.int32)
        state = PhaseState(
            params=ts.params,
            opt_state=ts.opt_state,
            bc_opt_state=self.bc_optimizer.init(ts.params["policy"]),
            env_state=ts.env_state,
            assembler=assembler_init(start, length, obs, action),
            demos=store(caps.demo_capacity),
            failures=store(caps.failure_capacity),
            rng=ts.rng,
            env_steps=ts.env_steps,
            iteration=ts.iteration,
            phase=zero,
            reduction_steps=zero,
            curriculum=ts.curriculum,
        )
        return self.online.init(self, state, rng)

    def collect(self, ps: PhaseState, rng: jax.Array, length: int):
        """``length`` steps of every env with the current policy, episodes routed to the
        stores: ``(env_state, assembler, demos, failures, transitions [length, B])``."""
        return self._collect(self.auto_env, self.nets, ps.params, ps.env_state, ps.assembler,
                             ps.demos, ps.failures, rng, length)

    def iteration(self, ps: PhaseState) -> tuple[PhaseState, dict]:
        """One online round of the online learner."""
        return self.online.iteration(self, ps)

    def act_fn(self, params) -> ActFn:
        """The policy as task reduction executes it."""
        deterministic = self.cfg.pair.reduction.deterministic
        return lambda obs, key: self.nets.act(params, obs, key, deterministic)[:2]

    def value_fn(self, params) -> ValueFn:
        """The sparse-reward value ``V_s`` that task reduction maximises."""
        return lambda obs: self.nets.values(params, obs)[1]

    def phase(self, ps: PhaseState) -> tuple[PhaseState, dict]:
        """Online phase -> augmentation -> offline phase (see the module docstring)."""
        algo, pcfg = self.algo, self.cfg.pair
        ps = ps.replace(
            demos=ps.demos if algo.keep_dataset else store_clear(ps.demos),
            failures=store_clear(ps.failures),
        )
        ps, metrics = self.online_phase(ps)
        rng, k_augment, k_bc = jax.random.split(ps.rng, 3)

        def augment_and_offline(ps):
            demos, out, steps = augment(
                self.env, self.act_fn(ps.params), self.value_fn(ps.params), ps.demos,
                ps.failures, k_augment, algo, pcfg,
            )
            if algo.offline_bc:
                ps, offline_metrics = self.offline_step(ps, demos, k_bc)
                out = {**out, **offline_metrics}
            return ps, demos, out, steps

        if self.curriculum is not None and pcfg.offline_start_level > 1:
            # the authors' stacking: nothing but PPO below the start level
            on = ps.curriculum.level >= pcfg.offline_start_level
            shapes = jax.eval_shape(augment_and_offline, ps)[2]
            zeros = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)
            ps, demos, aug_metrics, steps = jax.lax.cond(
                on, augment_and_offline,
                lambda ps: (ps, ps.demos, zeros, jnp.zeros((), jnp.int32)), ps)
            metrics["offline/active"] = on.astype(jnp.float32)
        else:
            ps, demos, aug_metrics, steps = augment_and_offline(ps)
        metrics.update(aug_metrics)
        if algo.offline_bc:
            metrics["finite_params"] = metrics["finite_params"] & all_finite(ps.params)
        ps = ps.replace(
            demos=demos,
            rng=rng,
            env_steps=ps.env_steps + steps,
            phase=ps.phase + 1,
            reduction_steps=ps.reduction_steps + steps,
        )
        metrics.update({"phase": ps.phase, "reduction_steps": ps.reduction_steps})
        return ps, metrics

    def online_phase(self, ps: PhaseState) -> tuple[PhaseState, dict]:
        """The online phase's PPO iterations and their summarised metrics.

        ``online_iterations`` of them (a ``scan``), or with ``pair.online_adaptive`` a
        ``while_loop`` that also stops after the first iteration whose curriculum
        update raised ``switch_offline`` (at least one iteration runs: the flag left
        by the previous phase's last update does not count). ``online/iterations``
        says how many ran.
        """
        n = self.online_iterations
        if not (self.cfg.pair.online_adaptive and self.curriculum is not None and self.algo.phasic):
            ps, online = jax.lax.scan(lambda s, _: self.iteration(s), ps, None, length=n)
            return ps, {**summarize(online), "online/iterations": jnp.asarray(n, jnp.int32)}

        # running sums of the metrics (flags: and-ed), as ``summarize`` reduces them
        start = {k: jnp.full(x.shape, k.startswith("finite"), x.dtype)
                 for k, x in jax.eval_shape(self.iteration, ps)[1].items()}

        def go_on(carry):
            ps, i, _ = carry
            return (i == 0) | ((i < n) & ~ps.curriculum.switch_offline)

        def body(carry):
            ps, i, sums = carry
            ps, m = self.iteration(ps)
            sums = {k: sums[k] & m[k] if k.startswith("finite") else sums[k] + m[k] for k in m}
            return ps, i + 1, sums

        ps, count, sums = jax.lax.while_loop(go_on, body, (ps, jnp.zeros((), jnp.int32), start))
        metrics = {k: v if k.startswith("finite") or k in ("episodes", "successes")
                   else v / count.astype(jnp.float32) for k, v in sums.items()}
        return ps, {**metrics, "online/iterations": count}

    def _train_call(self, ps: PhaseState):
        n = algorithms.phases_per_call(self.cfg)
        if n == 1:
            ps, metrics = self.phase(ps)
        else:
            ps, metrics = jax.lax.scan(lambda s, _: self.phase(s), ps, None, length=n)
            last = {k: metrics[k][-1] for k in ("phase", "reduction_steps")}
            metrics = {**summarize(metrics), **last}
        return ps, {**metrics, **curriculum_metrics(self.curriculum, ps.curriculum)}

