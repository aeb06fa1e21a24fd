"""What a full checkpoint holds: only the state that the next call reads, exactly.

``strip`` turns a state into what ``Checkpointer.save`` writes (``pair_jax.run.ckpt.save``);
on restore, every leaf it left out comes back as zeros (``pair_jax.run.ckpt.restore``):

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

from typing import Any

import jax
import numpy as np

from pair_jax.blocks.sharding import dotted, under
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


def strip(trainer, state: Any) -> Any:
    """``state`` (arrays or ``ShapeDtypeStruct``s) as a checkpoint holds it: its dead
    fields and the envs' derived physics (all but the env's ``integration_fields``) as
    empty arrays, every other leaf as it is."""
    dead = dead_fields(trainer)
    physics = getattr(getattr(state, "env_state", None), "pipeline_state", None)
    kept = None if physics is None else trainer.env.integration_fields(physics)

    def one(path, x):
        name = dotted(path)
        if not under(name, dead) and (kept is None or not derived_physics(name, kept)):
            return x
        if isinstance(x, jax.ShapeDtypeStruct):
            return jax.ShapeDtypeStruct((0,), x.dtype)
        return np.zeros((0,), x.dtype)

    return jax.tree_util.tree_map_with_path(one, state)
