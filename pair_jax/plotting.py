"""A metric (success rate by default) vs env steps from runs' ``metrics.csv``, to a PNG.

``pair-jax plot RUN_OR_CSV [RUN_OR_CSV ...] -o success.png [--metric eval_success]``
(also ``python experiments/plot.py ...``).

Each argument is a run directory (``runs/<name>/``) or a metrics CSV. Runs whose
names differ only by a trailing ``-s<seed>`` are one curve: the mean over seeds
with a min-max band. Needs matplotlib: ``pip install -e '.[plot]'``.
"""

from __future__ import annotations

import argparse
import csv
import os
import re
from collections import defaultdict


class MissingDependency(ImportError):
    """An optional extra (matplotlib, imageio) that a command needs is not installed."""


def _pyplot():
    try:
        import matplotlib
    except ImportError as e:
        raise MissingDependency(
            "plotting needs matplotlib, an optional extra: pip install -e '.[plot]' "
            "(or pip install matplotlib)") from e
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def load(path: str, metric: str) -> tuple[list[float], list[float]]:
    """``(env_steps, metric)`` of one run, rows without the metric skipped."""
    if os.path.isdir(path):
        path = os.path.join(path, "metrics.csv")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no such metrics CSV (is it a run directory?)")
    xs, ys = [], []
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            if row.get(metric) not in (None, ""):
                xs.append(float(row["env_steps"]))
                ys.append(float(row[metric]))
    return xs, ys


def label_of(path: str) -> str:
    """The curve a run belongs to: its name without a trailing ``-s<seed>``."""
    name = os.path.basename(os.path.normpath(path))
    name = re.sub(r"\.csv$", "", name)
    return re.sub(r"-s\d+(-.*)?$", "", name) if name != "metrics" else os.path.basename(
        os.path.dirname(os.path.normpath(path)))


def plot(paths: list[str], out: str, metric: str = "eval_success", title: str | None = None,
         ylim: tuple[float, float] | None = (-0.02, 1.02)) -> str:
    """Writes the PNG ``out`` with one curve per group of runs; returns ``out``.

    Raises ``ValueError`` when no run has the metric (the PNG would be empty).
    """
    plt = _pyplot()
    import numpy as np

    groups: dict[str, list[tuple[list[float], list[float]]]] = defaultdict(list)
    for p in paths:
        groups[label_of(p)].append(load(p, metric))
    if not any(c[0] for curves in groups.values() for c in curves):
        raise ValueError(f"no run in {paths} has values of {metric!r}")
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, curves in sorted(groups.items()):
        curves = [c for c in curves if c[0]]
        if not curves:
            continue
        n = min(len(c[0]) for c in curves)
        x = np.asarray(curves[0][0][:n])
        ys = np.asarray([c[1][:n] for c in curves])
        ax.plot(x, ys.mean(0), label=f"{label} ({len(curves)} seed{'s' * (len(curves) > 1)})")
        if len(curves) > 1:
            ax.fill_between(x, ys.min(0), ys.max(0), alpha=0.25)
    ax.set_xlabel("env steps (samples)")
    ax.set_ylabel(metric.replace("_", " "))
    if ylim is not None:
        ax.set_ylim(*ylim)
    ax.grid(alpha=0.3)
    ax.legend()
    if title:
        ax.set_title(title)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def build_parser(prog: str = "pair-jax plot") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="run directories or metrics CSV files")
    p.add_argument("-o", "--out", default="success.png", help="PNG to write")
    p.add_argument("--metric", default="eval_success",
                   help="CSV column to plot (train_success, eval_success_hard, loss/total, ...)")
    p.add_argument("--title", default=None)
    p.add_argument("--no-ylim", action="store_true",
                   help="autoscale the y axis (default: [0, 1], for success rates)")
    return p


def main(argv: list[str] | None = None, prog: str = "pair-jax plot") -> int:
    import sys

    args = build_parser(prog).parse_args(argv)
    try:
        out = plot(args.runs, args.out, args.metric, args.title,
                   ylim=None if args.no_ylim else (-0.02, 1.02))
    except (MissingDependency, FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(out)
    return 0
