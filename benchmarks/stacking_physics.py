"""Stacking physics throughput: cubes, variants, batch sizes and the physics levers.

Usage (on the GPU machine):
  python benchmarks/stacking_physics.py --sweep cubes          # 1..6 cubes, both variants
  python benchmarks/stacking_physics.py --sweep levers         # one lever at a time, 6 cubes
  python benchmarks/stacking_physics.py --point n_cubes=6 variant=arm --num-envs 4096

Each point steps ``AutoReset(Stacking(...))`` with uniformly random discrete actions
(the policy's 21 bins per dimension) inside one ``lax.scan`` and runs in its own
process, so that its peak GPU memory (``device.memory_stats()``) is its own.
"Control steps/s" counts env steps (one control step = ``substeps`` physics steps)
summed over the batch. Prints a table and writes JSON under ``benchmarks/results/``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

from throughput import _peak_bytes, _timed, _versions, run_worker, write_record

#: one lever at a time against the default 6-cube gripper scene
LEVERS: dict[str, dict] = {
    "default": {},
    "solver_iterations=4": {"solver_iterations": 4},
    "solver_iterations=16": {"solver_iterations": 16},
    "4ms x 20 substeps, 6 iterations": {"timestep": 0.004, "substeps": 20, "solver_iterations": 6},
    "max_geom_pairs=-1 (no culling)": {"max_geom_pairs": -1},
    "rest_check=simulate": {"rest_check": "simulate"},
    "min_active=1 (parked cubes)": {"min_active": 1},
}


def _parse_value(text: str):
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def parse_overrides(items: list[str]) -> dict:
    """``["n_cubes=6", "variant=arm"]`` -> ``{"n_cubes": 6, "variant": "arm"}``."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--point expects key=value, got {item!r}")
        out[key] = _parse_value(value)
    return out


def bench_point(overrides: dict, num_envs: int, steps: int, repeats: int) -> dict:
    """Physics-only control steps/s of one stacking configuration, in this process."""
    import jax
    import jax.numpy as jnp

    import envs_mjx
    from envs_mjx.wrappers import AutoReset

    base = envs_mjx.make("stacking", **overrides)
    env = AutoReset(base)
    bins = base.action_bins

    def run(state, rng):
        def body(s, k):
            a = jax.random.randint(k, (num_envs, env.action_size), 0, bins) / ((bins - 1) / 2) - 1.0
            s = jax.vmap(env.step)(s, a)
            return s, (s.info["success"].sum(), jnp.isfinite(s.obs).all())

        s, (succ, finite) = jax.lax.scan(body, state, jax.random.split(rng, steps))
        return s, succ.sum(), finite.all()

    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), num_envs))
    first, t, (_, successes, finite) = _timed(jax.jit(run), state, jax.random.PRNGKey(1),
                                              repeats=repeats)
    cfg = base.config
    return {
        **{k: v for k, v in overrides.items()}, "num_envs": num_envs, "steps": steps,
        "variant": cfg.variant, "n_cubes": cfg.n_cubes, "timestep": cfg.timestep,
        "substeps": cfg.substeps, "solver_iterations": cfg.solver_iterations,
        "max_geom_pairs": cfg.max_geom_pairs, "rest_check": cfg.rest_check,
        "control_hz": 1.0 / (cfg.timestep * cfg.substeps),
        "control_steps_per_s": num_envs * steps / t, "compile_s": first - t,
        "random_successes": int(successes), "finite": bool(finite),
        "peak_gpu_bytes": _peak_bytes(), "device": jax.devices()[0].device_kind,
    }


def _points(args) -> list[tuple[str, dict, int]]:
    if args.point is not None:
        ov = parse_overrides(args.point)
        return [(" ".join(args.point) or "default", ov, n) for n in args.num_envs]
    if args.sweep == "cubes":
        pts = [(f"gripper {c} cubes", {"n_cubes": c}, n)
               for c in range(1, 7) for n in args.num_envs]
        pts += [(f"arm {c} cubes", {"n_cubes": c, "variant": "arm"}, n)
                for c in (1, 6) for n in args.num_envs]
        return pts
    return [(name, {"n_cubes": 6, **ov}, n) for name, ov in LEVERS.items() for n in args.num_envs]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sweep", choices=("cubes", "levers"), default="cubes")
    p.add_argument("--point", nargs="*", default=None, metavar="KEY=VALUE",
                   help="one StackingConfig override set instead of a sweep")
    p.add_argument("--num-envs", type=int, nargs="+", default=[4096])
    p.add_argument("--steps", type=int, default=50, help="control steps per timed call")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results"))
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)

    if args.worker is not None:
        ov = json.loads(args.worker)
        print("RESULT " + json.dumps(bench_point(ov, args.num_envs[0], args.steps, args.repeats)))
        return 0

    # no jax in this process: initialising the GPU here would take the memory the
    # worker processes need
    rows, failed = [], 0
    print(f"{'point':<36} {'envs':>6} | {'control steps/s':>15} | compile | peak GiB", flush=True)
    for name, ov, n in _points(args):
        row = run_worker(__file__, ["--worker", json.dumps(ov), "--num-envs", str(n), "--steps",
                                    str(args.steps), "--repeats", str(args.repeats)],
                         f"{name} ({n} envs)")
        if row is None:
            failed += 1
            continue
        r = {"point": name, **row}
        rows.append(r)
        print(f"{name:<36} {n:>6} | {r['control_steps_per_s']:>15,.0f} | {r['compile_s']:>6.1f}s | "
              f"{(r['peak_gpu_bytes'] or 0) / 2**30:.2f}" + ("" if r["finite"] else "  NaN!"),
              flush=True)
        if args.out:  # rewrite after every point: a run cut short keeps what it measured
            device = r["device"]
            record = {
                "benchmark": f"stacking-physics-{args.sweep if args.point is None else 'point'}",
                "date": datetime.datetime.now(datetime.timezone.utc).isoformat(),
                "device": device, "versions": _versions(),
                "xla_flags": os.environ.get("XLA_FLAGS", ""), "rows": rows,
            }
            write_record(record, args.out, record["benchmark"])
    return 1 if failed or not rows else 0


if __name__ == "__main__":
    sys.exit(main())
