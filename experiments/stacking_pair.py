"""PAIR with the curriculum on stacking (paper Sec. 6.3): per-level success vs samples, to CSV.

Usage (GPU; re-running the same command resumes the run from its last checkpoint):
  python experiments/stacking_pair.py --name stack6-pair-s0 --time-budget 540
  python experiments/stacking_pair.py --name stack6-pair-s0 --time-budget 540 \\
      -- --env-options variant=arm                   # anything after -- goes to pair-jax train
  python experiments/stacking_pair.py --name tiny --scale cpu --stage-env-steps 2048 \\
      --total-env-steps 4096 --eval-episodes 4        # a CPU smoke run

The run is ``pair-jax train --env stacking --algo pair`` from the stacking preset
(``runs/<name>/``: metrics.csv with the curriculum's columns, checkpoints). It trains in
stages of ``--stage-env-steps`` samples (each ends with a checkpoint; a phase is never
cut, so a stage is at least one phase), and after each stage evaluates the policy
(deterministic) on ``--eval-episodes`` fresh tasks of every level
``n_to_stack = 1..n_cubes``. Each stage appends one row per level to
``experiments/results/<name>-levels.csv``: env_steps, phase, curriculum_level, level,
train_success (the curriculum's window: the last ``level_window`` training episodes at
that level, stochastic policy), train_episodes (episodes in that window), eval_success,
eval_episode_length, wall_s. It stops before ``--time-budget`` seconds would be passed
(judged from the last stage's duration), so that it fits a command's time limit.
Plot with ``python experiments/plot.py runs/<name> --metric curriculum/success_level_6``
or from the CSV.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

FIELDS = ("env_steps", "phase", "curriculum_level", "level", "train_success", "train_episodes",
          "eval_success", "eval_episode_length", "wall_s")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="experiments/stacking_pair.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--name", required=True, help="run name (runs/<name>/, the CSV's name)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--algo", default="pair", help="any --algo of pair-jax train")
    p.add_argument("--scale", default="gpu", choices=("cpu", "gpu"), help="preset scale")
    p.add_argument("--total-env-steps", type=int, default=150_000_000,
                   help="samples of the whole run (the paper reports 7.5e7 and 1.5e8)")
    p.add_argument("--stage-env-steps", type=int, default=10_000_000,
                   help="samples between evaluations (rounded up to whole phases)")
    p.add_argument("--eval-episodes", type=int, default=256, help="episodes per level")
    p.add_argument("--time-budget", type=float, default=float("inf"),
                   help="seconds this command may take; no stage starts that would pass it")
    p.add_argument("--runs-dir", default=os.path.join(ROOT, "runs"))
    p.add_argument("--out", default=os.path.join(ROOT, "experiments", "results"))
    return p


def last_env_steps(metrics_csv: str) -> int:
    """The last logged env_steps of a run (0 for a new run)."""
    if not os.path.exists(metrics_csv):
        return 0
    with open(metrics_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    return int(float(rows[-1]["env_steps"])) if rows else 0


def level_rows(trainer, ts, evaluate, rng, wall_s: float) -> list[dict]:
    """One CSV row per level: training window and fresh-task evaluation."""
    import jax
    import numpy as np

    from pair_jax import curriculum

    levels = int(jax.eval_shape(trainer.env.default_task_params).shape[0])
    cur = ts.curriculum
    train_success = np.asarray(curriculum.ring_mean(cur.per_level)) if cur is not None else None
    rows = []
    for level in range(1, levels + 1):
        ev = jax.device_get(evaluate(ts.params, jax.random.fold_in(rng, level),
                                     task_params=jax.nn.one_hot(level - 1, levels)))
        rows.append({
            "env_steps": int(ts.env_steps), "phase": int(getattr(ts, "phase", 0)),
            "curriculum_level": int(cur.level) if cur is not None else "",
            "level": level,
            "train_success": float(train_success[level - 1]) if cur is not None else "",
            "train_episodes": int(cur.per_level.count[level - 1]) if cur is not None else "",
            "eval_success": float(ev["success"]), "eval_episode_length": float(ev["episode_length"]),
            "wall_s": round(wall_s, 1),
        })
    return rows


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    args = build_parser().parse_args(argv[: argv.index("--")] if "--" in argv else argv)

    import jax

    jax.config.update("jax_compilation_cache_dir",
                      os.environ.get("PAIR_JAX_CACHE", os.path.join(ROOT, ".jax_cache")))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

    from pair_jax import cli, config, train
    from pair_jax.evaluate import make_evaluate

    cfg = cli.parse_train_args([
        "--env", "stacking", "--scale", args.scale, "--algo", args.algo,
        "--run.name", args.name, "--run.seed", str(args.seed),
        "--run.runs-dir", args.runs_dir, "--run.total-env-steps", str(args.total_env_steps),
        *extra,
    ])
    try:
        cfg.validate()
    except config.ConfigError as e:
        print(f"error: invalid config: {e}", file=sys.stderr)
        return 2
    t0 = time.time()
    trainer = train.Trainer(cfg)
    evaluate = jax.jit(make_evaluate(trainer.env, trainer.nets, args.eval_episodes))
    run_dir = os.path.join(args.runs_dir, cfg.run_name())
    os.makedirs(args.out, exist_ok=True)
    out_csv = os.path.join(args.out, f"{cfg.run_name()}-levels.csv")
    last_stage = 0.0
    while True:
        current = last_env_steps(os.path.join(run_dir, "metrics.csv"))
        if current >= args.total_env_steps:
            print(f"[{args.name}] done: {current:,} env steps")
            break
        elapsed = time.time() - t0
        if last_stage and elapsed + 1.2 * last_stage > args.time_budget:
            print(f"[{args.name}] stopping at {current:,} env steps: the next stage would pass "
                  f"the time budget ({elapsed:.0f} s + ~{last_stage:.0f} s > {args.time_budget:.0f} s)")
            break
        target = min(args.total_env_steps, current + args.stage_env_steps)
        t_stage = time.time()
        stage_cfg = config.replace(cfg, **{"run.total_env_steps": target})
        try:
            ts = train.train(stage_cfg, trainer=trainer)["state"]
        except (train.CheckpointError, train.NonFiniteError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
        rows = level_rows(trainer, ts, evaluate, jax.random.PRNGKey(10_000 + args.seed),
                          time.time() - t0)
        last_stage = time.time() - t_stage
        new_file = not os.path.exists(out_csv)
        with open(out_csv, "a", newline="") as f:
            w = csv.DictWriter(f, FIELDS)
            if new_file:
                w.writeheader()
            w.writerows(rows)
        print(f"[{args.name}] {rows[0]['env_steps']:,} env steps, phase {rows[0]['phase']}, "
              f"curriculum level {rows[0]['curriculum_level']} | eval success by level: "
              + " ".join(f"{r['level']}:{r['eval_success']:.2f}" for r in rows)
              + f" | stage {last_stage:.0f} s", flush=True)
    print(f"wrote {out_csv}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
