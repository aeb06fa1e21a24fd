"""The cross-entropy method over a box, jitted: task reduction's sub-goal search.

``cem_maximize(score_fn, low, high, ...)`` samples a population uniformly in the box,
then refits a diagonal Gaussian to the elites for ``iterations - 1`` more rounds; one
iteration of uniform samples is the authors' random shooting.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp


ScoreFn = Callable[[jax.Array], jax.Array]
"""``[P, D] -> [P]``"""


def cem_maximize(
    score_fn: ScoreFn,
    low: jax.Array,
    high: jax.Array,
    rng: jax.Array,
    population: int,
    elite_frac: float,
    iterations: int,
    init_std: float | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Maximises ``score_fn`` over the box ``[low, high]`` by the cross-entropy method.

    The first population is uniform over the box (``init_std=None``) or Gaussian at
    the box centre with std ``init_std * (high - low)``; each later one is drawn from
    a diagonal Gaussian fitted to the previous elites, clipped to the box. NaN scores
    count as -inf. Pure and vmappable (over tasks: close ``score_fn`` over the task).

    Args:
      score_fn: ``[P, D] -> [P]``.
      low, high: ``[D]`` box bounds.
      rng: PRNG key.
      population: ``P`` candidates per iteration (static).
      elite_frac: fraction of ``P`` refitting the Gaussian (at least one; static).
      iterations: number of populations scored (static, >= 1).
      init_std: see above (static).

    Returns:
      ``(best [D], best_score [])``: the best candidate scored in any iteration.
    """
    if iterations < 1 or population < 1:
        raise ValueError("cem_maximize needs iterations >= 1 and population >= 1")
    low = jnp.asarray(low, jnp.float32)
    high = jnp.asarray(high, jnp.float32)
    dim = low.shape[-1]
    num_elite = max(1, min(population, int(round(elite_frac * population))))

    def gaussian(key, mean, std):
        x = mean + std * jax.random.normal(key, (population, dim))
        return jnp.clip(x, low, high)

    def score_and_refit(x):
        s = score_fn(x)
        s = jnp.where(jnp.isnan(s), -jnp.inf, s)
        elite_scores, idx = jax.lax.top_k(s, num_elite)
        elites = x[idx]
        return elites.mean(0), elites.std(0), elites[0], elite_scores[0]

    rng_first, rng_rest = jax.random.split(rng)
    if init_std is None:
        x0 = jax.random.uniform(rng_first, (population, dim), minval=low, maxval=high)
    else:
        x0 = gaussian(rng_first, 0.5 * (low + high), init_std * (high - low))
    mean, std, best, best_score = score_and_refit(x0)

    def iteration(carry, key):
        mean, std, best, best_score = carry
        mean, std, cand, cand_score = score_and_refit(gaussian(key, mean, std))
        better = cand_score > best_score
        best = jnp.where(better, cand, best)
        return (mean, std, best, jnp.maximum(cand_score, best_score)), None

    if iterations > 1:
        keys = jax.random.split(rng_rest, iterations - 1)
        (mean, std, best, best_score), _ = jax.lax.scan(
            iteration, (mean, std, best, best_score), keys
        )
    return best, best_score
