"""Loading what a run learned, one way for every tool (``pair-jax evaluate``, ``export``,
``render``): from a run directory's checkpoint or from a portable file.

* ``run_config(run_dir)``: the config a run directory's ``config.json`` holds.
* ``load_state(run_dir, step)``: the trainer of that config and the whole state of its
  checkpoint ``step`` (the latest when None), as ``pair_jax.run.compact.restore_full``
  restores it.
* ``load_policy(path, step)``: the trainer and the parameters of every lane (a
  leading lane axis for several: seeds, and a sweep's variants), from a run directory
  or a portable file (``pair_jax.run.portable``).
* ``variant_lanes(cfg, variant)``: the lanes a tool's ``--variant`` picks (refused with
  one line when the run has no such variant); ``take_lanes`` cuts them out of a state
  or its parameters; ``one_variant`` is a sweep's variant as a run of its own (what
  ``pair-jax export --variant`` writes).

Each returns ``meta``: the checkpoint's counters (``calls``, ``env_steps``, ...) with
``step`` (the checkpoint, or the portable file's calls) and ``run_dir`` (where the run
or the file lies). A run that resumes reads its state in ``pair_jax.run.loop``.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np

from pair_jax import config, sweep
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
    directory's checkpoint ``step`` (None: the latest); ``params`` of every lane (a
    leading lane axis for several, ``trainer.lanes``). ``PortableError`` / ``CheckpointError`` if unusable."""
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


def variant_lanes(cfg: TrainConfig, variant: int | None) -> list[int]:
    """The lanes (positions on the state's leading axis, ``sweep.lanes``) of ``variant``
    of ``cfg``'s sweep, in seed order; every lane for None. ``ConfigError`` naming
    ``--variant`` and the valid range when the run has no such variant or no sweep."""
    lanes = sweep.lanes(cfg)
    if variant is None:
        return list(range(len(lanes)))
    variants = sweep.variants(cfg.run.sweep)
    if len(variants) == 1:
        raise ConfigError(f"--variant {variant}: this run has no sweep (run.sweep is empty), "
                          "so there is no variant to pick; leave --variant out")
    if not 0 <= variant < len(variants):
        listed = "; ".join(f"{v}: {sweep.label(values)}" for v, values in enumerate(variants))
        raise ConfigError(f"--variant {variant}: out of range; this run's sweep has variants "
                          f"0 to {len(variants) - 1} ({listed})")
    return [k for k, lane in enumerate(lanes) if lane.variant == variant]


def take_lanes(tree: Any, lanes: list[int], num_lanes: int) -> Any:
    """The part of a run's state (or parameters; ``num_lanes`` on its leading axis when
    more than one) that ``lanes`` hold, as a run of those lanes alone holds it: one lane
    without the axis, several with it; ``tree`` itself for every lane."""
    if lanes == list(range(num_lanes)):
        return tree
    if len(lanes) == 1:
        return jax.tree.map(lambda x: x[lanes[0]], tree)
    index = np.asarray(lanes)
    return jax.tree.map(lambda x: x[index], tree)


def one_variant(cfg: TrainConfig, state: Any, counters: dict[str, Any], logs: dict[str, str],
                variant: int) -> tuple[TrainConfig, Any, dict[str, Any], dict[str, str]]:
    """Variant ``variant`` of a sweep run as a run of its own: its config
    (``sweep.variant_config``: its values set, no sweep), its lanes' state, the counters
    of those lanes (``counters["seed_env_steps"]``, one per lane of the sweep, cut to the
    variant's; ``env_steps`` their least) and its rows of the logs
    (``portable.variant_logs``). ``ConfigError`` as ``variant_lanes``."""
    lanes = variant_lanes(cfg, variant)
    mine = [int(counters["seed_env_steps"][k]) for k in lanes]
    counters = {**counters, "seed_env_steps": mine, "env_steps": min(mine)}
    logs = portable.variant_logs(logs, variant, sweep.swept_fields(cfg), len(lanes) > 1)
    values = sweep.variants(cfg.run.sweep)[variant]
    return (sweep.variant_config(cfg, values), take_lanes(state, lanes, len(sweep.lanes(cfg))),
            counters, logs)


__all__ = ["load_policy", "load_state", "one_variant", "run_config", "take_lanes",
           "variant_lanes"]
