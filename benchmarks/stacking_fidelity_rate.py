"""How often ``tests/test_stacking.py::test_fidelity_preset_4ms``'s assertions hold over
shifted copies of its layouts (issue 43, item 7), in runs of 4 envs (one compile).

Seed 0 is the test's own layouts; seed s > 0 shifts each layout's whole scene (base,
cubes, hand) by one uniform xy offset in +-``--shift`` m and each free cube by a further
+-``--jitter`` m. Per seed and env it prints whether the scripted pick-and-place
succeeded and the deepest cube-cube and hand-cube penetrations; per seed the held
cube's drift of the constructed layouts (the test's second rollout, unshifted, so it
repeats only to check run-to-run determinism).

    PAIR_JAX_CACHE=.jax_cache PYTHONPATH=. python benchmarks/stacking_fidelity_rate.py --seeds 8
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx import cpu_linalg
from envs_mjx.stacking import CUBE_DIM, ROBOT_DIM, Stacking, checks
from envs_mjx.stacking.checks import HOLD, SCRIPTED, make_rollout, stack_layouts


def _shifted(lay, rng: np.random.Generator, shift: float, jitter: float):
    d = rng.uniform(-shift, shift, 2).astype(np.float32)
    free = (np.asarray(lay.cube_mask) > 0.5) & (np.asarray(lay.base_mask) < 0.5)
    pos = np.asarray(lay.cube_pos).copy()
    pos[:, :2] += d
    pos[free, :2] += rng.uniform(-jitter, jitter, (int(free.sum()), 2)).astype(np.float32)
    eef = np.asarray(lay.eef).copy()
    eef[:2] += d
    return lay.replace(cube_pos=jnp.asarray(pos), eef=jnp.asarray(eef),
                       base_xy=lay.base_xy + jnp.asarray(d))


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seeds", type=int, default=8)
    p.add_argument("--first", type=int, default=0, help="the first seed")
    p.add_argument("--shift", type=float, default=0.02)
    p.add_argument("--jitter", type=float, default=0.005)
    p.add_argument("--hold", action="store_true", help="also repeat the held-cube rollout")
    p.add_argument("--json", default=None)
    a = p.parse_args()
    cache = __import__("os").environ.get("PAIR_JAX_CACHE")
    if cache:
        jax.config.update("jax_compilation_cache_dir", cache)
    cpu_linalg.cholesky_lowering_on_cpu(hlo=False)  # as tests/test_stacking.py
    hifi = Stacking(timestep=0.004, substeps=20, solver_iterations=6)
    rollout = make_rollout(hifi, 32)
    reset = jax.jit(jax.vmap(hifi.reset_task))
    base = checks.scripted_layouts(hifi)
    rows = []
    for s in range(a.first, a.first + a.seeds):
        t0 = time.time()
        rng = np.random.default_rng(s)
        lays = base if s == 0 else [_shifted(x, rng, a.shift, a.jitter) for x in base]
        lay = stack_layouts(lays)
        start, goal = jax.vmap(hifi.compose)(lay)
        state = reset(jax.random.split(jax.random.PRNGKey(3), 4), start, goal)
        _, out = checks.run(rollout, state, [SCRIPTED] * 4, jax.random.PRNGKey(3), 2)
        row = {
            "seed": s,
            "success": [bool(v) for v in out["success"].any(axis=0)],
            "pen_cubes": float(out["pen_cubes"].max()),
            "pen_hand": float(out["pen_hand"].max()),
        }
        if a.hold:
            from tests.test_stacking import _constructed_layouts  # noqa: PLC0415

            lay = stack_layouts(_constructed_layouts(hifi))
            start, goal = jax.vmap(hifi.compose)(lay)
            state = reset(jax.random.split(jax.random.PRNGKey(4), 4), start, goal)
            _, out = checks.run(rollout, state, [HOLD] * 4, jax.random.PRNGKey(4), 5)
            n = hifi.n_cubes
            pos = out["obs"][:, 0, ROBOT_DIM : ROBOT_DIM + CUBE_DIM * n].reshape(-1, n, CUBE_DIM)
            row["hold_drift"] = float(np.abs(pos[7:133, :, :3] - pos[7, :, :3]).max())
        row["wall_s"] = round(time.time() - t0, 1)
        rows.append(row)
        print(json.dumps(row), flush=True)
    ok = [all(r["success"]) and r["pen_cubes"] < 1e-3 and r["pen_hand"] < 3e-3 for r in rows]
    print(f"all four succeed and within the penetration bounds: {sum(ok)} of {len(rows)} seeds;"
          f" envs that succeed: {sum(sum(r['success']) for r in rows)} of {4 * len(rows)}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
