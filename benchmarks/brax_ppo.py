"""brax's own PPO trainer on our env, side by side with ours, at the same PPO work.

Usage (on the GPU machine):
  python benchmarks/brax_ppo.py --env antmaze --num-envs 4096 --unroll 64 --iterations 6

Both trainers collect ``num_envs x unroll`` transitions per iteration and run
``epochs x minibatches`` Adam steps on it with 256-256 MLPs; brax's steps/s is its
own ``training/sps`` (compile excluded), ours is timed the same way (steady calls
after compilation). Our envs are passed to ``brax.training.agents.ppo.train``
unchanged, which also shows that they satisfy brax's ``Env`` interface. Writes
JSON under ``benchmarks/results/``.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import json
import os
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


def run_brax(env, num_envs, unroll, iterations, minibatches, epochs, hidden):
    _shim_removed_jax_apis()
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as ppo

    sps = []

    def progress(step, metrics):
        if "training/sps" in metrics:
            sps.append(float(metrics["training/sps"]))

    batch_envs = num_envs // minibatches  # brax: batch_size x num_minibatches trajectories
    per_iter = num_envs * unroll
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
        num_eval_envs=128,
        progress_fn=progress,
        network_factory=functools.partial(
            ppo_networks.make_ppo_networks,
            policy_hidden_layer_sizes=hidden, value_hidden_layer_sizes=hidden,
        ),
    )
    steady = sps[1:] or sps
    return sorted(steady)[len(steady) // 2] if steady else float("nan")


def run_ours(env_name, num_envs, unroll, iterations, minibatches, epochs, hidden):
    import jax

    from pair_jax import config
    from pair_jax.train import Trainer

    cfg = config.replace(config.preset(env_name, "gpu"), **{
        "ppo.num_envs": num_envs, "ppo.unroll_length": unroll, "ppo.num_minibatches": minibatches,
        "ppo.num_epochs": epochs, "run.iterations_per_call": 1,
        "network.policy_hidden": hidden, "network.value_hidden": hidden,
    })
    trainer = Trainer(cfg)
    ts = trainer.init(jax.random.PRNGKey(0))
    ts, _ = jax.block_until_ready(trainer.train_call(ts))  # compile
    times = []
    for _ in range(iterations):
        t0 = time.perf_counter()
        ts, m = jax.block_until_ready(trainer.train_call(ts))
        times.append(time.perf_counter() - t0)
    times.sort()
    return num_envs * unroll / times[len(times) // 2]


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="antmaze")
    p.add_argument("--num-envs", type=int, default=4096)
    p.add_argument("--unroll", type=int, default=64)
    p.add_argument("--iterations", type=int, default=5)
    p.add_argument("--minibatches", type=int, default=32)
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results"))
    args = p.parse_args(argv)

    import jax

    import envs_mjx

    hidden = tuple(args.hidden)
    ours = run_ours(args.env, args.num_envs, args.unroll, args.iterations, args.minibatches,
                    args.epochs, hidden)
    print(f"ours: {ours:,.0f} env steps/s", flush=True)
    brax = run_brax(envs_mjx.make(args.env), args.num_envs, args.unroll, args.iterations,
                    args.minibatches, args.epochs, hidden)
    print(f"brax: {brax:,.0f} env steps/s", flush=True)
    device = jax.devices()[0]
    record = {
        "benchmark": "brax_ppo_vs_ours", "date": datetime.datetime.now(datetime.timezone.utc).isoformat(),
        "device": device.device_kind, "env": args.env, "num_envs": args.num_envs,
        "unroll_length": args.unroll, "num_minibatches": args.minibatches, "num_epochs": args.epochs,
        "hidden": list(hidden), "ours_steps_per_s": ours, "brax_steps_per_s": brax,
        "ours_over_brax": ours / brax, "peak_gpu_bytes": (device.memory_stats() or {}).get("peak_bytes_in_use"),
    }
    os.makedirs(args.out, exist_ok=True)
    name = f"brax-ppo-{args.env}-{device.device_kind.replace(' ', '_')}-{record['date'][:10]}.json"
    with open(os.path.join(args.out, name), "w") as f:
        json.dump(record, f, indent=2)
    print(f"wrote {os.path.join(args.out, name)}")


if __name__ == "__main__":
    main()
