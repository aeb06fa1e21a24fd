"""Loading what a run learned, one way for every tool (``pair-jax evaluate``, ``export``,
``render``): from a run directory's checkpoint or from a portable file.

* ``run_config(run_dir)``: the config a run directory's ``config.json`` holds.
* ``load_state(run_dir, step)``: the trainer of that config and the whole state of its
  checkpoint ``step`` (the latest when None), as ``pair_jax.run.compact.restore_full``
  restores it.
* ``load_policy(path, step)``: the trainer and the parameters of every seed (a
  leading seed axis for several), from a run directory or a portable file
  (``pair_jax.run.portable``).

Each returns ``meta``: the checkpoint's counters (``calls``, ``env_steps``, ...) with
``step`` (the checkpoint, or the portable file's calls) and ``run_dir`` (where the run
or the file lies). A run that resumes reads its state in ``pair_jax.run.loop``.
"""

from __future__ import annotations

import os
from typing import Any

from pair_jax import config
from pair_jax.config import TrainConfig
from pair_jax.errors import ConfigError
from pair_jax.run import compact, portable
from pair_jax.run.build import make_trainer
from pair_jax.run.checkpoint import CheckpointError, Checkpointer, read_run_config


def run_config(run_dir: str, **changes) -> TrainConfig:
    """The config of a run directory, its ``runs_dir`` set to where the directory is and
    ``changes`` (dotted fields) applied; ``ConfigError`` if it has no ``config.json``,
    ``CheckpointError`` if that is unreadable."""
    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path):
        raise ConfigError(f"{run_dir} is not a run directory (no config.json)")
    return config.replace(read_run_config(path), **{
        "run.runs_dir": os.path.dirname(os.path.abspath(run_dir)), **changes})


def load_state(run_dir: str, step: int | None = None, **changes) -> tuple[Any, Any, dict]:
    """``(trainer, state, meta)`` of a run directory's checkpoint ``step`` (None: the
    latest); ``CheckpointError`` if it has none or it cannot be used."""
    cfg = run_config(run_dir, **changes)
    trainer = make_trainer(cfg)
    ckpt = Checkpointer(os.path.join(run_dir, "checkpoints"), cfg.run.keep_checkpoints)
    try:
        step = ckpt.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no checkpoint in {run_dir}/checkpoints")
        state, meta = compact.restore_full(ckpt, step, trainer, cfg)
    finally:
        ckpt.close()  # before the interpreter exits (orbax's threads)
    return trainer, state, {**meta, "step": step, "run_dir": os.path.abspath(run_dir)}


def load_policy(path: str, step: int | None = None, **changes) -> tuple[Any, Any, dict]:
    """``(trainer, params, meta)`` of a portable file (``portable.is_portable``) or of a run
    directory's checkpoint ``step`` (None: the latest); ``params`` of every seed (a
    leading seed axis for several). ``PortableError`` / ``CheckpointError`` if unusable."""
    if not portable.is_portable(path):
        trainer, state, meta = load_state(path, step, **changes)
        return trainer, state.params, meta
    header, leaves = portable.load(path)
    run_dir = os.path.dirname(os.path.abspath(path))
    cfg = config.replace(TrainConfig.from_dict(header["config"]),
                         **{"run.runs_dir": run_dir, **changes})
    trainer = make_trainer(cfg)
    params = portable.params_of(trainer, path, leaves)
    counters = header["counters"]
    return trainer, params, {**counters, "step": counters.get("calls"), "run_dir": run_dir}


__all__ = ["load_policy", "load_state", "run_config"]
