"""Where PPO's training time goes, and what each speed lever gains (issue 16).

The modes of ``benchmarks/throughput.py`` (``--breakdown``, ``--levers``, ``--seeds``,
``--profile-dir``) are implemented here; every point runs in its own worker process
(``python benchmarks/speed.py --worker SPEC``), so that its peak GPU memory and its
``XLA_FLAGS`` are its own.

- **breakdown**: rollout (policy + physics), physics alone (random actions), GAE (both
  value heads' targets, ``blocks.ppo.ppo_batch``), the update loop (``ppo.update``: epochs x
  minibatches of Adam steps) and the whole iteration (``Trainer.iteration``), each its
  own jitted program on the same state; compile timed apart (AOT ``lower().compile()``),
  then the median of ``repeats`` steady calls (``block_until_ready``).
- **levers**: the end-to-end training call (``run.iterations_per_call`` iterations)
  with one change against the default (``LEVERS``): steps/s, compile s, peak memory.
- **seeds**: the training call of ``run.num_seeds`` = k seeds vmapped at a fixed
  per-seed batch (``Program.step`` of the lanes): total env steps/s; with ``--sweep`` each k
  also with the sweep's variants beside the seeds (``run.sweep``: variants x k lanes),
  and the wall-clock of that call over the one without (``over_no_sweep``).
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from benchmarks import workers  # noqa: E402  (after ROOT is on the path)
from benchmarks.workers import bench_config, peak_bytes, versions, write_record  # noqa: E402

#: one lever = config changes, an unroll length, XLA flags (added to the caller's) or
#: donation of the state buffers; "default" is the baseline every lever is compared to
LEVERS: dict[str, dict] = {
    "default": {},
    # 4x the batch per iteration, same epochs x minibatches Adam steps (minibatch 4x bigger)
    "unroll64": {"unroll": 64},
    "bf16": {"changes": {"network.compute_dtype": "bfloat16"}},
    "flatten_adam": {"changes": {"ppo.flatten_adam": True}},
    "fuse_policy_value": {"changes": {"ppo.fuse_policy_value": True}},
    "donate": {"donate": True},
    "minibatch_gather": {"changes": {"ppo.minibatch_gather": "minibatch"}},
    "xla_no_triton_gemm": {"xla_flags": "--xla_gpu_triton_gemm_any=false"},
    "xla_latency_hiding": {"xla_flags": "--xla_gpu_enable_latency_hiding_scheduler=true"},
    "xla_no_command_buffer": {"xla_flags": "--xla_gpu_enable_command_buffer="},
    "xla_while_double_buffer": {
        "xla_flags": "--xla_gpu_enable_while_loop_double_buffering=true"},
    "code_levers": {"changes": {"network.compute_dtype": "bfloat16", "ppo.flatten_adam": True,
                                "ppo.fuse_policy_value": True}, "donate": True},
}


# ------------------------------------------------------------------ measuring
def _median_steady(fn, state, repeats: int):
    """Runs ``state, out = fn(state)`` once (warm-up) then ``repeats`` times; returns
    (median seconds of the timed calls, last state). Chaining the state lets a
    donating program run repeatedly."""
    import jax

    state = jax.block_until_ready(fn(state))[0]
    times = []
    for _ in range(max(repeats, 1)):
        t0 = time.perf_counter()
        state = jax.block_until_ready(fn(state))[0]
        times.append(time.perf_counter() - t0)
    return statistics.median(times), state


def _compile(jitted, *args):
    """(AOT-compiled program, compile seconds)."""
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    return compiled, time.perf_counter() - t0


def timed_part(fn, args: tuple, repeats: int):
    """(compile s, median steady s, output) of the jitted ``fn(*args)`` on fixed args;
    ``repeats`` 0: the first call after the (AOT) compilation is the one timed, no
    warm-up."""
    import jax

    compiled, compile_s = _compile(jax.jit(fn), *args)
    if repeats > 0:
        out = jax.block_until_ready(compiled(*args))  # warm-up, excluded
    times = []
    for _ in range(max(repeats, 1)):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return compile_s, statistics.median(times), out


def make_config(bench: dict, changes: dict | None = None, num_seeds: int = 1,
                sweep: tuple[str, ...] = ()):
    """``workers.bench_config`` of ``bench`` with ``changes`` (dotted config fields), the
    seeds and ``sweep``'s variants (``run.sweep``)."""
    from pair_jax import config

    cfg = bench_config(bench["env"], bench["num_envs"], bench["unroll"], bench["iterations"],
                       bench["minibatches"], bench["epochs"], bench.get("scale", "gpu"),
                       tuple(bench["hidden"]) if bench.get("hidden") else None,
                       tuple(bench.get("env_options", ())))
    changes = dict(changes or {})
    if num_seeds != 1:
        changes["run.num_seeds"] = num_seeds
    if sweep:
        changes["run.sweep"] = tuple(sweep)
    return config.replace(cfg, **changes).validate() if changes else cfg


def breakdown(cfg, repeats: int, physics: bool = True, profile_dir: str | None = None) -> dict:
    """Seconds per PPO iteration of each part, each its own program on one state."""
    import jax

    from pair_jax.blocks import ppo
    from pair_jax.blocks.rollout import rollout
    from pair_jax.run.build import make_trainer
    from pair_jax.blocks.ppo import ppo_batch

    trainer = make_trainer(cfg)
    p, nets, env = cfg.ppo, trainer.nets, trainer.auto_env
    ts = trainer.program.init()
    parts: dict[str, dict] = {}

    def record(name, fn, args):
        compile_s, seconds, out = timed_part(fn, args, repeats)
        parts[name] = {"seconds": seconds, "compile_s": compile_s,
                       "steps_per_s": p.num_envs * p.unroll_length / seconds}
        return out

    _, tr = record("rollout", lambda t: rollout(env, nets, t.params, t.env_state, t.rng,
                                                p.unroll_length), (ts,))
    if physics:
        def physics_only(state, rng):
            def body(s, k):
                a = jax.random.uniform(k, (p.num_envs, env.action_size), minval=-1, maxval=1)
                return jax.vmap(env.step)(s, a), None

            return jax.lax.scan(body, state, jax.random.split(rng, p.unroll_length))[0]

        record("physics", physics_only, (ts.env_state, ts.rng))
    batch = record("gae", lambda params, t: ppo_batch(nets, params, t, p, trainer.hp.ppo)[0],
                   (ts.params, tr))
    record("update", lambda params, opt, b, k: ppo.update(params, opt, b, k, nets,
                                                          trainer.optimizer, p,
                                                          trainer.hp.ppo)[:2],
           (ts.params, ts.opt_state, batch, ts.rng))
    record("iteration", lambda t: trainer.iteration(t, trainer.hp)[0], (ts,))  # the whole state out
    adam_steps = p.num_epochs * p.num_minibatches
    parts["update"]["seconds_per_adam_step"] = parts["update"]["seconds"] / adam_steps
    split = sum(parts[k]["seconds"] for k in ("rollout", "gae", "update"))
    for k in ("rollout", "gae", "update"):
        parts[k]["share"] = parts[k]["seconds"] / split
    parts["iteration"]["other_seconds"] = parts["iteration"]["seconds"] - split
    out = {"parts": parts, "adam_steps": adam_steps}
    if profile_dir:
        out["profile"] = profile(trainer, ts, profile_dir)
    return out


def profile(trainer, ts, directory: str) -> dict:
    """A ``jax.profiler`` trace of one PPO iteration (compiled and warmed up before the
    trace, so it holds only the run); returns the trace's directory and size."""
    import jax

    compiled, _ = _compile(jax.jit(lambda t: trainer.iteration(t, trainer.hp)), ts)
    jax.block_until_ready(compiled(ts))
    with jax.profiler.trace(directory):  # also writes the *.trace.json.gz summarized here
        jax.block_until_ready(compiled(ts))
    size = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(directory) for f in fs)
    return {"dir": directory, "bytes": size, **summarize_trace(directory)}


def summarize_trace(directory: str, top: int = 25) -> dict:
    """The trace's busiest events per process (host, each device): total and count of
    each event name's complete ("X") events in the ``*.trace.json.gz`` under
    ``directory``, the ``top`` largest by total time, in ms."""
    import collections
    import glob
    import gzip

    paths = glob.glob(os.path.join(directory, "**", "*.trace.json.gz"), recursive=True)
    if not paths:
        return {"processes": {}}
    with gzip.open(sorted(paths)[-1]) as f:
        events = json.load(f)["traceEvents"]
    names = {e["pid"]: e["args"]["name"] for e in events
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    totals: dict = collections.defaultdict(lambda: collections.defaultdict(lambda: [0.0, 0]))
    for e in events:
        if e.get("ph") == "X" and "dur" in e:
            t = totals[names.get(e["pid"], str(e["pid"]))][e.get("name", "?")]
            t[0] += e["dur"] / 1e3
            t[1] += 1
    out = {}
    for proc, by_name in totals.items():
        rows = sorted(by_name.items(), key=lambda kv: -kv[1][0])
        out[proc] = {"events": sum(c for _, c in by_name.values()),
                     "top": [{"name": n[:120], "total_ms": t, "count": c}
                             for n, (t, c) in rows[:top]]}
    return {"processes": out}


def e2e(cfg, repeats: int, donate: bool = False) -> dict:
    """Steady env steps/s of the training call (``run.iterations_per_call`` iterations);
    ``donate``: the state's buffers are donated to the call."""
    import jax

    from pair_jax.blocks import sharding
    from pair_jax.run.build import make_trainer

    trainer = make_trainer(cfg)
    ts = trainer.program.init()
    jitted = jax.jit(lambda s: trainer.step(s, trainer.hp), donate_argnums=(0,) if donate else ())
    with sharding.using(trainer.mesh):
        compiled, compile_s = _compile(jitted, ts)
    seconds, _ = _median_steady(compiled, ts, repeats)
    steps = trainer.steps_per_iteration * cfg.run.iterations_per_call
    return {"steps_per_s": steps / seconds, "seconds_per_call": seconds, "compile_s": compile_s}


def seeds_point(cfg, repeats: int) -> dict:
    """Total env steps/s of one call of every lane (``run.num_seeds`` seeds x
    ``run.sweep``'s variants) at once."""
    from pair_jax.run.build import make_trainer

    trainer = make_trainer(cfg)
    program = trainer.program
    ts = program.init()
    k = trainer.num_lanes
    compiled, compile_s = _compile(program.jit_step, *program.step_args(ts, 2**31 - 1))

    def fn(t):
        return compiled(*program.step_args(t, 2**31 - 1))[:2]
    seconds, _ = _median_steady(fn, ts, repeats)
    steps = k * trainer.steps_per_iteration * cfg.run.iterations_per_call
    return {"steps_per_s": steps / seconds, "steps_per_s_per_seed": steps / seconds / k,
            "seconds_per_call": seconds, "compile_s": compile_s, "lanes": k,
            "variants": len(trainer.variants), "sweep": list(cfg.run.sweep)}


def run_spec(spec: dict) -> dict:
    """Measures one worker's point (``spec`` as ``_spec`` writes it) in this process."""
    import jax.numpy as jnp

    bench = dict(spec["bench"])
    lever = LEVERS.get(spec.get("lever") or "default", {})
    if lever.get("unroll"):  # same samples per call, same Adam steps per iteration
        bench["iterations"] = max(1, bench["iterations"] * bench["unroll"] // lever["unroll"])
        bench["unroll"] = lever["unroll"]
    cfg = make_config(bench, lever.get("changes"), spec.get("num_seeds", 1),
                      tuple(spec.get("sweep", ())))
    mode = spec["mode"]
    if mode == "breakdown":
        row = breakdown(cfg, spec["repeats"], spec.get("physics", True), spec.get("profile_dir"))
    elif mode == "lever":
        row = e2e(cfg, spec["repeats"], lever.get("donate", False))
    elif mode == "seeds":
        row = seeds_point(cfg, spec["repeats"])
    else:
        raise ValueError(f"mode: unknown {mode!r}")
    p = cfg.ppo
    row.update({
        "mode": mode, "lever": spec.get("lever"), "num_seeds": cfg.run.num_seeds,
        "env": cfg.env, "num_envs": p.num_envs, "unroll_length": p.unroll_length,
        "num_epochs": p.num_epochs, "num_minibatches": p.num_minibatches,
        "batch": p.num_envs * p.unroll_length,
        "minibatch": p.num_envs * p.unroll_length // p.num_minibatches,
        "iterations_per_call": cfg.run.iterations_per_call,
        "policy_hidden": list(cfg.network.policy_hidden), "network": cfg.network.kind,
        "xla_flags": os.environ.get("XLA_FLAGS", ""), "peak_gpu_bytes": peak_bytes(),
        "jnp_dtype": str(jnp.zeros(()).dtype),
    })
    return row


# ------------------------------------------------------------------- driving
def run_worker(spec: dict, label: str, xla_flags: str = "", timeout: float | None = None
               ) -> dict | None:
    """``run_spec(spec)`` in a fresh process with ``xla_flags`` added to ``XLA_FLAGS``;
    its ``RESULT`` row, or None (its stderr printed) when it failed or timed out."""

    return workers.run_worker(__file__, ["--worker", json.dumps(spec)], label, xla_flags,
                                 timeout)


def _bench_of(args, num_envs: int) -> dict:
    return {"env": args.env, "num_envs": num_envs, "unroll": args.unroll,
            "iterations": args.iterations, "minibatches": args.minibatches,
            "epochs": args.epochs, "scale": args.scale, "hidden": args.hidden,
            "env_options": list(args.env_option)}


def _measure(args, spec: dict, label: str, xla_flags: str = "") -> dict | None:
    if args.in_process and not xla_flags:
        return run_spec(spec)
    return run_worker(spec, label, xla_flags, args.point_timeout)


def _record(kind: str, args, rows: list[dict], extra: dict | None = None) -> dict:
    import datetime

    import jax


    device = jax.devices()[0]
    return {"benchmark": kind, "date": datetime.datetime.now(datetime.timezone.utc).isoformat(),
            "device": device.device_kind, "platform": device.platform, "versions": versions(),
            "xla_flags": os.environ.get("XLA_FLAGS", ""), "env": args.env,
            "env_options": list(args.env_option), "rows": rows, **(extra or {})}


def _write(record: dict, args, stem: str, quiet: bool = False) -> None:
    """Writes ``record`` (rewritten whole each time: the same stem, the same file)."""

    if args.out and record["rows"]:
        path = write_record(record, args.out, stem)
        if not quiet:
            print("wrote " + path, flush=True)


def main_breakdown(args) -> int:
    rows = []
    for n in args.num_envs:
        spec = {"mode": "breakdown", "bench": _bench_of(args, n), "repeats": args.repeats,
                "profile_dir": args.profile_dir}
        row = _measure(args, spec, f"breakdown num_envs={n}")
        if row is None:
            continue
        rows.append(row)
        parts = row["parts"]
        print(f"{args.env} {n} envs x {row['unroll_length']} | per iteration:", flush=True)
        for name, part in parts.items():
            share = f" ({part['share']:.0%} of rollout+gae+update)" if "share" in part else ""
            print(f"  {name:>9}: {part['seconds'] * 1e3:9.2f} ms  "
                  f"{part['steps_per_s']:>13,.0f} steps/s  compile {part['compile_s']:5.1f} s"
                  f"{share}", flush=True)
    _write(_record("throughput_breakdown", args, rows), args, f"breakdown-{args.env}")
    return 0 if len(rows) == len(args.num_envs) else 1


def main_levers(args) -> int:
    names = args.levers or list(LEVERS)
    unknown = [n for n in names if n not in LEVERS]
    if unknown:
        print(f"error: --levers: unknown {unknown}; known: {list(LEVERS)}", file=sys.stderr)
        return 2
    if "default" not in names:
        names = ["default", *names]
    rows, n = [], args.num_envs[0]
    for name in names:
        lever = LEVERS[name]
        spec = {"mode": "lever", "lever": name, "bench": _bench_of(args, n),
                "repeats": args.repeats}
        row = _measure(args, spec, f"lever {name}", lever.get("xla_flags", ""))
        if row is None:
            rows.append({"lever": name, "failed": True})
            continue
        rows.append(row)
        base = next((r for r in rows if r["lever"] == "default" and not r.get("failed")), None)
        gain = row["steps_per_s"] / base["steps_per_s"] if base else float("nan")
        print(f"{name:>24} | {row['steps_per_s']:>12,.0f} steps/s (x{gain:.2f}) | compile "
              f"{row['compile_s']:5.1f} s | peak {(row['peak_gpu_bytes'] or 0) / 2**30:.2f} GiB",
              flush=True)
        _write_levers(args, rows, n, quiet=True)  # a part cut by its timeout keeps these
    _write_levers(args, rows, n)
    return 0 if all(not r.get("failed") for r in rows) else 1


def _write_levers(args, rows: list[dict], n: int, quiet: bool = False) -> None:
    base = next((r for r in rows if r["lever"] == "default" and not r.get("failed")), None)
    for r in rows:
        if base and not r.get("failed"):
            r["over_default"] = r["steps_per_s"] / base["steps_per_s"]
    _write(_record("ppo_levers", args, rows, {"num_envs": n, "levers": LEVERS}), args,
           f"levers-{args.env}", quiet)


def main_seeds(args) -> int:
    rows, n = [], args.num_envs[0]
    sweeps = [()] + ([tuple(args.sweep)] if args.sweep else [])
    points = [(k, sweep) for k in args.seeds for sweep in sweeps]
    for k, sweep in points:
        spec = {"mode": "seeds", "num_seeds": k, "bench": _bench_of(args, n),
                "repeats": args.repeats, "sweep": list(sweep)}
        label = f"num_seeds={k}" + (f" sweep {' '.join(sweep)}" if sweep else "")
        row = _measure(args, spec, label)
        if row is None:
            continue
        rows.append(row)
        variants = f" x {row.get('variants', 1)} variants" if sweep else ""
        print(f"{k} seeds{variants} x {n} envs | {row['steps_per_s']:>12,.0f} steps/s in all, "
              f"{row['steps_per_s_per_seed']:>12,.0f} per lane | "
              f"{row.get('seconds_per_call', 0):.3f} s a call | compile "
              f"{row['compile_s']:5.1f} s", flush=True)
        _write_seeds(args, rows, n, quiet=True)  # a part cut by its timeout keeps these
    _write_seeds(args, rows, n)
    return 0 if len(rows) == len(points) else 1


def _write_seeds(args, rows: list[dict], n: int, quiet: bool = False) -> None:
    plain = [r for r in rows if not r.get("sweep")]
    one = next((r for r in plain if r["num_seeds"] == 1), None)
    for r in rows:
        if one:
            r["over_one_seed"] = r["steps_per_s"] / one["steps_per_s"]
        alone = next((p for p in plain if p["num_seeds"] == r["num_seeds"]), None)
        if r.get("sweep") and alone and "seconds_per_call" in r:
            # the sweep's call against the same seeds' call without it: the wall-clock a
            # figure's rows cost together over what one row costs (goal: < 1.5)
            r["over_no_sweep"] = r["seconds_per_call"] / alone["seconds_per_call"]
    _write(_record("seeds_throughput", args, rows, {"num_envs_per_seed": n,
                                                    "sweep": list(args.sweep or ())}),
           args, f"seeds-{args.env}", quiet)


def main(args) -> int:
    """Runs the modes ``args`` asks for (``throughput.py``'s parsed arguments)."""
    status = 0
    if args.breakdown or (args.profile_dir and not (args.levers is not None or args.seeds)):
        status |= main_breakdown(args)
    if args.levers is not None:
        status |= main_levers(args)
    if args.seeds:
        status |= main_seeds(args)
    return status


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--worker":
        print("RESULT " + json.dumps(run_spec(json.loads(sys.argv[2]))), flush=True)
        sys.exit(0)
    print("run the modes through benchmarks/throughput.py (--breakdown, --levers, --seeds)",
          file=sys.stderr)
    sys.exit(2)
