"""Small pytree helpers every trainer uses: per-call metrics, finiteness, strong types."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def strong_types(state):
    """``state`` without weak types (brax's obs_stats has one), so that a state restored
    from a checkpoint (which keeps none) runs the same compiled program."""
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.asarray(x).dtype), state)


def summarize(metrics: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """Per-call metrics from per-iteration ones: counts summed, flags and-ed, rest averaged."""
    out = {}
    for k, v in metrics.items():
        if k in ("episodes", "successes"):
            out[k] = v.sum()
        elif k.startswith("finite"):
            out[k] = v.all()
        else:
            out[k] = v.mean()
    return out


def all_finite(tree) -> jax.Array:
    leaves = [jnp.isfinite(x).all() for x in jax.tree_util.tree_leaves(tree)
              if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.stack(leaves).all()
