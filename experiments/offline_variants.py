"""Figure 6 of the paper: PAIR's SL phase replaced by offline RL, on Push.

Phasic AWAC and phasic DT (``--algo phasic_awac`` / ``phasic_dt``), each from scratch
and from the warm-start dataset of a random policy's successes and relabeled
failures (B.2.1: 15k steps for AWAC, 55k for DT), against PAIR (PPO + BC), 3 seeds,
evaluation success on 1024 fresh tasks after every phase vs samples.

Usage (from the repository root, on the GPU machine):

  python experiments/offline_variants.py                  # everything, resumable
  python experiments/offline_variants.py --seeds 0 --variants pair dt-warm
  python experiments/offline_variants.py --report-only    # CSV + PNG of what exists

Each (variant, seed) is one ``pair-jax train`` subprocess (GPU preset, checkpoint
after every phase, run directory ``runs/offline_variants/<variant>-s<seed>``). The
command stops starting or continuing runs after ``--budget-s`` seconds (a run cut
short is killed and resumes from its last phase the next time the same command
runs on the same machine). A finished run's ``metrics.csv`` is copied to
``experiments/results/offline_variants/<variant>-s<seed>.csv``; later invocations
skip runs whose CSV is there, so finished runs survive a fresh machine if those
small files are brought back. At the end it writes
``experiments/results/offline-variants-push.csv`` (variant, seed, env_steps,
eval_success, train_success) and ``offline-variants-push.png`` (left: AWAC, right:
DT; scratch red, warm-start blue, PAIR dashed purple; mean over seeds, min-max band)
and prints the final success of each variant.

Settings beyond the presets (the paper gives none for these): DT's supervised phase
uses minibatches of 256 (PAIR's BC keeps the paper's 64) to keep its offline phase
short; everything else is ``pair-jax train --env push --scale gpu`` as configured in
``pair_jax/config.py`` (AWAC: 200 x 1024 samples per online phase, 128 updates of
1024 per 8192 samples, 5000 offline updates).
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

VARIANTS: dict[str, list[str]] = {
    "pair": ["--algo", "pair"],
    "awac-scratch": ["--algo", "phasic_awac"],
    "awac-warm": ["--algo", "phasic_awac", "--pair.warm-start.enabled"],
    "dt-scratch": ["--algo", "phasic_dt", "--pair.bc.batch-size", "256"],
    "dt-warm": ["--algo", "phasic_dt", "--pair.bc.batch-size", "256",
                "--pair.warm-start.enabled"],
}
"""the curves of Figure 6 and the flags each adds to ``pair-jax train``"""

PANELS = {"AWAC": ("awac-scratch", "awac-warm"), "DT": ("dt-scratch", "dt-warm")}
STYLE = {"scratch": ("tab:red", "-", "from scratch"), "warm": ("tab:blue", "-", "warm start"),
         "pair": ("tab:purple", "--", "PAIR (PPO + BC)")}


def run_name(variant: str, seed: int) -> str:
    return f"{variant}-s{seed}"


def command(variant: str, seed: int, args) -> list[str]:
    """The ``pair-jax train`` command line of one run."""
    return [sys.executable, "-m", "pair_jax", "train", "--env", "push", "--scale", args.scale,
            *VARIANTS[variant], "--run.seed", str(seed), "--run.name", run_name(variant, seed),
            "--run.runs-dir", args.runs_dir, "--run.total-env-steps", str(args.total_env_steps),
            "--run.eval-every", "1", "--run.checkpoint-every", "1", "--run.keep-checkpoints", "1",
            *args.extra]


def last_env_steps(path: str) -> int:
    """env_steps of a metrics CSV's last row (0 if absent or empty)."""
    if not os.path.exists(path):
        return 0
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return int(float(rows[-1]["env_steps"])) if rows else 0


def train_all(args) -> None:
    """Runs every unfinished (variant, seed) until the budget is spent."""
    env = dict(os.environ)
    env.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(ROOT, ".jax_cache"))
    env.setdefault("PYTHONUNBUFFERED", "1")
    deadline = time.time() + args.budget_s
    os.makedirs(args.results_dir, exist_ok=True)
    for seed in args.seeds:
        for variant in args.variants:
            name = run_name(variant, seed)
            done_csv = os.path.join(args.results_dir, name + ".csv")
            if last_env_steps(done_csv) >= args.total_env_steps:
                print(f"[offline_variants] {name}: done", flush=True)
                continue
            left = deadline - time.time()
            if left < 60:
                print(f"[offline_variants] budget spent; re-run the same command to continue "
                      f"(next: {name})", flush=True)
                return
            cmd = command(variant, seed, args)
            print(f"[offline_variants] {name}: {' '.join(cmd[1:])}", flush=True)
            t0 = time.time()
            try:
                rc = subprocess.run(cmd, cwd=ROOT, env=env, timeout=left).returncode
            except subprocess.TimeoutExpired:
                print(f"[offline_variants] {name}: stopped at the budget after "
                      f"{time.time() - t0:.0f} s; it resumes from its last phase next time",
                      flush=True)
                return
            metrics = os.path.join(args.runs_dir, name, "metrics.csv")
            if rc != 0:
                print(f"[offline_variants] {name}: exit code {rc}; skipping it", flush=True)
                continue
            shutil.copyfile(metrics, done_csv)
            print(f"[offline_variants] {name}: finished in {time.time() - t0:.0f} s "
                  f"({last_env_steps(metrics):,} env steps)", flush=True)


def collect(args) -> list[dict]:
    """Long-format rows of every run found (finished copies first, else run dirs)."""
    rows = []
    for variant in VARIANTS:
        for seed in args.seeds:
            name = run_name(variant, seed)
            path = os.path.join(args.results_dir, name + ".csv")
            if not os.path.exists(path):
                path = os.path.join(args.runs_dir, name, "metrics.csv")
            if not os.path.exists(path):
                continue
            with open(path, newline="") as f:
                for r in csv.DictReader(f):
                    if r.get("eval_success") not in (None, ""):
                        rows.append({"variant": variant, "seed": seed,
                                     "env_steps": int(float(r["env_steps"])),
                                     "eval_success": float(r["eval_success"]),
                                     "train_success": float(r["train_success"]),
                                     "wall_s": float(r["wall_s"])})
    return rows


def write_csv(rows: list[dict], path: str) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, ["variant", "seed", "env_steps", "eval_success", "train_success",
                               "wall_s"])
        w.writeheader()
        w.writerows(rows)


def curves(rows: list[dict], variant: str):
    """``(x, mean, min, max, seeds)`` over the seeds of ``variant`` (common prefix)."""
    import numpy as np

    per_seed = {}
    for r in rows:
        if r["variant"] == variant:
            per_seed.setdefault(r["seed"], []).append((r["env_steps"], r["eval_success"]))
    if not per_seed:
        return None
    series = [sorted(v) for v in per_seed.values()]
    n = min(len(s) for s in series)
    x = np.asarray([p[0] for p in series[0][:n]])
    y = np.asarray([[p[1] for p in s[:n]] for s in series])
    return x, y.mean(0), y.min(0), y.max(0), len(series)


def plot(rows: list[dict], path: str) -> None:
    from pair_jax.plotting import _pyplot

    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, (title, (scratch, warm)) in zip(axes, PANELS.items(), strict=True):
        for variant, kind in ((scratch, "scratch"), (warm, "warm"), ("pair", "pair")):
            c = curves(rows, variant)
            if c is None:
                continue
            x, mean, lo, hi, seeds = c
            color, line, label = STYLE[kind]
            ax.plot(x, mean, line, color=color, label=f"{label} ({seeds} seed"
                    f"{'s' * (seeds > 1)})")
            if seeds > 1:
                ax.fill_between(x, lo, hi, color=color, alpha=0.2)
        ax.set_title(f"Phasic {title} on Push")
        ax.set_xlabel("samples")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right")
    axes[0].set_ylabel("eval success (fresh tasks)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def report(rows: list[dict]) -> None:
    import numpy as np

    print(f"{'variant':<14} {'seeds':>5} {'env steps':>11} {'final eval success':>20} "
          f"{'best':>6} {'wall s':>8}")
    for variant in VARIANTS:
        c = curves(rows, variant)
        if c is None:
            continue
        x, mean, _, _, seeds = c
        finals = [r["eval_success"] for r in rows if r["variant"] == variant
                  and r["env_steps"] == x[-1]]
        wall = max(r["wall_s"] for r in rows if r["variant"] == variant)
        print(f"{variant:<14} {seeds:>5} {int(x[-1]):>11,} {np.mean(finals):>12.3f} +- "
              f"{np.std(finals):.3f} {mean.max():>6.3f} {wall:>8.0f}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--total-env-steps", type=int, default=3_000_000,
                   help="samples per run (the x range of the figure)")
    p.add_argument("--budget-s", type=float, default=540.0,
                   help="stop starting / continuing runs after this many seconds")
    p.add_argument("--scale", default="gpu", choices=("gpu", "cpu"))
    p.add_argument("--runs-dir", default=os.path.join("runs", "offline_variants"))
    p.add_argument("--results-dir", default=os.path.join(ROOT, "experiments", "results",
                                                         "offline_variants"),
                   help="where finished runs' metrics CSVs are kept")
    p.add_argument("--out", default=os.path.join(ROOT, "experiments", "results",
                                                 "offline-variants-push"),
                   help="path prefix of the aggregate .csv and .png")
    p.add_argument("--report-only", action="store_true", help="no training: CSV, PNG, table")
    p.add_argument("--extra", nargs=argparse.REMAINDER, default=[],
                   help="flags appended to every pair-jax train command (must come last)")
    args = p.parse_args(argv)
    if not args.report_only:
        train_all(args)
    rows = collect(args)
    if not rows:
        print("no runs with evaluations yet")
        return 0
    write_csv(rows, args.out + ".csv")
    try:
        plot(rows, args.out + ".png")
        print(f"wrote {args.out}.csv and {args.out}.png")
    except ImportError as e:
        print(f"wrote {args.out}.csv (no PNG: {e})")
    report(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
