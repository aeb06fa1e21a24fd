"""Where a PAIR phase's time goes: online / relabel / CEM search / reduction rollouts / BC.

Usage (on the GPU machine):
  python benchmarks/phase_split.py --env antmaze            # the GPU preset's phase
  python benchmarks/phase_split.py --env push --reduction   # Push with task reduction on

Each part is its own jitted program on the same ``PhaseState`` (the state after one
whole phase, so that the failure buffer and the dataset are full), compiled apart
(AOT ``lower().compile()``), then the median of ``--repeats`` steady calls:

- ``online``: one online PPO iteration (``PhaseTrainer.iteration``: collect with episode
  routing, GAE, the update), times the phase's ``online_iterations``;
- ``relabel``: hindsight relabeling of the failure buffer into the dataset;
- ``cem_search``: the sub-goal search of every reducible failure (``search_subgoal``,
  in the preset's chunks, chunks without a task skipped as ``reduce_failures`` does);
- ``reduction_rollouts``: the two-segment executions from those sub-goals;
- ``bc``: the offline step on the dataset (advantage-weighted BC).

The whole phase (``train_call``) is timed once more on its own, and its samples/s
(online plus reduction env steps over the phase's seconds) is set beside PPO's
(the online iteration's). Prints a table and writes JSON under ``benchmarks/results/``.
"""

from __future__ import annotations

import argparse
import datetime
import os
import statistics
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

PARTS = ("online", "relabel", "cem_search", "reduction_rollouts", "bc")


def phase_config(env: str, scale: str, algo: str = "pair", reduction: bool | None = None,
                 changes: dict | None = None):
    """The ``scale`` preset of ``env`` run as ``algo``; ``reduction`` forces task reduction
    on or off (None: the preset's); ``changes``: further dotted config fields."""
    from pair_jax import config

    cfg = config.replace(config.preset(env, scale), algo=algo, **{"run.progress": False})
    extra = dict(changes or {})
    if reduction is not None:
        extra["pair.reduction.enabled"] = reduction
    return (config.replace(cfg, **extra) if extra else cfg).validate()


def _chunks(failures, chunk: int):
    cap = failures.capacity
    chunk = chunk or cap
    return cap // chunk, lambda x: x.reshape((cap // chunk, chunk) + x.shape[1:])


def search_all(trainer, ps, rng):
    """The CEM sub-goal of every failure slot ``[F, G]`` and its score ``[F]`` (zeros where
    no reducible task), chunked and keyed as ``phase.reduce_failures``."""
    import jax
    import jax.numpy as jnp

    from pair_jax import phase, reduction

    cfg, env = trainer.cfg.pair.reduction, trainer.env
    failures = ps.failures
    tasks = phase.reducible(failures, cfg.min_level)
    value_fn = trainer.value_fn(ps.params)
    n, chunked = _chunks(failures, cfg.chunk)

    def run(args):
        start, goal, valid, key = args

        def one(snapshot, g, k):
            return reduction.search_subgoal(env, value_fn, env.restore(snapshot, g), g, k, cfg)

        k_search, _ = jax.random.split(key)  # the keys reduction.reduce_tasks uses
        sub, score = jax.vmap(one)(start, goal, jax.random.split(k_search, goal.shape[0]))
        return sub, jnp.where(valid, score, 0.0)

    def skip_or_run(args):
        shapes = jax.eval_shape(run, args)
        empty = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
        return jax.lax.cond(args[2].any(), run, lambda _: empty, args)

    xs = jax.tree.map(chunked, (failures.data.start, failures.data.goal, tasks))
    out = jax.lax.map(skip_or_run, (*xs, jax.random.split(rng, n)))
    return jax.tree.map(lambda x: x.reshape((failures.capacity,) + x.shape[2:]), out)


def execute_all(trainer, ps, subgoals, rng):
    """The two-segment execution of every reducible failure toward ``subgoals [F, G]``:
    ``ReductionResult [F]``, chunked and keyed as ``phase.reduce_failures`` (so with
    ``search_all``'s sub-goals and the same ``rng`` it gives the same results)."""
    import jax
    import jax.numpy as jnp

    from pair_jax import phase, reduction

    cfg, env = trainer.cfg.pair.reduction, trainer.env
    failures = ps.failures
    horizon = cfg.horizon or env.episode_length
    tasks = phase.reducible(failures, cfg.min_level)
    act_fn = trainer.act_fn(ps.params)
    n, chunked = _chunks(failures, cfg.chunk)

    def run(args):
        start, goal, sub, valid, key = args
        _, k_exec = jax.random.split(key)  # the keys reduction.reduce_tasks uses
        res = jax.vmap(lambda s, b, g, k: reduction.execute_reduction(
            env, act_fn, s, b, g, k, horizon))(start, sub, goal,
                                               jax.random.split(k_exec, goal.shape[0]))
        return res.replace(success=res.success & valid,
                           env_steps=jnp.where(valid, res.env_steps, 0))

    def skip_or_run(args):
        shapes = jax.eval_shape(run, args)
        empty = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
        return jax.lax.cond(args[3].any(), run, lambda _: empty, args)

    xs = jax.tree.map(chunked, (failures.data.start, failures.data.goal, subgoals, tasks))
    out = jax.lax.map(skip_or_run, (*xs, jax.random.split(rng, n)))
    return jax.tree.map(lambda x: x.reshape((failures.capacity,) + x.shape[2:]), out)


def _timed(fn, args: tuple, repeats: int):
    """(compile s, median steady s, output) of ``jax.jit(fn)(*args)``."""
    import jax

    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(*args))  # warm-up, excluded
    times = []
    for _ in range(max(repeats, 1)):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return compile_s, statistics.median(times), out


def phase_split(cfg, repeats: int = 2, phase_repeats: int = 1) -> dict:
    """The split of one phase of ``cfg`` (see the module docstring) as a JSON row."""
    import jax
    import jax.numpy as jnp

    from pair_jax import relabel
    from pair_jax.episodes import store_add
    from pair_jax.train import Trainer

    trainer = Trainer(cfg)
    algo = trainer.algo
    ps = trainer.init(jax.random.PRNGKey(0))
    # the whole phase: compiled apart, then timed (its state feeds the parts)
    t0 = time.perf_counter()
    whole = trainer.train_call.lower(ps).compile()
    phase_compile = time.perf_counter() - t0
    times = []
    for _ in range(max(phase_repeats, 1)):
        t0 = time.perf_counter()
        new, metrics = jax.block_until_ready(whole(ps))
        times.append(time.perf_counter() - t0)
    phase_s = statistics.median(times)
    ps = new
    metrics = jax.device_get(metrics)
    n_online = trainer.online_iterations
    online_steps = n_online * trainer.steps_per_iteration
    reduction_steps = int(metrics.get("reduction/env_steps", 0))
    parts: dict[str, dict] = {}
    key = jax.random.PRNGKey(1)

    c, s, _ = _timed(lambda p: trainer.iteration(p)[0], (ps,), repeats)
    parts["online"] = {"seconds": s * n_online, "seconds_per_iteration": s, "compile_s": c,
                       "iterations": n_online, "env_steps": online_steps}
    if algo.relabel:
        strategy = cfg.pair.relabel.strategy

        def relabel_fn(p, k):
            episodes, keep = relabel.relabel_episodes(trainer.env, p.failures.data, k, strategy,
                                                      p.failures.valid)
            return store_add(p.demos, episodes, keep)

        c, s, _ = _timed(relabel_fn, (ps, key), repeats)
        parts["relabel"] = {"seconds": s, "compile_s": c}
    if algo.reduction and cfg.pair.reduction.enabled:
        c, s, (subgoals, _) = _timed(lambda p, k: search_all(trainer, p, k), (ps, key), repeats)
        parts["cem_search"] = {"seconds": s, "compile_s": c}
        c, s, res = _timed(lambda p, b, k: execute_all(trainer, p, b, k), (ps, subgoals, key),
                           repeats)
        parts["reduction_rollouts"] = {"seconds": s, "compile_s": c,
                                       "env_steps": int(jnp.sum(res.env_steps))}
    if algo.offline_bc:
        c, s, _ = _timed(lambda p, d, k: trainer.offline_step(p, d, k)[0].params,
                         (ps, ps.demos, key), repeats)
        parts["bc"] = {"seconds": s, "compile_s": c}
    total = sum(p["seconds"] for p in parts.values())
    for p in parts.values():
        p["share"] = p["seconds"] / total
    ppo_sps = trainer.steps_per_iteration / parts["online"]["seconds_per_iteration"]
    phase_sps = (online_steps + reduction_steps) / phase_s
    p = cfg.ppo
    return {
        "env": cfg.env, "algo": cfg.algo, "num_envs": p.num_envs, "unroll_length": p.unroll_length,
        "num_epochs": p.num_epochs, "num_minibatches": p.num_minibatches,
        "online_iterations": n_online, "reduction_enabled": bool(cfg.pair.reduction.enabled),
        "reduction_chunk": cfg.pair.reduction.chunk,
        "cem_population": cfg.pair.reduction.cem.population,
        "cem_iterations": cfg.pair.reduction.cem.iterations,
        "failure_capacity": cfg.pair.stores.failure_capacity,
        "demo_capacity": cfg.pair.stores.demo_capacity,
        "failures": int(metrics.get("data/failures", 0)),
        "reduction_tasks": int(metrics.get("reduction/tasks", 0)),
        "dataset_transitions": int(metrics.get("data/transitions", 0)),
        "bc_steps": int(metrics.get("bc/steps", 0)),
        "parts": parts, "parts_seconds": total,
        "phase_seconds": phase_s, "phase_compile_s": phase_compile,
        "phase_env_steps": online_steps + reduction_steps, "reduction_env_steps": reduction_steps,
        "phase_samples_per_s": phase_sps, "ppo_samples_per_s": ppo_sps,
        "phase_over_ppo": phase_sps / ppo_sps,
        "cem_share": parts.get("cem_search", {}).get("share", 0.0),
        "peak_gpu_bytes": (jax.devices()[0].memory_stats() or {}).get("peak_bytes_in_use"),
    }


def print_row(row: dict) -> None:
    print(f"{row['env']} {row['algo']}: phase {row['phase_seconds']:.2f} s "
          f"(compile {row['phase_compile_s']:.1f} s), {row['phase_samples_per_s']:,.0f} samples/s"
          f" = {row['phase_over_ppo']:.0%} of PPO's {row['ppo_samples_per_s']:,.0f}", flush=True)
    for name in PARTS:
        part = row["parts"].get(name)
        if part is None:
            print(f"  {name:>18}: off", flush=True)
            continue
        print(f"  {name:>18}: {part['seconds']:9.3f} s  {part['share']:6.1%}  compile "
              f"{part['compile_s']:5.1f} s", flush=True)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="antmaze")
    p.add_argument("--scale", default="gpu", choices=("cpu", "gpu"))
    p.add_argument("--algo", default="pair")
    p.add_argument("--reduction", action=argparse.BooleanOptionalAction, default=None,
                   help="force task reduction on / off (default: the preset's)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="a config override, repeatable (e.g. ppo.num_envs=256); values are "
                        "read as Python literals where they parse")
    p.add_argument("--repeats", type=int, default=2, help="timed calls of each part")
    p.add_argument("--phase-repeats", type=int, default=1, help="timed calls of the whole phase")
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results"),
                   help="directory of the JSON record; '' writes none")
    return p


def _overrides(items: list[str]) -> dict:
    import ast

    out = {}
    for item in items:
        field, _, value = item.partition("=")
        try:
            out[field] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[field] = value
    return out


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import jax

    from benchmarks.throughput import _versions, write_record
    from pair_jax import config

    try:
        cfg = phase_config(args.env, args.scale, args.algo, args.reduction, _overrides(args.set))
    except config.ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    row = phase_split(cfg, args.repeats, args.phase_repeats)
    print_row(row)
    device = jax.devices()[0]
    record = {
        "benchmark": "phase_split", "date": datetime.datetime.now(datetime.timezone.utc).isoformat(),
        "device": device.device_kind, "platform": device.platform, "versions": _versions(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""), "scale": args.scale,
        "overrides": args.set, "rows": [row],
    }
    if args.out:
        print("wrote " + write_record(record, args.out, f"phase-split-{args.env}"), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
