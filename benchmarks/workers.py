"""What every benchmark script shares: the measuring workers (a fresh process per point,
its own peak GPU memory), the JSON record, the versions, and the PPO config that
``throughput.py`` and ``speed.py`` measure. Imports no other benchmark (``throughput.py``
and ``speed.py`` both import this; neither imports the other for it).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time


def versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {}
    for pkg in ["jax", "jaxlib", "mujoco", "mujoco-mjx", "brax", "flax", "optax",
                "orbax-checkpoint"]:
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = "missing"
    out["python"] = sys.version.split()[0]
    return out


def peak_bytes() -> int | None:
    import jax

    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


PREALLOCATE = "XLA_PYTHON_CLIENT_PREALLOCATE"
WORKER_PREALLOCATE = os.environ.get(PREALLOCATE)  # what the workers get: the caller's


def parent_process() -> None:
    """Makes this process (one that starts measuring workers) take no GPU memory ahead:
    its config checks (the memory estimate asks the device for its limit) and device
    name would otherwise start the GPU backend, which preallocates most of the card and
    leaves a worker none (cuSolver then fails to create its handle). Call before JAX
    starts a backend; workers get the caller's own setting back (``worker_env``)."""
    os.environ[PREALLOCATE] = "false"


def worker_env(xla_flags: str = "") -> dict[str, str]:
    """The environment of a measuring worker: the caller's, with ``xla_flags`` added
    to ``XLA_FLAGS`` and without ``parent_process``'s no-preallocation setting."""
    env = dict(os.environ)
    env.pop(PREALLOCATE, None)
    if WORKER_PREALLOCATE is not None:
        env[PREALLOCATE] = WORKER_PREALLOCATE
    if xla_flags:
        env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {xla_flags}".strip()
    return env


def run_worker(script: str, argv: list[str], label: str, xla_flags: str = "",
               timeout: float | None = None) -> dict | None:
    """Runs ``script argv`` (a ``--worker`` call) in a fresh process (``worker_env``), so
    that its peak GPU memory is its own; returns its ``RESULT`` row, or None (its stderr
    printed) when it failed or ran past ``timeout`` seconds."""
    try:
        proc = subprocess.run([sys.executable, os.path.abspath(script), *argv],
                              capture_output=True, text=True, check=False,
                              env=worker_env(xla_flags), timeout=timeout)
    except subprocess.TimeoutExpired:
        print(f"{label}: timed out after {timeout:.0f} s", file=sys.stderr, flush=True)
        return None
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode or not lines:
        print(f"{label} failed:\n{proc.stderr[-3000:]}", file=sys.stderr, flush=True)
        return None
    return json.loads(lines[-1][len("RESULT "):])


def write_record(record: dict, out_dir: str, stem: str) -> str:
    """Writes ``record`` to ``out_dir/<stem>-<device>-<date>.json``; returns the path."""
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, f"{stem}-{record['device'].replace(' ', '_')}-"
                                 f"{record['date'][:10]}.json")
    with open(path, "w") as f:
        json.dump(record, f, indent=2)
    return path


def bench_config(env_name: str, num_envs: int, unroll: int, iterations: int, minibatches: int,
                 epochs: int, scale: str = "gpu", hidden: tuple[int, ...] | None = None,
                 env_options: tuple[str, ...] = ()):
    """The ``TrainConfig`` one point measures: the ``scale`` preset of ``env_name`` run
    as PPO with the given batch shape and env options; ``hidden`` (if given) replaces
    both MLPs' hidden layer sizes."""
    import jax

    import envs_mjx
    from pair_jax import config, presets
    from pair_jax.env_options import env_overrides

    cfg = presets.preset(env_name, scale)
    changes = {
        "algo": "ppo", "ppo.num_envs": num_envs, "ppo.unroll_length": unroll,
        "ppo.num_minibatches": minibatches, "ppo.num_epochs": epochs,
        "run.iterations_per_call": iterations, "run.progress": False,
        "env_options": tuple(env_options),
    }
    if hidden:
        changes.update({"network.policy_hidden": tuple(hidden), "network.value_hidden": tuple(hidden)})
    cfg = config.replace(cfg, **changes)
    if cfg.curriculum.enabled:  # one level per entry of the env's task_params
        env = envs_mjx.make(env_name, **env_overrides(cfg.env, cfg.env_options))
        levels = jax.eval_shape(env.default_task_params).shape[0]
        cfg = config.replace(cfg, **{"curriculum.n_levels": levels})
    return cfg.validate()


def compile_step(program, ts):
    """``(step, compile seconds)``: ``program``'s step compiled ahead of time for states
    shaped like ``ts`` (so compilation is timed apart from the calls); ``step(ts)`` returns
    what ``program.jit_step`` does."""
    t0 = time.perf_counter()
    compiled = program.jit_step.lower(*program.step_args(ts)).compile()
    return (lambda t: compiled(*program.step_args(t))), time.perf_counter() - t0


def timed(fn, *args, repeats: int):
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
