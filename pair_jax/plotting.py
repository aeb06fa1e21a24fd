"""A metric (success rate by default) vs env steps from runs' ``metrics.csv``, to a PNG.

``pair-jax plot RUN_OR_CSV [RUN_OR_CSV ...] -o success.png [--metric eval_success]``
(also ``python experiments/plot.py ...``).

Each argument is a run directory (``runs/<name>/``) or a metrics CSV. Runs whose
names differ only by a trailing ``-s<seed>`` (and what follows it) are one curve: the
mean over seeds with a min-max band; so are the seeds of one several-seed run
(``run.num_seeds``: its CSV has a ``seed`` column). A sweep run (``run.sweep``: its
CSV has a ``variant`` column and one per swept field) gives one curve per variant,
the mean over that variant's seeds, labelled with its values (``pair_jax.sweep.label``,
e.g. ``ppo.learning_rate=0.0003``; after the run's name when the runs plotted are of
several names). Needs matplotlib: ``pip install -e '.[plot]'``.
"""

from __future__ import annotations

import argparse
import csv
import os
import re
from collections import defaultdict
from typing import Any

from pair_jax import config, sweep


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


def load_lanes(path: str, metric: str) -> list[tuple[int, str, list[float], list[float]]]:
    """``(variant, label, env_steps, metric)`` per lane of one run, by variant then seed:
    a sweep run's CSV (a ``variant`` column) gives each lane its variant's index and
    label (``sweep.label`` of the row's swept-field columns; ``variant V`` if it has
    none of ``config.SWEEPABLE``); any other run has variant 0 and label ``""``, one lane
    per seed (a ``seed`` column) or the file's one curve."""
    csv_path = os.path.join(path, "metrics.csv") if os.path.isdir(path) else path
    if not os.path.exists(csv_path):
        return [(0, "", *load(path, metric))]
    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows or "seed" not in rows[0]:
        return [(0, "", *load(path, metric))]
    swept = "variant" in rows[0]
    fields = [c for c in rows[0] if c in config.SWEEPABLE] if swept else []
    lanes: dict[tuple[int, float], tuple[str, list[float], list[float]]] = {}
    for row in rows:
        variant = int(float(row["variant"])) if swept else 0
        label = sweep.label({c: float(row[c]) for c in fields}) or \
            (f"variant {variant}" if swept else "")
        _, xs, ys = lanes.setdefault((variant, float(row["seed"])), (label, [], []))
        if row.get(metric) not in (None, ""):
            xs.append(float(row["env_steps"]))
            ys.append(float(row[metric]))
    return [(key[0], *lanes[key]) for key in sorted(lanes)]


def curves(paths: list[str], metric: str) -> dict[str, dict[str, Any]]:
    """One curve per group of runs (``label_of``; a sweep run: per variant of the group)
    and its seeds: ``{label: {'x', 'mean', 'min', 'max', 'seeds'}}``, by group then
    variant. A variant's label is its values (``sweep.label``), after the group's name
    when ``paths`` are of several groups. Seeds are interpolated onto the first seed's
    env steps (PAIR's phases end at different sample counts), over the range they all
    cover."""
    import numpy as np

    lanes = [(label_of(p), *lane) for p in paths for lane in load_lanes(p, metric)]
    one_group = len({group for group, *_ in lanes}) == 1
    groups: dict[tuple[str, str], list[tuple[list[float], list[float]]]] = defaultdict(list)
    order: dict[tuple[str, str], tuple[str, int]] = {}
    for group, variant, label, xs, ys in lanes:
        groups[(group, label)].append((xs, ys))
        order[(group, label)] = min(order.get((group, label), (group, variant)), (group, variant))
    out = {}
    for (group, label), runs in sorted(groups.items(), key=lambda kv: (*order[kv[0]], kv[0][1])):
        runs = [r for r in runs if r[0]]
        if not runs:
            continue
        x = np.asarray(runs[0][0])
        x = x[x <= min(r[0][-1] for r in runs)]
        ys = np.asarray([np.interp(x, r[0], r[1]) for r in runs])
        name = group if not label else label if one_group else f"{group} {label}"
        out[name] = {"x": x, "mean": ys.mean(0), "min": ys.min(0), "max": ys.max(0),
                     "seeds": len(runs)}
    return out


def label_of(path: str) -> str:
    """The curve a run belongs to: its name (a ``metrics.csv``'s: its directory's) without
    a trailing ``-s<seed>`` and what follows it (``-s3-4``, ``-s0-x2``)."""
    name = re.sub(r"\.csv$", "", os.path.basename(os.path.normpath(path)))
    if name == "metrics":
        name = os.path.basename(os.path.dirname(os.path.normpath(path)))
    return re.sub(r"-s\d+(-.*)?$", "", name)


def plot(paths: list[str], out: str, metric: str = "eval_success", title: str | None = None,
         ylim: tuple[float, float] | None = (-0.02, 1.02)) -> str:
    """Writes the PNG ``out`` with one curve per group of runs; returns ``out``.

    Raises ``ValueError`` when no run has the metric (the PNG would be empty).
    """
    return plot_panels(paths, out, [metric], title, ylim)


def plot_panels(paths: list[str], out: str, metrics: list[str], title: str | None = None,
                ylim: tuple[float, float] | None = (-0.02, 1.02)) -> str:
    """Writes the PNG ``out``: one panel per metric (side by side), one curve per group
    of runs in each; returns ``out``. Panels no run has values for are left out;
    raises ``ValueError`` when none is left (the PNG would be empty)."""
    plt = _pyplot()
    panels = [(m, curves(paths, m)) for m in metrics]
    panels = [(m, g) for m, g in panels if g]
    if not panels:
        raise ValueError(f"no run in {paths} has values of {' or '.join(map(repr, metrics))}")
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4), squeeze=False)
    for ax, (metric, groups) in zip(axes[0], panels, strict=True):
        for label, c in groups.items():
            n = c["seeds"]
            ax.plot(c["x"], c["mean"], marker="o", markersize=3,
                    label=f"{label} ({n} seed{'s' * (n > 1)})")
            if n > 1:
                ax.fill_between(c["x"], c["min"], c["max"], alpha=0.25)
        ax.set_xlabel("env steps (samples)")
        ax.set_ylabel(metric.replace("_", " "))
        if ylim is not None:
            ax.set_ylim(*ylim)
        ax.grid(alpha=0.3)
        ax.legend()
    if title:
        fig.suptitle(title) if len(panels) > 1 else axes[0][0].set_title(title)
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
