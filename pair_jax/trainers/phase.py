"""One phase as one compiled program: online phase -> augmentation -> offline phase.

A phase of PAIR (Algorithm 1, Appendix B.3):

1. **Online** (``online_iteration``, scanned ``N_online / batch`` times): collect
   ``num_envs x unroll_length`` transitions, assembling whole episodes on the way
   (successes into the dataset, failures into the failure buffer), then one PPO
   update with the intrinsic reward (``train.ppo_batch``).
2. **Augment** (``augment``): relabel the failed episodes to reached goals, reduce the
   failed tasks (CEM sub-goal search, two-segment execution from the restored first
   state) and add the results to the dataset. Reduction's env steps count toward
   ``env_steps`` and are also counted apart (``reduction_steps``).
3. **Offline** (``trainer.offline_step``, by default ``awbc_offline`` =
   ``offline_bc``): ``M_epoch`` epochs of advantage-weighted BC in minibatches of
   ``m`` transitions, weight ``exp((R - V) / beta)`` with ``R - V`` the GAE
   advantage of the critic as it stood after the online phase; only the policy is
   trained, with its own Adam state.

The offline step is pluggable: ``OFFLINE_STEPS`` maps ``Algorithm.offline`` to a
function ``step(trainer, state, dataset, rng) -> (state, metrics)``; phasic AWAC
(``pair_jax.awac``) and phasic DT (``pair_jax.dt``) register theirs there and
subclass ``PhaseTrainer`` for what else differs (AWAC's online learner, DT's
context-conditioned policy); ``trainer_class`` picks the class. With
``pair.warm_start`` the run's initial state already holds a random policy's
demonstrations and the policy after one offline step on them
(``pair_jax.warm_start``).

The dataset is rebuilt every phase (only the latest phase's data) unless the
algorithm or ``pair.keep_dataset`` keeps it. The algorithms of ``pair_jax.algorithms``
switch these blocks on and off: GCSL collects without PPO updates and clones
without weights; SIL / SIR have no offline phase but join an SL loss on the dataset
to PPO's, and their "phase" is a single PPO iteration followed by augmentation.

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
import optax
from flax import struct

from envs_mjx.base import GoalEnv
from pair_jax import algorithms, bc, parallel, ppo, reduction, relabel, warm_start
from pair_jax.algorithms import Algorithm
from pair_jax.config import (
    BCConfig,
    ConfigError,
    PAIRConfig,
    PPOConfig,
    ReductionConfig,
    TrainConfig,
)
from pair_jax.episodes import (
    NUM_PROVENANCES,
    ONLINE,
    REDUCTION,
    EpisodeAssembler,
    EpisodeStore,
    assembler_init,
    episode_start,
    provenance_counts,
    record_env_step,
    route_finished,
    store_add,
    store_clear,
    store_init,
    store_valid_steps,
)
from pair_jax.networks import Networks
from pair_jax.rollout import env_step, episode_stats
from pair_jax.curriculum import LEVEL_KEY, CurriculumState
from pair_jax.train import (
    Trainer,
    all_finite,
    curriculum_metrics,
    ppo_batch,
    strong_types,
    summarize,
)

PROVENANCE_NAMES = ("online", "relabeled", "reduction")
"""metric names of the provenance codes ``ONLINE``, ``RELABELED``, ``REDUCTION``"""
assert len(PROVENANCE_NAMES) == NUM_PROVENANCES

ActFn = Callable[[jax.Array, jax.Array], tuple[Any, jax.Array]]
"""``(obs [N, O], rng) -> (policy_action [N, ...], env_action [N, A])``"""
ValueFn = Callable[[jax.Array], jax.Array]
"""``obs [..., O] -> V_s [...]``"""
InputFn = Callable[[jax.Array], Any]
"""flat dataset step indices ``[m]`` -> the policy's input for those steps"""

_VALUE_CHUNK = 65536
"""observations per critic call when valuing a whole dataset (bounds memory)"""
_BC_STEP_METRICS = ("loss/bc", "bc/nll", "bc/entropy", "bc/grad_norm")
"""what ``bc_step`` reports (averaged over the offline phase)"""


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


# ------------------------------------------------------- SL joined to PPO (SIL)
@struct.dataclass
class SLBatch:
    """Demonstration transitions for the SL loss joined to PPO's, ``[N, ...]``.

    Attributes:
      obs, action: stored observation and action.
      ret: discounted Monte-Carlo return of the (successful) demonstration.
      mask: the transition is real (False when the dataset is empty).
    """

    obs: jax.Array
    action: jax.Array
    ret: jax.Array
    mask: jax.Array


@struct.dataclass
class JointBatch:
    """A PPO batch with as many demonstration transitions; ``ppo.update`` shuffles and
    splits both into the same minibatches."""

    rl: ppo.Batch
    sl: SLBatch

    @property
    def obs(self) -> jax.Array:
        return self.rl.obs


def sample_sl_batch(rng: jax.Array, demos: EpisodeStore, num: int, gamma: float) -> SLBatch:
    """``num`` transitions drawn uniformly (with replacement) from the valid steps.

    Every stored demonstration succeeds at its last step, so the return of step ``t``
    of an episode of length ``n`` is ``gamma^(n - 1 - t)``.
    """
    valid = store_valid_steps(demos).reshape(-1)
    length = demos.data.max_length
    count = jnp.sum(valid.astype(jnp.int32))
    (index,) = jnp.nonzero(valid, size=valid.shape[0], fill_value=0)
    flat = index[jax.random.randint(rng, (num,), 0, jnp.maximum(count, 1))]
    episode, t = flat // length, flat % length
    ret = gamma ** (demos.data.length[episode] - 1 - t).astype(jnp.float32)
    return SLBatch(
        obs=demos.data.obs[episode, t],
        action=demos.data.action[episode, t],
        ret=ret,
        mask=jnp.broadcast_to(count > 0, (num,)),
    )


def sil_loss(params, nets: Networks, sl: SLBatch, value_coef: float, log_prob_floor: float):
    """Self-imitation loss (Oh et al., 2018) on demonstrations, ``[N]``.

    ``-mean(max(R - V_s, 0) * log pi) + value_coef * mean(0.5 * max(R - V_s, 0)^2)``
    with ``V_s`` the sparse-reward head. Returns ``(loss, metrics)``.
    """
    out = nets.policy_out(params, sl.obs)
    log_prob = nets.dist.log_prob(out, sl.action)
    _, value = nets.values(params, sl.obs)
    gap = jnp.maximum(sl.ret - value, 0.0)
    policy_loss, m = bc.bc_loss(log_prob, jnp.zeros_like(log_prob), gap, sl.mask, 0.0,
                                log_prob_floor)
    mask = sl.mask.astype(jnp.float32)
    value_loss = 0.5 * jnp.sum(mask * gap**2) / jnp.maximum(jnp.sum(mask), 1.0)
    loss = policy_loss + value_coef * value_loss
    return loss, {"loss/sl": loss, "loss/sl_value": value_loss,
                  "sl/weight_mean": m["bc_weight_mean"]}


def joint_loss(params, nets: Networks, mb: JointBatch, cfg: PPOConfig, sl_coef: float,
               sl_value_coef: float, log_prob_floor: float):
    """PPO's loss plus ``sl_coef`` times ``sil_loss`` (``ppo.update``'s ``loss_fn``)."""
    rl, metrics = ppo.ppo_loss(params, nets, mb.rl, cfg)
    sl, sl_metrics = sil_loss(params, nets, mb.sl, sl_value_coef, log_prob_floor)
    return rl + sl_coef * sl, {**metrics, **sl_metrics}


# ------------------------------------------------------------------ augmentation
def reducible(failures: EpisodeStore, min_level: int) -> jax.Array:
    """Failure slots task reduction takes on, ``[F]`` bool: the valid ones whose level
    (``start.extra[LEVEL_KEY]``, stacking's ``n_to_stack``) is ``>= min_level``; every
    valid slot when the env's snapshots carry no level."""
    valid = failures.valid
    extra = failures.data.start.extra
    if min_level > 1 and isinstance(extra, dict) and LEVEL_KEY in extra:
        valid = valid & (extra[LEVEL_KEY].reshape(valid.shape) >= min_level)
    return valid


def reduce_failures(env: GoalEnv, act_fn: ActFn, value_fn: ValueFn, failures: EpisodeStore,
                    rng: jax.Array, cfg: ReductionConfig):
    """``reduction.reduce_tasks`` on every ``reducible`` failure slot, ``cfg.chunk`` tasks
    at a time.

    Chunks without a task to reduce are skipped (``lax.cond``). Returns
    ``(ReductionResult [F], scores [F])``; other slots neither succeed nor cost steps.
    """
    cap = failures.capacity
    chunk = cfg.chunk or cap
    data = failures.data
    tasks = reducible(failures, cfg.min_level)

    def run(args):
        start, goal, valid, key = args
        # the chunk's tasks (and so their CEM populations) on the devices' data axis
        start, goal, valid = parallel.constrain((start, goal, valid))
        res, _, scores = reduction.reduce_tasks(env, act_fn, value_fn, start, goal, key, cfg,
                                                valid)
        return res, jnp.where(valid, scores, 0.0)

    def skip_or_run(args):
        shapes = jax.eval_shape(run, args)
        empty = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
        return jax.lax.cond(args[2].any(), run, lambda _: empty, args)

    def chunked(x):
        return x.reshape((cap // chunk, chunk) + x.shape[1:])

    keys = jax.random.split(rng, cap // chunk)
    xs = jax.tree.map(chunked, (data.start, data.goal, tasks))
    res, scores = jax.lax.map(skip_or_run, (*xs, keys))
    return jax.tree.map(lambda x: x.reshape((cap,) + x.shape[2:]), (res, scores))


def subsample_online(demos: EpisodeStore, rng: jax.Array, ratio: float
                     ) -> tuple[EpisodeStore, jax.Array]:
    """Keeps ``round(ratio x reduction episodes)`` of the dataset's online successes (all
    when fewer), drawn uniformly without replacement; the others' slots are marked empty
    (``added`` still counts them: it counts additions). Static shapes: a random
    permutation rank per slot. Returns ``(demos, number dropped)``."""
    counts = provenance_counts(demos)
    target = jnp.round(ratio * counts[REDUCTION].astype(jnp.float32)).astype(jnp.int32)
    online = demos.valid & (demos.data.provenance == ONLINE)
    order = jnp.where(online, jax.random.uniform(rng, online.shape), 2.0)
    rank = jnp.argsort(jnp.argsort(order))  # online slots first, in random order
    drop = online & (rank >= target)
    return demos.replace(valid=demos.valid & ~drop), jnp.sum(drop.astype(jnp.int32))


def augment(env: GoalEnv, act_fn: ActFn, value_fn: ValueFn, demos: EpisodeStore,
            failures: EpisodeStore, rng: jax.Array, algo: Algorithm, cfg: PAIRConfig):
    """Relabeled and reduced demonstrations from the failure buffer, into ``demos``.

    Relabeled episodes are added before reduced ones, so when the dataset is full
    the reduction data (the costliest) is what survives the ring buffer. Only the
    ``reducible`` failures (level >= ``reduction.min_level``) are reduced; with
    ``self_success_ratio`` the online successes are then subsampled
    (``subsample_online``).

    Returns:
      ``(demos, metrics, reduction_env_steps)``; the metrics give the dataset's
      episodes by provenance, the failures used and what reduction spent and found.
    """
    k_relabel, k_reduce = jax.random.split(rng)
    num_failures = jnp.sum(failures.valid.astype(jnp.int32))
    metrics = {"data/failures": num_failures}
    steps = jnp.zeros((), jnp.int32)
    if algo.relabel:
        relabeled, keep = relabel.relabel_episodes(env, failures.data, k_relabel,
                                                   cfg.relabel.strategy, failures.valid)
        demos = store_add(demos, relabeled, keep)
        metrics["relabel/kept"] = jnp.sum(keep.astype(jnp.int32))
    if algo.reduction:
        res, scores = reduce_failures(env, act_fn, value_fn, failures, k_reduce, cfg.reduction)
        demos = store_add(demos, res.episode, res.success)
        steps = jnp.sum(res.env_steps).astype(jnp.int32)
        num_tasks = jnp.sum(reducible(failures, cfg.reduction.min_level).astype(jnp.int32))
        tried = jnp.maximum(num_tasks, 1)
        metrics.update({
            "reduction/tasks": num_tasks,
            "reduction/env_steps": steps,
            "reduction/successes": jnp.sum(res.success.astype(jnp.int32)),
            "reduction/success_rate": jnp.sum(res.success) / tried,
            "reduction/reached_subgoal": jnp.sum(res.reached_subgoal) / tried,
            "reduction/score": jnp.sum(scores) / tried,
        })
    if algo.reduction and cfg.self_success_ratio is not None:
        demos, dropped = subsample_online(demos, jax.random.fold_in(rng, 1),
                                          cfg.self_success_ratio)
        metrics["data/online_dropped"] = dropped
    counts = provenance_counts(demos)
    for i, name in enumerate(PROVENANCE_NAMES):
        metrics[f"data/{name}"] = counts[i]
    metrics["data/transitions"] = jnp.sum(store_valid_steps(demos).astype(jnp.int32))
    return demos, metrics, steps


# ----------------------------------------------------------------- offline phase
def dataset_values(nets: Networks, params, obs: jax.Array) -> jax.Array:
    """Sparse-head values ``V_s`` of a whole store's observations ``[C, L, O] -> [C, L]``,
    a bounded number of observations at a time."""
    per_call = max(1, min(obs.shape[0], _VALUE_CHUNK // obs.shape[1]))
    return jax.lax.map(lambda o: nets.values(params, o)[1], obs, batch_size=per_call)


def dataset_weights(nets: Networks, params, demos: EpisodeStore, cfg: BCConfig, gamma: float,
                    lam: float, weighted: bool) -> jax.Array:
    """Per-step BC weights ``[C, L]``: ``exp((R - V_s) / beta)`` (GAE advantage of the
    frozen critic on each demonstration), or 1 for plain BC; 0 on invalid steps."""
    valid = store_valid_steps(demos)
    if not weighted:
        return valid.astype(jnp.float32)
    values = dataset_values(nets, params, demos.data.obs)
    adv, _ = bc.episode_gae(demos.data.reward, values, valid,
                            jnp.zeros((demos.capacity,), jnp.float32), gamma, lam)
    return jnp.where(valid, bc.bc_weights(adv, cfg.beta, cfg.weight_clip), 0.0)


def make_bc_optimizer(cfg: BCConfig) -> optax.GradientTransformation:
    """The offline phase's Adam (after global-norm clipping), over policy parameters."""
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm),
                       optax.adam(cfg.learning_rate, eps=cfg.adam_eps))


def bc_step(nets: Networks, optimizer, params, opt_state, obs, action, weight, mask,
            cfg: BCConfig):
    """One BC gradient step on a minibatch ``[m, ...]``; only ``params['policy']`` moves.

    Returns ``(params, opt_state, metrics)``.
    """

    def loss_fn(policy):
        out = nets.policy_out({**params, "policy": policy}, obs)
        log_prob = nets.dist.log_prob(out, action)
        entropy = nets.dist.entropy(out)
        return bc.bc_loss(log_prob, entropy, weight, mask, cfg.ent_coef, cfg.log_prob_floor)

    grads, m = jax.grad(loss_fn, has_aux=True)(params["policy"])
    updates, opt_state = optimizer.update(grads, opt_state, params["policy"])
    policy = optax.apply_updates(params["policy"], updates)
    metrics = {"loss/bc": m["bc_loss"], "bc/nll": m["bc_nll"], "bc/entropy": m["bc_entropy"],
               "bc/grad_norm": optax.tree.norm(grads)}
    assert tuple(metrics) == _BC_STEP_METRICS
    return {**params, "policy": policy}, opt_state, metrics


def offline_bc(nets: Networks, optimizer, params, opt_state, demos: EpisodeStore,
               rng: jax.Array, cfg: BCConfig, gamma: float, lam: float, weighted: bool,
               inputs: InputFn | None = None):
    """``cfg.epochs`` epochs of (advantage-weighted) BC over the dataset's valid steps.

    Each epoch visits the valid transitions in a fresh random order in minibatches of
    ``cfg.batch_size`` (the last one partial, masked); the number of minibatches
    follows the dataset's size (a ``fori_loop`` with a traced trip count), so an
    empty or small dataset costs no empty optimiser steps. ``inputs`` gives the
    policy's input of flat step indices (default: the stored observations; phasic
    DT passes its contexts).

    Returns ``(params, opt_state, metrics)``, metrics averaged over all steps.
    """
    m = cfg.batch_size
    weights = dataset_weights(nets, params, demos, cfg, gamma, lam, weighted).reshape(-1)
    valid = store_valid_steps(demos).reshape(-1)
    obs = demos.data.obs.reshape((-1,) + demos.data.obs.shape[2:])
    action = demos.data.action.reshape((-1,) + demos.data.action.shape[2:])
    size = valid.shape[0]
    padded = -(-size // m) * m
    zero = {k: jnp.zeros((), jnp.float32) for k in _BC_STEP_METRICS}

    def epoch(carry, key):
        order, count = bc.shuffled_valid_indices(key, valid)
        order = jnp.pad(order, (0, padded - size))

        def step(k, c):
            params, opt_state, sums = c
            idx = jax.lax.dynamic_slice(order, (k * m,), (m,))
            mask = k * m + jnp.arange(m) < count
            x = obs[idx] if inputs is None else inputs(idx)
            params, opt_state, met = bc_step(nets, optimizer, params, opt_state, x,
                                             action[idx], weights[idx], mask, cfg)
            return params, opt_state, jax.tree.map(jnp.add, sums, met)

        steps = (count + m - 1) // m
        params, opt_state, sums = jax.lax.fori_loop(0, steps, step, (*carry, zero))
        return (params, opt_state), (sums, steps)

    (params, opt_state), (sums, steps) = jax.lax.scan(
        epoch, (params, opt_state), jax.random.split(rng, cfg.epochs)
    )
    total = jnp.maximum(jnp.sum(steps), 1).astype(jnp.float32)
    metrics = jax.tree.map(lambda s: jnp.sum(s) / total, sums)
    n_valid = jnp.maximum(jnp.sum(valid), 1)
    metrics.update({
        "bc/steps": jnp.sum(steps),
        "bc/weight_mean": jnp.sum(weights) / n_valid,
        "bc/weight_max": jnp.max(jnp.where(valid, weights, 0.0)),
    })
    return params, opt_state, metrics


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

OFFLINE_STEPS: dict[str, OfflineStep] = {"awbc": awbc_offline}
"""The offline steps by ``Algorithm.offline`` (``pair_jax.awac`` and ``pair_jax.dt`` add
'awac' and 'dt' when imported; ``trainer_class`` imports them)."""


def trainer_class(cfg: TrainConfig) -> type:
    """The trainer of ``cfg.algo`` (not ppo): ``PhaseTrainer`` or its AWAC / DT subclass."""
    algo = algorithms.ALGORITHMS[cfg.algo]
    if algo.online == "awac":
        from pair_jax.awac import AWACTrainer  # noqa: PLC0415  (awac imports phase)

        return AWACTrainer
    if algo.offline == "dt":
        from pair_jax.dt import DTTrainer  # noqa: PLC0415  (dt imports phase)

        return DTTrainer
    return PhaseTrainer


# ----------------------------------------------------------------------- trainer
class PhaseTrainer(Trainer):
    """The trainer of every algorithm but ppo: a compiled call is a whole phase.

    Same interface as ``Trainer`` (``init``, ``train_call``, ``evaluate``,
    ``abstract_state``); the state is a ``PhaseState``.
    """

    sharded_fields = ("env_state", "assembler", "demos.data", "demos.valid", "failures.data",
                      "failures.valid")

    def __init__(self, cfg: TrainConfig, **kwargs):
        super().__init__(cfg, **kwargs)
        self.algo = algorithms.resolve(cfg)
        self.alpha = algorithms.intrinsic_alpha(cfg)
        self.online_iterations = algorithms.online_iterations(cfg)
        self.bc_optimizer = make_bc_optimizer(cfg.pair.bc)
        if self.algo.offline not in OFFLINE_STEPS:
            raise ConfigError(f"algo: {cfg.algo!r} runs the offline step {self.algo.offline!r}, "
                              f"which is not registered (known: {sorted(OFFLINE_STEPS)})")
        self._offline_step = OFFLINE_STEPS[self.algo.offline]
        ws = cfg.pair.warm_start
        if ws.enabled and cfg.pair.stores.demo_capacity * self.env.episode_length < \
                algorithms.warm_start_transitions(cfg):
            raise ConfigError(
                f"pair.warm_start.transitions: {algorithms.warm_start_transitions(cfg)} steps "
                f"cannot fit pair.stores.demo_capacity = {cfg.pair.stores.demo_capacity} "
                f"episodes of at most {self.env.episode_length} steps")
        horizon = cfg.pair.reduction.horizon
        if self.algo.reduction and horizon not in (None, self.env.episode_length):
            raise ConfigError(
                f"pair.reduction.horizon: {horizon} != the env's episode_length "
                f"{self.env.episode_length} (reduced episodes go into the same dataset)"
            )

    # ------------------------------------------------------------ pure parts
    def init(self, rng: jax.Array) -> PhaseState:
        """A fresh run (``initial_state``), warm-started if ``pair.warm_start.enabled``."""
        state = self.initial_state(rng)
        if self.cfg.pair.warm_start.enabled:
            state = self.warm_start(state)
        return strong_types(state)  # as train_call's outputs and restored checkpoints

    def warm_start(self, ps: PhaseState) -> PhaseState:
        """The dataset replaced by a random policy's demonstrations (``pair_jax.warm_start``),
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
        """The algorithm's offline step (``OFFLINE_STEPS[algo.offline]``) on ``demos``."""
        return self._offline_step(self, ps, demos, rng)

    def initial_state(self, rng: jax.Array) -> PhaseState:
        """A fresh run: the PPO trainer's parameters and envs, empty stores."""
        ts = super().init(rng)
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
        return state

    def collect(self, ps: PhaseState, rng: jax.Array):
        """One online round's rollout (``collect``); phasic DT overrides it to give its
        policy the episode's recent history."""
        return collect(self.auto_env, self.nets, ps.params, ps.env_state, ps.assembler,
                       ps.demos, ps.failures, rng, self.cfg.ppo.unroll_length)

    def iteration(self, ps: PhaseState) -> tuple[PhaseState, dict]:
        """One online round: collect ``num_envs x unroll_length``, route episodes, then
        a PPO update (with the joined SL loss for sil / sir; none for gcsl)."""
        cfg, algo = self.cfg.ppo, self.algo
        rng, k_roll, k_update, k_sl = jax.random.split(ps.rng, 4)
        env_state, asm, demos, failures, tr = self.collect(ps, k_roll)
        tr = parallel.constrain(tr, axis=1)  # [T, B]: the envs' axis on the devices
        params, opt_state = ps.params, ps.opt_state
        metrics = episode_stats(tr)
        if algo.online_rl:
            batch, reward_metrics = ppo_batch(self.nets, params, tr, cfg, self.alpha)
            loss_fn = ppo.ppo_loss
            if algo.joint_sl:
                p = self.cfg.pair
                sl = sample_sl_batch(k_sl, demos, batch.obs.shape[0], cfg.gamma)
                batch = JointBatch(rl=batch, sl=sl)
                loss_fn = partial(joint_loss, sl_coef=p.sl_coef, sl_value_coef=p.sl_value_coef,
                                  log_prob_floor=p.bc.log_prob_floor)
            params, opt_state, loss_metrics = ppo.update(
                params, opt_state, batch, k_update, self.nets, self.optimizer, cfg, loss_fn
            )
            metrics.update({**reward_metrics, **loss_metrics})
        params = self.nets.update_obs_stats(params, tr.obs)
        metrics["finite_params"] = all_finite(params)
        cur_state, env_state = self.advance_curriculum(ps.curriculum, env_state, tr)
        ps = ps.replace(
            params=params,
            opt_state=opt_state,
            env_state=env_state,
            curriculum=cur_state,
            assembler=asm,
            demos=demos,
            failures=failures,
            rng=rng,
            env_steps=ps.env_steps + self.steps_per_iteration,
            iteration=ps.iteration + 1,
        )
        return ps, metrics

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
        demos, aug_metrics, steps = augment(
            self.env, self.act_fn(ps.params), self.value_fn(ps.params), ps.demos, ps.failures,
            k_augment, algo, pcfg,
        )
        metrics.update(aug_metrics)
        if algo.offline_bc:
            ps, offline_metrics = self.offline_step(ps, demos, k_bc)
            metrics.update(offline_metrics)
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


__all__ = [
    "OFFLINE_STEPS", "JointBatch", "PhaseState", "PhaseTrainer", "SLBatch", "augment",
    "awbc_offline", "bc_step", "collect", "trainer_class",
    "dataset_values", "dataset_weights", "joint_loss", "make_bc_optimizer", "offline_bc",
    "reduce_failures", "reducible", "sample_sl_batch", "sil_loss", "subsample_online",
]
