"""The run: compiled PPO iterations, evaluation, logging, orbax checkpoints, resume.

``Trainer(cfg)`` builds every compiled function once from a config. A PPO
iteration (rollout scan -> GAE -> epochs x minibatches) is one pure function of
``TrainState``; ``run.iterations_per_call`` of them are fused into one jitted
``lax.scan``, and the host only logs, evaluates and checkpoints between calls.
A run resumed from its last checkpoint continues exactly as if it had not
stopped: everything that evolves (parameters, optimiser, env states, RNG,
counters) lives in ``TrainState`` and is saved whole.
"""

from __future__ import annotations

import csv
import math
import os
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import envs_mjx
from envs_mjx.wrappers import AutoReset
from pair_jax import intrinsic, ppo
from pair_jax.checkpoint import CheckpointError, Checkpointer
from pair_jax.config import TrainConfig, batch_size
from pair_jax.evaluate import make_evaluate
from pair_jax.networks import Networks, make_networks
from pair_jax.rollout import Transition, episode_stats, rollout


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

    def __new__(cls, cfg: TrainConfig):
        if cls is Trainer and cfg.algo != "ppo":
            from pair_jax.phase import trainer_class  # noqa: PLC0415  (phase imports train)

            cls = trainer_class(cfg)
        return super().__new__(cls)

    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg.validate()
        self.env = envs_mjx.make(cfg.env)
        self.auto_env = AutoReset(self.env)
        self.nets = make_networks(cfg.network, self.env.action_size, self.env.action_bins)
        self.optimizer = ppo.make_optimizer(cfg.ppo)
        self.steps_per_iteration = batch_size(cfg)
        self.train_call = jax.jit(self._train_call)
        # jitted so that its outputs are committed device arrays like train_call's:
        # otherwise the first train_call compiles twice (uncommitted vs committed inputs)
        self.init = jax.jit(self.init)
        self.evaluate = jax.jit(
            make_evaluate(self.env, self.nets, cfg.run.eval_episodes), static_argnames="task"
        )

    # ------------------------------------------------------------ pure parts
    def init(self, rng: jax.Array) -> TrainState:
        """A fresh run: new parameters, optimiser, and ``num_envs`` fresh tasks."""
        k_params, k_env, k_run = jax.random.split(rng, 3)
        params = self.nets.init(k_params, self.env.observation_size)
        opt_state = self.optimizer.init(ppo.trainable(params))
        env_state = jax.vmap(self.auto_env.reset)(jax.random.split(k_env, self.cfg.ppo.num_envs))
        return TrainState(
            params=params,
            opt_state=opt_state,
            env_state=env_state,
            rng=k_run,
            env_steps=jnp.zeros((), jnp.int32),
            iteration=jnp.zeros((), jnp.int32),
        )

    def iteration(self, ts: TrainState) -> tuple[TrainState, dict]:
        """One PPO iteration: collect ``num_envs x unroll_length``, then update."""
        cfg = self.cfg.ppo
        rng, k_roll, k_update = jax.random.split(ts.rng, 3)
        env_state, tr = rollout(
            self.auto_env, self.nets, ts.params, ts.env_state, k_roll, cfg.unroll_length
        )
        batch, reward_metrics = ppo_batch(self.nets, ts.params, tr, cfg)
        params, opt_state, loss_metrics = ppo.update(
            ts.params, ts.opt_state, batch, k_update, self.nets, self.optimizer, cfg
        )
        params = self.nets.update_obs_stats(params, tr.obs)
        metrics = {**episode_stats(tr), **reward_metrics, **loss_metrics}
        metrics["finite_params"] = all_finite(params)
        ts = ts.replace(
            params=params,
            opt_state=opt_state,
            env_state=env_state,
            rng=rng,
            env_steps=ts.env_steps + self.steps_per_iteration,
            iteration=ts.iteration + 1,
        )
        return ts, metrics

    def _train_call(self, ts: TrainState):
        ts, metrics = jax.lax.scan(
            lambda t, _: self.iteration(t), ts, None, length=self.cfg.run.iterations_per_call
        )
        return ts, summarize(metrics)

    def abstract_state(self) -> Any:
        return jax.eval_shape(self.init, jax.random.PRNGKey(0))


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


def check_finite(metrics: dict[str, Any], iteration: int) -> None:
    """Raises NonFiniteError saying where NaN/inf appeared (before anything is saved)."""
    where = []
    if not bool(metrics["finite_obs"]):
        where.append("observations (the physics produced NaN/inf)")
    bad_losses = [k for k, v in metrics.items() if k.startswith("loss/") and not np.isfinite(v)]
    if bad_losses:
        where.append("losses " + ", ".join(bad_losses))
    if not bool(metrics["finite_params"]):
        where.append("parameters")
    if where:
        raise NonFiniteError(
            f"NaN/inf in {' and '.join(where)} during the call ending at iteration {iteration}; "
            "stopping without saving: the last good checkpoint is kept."
        )


# ----------------------------------------------------------------------- the run
class MetricsLog:
    """``metrics.csv`` of a run; on resume, rows past the checkpoint are dropped.

    A row with a column the file lacks (an evaluation, say) rewrites the header.
    """

    def __init__(self, path: str, resume_env_steps: int | None):
        self.path = path
        self.fields: list[str] | None = None
        if os.path.exists(path):
            rows = self._read()
            if rows:
                self.fields = list(rows[0].keys())
            keep = [r for r in rows if resume_env_steps is not None
                    and int(float(r["env_steps"])) <= resume_env_steps]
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


def train(cfg: TrainConfig, out=sys.stdout) -> dict[str, Any]:
    """Runs (or resumes) ``cfg`` to ``run.total_env_steps``; returns the last metrics."""
    trainer = Trainer(cfg)
    run_dir = os.path.join(cfg.run.runs_dir, cfg.run_name())
    os.makedirs(run_dir, exist_ok=True)
    ckpt = Checkpointer(os.path.join(run_dir, "checkpoints"), cfg.run.keep_checkpoints)
    try:
        return _run(cfg, trainer, ckpt, run_dir, out)
    finally:
        ckpt.close()


def _run(cfg: TrainConfig, trainer: Trainer, ckpt: Checkpointer, run_dir: str, out) -> dict:
    step = ckpt.latest_step()
    if step is None:
        ts = trainer.init(jax.random.PRNGKey(cfg.run.seed))
        calls = 0
        print(f"[{cfg.run_name()}] new run in {run_dir}", file=out)
    else:
        ts, meta = ckpt.restore(step, trainer.abstract_state(), cfg)
        calls = int(meta["calls"])
        print(f"[{cfg.run_name()}] resuming from {run_dir} at {int(ts.env_steps):,} env steps",
              file=out)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        f.write(cfg.to_json())
    resume_steps = int(ts.env_steps) if step is not None else None
    log = MetricsLog(os.path.join(run_dir, "metrics.csv"), resume_steps)
    tb = TensorBoardLog(run_dir, resume_steps, out)
    try:
        return _loop(cfg, trainer, ckpt, run_dir, out, ts, calls, log, tb)
    finally:
        tb.close()


def _loop(cfg: TrainConfig, trainer: Trainer, ckpt: Checkpointer, run_dir: str, out, ts,
          calls: int, log: MetricsLog, tb: TensorBoardLog) -> dict:
    last: dict[str, Any] = {}
    t_start = time.time()
    steps_at_start = int(ts.env_steps)
    while int(ts.env_steps) < cfg.run.total_env_steps:
        t0 = time.time()
        steps_before = int(ts.env_steps)
        ts, metrics = trainer.train_call(ts)
        metrics = jax.device_get(metrics)
        dt = time.time() - t0
        calls += 1
        iteration = int(ts.iteration)
        check_finite(metrics, iteration)
        env_steps = int(ts.env_steps)
        row = {"env_steps": env_steps, "iteration": iteration, "wall_s": time.time() - t_start,
               "steps_per_s": (env_steps - steps_before) / dt,
               "train_success": float(metrics["successes"]) / max(float(metrics["episodes"]), 1.0)}
        row.update({k: float(v) for k, v in metrics.items()
                    if k not in ("episodes", "successes") and not k.startswith("finite")})
        final = env_steps >= cfg.run.total_env_steps
        if cfg.run.eval_every and (calls % cfg.run.eval_every == 0 or final):
            ev = trainer.evaluate(ts.params, jax.random.fold_in(ts.rng, 1))
            row["eval_success"] = float(ev["success"])
            for task in sorted(trainer.env.tasks):
                row[f"eval_success_{task}"] = float(trainer.evaluate(
                    ts.params, jax.random.fold_in(ts.rng, 2), task=task)["success"])
        log.append(row)
        tb.append(row)
        last = row
        if cfg.run.progress:
            done_frac = (env_steps - steps_at_start) / max(cfg.run.total_env_steps - steps_at_start, 1)
            eta = (time.time() - t_start) * max(1 - done_frac, 0.0) / max(done_frac, 1e-9)
            print(f"[{cfg.run_name()}] {progress_line(row)} | ETA {_fmt_time(eta)}", file=out,
                  flush=True)
        if calls % cfg.run.checkpoint_every == 0 or final:
            ckpt.save(calls, ts, cfg, {"calls": calls, "env_steps": env_steps})
    return {"state": ts, "metrics": last, "run_dir": run_dir}


__all__ = ["CheckpointError", "Checkpointer", "NonFiniteError", "TrainState", "Trainer", "train"]
