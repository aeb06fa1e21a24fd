"""Checkpointing, four verbs: ``save``, ``restore``, ``export`` (portable) and ``verify``.

* ``save(checkpointer, step, trainer, state, cfg, counters)``: a full checkpoint
  (``store.Checkpointer``: orbax ``CheckpointManager`` steps, atomic, the newest
  ``run.keep_checkpoints`` kept) of what the next call reads (``compact.strip``); a run
  resumed from it equals an uninterrupted one bit for bit on the same kind of machine.
* ``restore(checkpointer, step, trainer, cfg) -> (state, meta)``: its inverse; refuses a
  checkpoint of another config, format or shapes (``CheckpointError``) or a damaged one
  (``CorruptCheckpointError``, from the digests recorded when it was saved).
* ``export(path, state, cfg, counters, run_dir=None, logs=None)``: the portable file
  (``portable``: parameters, optimisers, counters, RNG, config and the run's CSVs in one
  small file), continued on any machine by ``run.resume_from``; ``portable.load`` reads it.
* ``verify(path) -> list[str]``: what is damaged in a checkpoint step directory or a
  portable file (``[]``: intact), without a trainer.

``lock.RunLock`` keeps one writer per run directory; ``load`` holds the loaders of the
tools (``load_policy``, ``load_state``) and ``run.init_from``'s (``init_params``).
"""

from __future__ import annotations

import os
from typing import Any

from pair_jax.config import TrainConfig
from pair_jax.run.ckpt import compact, portable
from pair_jax.run.ckpt.portable import PortableError, export
from pair_jax.run.ckpt.store import (
    CheckpointError,
    Checkpointer,
    CorruptCheckpointError,
    config_differences,
    damaged_files,
    derived_physics,
    pack,
)


def save(checkpointer: Checkpointer, step: int, trainer, state: Any, cfg: TrainConfig,
         counters: dict[str, Any]) -> None:
    """Saves full checkpoint ``step`` of ``state`` (``compact.strip``) with ``counters``."""
    checkpointer.save(step, compact.strip(trainer, state), cfg.to_dict(), counters)


def restore(checkpointer: Checkpointer, step: int, trainer, cfg: TrainConfig
            ) -> tuple[Any, dict]:
    """``(state, meta)`` of full checkpoint ``step``, placed like the run's state; what
    ``compact.strip`` left out comes back as zeros."""
    abstract = trainer.program.abstract_state()
    kept = pack(compact.strip(trainer, abstract))
    return checkpointer.restore(step, abstract, cfg, lambda name: name not in kept)


def verify(path: str) -> list[str]:
    """The damaged entries of a checkpoint step directory (against its ``files.sha256``)
    or of a portable file; ``[]`` when intact."""
    if os.path.isdir(path):
        return damaged_files(path)
    try:
        portable.load(path)
    except PortableError as e:
        return [str(e)]
    return []


__all__ = ["CheckpointError", "Checkpointer", "CorruptCheckpointError", "PortableError",
           "config_differences", "derived_physics", "export", "restore", "save", "verify"]
