"""Success rate vs env steps from runs' ``metrics.csv`` files, to a PNG.

Usage:
  python experiments/plot.py RUN_OR_CSV [RUN_OR_CSV ...] -o success.png [--metric train_success]

Each argument is a run directory (``runs/<name>/``) or a metrics CSV. Runs whose
names differ only by a trailing ``-s<seed>`` are one curve: the mean over seeds
with a min-max band. Needs matplotlib (``pip install -e '.[plot]'``).
"""

from __future__ import annotations

import argparse
import csv
import os
import re
from collections import defaultdict


def load(path: str, metric: str) -> tuple[list[float], list[float]]:
    """``(env_steps, metric)`` of one run, rows without the metric skipped."""
    if os.path.isdir(path):
        path = os.path.join(path, "metrics.csv")
    xs, ys = [], []
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            if row.get(metric) not in (None, ""):
                xs.append(float(row["env_steps"]))
                ys.append(float(row[metric]))
    return xs, ys


def label_of(path: str) -> str:
    name = os.path.basename(os.path.normpath(path))
    name = re.sub(r"\.csv$", "", name)
    return re.sub(r"-s\d+(-.*)?$", "", name) if name != "metrics" else os.path.basename(
        os.path.dirname(os.path.normpath(path)))


def plot(paths: list[str], out: str, metric: str, title: str | None = None) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    groups: dict[str, list[tuple[list[float], list[float]]]] = defaultdict(list)
    for p in paths:
        groups[label_of(p)].append(load(p, metric))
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
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend()
    if title:
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="run directories or metrics CSV files")
    p.add_argument("-o", "--out", default="success.png", help="PNG to write")
    p.add_argument("--metric", default="eval_success", help="CSV column to plot")
    p.add_argument("--title", default=None)
    args = p.parse_args()
    print(plot(args.runs, args.out, args.metric, args.title))


if __name__ == "__main__":
    main()
