"""How often stacking's two rest checks disagree (issue 26, item 6).

The original decides that the target cube is at rest by simulating 50 more physics
steps (1/240 s each) on a copy of the state and asking that it moved less than 1 mm
(``rest_check="simulate"``, ``Stacking.rests_by_simulation_all``); the cheap check
(``rest_check="velocity"``) asks that its linear and angular speed stayed below
``rest_lin_speed`` / ``rest_ang_speed`` over the last control step. This rolls out a
batch of the velocity env and, at every control step, evaluates both on the same
state, for the target cube and for every present cube:

* ``scripted``: the scripted pick-and-place of ``checks.scripted_layouts`` (towers
  built, cubes carried and released);
* ``noisy``: the same script with 30% random actions (near-misses: cubes dropped
  off-centre, towers bumped);
* ``random``: uniform random actions from the env's own random tasks;
* ``constructed``: held still from hand-made towers whose top cube sits centred,
  2 cm off-centre (it stays), 3 cm off-centre (it tips) or 1 cm above (it drops).

Usage (CPU, a few minutes of compilation): ``python benchmarks/rest_check_agreement.py
--batch 32 --chunks 2`` prints one JSON object: per group, the states compared, the
disagreements (velocity says rest and simulation not, and the reverse), and the same
restricted to states where rest decides success (the target in place and the hand
clear of the goal).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

GROUPS = ("scripted", "noisy", "random", "constructed")
"""the rollout groups, a quarter of the batch each"""


def constructed_layouts(env):
    """Towers of 3 held still: top cube centred, 2 cm and 3 cm off-centre, 1 cm above."""
    import jax.numpy as jnp

    from envs_mjx.stacking import checks
    from envs_mjx.stacking.tasks import tower_height

    base = checks.layout(env, (0.45, 0.0), 2, [(0.3, 0.15), (0.35, -0.15), (0.55, 0.15)])
    top = 2  # the first free cube becomes the tower's top
    out = []
    for dx, dz in ((0.0, 0.0), (0.02, 0.0), (0.03, 0.0), (0.0, 0.01)):
        pos = jnp.array([0.45 + dx, 0.0, float(tower_height(2)) + dz], jnp.float32)
        out.append(base.replace(cube_pos=base.cube_pos.at[top].set(pos),
                                target=jnp.asarray(top, jnp.int32)))
    return out


def make_program(env, horizon: int):
    """``(state, script, mode [B], key) -> (state, script, out)`` jitted: each env acts by
    its mode (``checks.make_rollout``'s SCRIPTED, RANDOM, HOLD, NOISY), then both rest
    checks are taken on the state reached. ``out [horizon, B]``: ``vel``, ``sim`` (target
    cube), ``vel_all``, ``sim_all`` ``[.., n]`` and ``present [.., n]``, ``decisive``
    (target in place and hand clear: rest decides success)."""
    import jax.numpy as jnp

    from envs_mjx.stacking import checks

    def observe(state):
        target = env.goal_id(state.info["goal"])
        vel_all = state.info["cube_rest"] > 0.5
        sim_all = env.rests_by_simulation_all(state.pipeline_state)
        goal = state.info["goal"]
        in_place = env.reward(state.info["achieved_goal"], goal) > 0.5
        clear = jnp.linalg.norm(state.obs[:3] - goal[:3]) > env.config.eef_clearance
        return {"vel": vel_all[target], "sim": sim_all[target], "vel_all": vel_all,
                "sim_all": sim_all, "present": state.info["cube_mask"] > 0.5,
                "decisive": in_place & clear}

    return checks.make_rollout(env, horizon, observe)


def counts(vel, sim, mask) -> dict:
    """Agreement of two boolean arrays over ``mask``."""
    import numpy as np

    vel, sim, mask = (np.asarray(x, bool) for x in (vel, sim, mask))
    return {"states": int(mask.sum()),
            "vel_rest_sim_not": int((vel & ~sim & mask).sum()),
            "sim_rest_vel_not": int((~vel & sim & mask).sum()),
            "both_rest": int((vel & sim & mask).sum())}


def measure(batch: int, chunks: int, horizon: int, seed: int = 0, **env_options) -> dict:
    """Rolls the four groups out (``batch`` envs, ``chunks`` x ``horizon`` control steps)
    and counts where the two checks disagree, per group and in all."""
    import jax
    import numpy as np

    from envs_mjx.stacking import Stacking, checks

    if batch % len(GROUPS):
        raise ValueError(f"batch: must be a multiple of {len(GROUPS)}, got {batch}")
    env = Stacking(**env_options)
    q = batch // len(GROUPS)
    key = jax.random.PRNGKey(seed)
    scripted = checks.tile(checks.scripted_layouts(env), q)
    _, s_state = checks.start_states(env, scripted + scripted, key)
    _, c_state = checks.start_states(env, checks.tile(constructed_layouts(env), q),
                                     jax.random.fold_in(key, 1))
    r_state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.fold_in(key, 2), q))
    state = jax.tree.map(lambda *x: jax.numpy.concatenate(x), s_state, r_state, c_state)
    # order of the batch: scripted, noisy (scripted layouts), random, constructed (hold)
    modes = np.repeat([checks.SCRIPTED, checks.NOISY, checks.RANDOM, checks.HOLD], q)
    t0 = time.time()
    _, out = checks.run(make_program(env, horizon), state, modes, jax.random.fold_in(key, 3),
                        chunks)
    wall = time.time() - t0
    group = np.repeat(np.arange(len(GROUPS)), q)[None, :]
    result = {"batch": batch, "control_steps": chunks * horizon, "wall_s": round(wall, 1),
              "device": jax.devices()[0].device_kind, "env_options": env_options}
    for g, name in enumerate((*GROUPS, "all")):
        m = (group == g) if name != "all" else np.ones_like(group, bool)
        m = np.broadcast_to(m, out["vel"].shape)
        mall = m[..., None] & out["present"]
        result[name] = {
            "target": counts(out["vel"], out["sim"], m),
            "target_decisive": counts(out["vel"], out["sim"], m & out["decisive"]),
            "every_cube": counts(out["vel_all"], out["sim_all"], mall),
        }
    return result


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=32, help="envs (a multiple of 4)")
    p.add_argument("--chunks", type=int, default=2, help="rollout calls")
    p.add_argument("--horizon", type=int, default=32, help="control steps per call")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n-cubes", type=int, default=None,
                   help="cubes in the scene (default: the env's 6; the towers need 4)")
    args = p.parse_args(argv)
    options = {} if args.n_cubes is None else {"n_cubes": args.n_cubes}
    print(json.dumps(measure(args.batch, args.chunks, args.horizon, args.seed, **options),
                     indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
