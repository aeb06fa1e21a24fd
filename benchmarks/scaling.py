"""Multi-GPU scaling: training steps/s on 1, 2, 4, 8 devices at a fixed per-device batch.

Usage (on a machine with several GPUs):
  python benchmarks/scaling.py --env antmaze --devices 1 2 4 8
  python benchmarks/scaling.py --env antmaze --algo pair --devices 1 2 4 8
  python benchmarks/scaling.py --env stacking --devices 1 2 4 8   # once a stacking preset exists

Each device count runs in its own process (``--worker``) with the run's data axis on
the first D devices (``parallel.num_devices``, ``pair_jax.run.parallel``); the env batch is
``--envs-per-device x D`` (weak scaling: the per-device work stays fixed, the number of
PPO minibatches too, so each minibatch grows with D). A point times the compiled
training call of ``pair_jax.make_trainer`` (PPO iterations, or whole PAIR phases for
``--algo pair``) after one warm-up call, and reports env steps/s, steps/s per device,
compile time, peak memory of device 0, and the scaling efficiency
``steps/s(D) / (D x steps/s(1))``. Prints a table and writes JSON under
``benchmarks/results/``. On a CPU, ``XLA_FLAGS=--xla_force_host_platform_device_count=8``
with ``--scale cpu`` and a small ``--envs-per-device`` checks that the script runs.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))


def point_config(env: str, algo: str, scale: str, devices: int, envs_per_device: int,
                 unroll: int | None, iterations: int | None, minibatches: int | None):
    """The measured config: the preset of ``env`` with the batch of ``devices`` devices."""
    from pair_jax import config, presets

    cfg = config.replace(presets.preset(env, scale), algo=algo)
    num_envs = envs_per_device * devices
    changes = {"ppo.num_envs": num_envs, "parallel.num_devices": devices,
               "run.progress": False, "run.eval_every": 0}
    if unroll:
        changes["ppo.unroll_length"] = unroll
    if iterations:
        changes["run.iterations_per_call"] = iterations
    if minibatches:
        changes["ppo.num_minibatches"] = minibatches
    cfg = config.replace(cfg, **changes)
    if algo != "ppo":
        # the same number of PPO iterations per phase as the preset, and stores and
        # reduction chunks that grow with the batch as the env batch does
        p = cfg.pair
        batch = num_envs * cfg.ppo.unroll_length
        base = presets.preset(env, scale)
        iters = max(1, base.pair.online_steps // (base.ppo.num_envs * base.ppo.unroll_length))
        scale_up = max(1, num_envs // base.ppo.num_envs)
        chunk = p.reduction.chunk * scale_up if p.reduction.chunk else 0
        cfg = config.replace(cfg, **{
            "pair.online_steps": iters * batch,
            "pair.stores.demo_capacity": p.stores.demo_capacity * scale_up,
            "pair.stores.failure_capacity": p.stores.failure_capacity * scale_up,
            "pair.reduction.chunk": chunk})
    return cfg.validate()


def bench_point(env: str, algo: str, scale: str, devices: int, envs_per_device: int,
                unroll: int | None, iterations: int | None, minibatches: int | None,
                repeats: int) -> dict:
    """Times the training call on ``devices`` devices, in this process."""
    import jax
    import numpy as np

    from benchmarks.workers import compile_step
    from pair_jax.run.build import make_trainer

    cfg = point_config(env, algo, scale, devices, envs_per_device, unroll, iterations,
                       minibatches)
    trainer = make_trainer(cfg)
    ts = trainer.program.init()
    step, compile_s = compile_step(trainer.program, ts)
    ts = jax.block_until_ready(step(ts))[0]  # warm-up
    times, steps = [], []
    for _ in range(repeats):
        before = int(ts.env_steps)
        t0 = time.perf_counter()
        ts = jax.block_until_ready(step(ts))[0]
        times.append(time.perf_counter() - t0)
        steps.append(int(ts.env_steps) - before)
    sps = float(np.sum(steps) / np.sum(times))
    stats = jax.devices()[0].memory_stats() or {}
    return {
        "env": env, "algo": algo, "devices": devices, "envs_per_device": envs_per_device,
        "num_envs": cfg.ppo.num_envs, "unroll_length": cfg.ppo.unroll_length,
        "num_minibatches": cfg.ppo.num_minibatches, "num_epochs": cfg.ppo.num_epochs,
        "iterations_per_call": cfg.run.iterations_per_call,
        "env_steps_per_call": float(np.mean(steps)), "median_call_s": float(np.median(times)),
        "steps_per_s": sps, "steps_per_s_per_device": sps / devices, "compile_s": compile_s,
        "peak_bytes_device0": stats.get("peak_bytes_in_use"), "scale": scale,
    }


def efficiency(rows: list[dict]) -> list[dict]:
    """Adds ``scaling_efficiency`` = steps/s(D) / (D x steps/s at the fewest devices)."""
    if not rows:
        return rows
    base = min(rows, key=lambda r: r["devices"])
    per_device = base["steps_per_s"] / base["devices"]
    for r in rows:
        r["speedup"] = r["steps_per_s"] / base["steps_per_s"]
        r["scaling_efficiency"] = r["steps_per_s"] / (r["devices"] * per_device)
    return rows


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="antmaze")
    p.add_argument("--algo", default="ppo", help="ppo, or pair (whole phases)")
    p.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4, 8],
                   help="device counts (those above the visible count are skipped)")
    p.add_argument("--envs-per-device", type=int, default=4096,
                   help="parallel envs per device (the AntMaze GPU preset's 4096 per GPU)")
    p.add_argument("--unroll", type=int, default=None, help="PPO unroll (default: the preset's)")
    p.add_argument("--iterations", type=int, default=None,
                   help="PPO iterations per call (default: the preset's)")
    p.add_argument("--minibatches", type=int, default=None,
                   help="PPO minibatches per epoch (default: the preset's)")
    p.add_argument("--repeats", type=int, default=3, help="timed calls after the warm-up")
    p.add_argument("--scale", default="gpu", choices=("cpu", "gpu"))
    p.add_argument("--in-process", action="store_true",
                   help="every point in this process (peak memory then accumulates)")
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results"),
                   help="directory of the JSON record; '' writes none")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    return p


def _point(args, d: int) -> dict:
    return bench_point(args.env, args.algo, args.scale, d, args.envs_per_device, args.unroll,
                       args.iterations, args.minibatches, args.repeats)


def _worker_argv(args, d: int) -> list[str]:
    argv = ["--worker", "--env", args.env, "--algo", args.algo, "--devices", str(d),
            "--envs-per-device", str(args.envs_per_device), "--repeats", str(args.repeats),
            "--scale", args.scale]
    for flag, value in (("--unroll", args.unroll), ("--iterations", args.iterations),
                        ("--minibatches", args.minibatches)):
        if value:
            argv += [flag, str(value)]
    return argv


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.worker:
        print("RESULT " + json.dumps(_point(args, args.devices[0])))
        return 0
    from workers import parent_process, run_worker, versions, write_record

    if not args.in_process:
        parent_process()  # it counts the devices: no GPU memory taken from the workers
    import jax

    visible = jax.device_count()
    rows, failed = [], 0
    for d in args.devices:
        if d > visible:
            print(f"{d} devices: skipped ({visible} visible)")
            continue
        if args.in_process:
            rows.append(_point(args, d))
        else:
            row = run_worker(__file__, _worker_argv(args, d), f"{d} devices")
            if row is None:
                failed += 1
                continue
            rows.append(row)
        r = rows[-1]
        print(f"{args.env} {args.algo} | {d} devices | {r['num_envs']:>7} envs | "
              f"{r['steps_per_s']:>13,.0f} steps/s | {r['steps_per_s_per_device']:>12,.0f} per "
              f"device | compile {r['compile_s']:.1f}s", flush=True)
    efficiency(rows)
    if rows:
        print("devices | steps/s | speedup | efficiency")
        for r in rows:
            print(f"{r['devices']:>7} | {r['steps_per_s']:>13,.0f} | {r['speedup']:>6.2f}x | "
                  f"{r['scaling_efficiency']:.0%}")
    device = jax.devices()[0]
    record = {
        "benchmark": "scaling", "date": datetime.datetime.now(datetime.UTC).isoformat(),
        "device": device.device_kind, "platform": device.platform, "visible_devices": visible,
        "versions": versions(), "xla_flags": os.environ.get("XLA_FLAGS", ""), "rows": rows,
    }
    if args.out and rows:
        print("wrote " + write_record(record, args.out, f"scaling-{args.env}-{args.algo}"))
    return 1 if failed or not rows else 0


if __name__ == "__main__":
    sys.exit(main())
