"""Hindsight goal relabeling of stored episodes (paper Eq. 3).

A failed episode ``(g; s_0, a_0, ..., s_T)`` becomes a demonstration for a goal it
did reach: pick a step ``j``, set ``g' = achieved_goal[j]`` and keep the prefix up to
the *first* step at which ``g'`` is reached under the env's own reward (the episode
would have ended there had ``g'`` been its goal), so that on every kept step
``reward[t] == env.reward(achieved_goal[t], g')``: 0 before the end, 1 at the end.
Observations are rewritten with ``env.relabel(obs, g')``.

An episode whose new goal was already satisfied by its first state teaches nothing
(no action was needed) and is not kept; the authors' code drops these too.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs_mjx.base import GoalEnv
from pair_jax.config import RELABEL_STRATEGIES
from pair_jax.blocks.episodes import RELABELED, Episodes, zero_padding


def pick_relabel_step(rng: jax.Array, length: jax.Array, strategy: str) -> jax.Array:
    """The step ``j`` whose achieved goal becomes the new goal (int32 scalar).

    ``strategy``: "final" -> ``length - 1``; "random" -> uniform over ``[0, length)``.
    """
    last = jnp.maximum(length - 1, 0)
    if strategy == "final":
        return last.astype(jnp.int32)
    if strategy == "random":
        return jax.random.randint(rng, (), 0, jnp.maximum(length, 1)).astype(jnp.int32)
    raise ValueError(f"unknown relabel strategy {strategy!r}; known: {RELABEL_STRATEGIES}")


def relabel_episode(
    env: GoalEnv, episode: Episodes, rng: jax.Array, strategy: str = "final"
) -> tuple[Episodes, jax.Array]:
    """Relabels one episode (leaves without the leading ``N`` axis) to a reached goal.

    Args:
      env: the GoalEnv (its ``relabel`` and ``reward``).
      episode: an unbatched ``Episodes``: ``obs [L, O]``, ``achieved_goal [L, G]``...
      rng: key for the "random" strategy.
      strategy: "final" or "random" (static).

    Returns:
      ``(relabeled, keep)``: the relabeled episode (goal ``g'``, truncated, rewards and
      observations rewritten, ``success`` True, provenance ``RELABELED``), and whether
      it is a usable demonstration (non-empty and ``g'`` not met at the first state).
    """
    max_length = episode.mask.shape[0]
    steps = jnp.arange(max_length)
    mask = steps < episode.length
    j = pick_relabel_step(rng, episode.length, strategy)
    new_goal = episode.achieved_goal[j]
    hits = (env.reward(episode.achieved_goal, new_goal[None, :]) > 0.5) & mask
    end = jnp.argmax(hits)  # first step at which g' is reached (<= j)
    new_length = (end + 1).astype(jnp.int32)
    new_mask = steps < new_length
    goals = jnp.broadcast_to(new_goal, episode.achieved_goal.shape)
    reward = env.reward(episode.achieved_goal, goals) * new_mask
    trivial = env.reward(episode.start_achieved_goal, new_goal) > 0.5
    keep = (episode.length > 0) & jnp.any(hits) & ~trivial
    relabeled = episode.replace(
        obs=env.relabel(episode.obs, jnp.broadcast_to(new_goal, (max_length,) + new_goal.shape)),
        reward=reward.astype(jnp.float32),
        mask=new_mask,
        length=new_length,
        goal=new_goal,
        success=jnp.ones((), bool),
        provenance=jnp.full_like(episode.provenance, RELABELED),
    )
    # zero_padding works on batches: add and drop a leading axis
    relabeled = jax.tree.map(
        lambda x: x[0], zero_padding(jax.tree.map(lambda x: x[None], relabeled))
    )
    return relabeled, keep


def relabel_episodes(
    env: GoalEnv,
    episodes: Episodes,
    rng: jax.Array,
    strategy: str = "final",
    valid: jax.Array | None = None,
) -> tuple[Episodes, jax.Array]:
    """``relabel_episode`` over a batch ``[N, ...]`` (e.g. a failure store's ``data``).

    Args:
      valid: optional ``[N]`` bool (a store's ``valid``), and-ed into ``keep``.

    Returns:
      ``(relabeled Episodes [N, ...], keep [N] bool)``, ready for ``store_add``.
    """
    rngs = jax.random.split(rng, episodes.num)
    relabeled, keep = jax.vmap(lambda e, r: relabel_episode(env, e, r, strategy))(episodes, rngs)
    if valid is not None:
        keep = keep & valid.astype(bool)
    return relabeled, keep
