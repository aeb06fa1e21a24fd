"""Uniform and hard-task success of pointmaze-fig7 against samples and wall-clock.

Usage: python experiments/results/pointmaze-cpu/plot.py  (reads pointmaze-fig7.csv beside
this file, the runner's evaluation rows; writes pointmaze-fig7-cpu.png beside it).
One curve per run: the mean over its seeds, a band from their min to max.
"""

from __future__ import annotations

import csv
import os
from collections import defaultdict

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))


def curves(rows, x_col, y_col):
    """``run -> (x, mean, min, max)`` over the seeds' evaluations, matched by order."""
    by_run = defaultdict(lambda: defaultdict(list))
    for r in rows:
        by_run[r["run"]][r["seed"]].append((float(r[x_col]), float(r[y_col])))
    out = {}
    for run, seeds in by_run.items():
        n = min(len(v) for v in seeds.values())
        pts = [[seeds[s][i] for s in seeds] for i in range(n)]
        out[run] = ([max(p[0] for p in e) for e in pts], [sum(p[1] for p in e) / len(e) for e in pts],
                    [min(p[1] for p in e) for e in pts], [max(p[1] for p in e) for e in pts],
                    len(seeds))
    return out


def main() -> None:
    with open(os.path.join(HERE, "pointmaze-fig7.csv"), newline="") as f:
        rows = list(csv.DictReader(f))
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5))
    for j, (x_col, x_label) in enumerate((("env_steps", "samples per seed"),
                                          ("wall_s", "wall-clock of the run (s, compilation included)"))):
        for i, (y_col, title) in enumerate((("eval_success", "uniform tasks"),
                                            ("eval_success_hard", "hard task (0,0) -> (0,16)"))):
            ax = axes[i, j]
            for run, (x, mean, lo, hi, n) in sorted(curves(rows, x_col, y_col).items()):
                ax.plot(x, mean, marker="o", markersize=3, label=f"{run} ({n} seeds)")
                ax.fill_between(x, lo, hi, alpha=0.2)
            ax.set_title(title)
            ax.set_xlabel(x_label)
            ax.set_ylabel("success (deterministic policy)")
            ax.set_ylim(-0.02, 1.02)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
    fig.suptitle("pointmaze-fig7 on the 2-core CPU (cpu preset)")
    fig.tight_layout()
    fig.savefig(os.path.join(HERE, "pointmaze-fig7-cpu.png"), dpi=70)


if __name__ == "__main__":
    main()
