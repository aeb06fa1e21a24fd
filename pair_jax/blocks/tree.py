"""Small pytree helpers every trainer uses: per-call metrics, finiteness, strong types.

A metric inside a compiled call carries its kind in its type: a plain array is averaged
over the iterations of a call, a ``Sum`` (a count) summed, a ``Flag`` (a check that
held) and-ed, a ``Last`` (a counter) taken at the call's end (``summarize``). The call
returns plain arrays (``values``).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Sum:
    """A metric that a call sums over its iterations (a count)."""

    value: jax.Array


@struct.dataclass
class Flag:
    """A metric that a call and-s over its iterations (a check that held)."""

    value: jax.Array


@struct.dataclass
class Last:
    """A metric that a call reports as it stands at its end (a counter)."""

    value: jax.Array


KINDS = (Sum, Flag, Last)
"""the metric kinds besides a plain (averaged) array"""


def strong_types(state):
    """``state`` without weak types (brax's obs_stats has one), so that a state restored
    from a checkpoint (which keeps none) runs the same compiled program."""
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.asarray(x).dtype), state)


def summarize(metrics: dict[str, Any]) -> dict[str, Any]:
    """Per-call metrics from per-iteration ones ``[N]``, each by its kind: ``Sum`` summed,
    ``Flag`` and-ed, ``Last`` the last, a plain array averaged (kinds kept)."""
    out = {}
    for k, v in metrics.items():
        if isinstance(v, Sum):
            out[k] = Sum(v.value.sum())
        elif isinstance(v, Flag):
            out[k] = Flag(v.value.all())
        elif isinstance(v, Last):
            out[k] = Last(v.value[-1])
        else:
            out[k] = v.mean()
    return out


def values(metrics: dict[str, Any]) -> dict[str, jax.Array]:
    """The metrics as plain arrays (what a compiled call returns)."""
    return {k: v.value if isinstance(v, KINDS) else v for k, v in metrics.items()}


def all_finite(tree) -> jax.Array:
    leaves = [jnp.isfinite(x).all() for x in jax.tree_util.tree_leaves(tree)
              if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.stack(leaves).all()
