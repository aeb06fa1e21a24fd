"""The run: compiled PPO iterations, evaluation, logging, orbax checkpoints, resume.

``Trainer(cfg)`` builds every compiled function once from a config. A PPO
iteration (rollout scan -> GAE -> epochs x minibatches) is one pure function of
``TrainState``; ``run.iterations_per_call`` of them are fused into one jitted
``lax.scan``, and the host only logs, evaluates and checkpoints between calls.
A run resumed from its last checkpoint continues exactly as if it had not
stopped: everything that evolves (parameters, optimiser, env states, RNG,
counters, the curriculum) lives in ``TrainState`` and is saved whole.

With ``curriculum.enabled`` every iteration ends with one curriculum update on the
episodes its rollout ended (``curriculum_update``), whose probabilities become the
``task_params`` that every env's next reset draws from; a call's metrics carry the
curriculum's state at its end (``curriculum/level``, ``curriculum/success_level_<n>``).
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import os
import sys
import time
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import envs_mjx
from envs_mjx.wrappers import AutoReset
from pair_jax import curriculum, intrinsic, parallel, portable, ppo
from pair_jax.checkpoint import CheckpointError, Checkpointer, config_differences
from pair_jax.config import ConfigError, TrainConfig, batch_size, env_overrides
from pair_jax.curriculum import CurriculumConfig, CurriculumState
from pair_jax.evaluate import make_evaluate
from pair_jax.networks import Networks, make_networks
from pair_jax.rollout import Transition, episode_stats, rollout
from pair_jax.runlock import RunLock, RunLockedError


class NonFiniteError(FloatingPointError):
    """NaN or inf appeared in observations, losses or parameters."""


@struct.dataclass
class TrainState:
    """Everything a run carries from one iteration to the next."""

    params: Any
    opt_state: Any
    env_state: Any
    rng: jax.Array
    env_steps: jax.Array
    iteration: jax.Array
    curriculum: CurriculumState | None = None
    """the curriculum's state (None without one)"""


def with_task_params(env_state, task_params: jax.Array):
    """Every env of the batch ``env_state`` draws its next task with ``task_params``."""
    n = env_state.obs.shape[0]
    tiled = jnp.broadcast_to(task_params, (n,) + jnp.shape(task_params))
    return env_state.replace(info={**env_state.info, "task_params": tiled})


def curriculum_update(cfg: CurriculumConfig, state: CurriculumState, env_state,
                      tr: Transition) -> tuple[CurriculumState, Any]:
    """One curriculum update on the episodes that ended in ``tr [T, B]``.

    An ended episode's level is ``tr.level`` (read before the step, so the auto-reset's
    new episode does not overwrite it) and its success ``tr.success`` at its last
    step; they enter the windows in time order. Returns the new state and
    ``env_state`` with the new level probabilities as every env's ``task_params``.
    """
    state, probs = curriculum.update(cfg, state, tr.level.reshape(-1), tr.success.reshape(-1),
                                     tr.done.reshape(-1) > 0.5)
    return state, with_task_params(env_state, probs)


def curriculum_metrics(cfg: CurriculumConfig | None, state: CurriculumState | None) -> dict:
    """The curriculum's scalars at the end of a call (none without a curriculum)."""
    if cfg is None:
        return {}
    out = curriculum.metrics(cfg, state)
    del out["curriculum/switch_offline"]  # a flag of one update, not of a call
    return out


def ppo_batch(nets: Networks, params, tr: Transition, cfg, alpha: float | None = None
              ) -> tuple[ppo.Batch, dict]:
    """GAE targets for both value heads, with the intrinsic reward on the total head.

    ``tr`` is ``[T, B]``; values are those of the current parameters (the ones
    that collected ``tr``). The intrinsic reward is ``intrinsic.value_difference`` of
    the sparse head, scaled by ``alpha`` (``None``: ``cfg.intrinsic_alpha``; an
    algorithm without it passes 0). Returns a flat ``Batch`` and reward metrics.
    """
    v_total, v_sparse = nets.values(params, tr.obs)
    nv_total, nv_sparse = nets.values(params, tr.next_obs)
    r_int = intrinsic.value_difference(
        v_sparse, nv_sparse, cfg.intrinsic_alpha if alpha is None else alpha,
        tr.done if cfg.intrinsic_zero_at_episode_end else None,
    )
    adv, ret_total = ppo.gae(
        tr.reward + r_int, v_total, nv_total, tr.success, tr.done, cfg.gamma, cfg.gae_lambda
    )
    _, ret_sparse = ppo.gae(
        tr.reward, v_sparse, nv_sparse, tr.success, tr.done, cfg.gamma, cfg.gae_lambda
    )
    batch = ppo.Batch(
        obs=tr.obs,
        action=tr.action,
        log_prob=tr.log_prob,
        advantage=adv,
        return_total=ret_total,
        return_sparse=ret_sparse,
        value_total=v_total,
        value_sparse=v_sparse,
    )
    flat = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), batch)
    return flat, {"reward/env": tr.reward.mean(), "reward/intrinsic": r_int.mean(),
                  "value/sparse": v_sparse.mean()}


class Trainer:
    """Builds the env, networks and compiled functions of one config.

    ``Trainer(cfg)`` is the PPO trainer for ``algo="ppo"``; for every other
    algorithm it returns a ``pair_jax.phase.PhaseTrainer`` (a subclass whose call is
    a whole phase; ``phase.trainer_class`` picks AWAC's or DT's own subclass), so
    callers need not know which algorithm a config runs.
    """

    def __new__(cls, cfg: TrainConfig, **kwargs):
        if cls is Trainer and cfg.algo != "ppo":
            from pair_jax.phase import trainer_class  # noqa: PLC0415  (phase imports train)

            cls = trainer_class(cfg)
        return super().__new__(cls)

    def __init__(self, cfg: TrainConfig, check_memory: bool = True):
        """``check_memory=False``: validate without the memory estimate (which builds a
        trainer of its own, ``pair_jax.memory``)."""
        self.cfg = cfg.validate(check_memory=check_memory)
        try:
            self.env = envs_mjx.make(cfg.env, **env_overrides(cfg))
        except (TypeError, ValueError) as e:
            raise ConfigError(f"env_options: {e}") from None
        self.auto_env = AutoReset(self.env)
        self.nets = self.make_networks()
        self.curriculum = self._check_curriculum() if cfg.curriculum.enabled else None
        self.optimizer = ppo.make_optimizer(cfg.ppo)
        self.steps_per_iteration = batch_size(cfg)
        self.num_seeds = cfg.run.num_seeds
        # the data axis (pair_jax.parallel): batch fields of the state split over the
        # devices, the rest replicated; the jits are built on first use, when a
        # subclass's init (whose shapes the shardings follow) is complete
        self.mesh = parallel.make_mesh(cfg)
        self._abstract: Any = None
        rep = parallel.replicated(self.mesh)

        def state_in_out(seeds: bool, extra_in=(), extra_out=()):
            ss = self.state_sharding(seeds)
            return {"in_shardings": (ss, *extra_in), "out_shardings": (ss, rep, *extra_out)}

        # jitted so that its outputs are committed device arrays like train_call's:
        # otherwise the first train_call compiles twice (uncommitted vs committed inputs)
        self.init = parallel.MeshJit(self.mesh, self.init,
                                     lambda: {"out_shardings": self.state_sharding()})
        self.train_call = parallel.MeshJit(self.mesh, self._train_call,
                                           lambda: state_in_out(False))
        # the run's state: one seed as is, several on a leading axis (run.num_seeds)
        self.init_seeds = parallel.MeshJit(self.mesh, jax.vmap(self.init.__wrapped__),
                                           lambda: {"out_shardings": self.state_sharding(True)})
        self.seeds_call = parallel.MeshJit(self.mesh, self._seeds_call,
                                           lambda: state_in_out(True, (rep,), (rep,)))
        evaluate = make_evaluate(self.env, self.nets, cfg.run.eval_episodes)
        self.evaluate = jax.jit(evaluate, static_argnames="task")
        self.evaluate_seeds = jax.jit(
            lambda params, rng, task=None, task_params=None: jax.vmap(
                partial(evaluate, task=task, task_params=task_params))(params, rng),
            static_argnames="task",
        )

    def make_networks(self) -> Any:
        """The run's networks (``network.kind``); a subclass with networks of its own
        (phasic DT) overrides this, so that everything built from ``self.nets`` here
        (evaluation, the state's shapes) is built from the right ones."""
        tokenize = self._check_tokens() if self.cfg.network.kind == "tokens" else None
        return make_networks(self.cfg.network, self.env.action_size, self.env.action_bins,
                             tokenize)

    def _check_tokens(self):
        """The env's ``object_tokens``; ConfigError if it has none."""
        obs = jax.ShapeDtypeStruct((self.env.observation_size,), jnp.float32)
        try:
            jax.eval_shape(self.env.object_tokens, obs)
        except NotImplementedError as e:
            raise ConfigError(f"network.kind: 'tokens' needs object tokens: {e}") from None
        return self.env.object_tokens

    def _check_curriculum(self) -> CurriculumConfig:
        """``cfg.curriculum`` once the env is known to take it; ConfigError otherwise."""
        cur = self.cfg.curriculum
        info = jax.eval_shape(self.env.reset, jax.random.PRNGKey(0)).info
        if curriculum.LEVEL_KEY not in info:
            raise ConfigError(f"curriculum.enabled: env {self.cfg.env!r} has no "
                              f"info[{curriculum.LEVEL_KEY!r}] (an episode's level)")
        shape = getattr(jax.eval_shape(self.env.default_task_params), "shape", None)
        if shape != (cur.n_levels,):
            raise ConfigError(
                f"curriculum.n_levels: {cur.n_levels} levels, but env {self.cfg.env!r} takes "
                f"task_params of shape {shape} (stacking: one probability per cube count; "
                f"set --curriculum.n-levels to its n_cubes)")
        return cur

    # ------------------------------------------------------------ pure parts
    sharded_fields: tuple[str, ...] = ("env_state",)
    """fields of the state split on the data axis (their leading axis is a batch)"""

    def init(self, rng: jax.Array) -> TrainState:
        """A fresh run: new parameters, optimiser, and ``num_envs`` fresh tasks (drawn
        from the curriculum's first probabilities, if there is one)."""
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

    def advance_curriculum(self, state, env_state, tr: Transition):
        """``(curriculum state, env_state)`` after the episodes of ``tr`` (unchanged
        without a curriculum)."""
        if self.curriculum is None:
            return state, env_state
        return curriculum_update(self.curriculum, state, env_state, tr)

    def iteration(self, ts: TrainState) -> tuple[TrainState, dict]:
        """One PPO iteration: collect ``num_envs x unroll_length``, then update."""
        cfg = self.cfg.ppo
        rng, k_roll, k_update = jax.random.split(ts.rng, 3)
        env_state, tr = rollout(
            self.auto_env, self.nets, ts.params, ts.env_state, k_roll, cfg.unroll_length
        )
        tr = parallel.constrain(tr, axis=1)  # [T, B]: the envs' axis on the devices
        batch, reward_metrics = ppo_batch(self.nets, ts.params, tr, cfg)
        params, opt_state, loss_metrics = ppo.update(
            ts.params, ts.opt_state, batch, k_update, self.nets, self.optimizer, cfg
        )
        params = self.nets.update_obs_stats(params, tr.obs)
        metrics = {**episode_stats(tr), **reward_metrics, **loss_metrics}
        metrics["finite_params"] = all_finite(params)
        cur_state, env_state = self.advance_curriculum(ts.curriculum, env_state, tr)
        ts = ts.replace(
            params=params,
            opt_state=opt_state,
            env_state=env_state,
            rng=rng,
            env_steps=ts.env_steps + self.steps_per_iteration,
            iteration=ts.iteration + 1,
            curriculum=cur_state,
        )
        return ts, metrics

    def _train_call(self, ts: TrainState):
        ts, metrics = jax.lax.scan(
            lambda t, _: self.iteration(t), ts, None, length=self.cfg.run.iterations_per_call
        )
        return ts, {**summarize(metrics), **curriculum_metrics(self.curriculum, ts.curriculum)}

    def _seeds_call(self, ts, total_env_steps: jax.Array):
        """``train_call`` of every seed at once (``vmap``); a seed that has already spent
        ``total_env_steps`` keeps its state, so each seed stops where its own run would.

        Returns ``(state, metrics [S], advanced [S])``.
        """
        advanced = ts.env_steps < total_env_steps
        new, metrics = jax.vmap(self._train_call)(ts)

        def keep(n, o):
            return jnp.where(advanced.reshape(advanced.shape + (1,) * (n.ndim - 1)), n, o)

        return jax.tree.map(keep, new, ts), metrics, advanced

    # ------------------------------------------------------- the run's state
    def seed_keys(self) -> jax.Array:
        """PRNG keys of the run's seeds ``run.seed + k``: one key, or ``[num_seeds]``."""
        seed = self.cfg.run.seed
        if self.num_seeds == 1:
            return jax.random.PRNGKey(seed)
        return jnp.stack([jax.random.PRNGKey(seed + k) for k in range(self.num_seeds)])

    def init_run(self) -> Any:
        """A fresh run's state: ``init`` of each seed, stacked when ``num_seeds > 1``.

        Seed ``k`` of the stack is the state a one-seed run with seed ``run.seed + k``
        starts from, and ``run_call`` moves it as that run's ``train_call`` would.
        """
        init = self.init if self.num_seeds == 1 else self.init_seeds
        return init(self.seed_keys())

    def run_call(self, ts, total_env_steps: int):
        """One compiled call of the run: ``(state, metrics, advanced)`` on the host, the
        metrics and ``advanced`` with a leading seed axis (length 1 for one seed)."""
        if self.num_seeds == 1:
            ts, metrics = self.train_call(ts)
            metrics = jax.tree.map(lambda x: np.asarray(x)[None], jax.device_get(metrics))
            return ts, metrics, np.ones(1, bool)
        ts, metrics, advanced = self.seeds_call(ts, jnp.asarray(total_env_steps, jnp.int32))
        return ts, jax.device_get(metrics), np.asarray(advanced)

    def evaluate_run(self, ts, rng_offset: int, task: str | None = None,
                     task_params: Any = None) -> np.ndarray:
        """Success rate ``[num_seeds]`` of every seed (fresh tasks, drawn from
        ``task_params`` if given, or the named ``task``), each seed drawing its tasks
        from ``fold_in(its rng, rng_offset)``."""
        if self.num_seeds == 1:
            ev = self.evaluate(ts.params, jax.random.fold_in(ts.rng, rng_offset), task=task,
                               task_params=task_params)
            return np.asarray(ev["success"])[None]
        keys = jax.vmap(lambda k: jax.random.fold_in(k, rng_offset))(ts.rng)
        return np.asarray(self.evaluate_seeds(ts.params, keys, task=task,
                                              task_params=task_params)["success"])

    def seed_state(self, ts, k: int) -> Any:
        """Seed ``k``'s state of a run's state (the state itself for one seed)."""
        return ts if self.num_seeds == 1 else jax.tree.map(lambda x: x[k], ts)

    def state_sharding(self, seeds: bool = False) -> Any:
        """Shardings of the state (``seeds``: of the several-seed state) on ``self.mesh``."""
        if self._abstract is None:
            self._abstract = jax.eval_shape(self.init.__wrapped__, jax.random.PRNGKey(0))
        abstract = self._abstract
        if seeds:
            abstract = jax.tree.map(
                lambda a: jax.ShapeDtypeStruct((self.num_seeds, *a.shape), a.dtype), abstract)
        return parallel.state_shardings(self.mesh, abstract, self.sharded_fields,
                                        axis=1 if seeds else 0)

    def abstract_state(self) -> Any:
        """Shapes and shardings of the run's state (what a checkpoint holds, restored
        onto this run's devices whatever devices wrote it)."""
        seeds = self.num_seeds > 1
        init = self.init_seeds if seeds else self.init
        abstract = jax.eval_shape(init.__wrapped__, self.seed_keys())
        return parallel.with_shardings(abstract, self.state_sharding(seeds))

    def place_portable(self, path: str, header: dict, leaves: dict) -> Any:
        """The run's state from a portable file's leaves (``pair_jax.portable``): fresh
        env tasks and empty stores, the rest from the file."""
        return portable.resume_state(self, path, header, leaves)


def strong_types(state):
    """``state`` without weak types (brax's obs_stats has one), so that a state restored
    from a checkpoint (which keeps none) runs the same compiled program."""
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.asarray(x).dtype), state)


def summarize(metrics: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """Per-call metrics from per-iteration ones: counts summed, flags and-ed, rest averaged."""
    out = {}
    for k, v in metrics.items():
        if k in ("episodes", "successes"):
            out[k] = v.sum()
        elif k.startswith("finite"):
            out[k] = v.all()
        else:
            out[k] = v.mean()
    return out


def all_finite(tree) -> jax.Array:
    leaves = [jnp.isfinite(x).all() for x in jax.tree_util.tree_leaves(tree)
              if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.stack(leaves).all()


def check_finite(metrics: dict[str, Any], iteration: int, seed: int | None = None) -> None:
    """Raises NonFiniteError saying where NaN/inf appeared (before anything is saved);
    ``seed`` (of a several-seed run) is named in the message."""
    where = []
    if not bool(metrics["finite_obs"]):
        where.append("observations (the physics produced NaN/inf)")
    bad_losses = [k for k, v in metrics.items() if k.startswith("loss/") and not np.isfinite(v)]
    if bad_losses:
        where.append("losses " + ", ".join(bad_losses))
    if not bool(metrics["finite_params"]):
        where.append("parameters")
    if where:
        of_seed = "" if seed is None else f" of seed {seed}"
        raise NonFiniteError(
            f"NaN/inf in {' and '.join(where)}{of_seed} during the call ending at iteration "
            f"{iteration}; "
            "stopping without saving: the last good checkpoint is kept."
        )


# ----------------------------------------------------------------------- the run
class MetricsLog:
    """``metrics.csv`` of a run; on resume, rows past the checkpoint are dropped.

    A row with a column the file lacks (an evaluation, say) rewrites the header.
    ``resume_env_steps`` is the checkpoint's env steps, or for a several-seed run (rows
    with a ``seed`` column) a dict from seed to that seed's env steps.
    """

    def __init__(self, path: str, resume_env_steps: int | dict[int, int] | None):
        self.path = path
        self.fields: list[str] | None = None
        if os.path.exists(path):
            rows = self._read()
            if rows:
                self.fields = list(rows[0].keys())

            def limit(r):
                if isinstance(resume_env_steps, dict):
                    return resume_env_steps.get(int(float(r["seed"])), -1)
                return resume_env_steps

            keep = [r for r in rows if resume_env_steps is not None
                    and int(float(r["env_steps"])) <= limit(r)]
            self._write_all(keep)

    def _read(self) -> list[dict]:
        with open(self.path, newline="") as f:
            return list(csv.DictReader(f))

    def _write_all(self, rows: list[dict]) -> None:
        with open(self.path, "w", newline="") as f:
            if self.fields:
                w = csv.DictWriter(f, self.fields, restval="")
                w.writeheader()
                w.writerows(rows)

    def append(self, row: dict[str, Any]) -> None:
        new = [k for k in row if k not in (self.fields or [])]
        if new:
            rows = self._read() if self.fields else []
            self.fields = (self.fields or []) + new
            self._write_all(rows)
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, self.fields, restval="").writerow(row)


class TensorBoardLog:
    """TensorBoard event files (tensorboardX) in the run directory, one scalar per row entry.

    The step of every scalar is the row's ``env_steps`` (samples), the x axis of the
    paper's curves. A fresh run deletes event files left in its directory by an
    earlier run (as ``MetricsLog`` empties the CSV); a resumed run opens a new
    event file whose ``purge_step`` is one past the checkpoint, so TensorBoard hides
    whatever the interrupted run had logged after its last checkpoint.
    """

    PREFIX = "events.out.tfevents."

    def __init__(self, run_dir: str, resume_env_steps: int | None, out=sys.stderr):
        self.writer = None
        try:
            from tensorboardX import SummaryWriter
        except ImportError:
            print("warning: tensorboardX is not installed; no TensorBoard event files "
                  "(pip install tensorboardX)", file=out)
            return
        if resume_env_steps is None:
            for name in os.listdir(run_dir):
                if name.startswith(self.PREFIX):
                    os.remove(os.path.join(run_dir, name))
            purge = None
        else:
            purge = resume_env_steps + 1
        self.writer = SummaryWriter(logdir=run_dir, purge_step=purge, flush_secs=30)

    def append(self, row: dict[str, Any]) -> None:
        if self.writer is None:
            return
        step = int(row["env_steps"])
        for key, value in row.items():
            if key != "env_steps" and isinstance(value, (int, float)) and not isinstance(value, bool):
                self.writer.add_scalar(key, float(value), step)
        self.writer.flush()  # a killed run keeps what it logged

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


#: JAX's events whose time spans are compilation: tracing, lowering, XLA compile (or a
#: persistent-cache load)
COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration",
                  "/jax/core/compile/jaxpr_to_mlir_module_duration",
                  "/jax/core/compile/backend_compile_duration")


def union_seconds(spans: list[tuple[float, float]]) -> float:
    """Length of the union of ``(start, end)`` intervals (a nested jit traced inside
    another's trace counts once)."""
    total, reach = 0.0, -math.inf
    for start, end in sorted(spans):
        if end > reach:
            total += end - max(start, reach)
            reach = end
    return total


class CompileClock:
    """Seconds JAX has spent compiling since this clock started: the union of the time
    spans of ``COMPILE_EVENTS`` (jax.monitoring), so that progress can leave them out."""

    def __init__(self):
        self.spans: list[tuple[float, float]] = []
        self.listening = True
        jax.monitoring.register_event_time_span_listener(self._listen)

    def _listen(self, event: str, start: float, end: float, **_: Any) -> None:
        if event in COMPILE_EVENTS:
            self.spans.append((start, end))

    def seconds(self) -> float:
        return union_seconds(self.spans)

    def close(self) -> None:
        unregister = getattr(jax.monitoring, "unregister_event_time_span_listener", None)
        if unregister is not None and self.listening:
            unregister(self._listen)
        self.listening = False


def eta_seconds(elapsed_s: float, compile_s: float, done_steps: int, left_steps: int) -> float:
    """Seconds until ``left_steps`` more env steps at the rate of the ``done_steps`` of this
    process so far, compilation (``compile_s`` of ``elapsed_s``) not counted."""
    if done_steps <= 0:
        return math.inf
    return max(elapsed_s - compile_s, 0.0) * max(left_steps, 0) / done_steps


def _fmt_time(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    m, s = divmod(int(seconds), 60)
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


#: row keys read as the curriculum's level, first found wins
CURRICULUM_KEYS = ("curriculum/level", "curriculum_level", "curriculum/mean_level")


def _fmt_level(v: float) -> str:
    return f"{int(v)}" if float(v).is_integer() else f"{v:.2f}"


def progress_line(row: dict[str, Any]) -> str:
    """One line of a log row; parts whose metric the algorithm lacks are left out.

    Evaluation on an env's named tasks (``eval_success_<task>``, e.g. AntMaze's
    ``hard``) follows the sampled-task evaluation; a curriculum's level is shown
    when the row has one of ``CURRICULUM_KEYS``.
    """
    parts = []
    if "phase" in row:
        parts.append(f"phase {int(row['phase'])}")
    parts += [f"it {row['iteration']}", f"steps {row['env_steps']:,}",
              f"{row['steps_per_s']:,.0f} steps/s", f"success {row['train_success']:.3f}"]
    if "eval_success" in row:
        parts.append(f"eval {row['eval_success']:.3f}")
    for key in sorted(k for k in row if k.startswith("eval_success_")):
        parts.append(f"eval {key[len('eval_success_'):]} {row[key]:.3f}")
    level = next((k for k in CURRICULUM_KEYS if k in row), None)
    if level is not None:
        parts.append(f"level {_fmt_level(row[level])}")
    if "online/iterations" in row:
        parts.append(f"online {_fmt_level(row['online/iterations'])} it")
    if "data/transitions" in row:
        counts = "/".join(f"{int(row.get('data/' + k, 0))}"
                          for k in ("online", "relabeled", "reduction"))
        parts.append(f"demos {counts}")
    if "reduction_steps" in row and "reduction/env_steps" in row:
        parts.append(f"reduction {row['reduction/success_rate']:.2f} "
                     f"({int(row['reduction_steps']):,} steps)")
    for key, fmt in (("loss/total", "loss {:.4f}"), ("loss/bc", "bc {:.4f}"),
                     ("entropy", "ent {:.3f}")):
        if key in row:
            parts.append(fmt.format(row[key]))
    return " | ".join(parts)


def train(cfg: TrainConfig, out=sys.stdout, trainer: Trainer | None = None) -> dict[str, Any]:
    """Runs (or resumes) ``cfg`` to ``run.total_env_steps``; returns the last metrics.

    ``trainer``: an already built (and compiled) ``Trainer`` of a config that differs
    from ``cfg`` at most in the resumable fields (``run.total_env_steps``, ...), so that
    a driver running one run in stages compiles once.
    """
    clock = CompileClock()  # from here: building the trainer traces too
    try:
        return _train(cfg, out, trainer, clock)
    finally:
        clock.close()


def _train(cfg: TrainConfig, out, trainer: Trainer | None, clock: CompileClock) -> dict:
    if trainer is None:
        trainer = Trainer(cfg)
    else:
        diffs = config_differences(trainer.cfg.to_dict(), cfg)
        if diffs:
            raise ValueError("train(trainer=...): the trainer was built for another config:\n"
                             + "\n".join(diffs))
    run_dir = os.path.join(cfg.run.runs_dir, cfg.run_name())
    os.makedirs(run_dir, exist_ok=True)
    # one writer per run directory (several-process runs: the first process holds it)
    lock = RunLock(run_dir) if parallel.is_main_process() else contextlib.nullcontext()
    with lock:
        ckpt = Checkpointer(os.path.join(run_dir, "checkpoints"), cfg.run.keep_checkpoints)
        try:
            return _run(cfg, trainer, ckpt, run_dir, out, clock)
        finally:
            ckpt.close()


class NullLog:
    """What a process other than the first logs: nothing (``parallel.is_main_process``)."""

    def append(self, row: dict[str, Any]) -> None:
        pass

    def close(self) -> None:
        pass


def _run(cfg: TrainConfig, trainer: Trainer, ckpt: Checkpointer, run_dir: str, out,
         clock: CompileClock) -> dict:
    main = parallel.is_main_process()  # several processes: the first one logs
    if not main:
        out = io.StringIO()
    step = ckpt.latest_step()
    source = cfg.run.resume_from if step is None else ""  # a local checkpoint wins
    if source:  # refused (PortableError) before anything is written
        header, leaves = portable.load(source)
        portable.check_config(source, header, cfg)
        ts = trainer.place_portable(source, header, leaves)
        calls = int(header["counters"]["calls"])
        if main:
            portable.restore_logs(header, run_dir)
        print(f"[{cfg.run_name()}] resuming from {source} at {int(np.min(ts.env_steps)):,} "
              "env steps (fresh env tasks)", file=out)
    elif step is None:
        ts = trainer.init_run()
        calls = 0
        print(f"[{cfg.run_name()}] new run in {run_dir}", file=out)
    else:
        ts, meta = portable.restore_full(ckpt, step, trainer, cfg)
        calls = int(meta["calls"])
        print(f"[{cfg.run_name()}] resuming from {run_dir} at {int(np.min(ts.env_steps)):,} "
              "env steps", file=out)
    if main:
        with open(os.path.join(run_dir, "config.json"), "w") as f:
            f.write(cfg.to_json())
    seeds = seed_numbers(cfg)
    resume = None if step is None and not source else \
        dict(zip(seeds, _per_seed(ts.env_steps), strict=True))
    if not main:
        log, tbs = NullLog(), [NullLog() for _ in seeds]
    else:
        log = MetricsLog(os.path.join(run_dir, "metrics.csv"),
                         resume if resume is None or len(seeds) > 1 else resume[seeds[0]])
        tbs = _tensorboard_logs(run_dir, seeds, resume, out)
    try:
        return _loop(cfg, trainer, ckpt, run_dir, out, ts, calls, log, tbs, clock,
                     os.path.basename(source))
    finally:
        for tb in tbs:
            tb.close()


def _tensorboard_logs(run_dir: str, seeds: list[int], resume: dict | None, out) -> list:
    if len(seeds) == 1:
        tbs = [TensorBoardLog(run_dir, None if resume is None else resume[seeds[0]], out)]
    else:  # one TensorBoard run per seed: runs/<name>/seed_<k>/
        tbs = []
        for s in seeds:
            os.makedirs(os.path.join(run_dir, f"seed_{s}"), exist_ok=True)
            tbs.append(TensorBoardLog(os.path.join(run_dir, f"seed_{s}"),
                                      None if resume is None else resume[s], out))
    return tbs


def seed_numbers(cfg: TrainConfig) -> list[int]:
    """The seeds of a run: ``run.seed, run.seed + 1, ...`` (``run.num_seeds`` of them)."""
    return [cfg.run.seed + k for k in range(cfg.run.num_seeds)]


def _per_seed(x) -> list[int]:
    return [int(v) for v in np.atleast_1d(np.asarray(jax.device_get(x)))]


def mean_row(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The progress line's row of a several-seed call: values averaged over the seeds,
    steps/s summed (the program's throughput), counters as integers."""
    out = {}
    for key in rows[0]:
        values = [r[key] for r in rows if key in r]
        out[key] = sum(values) / len(values)
    out["steps_per_s"] = sum(r["steps_per_s"] for r in rows)
    for key in ("env_steps", "iteration", "phase"):
        if key in out:
            out[key] = round(out[key])
    return out


def _loop(cfg: TrainConfig, trainer: Trainer, ckpt: Checkpointer, run_dir: str, out, ts,
          calls: int, log: MetricsLog, tbs: list[TensorBoardLog],
          clock: CompileClock | None = None, resumed_from: str = "") -> dict:
    seeds = seed_numbers(cfg)
    many = len(seeds) > 1
    total = cfg.run.total_env_steps
    last: dict[str, Any] = {}
    t_start = time.time()
    compile_at_start = clock.seconds() if clock is not None else 0.0
    steps_at_start = min(_per_seed(ts.env_steps))
    first_line = True
    while min(_per_seed(ts.env_steps)) < total:
        t0 = time.time()
        steps_before = _per_seed(ts.env_steps)
        ts, metrics, advanced = trainer.run_call(ts, total)
        dt = time.time() - t0
        calls += 1
        env_steps, iterations = _per_seed(ts.env_steps), _per_seed(ts.iteration)
        for k, s in enumerate(seeds):
            if advanced[k]:
                check_finite({key: v[k] for key, v in metrics.items()}, iterations[k],
                             s if many else None)
        final = min(env_steps) >= total
        evaluate = cfg.run.eval_every and (calls % cfg.run.eval_every == 0 or final)
        if evaluate:
            evals = {"eval_success": trainer.evaluate_run(ts, 1)}
            for task in sorted(trainer.env.tasks):
                evals[f"eval_success_{task}"] = trainer.evaluate_run(ts, 2, task=task)
            if trainer.curriculum is not None:  # the hardest level's fresh tasks
                top = trainer.curriculum.n_levels
                evals[f"eval_success_level_{top}"] = trainer.evaluate_run(
                    ts, 3, task_params=jax.nn.one_hot(top - 1, top))
        rows = []
        for k, s in enumerate(seeds):
            if not advanced[k]:  # this seed had already finished: no new row
                continue
            m = {key: v[k] for key, v in metrics.items()}
            row = {"env_steps": env_steps[k], "iteration": iterations[k]}
            if many:
                row["seed"] = s
            row.update({
                "wall_s": time.time() - t_start,
                "steps_per_s": (env_steps[k] - steps_before[k]) / dt,
                "train_success": float(m["successes"]) / max(float(m["episodes"]), 1.0),
            })
            row.update({key: float(v) for key, v in m.items()
                        if key not in ("episodes", "successes") and not key.startswith("finite")})
            if evaluate:
                row.update({key: float(v[k]) for key, v in evals.items()})
            if resumed_from:  # rows after a resume from a portable file say so
                row["resumed_from"] = resumed_from
            log.append(row)
            tbs[k].append({key: v for key, v in row.items() if key != "seed"})
            rows.append(row)
        last = rows[0] if not many else mean_row(rows)
        if cfg.run.progress:
            compiling = clock.seconds() - compile_at_start if clock is not None else 0.0
            eta = eta_seconds(time.time() - t_start, compiling, min(env_steps) - steps_at_start,
                              total - min(env_steps))
            seeds_part = f"{len(rows)} seeds | " if many else ""
            tail = f"ETA {_fmt_time(eta)}"
            if first_line and clock is not None:  # the run so far is mostly compilation
                tail += f" (compilation {clock.seconds():.0f}s, not counted)"
            first_line = False
            print(f"[{cfg.run_name()}] {seeds_part}{progress_line(last)} | {tail}",
                  file=out, flush=True)
        if calls % cfg.run.checkpoint_every == 0 or final:
            counters = {"calls": calls, "env_steps": min(env_steps)}
            if many:
                counters["seed_env_steps"] = env_steps
            ckpt.save(calls, portable.strip(trainer, ts), cfg, counters)
        if cfg.run.export_every and (calls % cfg.run.export_every == 0 or final) and \
                parallel.is_main_process():
            counters = {"calls": calls, "env_steps": min(env_steps), "seed_env_steps": env_steps}
            portable.export(portable.run_file(cfg), ts, cfg, counters, run_dir)
    return {"state": ts, "metrics": last, "run_dir": run_dir, "calls": calls}


__all__ = ["CheckpointError", "Checkpointer", "NonFiniteError", "RunLockedError", "TrainState",
           "Trainer", "train"]
