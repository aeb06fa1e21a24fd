"""The physics backend option ``impl`` (``envs_mjx.physics``): JAX (default) or MuJoCo Warp.

Backend-neutral parts (options, validation, the overflow message and stop, the batch the
pool is sized from, the data's own ``where``) run everywhere; the Warp parts skip where
``warp-lang`` is not installed (``pip install 'mujoco-mjx[warp]'``). Under Warp on the
CPU: the env contract of every MJX env, trajectories against the JAX backend, overflow
detection, seeds vmapped around envs, and (slow) the stacking acceptance checks and tiny
training calls.

Trajectory tolerance (measured on the CPU, 4 envs, uniformly random actions, 10 control
steps): Push and PointMaze agree to float32 rounding (max |qpos| difference 1.5e-8 and
9.5e-7; tolerance 1e-5); stacking (2 cubes) within 5.2e-3 m of qpos (tolerance 2e-2: the
cubes' contacts are solved by different code, so they settle slightly differently);
AntMaze diverges (its Newton solver runs one iteration, so the contact forces differ
between the implementations: 9.6e-3 after the first control step, 0.48 after ten), so only
its first control step is compared (tolerance 5e-2).
"""

from __future__ import annotations

import dataclasses
import io
import os
import shlex
import subprocess
import sys
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx
from envs_mjx import physics
from envs_mjx.wrappers import AutoReset
from pair_jax import config
from pair_jax.blocks.rollout import Transition, episode_stats
from pair_jax.env_options import (env_config_class, env_overrides, physics_batch,
                                  with_physics_batch)
from pair_jax.errors import ConfigError
from pair_jax.run import loop
from pair_jax.trainers import checks as trainer_checks
from tests import one_lane

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WARP = physics.warp_installed()
needs_warp = pytest.mark.skipif(not WARP, reason="warp-lang is not installed")


# --------------------------------------------------------- backend-neutral
def test_every_mjx_env_takes_the_backend_options():
    for name in ("push", "antmaze", "pointmaze", "stacking"):
        fields = {f.name: f.default for f in dataclasses.fields(env_config_class(name))}
        assert fields["impl"] == "jax" and fields["warp_worlds"] == 0, name
        assert fields["warp_contacts"] == 0 and fields["warp_njmax"] == 0, name


def test_bad_backend_options_are_one_line_naming_the_option():
    cfg = config.replace(config.TrainConfig(env="push"), env_options=("impl=mujoco",))
    with pytest.raises(ConfigError, match="impl"):
        env_overrides(cfg.env, cfg.env_options)
    with pytest.raises(ValueError, match="warp_contacts"):
        envs_mjx.make("push", warp_contacts=-1)
    with pytest.raises(ValueError, match="warp_graph_mode"):
        envs_mjx.make("push", warp_graph_mode="cuda")
    if not WARP:
        with pytest.raises(ValueError, match="warp-lang"):
            envs_mjx.make("push", impl="warp")


def test_jax_backend_states_are_unchanged():
    env = envs_mjx.make("push")
    assert env.physics.impl == "jax" and env.physics.naconmax == 0
    state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    assert physics.OVERFLOW_KEY not in state.info


def test_the_pool_is_sized_from_the_runs_largest_batch():
    cfg = config.replace(config.TrainConfig(env="push"), **{
        "ppo.num_envs": 8, "run.eval_episodes": 16, "pair.stores.failure_capacity": 4,
        "pair.warm_start.num_envs": 2, "run.num_seeds": 3})
    assert physics_batch(cfg) == 3 * 16
    assert physics_batch(config.replace(cfg, **{"pair.stores.failure_capacity": 64})) == 3 * 64
    assert physics_batch(config.replace(cfg, **{"pair.stores.failure_capacity": 64,
                                                "pair.reduction.chunk": 8})) == 3 * 16
    assert with_physics_batch(cfg, {"impl": "warp"}) == {"impl": "warp", "warp_worlds": 48}
    assert with_physics_batch(cfg, {"impl": "warp", "warp_worlds": 5})["warp_worlds"] == 5
    assert with_physics_batch(cfg, {}) == {}


def test_overflow_is_a_stop_naming_the_option():
    assert "warp_contacts" in physics.overflow_message(physics.CONTACTS)
    assert "warp_njmax" in physics.overflow_message(physics.ROWS)
    good = {"finite_obs": True, "finite_params": True, "loss/total": 1.0}
    loop.check_finite(good, 3)
    loop.check_finite({**good, "finite_contacts": True, "finite_rows": True}, 3)
    with pytest.raises(physics.CapacityError, match="raise env option warp_contacts") as e:
        loop.check_finite({**good, "finite_contacts": False, "finite_rows": True}, 3, lane="seed 1")
    assert "\n" not in str(e.value) and "seed 1" in str(e.value)
    with pytest.raises(physics.CapacityError, match="raise env option warp_njmax"):
        loop.check_finite({**good, "finite_contacts": True, "finite_rows": False}, 3)


def test_episode_stats_flags_the_overflow_only_under_warp():
    z = jnp.zeros((2, 3))
    tr = Transition(obs=z, action=z, log_prob=z, reward=z, success=z, truncation=z, done=z,
                    next_obs=z, achieved_goal=z)
    assert "finite_contacts" not in episode_stats(tr)
    bits = jnp.zeros((2, 3), jnp.int32).at[1, 2].set(physics.ROWS)
    stats = episode_stats(tr.replace(physics_overflow=bits))
    assert bool(stats["finite_contacts"].value) and not bool(stats["finite_rows"].value)


def test_auto_reset_merges_with_the_datas_own_where():
    """The JAX backend's merge is the tree-wide where it always was."""
    env = envs_mjx.make("push", episode_length=1)
    auto = AutoReset(env)
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    state = jax.vmap(auto.reset)(keys)
    fresh = jax.vmap(env.reset)(jax.vmap(lambda k: jax.random.split(k)[1])(
        state.info["rng"]))
    done = jnp.array([True, False, True])
    merged = jax.vmap(physics.select)(done, fresh.pipeline_state, state.pipeline_state)
    ref = jax.tree.map(lambda a, b: jnp.where(done.reshape((3,) + (1,) * (a.ndim - 1)), a, b),
                       fresh.pipeline_state, state.pipeline_state)
    jax.tree.map(np.testing.assert_array_equal, merged, ref)


def test_warp_refuses_several_devices():
    fake = SimpleNamespace(physics=physics.Physics("warp", None, None, 4, 8, 8))
    cfg = config.TrainConfig(env="push")
    assert trainer_checks.backend_problem(cfg.parallel, SimpleNamespace(physics=None)) is None
    assert trainer_checks.backend_problem(config.replace(
        cfg, **{"parallel.num_devices": 1}).parallel, fake) is None
    line = trainer_checks.backend_problem(config.replace(
        cfg, **{"parallel.num_devices": 2}).parallel, fake)
    assert "parallel.num_devices" in line and "impl=warp" in line


# ------------------------------------------------------------------ Warp
ENVS = {"push": {}, "pointmaze": {}, "antmaze": {}, "stacking": {"n_cubes": 2}}
B = 4


@pytest.fixture(scope="module")
def rollouts():
    """Per env and backend: 10 control steps of 4 envs under the same random actions
    (qpos, qvel, observations, overflow bits, final state)."""
    pytest.importorskip("warp")
    out = {}
    for name, kw in ENVS.items():
        for impl in ("jax", "warp"):
            env = envs_mjx.make(name, impl=impl, warp_worlds=B, **kw)
            state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), B))
            acts = jax.random.uniform(jax.random.PRNGKey(1), (10, B, env.action_size),
                                      minval=-1, maxval=1)

            def roll(st, acts, env=env):
                def body(s, a):
                    s = jax.vmap(env.step)(s, a)
                    return s, (s.pipeline_state.qpos, s.obs,
                               s.info.get(physics.OVERFLOW_KEY, jnp.zeros(B, jnp.int32)))
                return jax.lax.scan(body, st, acts)

            final, (qpos, obs, bits) = jax.jit(roll)(state, acts)
            out[name, impl] = SimpleNamespace(env=env, start=state, final=final,
                                              qpos=np.asarray(qpos), obs=np.asarray(obs),
                                              bits=np.asarray(bits))
    return out


@needs_warp
@pytest.mark.parametrize("name", list(ENVS))
def test_warp_env_contract(rollouts, name):
    r = rollouts[name, "warp"]
    assert r.env.physics.warp and r.env.physics.naconmax == B * r.env.physics.contacts
    assert np.isfinite(r.obs).all()
    assert (r.bits == 0).all()  # the default capacities hold
    assert r.start.info[physics.OVERFLOW_KEY].shape == (B,)
    assert r.obs.shape == (10, B, r.env.observation_size)
    # the shared contact pool is not batched; per-world fields are
    assert r.final.pipeline_state._impl.contact__dist.shape == (r.env.physics.naconmax,)
    assert r.final.pipeline_state.qpos.shape[0] == B
    one = physics.take(r.final, 1)
    np.testing.assert_array_equal(one.obs, r.final.obs[1])
    assert one.pipeline_state._impl.contact__dist.shape == (r.env.physics.naconmax,)
    snap = jax.vmap(r.env.snapshot)(r.final)
    restored = jax.jit(jax.vmap(r.env.restore))(snap, r.final.info["goal"])
    np.testing.assert_allclose(restored.obs, r.final.obs, atol=1e-6)


#: name -> (control steps compared, qpos tolerance); see the module docstring
TOLERANCE = {"push": (10, 1e-5), "pointmaze": (10, 1e-5), "stacking": (10, 2e-2),
             "antmaze": (1, 5e-2)}


@needs_warp
@pytest.mark.parametrize("name", list(ENVS))
def test_warp_trajectories_match_jax(rollouts, name):
    steps, tol = TOLERANCE[name]
    a, b = rollouts[name, "jax"], rollouts[name, "warp"]
    np.testing.assert_allclose(a.start.obs, b.start.obs, atol=1e-6)
    diff = np.abs(a.qpos[:steps] - b.qpos[:steps]).max()
    assert diff < tol, (name, diff)


@needs_warp
def test_auto_reset_and_seeds_vmapped_around_envs_under_warp():
    """AutoReset's merge and a leading seed axis (nested vmap) with the shared pool."""
    env = envs_mjx.make("push", impl="warp", warp_worlds=2 * B, episode_length=2)
    auto = AutoReset(env)
    keys = jax.random.split(jax.random.PRNGKey(0), 2 * B).reshape(2, B, 2)
    reset = jax.jit(jax.vmap(jax.vmap(auto.reset)))
    step = jax.jit(jax.vmap(jax.vmap(auto.step)))
    state = reset(keys)
    actions = jnp.ones((2, B, 2))
    s1 = step(state, actions)
    s2 = step(s1, actions)  # every episode ended: all fresh tasks
    assert bool((s2.done == 1).all()) and bool((s2.info["steps"] == 0).all())
    assert not np.allclose(s2.info["goal"], state.info["goal"])
    # the seeds' call equals one flat batch of the same envs
    flat = jax.jit(jax.vmap(auto.step))(_flatten(state), actions.reshape(2 * B, 2))
    np.testing.assert_allclose(flat.obs.reshape(2, B, -1), s1.obs, atol=1e-6)


def _flatten(state):
    """A ``[S, B]`` batch of states as ``[S * B]`` (the shared pool kept whole)."""
    def flat(path, x):
        name = physics._field(path)
        if name is not None and name in physics._SHARED:
            return x
        return x.reshape((x.shape[0] * x.shape[1],) + x.shape[2:])
    return jax.tree_util.tree_map_with_path(flat, state)


@needs_warp
@pytest.mark.parametrize("option, bit, worlds", [("warp_contacts", physics.CONTACTS, 1),
                                                 ("warp_njmax", physics.ROWS, B)])
def test_warp_overflow_is_detected(option, bit, worlds):
    """A cube resting on the table (4 contacts a world) against a pool of 1 for all 4
    worlds, or 1 constraint row a world."""
    env = envs_mjx.make("stacking", impl="warp", n_cubes=1, warp_worlds=worlds, **{option: 1})
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), B))
    state = jax.jit(jax.vmap(env.step))(state, jnp.zeros((B, env.action_size)))
    bits = int(np.bitwise_or.reduce(np.asarray(state.info[physics.OVERFLOW_KEY])))
    assert bits == bit, bits
    assert f"raise env option {option}" in env.physics.message(bits)


@needs_warp
@pytest.mark.slow  # about 4 minutes: Warp's kernels are slow on the CPU
@pytest.mark.xfail(strict=True, reason=(
    "measured on the CPU, 2026-12-17: under Warp the 6-cube tower's top cube bounces on its "
    "4 corner contacts, tilts and falls at some tower positions ((0.42, 0.0): drift 0.25 m; "
    "(0.45, 0.0) holds), which MJX-JAX and MuJoCo C hold; pick-and-place 1 of 4"))
def test_stacking_acceptance_checks_pass_under_warp():
    from envs_mjx.stacking import checks

    env = envs_mjx.make("stacking", impl="warp", warp_worlds=4)
    m = checks.acceptance(env, batch=4)
    assert m["pick_place_ok"] and m["tower_ok"] and m["finite"], m


@needs_warp
@pytest.mark.slow  # a training program compiled for each env
@pytest.mark.parametrize("env_name", ["push", "pointmaze", "stacking"])  # antmaze: below
def test_tiny_training_call_under_warp(env_name):
    from pair_jax import presets
    from pair_jax.run.build import make_trainer

    options = {"stacking": ("impl=warp", "n_cubes=2", "horizon_short=2")}.get(
        env_name, ("impl=warp", "episode_length=4"))
    changes = {"env_options": options, "ppo.num_envs": 4, "ppo.unroll_length": 4,
               "ppo.num_minibatches": 2, "ppo.num_epochs": 1, "run.progress": False,
               "run.eval_every": 0, "algo": "ppo"}
    if env_name == "stacking":
        changes.update({"network.token_width": 16, "curriculum.window": 8,
                        "curriculum.min_episodes": 8})
    trainer = make_trainer(config.replace(presets.preset(env_name, "cpu"), **changes))
    assert trainer.env.physics.warp and trainer.env.physics.worlds == physics_batch(
        trainer.cfg)
    ts, m = one_lane.step(trainer, one_lane.start(trainer, 0))
    m = jax.device_get(m)
    assert bool(m["finite_obs"]) and bool(m["finite_contacts"]) and bool(m["finite_rows"])
    loop.check_finite(m, 1)


@needs_warp
@pytest.mark.slow
def test_training_stops_on_overflow_naming_the_option(tmp_path):
    from pair_jax import presets

    # the ant's joint limits and feet need more than 1 constraint row (Push's puck, at
    # rest, touches nothing)
    cfg = config.replace(presets.preset("antmaze", "cpu"), **{
        "env_options": ("impl=warp", "episode_length=4", "warp_njmax=1"),
        "ppo.num_envs": 4, "ppo.unroll_length": 4, "ppo.num_minibatches": 2,
        "ppo.num_epochs": 1, "run.progress": False, "run.eval_every": 0, "algo": "ppo",
        "run.total_env_steps": 16, "run.runs_dir": str(tmp_path)})
    with pytest.raises(physics.CapacityError, match="raise env option warp_njmax"):
        loop.train(cfg, out=io.StringIO())


# ------------------------------------------------- the GPU job's code paths
def _benchmarks():
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import stacking_physics
    import throughput
    return stacking_physics, throughput


def test_gpu_warp_script_parses_and_dry_runs(tmp_path):
    """benchmarks/gpu_warp.sh: every command it would run is a valid command line of the
    benchmark it calls, bounded, writing under $OUT; the wheel's split and stash."""
    sp, tp = _benchmarks()
    script = os.path.join(ROOT, "benchmarks", "gpu_warp.sh")
    subprocess.run(["bash", "-n", script], check=True)
    env = {**os.environ, "OUT": str(tmp_path / "out"), "DRY_RUN": "1", "PYTHON": sys.executable,
           "PARTS": "stack_4096_jax stack_4096_warp stack_16384 antmaze_4096 graph_modes"}
    subprocess.run(["bash", script, "run"], check=True, env=env, capture_output=True, timeout=60)
    cmds = [shlex.split(ln[4:]) for ln in open(tmp_path / "out" / "log.txt")
            if ln.startswith("CMD ")]
    assert len(cmds) == 7, cmds
    for argv in cmds:
        i = next(k for k, a in enumerate(argv) if a.endswith(".py"))
        parser = sp.build_parser() if argv[i].endswith("stacking_physics.py") else \
            tp.build_parser()
        args = parser.parse_args(argv[i + 1:])
        assert args.out.startswith(str(tmp_path / "out"))
        if argv[i].endswith("stacking_physics.py"):
            assert args.point_timeout and args.csv
    sweeps = [sp.build_parser().parse_args(c[2:]) for c in cmds[:3]]
    assert [a.impls for a in sweeps] == [["jax"], ["warp"], ["jax", "warp"]]
    assert [a.check_envs for a in sweeps] == [64, 64, 0]
    assert sweeps[2].num_envs == [16384]
    assert [("impl=jax" in c, "impl=warp" in c) for c in cmds[3:5]] == [(True, False),
                                                                        (False, True)]
    # the wheel in parts and back
    wheel = tmp_path / "fake_wheel-1.0-py3-none-any.whl"
    wheel.write_bytes(os.urandom(70 * 2**20))
    parts = {**os.environ, "PARTS_DIR": str(tmp_path / "parts"), "STASH": str(tmp_path / "st")}
    subprocess.run(["bash", script, "split", str(wheel)], check=True, env=parts,
                   capture_output=True)
    assert sorted(os.listdir(tmp_path / "parts")) == ["SHA256", "part-aa", "part-ab", "part-ac"]
    subprocess.run(["bash", script, "stash"], check=True, env=parts, capture_output=True)
    joined = b"".join(open(tmp_path / "st" / p, "rb").read()
                      for p in ("part-aa", "part-ab", "part-ac"))
    assert joined == wheel.read_bytes()


def test_stacking_points_repeat_per_backend():
    sp, _ = _benchmarks()
    args = sp.build_parser().parse_args(["--sweep", "cubes", "--impls", "jax", "warp"])
    points = sp._points(args)
    assert len(points) == 2 * 8 and points[0][1]["impl"] == "jax" and points[1][1]["impl"] == "warp"
    assert points[1][0].endswith("[warp]")
    assert all("impl" not in ov for _, ov, _ in sp._points(sp.build_parser().parse_args([])))


@needs_warp
@pytest.mark.slow  # the benchmark's worker under Warp: timing, breakdown skipped, checks
def test_stacking_benchmark_worker_under_warp(capfd):
    sp, _ = _benchmarks()
    rows = []
    row = sp.measure_point({"n_cubes": 2, "impl": "warp"}, num_envs=1, steps=2, repeats=1,
                           check_envs=2, with_breakdown=True, emit=rows.append)
    assert [r["stage"] for r in rows] == ["timed", "checked"]
    assert row["impl"] == "warp" and row["breakdown"] == "skipped (impl=warp)"
    assert row["control_steps_per_s"] > 0 and "tower_ok" in row and "pick_place_ok" in row
    assert "breakdown: skipped (impl=warp" in capfd.readouterr().err


@needs_warp
@pytest.mark.slow  # AntMaze's physics and PPO under Warp, as the GPU job's throughput part
def test_antmaze_throughput_point_under_warp():
    _, tp = _benchmarks()
    row = tp.bench_point("antmaze", 2, 2, 1, 1, 1, 1, 2, scale="cpu",
                         env_options=("impl=warp",))
    assert row["physics_steps_per_s"] > 0 and row["e2e_steps_per_s"] > 0


# ------------------------------------------------------------------ render
@pytest.mark.parametrize("impl", ["jax", pytest.param("warp", marks=needs_warp)])
def test_render_frames_are_host_states_of_either_backend(impl):
    """``render.run_episodes`` (no OpenGL needed): per episode ``length + 1`` host MjData
    whose qpos are the episode's and whose kinematics are computed (xpos of the puck's
    body at its qpos)."""
    import mujoco

    from pair_jax import presets, render
    from pair_jax.run.build import make_trainer

    options = ("episode_length=3",) + (("impl=warp",) if impl == "warp" else ())
    cfg = config.replace(presets.preset("push", "cpu"), **{
        "env_options": options, "ppo.num_envs": 2, "ppo.unroll_length": 2,
        "ppo.num_minibatches": 1, "run.progress": False, "algo": "ppo"})
    trainer = make_trainer(cfg)
    params = trainer.seed_state(one_lane.start(trainer, 0), 0).params
    eps = render.run_episodes(trainer.env, trainer.nets, params, jax.random.PRNGKey(1),
                              num_episodes=2, max_steps=3)
    model = trainer.env.mj_model
    puck = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "puck")
    for frames, length in zip(eps.data, eps.lengths):
        assert len(frames) == int(length) + 1
        for d in frames:
            np.testing.assert_allclose(d.xpos[puck][:2], d.qpos[2:4] + model.body_pos[puck][:2],
                                       atol=1e-6)
    assert not np.allclose(eps.data[0][0].qpos, eps.data[1][0].qpos)  # two fresh tasks
