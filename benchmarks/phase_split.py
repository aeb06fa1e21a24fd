"""Where a PAIR phase's time goes: online / relabel / CEM search / reduction rollouts / BC.

Usage (on the GPU machine):
  python benchmarks/phase_split.py --env antmaze            # the GPU preset's phase
  python benchmarks/phase_split.py --env push --reduction   # Push with task reduction on
  python benchmarks/phase_split.py --from experiments/results/antmaze-fig7/ckpt/pair.seed1.pair
      # a late phase: the run's config, networks, optimisers and curriculum from its
      # portable file (fresh env tasks), so the dataset is as large as that run's

Each part is its own jitted program, compiled apart (AOT ``lower().compile()``):

- ``online``: the online phase (``PhaseTrainer.online_phase``: ``online_iterations`` x
  collect with episode routing, GAE, the update), run once from a fresh state; its end
  state (failure buffer and dataset full) feeds every other part, each timed as the
  median of ``--repeats`` calls after a warm-up;
- ``relabel``: hindsight relabeling of the failure buffer into the dataset;
- ``cem_search``: the sub-goal search of every reducible failure (``search_subgoal``,
  in the preset's chunks, chunks without a task skipped as ``reduce_failures`` does);
- ``reduction_rollouts``: the two-segment executions from those sub-goals;
- ``bc``: the offline step on the dataset those made (advantage-weighted BC); with
  ``--bc-epochs N`` timed with N epochs and scaled to the config's.

With ``--whole-phase`` (default) the whole phase (``trainer.program``'s step) is timed once more on
its own from the fresh state; its samples/s (online plus reduction env steps over the
phase's seconds, or over the parts' sum without it) is set beside PPO's (the online
phase's). Prints a table and writes JSON under ``benchmarks/results/``.
"""

from __future__ import annotations

import argparse
import datetime
import os
import sys
import time
from typing import Any

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

PARTS = ("online", "relabel", "cem_search", "reduction_rollouts", "bc")


def phase_config(env: str, scale: str, algo: str = "pair", reduction: bool | None = None,
                 changes: dict | None = None):
    """The ``scale`` preset of ``env`` run as ``algo``; ``reduction`` forces task reduction
    on or off (None: the preset's); ``changes``: further dotted config fields."""
    from pair_jax import config, presets

    cfg = config.replace(presets.preset(env, scale), algo=algo, **{"run.progress": False})
    extra = dict(changes or {})
    if reduction is not None:
        extra["pair.reduction.enabled"] = reduction
    return (config.replace(cfg, **extra) if extra else cfg).validate()


def from_portable(path: str, changes: dict | None = None):
    """``(cfg, ps0)`` of a one-lane portable file: its config (``changes`` applied) and
    the state a resume from it starts with (``portable.resume_state``: fresh env tasks);
    ``ConfigError`` for a file of several lanes (seeds or sweep variants)."""
    from pair_jax import config
    from pair_jax.run.build import make_trainer
    from pair_jax.run.ckpt import portable

    header, leaves = portable.load(path)
    cfg = config.replace(config.TrainConfig.from_dict(header["config"]),
                         **{"run.progress": False, "run.resume_from": "", "run.init_from": "",
                            **(changes or {})}).validate()
    if cfg.run.num_seeds > 1 or cfg.run.sweep:
        raise config.ConfigError(f"--from: {path} holds several lanes (run.num_seeds "
                                 f"{cfg.run.num_seeds}, run.sweep {cfg.run.sweep!r}); "
                                 "time a one-lane file (a seeds-apart program's "
                                 "<run>.seed<k>.pair, or pair-jax export --variant V of a "
                                 "one-seed sweep)")
    return cfg, portable.resume_state(make_trainer(cfg), path, header, leaves)


def _chunks(failures, chunk: int):
    cap = failures.capacity
    chunk = chunk or cap
    return cap // chunk, lambda x: x.reshape((cap // chunk, chunk) + x.shape[1:])


def search_all(trainer, ps, rng):
    """The CEM sub-goal of every failure slot ``[F, G]`` and its score ``[F]`` (zeros where
    no reducible task), chunked and keyed as ``blocks.augment.reduce_failures``."""
    import jax
    import jax.numpy as jnp

    from pair_jax.blocks import augment
    from pair_jax.blocks import reduction

    cfg, env = trainer.cfg.pair.reduction, trainer.env
    failures = ps.failures
    tasks = augment.reducible(env, failures, cfg.min_level)
    value_fn = trainer.value_fn(ps.params)
    n, chunked = _chunks(failures, cfg.chunk)

    def run(args):
        start, goal, valid, key = args

        def one(snapshot, g, k):
            return reduction.search_subgoal(env, value_fn, env.restore(snapshot, g), g, k, cfg,
                                            trainer.hp)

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
    ``ReductionResult [F]``, chunked and keyed as ``blocks.augment.reduce_failures`` (so with
    ``search_all``'s sub-goals and the same ``rng`` it gives the same results)."""
    import jax
    import jax.numpy as jnp

    from pair_jax.blocks import augment
    from pair_jax.blocks import reduction

    cfg, env = trainer.cfg.pair.reduction, trainer.env
    failures = ps.failures
    horizon = cfg.horizon or env.episode_length
    tasks = augment.reducible(env, failures, cfg.min_level)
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
    """speed's ``timed_part``: (compile s, median steady s, output); ``repeats`` 0 times
    the first call after the compilation."""
    from benchmarks.speed import timed_part

    return timed_part(fn, args, repeats)


def phase_split(cfg, repeats: int = 2, whole_phase: bool = True,
                bc_epochs: int | None = None, start: Any = None) -> dict:
    """The split of one phase of ``cfg`` (see the module docstring) as a JSON row.

    ``whole_phase``: also compile and time the whole phase (``trainer.program``'s step) once;
    ``bc_epochs``: time the offline step with this many epochs and scale it to the
    config's ``pair.bc.epochs`` (the epochs cost the same; bounds the benchmark);
    ``start``: the state the phase starts from (``from_portable``; None: a fresh one)."""
    import jax
    import jax.numpy as jnp

    from benchmarks.workers import compile_step
    from pair_jax import config
    from pair_jax.blocks import relabel
    from pair_jax.blocks.episodes import store_add, store_clear
    from pair_jax.run.build import make_trainer

    trainer = make_trainer(cfg)
    algo = trainer.algo
    ps0 = trainer.program.init() if start is None else start
    ps0 = ps0.replace(demos=store_clear(ps0.demos), failures=store_clear(ps0.failures))
    n_online = trainer.online_iterations
    online_steps = n_online * trainer.steps_per_iteration
    parts: dict[str, dict] = {}
    key = jax.random.PRNGKey(1)

    # the online phase, once (its end state, with the failure buffer full, feeds the rest)
    t0 = time.perf_counter()
    online = jax.jit(lambda p: trainer.online_phase(p, trainer.hp)).lower(ps0).compile()
    c = time.perf_counter() - t0
    t0 = time.perf_counter()
    ps, online_metrics = jax.block_until_ready(online(ps0))
    s = time.perf_counter() - t0
    parts["online"] = {"seconds": s, "seconds_per_iteration": s / n_online, "compile_s": c,
                       "iterations": n_online, "env_steps": online_steps}
    demos = ps.demos
    reduction_steps = 0
    if algo.relabel:
        strategy = cfg.pair.relabel.strategy

        def relabel_fn(p, k):
            episodes, keep = relabel.relabel_episodes(trainer.env, p.failures.data, k, strategy,
                                                      p.failures.valid)
            return store_add(p.demos, episodes, keep)

        c, s, demos = _timed(relabel_fn, (ps, key), repeats)
        parts["relabel"] = {"seconds": s, "compile_s": c}
    if algo.reduction and cfg.pair.reduction.enabled:
        c, s, (subgoals, _) = _timed(lambda p, k: search_all(trainer, p, k), (ps, key), repeats)
        parts["cem_search"] = {"seconds": s, "compile_s": c}
        c, s, res = _timed(lambda p, b, k: execute_all(trainer, p, b, k), (ps, subgoals, key),
                           repeats)
        reduction_steps = int(jnp.sum(res.env_steps))
        parts["reduction_rollouts"] = {"seconds": s, "compile_s": c,
                                       "env_steps": reduction_steps,
                                       "successes": int(jnp.sum(res.success))}
        demos = jax.jit(store_add)(demos, res.episode, res.success)
    transitions = None
    if algo.offline_bc:
        full_epochs = cfg.pair.bc.epochs
        timed_epochs = bc_epochs or full_epochs
        bc_trainer = trainer
        if timed_epochs != full_epochs:
            bc_trainer = make_trainer(config.replace(cfg, **{"pair.bc.epochs": timed_epochs}))
        c, s, bc_metrics = _timed(lambda p, d, k: bc_trainer.offline(p, d, k, bc_trainer.hp)[1],
                                  (ps, demos, key), repeats)
        parts["bc"] = {"seconds": s * full_epochs / max(timed_epochs, 1), "compile_s": c,
                       "epochs": full_epochs, "epochs_timed": timed_epochs,
                       "steps": int(bc_metrics["bc/steps"]) * full_epochs // max(timed_epochs, 1)}
    from pair_jax.blocks.episodes import store_valid_steps

    transitions = int(jnp.sum(store_valid_steps(demos)))
    total = sum(p["seconds"] for p in parts.values())
    for p in parts.values():
        p["share"] = p["seconds"] / total
    measured = None
    phase_compile = None
    if whole_phase:
        whole, phase_compile = compile_step(trainer.program, ps0)
        t0 = time.perf_counter()
        jax.block_until_ready(whole(ps0))
        measured = time.perf_counter() - t0
    phase_s = measured if measured is not None else total
    ppo_sps = online_steps / parts["online"]["seconds"]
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
        "bc_batch_size": cfg.pair.bc.batch_size,
        "failures": int(jnp.sum(ps.failures.valid)),
        "online_episodes": int(online_metrics["episodes"].value),
        "dataset_transitions": transitions,
        "parts": parts, "parts_seconds": total,
        "phase_seconds": phase_s, "phase_seconds_measured": measured,
        "phase_compile_s": phase_compile,
        "phase_env_steps": online_steps + reduction_steps, "reduction_env_steps": reduction_steps,
        "phase_samples_per_s": phase_sps, "ppo_samples_per_s": ppo_sps,
        "phase_over_ppo": phase_sps / ppo_sps,
        "cem_share": parts.get("cem_search", {}).get("share", 0.0),
        "peak_gpu_bytes": (jax.devices()[0].memory_stats() or {}).get("peak_bytes_in_use"),
    }


def print_row(row: dict) -> None:
    how = "measured" if row["phase_seconds_measured"] is not None else "sum of the parts"
    print(f"{row['env']} {row['algo']}: phase {row['phase_seconds']:.2f} s ({how}), "
          f"{row['phase_samples_per_s']:,.0f} samples/s"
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
    p.add_argument("--repeats", type=int, default=2,
                   help="timed calls of each part after a warm-up (0: one call, no warm-up)")
    p.add_argument("--whole-phase", action=argparse.BooleanOptionalAction, default=True,
                   help="also compile and time the whole phase once (else: the sum of the parts)")
    p.add_argument("--from", dest="from_file", default="", metavar="FILE",
                   help="start from a one-lane portable file (.pair): its config (--env, "
                        "--scale, --algo, --reduction ignored; --set applies) and state")
    p.add_argument("--bc-epochs", type=int, default=None,
                   help="time the offline step with this many epochs, scaled to the config's")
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

    from benchmarks.workers import versions, write_record
    from pair_jax import config
    from pair_jax.run.ckpt import PortableError

    start = None
    try:
        if args.from_file:
            cfg, start = from_portable(args.from_file, _overrides(args.set))
        else:
            cfg = phase_config(args.env, args.scale, args.algo, args.reduction,
                               _overrides(args.set))
    except (config.ConfigError, PortableError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    row = phase_split(cfg, args.repeats, args.whole_phase, args.bc_epochs, start)
    row["from"] = args.from_file
    print_row(row)
    device = jax.devices()[0]
    record = {
        "benchmark": "phase_split", "date": datetime.datetime.now(datetime.timezone.utc).isoformat(),
        "device": device.device_kind, "platform": device.platform, "versions": versions(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "scale": "the file's" if args.from_file else args.scale,
        "overrides": args.set, "rows": [row],
    }
    if args.out:
        print("wrote " + write_record(record, args.out, f"phase-split-{cfg.env}"), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
