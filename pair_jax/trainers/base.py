"""What both trainers share: the env, the networks, the config's hyperparameters, the
run's lanes, and the fresh state of one lane.

A trainer is built by ``pair_jax.trainers.build`` (through ``pair_jax.run.make_trainer``,
which first runs the pre-flight checks) from a config, its env and its networks. It is
two pure functions of one lane: ``init(rng, hp) -> state`` and ``step(state, hp) ->
(state, metrics)`` (``PPOTrainer``: PPO iterations; ``PhaseTrainer``: a phase), ``hp``
being the swept numbers (``pair_jax.hyper.Hyper``; ``trainer.hp``: the config's). Its
``program`` (``pair_jax.trainers.program.Program``) is what runs them: every lane of the
run (``run.num_seeds`` seeds times ``run.sweep``'s variants) by one ``vmap``, compiled
on the run's mesh.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from envs_mjx.base import GoalEnv
from envs_mjx.wrappers import AutoReset
from pair_jax import algorithms, hyper, sweep
from pair_jax.blocks import curriculum, ppo, sharding
from pair_jax.blocks.curriculum import CurriculumState
from pair_jax.blocks.evaluate import make_evaluate
from pair_jax.blocks.tree import strong_types
from pair_jax.config import TrainConfig
from pair_jax.hyper import Hyper
from pair_jax.trainers.program import Program


@struct.dataclass
class TrainState:
    """Everything a PPO run carries from one iteration to the next."""

    params: Any
    opt_state: Any
    env_state: Any
    rng: jax.Array
    env_steps: jax.Array
    iteration: jax.Array
    curriculum: CurriculumState | None = None
    """the curriculum's state (None without one)"""


class Trainer:
    """The env, networks and pure steps of one config (see the module docstring)."""

    sharded_fields: tuple[str, ...] = ("env_state",)
    """fields of the state split on the data axis (their leading axis is a batch)"""

    def __init__(self, cfg: TrainConfig, env: GoalEnv, nets: Any, optimizer: Any = None):
        self.cfg = cfg
        self.env = env
        self.auto_env = AutoReset(env)
        self.nets = nets
        self.hp = hyper.of(cfg)
        """the config's hyperparameters (Python numbers: constants of a one-lane program)"""
        self.curriculum = cfg.curriculum if cfg.curriculum.enabled else None
        self.cl_ratio0 = None if self.curriculum is None else curriculum.initial_cl_ratio(
            self.curriculum, env.default_task_params())
        """the curriculum's first hand-clearance relaxation (the env's task parameters'
        extra last entry; None without one)"""
        self.optimizer = ppo.make_optimizer(cfg.ppo, self.hp.ppo) if optimizer is None \
            else optimizer
        """PPO's optimiser at the config's numbers: what ``init`` makes its state with
        (given: the online learner's; a step builds its lane's own from ``hp``)"""
        self.plan = algorithms.plan(cfg)
        """what the algorithm runs under ``cfg`` (``pair_jax.algorithms.Plan``)"""
        self.steps_per_iteration = self.plan.round_size
        self.num_seeds = cfg.run.num_seeds
        """seeds of every variant"""
        self.variants = sweep.variants(cfg.run.sweep)
        """``run.sweep``'s variants (``[{}]``: no sweep)"""
        self.lanes = sweep.lanes(cfg.run)
        """the state's lanes (variant, seed), in the order of its leading axis"""
        self.num_lanes = len(self.lanes)
        self.stacked = self.num_lanes > 1
        """the state has a leading lane axis (several seeds or variants)"""
        self.mesh = sharding.make_mesh(cfg.parallel)
        """the run's devices (one ``data`` axis: ``pair_jax.blocks.sharding``)"""
        self.evaluate = jax.jit(make_evaluate(env, nets, cfg.run.eval_episodes),
                                static_argnames="task")
        """one lane's evaluation: ``evaluate(params, rng, task=None, task_params=None)``"""

    # ------------------------------------------------------------ pure parts
    def init(self, rng: jax.Array, hp: Hyper, warm: bool = True) -> Any:
        """A fresh lane's state: new parameters, optimiser, and ``num_envs`` fresh tasks
        (drawn from the curriculum's first probabilities, if there is one); ``warm``:
        with the warm start where the trainer has one (a resume from a portable file
        starts from the state without it)."""
        del warm  # PPO has none
        k_params, k_env, k_run = jax.random.split(rng, 3)
        params = self.nets.init(k_params, self.env.observation_size)
        opt_state = self.optimizer.init(ppo.trainable(params))
        keys = jax.random.split(k_env, self.cfg.ppo.num_envs)
        cur_state, task_params = None, None
        if self.curriculum is not None:
            cur_state = curriculum.init(self.curriculum, self.cl_ratio0)
            task_params = curriculum.probs(self.curriculum, cur_state, hp.curriculum)
        env_state = jax.vmap(self.auto_env.reset, in_axes=(0, None))(keys, task_params)
        return strong_types(TrainState(
            params=params,
            opt_state=opt_state,
            env_state=env_state,
            rng=k_run,
            env_steps=jnp.zeros((), jnp.int32),
            iteration=jnp.zeros((), jnp.int32),
            curriculum=cur_state,
        ))

    def step(self, state, hp: Hyper):
        """What one compiled call does to one lane: ``(state, metrics)``."""
        raise NotImplementedError

    # ------------------------------------------------------- the run's lanes
    @functools.cached_property
    def program(self) -> Program:
        """The run's compiled ``init`` and ``step`` over its lanes (built once, on first
        use: ``pair_jax.trainers.program.Program``)."""
        return Program(self)

    def seed_state(self, ts, k: int) -> Any:
        """Lane ``k``'s state of a run's state (the state itself for one lane)."""
        return ts if not self.stacked else jax.tree.map(lambda x: x[k], ts)

    def one_seed_abstract(self) -> Any:
        """``jax.eval_shape`` of ``init`` (one lane), computed once."""
        return self._abstract

    @functools.cached_property
    def _abstract(self) -> Any:
        return jax.eval_shape(lambda k: self.init(k, self.hp), jax.random.PRNGKey(0))
