"""What both trainers share: the env, the networks, the compiled calls over the run's
devices, and the run's state (one seed, or several on a leading axis).

A trainer is built by ``pair_jax.trainers.build`` (through ``pair_jax.run.make_trainer``,
which first runs the pre-flight checks) from a config, its env and its networks. A
subclass defines the pure parts: ``init_state(rng) -> state`` and ``train_step(state) ->
(state, metrics)`` (``PPOTrainer``: PPO iterations; ``PhaseTrainer``: a phase). This
class compiles them once under their own names, ``init`` and ``train_call`` (with
``init_seeds`` and ``seeds_call`` of several lanes), with in/out shardings on the run's
mesh (``pair_jax.blocks.sharding``), and adds what the host loop calls: ``init_run``,
``run_call``, ``evaluate_run``, ``abstract_state``.

Several lanes (``run.num_seeds`` seeds times ``run.sweep``'s variants, ``pair_jax.sweep``)
are one state with a leading lane axis, moved by ``vmap``; a lane's swept values are
traced inputs of the compiled call, and ``variant(values)`` is the trainer of the config
that has them (its parts rebuilt by ``derive``, inside the trace).
"""

from __future__ import annotations

from functools import partial
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs_mjx.base import GoalEnv
from envs_mjx.wrappers import AutoReset
from pair_jax import algorithms, sweep
from pair_jax.blocks import curriculum, ppo, sharding
from pair_jax.blocks.curriculum import CurriculumState
from pair_jax.blocks.evaluate import make_evaluate
from pair_jax.blocks.tree import strong_types
from pair_jax.config import TrainConfig
from pair_jax.errors import ConfigError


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
    """The env, networks and compiled functions of one config (see the module docstring)."""

    sharded_fields: tuple[str, ...] = ("env_state",)
    """fields of the state split on the data axis (their leading axis is a batch)"""
    derive: Callable[[TrainConfig], "Trainer"] | None = None
    """``derive(cfg)``: the trainer of ``cfg`` with this one's env and networks (set by
    ``trainers.parts.compose``; what ``variant`` rebuilds a sweep's parts with)"""

    def __init__(self, cfg: TrainConfig, env: GoalEnv, nets: Any, optimizer: Any = None):
        self.cfg = cfg
        self.env = env
        self.auto_env = AutoReset(env)
        self.nets = nets
        self.curriculum = cfg.curriculum if cfg.curriculum.enabled else None
        self.optimizer = ppo.make_optimizer(cfg.ppo) if optimizer is None else optimizer
        """PPO's optimiser (``ppo.make_optimizer``; given: the one the online learner uses)"""
        self.steps_per_iteration = algorithms.round_size(cfg)
        self.num_seeds = cfg.run.num_seeds
        """seeds of every variant"""
        self.variants = sweep.variants(cfg.run.sweep)
        """``run.sweep``'s variants (``[{}]``: no sweep)"""
        self.lanes = sweep.lanes(cfg)
        """the state's lanes (variant, seed), in the order of its leading axis"""
        self.num_lanes = len(self.lanes)
        self.stacked = self.num_lanes > 1
        """the state has a leading lane axis (several seeds or variants)"""
        # the data axis: batch fields of the state split over the devices, the rest
        # replicated; the jits are built on first use, once the state's shapes are known
        self.mesh = sharding.make_mesh(cfg)
        self._abstract: Any = None
        rep = sharding.replicated(self.mesh)

        def state_in_out(seeds: bool, extra_in=(), extra_out=()):
            ss = self.state_sharding(seeds)
            return {"in_shardings": (ss, *extra_in), "out_shardings": (ss, rep, *extra_out)}

        # jitted so that its outputs are committed device arrays like train_call's:
        # otherwise the first train_call compiles twice (uncommitted vs committed inputs)
        self.init = sharding.MeshJit(self.mesh, self.init_state,
                                     lambda: {"out_shardings": self.state_sharding()})
        """``init_state`` compiled"""
        self.train_call = sharding.MeshJit(self.mesh, self.train_step,
                                           lambda: state_in_out(False))
        """``train_step`` compiled"""
        # the run's state: one lane as is, several on a leading axis (seeds x variants)
        self.init_seeds = sharding.MeshJit(
            self.mesh, self.init_seeds_state,
            lambda: {"in_shardings": (rep, rep), "out_shardings": self.state_sharding(True)})
        """``init_seeds_state`` compiled"""
        self.seeds_call = sharding.MeshJit(self.mesh, self.seeds_step,
                                           lambda: state_in_out(True, (rep, rep), (rep,)))
        """``seeds_step`` compiled"""
        evaluate = make_evaluate(env, nets, cfg.run.eval_episodes)
        self.evaluate = jax.jit(evaluate, static_argnames="task")
        self.evaluate_seeds = jax.jit(
            lambda params, rng, task=None, task_params=None: jax.vmap(
                partial(evaluate, task=task, task_params=task_params))(params, rng),
            static_argnames="task",
        )

    # ------------------------------------------------------------ pure parts
    def init_state(self, rng: jax.Array) -> Any:
        """A fresh run's state (one seed): ``initial_state`` unless a subclass adds to it."""
        return self.initial_state(rng)

    def initial_state(self, rng: jax.Array) -> Any:
        """A fresh run's state before anything is learned (no warm start): what a
        resume from a portable file starts from (PPO: ``fresh``)."""
        return self.fresh(rng)

    def init_seeds_state(self, keys: jax.Array, values: dict[str, jax.Array]) -> Any:
        """``init_state`` of every lane's key ``[L]``, stacked; ``values``: the lanes' swept
        values (field -> ``[L]``, ``lane_values``). See ``map_lanes``."""
        return self.map_lanes(lambda t, k: t.init_state(k), keys, values)

    def map_lanes(self, fn: Callable[["Trainer", jax.Array], Any], keys: jax.Array,
                  values: dict[str, jax.Array]) -> Any:
        """``fn(trainer of lane l's variant, keys[l])`` of every lane, stacked, one lane after
        another (``lax.map``, not ``vmap``): what a run's start computes once. Each lane's
        start is then the one-lane program's, and no batched LAPACK call (the orthogonal
        initialisers' QR) runs on XLA's CPU thread pool, where on 2 cores it never returns
        (the hang of ``envs_mjx.cpu_linalg``, for ``geqrf``)."""
        return jax.lax.map(lambda kv: fn(self.variant(kv[1]), kv[0]), (keys, values))

    def variant(self, values: dict[str, Any]) -> "Trainer":
        """The trainer of this config with ``values`` (field -> scalar, traced in a
        compiled step) in its swept fields: built anew by ``derive`` (the same env and
        networks); this trainer itself without values."""
        if not values:
            return self
        if self.derive is None:
            raise ConfigError("run.sweep: this trainer was not built by pair_jax.trainers."
                              "parts (build or compose), which rebuild it per variant")
        return self.derive(sweep.with_values(self.cfg, values))

    def lane_values(self) -> dict[str, jax.Array]:
        """Every lane's value of each swept field: ``{field: float32 [L]}`` (empty without
        a sweep); the traced inputs of ``init_seeds`` and ``seeds_call``."""
        return {name: jnp.asarray([self.variants[lane.variant][name] for lane in self.lanes],
                                  jnp.float32)
                for name in sweep.swept_fields(self.cfg)}

    def train_step(self, state):
        """What one compiled call does: ``(state, metrics)``."""
        raise NotImplementedError

    def fresh(self, rng: jax.Array) -> TrainState:
        """New parameters, optimiser, and ``num_envs`` fresh tasks (drawn from the
        curriculum's first probabilities, if there is one)."""
        k_params, k_env, k_run = jax.random.split(rng, 3)
        params = self.nets.init(k_params, self.env.observation_size)
        opt_state = self.optimizer.init(ppo.trainable(params))
        keys = jax.random.split(k_env, self.cfg.ppo.num_envs)
        cur_state, task_params = None, None
        if self.curriculum is not None:
            cur_state = curriculum.init(self.curriculum)
            task_params = curriculum.probs(self.curriculum, cur_state)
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

    def seeds_step(self, ts, total_env_steps: jax.Array, values: dict[str, jax.Array]):
        """``train_step`` of every lane at once (``vmap``), each with its swept ``values``
        (``lane_values``); a lane that has already spent ``total_env_steps`` keeps its
        state, so each lane stops where its own run would.

        Returns ``(state, metrics [L], advanced [L])``.
        """
        advanced = ts.env_steps < total_env_steps
        new, metrics = jax.vmap(lambda s, v: self.variant(v).train_step(s))(ts, values)

        def keep(n, o):
            return jnp.where(advanced.reshape(advanced.shape + (1,) * (n.ndim - 1)), n, o)

        return jax.tree.map(keep, new, ts), metrics, advanced

    # ------------------------------------------------------- the run's state
    def seed_keys(self) -> jax.Array:
        """PRNG keys of the run's lanes, ``PRNGKey(lane.seed)``: one key, or ``[L]``."""
        if not self.stacked:
            return jax.random.PRNGKey(self.cfg.run.seed)
        return jnp.stack([jax.random.PRNGKey(lane.seed) for lane in self.lanes])

    def init_run(self) -> Any:
        """A fresh run's state: ``init`` of each lane, stacked when there are several.

        Lane ``(v, s)`` of the stack is the state a one-seed run of variant ``v`` alone
        (``sweep.variant_config``) with seed ``s`` starts from, and ``run_call`` moves it as
        that run's ``train_call`` would.
        """
        if not self.stacked:
            return self.init(self.seed_keys())
        return self.init_seeds(self.seed_keys(), self.lane_values())

    def run_call(self, ts, total_env_steps: int):
        """One compiled call of the run: ``(state, metrics, advanced)`` on the host, the
        metrics and ``advanced`` with a leading lane axis (length 1 for one lane)."""
        if not self.stacked:
            ts, metrics = self.train_call(ts)
            metrics = jax.tree.map(lambda x: np.asarray(x)[None], jax.device_get(metrics))
            return ts, metrics, np.ones(1, bool)
        ts, metrics, advanced = self.seeds_call(ts, jnp.asarray(total_env_steps, jnp.int32),
                                                self.lane_values())
        return ts, jax.device_get(metrics), np.asarray(advanced)

    def evaluate_run(self, ts, rng_offset: int, task: str | None = None,
                     task_params: Any = None) -> dict[str, np.ndarray]:
        """The evaluation (``blocks.evaluate.make_evaluate``: ``success`` and the rest)
        ``[L]`` of every lane (fresh tasks, drawn from ``task_params`` if given, or the
        named ``task``), each lane drawing its tasks from ``fold_in(its rng, rng_offset)``."""
        if not self.stacked:
            ev = self.evaluate(ts.params, jax.random.fold_in(ts.rng, rng_offset), task=task,
                               task_params=task_params)
            return {k: np.asarray(v)[None] for k, v in jax.device_get(ev).items()}
        keys = jax.vmap(lambda k: jax.random.fold_in(k, rng_offset))(ts.rng)
        ev = self.evaluate_seeds(ts.params, keys, task=task, task_params=task_params)
        return {k: np.asarray(v) for k, v in jax.device_get(ev).items()}

    def seed_state(self, ts, k: int) -> Any:
        """Lane ``k``'s state of a run's state (the state itself for one lane)."""
        return ts if not self.stacked else jax.tree.map(lambda x: x[k], ts)

    def one_seed_abstract(self) -> Any:
        """``jax.eval_shape`` of ``init_state`` (one seed), computed once."""
        if self._abstract is None:
            self._abstract = jax.eval_shape(self.init_state, jax.random.PRNGKey(0))
        return self._abstract

    def state_sharding(self, seeds: bool = False) -> Any:
        """Shardings of the state (``seeds``: of the several-lane state) on ``self.mesh``."""
        abstract = self.one_seed_abstract()
        if seeds:
            abstract = jax.tree.map(
                lambda a: jax.ShapeDtypeStruct((self.num_lanes, *a.shape), a.dtype), abstract)
        return sharding.state_shardings(self.mesh, abstract, self.sharded_fields,
                                        axis=1 if seeds else 0)

    def abstract_state(self) -> Any:
        """Shapes and shardings of the run's state (what a checkpoint holds, restored
        onto this run's devices whatever devices wrote it)."""
        if self.stacked:
            abstract = jax.eval_shape(self.init_seeds_state, self.seed_keys(), self.lane_values())
        else:
            abstract = jax.eval_shape(self.init_state, self.seed_keys())
        return sharding.with_shardings(abstract, self.state_sharding(self.stacked))
