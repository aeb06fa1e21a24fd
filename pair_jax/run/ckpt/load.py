"""Loading what a run learned, one way for every tool (``pair-jax evaluate``, ``export``,
``render``, ``run.init_from``): from a run directory's checkpoint or a portable file.

Each loader returns ``meta``: the checkpoint's counters (``calls``, ``env_steps``, ...) with
``step`` (the checkpoint, or the file's calls) and ``run_dir`` (where the run or file lies).
"""

from __future__ import annotations

import json
import os
from typing import Any

import jax
import numpy as np

from pair_jax import config
from pair_jax.config import TrainConfig
from pair_jax.errors import ConfigError
from pair_jax.run.build import make_trainer
from pair_jax.run.ckpt import portable, restore
from pair_jax.run.ckpt.store import CheckpointError, Checkpointer


def run_config(run_dir: str, **changes) -> TrainConfig:
    """The config of a run directory, its ``runs_dir`` set to where the directory is and
    ``changes`` (dotted fields) applied; ``ConfigError`` if it has no ``config.json``,
    ``CheckpointError`` naming it if it is not a readable config."""
    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path):
        raise ConfigError(f"{run_dir} is not a run directory (no config.json)")
    try:
        with open(path) as f:
            cfg = TrainConfig.from_dict(json.load(f))
    except (ValueError, TypeError, KeyError) as e:
        raise CheckpointError(f"{path} is not a readable run config ({type(e).__name__}: "
                              f"{str(e).splitlines()[0] if str(e) else ''}); restore it "
                              "from a copy, or start a new run") from None
    return config.replace(cfg, **{  # where it started from: not needed
        "run.runs_dir": os.path.dirname(os.path.abspath(run_dir)), "run.init_from": "",
        **changes})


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
        state, meta = restore(ckpt, step, trainer, cfg)
    finally:
        ckpt.close()  # before the interpreter exits (orbax's threads)
    return trainer, state, {**meta, "step": step, "run_dir": os.path.abspath(run_dir)}


def load_policy(path: str, step: int | None = None, **changes) -> tuple[Any, Any, dict]:
    """``(trainer, params, meta)`` of a portable file or of a run directory's checkpoint
    ``step`` (None: the latest); ``params`` of every lane (a leading lane axis for several)."""
    if not os.path.isfile(path):
        trainer, state, meta = load_state(path, step, **changes)
        return trainer, state.params, meta
    header, leaves = portable.load(path)
    run_dir = os.path.dirname(os.path.abspath(path))
    cfg = config.replace(TrainConfig.from_dict(header["config"]),
                         **{"run.runs_dir": run_dir, "run.init_from": "", **changes})
    trainer = make_trainer(cfg)
    counters = header["counters"]
    params = portable.tree_like(path, leaves, trainer.program.abstract_state().params, ".params")
    return trainer, params, {**counters, "step": counters.get("calls"), "run_dir": run_dir}


def init_params(params: Any, path: str, stacked: bool) -> tuple[Any, list[str]]:
    """``params`` (a new run's, ``stacked``: with a lane axis) with every net that the run
    ``path`` (``run.init_from``) also has replaced by that run's; nets only it has are
    ignored. Returns ``(params, the nets kept fresh)``; ``ConfigError`` naming
    ``init_from`` when a net's shapes differ."""
    if os.path.isfile(path):
        source = {k: v for k, v in portable.load(path)[1].items() if k.startswith(".params")}
    else:  # a run directory's latest checkpoint, on the host
        source = {".params" + jax.tree_util.keystr(p): np.asarray(x)
                  for p, x in jax.tree_util.tree_flatten_with_path(load_policy(path)[1])[0]}
    nets = {k.split("]")[0] + "]" for k in source}
    flat, treedef = jax.tree_util.tree_flatten_with_path(params)
    out, fresh = [], set()
    for p, x in flat:
        k = ".params" + jax.tree_util.keystr(p)
        net = k.split("]")[0] + "]"
        if net not in nets:
            fresh.add(net[len(".params"):])
            out.append(x)
            continue
        v = source.get(k)
        if v is not None and stacked and v.shape == x.shape[1:]:
            v = np.broadcast_to(v, x.shape)  # one source lane for every lane
        if v is None or v.shape != x.shape:
            got = "lacks it" if v is None else f"has shape {v.shape}"
            raise ConfigError(f"init_from: {path} {got} for {k[len('.params'):]}, this run "
                              f"needs {x.shape}: start from a run of the same networks and "
                              "env (or several lanes from a one-lane file), or leave "
                              "run.init_from empty")
        out.append(jax.device_put(np.asarray(v, x.dtype), x.sharding))
    return jax.tree_util.tree_unflatten(treedef, out), sorted(fresh)
