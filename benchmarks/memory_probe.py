"""The memory estimate (``pair_jax.run.memory``) beside XLA's own analysis of the compiled
step, for one run of an experiment, on this machine's backend; nothing is allocated (the
step is lowered on the abstract state) and nothing trains.

    PYTHONPATH=. python benchmarks/memory_probe.py antmaze-fig7 pair --seeds 3

Prints both totals and the estimate's parts, and writes
``benchmarks/results/memory-probe-<experiment>-<run>-<seeds>-<backend>.json``. XLA's
total is its arguments + outputs + temporaries - aliased (a donated input shares its
output's buffer). On the CPU it tells where the estimate misses; a GPU compiles its own
temporaries (2026-12-22: three PAIR lanes of antmaze-fig7 needed ~96 GiB on an H100,
where the CPU's analysis said 71 and the estimate 46).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
import time

import jax

from pair_jax.run import memory
from pair_jax.run.build import make_trainer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GiB = 2**30


def _runner():
    spec = importlib.util.spec_from_file_location("experiments_run",
                                                  os.path.join(ROOT, "experiments", "run.py"))
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def probe(cfg) -> dict:
    """``{"xla": {...}, "xla_total", "estimate": {part: GiB}, "estimate_total",
    "state", "compile_s"}`` in GiB for ``cfg``'s run."""
    trainer = make_trainer(cfg, check_memory=False)
    t0 = time.time()
    state = jax.eval_shape(trainer.program.init)
    analysis = trainer.program.jit_step.lower(*trainer.program.step_args(state)).compile() \
        .memory_analysis()
    xla = {k: getattr(analysis, f"{k}_size_in_bytes") / GiB
           for k in ("argument", "output", "temp", "alias")}
    parts = {k: v / GiB for k, v in memory.estimate(cfg, trainer=trainer).items()}
    return {"xla": xla, "xla_total": xla["argument"] + xla["output"] + xla["temp"] - xla["alias"],
            "estimate": parts, "estimate_total": sum(parts.values()),
            "state": sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(state)) / GiB,
            "compile_s": round(time.time() - t0, 1)}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("experiment", help="a name of experiments/run.py --list")
    p.add_argument("run", help="one of its runs (label)")
    p.add_argument("--seeds", type=int, default=1, help="lanes of the program")
    p.add_argument("--scale", default="gpu", choices=("cpu", "gpu"), help="preset scale")
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results"))
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    runner = _runner()
    exp = runner.EXPERIMENTS[args.experiment]
    run = next(r for r in exp.runs if r.label == args.run)
    rargs = runner.build_parser().parse_args([args.experiment, "--scale", args.scale,
                                              "--seeds", str(args.seeds)])
    result = probe(runner.run_config(args.experiment, exp, run, rargs, []))
    print(f"XLA ({jax.default_backend()}): {result['xla_total']:.2f} GiB "
          + ", ".join(f"{k} {v:.2f}" for k, v in result["xla"].items())
          + f"; estimate {result['estimate_total']:.2f} GiB; state {result['state']:.2f} GiB")
    for part, gib in sorted(result["estimate"].items(), key=lambda kv: -kv[1]):
        print(f"  {gib:8.2f} GiB  {part}")
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"memory-probe-{args.experiment}-{args.run}-{args.seeds}"
                                  f"-{jax.default_backend()}.json")
    with open(path, "w") as f:
        json.dump({"experiment": args.experiment, "run": args.run, "seeds": args.seeds,
                   "scale": args.scale, "backend": jax.default_backend(),
                   "device": jax.devices()[0].device_kind, "jax": jax.__version__,
                   "date": time.strftime("%Y-%m-%d"), **result}, f, indent=1)
    print("wrote", path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
