"""Stacking physics throughput: cubes, variants, batch sizes and the physics levers, each
point with the physics acceptance checks.

Usage (on the GPU machine):
  python benchmarks/stacking_physics.py --sweep cubes          # 1..6 cubes, both variants
  python benchmarks/stacking_physics.py --sweep levers         # one lever at a time, 6 cubes
  python benchmarks/stacking_physics.py --sweep levers --levers default "16ms x 5 substeps"
  python benchmarks/stacking_physics.py --combine "16ms x 5 substeps" "palm_condim=1 (own group)"
  python benchmarks/stacking_physics.py --point n_cubes=6 variant=arm --num-envs 4096
  python benchmarks/stacking_physics.py --sweep cubes --impls jax warp   # both backends
  bash benchmarks/gpu_stacking.sh                              # the bounded GPU run

Each point steps ``AutoReset(Stacking(...))`` with uniformly random discrete actions
(the policy's 21 bins per dimension) inside one ``lax.scan`` and runs in its own
process, so that its peak GPU memory (``device.memory_stats()``) is its own.
"Control steps/s" counts env steps (one control step = ``substeps`` physics steps)
summed over the batch. After the timing the worker runs, with that point's config:

* ``--check-envs N`` (default 64 for ``--sweep levers`` and ``--combine``, else 0):
  ``envs_mjx.stacking.checks.acceptance`` at N envs: the scripted pick-and-place and
  the resting 6-cube tower, judged by the bounds the tests use; columns ``tower_ok``
  (drift over 10 s) and ``pick_place_ok`` (success rate), with their numbers;
* ``--breakdown``: the time of one physics step over the batch and of its collision
  (``mjx.collision``) and constraint-solver (``mjx.solve``) parts, each compiled
  alone on the batch's state after the timing, beside the control step's time
  (``substeps`` physics steps plus the env's own work), so one can say where the
  time goes. MJX-JAX only: under ``impl=warp`` (``mjx.collision`` / ``mjx.solve``
  exist only for JAX) the row says ``breakdown: skipped (impl=warp)`` instead.

``--impls jax warp`` measures every point on each physics backend (the env option
``impl``; Warp's contact pool sized for the point's envs, ``warp_worlds``); each row
names its ``impl``.

The worker prints a ``RESULT`` row after each stage, so a point cut by
``--point-timeout`` keeps what it measured (``stage`` says how far it got). Prints a
table and writes JSON (and with ``--csv`` a CSV) under ``--out``.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

from workers import parent_process, peak_bytes, timed, versions, worker_env, write_record

#: one lever at a time against the default 6-cube gripper scene (StackingConfig overrides)
LEVERS: dict[str, dict] = {  # the likeliest gains first: a sweep cut short has measured them
    "default": {},
    "16ms x 5 substeps": {"timestep": 0.016, "substeps": 5},
    "12ms x 7 substeps": {"timestep": 0.012, "substeps": 7},
    "solver_iterations=4": {"solver_iterations": 4},
    "tolerance=1e-5": {"tolerance": 1e-5},
    "ls_iterations=2": {"ls_iterations": 2},
    "palm_condim=1 (own group)": {"palm_condim": 1},
    "cube_condim=4": {"cube_condim": 4},
    "max_contact_points=64": {"max_contact_points": 64},
    "integrator=euler (no eulerdamp)": {"integrator": "euler"},
    "cone=elliptic": {"cone": "elliptic"},
    "impratio=1": {"impratio": 1.0},
    "cube_shape=capsules (max_geom_pairs=24)": {"cube_shape": "capsules", "max_geom_pairs": 24},
    "max_geom_pairs=-1 (no culling)": {"max_geom_pairs": -1},
    "solver_iterations=16": {"solver_iterations": 16},
    "4ms x 20 substeps, 6 iterations": {"timestep": 0.004, "substeps": 20, "solver_iterations": 6},
    "rest_check=simulate": {"rest_check": "simulate"},
    "min_active=1 (parked cubes)": {"min_active": 1},
    "combo: 16ms x 5, tolerance=1e-5, palm_condim=1": {
        "timestep": 0.016, "substeps": 5, "tolerance": 1e-5, "palm_condim": 1},
}

#: the columns of the CSV (and the row fields the tests check)
ROW_FIELDS = (
    "point", "stage", "impl", "num_envs", "steps", "variant", "n_cubes", "timestep", "substeps",
    "solver_iterations", "ls_iterations", "tolerance", "cone", "impratio", "cube_condim",
    "palm_condim", "cube_shape", "integrator", "eulerdamp", "max_geom_pairs",
    "max_contact_points", "rest_check", "control_hz", "control_steps_per_s", "compile_s",
    "random_successes", "finite", "peak_gpu_bytes", "device",
    "control_step_ms", "physics_step_ms", "collision_ms", "solve_ms", "collision_frac",
    "solve_frac", "breakdown",
    "check_envs", "tower_ok", "tower_drift_m", "tower_pen_cubes_m", "pick_place_ok",
    "pick_place_success_rate", "pick_place_too_early", "pick_place_misplaced",
    "pick_place_base_move_m", "pick_place_pen_cubes_m", "checks_s",
)


def _parse_value(text: str):
    if text in ("True", "False", "true", "false"):
        return text.lower() == "true"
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


def combine(names: list[str]) -> dict:
    """The union of the named levers' overrides (later names win)."""
    out = {}
    for name in names:
        if name not in LEVERS:
            raise SystemExit(f"unknown lever {name!r}; known: {sorted(LEVERS)}")
        out.update(LEVERS[name])
    return out


def bench_point(overrides: dict, num_envs: int, steps: int, repeats: int) -> dict:
    """Physics-only control steps/s of one stacking configuration, in this process."""
    import jax
    import jax.numpy as jnp

    import envs_mjx
    from envs_mjx.wrappers import AutoReset

    if overrides.get("impl") == "warp" and not overrides.get("warp_worlds"):
        overrides = {**overrides, "warp_worlds": num_envs}  # the shared pool for the batch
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
    first, t, (state, successes, finite) = timed(jax.jit(run), state, jax.random.PRNGKey(1),
                                                  repeats=repeats)
    cfg = base.config
    row = {
        **{k: v for k, v in overrides.items()}, "stage": "timed", "num_envs": num_envs,
        "impl": cfg.impl, "steps": steps, "control_hz": 1.0 / (cfg.timestep * cfg.substeps),
        "control_steps_per_s": num_envs * steps / t, "compile_s": first - t,
        "random_successes": int(successes), "finite": bool(finite),
        "peak_gpu_bytes": peak_bytes(), "device": jax.devices()[0].device_kind,
    }
    for name in ("variant", "n_cubes", "timestep", "substeps", "solver_iterations",
                 "ls_iterations", "tolerance", "cone", "impratio", "cube_condim", "palm_condim",
                 "cube_shape", "integrator", "eulerdamp", "max_geom_pairs", "max_contact_points",
                 "rest_check"):
        row[name] = getattr(cfg, name)
    return row, base, state.pipeline_state


def breakdown(env, data, repeats: int) -> dict:
    """Milliseconds of one physics step over the batch ``data`` (batched ``mjx.Data`` in
    mid-play) and of its collision and constraint-solver parts, each compiled alone."""
    import jax
    from mujoco import mjx

    sys_ = env.sys
    parts = {
        "physics_step": lambda d: mjx.step(sys_, d),
        "collision": lambda d: mjx.collision(sys_, d),
        "solve": lambda d: mjx.solve(sys_, d),
    }
    ms = {}
    for name, fn in parts.items():
        _, t, _ = timed(jax.jit(jax.vmap(fn)), data, repeats=max(repeats, 3))
        ms[f"{name}_ms"] = 1e3 * t
    step = ms["physics_step_ms"]
    ms["collision_frac"] = ms["collision_ms"] / step
    ms["solve_frac"] = ms["solve_ms"] / step
    return ms


def measure_point(overrides: dict, num_envs: int, steps: int, repeats: int, check_envs: int = 0,
                  with_breakdown: bool = False, emit=None) -> dict:
    """One point's row: timing, then (optionally) the breakdown and the acceptance checks
    at ``check_envs`` envs; ``emit(row)`` is called after each stage."""
    import time

    emit = emit or (lambda row: None)
    row, env, data = bench_point(overrides, num_envs, steps, repeats)
    emit(row)
    if with_breakdown and env.physics.warp:
        print("breakdown: skipped (impl=warp: mjx.collision / mjx.solve exist only for the "
              "JAX backend)", file=sys.stderr, flush=True)
        row = {**row, "breakdown": "skipped (impl=warp)"}
    elif with_breakdown:
        row = {**row, **breakdown(env, data, repeats), "stage": "breakdown",
               "breakdown": "measured",
               "control_step_ms": 1e3 * num_envs / row["control_steps_per_s"]}
        emit(row)
    if check_envs > 0:
        from envs_mjx.stacking import checks

        t0 = time.perf_counter()
        if env.physics.warp and env.physics.worlds < check_envs:  # the checks' own batch
            env = type(env)(env.config, warp_worlds=check_envs)
        metrics = checks.acceptance(env, batch=check_envs)
        row = {**row, **metrics, "check_envs": check_envs, "stage": "checked",
               "checks_s": time.perf_counter() - t0}
        emit(row)
    return row


def run_point(argv: list[str], label: str, timeout: float | None) -> dict | None:
    """Runs one ``--worker`` call in a fresh process; returns its last ``RESULT`` row
    (``timed_out`` set when ``timeout`` cut it after a stage), or None if it gave none."""
    try:
        proc = subprocess.run([sys.executable, os.path.abspath(__file__), *argv],
                              capture_output=True, text=True, check=False,
                              env=worker_env(), timeout=timeout)
        stdout, stderr, cut = proc.stdout, proc.stderr, False
    except subprocess.TimeoutExpired as e:
        as_text = lambda b: b.decode() if isinstance(b, bytes) else (b or "")  # noqa: E731
        stdout, stderr, cut = as_text(e.stdout), as_text(e.stderr), True
        print(f"{label}: timed out after {timeout:.0f} s", file=sys.stderr, flush=True)
    lines = [ln for ln in stdout.splitlines() if ln.startswith("RESULT ")]
    if not lines:
        print(f"{label} failed:\n{stderr[-3000:]}", file=sys.stderr, flush=True)
        return None
    row = json.loads(lines[-1][len("RESULT "):])
    if cut:
        row["timed_out"] = True
    elif proc.returncode:
        print(f"{label} failed after stage {row.get('stage')}:\n{stderr[-3000:]}",
              file=sys.stderr, flush=True)
    return row


def _points(args) -> list[tuple[str, dict, int]]:
    """The points of ``args``, each repeated per ``--impls`` backend (named in the point)."""
    points = _base_points(args)
    if not args.impls:
        return points
    return [(f"{name} [{impl}]", {**ov, "impl": impl}, n)
            for name, ov, n in points for impl in args.impls]


def _base_points(args) -> list[tuple[str, dict, int]]:
    if args.point is not None:
        ov = parse_overrides(args.point)
        return [(" ".join(args.point) or "default", ov, n) for n in args.num_envs]
    if args.combine:
        ov = {"n_cubes": 6, **combine(args.combine)}
        return [("combo: " + " + ".join(args.combine), ov, n) for n in args.num_envs]
    if args.sweep == "cubes":
        pts = [(f"gripper {c} cubes", {"n_cubes": c}, n)
               for c in range(1, 7) for n in args.num_envs]
        pts += [(f"arm {c} cubes", {"n_cubes": c, "variant": "arm"}, n)
                for c in (1, 6) for n in args.num_envs]
        return pts
    names = args.levers or list(LEVERS)
    unknown = [n for n in names if n not in LEVERS]
    if unknown:
        raise SystemExit(f"unknown lever(s) {unknown}; known: {list(LEVERS)}")
    return [(name, {"n_cubes": 6, **LEVERS[name]}, n) for name in names for n in args.num_envs]


def _mark(ok) -> str:
    return "-" if ok is None else ("ok" if ok else "FAIL")


def format_row(r: dict) -> str:
    """One line of the printed table."""
    tower = (f"{_mark(r.get('tower_ok'))} {1e3 * r['tower_drift_m']:.3f}mm"
             if "tower_ok" in r else "-")
    pick = (f"{_mark(r.get('pick_place_ok'))} {r['pick_place_success_rate']:.2f}"
            if "pick_place_ok" in r else "-")
    coll = f"{100 * r['collision_frac']:.0f}%/{100 * r['solve_frac']:.0f}%" if "collision_frac" in r else "-"
    return (f"{r['point'][:52]:<52} {r['num_envs']:>6} | {r['control_steps_per_s']:>15,.0f} | "
            f"{r['compile_s']:>6.1f}s | {(r['peak_gpu_bytes'] or 0) / 2**30:>5.2f} | "
            f"{tower:>14} | {pick:>9} | {coll:>9}" + ("" if r["finite"] else "  NaN!")
            + ("  (cut)" if r.get("timed_out") else ""))


HEADER = (f"{'point':<52} {'envs':>6} | {'control steps/s':>15} | compile | peakG | "
          f"{'tower_ok drift':>14} | {'pick_ok':>9} | coll/solve")


def write_csv(rows: list[dict], path: str) -> None:
    """The rows as CSV, columns ``ROW_FIELDS`` (missing values empty)."""
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(ROW_FIELDS), extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in ROW_FIELDS})


def build_parser() -> argparse.ArgumentParser:
    """The command line (also parsed by the tests on gpu_stacking.sh's commands)."""
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sweep", choices=("cubes", "levers"), default="cubes")
    p.add_argument("--levers", nargs="+", default=None, metavar="NAME",
                   help="with --sweep levers: only these LEVERS entries (default all)")
    p.add_argument("--combine", nargs="+", default=None, metavar="NAME",
                   help="one point combining these LEVERS entries (6 cubes)")
    p.add_argument("--point", nargs="*", default=None, metavar="KEY=VALUE",
                   help="one StackingConfig override set instead of a sweep")
    p.add_argument("--num-envs", type=int, nargs="+", default=[4096])
    p.add_argument("--impls", nargs="+", choices=("jax", "warp"), default=None,
                   help="measure every point on each of these physics backends (env option "
                        "impl; default: the point's own, jax)")
    p.add_argument("--steps", type=int, default=50, help="control steps per timed call")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--check-envs", type=int, default=None,
                   help="envs of the acceptance checks after timing (0: none; default 64 "
                        "for --sweep levers and --combine, else 0)")
    p.add_argument("--breakdown", action="store_true",
                   help="also time one physics step and its collision and solver parts")
    p.add_argument("--point-timeout", type=float, default=None,
                   help="seconds per point (its worker process); a cut point keeps its stages")
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results"))
    p.add_argument("--csv", action="store_true", help="also write the rows as CSV under --out")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.check_envs is None:
        levers = args.point is None and (args.combine or args.sweep == "levers")
        args.check_envs = 64 if levers else 0

    if args.worker is not None:
        ov = json.loads(args.worker)
        measure_point(ov, args.num_envs[0], args.steps, args.repeats, args.check_envs,
                      args.breakdown, emit=lambda row: print("RESULT " + json.dumps(row),
                                                             flush=True))
        return 0

    # no jax in this process: initialising the GPU here would take the memory the
    # worker processes need
    parent_process()
    kind = "point" if args.point is not None else "combo" if args.combine else args.sweep
    stem = f"stacking-physics-{kind}"
    rows, failed = [], 0
    print(HEADER, flush=True)
    for name, ov, n in _points(args):
        argv_ = ["--worker", json.dumps(ov), "--num-envs", str(n), "--steps", str(args.steps),
                 "--repeats", str(args.repeats), "--check-envs", str(args.check_envs)]
        row = run_point(argv_ + (["--breakdown"] if args.breakdown else []),
                        f"{name} ({n} envs)", args.point_timeout)
        if row is None:
            failed += 1
            continue
        r = {"point": name, **row}
        rows.append(r)
        print(format_row(r), flush=True)
        if args.out:  # rewrite after every point: a run cut short keeps what it measured
            record = {
                "benchmark": stem,
                "date": datetime.datetime.now(datetime.timezone.utc).isoformat(),
                "device": r["device"], "versions": versions(),
                "xla_flags": os.environ.get("XLA_FLAGS", ""), "check_envs": args.check_envs,
                "rows": rows,
            }
            path = write_record(record, args.out, stem)
            if args.csv:
                write_csv(rows, path[: -len(".json")] + ".csv")
    return 1 if failed or not rows else 0


if __name__ == "__main__":
    sys.exit(main())
