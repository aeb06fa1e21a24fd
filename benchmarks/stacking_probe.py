"""Can stacking's level 1 be solved in the env PAIR trains on? A CPU probe (issue 43).

PAIR ran 1e7 samples of the stacking GPU preset at curriculum level 1 with success
0.000 throughout. This probe builds the preset's env exactly as the trainer does
(``pair_jax.presets.preset("stacking", "gpu")``, its ``env_options``,
``pair_jax.trainers.checks.make_env``) and steps it through the trainer's step (the
``AutoReset``-wrapped env of ``pair_jax.blocks.rollout``), one episode per env, with
these actors (``MODES``):

* ``scripted``: ``scripts.script_step``, the env's scripted pick-and-place (started in
  LIFT when the target starts in the gripper, ``scripts.script_start``);
* ``reactive``: ``scripts.reactive_step``, the stateless scripted controller of any
  level (it builds the base first when the goal needs one);
* ``random``: uniform random action bins;
* ``open_up``: open the gripper for 3 steps, then move straight up;
* ``policy_det`` / ``policy_sample``: the preset's policy at initialisation (the
  trainer's networks, ``trainers.parts.default_networks``), its mode and a sample.

Rows are split by curriculum level (every episode of a row at that level: the task
parameters one-hot) and by the start: ``gripper`` (the target starts between the
fingers, ``scripts.target_held``) or ``table``. Each failed episode is charged to the
first success condition that fails at its last step: ``place`` (the target more than
``goal_threshold`` from the goal), ``eef`` (the eef within ``eef_clearance`` of the
goal), ``rest`` (in place and clear, not at rest: success is their product, so a
failed episode in place and clear failed the rest check).

Usage (CPU; the rollout program compiles in minutes): ``python
benchmarks/stacking_probe.py --envs 32 --levels 1 2 --json out.json --markdown out.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

MODES = ("scripted", "reactive", "random", "open_up", "policy_det", "policy_sample")
"""the actors, in the order of the table's rows"""
SCRIPTED, REACTIVE, RANDOM, OPEN_UP, POLICY_DET, POLICY_SAMPLE = range(len(MODES))
CONDITIONS = ("place", "eef", "rest")
"""success's conditions, in the order a failure is charged to the first that fails"""
OPEN_STEPS = 3
"""``open_up``: control steps spent opening before moving up"""


def probe_env(env_options: tuple[str, ...] = ()):
    """``(env, cfg)``: the stacking GPU preset's env, built as the trainer builds it, with
    ``env_options`` appended to the preset's."""
    import dataclasses

    from pair_jax.presets import preset
    from pair_jax.trainers.checks import make_env

    cfg = preset("stacking", "gpu")
    cfg = dataclasses.replace(cfg, env_options=tuple(cfg.env_options) + tuple(env_options))
    return make_env(cfg), cfg


def open_up_bins(env, steps):
    """``open_up``'s bins ``[4]`` at episode step ``steps``: fingers open, still for
    ``OPEN_STEPS`` steps, then straight up at full speed."""
    import jax.numpy as jnp

    nb, mid = env.action_bins, (env.action_bins - 1) // 2
    up = jnp.where(steps >= OPEN_STEPS, nb - 1, mid)
    return jnp.stack([mid, mid, up, nb - 1]).astype(jnp.int32)


def make_program(env, nets, length: int):
    """A jitted ``(state, script, modes [B], params, key) -> out``: ``length`` steps of
    the auto-resetting env, every env acting by its mode; ``out`` holds ``[length, B]``
    per step ``success``, ``done`` and the true last observation ``final_obs``."""
    import jax
    import jax.numpy as jnp

    from envs_mjx.base import bins_to_action
    from envs_mjx.stacking import scripts
    from envs_mjx.wrappers import AutoReset

    auto, nb = AutoReset(env), env.action_bins

    def scripted_actions(state, script, modes, key):
        """Env actions ``[B, 4]`` of the script-like modes, and the scripts' next states."""
        def one(obs, steps, s, mode, k):
            bins_s, s = scripts.script_step(env, obs, s)
            by_mode = jnp.stack([bins_s, scripts.reactive_step(env, obs),
                                 jax.random.randint(k, (4,), 0, nb), open_up_bins(env, steps)])
            return bins_to_action(by_mode[jnp.minimum(mode, OPEN_UP)], nb), s

        keys = jax.random.split(key, modes.shape[0])
        return jax.vmap(one)(state.obs, state.info["steps"], script, modes, keys)

    @jax.jit
    def program(state, script, modes, params, key):
        def body(carry, k):
            st, sc = carry
            k1, k2 = jax.random.split(k)
            a_script, sc = scripted_actions(st, sc, modes, k1)
            _, a_det, _ = nets.act(params, st.obs, k2, True)
            _, a_smp, _ = nets.act(params, st.obs, k2, False)
            pick = modes[:, None]
            action = jnp.where(pick == POLICY_DET, a_det,
                               jnp.where(pick == POLICY_SAMPLE, a_smp, a_script))
            st = jax.vmap(auto.step)(st, action)
            fresh = jax.vmap(scripts.script_start, in_axes=(None, 0))(env, st.obs)
            sc = jax.tree.map(lambda f, o: jnp.where(st.done.reshape((-1,) + (1,) * (o.ndim - 1))
                                                     > 0.5, f, o), fresh, sc)
            out = {"success": st.info["success"], "done": st.done,
                   "final_obs": st.info["final_obs"]}
            return (st, sc), out

        _, out = jax.lax.scan(body, (state, script), jax.random.split(key, length))
        return out

    return program


def first_episodes(env, out: dict, start_obs) -> dict:
    """Per env (numpy ``[B]``), its first episode: ``ended``, ``success``, ``held``
    (started with the target in the gripper) and ``fail`` (the index into
    ``CONDITIONS`` of the first failed condition at its last step, -1 if it succeeded
    or did not end)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from envs_mjx.stacking import scripts

    done = np.asarray(out["done"]) > 0.5  # [T, B]
    b = done.shape[1]
    ended = done.any(axis=0)
    last = done.argmax(axis=0)
    rows = np.arange(b)
    success = (np.asarray(out["success"])[last, rows] > 0.5) & ended
    obs = jnp.asarray(np.asarray(out["final_obs"])[last, rows])
    goal = obs[:, -env.goal_size :]
    in_place = np.asarray(env.reward(env.achieved_goal(obs), goal)) > 0.5
    clear = np.asarray(jnp.linalg.norm(obs[:, :3] - goal[:, :3], axis=-1)
                       > env.config.eef_clearance)
    fail = np.where(~in_place, 0, np.where(~clear, 1, 2))
    fail = np.where(success | ~ended, -1, fail)
    held = np.asarray(jax.vmap(scripts.target_held, in_axes=(None, 0))(env, start_obs))
    return {"ended": ended, "success": success, "held": held, "fail": fail}


def summarize(episodes: dict, modes, levels) -> list[dict]:
    """Table rows: per level, start (``gripper`` / ``table``) and mode, the episodes,
    successes, success rate and the failures charged to each condition."""
    import numpy as np

    rows = []
    for level in sorted(set(int(x) for x in levels)):
        for start, held in (("gripper", True), ("table", False)):
            for m, name in enumerate(MODES):
                sel = (levels == level) & (modes == m) & (episodes["held"] == held)
                n = int(sel.sum())
                if n == 0:
                    continue
                succ = int(episodes["success"][sel].sum())
                row = {"level": level, "start": start, "mode": name, "episodes": n,
                       "successes": succ, "success_rate": succ / n,
                       "not_ended": int((~episodes["ended"][sel]).sum())}
                row.update({f"fail_{c}": int(np.sum(episodes["fail"][sel] == i))
                            for i, c in enumerate(CONDITIONS)})
                rows.append(row)
    return rows


def probe_batch(envs: int = 32, levels=(1, 2), seed: int = 0, modes=MODES):
    """The probe's batch: per env its level and mode (``[B]`` numpy each), ``envs``
    envs per (level, mode), levels outermost, and the reset, network and rollout keys."""
    import jax
    import numpy as np

    mode_ids = [MODES.index(m) for m in modes]
    lv = np.repeat(np.asarray(levels, np.int32), envs * len(mode_ids))
    md = np.tile(np.repeat(np.asarray(mode_ids, np.int32), envs), len(levels))
    k_net, k_reset, k_run = jax.random.split(jax.random.PRNGKey(seed), 3)
    return lv, md, {"net": k_net, "reset": jax.random.split(k_reset, len(lv)), "run": k_run}


def run_probe(envs: int = 32, levels=(1, 2), seed: int = 0, env_options=(), modes=MODES,
              select=None):
    """Runs the probe: ``envs`` episodes per (level, mode); returns ``(rows, meta,
    episodes)`` (``episodes``: ``first_episodes`` with each env's level, mode and
    index). ``select``: run only these envs of the batch (same tasks, to replay some)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from envs_mjx.stacking import scripts
    from envs_mjx.stacking.tasks import time_limit
    from envs_mjx.wrappers import AutoReset
    from pair_jax.trainers.parts import default_networks

    env, cfg = probe_env(tuple(env_options))
    nets = default_networks(cfg, env)
    lv, md, keys = probe_batch(envs, levels, seed, modes)
    index = np.arange(len(lv)) if select is None else np.asarray(select)
    lv, md, reset_keys = lv[index], md[index], keys["reset"][index]
    params = nets.init(keys["net"], env.observation_size)
    task_params = jax.nn.one_hot(jnp.asarray(lv) - 1, env.n_cubes)
    length = int(max(int(time_limit(level, env.config)) for level in levels))
    t0 = time.time()
    state = jax.jit(jax.vmap(AutoReset(env).reset))(reset_keys, task_params)
    script = jax.vmap(scripts.script_start, in_axes=(None, 0))(env, state.obs)
    program = make_program(env, nets, length)
    out = jax.block_until_ready(program(state, script, jnp.asarray(md), params, keys["run"]))
    seconds = time.time() - t0
    episodes = first_episodes(env, out, state.obs)
    started = np.asarray(state.info["n_to_stack"])
    assert np.array_equal(started, lv), "the one-hot task parameters set every level"
    meta = {"envs_per_cell": envs, "batch": len(lv), "levels": list(levels), "seed": seed,
            "steps": length, "env_options": list(cfg.env_options), "seconds": seconds,
            "backend": jax.default_backend()}
    episodes = {**episodes, "level": lv, "mode": md, "index": index, "out": out}
    return summarize(episodes, md, lv), meta, episodes


def markdown(rows: list[dict]) -> str:
    """The table as markdown."""
    head = ("| level | start | actor | episodes | success | rate | fail: place | eef | rest "
            "| not ended |\n|---|---|---|---|---|---|---|---|---|---|\n")
    return head + "".join(
        f"| {r['level']} | {r['start']} | {r['mode']} | {r['episodes']} | {r['successes']} "
        f"| {r['success_rate']:.2f} | {r['fail_place']} | {r['fail_eef']} | {r['fail_rest']} "
        f"| {r['not_ended']} |\n" for r in rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", type=int, default=32, help="episodes per (level, actor)")
    p.add_argument("--levels", type=int, nargs="+", default=[1, 2])
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--env-options", nargs="*", default=[],
                   help="KEY=VALUE appended to the preset's env options (rest_check=simulate)")
    p.add_argument("--json", help="write rows and metadata here")
    p.add_argument("--markdown", help="write the markdown table here")
    a = p.parse_args(argv)
    if os.environ.get("PAIR_JAX_CACHE"):  # the persistent compile cache, as the tests use
        import jax

        jax.config.update("jax_compilation_cache_dir", os.environ["PAIR_JAX_CACHE"])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    rows, meta, episodes = run_probe(a.envs, tuple(a.levels), a.seed, tuple(a.env_options),
                                     tuple(a.modes))
    failed = [{"index": int(i), "level": int(lv), "mode": MODES[m], "held": bool(h),
               "fail": CONDITIONS[f] if f >= 0 else "not ended"}
              for i, lv, m, h, s, f in zip(episodes["index"], episodes["level"],
                                           episodes["mode"], episodes["held"],
                                           episodes["success"], episodes["fail"]) if not s]
    table = markdown(rows)
    print(table)
    print(json.dumps(meta))
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"rows": rows, "meta": meta, "failed": failed}, f, indent=1)
    if a.markdown:
        with open(a.markdown, "w") as f:
            f.write(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
