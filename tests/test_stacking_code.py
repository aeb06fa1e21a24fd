"""Two details of the authors' stacking code: reduction only from level 2, and the
online successes subsampled to a fraction of the reduction episodes."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx.base import GoalEnv, Snapshot
from pair_jax.blocks import augment
from pair_jax import algorithms, config, hyper, presets
from pair_jax.config import CEMConfig, PAIRConfig, ReductionConfig
from pair_jax.blocks.episodes import (ONLINE, REDUCTION, RELABELED, provenance_counts, store_add,
                               store_init)
from tests.level_env import LevelLine

LEVELS = [1, 2, 3, 1, 2, 1, 3, 1]
"""levels of the failed tasks; the last two slots of the buffer stay empty"""


def act_fn(obs, key):
    bins = jnp.ones(obs.shape[:-1] + (1,), jnp.int32)
    return bins, jnp.zeros(obs.shape[:-1] + (1,))


def value_fn(obs):
    return jnp.full(obs.shape[:-1], 0.5)


def store(capacity: int, length: int = 4):
    snap = Snapshot(qpos=jnp.zeros(1), qvel=jnp.zeros(1),
                    extra={"n_to_stack": jnp.zeros((), jnp.int32)})
    return store_init(capacity, length, jnp.zeros(2), jnp.zeros(1, jnp.int32), jnp.zeros(1), snap)


def level_failures(levels=LEVELS, capacity: int = 10):
    """A failure buffer of LevelLine tasks (start 0, goal = level) at ``levels``."""
    s = store(capacity)
    lv = np.zeros(capacity, np.int32)
    lv[:len(levels)] = levels
    data = s.data.replace(
        goal=jnp.asarray(lv, jnp.float32)[:, None],
        start=s.data.start.replace(extra={"n_to_stack": jnp.asarray(lv)}),
    )
    return s.replace(data=data, valid=jnp.arange(capacity) < len(levels))


@pytest.mark.parametrize("min_level", [1, 2, 3])
def test_reduction_skips_failures_below_min_level(min_level):
    # every level is easy: a reduced task reaches its sub-goal, then its goal, in 2 steps
    env = LevelLine(n_levels=3, easy_levels=3, episode_length=4)
    failures = level_failures()
    cfg = ReductionConfig(min_level=min_level, cem=CEMConfig(population=8), chunk=5)
    pcfg = PAIRConfig(reduction=cfg)
    hp = hyper.of(config.TrainConfig(pair=pcfg))
    res, _ = jax.jit(lambda f, k: augment.reduce_failures(env, act_fn, value_fn, f, k, cfg, hp))(
        failures, jax.random.PRNGKey(0))
    expect = np.zeros(10, bool)
    expect[:len(LEVELS)] = np.asarray(LEVELS) >= min_level
    np.testing.assert_array_equal(res.success, expect)
    np.testing.assert_array_equal(res.env_steps > 0, expect)  # skipped tasks cost nothing
    assert int(res.success.sum()) == int((np.asarray(LEVELS) >= min_level).sum())
    # augment: only the reduced tasks count as tried; the dataset holds their demos
    demos, m, steps = augment.augment(env, act_fn, value_fn, store(16), failures,
                                    jax.random.PRNGKey(1), algorithms.ALGORITHMS["pair"], pcfg,
                                    hp)
    assert int(m["reduction/tasks"]) == int(expect.sum()) == int(m["reduction/successes"])
    assert int(m["data/reduction"]) == int(expect.sum()) and int(m["data/failures"]) == 8
    assert int(steps) == int(res.env_steps.sum())
    reduced = demos.valid & (demos.data.provenance == REDUCTION)
    assert (np.asarray(demos.data.start.extra["n_to_stack"])[reduced] >= min_level).all()


class NoLevelLine(LevelLine):
    """LevelLine whose snapshots tell no level: ``GoalEnv``'s default."""
    snapshot_level = GoalEnv.snapshot_level


def test_min_level_is_ignored_without_levels():
    """The level is the env's ``snapshot_level``: where that is None (the default), every
    valid failure is reducible whatever ``min_level``; a ``min_level`` of 1 never reads
    it."""
    s = level_failures()
    np.testing.assert_array_equal(augment.reducible(NoLevelLine(), s, 3), s.valid)
    np.testing.assert_array_equal(augment.reducible(LevelLine(), s, 2),
                                  s.valid & (s.data.goal[:, 0] >= 2))
    no_extra = s.replace(data=s.data.replace(start=s.data.start.replace(extra={})))
    np.testing.assert_array_equal(augment.reducible(LevelLine(), no_extra, 1), s.valid)


def dataset(online: int, relabeled: int, reduction: int, capacity: int = 40):
    """A dataset with that many episodes per provenance, then 3 empty online slots."""
    prov = [ONLINE] * online + [RELABELED] * relabeled + [REDUCTION] * reduction
    prov = np.asarray(prov + [ONLINE] * 3, np.int32)
    s = store(capacity)
    eps = jax.tree.map(lambda x: x[:len(prov)], s.data).replace(provenance=jnp.asarray(prov))
    keep = np.arange(len(prov)) < len(prov) - 3
    return store_add(s, eps, jnp.asarray(keep))


# (0.1, 0, 13): every online success is kept when there is no reduction episode, and
# (0.1, 19, 1): floor, not round (the authors, onpolicy/ppo/pair.py lines 296-302)
@pytest.mark.parametrize("ratio, reduction, kept", [(0.3, 10, 3), (0.1, 14, 1), (0.0, 10, 0),
                                                     (2.0, 10, 13), (0.1, 0, 13), (0.0, 0, 13),
                                                     (0.1, 19, 1), (0.1, 4, 0)])
def test_online_successes_are_subsampled(ratio, reduction, kept):
    demos = dataset(13, 4, reduction)
    out, dropped = jax.jit(augment.subsample_online, static_argnums=2)(
        demos, jax.random.PRNGKey(2), ratio)
    np.testing.assert_array_equal(provenance_counts(out), [kept, 4, reduction])
    assert int(dropped) == 13 - kept
    # only online slots are dropped, and only valid slots are kept
    online = np.asarray(demos.data.provenance) == ONLINE
    np.testing.assert_array_equal(np.asarray(out.valid)[~online], np.asarray(demos.valid)[~online])
    assert not (np.asarray(out.valid) & ~np.asarray(demos.valid)).any()
    np.testing.assert_array_equal(out.added, demos.added)  # additions, not the dataset


def test_subsample_is_uniform_without_replacement():
    demos = dataset(13, 4, 10)
    keys = jax.random.split(jax.random.PRNGKey(3), 2000)
    valid = jax.vmap(lambda k: augment.subsample_online(demos, k, 0.3)[0].valid)(keys)
    chosen = np.asarray(valid)[:, :13]
    np.testing.assert_array_equal(chosen.sum(1), 3)  # 3 distinct episodes every time
    freq = chosen.mean(0)
    np.testing.assert_allclose(freq, 3 / 13, atol=0.04)  # each one equally likely


def test_augment_subsamples_and_counts():
    env = LevelLine(n_levels=3, easy_levels=3, episode_length=4)
    failures = level_failures([2, 3] * 5)  # 10 tasks, all reduced
    demos = dataset(13, 0, 0)
    pcfg = PAIRConfig(self_success_ratio=0.3,
                      reduction=ReductionConfig(min_level=2, cem=CEMConfig(population=8)))
    out, m, _ = augment.augment(env, act_fn, value_fn, demos, failures, jax.random.PRNGKey(4),
                              algorithms.ALGORITHMS["pair"], pcfg,
                              hyper.of(config.TrainConfig(pair=pcfg)))
    counts = np.asarray(provenance_counts(out))
    assert counts[REDUCTION] == int(m["reduction/successes"]) == 10
    assert counts[ONLINE] == 3 == int(m["data/online"]) and int(m["data/online_dropped"]) == 10
    np.testing.assert_array_equal(counts, [m["data/online"], m["data/relabeled"],
                                           m["data/reduction"]])


def test_stacking_preset_and_validation():
    for scale in ("cpu", "gpu"):
        cfg = presets.preset("stacking", scale)
        assert cfg.pair.reduction.min_level == 2 and cfg.pair.self_success_ratio == 0.1
        # the authors' config/stacking_pair.py: relabel=False, log_prob_clip_min=-4 x 3.5;
        # pair.py: no reduction or offline phase below 2 cubes
        assert not cfg.pair.relabel.enabled and cfg.pair.bc.log_prob_floor == -14.0
        assert cfg.pair.offline_start_level == 2
        # AntMaze: the authors' PAIR default (no floor); Push keeps its figure's -14
        assert presets.preset("antmaze", scale).pair.bc.log_prob_floor is None
        assert presets.preset("push", scale).pair.bc.log_prob_floor == -14.0
    base = presets.preset("push", "cpu")
    with pytest.raises(config.ConfigError, match="pair.reduction.min_level"):
        config.replace(base, **{"algo": "pair", "pair.reduction.min_level": 0}).validate()
    with pytest.raises(config.ConfigError, match="pair.self_success_ratio"):
        config.replace(base, **{"algo": "pair", "pair.self_success_ratio": -0.1}).validate()
