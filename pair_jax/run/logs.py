"""What a run writes while it trains: ``metrics.csv``, TensorBoard, the progress line.

``MetricsLog`` keeps ``metrics.csv`` (on resume, rows past the checkpoint are dropped);
``TensorBoardLog`` the same rows as TensorBoard scalars (one run per seed);
``CompileClock`` measures compilation so that the ETA leaves it out; ``progress_line``
is the one line printed per compiled call.
"""

from __future__ import annotations

import csv
import io
import math
import os
import sys
from typing import Any

import jax

from pair_jax.blocks.rollout import ENDED


# ----------------------------------------------------------------------- the run
class MetricsLog:
    """``metrics.csv`` of a run; on resume, rows past the checkpoint are dropped.

    A row with a column the file lacks (an evaluation, say) rewrites the header.
    ``resume_env_steps`` is the checkpoint's env steps, or for a several-lane run (rows
    with a ``seed`` column, and a ``variant`` one with a sweep) a dict from ``(variant,
    seed)`` to that lane's env steps.
    """

    def __init__(self, path: str,
                 resume_env_steps: int | dict[tuple[int, int], int] | None):
        self.path = path
        self.fields: list[str] | None = None
        if os.path.exists(path):
            rows = self._read()
            if rows:
                self.fields = list(rows[0].keys())

            def limit(r):
                if isinstance(resume_env_steps, dict):
                    lane = (int(float(r.get("variant") or 0)), int(float(r["seed"])))
                    return resume_env_steps.get(lane, -1)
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

    def __init__(self, run_dir: str, resume_env_steps: int | None, out=None):
        out = sys.stderr if out is None else out  # the stream at the call, not at import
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


class NullLog:
    """What a process other than the first logs: nothing (``parallel.is_main_process``)."""

    def append(self, row: dict[str, Any]) -> None:
        pass

    def close(self) -> None:
        pass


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


def fmt_time(seconds: float) -> str:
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
    distance = f"{ENDED}goal_distance"
    if distance in row:
        parts.append(f"to goal {row[distance]:.2f}")
    for key in sorted(k for k in row if k.startswith(ENDED) and k != distance):
        parts.append(f"{key[len(ENDED):]} {row[key]:.2f}")  # the env's own diagnostics
    for key, fmt in (("loss/total", "loss {:.4f}"), ("loss/bc", "bc {:.4f}"),
                     ("entropy", "ent {:.3f}")):
        if key in row:
            parts.append(fmt.format(row[key]))
    return " | ".join(parts)


def tensorboard_logs(run_dir: str, lanes: list, resume: dict | None, out) -> list:
    """One ``TensorBoardLog`` per lane (``pair_jax.sweep.Lane``): the run directory itself
    for one lane, else ``seed_<s>/`` (a sweep: ``variant_<v>_seed_<s>/``);
    ``resume``: ``(variant, seed) -> env steps`` of the checkpoint, or None."""
    keys = [(lane.variant, lane.seed) for lane in lanes]
    if len(keys) == 1:
        return [TensorBoardLog(run_dir, None if resume is None else resume[keys[0]], out)]
    swept = any(v for v, _ in keys)
    tbs = []
    for v, s in keys:
        path = os.path.join(run_dir, f"variant_{v}_seed_{s}" if swept else f"seed_{s}")
        os.makedirs(path, exist_ok=True)
        tbs.append(TensorBoardLog(path, None if resume is None else resume[(v, s)], out))
    return tbs


def variant_logs(logs: dict[str, str], variant: int, fields: list[str], seed_column: bool
                 ) -> dict[str, str]:
    """A sweep run's logs (``read_logs``) as a run of variant ``variant`` alone writes
    them: a CSV with a ``variant`` column keeps that variant's rows, without the
    ``variant`` column and the swept ``fields`` (and without ``seed`` unless
    ``seed_column``: the variant has several seeds); other logs are kept as they are."""
    out = {}
    for name, text in logs.items():
        rows = list(csv.DictReader(io.StringIO(text)))
        if not rows or "variant" not in rows[0]:
            out[name] = text
            continue
        drop = {"variant", *fields, *(() if seed_column else ("seed",))}
        columns = [c for c in rows[0] if c not in drop]
        buf = io.StringIO()
        w = csv.DictWriter(buf, columns, extrasaction="ignore")
        w.writeheader()
        w.writerows(r for r in rows if int(float(r["variant"])) == variant)
        out[name] = buf.getvalue()
    return out
