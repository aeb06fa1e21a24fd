"""Success rate vs env steps from runs' ``metrics.csv`` files, to a PNG.

Usage:
  python experiments/plot.py RUN_OR_CSV [RUN_OR_CSV ...] -o success.png [--metric train_success]

A thin wrapper of ``pair-jax plot`` (the code is ``pair_jax/plotting.py``). Needs
matplotlib (``pip install -e '.[plot]'``).
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from pair_jax.plotting import label_of, load, main, plot  # noqa: E402

__all__ = ["label_of", "load", "main", "plot"]

if __name__ == "__main__":
    sys.exit(main(prog="experiments/plot.py"))
