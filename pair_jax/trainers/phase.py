"""One phase as one compiled program: online phase -> augmentation -> offline phase.

A phase of PAIR (Algorithm 1, Appendix B.3):

1. **Online** (``online_phase``: the shared ``trainers.iteration.Iteration`` with
   ``PPOOnline``'s learner, scanned ``N_online / batch`` times): collect
   ``num_envs x unroll_length`` transitions, assembling whole episodes on the way
   (successes into the dataset, failures into the failure buffer), then one PPO
   update with the intrinsic reward (``blocks.ppo.ppo_batch``).
2. **Augment** (``blocks.augment.augment``): relabel the failed episodes to reached goals, reduce the
   failed tasks (CEM sub-goal search, two-segment execution from the restored first
   state) and add the results to the dataset. Reduction's env steps count toward
   ``env_steps`` and are also counted apart (``reduction_steps``).
3. **Offline** (``trainer.offline``, by default ``awbc_offline``'s ``BCOffline`` =
   ``blocks.bc.offline_bc``): ``M_epoch`` epochs of advantage-weighted BC in minibatches of
   ``m`` transitions, weight ``exp((R - V) / beta)`` with ``R - V`` the GAE
   advantage of the critic as it stood after the online phase; only the policy is
   trained, with its own Adam state.

The trainer is composed of parts that ``pair_jax.trainers.parts`` picks from the
algorithm's switches: the networks with their collection (``collect``, or phasic DT's
``collect_dt`` on episode contexts), the online learner (``PPOOnline`` here, or
``pair_jax.trainers.awac.AWACOnline`` with its replay buffer) and the offline step
(``step(state, dataset, rng, hp) -> (state, metrics)``: ``awbc_offline`` here, AWAC's
or DT's, each built from what it reads; ``hp`` the numbers, ``pair_jax.hyper.Hyper``).
Each part takes the state and returns it: the collection moves the envs, episodes in
progress and stores (``PhaseState.collection``, a ``blocks.collect.Collection``) together. With ``pair.warm_start`` the run's initial state already holds a random policy's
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

from dataclasses import dataclass
from functools import partial
from typing import Any, Callable, Protocol

import jax
import jax.numpy as jnp
from flax import struct

from pair_jax import algorithms
from pair_jax.blocks import warm_start
from pair_jax.blocks.augment import ActFn, ValueFn, augment
from pair_jax.blocks.bc import make_bc_optimizer, offline_bc
from pair_jax.blocks.collect import Collection
from pair_jax.blocks.curriculum import CurriculumState, curriculum_metrics
from pair_jax.blocks.episodes import (
    EpisodeAssembler,
    EpisodeStore,
    assembler_init,
    episode_start,
    store_clear,
    store_init,
)
from pair_jax.blocks.tree import Flag, Last, Sum, all_finite, strong_types, summarize, values
from pair_jax.config import BCConfig, TrainConfig
from pair_jax.hyper import Hyper
from pair_jax.trainers.base import Trainer
from pair_jax.trainers.iteration import Iteration, PPOLearner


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

    @property
    def collection(self) -> Collection:
        """What collection carries: the envs, the episodes in progress, both stores."""
        return Collection(self.env_state, self.assembler, self.demos, self.failures)

    def with_collection(self, c: Collection) -> "PhaseState":
        """The state with the collection ``c``'s envs, episodes in progress and stores."""
        return self.replace(env_state=c.env_state, assembler=c.assembler, demos=c.demos,
                            failures=c.failures)


CollectFn = Callable[..., tuple[Collection, Any]]
"""``collect(auto_env, nets, params, collection, rng, length) -> (collection,
transitions [length, B])`` (``blocks.collect``)"""


def collect_into(collect: CollectFn, auto_env, nets, length: int, ps: PhaseState,
                 rng: jax.Array) -> tuple[PhaseState, Any]:
    """``length`` steps of ``collect`` with the state's policy, the state's collection
    moved on: ``(state, transitions [length, B])`` (an ``Iteration``'s collection)."""
    c, tr = collect(auto_env, nets, ps.params, ps.collection, rng, length)
    return ps.with_collection(c), tr


class OfflineStep(Protocol):
    """One offline phase on the dataset: ``step(state, dataset, rng, hp) -> (state,
    metrics)``, the state returned with whatever it trained; ``init(params, hp)`` is its
    optimiser's state (``PhaseState.bc_opt_state``)."""

    def init(self, params, hp: Hyper) -> Any:
        ...

    def __call__(self, ps: PhaseState, demos: EpisodeStore, rng: jax.Array, hp: Hyper
                 ) -> tuple[PhaseState, dict]:
        ...


@dataclass(frozen=True)
class BCOffline:
    """The offline step of PAIR, its ablations and phasic DT: ``offline_bc`` on the
    dataset (weighted unless ``weighted`` is off), the policy and ``bc_opt_state``
    updated; ``inputs(demos, idx)``: the policy's inputs of dataset steps (DT's
    contexts; None: the stored observations)."""

    nets: Any
    cfg: BCConfig
    weighted: bool
    inputs: Callable[[EpisodeStore, jax.Array], Any] | None = None

    def init(self, params, hp: Hyper) -> Any:
        return make_bc_optimizer(self.cfg, hp.bc).init(params["policy"])

    def __call__(self, ps: PhaseState, demos: EpisodeStore, rng: jax.Array, hp: Hyper
                 ) -> tuple[PhaseState, dict]:
        inputs = None if self.inputs is None else partial(self.inputs, demos)
        params, bc_opt_state, metrics = offline_bc(
            self.nets, make_bc_optimizer(self.cfg, hp.bc), ps.params, ps.bc_opt_state, demos,
            rng, self.cfg, hp.ppo.gamma, hp.ppo.gae_lambda, self.weighted, hp.bc,
            inputs=inputs)
        return ps.replace(params=params, bc_opt_state=bc_opt_state), metrics


def awbc_offline(cfg: TrainConfig, nets: Any, online: Any) -> BCOffline:
    """PAIR's offline step: advantage-weighted BC (plain BC where the algorithm clones
    without weights, e.g. GCSL)."""
    del online  # BC has its own optimiser
    return BCOffline(nets, cfg.pair.bc, algorithms.plan(cfg).algo.weighted_bc)


class PPOOnline:
    """The online learner of PAIR and the baselines but phasic AWAC: PPO with the
    intrinsic reward (with SIL's SL loss joined for sil / sir; no update for gcsl)."""

    def __init__(self, cfg: TrainConfig, env, nets: Any, optimizer: Any):
        del env  # nothing of its own to initialise
        algo = algorithms.plan(cfg).algo
        self.unroll_length = cfg.ppo.unroll_length
        del optimizer  # the learner builds PPO's from each lane's numbers
        self.learner = PPOLearner(nets, cfg.ppo, algo.intrinsic, joint=algo.joint_sl,
                                  rl=algo.online_rl, keys=2)

    def init(self, ps: PhaseState, rng: jax.Array) -> PhaseState:
        """The fresh state as it is (PPO's parameters and optimiser)."""
        return ps


# ----------------------------------------------------------------------- trainer
class PhaseTrainer(Trainer):
    """The trainer of every algorithm but ppo: a compiled call is a whole phase.

    Same interface as ``Trainer`` (``init``, ``step``, ``program``); the state is a
    ``PhaseState``.
    ``collect_fn``, ``online`` and ``offline`` are the parts (see the module docstring),
    ``iteration`` the shared ``Iteration`` built from them.
    """

    sharded_fields = ("env_state", "assembler", "demos.data", "demos.valid", "failures.data",
                      "failures.valid")

    def __init__(self, cfg: TrainConfig, env, nets, collect: CollectFn, online: Any,
                 offline: OfflineStep, optimizer: Any = None):
        super().__init__(cfg, env, nets, optimizer)
        self.algo = self.plan.algo
        self.online_iterations = self.plan.online_iterations
        self.collect_fn = collect
        self.online = online
        self.offline = offline
        self.iteration = Iteration(
            collect=partial(collect_into, collect, self.auto_env, nets, online.unroll_length),
            learner=online.learner, update_obs_stats=nets.update_obs_stats,
            curriculum=self.curriculum, steps=self.steps_per_iteration)
        """one online round of the online learner: ``(state, hp) -> (state, metrics)``"""

    # ------------------------------------------------------------ pure parts
    def init(self, rng: jax.Array, hp: Hyper, warm: bool = True) -> PhaseState:
        """A fresh run: new parameters and envs (``Trainer.init``), empty stores, then
        whatever the online learner adds (AWAC: critics, replay buffer); warm-started if
        ``pair.warm_start.enabled`` and ``warm``."""
        ts = super().init(rng, hp)
        env, caps = self.env, self.cfg.pair.stores
        start = jax.vmap(partial(episode_start, env))(ts.env_state)
        shape, dtype = self.nets.dist.action_shape_dtype()
        obs, action = ts.env_state.obs[0], jnp.zeros(shape, dtype)
        goal, snapshot = start.goal[0], jax.tree.map(lambda x: x[0], start.snapshot)
        length = env.episode_length

        def store(capacity):
            return store_init(capacity, length, obs, action, goal, snapshot)

        zero = jnp.zeros((), jnp.int32)
        state = self.online.init(PhaseState(
            params=ts.params,
            opt_state=ts.opt_state,
            bc_opt_state=self.offline.init(ts.params, hp),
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
        ), rng)
        if warm and self.cfg.pair.warm_start.enabled:
            state = self.warm_start(state, hp)
        return strong_types(state)  # as step's outputs and restored checkpoints

    def warm_start(self, ps: PhaseState, hp: Hyper) -> PhaseState:
        """The dataset replaced by a random policy's demonstrations (``blocks.warm_start``),
        then one offline step on it (the run "starts from the offline phase")."""
        cfg = self.cfg
        rng, k_build, k_offline = jax.random.split(ps.rng, 3)
        demos, metrics = warm_start.build(self.env, self.auto_env, self.nets.dist,
                                          store_clear(ps.demos), k_build, cfg.pair.warm_start,
                                          self.plan.warm_start_transitions,
                                          cfg.pair.relabel.strategy)
        ps, _ = self.offline(ps.replace(demos=demos, rng=rng), demos, k_offline, hp)
        if cfg.pair.warm_start.count_samples:
            ps = ps.replace(env_steps=ps.env_steps + metrics["warm_start/env_steps"])
        return ps

    def collect(self, ps: PhaseState, rng: jax.Array, length: int) -> tuple[PhaseState, Any]:
        """``length`` steps of every env with the current policy, episodes routed to the
        stores: ``(state, transitions [length, B])``."""
        return collect_into(self.collect_fn, self.auto_env, self.nets, length, ps, rng)

    def act_fn(self, params) -> ActFn:
        """The policy as task reduction executes it."""
        deterministic = self.cfg.pair.reduction.deterministic
        return lambda obs, key: self.nets.act(params, obs, key, deterministic)[:2]

    def value_fn(self, params) -> ValueFn:
        """The sparse-reward value ``V_s`` that task reduction maximises."""
        return lambda obs: self.nets.values(params, obs)[1]

    def phase(self, ps: PhaseState, hp: Hyper) -> tuple[PhaseState, dict]:
        """Online phase -> augmentation -> offline phase (see the module docstring)."""
        algo, pcfg = self.algo, self.cfg.pair
        ps = ps.replace(
            demos=ps.demos if algo.keep_dataset else store_clear(ps.demos),
            failures=store_clear(ps.failures),
        )
        ps, metrics = self.online_phase(ps, hp)
        rng, k_augment, k_bc = jax.random.split(ps.rng, 3)

        def augment_and_offline(ps):
            demos, out, steps = augment(
                self.env, self.act_fn(ps.params), self.value_fn(ps.params), ps.demos,
                ps.failures, k_augment, algo, pcfg, hp,
            )
            if algo.offline_bc:
                ps, offline_metrics = self.offline(ps, demos, k_bc, hp)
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
            metrics["finite_params"] = Flag(metrics["finite_params"].value & all_finite(ps.params))
        ps = ps.replace(
            demos=demos,
            rng=rng,
            env_steps=ps.env_steps + steps,
            phase=ps.phase + 1,
            reduction_steps=ps.reduction_steps + steps,
        )
        metrics.update({"phase": Last(ps.phase), "reduction_steps": Last(ps.reduction_steps)})
        return ps, metrics

    def online_phase(self, ps: PhaseState, hp: Hyper) -> tuple[PhaseState, dict]:
        """The online phase's PPO iterations and their summarised metrics.

        ``online_iterations`` of them (a ``scan``), or with ``pair.online_adaptive`` a
        ``while_loop`` that also stops after the first iteration whose curriculum
        update raised ``switch_offline`` (at least one iteration runs: the flag left
        by the previous phase's last update does not count). ``online/iterations``
        says how many ran.
        """
        n = self.online_iterations
        if not (self.cfg.pair.online_adaptive and self.curriculum is not None and self.algo.phasic):
            ps, online = jax.lax.scan(lambda s, _: self.iteration(s, hp), ps, None, length=n)
            return ps, {**summarize(online), "online/iterations": jnp.asarray(n, jnp.int32)}

        # running sums of the metrics (flags: and-ed), as ``summarize`` reduces them
        shapes = jax.eval_shape(self.iteration, ps, hp)[1]
        start = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)
        start = {k: Flag(~v.value) if isinstance(v, Flag) else v for k, v in start.items()}

        def go_on(carry):
            ps, i, _ = carry
            return (i == 0) | ((i < n) & ~ps.curriculum.switch_offline)

        def body(carry):
            ps, i, sums = carry
            ps, m = self.iteration(ps, hp)
            sums = {k: Flag(sums[k].value & m[k].value) if isinstance(m[k], Flag)
                    else jax.tree.map(jnp.add, sums[k], m[k]) for k in m}
            return ps, i + 1, sums

        ps, count, sums = jax.lax.while_loop(go_on, body, (ps, jnp.zeros((), jnp.int32), start))
        metrics = {k: v if isinstance(v, (Sum, Flag)) else v / count.astype(jnp.float32)
                   for k, v in sums.items()}
        return ps, {**metrics, "online/iterations": count}

    def step(self, ps: PhaseState, hp: Hyper):
        """``plan.phases_per_call`` phases: ``(state, metrics of the call)``."""
        n = self.plan.phases_per_call
        if n == 1:
            ps, metrics = self.phase(ps, hp)
        else:
            ps, metrics = jax.lax.scan(lambda s, _: self.phase(s, hp), ps, None, length=n)
            metrics = summarize(metrics)
        return ps, {**values(metrics), **curriculum_metrics(self.curriculum, ps.curriculum)}

