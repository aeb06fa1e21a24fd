"""Throughput: physics-only and end-to-end PPO env steps/s, compile time, peak memory.

Usage (on the GPU machine):
  python benchmarks/throughput.py --env push --num-envs 1024 4096 16384

Each (env, num_envs) point runs in its own process so that its peak GPU memory
(``device.memory_stats()['peak_bytes_in_use']``) is its own. Physics-only steps
the auto-resetting env with uniformly random actions inside one ``lax.scan``;
end-to-end runs the full PPO iteration (rollout, GAE, epochs x minibatches) of
``pair_jax.train.Trainer``. Prints a table and writes JSON under
``benchmarks/results/``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def _versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {}
    for pkg in ["jax", "jaxlib", "mujoco", "mujoco-mjx", "brax", "flax", "optax"]:
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = "missing"
    out["python"] = sys.version.split()[0]
    return out


def _peak_bytes() -> int | None:
    import jax

    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def _timed(fn, *args, repeats: int):
    """(first-call seconds, median steady seconds, result)."""
    import jax

    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    times.sort()
    return first, times[len(times) // 2], out


def bench_point(env_name: str, num_envs: int, unroll: int, iterations: int, minibatches: int,
                epochs: int, repeats: int, physics_steps: int) -> dict:
    """Measures one (env, num_envs) point in this process."""
    import jax
    import jax.numpy as jnp

    from pair_jax import config
    from pair_jax.train import Trainer

    cfg = config.preset(env_name, "gpu")
    cfg = config.replace(cfg, **{
        "ppo.num_envs": num_envs, "ppo.unroll_length": unroll,
        "ppo.num_minibatches": minibatches, "ppo.num_epochs": epochs,
        "run.iterations_per_call": iterations, "run.progress": False,
    })
    trainer = Trainer(cfg)
    env = trainer.auto_env
    act = env.action_size

    # physics only: random actions, auto-reset, one scan
    def physics(state, rng):
        def body(s, k):
            return jax.vmap(env.step)(s, jax.random.uniform(k, (num_envs, act), minval=-1, maxval=1)), None
        s, _ = jax.lax.scan(body, state, jax.random.split(rng, physics_steps))
        return s

    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), num_envs))
    physics_jit = jax.jit(physics)
    p_first, p_time, _ = _timed(physics_jit, state, jax.random.PRNGKey(1), repeats=repeats)
    physics_sps = num_envs * physics_steps / p_time

    ts = trainer.init(jax.random.PRNGKey(0))
    t0 = time.perf_counter()
    lowered = trainer.train_call.lower(ts)
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t0
    _, e_time, _ = _timed(lambda t: compiled(t)[1], ts, repeats=repeats)
    e2e_sps = num_envs * unroll * iterations / e_time
    return {
        "env": env_name, "num_envs": num_envs, "unroll_length": unroll,
        "iterations_per_call": iterations, "num_minibatches": minibatches, "num_epochs": epochs,
        "batch": num_envs * unroll, "minibatch": num_envs * unroll // minibatches,
        "physics_steps_per_s": physics_sps, "physics_compile_s": p_first - p_time,
        "e2e_steps_per_s": e2e_sps, "e2e_compile_s": compile_s,
        "e2e_over_physics": e2e_sps / physics_sps,
        "peak_gpu_bytes": _peak_bytes(),
        "policy_hidden": list(cfg.network.policy_hidden),
        "substeps_per_control_step": getattr(getattr(trainer.env, "config", None), "substeps", None),
        "jnp_dtype": str(jnp.zeros(()).dtype),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="push")
    p.add_argument("--num-envs", type=int, nargs="+", default=[1024, 4096, 16384])
    p.add_argument("--unroll", type=int, default=16, help="PPO unroll length")
    p.add_argument("--iterations", type=int, default=4, help="PPO iterations per timed call")
    p.add_argument("--minibatches", type=int, default=32)
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--physics-steps", type=int, default=100, help="env steps per physics-only call")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results"))
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()

    if args.worker:
        res = bench_point(args.env, args.num_envs[0], args.unroll, args.iterations,
                          args.minibatches, args.epochs, args.repeats, args.physics_steps)
        print("RESULT " + json.dumps(res))
        return

    import jax

    rows = []
    for n in args.num_envs:
        cmd = [sys.executable, os.path.abspath(__file__), "--worker", "--env", args.env,
               "--num-envs", str(n), "--unroll", str(args.unroll), "--iterations", str(args.iterations),
               "--minibatches", str(args.minibatches), "--epochs", str(args.epochs),
               "--physics-steps", str(args.physics_steps), "--repeats", str(args.repeats)]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        lines = [l for l in proc.stdout.splitlines() if l.startswith("RESULT ")]
        if proc.returncode or not lines:
            print(f"num_envs={n} failed:\n{proc.stderr[-3000:]}", file=sys.stderr)
            continue
        rows.append(json.loads(lines[-1][len("RESULT "):]))
        r = rows[-1]
        print(f"{args.env:>8} {n:>7} envs | physics {r['physics_steps_per_s']:>12,.0f} steps/s | "
              f"e2e PPO {r['e2e_steps_per_s']:>12,.0f} steps/s ({r['e2e_over_physics']:.0%}) | "
              f"compile {r['e2e_compile_s']:.1f}s | peak {(r['peak_gpu_bytes'] or 0) / 2**30:.2f} GiB",
              flush=True)
    device = jax.devices()[0]
    record = {
        "benchmark": "throughput", "date": datetime.datetime.now(datetime.timezone.utc).isoformat(),
        "device": device.device_kind, "platform": device.platform, "versions": _versions(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""), "rows": rows,
    }
    os.makedirs(args.out, exist_ok=True)
    name = f"throughput-{args.env}-{device.device_kind.replace(' ', '_')}-{record['date'][:10]}.json"
    with open(os.path.join(args.out, name), "w") as f:
        json.dump(record, f, indent=2)
    print(f"wrote {os.path.join(args.out, name)}")


if __name__ == "__main__":
    main()
