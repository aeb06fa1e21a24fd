"""The run: compiled calls in a host loop, evaluation, logs, checkpoints, resume.

``train(cfg)`` builds the trainer (``make_trainer``) and holds the run directory's lock,
then goes through four stages, read top to bottom in ``train``:

1. ``prepare``: the starting state (the run directory's last checkpoint; else
   ``run.resume_from``'s portable file; else a new state, its networks from
   ``run.init_from`` if set), ``config.json`` and the logs, as a ``Run``;
2. ``iterate``: one compiled call, checked for NaN/inf before anything of it is logged
   or saved (a ``Call``);
3. ``evaluate`` (every ``run.eval_every`` calls and at the end), and ``record``: the
   rows of the logs and the progress line;
4. ``save``: the full checkpoint and the portable file, every ``run.checkpoint_every`` /
   ``run.export_every`` calls and at the end;

call after call (``run_to_end``) until ``run.total_env_steps``. A run resumed from its last checkpoint continues exactly
as if it had not stopped: everything that evolves (parameters, optimisers, env states,
RNG, counters, the curriculum) lives in the trainer's state and is saved (``run.ckpt``);
a portable file resumes from fresh env tasks on any machine.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx.physics import CONTACTS, ROWS, CapacityError, overflow_message
from pair_jax import sweep
from pair_jax.blocks.rollout import ENDED
from pair_jax.config import TrainConfig
from pair_jax.run import ckpt, parallel
from pair_jax.run.build import make_trainer
from pair_jax.run.ckpt import Checkpointer, config_differences, load, portable
from pair_jax.run.ckpt.lock import RunLock
from pair_jax.run.logs import (
    CompileClock,
    MetricsLog,
    NullLog,
    eta_seconds,
    fmt_time,
    progress_line,
    tensorboard_logs,
)
from pair_jax.trainers.base import Trainer


class NonFiniteError(FloatingPointError):
    """NaN or inf appeared in observations, losses or parameters."""


def train(cfg: TrainConfig, out=None, trainer: Trainer | None = None) -> dict[str, Any]:
    """Runs (or resumes) ``cfg`` to ``run.total_env_steps``; returns the last metrics.

    ``out``: where the progress lines go (default: ``sys.stdout`` as it is at the call).

    ``trainer``: an already built (and compiled) trainer of a config that differs
    from ``cfg`` at most in the resumable fields (``run.total_env_steps``, ...), so that
    a driver running one run in stages compiles once.
    """
    out = sys.stdout if out is None else out
    with contextlib.ExitStack() as stack:  # closed in reverse: logs, checkpointer, lock, clock
        clock = CompileClock()  # from here: building the trainer traces too
        stack.callback(clock.close)
        if trainer is None:
            trainer = make_trainer(cfg)
        elif diffs := config_differences(trainer.cfg.to_dict(), cfg):
            raise ValueError("train(trainer=...): the trainer was built for another config:\n"
                             + "\n".join(diffs))
        run_dir = os.path.join(cfg.run.runs_dir, cfg.run_name())
        os.makedirs(run_dir, exist_ok=True)
        if parallel.is_main_process():  # one writer per run directory: the first process
            stack.enter_context(RunLock(run_dir))
        checkpointer = Checkpointer(os.path.join(run_dir, "checkpoints"), cfg.run.keep_checkpoints)
        stack.callback(checkpointer.close)
        run, ts = prepare(cfg, trainer, checkpointer, run_dir, out, clock)
        for tb in run.tbs:
            stack.callback(tb.close)
        return run_to_end(run, ts)


def run_to_end(run: Run, ts) -> dict[str, Any]:
    """The stages after ``prepare``, call after call, until every lane has spent
    ``run.total_env_steps``; returns the last state, row, run directory and calls."""
    last: dict[str, Any] = {}
    while min(_per_seed(ts.env_steps)) < run.cfg.run.total_env_steps:
        ts, call = iterate(run, ts)
        evals = evaluate(run, ts) if run.evaluates(call) else None
        last = record(run, call, evals)
        save(run, ts, call)
    return {"state": ts, "metrics": last, "run_dir": run.run_dir, "calls": run.calls}


@dataclasses.dataclass
class Run:
    """What the stages of one run share: its config, trainer, checkpointer, directory and
    logs, the calls made so far, and the clocks of the progress line."""

    cfg: TrainConfig
    trainer: Trainer
    checkpointer: Checkpointer
    run_dir: str
    out: Any
    clock: CompileClock | None
    log: Any
    """the run's ``MetricsLog`` (``NullLog`` on processes other than the first)"""
    tbs: list
    """one TensorBoard log per lane"""
    calls: int = 0
    resumed_from: str = ""
    """the portable file the run resumed from (its rows say so), else ''"""
    t_start: float = 0.0
    compile_at_start: float = 0.0
    steps_at_start: int = 0
    first_line: bool = True

    @property
    def many(self) -> bool:
        return len(self.trainer.lanes) > 1

    @property
    def swept(self) -> bool:
        return len(self.trainer.variants) > 1

    def evaluates(self, call: Call) -> bool:
        every = self.cfg.run.eval_every
        return bool(every and (self.calls % every == 0 or call.final))


@dataclasses.dataclass
class Call:
    """One compiled call as the later stages read it: its metrics (per lane), which lanes
    advanced, each lane's env steps before and after, iterations, and its seconds."""

    metrics: dict[str, Any]
    advanced: Any
    steps_before: list[int]
    env_steps: list[int]
    iterations: list[int]
    seconds: float
    final: bool
    """the run has spent ``run.total_env_steps``: evaluate, checkpoint and export now"""


# ------------------------------------------------------------------ 1. prepare
def prepare(cfg: TrainConfig, trainer: Trainer, checkpointer: Checkpointer, run_dir: str, out,
            clock: CompileClock | None) -> tuple[Run, Any]:
    """The ``Run`` and its starting state: the run directory's last checkpoint; else
    ``run.resume_from``'s portable file (fresh env tasks, its logs copied in); else a new
    state (its networks from ``run.init_from`` when set). Writes ``config.json`` and opens
    the logs (on the first process only: the others log nowhere)."""
    main = parallel.is_main_process()  # several processes: the first one logs
    if not main:
        out = io.StringIO()
    step = checkpointer.latest_step()
    source = cfg.run.resume_from if step is None else ""  # a local checkpoint wins
    if source:  # refused (PortableError) before anything is written
        header, leaves = portable.load(source)
        portable.check_config(source, header, cfg)
        ts = portable.resume_state(trainer, source, header, leaves)
        calls = int(header["counters"]["calls"])
        if main:
            portable.restore_logs(header, run_dir)
        print(f"[{cfg.run_name()}] resuming from {source} at {int(np.min(ts.env_steps)):,} "
              "env steps (fresh env tasks)", file=out)
    elif step is None:
        ts, calls = _new_state(cfg, trainer, out), 0
        print(f"[{cfg.run_name()}] new run in {run_dir}", file=out)
    else:
        ts, meta = ckpt.restore(checkpointer, step, trainer, cfg)
        calls = int(meta["calls"])
        print(f"[{cfg.run_name()}] resuming from {run_dir} at {int(np.min(ts.env_steps)):,} "
              "env steps", file=out)
    if main:
        with open(os.path.join(run_dir, "config.json"), "w") as f:
            f.write(cfg.to_json())
    lanes = trainer.lanes
    resume = None if step is None and not source else \
        dict(zip(((lane.variant, lane.seed) for lane in lanes), _per_seed(ts.env_steps),
                 strict=True))
    if not main:
        log, tbs = NullLog(), [NullLog() for _ in lanes]
    else:
        log = MetricsLog(os.path.join(run_dir, "metrics.csv"),
                         resume if resume is None or len(lanes) > 1 else resume[(0, cfg.run.seed)])
        tbs = tensorboard_logs(run_dir, lanes, resume, out)
    return start(Run(cfg, trainer, checkpointer, run_dir, out, clock, log, tbs, calls,
                     os.path.basename(source)), ts), ts


def _new_state(cfg: TrainConfig, trainer: Trainer, out) -> Any:
    """A new run's state; with ``run.init_from``, its networks are that run's (fresh
    optimiser state and counters: the parameters alone are replaced)."""
    ts = trainer.program.init()
    if cfg.run.init_from:
        params, fresh = load.init_params(ts.params, cfg.run.init_from, trainer.stacked)
        ts = ts.replace(params=params)
        kept = f" ({', '.join(fresh)} fresh: {cfg.run.init_from} has none)" if fresh else ""
        print(f"[{cfg.run_name()}] networks from {cfg.run.init_from}{kept}", file=out)
    return ts


def start(run: Run, ts) -> Run:
    """``run`` with its clocks started (the progress line's ETA counts from here)."""
    run.t_start = time.time()
    run.compile_at_start = run.clock.seconds() if run.clock is not None else 0.0
    run.steps_at_start = min(_per_seed(ts.env_steps))
    return run


# ------------------------------------------------------------------ 2. iterate
def iterate(run: Run, ts) -> tuple[Any, Call]:
    """One compiled call of ``run.trainer``; ``NonFiniteError`` / ``CapacityError`` (naming
    the lane) before anything of it is logged or saved."""
    trainer, total = run.trainer, run.cfg.run.total_env_steps
    t0 = time.time()
    steps_before = _per_seed(ts.env_steps)
    ts, metrics, advanced = trainer.program.step(ts, total)
    seconds = time.time() - t0
    run.calls += 1
    env_steps, iterations = _per_seed(ts.env_steps), _per_seed(ts.iteration)
    for k in range(len(trainer.lanes)):
        if advanced[k]:
            check_finite({key: v[k] for key, v in metrics.items()}, iterations[k],
                         lane_name(trainer, k) if run.many else None)
    return ts, Call(metrics, advanced, steps_before, env_steps, iterations, seconds,
                    min(env_steps) >= total)


def check_capacity(metrics: dict[str, Any], iteration: int, lane: str | None = None) -> None:
    """Raises ``envs_mjx.physics.CapacityError`` (one line naming the env option to raise)
    when an impl=warp env's physics overflowed MuJoCo Warp's capacities (its
    ``finite_contacts`` / ``finite_rows`` flags); nothing is saved from that call."""
    bits = (CONTACTS * (not bool(metrics.get("finite_contacts", True)))
            | ROWS * (not bool(metrics.get("finite_rows", True))))
    if bits:
        of_lane = "" if lane is None else f" ({lane})"
        raise CapacityError(f"{overflow_message(bits)}{of_lane}, during the call ending at "
                            f"iteration {iteration}; stopping without saving")


def check_finite(metrics: dict[str, Any], iteration: int, lane: str | None = None) -> None:
    """Raises NonFiniteError saying where NaN/inf appeared (before anything is saved);
    ``lane`` (of a several-lane run: ``lane_name``, e.g. ``seed 3``) is named in the message.
    A Warp capacity overflow is checked first (``check_capacity``): it is what makes the
    physics go wrong."""
    check_capacity(metrics, iteration, lane)
    where = []
    if not bool(metrics["finite_obs"]):
        where.append("observations (the physics produced NaN/inf)")
    bad_losses = [k for k, v in metrics.items() if k.startswith("loss/") and not np.isfinite(v)]
    if bad_losses:
        where.append("losses " + ", ".join(bad_losses))
    if not bool(metrics["finite_params"]):
        where.append("parameters")
    if where:
        of_lane = "" if lane is None else f" of {lane}"
        raise NonFiniteError(
            f"NaN/inf in {' and '.join(where)}{of_lane} during the call ending at iteration "
            f"{iteration}; "
            "stopping without saving: the last good checkpoint is kept."
        )


# ----------------------------------------------------------------- 3. evaluate, record
def evaluate(run: Run, ts) -> dict[str, Any]:
    """Success on fresh tasks (and what tells a stalled policy), on each named task, and
    on the curriculum's hardest level: per lane."""
    program, trainer = run.trainer.program, run.trainer
    fresh = program.evaluate(ts, 1, task_params=eval_task_params(trainer))
    evals = {"eval_success": fresh["success"],
             **{f"eval_{k}": v for k, v in fresh.items()
                if k not in ("success", "episode_length")}}
    for task in sorted(trainer.env.tasks):
        evals[f"eval_success_{task}"] = program.evaluate(ts, 2, task=task)["success"]
    if trainer.curriculum is not None:  # the hardest level's fresh tasks
        top = trainer.curriculum.n_levels
        evals[f"eval_success_level_{top}"] = program.evaluate(
            ts, 3, task_params=eval_task_params(trainer, jax.nn.one_hot(top - 1, top)))["success"]
    return evals


def eval_task_params(trainer: Trainer, probs: Any = None) -> Any:
    """The task parameters an evaluation draws from: ``probs`` (level probabilities;
    None: the env's default). Under a curriculum's hand-clearance schedule
    (``trainer.cl_ratio0``) the relaxation is appended at 0: the task itself, whatever the
    schedule trains on now."""
    if trainer.cl_ratio0 is None:
        return probs
    if probs is None:
        probs = trainer.env.default_task_params()[:-1]  # its last entry: the relaxation
    return jnp.append(probs, 0.0)


def record(run: Run, call: Call, evals: dict[str, Any] | None) -> dict[str, Any]:
    """Appends each advanced lane's row to the metrics CSV and TensorBoard, prints the
    progress line; returns the row (of several lanes: ``mean_row``)."""
    trainer, rows = run.trainer, []
    for k, lane in enumerate(trainer.lanes):
        if not call.advanced[k]:  # this lane had already finished: no new row
            continue
        m = {key: v[k] for key, v in call.metrics.items()}
        row = {"env_steps": call.env_steps[k], "iteration": call.iterations[k]}
        if run.many:
            row["seed"] = lane.seed
        if run.swept:  # the variant and its values
            row["variant"] = lane.variant
            row.update(trainer.variants[lane.variant])
        row.update({
            "wall_s": time.time() - run.t_start,
            "steps_per_s": (call.env_steps[k] - call.steps_before[k]) / call.seconds,
            "train_success": float(m["successes"]) / max(float(m["episodes"]), 1.0),
        })
        row.update(row_metrics(m))
        if evals is not None:
            row.update({key: float(v[k]) for key, v in evals.items()})
        if run.resumed_from:  # rows after a resume from a portable file say so
            row["resumed_from"] = run.resumed_from
        run.log.append(row)
        run.tbs[k].append({key: v for key, v in row.items()
                           if key not in ("seed", "variant") and key not in trainer.variants[0]})
        rows.append(row)
    last = rows[0] if not run.many else mean_row(rows)
    if run.cfg.run.progress:
        print(progress(run, call, rows, last), file=run.out, flush=True)
    return last


def progress(run: Run, call: Call, rows: list[dict[str, Any]], last: dict[str, Any]) -> str:
    """The progress line of a call: its (mean) row, per variant of a sweep, and the ETA
    (the first line says how much was compilation)."""
    trainer, clock, total = run.trainer, run.clock, run.cfg.run.total_env_steps
    compiling = clock.seconds() - run.compile_at_start if clock is not None else 0.0
    eta = eta_seconds(time.time() - run.t_start, compiling,
                      min(call.env_steps) - run.steps_at_start, total - min(call.env_steps))
    seeds_part = f"{len(rows)} seeds | " if run.many else ""
    if run.swept:
        seeds_part = (f"{len(trainer.variants)} variants x {trainer.num_seeds} "
                      f"seed{'s' if trainer.num_seeds > 1 else ''} | ")
    tail = f"ETA {fmt_time(eta)}"
    if run.first_line and clock is not None:  # the run so far is mostly compilation
        tail += f" (compilation {clock.seconds():.0f}s, not counted)"
    run.first_line = False
    per_variant = f" | {variants_part(trainer, rows)}" if run.swept else ""
    return f"[{run.cfg.run_name()}] {seeds_part}{progress_line(last)}{per_variant} | {tail}"


# ------------------------------------------------------------------ 4. save
def save(run: Run, ts, call: Call) -> None:
    """The full checkpoint every ``run.checkpoint_every`` calls and the portable file every
    ``run.export_every`` calls (first process only), both at the end."""
    cfg, calls, env_steps = run.cfg, run.calls, call.env_steps
    if calls % cfg.run.checkpoint_every == 0 or call.final:
        counters = {"calls": calls, "env_steps": min(env_steps)}
        if run.many:
            counters["seed_env_steps"] = env_steps
        ckpt.save(run.checkpointer, calls, run.trainer, ts, cfg, counters)
    if cfg.run.export_every and (calls % cfg.run.export_every == 0 or call.final) and \
            parallel.is_main_process():
        counters = {"calls": calls, "env_steps": min(env_steps), "seed_env_steps": env_steps}
        ckpt.export(portable.run_file(cfg), ts, cfg, counters, run.run_dir)


# ------------------------------------------------------------------ the rows' parts
def lane_name(trainer: Trainer, k: int) -> str:
    """Lane ``k`` in words: ``seed 3``, or with a sweep ``variant 1 (ppo.intrinsic_alpha=0.5)
    seed 3``."""
    lane = trainer.lanes[k]
    if len(trainer.variants) == 1:
        return f"seed {lane.seed}"
    return f"variant {lane.variant} ({sweep.label(trainer.variants[lane.variant])}) seed {lane.seed}"


def variants_part(trainer: Trainer, rows: list[dict[str, Any]]) -> str:
    """The progress line's part of a sweep: each variant's train success (and evaluation,
    if the rows have one) as the mean over its seeds, with their range when several."""

    def stat(values: list[float]) -> str:
        mean = sum(values) / len(values)
        return f"{mean:.3f}" if len(values) == 1 else \
            f"{mean:.3f} [{min(values):.2f}-{max(values):.2f}]"

    parts = []
    for v, values in enumerate(trainer.variants):
        mine = [r for r in rows if r["variant"] == v]
        if not mine:
            continue
        text = f"{sweep.label(values)}: {stat([r['train_success'] for r in mine])}"
        if "eval_success" in mine[0]:
            text += f" eval {stat([r['eval_success'] for r in mine])}"
        parts.append(text)
    return " | ".join(parts)


def _per_seed(x) -> list[int]:
    return [int(v) for v in np.atleast_1d(np.asarray(jax.device_get(x)))]


def row_metrics(m: dict[str, Any]) -> dict[str, float]:
    """A lane's metrics of a call as its row holds them: an ``ended/`` sum (``blocks.
    rollout.episode_stats``) as the mean over the episodes that ended in the call (left
    out where none ended), every other metric as it is; the counts and checks left out."""
    episodes = float(m["episodes"])
    out = {}
    for key, v in m.items():
        if key in ("episodes", "successes") or key.startswith("finite"):
            continue
        if not key.startswith(ENDED):
            out[key] = float(v)
        elif episodes > 0:
            out[key] = float(v) / episodes
    return out


def mean_row(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The progress line's row of a several-lane call: numbers averaged over the lanes,
    steps/s summed (the program's throughput), counters as integers; anything else
    (``resumed_from``) the first lane's."""
    out = {}
    for key in rows[0]:
        values = [r[key] for r in rows if key in r]
        numeric = all(isinstance(v, (int, float)) for v in values)
        out[key] = sum(values) / len(values) if numeric else values[0]
    out["steps_per_s"] = sum(r["steps_per_s"] for r in rows)
    for key in ("env_steps", "iteration", "phase"):
        if key in out:
            out[key] = round(out[key])
    return out
