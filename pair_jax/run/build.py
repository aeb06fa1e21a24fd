"""``make_trainer(cfg)``: the one way to get a trainer, after the pre-flight checks.

1. ``cfg.validate()``: the config alone (static; the first impossible field).
2. The pre-flight, which needs the runtime: JAX's multi-process start
   (``run.parallel.initialize``), the devices (``run.parallel.problems``: visible,
   dividing every split batch), the env with its options and what the algorithm needs
   of it (``trainers.checks.problems``: object tokens, curriculum levels, episode
   lengths). Every problem found is reported at once, one line each naming its field,
   in one ``ConfigError``.
3. The trainer, composed from the algorithm's parts (``trainers.parts.build``), then
   the memory estimate of its own abstract state against the device's memory
   (``run.memory.problem``; skipped with ``check_memory=False``).

Nothing is compiled: the trainer's calls compile on first use.
"""

from __future__ import annotations

from pair_jax.config import TrainConfig
from pair_jax.errors import ConfigError
from pair_jax.run import memory, parallel
from pair_jax.trainers import checks
from pair_jax.trainers.base import Trainer
from pair_jax.trainers.parts import build


def preflight(cfg: TrainConfig):
    """The env of ``cfg`` once every runtime check before building passes; else one
    ConfigError listing every problem (a line each)."""
    parallel.initialize(cfg.parallel)
    problems = parallel.problems(cfg)
    env = None
    try:
        env = checks.make_env(cfg)
    except ConfigError as e:
        problems.append(str(e))
    if env is not None:
        problems += checks.problems(cfg, env)
    if problems:
        raise ConfigError("\n".join(problems))
    return env


def make_trainer(cfg: TrainConfig, check_memory: bool = True) -> Trainer:
    """The trainer of ``cfg`` (``PPOTrainer`` or ``PhaseTrainer``), checked first (see the
    module docstring); ``check_memory=False`` skips the memory estimate."""
    cfg = cfg.validate()
    trainer = build(cfg, preflight(cfg))
    if check_memory:
        problem = memory.problem(trainer)
        if problem:
            raise ConfigError(problem)
    return trainer
