"""Throughput: physics-only and end-to-end PPO env steps/s, compile time, peak memory.

Usage (on the GPU machine):
  python benchmarks/throughput.py --env push --num-envs 1024 4096 16384
  pair-jax bench --env push --num-envs 1024 4096 16384        # the same
  python benchmarks/throughput.py --env stacking --env-option n_cubes=6 \
      --env-option variant=arm --num-envs 4096 --unroll 64     # env config overrides

``main(argv)`` is the command (``pair-jax bench`` calls it); ``bench_point`` measures
one point in the calling process.

Each (env, num_envs) point runs in its own process so that its peak GPU memory
(``device.memory_stats()['peak_bytes_in_use']``) is its own. Physics-only steps
the auto-resetting env with uniformly random actions inside one ``lax.scan``;
end-to-end runs the full PPO iteration (rollout, GAE, epochs x minibatches) of
``pair_jax.make_trainer`` (always ``--algo ppo``, with the preset's network: the
token transformer and the curriculum update for stacking). ``--env-option KEY=VALUE``
(repeatable) overrides the env's config as ``TrainConfig.env_options`` does; a
curriculum's number of levels follows the env's. Prints a table and writes JSON under
``benchmarks/results/``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


from benchmarks.workers import (  # noqa: E402  (after ROOT is on the path)
    bench_config,
    compile_step,
    parent_process,
    peak_bytes,
    run_worker,
    timed,
    versions,
    worker_env,
    write_record,
)

__all__ = ["bench_config", "bench_point", "main", "parent_process", "run_worker", "worker_env",
           "write_record"]


def bench_point(env_name: str, num_envs: int, unroll: int, iterations: int, minibatches: int,
                epochs: int, repeats: int, physics_steps: int, scale: str = "gpu",
                hidden: tuple[int, ...] | None = None, env_options: tuple[str, ...] = ()) -> dict:
    """Measures one (env, num_envs) point in this process (config: ``bench_config``)."""
    import jax
    import jax.numpy as jnp

    from pair_jax.run.build import make_trainer

    cfg = bench_config(env_name, num_envs, unroll, iterations, minibatches, epochs, scale,
                       hidden, env_options)
    trainer = make_trainer(cfg)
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
    p_first, p_time, _ = timed(physics_jit, state, jax.random.PRNGKey(1), repeats=repeats)
    physics_sps = num_envs * physics_steps / p_time

    ts = trainer.program.init()
    step, compile_s = compile_step(trainer.program, ts)
    _, e_time, _ = timed(lambda t: step(t)[1], ts, repeats=repeats)
    e2e_sps = num_envs * unroll * iterations / e_time
    return {
        "env": env_name, "num_envs": num_envs, "unroll_length": unroll,
        "iterations_per_call": iterations, "num_minibatches": minibatches, "num_epochs": epochs,
        "batch": num_envs * unroll, "minibatch": num_envs * unroll // minibatches,
        "physics_steps_per_s": physics_sps, "physics_compile_s": p_first - p_time,
        "e2e_steps_per_s": e2e_sps, "e2e_compile_s": compile_s,
        "e2e_over_physics": e2e_sps / physics_sps,
        "peak_gpu_bytes": peak_bytes(),
        "policy_hidden": list(cfg.network.policy_hidden), "scale": scale,
        "network": cfg.network.kind, "env_options": list(env_options),
        "observation_size": trainer.env.observation_size,
        "substeps_per_control_step": getattr(getattr(trainer.env, "config", None), "substeps", None),
        "jnp_dtype": str(jnp.zeros(()).dtype),
    }


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="push")
    p.add_argument("--num-envs", type=int, nargs="+", default=[1024, 4096, 16384])
    p.add_argument("--unroll", type=int, default=16, help="PPO unroll length")
    p.add_argument("--iterations", type=int, default=4, help="PPO iterations per timed call")
    p.add_argument("--minibatches", type=int, default=32)
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--physics-steps", type=int, default=100, help="env steps per physics-only call")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--scale", default="gpu", choices=("cpu", "gpu"),
                   help="preset whose PPO settings are measured (the batch shape is set above)")
    p.add_argument("--hidden", type=int, nargs="+", default=None,
                   help="hidden layer sizes of both networks (default: the preset's)")
    p.add_argument("--env-option", action="append", default=[], metavar="KEY=VALUE",
                   help="env config override, repeatable (e.g. n_cubes=6, variant=arm)")
    p.add_argument("--in-process", action="store_true",
                   help="measure every point in this process (faster start; peak memory is then "
                        "the largest so far, not each point's own)")
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results"),
                   help="directory of the JSON record; '' writes none")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    add_speed_arguments(p)
    return p


def add_speed_arguments(p: argparse.ArgumentParser) -> None:
    """The modes of ``benchmarks/speed.py`` (issue 16); each writes its own JSON record."""
    g = p.add_argument_group("speed modes (benchmarks/speed.py)")
    g.add_argument("--breakdown", action="store_true",
                   help="time rollout / physics / GAE / update loop / iteration, each its own "
                        "jitted program on one state, at each --num-envs")
    g.add_argument("--profile-dir", default=None, metavar="DIR",
                   help="with --breakdown: a jax.profiler trace of one PPO iteration into DIR")
    g.add_argument("--levers", nargs="*", default=None, metavar="NAME",
                   help="the training call with one lever at a time against the default, at "
                        "the first --num-envs (no names: every lever of speed.LEVERS)")
    g.add_argument("--seeds", type=int, nargs="+", default=None, metavar="K",
                   help="steps/s of run.num_seeds = K at a fixed per-seed batch (first --num-envs)")
    g.add_argument("--sweep", action="append", default=None, metavar="FIELD=V1,V2",
                   help="with --seeds: each K also with these run.sweep variants beside the "
                        "seeds (repeatable), and its call's wall-clock over the one without")
    g.add_argument("--point-timeout", type=float, default=None, metavar="S",
                   help="seconds after which one worker (point, lever) is given up")


def _point_args(args, n: int) -> list[str]:
    argv = ["--env", args.env, "--num-envs", str(n), "--unroll", str(args.unroll),
            "--iterations", str(args.iterations), "--minibatches", str(args.minibatches),
            "--epochs", str(args.epochs), "--physics-steps", str(args.physics_steps),
            "--repeats", str(args.repeats), "--scale", args.scale]
    if args.hidden:
        argv += ["--hidden", *map(str, args.hidden)]
    for option in args.env_option:
        argv += ["--env-option", option]
    return argv


def _bench(args, n: int) -> dict:
    return bench_point(args.env, n, args.unroll, args.iterations, args.minibatches, args.epochs,
                       args.repeats, args.physics_steps, args.scale,
                       tuple(args.hidden) if args.hidden else None, tuple(args.env_option))


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """The benchmark command; returns the exit status (1 if any point failed)."""
    args = build_parser(prog).parse_args(argv)
    if not args.worker:
        parent_process()
    if not args.worker:  # a wrong option fails here, not in every worker
        from pair_jax import config

        try:
            bench_config(args.env, args.num_envs[0], args.unroll, args.iterations,
                         args.minibatches, args.epochs, args.scale,
                         tuple(args.hidden) if args.hidden else None, tuple(args.env_option))
        except config.ConfigError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2

    if args.worker:
        print("RESULT " + json.dumps(_bench(args, args.num_envs[0])))
        return 0
    if args.breakdown or args.levers is not None or args.seeds or args.profile_dir:
        from benchmarks import speed

        return speed.main(args)

    import jax

    rows, failed = [], 0
    for n in args.num_envs:
        if args.in_process:
            rows.append(_bench(args, n))
        else:
            row = run_worker(__file__, ["--worker", *_point_args(args, n)], f"num_envs={n}")
            if row is None:
                failed += 1
                continue
            rows.append(row)
        r = rows[-1]
        label = " ".join([args.env, *args.env_option])
        print(f"{label:>8} {n:>7} envs | physics {r['physics_steps_per_s']:>12,.0f} steps/s | "
              f"e2e PPO {r['e2e_steps_per_s']:>12,.0f} steps/s ({r['e2e_over_physics']:.0%}) | "
              f"compile {r['e2e_compile_s']:.1f}s | peak {(r['peak_gpu_bytes'] or 0) / 2**30:.2f} GiB",
              flush=True)
    device = jax.devices()[0]
    record = {
        "benchmark": "throughput", "date": datetime.datetime.now(datetime.timezone.utc).isoformat(),
        "device": device.device_kind, "platform": device.platform, "versions": versions(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""), "env_options": args.env_option, "rows": rows,
    }
    if args.out and rows:
        options = "".join(f"-{o.replace('=', '')}" for o in args.env_option)
        print("wrote " + write_record(record, args.out, f"throughput-{args.env}{options}"))
    return 1 if failed or not rows else 0


if __name__ == "__main__":
    sys.exit(main())
