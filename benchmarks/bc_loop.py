"""PAIR's offline step alone: the time of one BC minibatch step, by ``pair.bc.unroll`` and
by XLA flags (each flag set in its own worker process, as flags are read at start-up).

Usage (on the GPU machine):
  python benchmarks/bc_loop.py            # AntMaze's GPU preset: unroll 1 and 8, the flags
                                          # as they are and with CUDA-graph while loops
  python benchmarks/bc_loop.py --unroll 1 4 8 --transitions 2000000
  python benchmarks/bc_loop.py --flags ";--xla_gpu_enable_command_buffer=+WHILE"
      # flag sets separated by ';', here two: the flags as they are (the empty set), then
      # with the one flag

Why: from the fourth phase on, an AntMaze PAIR phase spends about three quarters of its
time in BC's 0.64-0.78 million sequential 64-sample Adam steps (~58 us a step on an H100,
``experiments/results/antmaze.md``), far more than the arithmetic of a 64-row MLP step.
This times that loop alone, in seconds rather than a whole phase's minutes.

The dataset: the preset's demonstration store, its first ``--transitions`` steps filled
with random observations and actions (all valid; a late AntMaze phase holds ~5e6); one
epoch (``pair.bc.epochs`` 1) of the trainer's own offline step (``trainer.offline``:
AWBC's weights from the critic, the epoch's shuffle, the masked minibatches, Adam), the
median of ``--repeats`` calls after a warm-up, and again on one minibatch: a step's time
is the difference over the steps between them (a call's fixed part, the critic over the
whole store, is reported apart). Prints a table and writes JSON under
``benchmarks/results/``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import time
from functools import partial

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from benchmarks import workers  # noqa: E402

GRAPH_WHILE = "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"
"""XLA:GPU runs while loops as CUDA-graph conditional nodes: no host round trip a trip"""


def filled_demos(demos, transitions: int, rng):
    """``demos`` with its first ``transitions`` steps (episode-major) valid, random
    observations and actions (float actions uniform in [-1, 1], discrete ones bin 0)."""
    import jax
    import jax.numpy as jnp

    data = demos.data
    capacity, length = data.mask.shape
    flat = jnp.arange(capacity)[:, None] * length + jnp.arange(length)[None, :]
    mask = flat < transitions
    k_obs, k_act = jax.random.split(rng)
    action = (jax.random.uniform(k_act, data.action.shape, data.action.dtype, -1.0, 1.0)
              if jnp.issubdtype(data.action.dtype, jnp.floating) else
              jnp.zeros_like(data.action))
    data = data.replace(obs=jax.random.normal(k_obs, data.obs.shape, data.obs.dtype),
                        action=action, mask=mask, length=mask.sum(axis=1).astype(jnp.int32))
    return demos.replace(data=data, valid=data.length > 0)


def measure(spec: dict) -> dict:
    """One point: ``spec`` = env, scale, unroll, transitions, repeats. The offline step is
    compiled once and timed on two datasets, ``transitions`` steps and one minibatch:
    what one call costs whatever the dataset's size (the critic over the whole store for
    AWBC's weights, the epoch's shuffle) is the second's time, a step's is the
    difference over the steps between them."""
    import jax

    from pair_jax import config, presets
    from pair_jax.run.build import make_trainer

    cfg = config.replace(presets.preset(spec["env"], spec["scale"]), algo="pair", **{
        "run.progress": False, "pair.bc.epochs": 1, "pair.bc.unroll": spec["unroll"]})
    trainer = make_trainer(cfg.validate())
    ps = jax.jit(partial(trainer.init, warm=False))(jax.random.PRNGKey(0), trainer.hp)
    capacity = int(ps.demos.data.mask.size)
    batch = cfg.pair.bc.batch_size
    transitions = max(min(spec["transitions"], capacity), batch + 1)
    fill = jax.jit(filled_demos, static_argnums=1)
    key = jax.random.PRNGKey(2)
    t0 = time.perf_counter()
    offline = jax.jit(lambda p, d, k: trainer.offline(p, d, k, trainer.hp)[1]).lower(
        ps, ps.demos, key).compile()
    compile_s = time.perf_counter() - t0
    timed = {}
    for n in (transitions, batch):
        demos = fill(ps.demos, n, jax.random.PRNGKey(1))
        _, seconds, metrics = workers.timed(offline, ps, demos, key,
                                            repeats=max(spec["repeats"], 1))
        timed[n] = (seconds, int(metrics["bc/steps"]))
        del demos
    (seconds, steps), (fixed_s, fixed_steps) = timed[transitions], timed[batch]
    per_step = max(seconds - fixed_s, 0.0) / max(steps - fixed_steps, 1)
    return {"env": cfg.env, "unroll": spec["unroll"], "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "transitions": transitions, "store_capacity_steps": capacity, "batch_size": batch,
            "steps": steps, "seconds": seconds, "fixed_seconds": fixed_s,
            "us_per_step": 1e6 * per_step, "steps_per_s": 1.0 / per_step if per_step else None,
            "compile_s": compile_s, "peak_gpu_bytes": workers.peak_bytes()}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="antmaze")
    p.add_argument("--scale", default="gpu", choices=("cpu", "gpu"))
    p.add_argument("--unroll", type=int, nargs="+", default=[1, 8],
                   help="values of pair.bc.unroll (BC steps a trip of the loop)")
    p.add_argument("--flags", default=";" + GRAPH_WHILE,
                   help="XLA flag sets added to XLA_FLAGS, separated by ';', one worker "
                        "each (an empty set: the flags as they are)")
    p.add_argument("--transitions", type=int, default=5_000_000,
                   help="valid dataset steps (capped at the store's size)")
    p.add_argument("--repeats", type=int, default=2, help="timed calls after a warm-up")
    p.add_argument("--point-timeout", type=float, default=240.0,
                   help="seconds a worker may take before it is dropped")
    p.add_argument("--in-process", action="store_true",
                   help="measure the points without flags in this process (tests)")
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results"),
                   help="directory of the JSON record; '' writes none")
    p.add_argument("--worker", default="", help=argparse.SUPPRESS)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.worker:
        print("RESULT " + json.dumps(measure(json.loads(args.worker))), flush=True)
        return 0
    for u in args.unroll:
        if u < 1:
            print(f"error: --unroll: {u} is not a positive number of steps a trip",
                  file=sys.stderr)
            return 2
    workers.parent_process()
    rows = []
    print(f"{'unroll':>6} {'us/step':>8} {'steps/s':>10} {'steps':>8} {'fixed s':>8} "
          f"{'compile s':>9}  flags", flush=True)
    for flags in [f.strip() for f in args.flags.split(";")]:
        for u in args.unroll:
            spec = {"env": args.env, "scale": args.scale, "unroll": u,
                    "transitions": args.transitions, "repeats": args.repeats}
            row = (measure(spec) if args.in_process and not flags else
                   workers.run_worker(__file__, ["--worker", json.dumps(spec)],
                                      f"unroll {u} {flags!r}", flags, args.point_timeout))
            if row is None:
                continue  # its stderr was printed; the others still run
            rows.append(row)
            print(f"{u:>6} {row['us_per_step']:>8.1f} {row['steps_per_s'] or 0:>10,.0f} "
                  f"{row['steps']:>8,} {row['fixed_seconds']:>8.3f} {row['compile_s']:>9.1f}  "
                  f"{flags or '(as they are)'}", flush=True)
    import jax

    device = jax.devices()[0]
    record = {"benchmark": "bc_loop", "date": datetime.datetime.now(datetime.timezone.utc)
              .isoformat(), "device": device.device_kind, "platform": device.platform,
              "versions": workers.versions(), "xla_flags": os.environ.get("XLA_FLAGS", ""),
              "env": args.env, "scale": args.scale, "rows": rows}
    if args.out:
        print("wrote " + workers.write_record(record, args.out, f"bc-loop-{args.env}"),
              flush=True)
    return 0 if rows else 1


if __name__ == "__main__":
    sys.exit(main())
