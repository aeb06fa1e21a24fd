"""Processes and the device checks of a config (data parallelism with ``jax.sharding``;
the shardings themselves are ``pair_jax.blocks.sharding``).

The run's devices must divide every batch that is split over them (``divisibility``,
``problems``: part of ``pair_jax.run.make_trainer``'s pre-flight).

Past one host, the same mesh spans processes through ``jax.distributed.initialize``
(``initialize``: from ``parallel.*`` or ``$JAX_COORDINATOR_ADDRESS``,
``$JAX_NUM_PROCESSES``, ``$JAX_PROCESS_ID``; CPU processes use gloo collectives).
"""

from __future__ import annotations

import os
from typing import Any

import jax

from pair_jax import algorithms
from pair_jax.blocks import sharding
from pair_jax.config import ParallelConfig, TrainConfig, minibatch_size
from pair_jax.errors import ConfigError


# ------------------------------------------------------------------- processes
def distributed_settings(p: ParallelConfig | None) -> dict[str, Any] | None:
    """``jax.distributed.initialize`` arguments from ``p`` and the environment, or None
    when the run is one process."""
    p = p or ParallelConfig()
    address = p.coordinator_address or os.environ.get("JAX_COORDINATOR_ADDRESS", "")
    if not (p.distributed or address):
        return None
    nproc = p.num_processes or int(os.environ.get("JAX_NUM_PROCESSES", "0"))
    pid = p.process_id if p.process_id >= 0 else int(os.environ.get("JAX_PROCESS_ID", "-1"))
    return {"coordinator_address": address or None, "num_processes": nproc or None,
            "process_id": pid if pid >= 0 else None}


def initialize(p: ParallelConfig | None = None) -> None:
    """Starts JAX's multi-process runtime once, if ``p`` or the environment asks for it.

    Must run before anything else touches a JAX backend. Missing values are left to
    JAX's cluster detection (SLURM, Open MPI, ...).
    """
    settings = distributed_settings(p)
    if settings is None or jax.distributed.is_initialized():
        return
    # CPU processes need a collectives implementation across processes; no effect on GPUs
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(**settings)


def is_main_process() -> bool:
    """Process 0 writes the logs and config; every process takes part in checkpoints."""
    return jax.process_index() == 0


def divisibility(cfg: TrainConfig, n: int) -> list[tuple[str, int]]:
    """``(field, value)`` of every batch size that the data axis of ``n`` devices splits."""
    out = [("ppo.num_envs", cfg.ppo.num_envs),
           ("ppo.num_minibatches (the minibatch size)", minibatch_size(cfg))]
    if cfg.algo != "ppo":
        caps = cfg.pair.stores
        out += [("pair.stores.demo_capacity", caps.demo_capacity),
                ("pair.stores.failure_capacity", caps.failure_capacity)]
        if algorithms.plan(cfg).algo.reduction:
            out.append(("pair.reduction.chunk", cfg.pair.reduction.chunk or caps.failure_capacity))
    return out


def problems(cfg: TrainConfig) -> list[str]:
    """The device problems of ``cfg``: more devices asked for than visible, and every
    batch size that the run's devices do not divide (one line each, naming the field)."""
    try:
        n = len(sharding.devices(cfg.parallel))
    except ConfigError as e:  # more devices asked for than visible
        return [str(e)]
    if n == 1:
        return []
    return [f"{name}: {value} is not divisible by the {n} devices of the data axis "
            "(set parallel.num_devices to use fewer)"
            for name, value in divisibility(cfg, n) if value % n]


