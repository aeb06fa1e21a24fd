"""Tests of the cube-count curriculum (pair_jax/blocks/curriculum.py)."""

from __future__ import annotations

from collections import deque

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization

from pair_jax.blocks import curriculum as cur
from pair_jax.blocks.curriculum import CurriculumConfig
from pair_jax.hyper import CurriculumHyper


def _batch(level, successes, pad=0):
    """Episodes all at ``level`` with the given successes, plus ``pad`` invalid entries."""
    s = np.concatenate([np.asarray(successes, np.float32), np.ones(pad, np.float32)])
    levels = np.full(s.shape, level, np.int32)
    valid = np.arange(s.size) < len(successes)
    return jnp.asarray(levels), jnp.asarray(s), jnp.asarray(valid)


def _hp(cfg):
    """The config's numbers (a one-lane program's)."""
    return CurriculumHyper.of(cfg)


def _rate(rate, n, seed=0):
    """``n`` 0/1 outcomes with exactly ``round(rate * n)`` successes, shuffled."""
    s = np.zeros(n, np.float32)
    s[: int(round(rate * n))] = 1
    return np.random.default_rng(seed).permutation(s)


def test_level_probabilities():
    cfg = CurriculumConfig()
    p = cur.level_probs(cfg, jnp.asarray(1), _hp(cfg))
    np.testing.assert_allclose(p, [0.7] + [0.06] * 5, atol=1e-6)
    np.testing.assert_allclose(cur.level_probs(cfg, 4, _hp(cfg)), [0.06] * 3 + [0.7] + [0.06] * 2, atol=1e-6)
    for level in range(1, 7):
        assert float(jnp.sum(cur.level_probs(cfg, level, _hp(cfg)))) == pytest.approx(1.0)
    np.testing.assert_allclose(cur.level_probs(CurriculumConfig(n_levels=1), 1, _hp(cfg)), [1.0])
    state = cur.init(cfg)
    assert int(state.level) == 1 and not state.advanced and not state.switch_offline
    np.testing.assert_allclose(cur.probs(cfg, state, _hp(cfg)), p)


def test_code_thresholds():
    cfg = CurriculumConfig(variant="code")
    got = [float(cur.level_threshold(cfg, n, _hp(cfg))) for n in range(1, 6)]
    np.testing.assert_allclose(got, [0.8, 0.8, 0.75, 1 - 1 / 3, 0.5], atol=1e-6)


def test_rings_are_exact_sliding_windows():
    """Pushing masked batches of any size keeps exactly the last W valid values."""
    rng = np.random.default_rng(0)
    ring = cur.ring_init(7)
    ref = deque(maxlen=7)
    push = jax.jit(cur.ring_push)
    for size in (3, 0, 10, 1, 25, 7, 4):
        values = rng.integers(0, 100, size).astype(np.float32)
        valid = rng.random(size) < 0.7
        ring = push(ring, jnp.asarray(values), jnp.asarray(valid))
        ref.extend(values[valid])
        assert int(ring.count) == len(ref)
        oldest_first = np.roll(np.asarray(ring.values), -int(ring.next))[-len(ref) :] if ref else []
        np.testing.assert_array_equal(oldest_first, np.asarray(ref))
        assert float(cur.ring_mean(ring)) == pytest.approx(np.mean(ref) if ref else 0.0)


def test_per_level_windows_and_validity():
    cfg = CurriculumConfig(level_window=4, window=10, min_episodes=10)
    state = cur.init(cfg)
    levels = jnp.array([1, 2, 2, 3, 6, 2, 0, 7, 2])
    succ = jnp.array([1, 0, 1, 1, 1, 1, 1, 1, 0], jnp.float32)
    valid = jnp.array([1, 1, 1, 1, 0, 1, 1, 1, 1], bool)  # level 0 and 7 are ignored too
    state = cur.record(cfg, state, levels, succ, valid)
    np.testing.assert_array_equal(state.per_level.count, [1, 4, 1, 0, 0, 0])
    np.testing.assert_allclose(cur.ring_mean(state.per_level)[:3], [1.0, 0.5, 1.0])
    assert int(state.recent.count) == 6 and float(cur.ring_mean(state.recent)) == pytest.approx(
        4 / 6
    )


def test_paper_rule_advances_and_signals_the_offline_phase():
    cfg = CurriculumConfig(variant="paper")
    update = jax.jit(lambda s, lv, x, v: cur.update(cfg, s, lv, x, v, _hp(cfg)))
    state = cur.init(cfg)
    # 0.59 mean success over a full window (its oldest 30 episodes failed): stay
    state, p = update(state, *_batch(1, np.r_[np.zeros(30), _rate(590 / 970, 970)], pad=24))
    assert float(cur.ring_mean(state.recent)) == pytest.approx(0.59)
    assert int(state.level) == 1 and not state.advanced
    # the window slides: once its mean reaches 0.6, advance (level 2 never seen: switch)
    state, p = update(state, *_batch(1, np.ones(30)))
    assert float(cur.ring_mean(state.recent)) == 0.0  # emptied on advance
    assert int(state.level) == 2 and state.advanced and state.switch_offline
    np.testing.assert_allclose(p, cur.level_probs(cfg, 2, _hp(cfg)))
    # a few successes right after advancing do not advance again (min_episodes)
    state, _ = update(state, *_batch(2, np.ones(100)))
    assert int(state.level) == 2 and not state.advanced and not state.switch_offline
    # level 3 already solved at 0.5 on its share of tasks: advance without the signal
    state, _ = update(state, *_batch(3, _rate(0.5, 100)))
    state, _ = update(state, *_batch(2, _rate(0.65, 900)))
    assert int(state.level) == 3 and state.advanced and not state.switch_offline


def test_code_rule_needs_the_per_level_success():
    cfg = CurriculumConfig(variant="code", clear_on_advance=False, min_episodes=1)
    state = cur.init(cfg)
    # mean success 0.7 over all levels, but only 0.75 at level 1 (needs > 0.8): stay
    mix = (
        np.r_[np.ones(500, np.int32), np.full(500, 2)],
        np.r_[_rate(0.75, 500), _rate(0.65, 500, 1)],
    )
    state, _ = cur.update(
        cfg, state, jnp.asarray(mix[0]), jnp.asarray(mix[1]), jnp.ones(1000, bool), _hp(cfg)
    )
    assert float(cur.ring_mean(state.recent)) == pytest.approx(0.7)
    assert int(state.level) == 1
    # level 1 at 0.85 over its last 500: advance
    state, _ = cur.update(cfg, state, *_batch(1, _rate(0.85, 500)), _hp(cfg))
    assert int(state.level) == 2 and state.advanced
    # level 2 is at 0.65 (< 0.8): stays even though the all-level mean is high
    state, _ = cur.update(cfg, state, *_batch(1, np.ones(100)), _hp(cfg))
    assert int(state.level) == 2 and not state.advanced
    # a mean of exactly 0.6 (level 1 at 0.9): the code wants "> 0.6", the paper ">= 0.6"
    mix = (
        np.r_[np.ones(500, np.int32), np.full(500, 2)],
        np.r_[_rate(0.9, 500), _rate(0.3, 500, 1)],
    )
    for variant, level in (("code", 1), ("paper", 2)):
        c = CurriculumConfig(variant=variant)
        s, _ = cur.update(
            c, cur.init(c), jnp.asarray(mix[0]), jnp.asarray(mix[1]), jnp.ones(1000, bool),
            _hp(c),
        )
        assert int(s.level) == level, variant


def test_never_beyond_the_last_level():
    cfg = CurriculumConfig(n_levels=3, window=10, min_episodes=10, start_level=3)
    state, p = cur.update(cfg, cur.init(cfg), *_batch(3, np.ones(10)), _hp(cfg))
    assert int(state.level) == 3 and not state.advanced
    np.testing.assert_allclose(p, [0.15, 0.15, 0.7], atol=1e-6)


def test_runs_in_a_scan_and_checkpoints():
    cfg = CurriculumConfig(window=64, min_episodes=64, level_window=32)

    def body(state, key):
        # the policy succeeds at its level's task with probability 0.9
        k1, k2 = jax.random.split(key)
        levels = jax.random.categorical(k1, jnp.log(cur.probs(cfg, state, _hp(cfg))), shape=(32,)) + 1
        success = jax.random.bernoulli(k2, 0.9, (32,)).astype(jnp.float32)
        state, _ = cur.update(cfg, state, levels, success, jnp.ones(32, bool), _hp(cfg))
        return state, state.level

    final, levels = jax.jit(lambda s, k: jax.lax.scan(body, s, jax.random.split(k, 40)))(
        cur.init(cfg), jax.random.PRNGKey(0)
    )
    assert int(final.level) == 6 and np.all(np.diff(np.asarray(levels)) >= 0)
    restored = serialization.from_bytes(cur.init(cfg), serialization.to_bytes(final))
    jax.tree.map(np.testing.assert_array_equal, restored, final)
    assert float(cur.metrics(cfg, final)["curriculum/level"]) == 6.0


def test_env_samples_levels_from_the_curriculum():
    """The curriculum's probabilities are the stacking env's task_params."""
    import envs_mjx

    env = envs_mjx.make("stacking")
    cfg = CurriculumConfig(n_levels=env.n_cubes, start_level=3)
    state = cur.init(cfg)
    sample = jax.jit(jax.vmap(env.sample_task, in_axes=(0, None)))
    start, _ = sample(jax.random.split(jax.random.PRNGKey(0), 2048), cur.probs(cfg, state, _hp(cfg)))
    n_to_stack = np.round(np.asarray(start[:, -1])).astype(int)
    freq = np.bincount(n_to_stack, minlength=7)[1:] / len(n_to_stack)
    assert abs(freq[2] - 0.7) < 0.04 and np.all(np.abs(np.delete(freq, 2) - 0.06) < 0.02)


def test_config_validation():
    for bad in (
        {"n_levels": 0},
        {"variant": "mine"},
        {"min_episodes": 2000},
        {"start_level": 7},
        {"current_prob": 0.0},
    ):
        with pytest.raises(ValueError):
            cur.init(CurriculumConfig(**bad))
