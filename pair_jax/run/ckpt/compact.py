"""What a full checkpoint holds: only the state that the next call reads, exactly.

``strip`` turns a state into what ``Checkpointer.save`` writes and ``fill`` undoes it on
restore (``pair_jax.run.ckpt.save`` / ``restore``):

* dead stores (``dead_fields``): every phase starts by clearing the failure buffer, and
  the dataset too unless the algorithm keeps it; held empty, back as zeros (their
  ``added`` counters and ``next_index`` are kept).
* env physics: of each env's ``mjx.Data`` only MuJoCo's integration state (the env's
  ``GoalEnv.integration_fields``), all that ``mjx.step`` reads; the derived fields are
  recomputed by the next step and come back as zeros.

Everything else, the episodes in progress included, is written whole (orbax compresses
the arrays on disk).
"""

from __future__ import annotations

from functools import partial
from typing import Any

import jax
import numpy as np

from pair_jax.blocks.sharding import dotted, place, under
from pair_jax.config import TrainConfig
from pair_jax.run.ckpt.store import derived_physics


def dead_fields(trainer) -> tuple[str, ...]:
    """Dotted fields of ``trainer``'s state that the next compiled call does not read:
    the failure buffer always, the dataset unless the algorithm keeps it (none for PPO)."""
    algo = getattr(trainer, "algo", None)
    if algo is None:
        return ()
    dead = ("failures.data", "failures.valid")
    if not algo.keep_dataset:
        dead += ("demos.data", "demos.valid")
    return dead


def physics_fields(trainer, state: Any) -> tuple[str, ...] | None:
    """The fields of the envs' physics state that a checkpoint of ``state`` holds (the
    env's ``integration_fields``; None: all of them, or a state without envs)."""
    physics = getattr(getattr(state, "env_state", None), "pipeline_state", None)
    return None if physics is None else trainer.env.integration_fields(physics)


def _empty(x):
    if isinstance(x, jax.ShapeDtypeStruct):
        return jax.ShapeDtypeStruct((0,), x.dtype)
    return np.zeros((0,), x.dtype)


def strip(trainer, state: Any) -> Any:
    """``state`` (arrays or ``ShapeDtypeStruct``s) as a checkpoint holds it: its dead
    fields and derived physics as empty arrays, every other leaf as it is."""
    dead, physics = dead_fields(trainer), physics_fields(trainer, state)

    def one(path, x):
        name = dotted(path)
        derived = physics is not None and derived_physics(name, physics)
        return _empty(x) if under(name, dead) or derived else x

    return jax.tree_util.tree_map_with_path(one, state)


def fill(state: Any, abstract: Any) -> Any:
    """Inverse of ``strip`` on restore: every leaf held empty (an empty store, derived
    physics) as zeros, shaped and placed like ``abstract`` (``Program.abstract_state``)."""

    def one(x, a):
        if x.shape == a.shape or int(np.prod(x.shape)):
            return x
        return place(np.zeros(a.shape, a.dtype), a)  # held empty

    return jax.tree_util.tree_map(one, state, abstract)


def restore_full(ckpt, step: int, trainer, cfg: TrainConfig):
    """``Checkpointer.restore`` of a checkpoint written with ``strip``: ``(state, meta)``."""
    abstract = trainer.program.abstract_state()
    physics = physics_fields(trainer, abstract)
    may_lack = (lambda name: False) if physics is None else partial(derived_physics,
                                                                    kept=physics)
    state, meta = ckpt.restore(step, strip(trainer, abstract), cfg, may_lack)
    return fill(state, abstract), meta
