"""Augmentation between the online and the offline phase: the phase's failed episodes
relabeled to goals they reached and their tasks reduced (CEM sub-goal search,
two-segment execution), the results added to the dataset.

``augment`` returns the new dataset, its metrics and the env steps reduction spent
(they count toward the run's samples).
"""

from __future__ import annotations


import jax
import jax.numpy as jnp

from envs_mjx.base import GoalEnv
from pair_jax.algorithms import Algorithm
from pair_jax.blocks import reduction, relabel
from pair_jax.blocks.reduction import ActFn, ValueFn
from pair_jax.blocks.episodes import (
    NUM_PROVENANCES,
    ONLINE,
    REDUCTION,
    EpisodeStore,
    provenance_counts,
    store_add,
    store_valid_steps,
)
from pair_jax.blocks.sharding import constrain
from pair_jax.config import PAIRConfig, ReductionConfig
from pair_jax.hyper import Hyper


PROVENANCE_NAMES = ("online", "relabeled", "reduction")
"""metric names of the provenance codes ``ONLINE``, ``RELABELED``, ``REDUCTION``"""
assert len(PROVENANCE_NAMES) == NUM_PROVENANCES


# ------------------------------------------------------------------ augmentation
def reducible(env: GoalEnv, failures: EpisodeStore, min_level: int) -> jax.Array:
    """Failure slots task reduction takes on, ``[F]`` bool: the valid ones whose level
    (the env's ``snapshot_level`` of their start) is ``>= min_level``; every valid slot
    when the env has no levels."""
    valid = failures.valid
    level = env.snapshot_level(failures.data.start) if min_level > 1 else None
    if level is not None:
        valid = valid & (level.reshape(valid.shape) >= min_level)
    return valid


def reduce_failures(env: GoalEnv, act_fn: ActFn, value_fn: ValueFn, failures: EpisodeStore,
                    rng: jax.Array, cfg: ReductionConfig, hp: Hyper):
    """``reduction.reduce_tasks`` on every ``reducible`` failure slot, ``cfg.chunk`` tasks
    at a time (``hp``: the numbers).

    Chunks without a task to reduce are skipped (``lax.cond``). Returns
    ``(ReductionResult [F], scores [F])``; other slots neither succeed nor cost steps.
    """
    cap = failures.capacity
    chunk = cfg.chunk or cap
    data = failures.data
    tasks = reducible(env, failures, cfg.min_level)

    def run(args):
        start, goal, valid, key = args
        # the chunk's tasks (and so their CEM populations) on the devices' data axis
        start, goal, valid = constrain((start, goal, valid))
        res, _, scores = reduction.reduce_tasks(env, act_fn, value_fn, start, goal, key, cfg,
                                                hp, valid)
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
    """Keeps ``floor(ratio x reduction episodes)`` of the dataset's online successes (all
    when fewer, and all when the dataset holds no reduction episode), drawn uniformly
    without replacement; the others' slots are marked empty (``added`` still counts them:
    it counts additions). Static shapes: a random permutation rank per slot. Returns
    ``(demos, number dropped)``.

    As the authors (IrisLi17/onpolicy_algorithm, ``onpolicy/ppo/pair.py`` lines 296-302):
    ``_ratio = 1.0`` without reduction episodes, else ``min(1, keep_success_ratio x
    reduction / self)``, and ``floor(len(self) x _ratio)`` kept, i.e. ``floor(ratio x
    reduction)`` capped at the online count. They draw with replacement
    (``np.random.choice``'s default), so their kept episodes may repeat; here they are
    distinct."""
    counts = provenance_counts(demos)
    reduced = counts[REDUCTION]
    target = jnp.floor(ratio * reduced.astype(jnp.float32)).astype(jnp.int32)
    target = jnp.where(reduced > 0, target, demos.capacity)
    online = demos.valid & (demos.data.provenance == ONLINE)
    order = jnp.where(online, jax.random.uniform(rng, online.shape), 2.0)
    rank = jnp.argsort(jnp.argsort(order))  # online slots first, in random order
    drop = online & (rank >= target)
    return demos.replace(valid=demos.valid & ~drop), jnp.sum(drop.astype(jnp.int32))


def augment(env: GoalEnv, act_fn: ActFn, value_fn: ValueFn, demos: EpisodeStore,
            failures: EpisodeStore, rng: jax.Array, algo: Algorithm, cfg: PAIRConfig,
            hp: Hyper):
    """Relabeled and reduced demonstrations from the failure buffer, into ``demos``
    (``hp``: the numbers).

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
        res, scores = reduce_failures(env, act_fn, value_fn, failures, k_reduce, cfg.reduction,
                                      hp)
        demos = store_add(demos, res.episode, res.success)
        steps = jnp.sum(res.env_steps).astype(jnp.int32)
        num_tasks = jnp.sum(reducible(env, failures, cfg.reduction.min_level).astype(jnp.int32))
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
