"""brax's own PPO trainer on our env, side by side with ours, at the same PPO work.

Usage (on the GPU machine):
  python benchmarks/brax_ppo.py --env antmaze --num-envs 4096 --unroll 64 --iterations 4

Both trainers collect ``num_envs x unroll`` transitions per iteration and run
``epochs x minibatches`` Adam steps on it with 256-256 MLPs; brax's steps/s is its
own ``training/sps`` of its steady epochs (one iteration per epoch, the first, which
compiles, left out; evaluation off, so the run is bounded by ``--iterations``), ours
the median of steady calls after an AOT compile timed apart. Our trainer's env
object is passed to ``brax.training.agents.ppo.train`` unchanged, which also shows
that it satisfies brax's ``Env`` interface. Writes one JSON record under
``benchmarks/results/`` (written after ours already, so a cut-off brax run keeps it).
"""

from __future__ import annotations

import argparse
import datetime
import functools
import os
import statistics
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def _shim_removed_jax_apis() -> None:
    """brax 0.14.2's PPO still calls ``jax.device_put_replicated``, removed in jax 0.10.

    Replicating = stacking one copy per device on a leading axis, which ``pmap``
    (what brax feeds these arrays to) accepts as is.
    """
    import jax
    import jax.numpy as jnp

    try:
        jax.device_put_replicated  # noqa: B018
    except AttributeError:
        jax.device_put_replicated = lambda x, devices: jax.tree_util.tree_map(
            lambda a: jnp.stack([a] * len(devices)), x
        )


def run_brax(env, num_envs, unroll, iterations, minibatches, epochs, hidden,
             num_eval_envs: int = 16) -> dict:
    """brax's PPO for ``iterations`` iterations, one per brax "epoch" (``num_evals =
    iterations + 1``, evaluation off), so that its first epoch carries the compile and
    the others are steady. Returns its median steady ``training/sps`` and the first
    epoch's seconds (compile + one iteration)."""
    _shim_removed_jax_apis()
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as ppo

    sps, walltimes = [], []

    def progress(step, metrics):
        if "training/sps" in metrics:
            sps.append(float(metrics["training/sps"]))
            walltimes.append(float(metrics["training/walltime"]))

    batch_envs = num_envs // minibatches  # brax: batch_size x num_minibatches trajectories
    per_iter = num_envs * unroll
    t0 = time.perf_counter()
    ppo.train(
        environment=env,
        num_timesteps=per_iter * iterations,
        num_envs=num_envs,
        episode_length=env.episode_length,
        unroll_length=unroll,
        batch_size=batch_envs,
        num_minibatches=minibatches,
        num_updates_per_batch=epochs,
        learning_rate=2.5e-4,
        entropy_cost=0.01,
        discounting=0.99,
        normalize_observations=True,
        max_grad_norm=0.5,
        num_evals=iterations + 1,
        num_eval_envs=num_eval_envs,
        run_evals=False,
        progress_fn=progress,
        network_factory=functools.partial(
            ppo_networks.make_ppo_networks,
            policy_hidden_layer_sizes=hidden, value_hidden_layer_sizes=hidden,
        ),
    )
    steady = sps[1:] or sps
    return {
        "steps_per_s": statistics.median(steady) if steady else float("nan"),
        "first_epoch_s": walltimes[0] if walltimes else float("nan"),
        "epochs": len(sps), "wall_s": time.perf_counter() - t0,
    }


def ours_config(env_name, num_envs, unroll, minibatches, epochs, hidden, scale="gpu"):
    """Our PPO at brax's settings (one iteration per call)."""
    from pair_jax import config, presets

    return config.replace(presets.preset(env_name, scale), **{
        "algo": "ppo", "ppo.num_envs": num_envs, "ppo.unroll_length": unroll,
        "ppo.num_minibatches": minibatches, "ppo.num_epochs": epochs,
        "run.iterations_per_call": 1, "run.progress": False,
        "network.policy_hidden": tuple(hidden), "network.value_hidden": tuple(hidden),
    }).validate()


def run_ours(cfg, iterations) -> tuple[dict, object]:
    """Our steady env steps/s (compile timed apart: AOT) and the trainer (whose env
    brax then trains on)."""
    import jax

    from benchmarks.workers import compile_step
    from pair_jax.run.build import make_trainer

    trainer = make_trainer(cfg)
    ts = trainer.program.init()
    step, compile_s = compile_step(trainer.program, ts)
    ts = jax.block_until_ready(step(ts))[0]  # warm-up
    times = []
    for _ in range(max(iterations, 1)):
        t0 = time.perf_counter()
        ts = jax.block_until_ready(step(ts))[0]
        times.append(time.perf_counter() - t0)
    per_iter = cfg.ppo.num_envs * cfg.ppo.unroll_length
    return {"steps_per_s": per_iter / statistics.median(times), "compile_s": compile_s}, trainer


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="antmaze")
    p.add_argument("--num-envs", type=int, default=4096)
    p.add_argument("--unroll", type=int, default=64)
    p.add_argument("--iterations", type=int, default=4,
                   help="timed iterations of each trainer (brax: the first one compiles too)")
    p.add_argument("--minibatches", type=int, default=32)
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--scale", default="gpu", choices=("cpu", "gpu"),
                   help="preset of our trainer's other PPO settings")
    p.add_argument("--num-eval-envs", type=int, default=16,
                   help="brax's evaluator envs (built, not run: evaluation is off)")
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results"))
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    import jax

    from benchmarks.workers import versions, write_record

    hidden = tuple(args.hidden)
    cfg = ours_config(args.env, args.num_envs, args.unroll, args.minibatches, args.epochs, hidden,
                      args.scale)
    device = jax.devices()[0]
    record = {
        "benchmark": "brax_ppo_vs_ours", "date": datetime.datetime.now(datetime.timezone.utc).isoformat(),
        "device": device.device_kind, "platform": device.platform, "versions": versions(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""), "env": args.env, "num_envs": args.num_envs,
        "unroll_length": args.unroll, "num_minibatches": args.minibatches, "num_epochs": args.epochs,
        "hidden": list(hidden), "iterations": args.iterations, "rows": [],
        "ours_steps_per_s": None, "brax_steps_per_s": None, "ours_over_brax": None,
    }

    def save():
        record["peak_gpu_bytes"] = (device.memory_stats() or {}).get("peak_bytes_in_use")
        if args.out:
            return write_record(record, args.out, f"brax-ppo-{args.env}")
        return None

    ours, trainer = run_ours(cfg, args.iterations)
    record.update({"ours_steps_per_s": ours["steps_per_s"], "ours_compile_s": ours["compile_s"]})
    record["rows"].append({"trainer": "ours", **ours})
    save()  # ours is kept even if brax's run is cut off
    print(f"ours: {ours['steps_per_s']:,.0f} env steps/s (compile {ours['compile_s']:.1f} s)",
          flush=True)
    brax = run_brax(trainer.env, args.num_envs, args.unroll, args.iterations, args.minibatches,
                    args.epochs, hidden, args.num_eval_envs)
    record.update({"brax_steps_per_s": brax["steps_per_s"],
                   "brax_first_epoch_s": brax["first_epoch_s"],
                   "ours_over_brax": ours["steps_per_s"] / brax["steps_per_s"]})
    record["rows"].append({"trainer": "brax", **brax})
    print(f"brax: {brax['steps_per_s']:,.0f} env steps/s (first epoch, with its compile, "
          f"{brax['first_epoch_s']:.1f} s); ours / brax = {record['ours_over_brax']:.2f}",
          flush=True)
    path = save()
    if path:
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
