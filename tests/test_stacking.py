"""Tests of the stacking env (envs_mjx/stacking/).

MJX programs compile slowly on the CPU, so the physics runs in one compiled rollout
program (``envs_mjx.stacking.checks.make_rollout``: a scan of env steps over a batch
of 4, each env driven by the scripted controller, random bins or holding still), and the
module-scoped fixtures below run it a few times on purpose-built batches that the
tests then inspect: random play, scripted pick-and-place, constructed states
(resting 6-cube tower, cube held at the goal, falling target, cube dropped onto the
goal) and a snapshot/restore pair. Everything else (sampling, relabel, imagine) is
cheap and runs eagerly or in small jitted programs.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs_mjx
from envs_mjx.base import Snapshot, bins_to_action
from envs_mjx.stacking import (
    CUBE_DIM,
    CUBE_SYMMETRIES,
    HALF,
    PARK,
    ROBOT_DIM,
    WORKSPACE_HIGH,
    WORKSPACE_LOW,
    Stacking,
    StackingConfig,
    PANDA_HOME,
    canonical_cube_quat,
    dls_ik,
    panda_fk,
    quat_mul,
    quat_to_euler,
    time_limit,
    tower_height,
)


from envs_mjx.stacking import checks
from envs_mjx.stacking.checks import (
    HOLD,
    NOISY,
    RANDOM,
    SCRIPTED,
    layout,
    make_rollout,
    stack_layouts,
)


# ----------------------------------------------------------------- constants
@pytest.fixture(scope="module", autouse=True)
def lapack_cholesky():
    """This module's physics on JAX's LAPACK Cholesky, as JAX lowers it by default.
    envs_mjx lowers the CPU's Cholesky through the HLO op (a batched LAPACK call hangs 2
    CPU threads, tests/test_cpu_cholesky.py); the two factorisations agree to float32
    rounding (tested there), but random play is chaotic and takes other paths on each, so
    the random-play bounds (checks.py) were measured on both. B = 4 is far below the
    batch that hangs."""
    from envs_mjx import cpu_linalg

    cpu_linalg.cholesky_lowering_on_cpu(hlo=False)
    yield
    cpu_linalg.use_hlo_cholesky_on_cpu()


B = 4  # batch of every physics program
T = 32  # control steps per rollout call
N_SAMPLE = 512  # batch of the task-sampling program


def _take(tree, idx):
    return jax.tree.map(lambda x: x[idx], tree)


# ----------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def env() -> Stacking:
    return envs_mjx.make("stacking", n_cubes=6)


@pytest.fixture(scope="module")
def programs(env):
    """The compiled programs shared by this module (each compiles once)."""
    return {
        "reset": jax.jit(jax.vmap(env.reset, in_axes=(0, None))),
        "reset_task": jax.jit(jax.vmap(env.reset_task)),
        "restore": jax.jit(jax.vmap(env.restore)),
        "rollout": make_rollout(env, T),
    }


def _run(programs, state, modes, key, chunks):
    """Rolls ``state`` out for ``chunks * T`` steps; returns (final state, outputs [t, b])."""
    return checks.run(programs["rollout"], state, modes, key, chunks)


@pytest.fixture(scope="module")
def samples(env, programs):
    """N_SAMPLE reset states under uniform level probabilities, and their starts."""
    keys = jax.random.split(jax.random.PRNGKey(0), N_SAMPLE)
    state = programs["reset"](keys, env.default_task_params())
    return state


@pytest.fixture(scope="module")
def random_play(env, programs, samples):
    """64 steps of random and noisy-scripted play from 4 sampled tasks."""
    start = _take(samples, slice(0, B))
    final, out = _run(programs, start, [RANDOM, NOISY, RANDOM, NOISY], jax.random.PRNGKey(1), 2)
    return start, final, out


@pytest.fixture(scope="module")
def random_play_batches(env, programs, samples, random_play):
    """``random_play`` and ``checks.RANDOM_BATCHES - 1`` more batches of 4 sampled tasks
    (64 steps each, the same compiled rollout): outputs ``[64, 4 * RANDOM_BATCHES]``."""
    outs = [random_play[2]]
    for g in range(1, checks.RANDOM_BATCHES):
        start = _take(samples, slice(B * g, B * (g + 1)))
        modes = [RANDOM, NOISY, RANDOM, NOISY]
        outs.append(_run(programs, start, modes, jax.random.PRNGKey(1000 + g), 2)[1])
    return jax.tree.map(lambda *x: np.concatenate(x, axis=1), *outs)


def _scripted_layouts(env):
    return checks.scripted_layouts(env)


@pytest.fixture(scope="module")
def scripted(env, programs):
    """The scripted controller stacking onto towers of 1, 2, 3 and 1 (4 cubes parked)."""
    lay = stack_layouts(_scripted_layouts(env))
    start, goal = jax.vmap(env.compose)(lay)
    state = programs["reset_task"](jax.random.split(jax.random.PRNGKey(2), B), start, goal)
    final, out = _run(programs, state, [SCRIPTED] * B, jax.random.PRNGKey(3), 2)
    return lay, state, final, out


def _constructed_layouts(env):
    """A: 6-cube tower, target on top, hand far. B: target held at the goal. C: another
    cube at the goal, the target falling from 20 cm far away. D: target dropped from
    2.5 cm onto the goal."""
    far = (0.3, -0.2, 0.15)
    a = checks.tower_layout(env, (0.45, 0.0), eef=far)  # cubes 0-4 the base, 5 on top
    b = layout(
        env,
        (0.45, 0.1),
        1,
        [(0.3, -0.15)],
        eef=(0.45, 0.1, float(tower_height(1))),
        finger=HALF,
        absent=(2, 3, 4, 5),
    )
    b = b.replace(cube_pos=b.cube_pos.at[1].set(b.eef))
    c = layout(env, (0.35, -0.1), 1, [(0.55, 0.2), (0.3, 0.2)], target=1, eef=far, absent=(3, 4, 5))
    # cube 2 (not the target) sits exactly at the goal; the target 1 falls far away
    c = c.replace(
        cube_pos=c.cube_pos.at[2]
        .set(jnp.array([0.35, -0.1, float(tower_height(1))]))
        .at[1]
        .set(jnp.array([0.55, 0.2, 0.2]))
    )
    d = layout(env, (0.5, 0.15), 2, [(0.3, -0.2)], eef=far, absent=(3, 4, 5))
    d = d.replace(
        cube_pos=d.cube_pos.at[2].set(jnp.array([0.5, 0.15, float(tower_height(2)) + 0.025]))
    )
    return [a, b, c, d]


@pytest.fixture(scope="module")
def constructed(env, programs):
    """The constructed states held still for 5 x 32 steps (12.8 s); C starts 3 steps
    before its time limit."""
    lay = stack_layouts(_constructed_layouts(env))
    start, goal = jax.vmap(env.compose)(lay)
    state = programs["reset_task"](jax.random.split(jax.random.PRNGKey(4), B), start, goal)
    steps = state.info["steps"].at[2].set(state.info["time_limit"][2] - 3)
    state = state.replace(info={**state.info, "steps": steps})
    _, out = _run(programs, state, [HOLD] * B, jax.random.PRNGKey(5), 5)
    return lay, state, out


# ------------------------------------------------------------ static parts
def test_registry_sizes_and_config(env):
    assert isinstance(env, Stacking) and envs_mjx.registry["stacking"] is Stacking
    n = 6
    assert env.goal_size == 3 + n and env.action_size == 4 and env.action_bins == 21
    assert env.observation_size == ROBOT_DIM + CUBE_DIM * n + 2 * (3 + n) == 125
    assert env.episode_length == 300 and env.dt == pytest.approx(0.08)
    small = envs_mjx.make("stacking", n_cubes=3)
    obs = jax.eval_shape(small.reset, jax.random.PRNGKey(0)).obs
    assert obs.shape == (small.observation_size,) == (ROBOT_DIM + 3 * CUBE_DIM + 12,)
    assert small.episode_length == 150
    with pytest.raises(dataclasses.FrozenInstanceError):
        env.config.timestep = 0.001
    for bad in ({"n_cubes": 0}, {"variant": "hexapod"}, {"rest_check": "guess"}, {"min_active": 7}):
        with pytest.raises(ValueError):
            Stacking(**bad)


def test_physics_levers_reach_the_model():
    """Each physics lever of StackingConfig changes the compiled model as its docstring
    says; the defaults are the scene as it was (box cubes, condim 3 / 4, pyramidal,
    implicitfast, eulerdamp off, MuJoCo's tolerance)."""
    default = Stacking().mj_model
    assert default.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    assert default.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert default.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    assert default.opt.tolerance == pytest.approx(1e-8) and default.npair == 6 + 15 + 18 + 2
    palm = default.geom("palm").id
    dims = {(int(g1 == palm or g2 == palm), int(d)) for g1, g2, d in
            zip(default.pair_geom1, default.pair_geom2, default.pair_dim, strict=True)}
    assert dims == {(0, 3), (0, 4), (1, 4)}
    m = Stacking(cone="elliptic", tolerance=1e-4, integrator="euler", eulerdamp=True).mj_model
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC and m.opt.tolerance == pytest.approx(1e-4)
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert not m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    m = Stacking(cube_condim=4, palm_condim=1).mj_model
    fingers = {m.geom("finger_l").id, m.geom("finger_r").id}
    table = m.geom("table").id
    for g1, g2, d in zip(m.pair_geom1, m.pair_geom2, m.pair_dim, strict=True):
        if palm in (g1, g2):
            assert d == 1
        elif {g1, g2} & fingers:
            assert d == (3 if table in (g1, g2) else 4)
        else:  # cube-cube and cube-table
            assert d == 4
    caps = Stacking(cube_shape="capsules", n_cubes=2).mj_model
    kinds = {int(caps.geom_type[g]) for g in range(caps.ngeom) if caps.geom_bodyid[g] ==
             caps.body("cube0").id}
    assert kinds == {int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_CAPSULE)}
    paired = set(caps.pair_geom1) | set(caps.pair_geom2)
    assert caps.geom("cube0").id not in paired  # the box is for show only
    assert caps.npair == 2 * 4 + 16 + 2 * 3 * 4 + 2
    np.testing.assert_allclose(caps.body_inertia[caps.body("cube0").id],
                               Stacking(n_cubes=2).mj_model.body_inertia[caps.body("cube0").id])
    # the capsules span the box: a cube resting on the table touches it at z = 0
    lo = [caps.geom_pos[g][2] - caps.geom_size[g][0] for g in range(caps.ngeom)
          if caps.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE]
    np.testing.assert_allclose(min(lo), -HALF)
    for bad in ({"cone": "round"}, {"cube_condim": 2}, {"palm_condim": 5}, {"cube_shape": "ball"},
                {"integrator": "rk4"}, {"eulerdamp": 1}, {"tolerance": -1.0}):
        field = next(iter(bad))
        with pytest.raises(ValueError, match=f"StackingConfig.{field}"):
            Stacking(**bad)


def test_package_imports_point_down():
    """envs_mjx/stacking/: each module imports only the modules listed after it in
    LAYERS (so no cycles), and no module reaches above envs_mjx."""
    import ast
    import pathlib

    layers = ["checks", "scripts", "env", "tasks", "scene", "kinematics", "config", "geometry"]
    root = pathlib.Path(envs_mjx.__file__).parent / "stacking"
    assert sorted(p.stem for p in root.glob("*.py")) == sorted(layers + ["__init__"])
    for name in layers:
        tree = ast.parse((root / f"{name}.py").read_text())
        for node in ast.walk(tree):
            mods = ([node.module] if isinstance(node, ast.ImportFrom) and node.module
                    else [a.name for a in node.names] if isinstance(node, ast.Import) else [])
            for mod in mods:
                assert not mod.startswith("pair_jax"), (name, mod)
                if mod.startswith("envs_mjx.stacking."):
                    below = layers[layers.index(name) + 1:]
                    assert mod.split(".")[2] in below, f"{name} imports {mod}"


def test_time_limits():
    cfg = StackingConfig()
    assert [int(time_limit(n, cfg)) for n in range(1, 7)] == [100, 100, 150, 200, 250, 300]


def test_cube_symmetry_canonicalisation():
    assert CUBE_SYMMETRIES.shape == (24, 4)
    np.testing.assert_allclose(np.linalg.norm(CUBE_SYMMETRIES, axis=-1), 1.0, atol=1e-6)
    q = jax.random.normal(jax.random.PRNGKey(0), (64, 4))
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    canon = canonical_cube_quat(q)
    # every symmetric twin of a cube maps to the same canonical orientation
    for s in CUBE_SYMMETRIES[:24:5]:
        np.testing.assert_allclose(
            canonical_cube_quat(quat_mul(q, jnp.asarray(s))), canon, atol=1e-5
        )
    # the canonical twin is within the cube group's largest minimal angle (62.8 deg)
    angle = 2 * np.degrees(np.arccos(np.clip(np.asarray(canon[:, 0]), -1, 1)))
    assert angle.max() < 62.9
    # a cube turned by 90 deg about z looks unrotated
    quarter = jnp.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    np.testing.assert_allclose(quat_to_euler(canonical_cube_quat(quarter)), 0.0, atol=1e-6)


# ------------------------------------------------------------- task sampling
def test_reset_contract(env, samples):
    s = samples
    n = env.n_cubes
    assert s.obs.shape == (N_SAMPLE, env.observation_size)
    assert set(s.info) >= {
        "goal",
        "achieved_goal",
        "success",
        "steps",
        "truncation",
        "cube_mask",
        "base_mask",
        "n_to_stack",
        "time_limit",
    }
    assert s.info["steps"].dtype == jnp.int32 and s.info["n_to_stack"].dtype == jnp.int32
    assert not s.done.any() and not s.reward.any()
    np.testing.assert_array_equal(s.obs[:, -env.goal_size :], s.info["goal"])
    np.testing.assert_array_equal(env.achieved_goal(s.obs), s.info["achieved_goal"])
    np.testing.assert_array_equal(
        s.info["time_limit"], time_limit(s.info["n_to_stack"], env.config)
    )
    assert np.all(np.isfinite(s.obs))
    robot, cubes, present = Stacking.tokens(s.obs, n)
    assert robot.shape == (N_SAMPLE, 17) and cubes.shape == (N_SAMPLE, n, CUBE_DIM)
    np.testing.assert_array_equal(present, s.info["cube_mask"] > 0.5)
    np.testing.assert_array_equal(robot[:, 11:14], s.info["achieved_goal"][:, :3])
    np.testing.assert_array_equal(robot[:, 14:17], s.info["goal"][:, :3])


def test_task_layout_follows_the_original(env, samples):
    """Tower, goal, target, placement and eef start as in the authors' ArmStack."""
    s = samples
    n = env.n_cubes
    qpos = np.asarray(s.pipeline_state.qpos)
    cube = qpos[:, 5:].reshape(N_SAMPLE, n, 7)[..., :3]
    eef = qpos[:, :3]
    goal = np.asarray(s.info["goal"])
    base = np.asarray(s.info["base_mask"]) > 0.5
    n_base = base.sum(-1)
    n_to_stack = np.asarray(s.info["n_to_stack"])
    target = goal[:, 3:].argmax(-1)
    rows = np.arange(N_SAMPLE)
    assert np.all(n_base + n_to_stack <= n)
    np.testing.assert_allclose(goal[:, 2], HALF + 2 * HALF * (n_base + n_to_stack - 1), atol=1e-6)
    assert not base[rows, target].any()  # the target is never a base cube
    holding = np.abs(cube[rows, target] - eef).max(-1) < 1e-6
    for i in range(N_SAMPLE):
        levels = sorted(np.round((cube[i, base[i], 2] - HALF) / (2 * HALF)).astype(int))
        assert levels == list(range(n_base[i]))  # a gap-free tower ...
        np.testing.assert_allclose(
            cube[i, base[i], :2], np.broadcast_to(goal[i, :2], (n_base[i], 2)), atol=1e-6
        )
        table = [j for j in range(n) if not base[i, j] and not (holding[i] and j == target[i])]
        xy = np.concatenate([goal[i : i + 1, :2], cube[i, table, :2]])  # ... at the goal xy
        gap = np.abs(xy[:, None] - xy[None]).max(-1) + np.eye(len(xy))
        assert gap.min() >= 2 * HALF, f"overlapping cubes in sample {i}"
        np.testing.assert_allclose(cube[i, table, 2], HALF)
    assert np.all(cube[..., :2] >= np.asarray(WORKSPACE_LOW[:2]) - 1e-6)
    assert np.all(cube[..., :2] <= np.asarray(WORKSPACE_HIGH[:2]) + 1e-6)
    np.testing.assert_allclose(eef[:, 2], 0.15)
    assert np.all(np.linalg.norm(eef[:, :2] - goal[:, :2], axis=-1) >= 0.05)
    # the target starts in the gripper about half the time when n_to_stack = 1, n_base > 0
    eligible = (n_to_stack == 1) & (n_base > 0)
    assert not holding[~eligible].any()
    assert 0.3 < holding[eligible].mean() < 0.7
    np.testing.assert_allclose(qpos[holding, 3:5], HALF)
    # ... and 5-10 cm per axis from the base about half the time when n_to_stack > 2
    offset = np.abs(cube[rows, target, :2] - goal[:, :2])
    near = np.all((offset >= 0.05 - 1e-6) & (offset <= 0.1 + 1e-6), axis=-1)
    assert 0.35 < near[n_to_stack > 2].mean() < 0.85  # 0.5 + the uniform chance of landing there


def test_levels_follow_task_params(env, programs):
    keys = jax.random.split(jax.random.PRNGKey(7), N_SAMPLE)
    for level in (1, 4, 6):
        probs = jax.nn.one_hot(level - 1, env.n_cubes)
        assert np.all(programs["reset"](keys, probs).info["n_to_stack"] == level)
    probs = jnp.array([0.7, 0.06, 0.06, 0.06, 0.06, 0.06])
    freq = (
        np.bincount(np.asarray(programs["reset"](keys, probs).info["n_to_stack"]), minlength=7)[1:]
        / N_SAMPLE
    )
    assert abs(freq[0] - 0.7) < 0.07 and np.all(np.abs(freq[1:] - 0.06) < 0.04)


def test_masks_follow_the_number_of_cubes():
    """With min_active, episodes use 1..n cubes: the others are parked and masked."""
    env = Stacking(min_active=1)
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(8), N_SAMPLE))
    mask = np.asarray(state.info["cube_mask"]) > 0.5
    counts = mask.sum(-1)
    assert counts.min() == 1 and counts.max() == env.n_cubes
    n_base = np.asarray(state.info["base_mask"]).sum(-1)
    assert np.all(n_base + np.asarray(state.info["n_to_stack"]) <= counts)
    assert np.all(mask[np.asarray(state.info["base_mask"]) > 0.5])
    target = np.asarray(state.info["goal"])[:, 3:].argmax(-1)
    assert mask[np.arange(N_SAMPLE), target].all()
    _, cubes, present = Stacking.tokens(state.obs, env.n_cubes)
    np.testing.assert_array_equal(present, mask)
    assert np.all(np.asarray(cubes)[~mask] == -1.0)
    qpos = np.asarray(state.pipeline_state.qpos)[:, 5:].reshape(N_SAMPLE, env.n_cubes, 7)
    assert np.all(qpos[~mask][:, 1:3] == np.asarray(PARK[1:]))


# ------------------------------------------------------------------ physics
def test_random_play_is_finite_and_cubes_do_not_interpenetrate(env, random_play,
                                                               random_play_batches):
    """Over 32 random and noisy-scripted episodes: finite, cube-cube penetration and
    cube-into-table sink bounded in their 99th percentile and in the fraction of steps
    over a depth (``checks.random_play_metrics``; the bounds' seeds, spread and margins
    are in checks.py). Never the maximum: random play is chaotic and the deepest event
    of a few episodes differs between CPUs and Cholesky lowerings (the first 4 of these
    episodes, 2026-12-17, AMD EPYC: 3.4 cm with LAPACK's Cholesky, 1.0 cm with the HLO
    op; 4.3 cm on the HLO path in a run of 2026-12-15)."""
    _, final, _ = random_play
    out = random_play_batches
    assert np.all(np.isfinite(np.asarray(final.pipeline_state.qpos)))
    assert np.all(np.asarray(final.info["steps"]) == 2 * T)
    m = checks.random_play_metrics(out)
    assert m["random_finite"], m
    assert m["random_pen_cubes_p99_m"] < checks.RANDOM_PEN_CUBES_P99, m
    assert m["random_pen_cubes_frac"] < checks.RANDOM_PEN_CUBES_FRAC, m
    # cubes pressed into the table by the gripper sink deeper (PHYSICS.md, "wedging")
    assert m["random_pen_table_p99_m"] < checks.RANDOM_PEN_TABLE_P99, m
    assert m["random_wedge_frac"] < checks.RANDOM_WEDGE_FRAC, m
    assert m["random_play_ok"], m


def test_random_play_metrics_fail_on_sinking_cubes():
    """The statistics can fail: cubes sunk 2 cm into the table at 3% of the steps, or
    interpenetrating by 6 mm at 2%, break their bounds."""
    t, b = 64, 32
    quiet = {"obs": np.zeros((t, b, 1)), "pen_table": np.full((t, b), 1e-4),
             "pen_cubes": np.zeros((t, b))}
    assert checks.random_play_metrics(quiet)["random_play_ok"]
    sunk = dict(quiet, pen_table=quiet["pen_table"].copy())
    sunk["pen_table"].flat[:: 33] = 0.02
    m = checks.random_play_metrics(sunk)
    assert not m["random_play_ok"] and m["random_wedge_frac"] > checks.RANDOM_WEDGE_FRAC, m
    deep = dict(quiet, pen_cubes=quiet["pen_cubes"].copy())
    deep["pen_cubes"].flat[:: 50] = 0.006
    assert not checks.random_play_metrics(deep)["random_play_ok"]
    nan = dict(quiet, obs=np.full((t, b, 1), np.nan))
    assert not checks.random_play_metrics(nan)["random_play_ok"]


def test_scripted_pick_and_place_stacks_through_the_discrete_actions(env, scripted):
    """Towers of 2, 3, 4 (and 2 with four cubes parked) built through 21-bin actions."""
    lay, _, final, out = scripted
    success = out["success"]  # [t, b]
    assert success.any(axis=0).all(), success.any(axis=0)
    first = success.argmax(axis=0)
    assert np.all(first > checks.PICK_PLACE_MIN_STEP)  # it takes a pick, a carry and a release
    goal = np.asarray(final.info["goal"])
    target = goal[:, 3:].argmax(-1)
    obs_first = out["obs"][first, np.arange(B)]
    cube = obs_first.reshape(B, -1)[:, ROBOT_DIM : ROBOT_DIM + CUBE_DIM * env.n_cubes].reshape(
        B, -1, CUBE_DIM
    )
    at_goal = cube[np.arange(B), target, :3]
    assert np.all(np.linalg.norm(at_goal - goal[:, :3], axis=-1) < 0.03)
    assert np.all(np.linalg.norm(obs_first[:, :3] - goal[:, :3], axis=-1) > 0.1)
    # the base towers were not disturbed, and the cubes never interpenetrated
    qpos = np.asarray(final.pipeline_state.qpos)[:, 5:].reshape(B, env.n_cubes, 7)[..., :3]
    base = np.asarray(lay.base_mask) > 0.5
    np.testing.assert_allclose(qpos[base], np.asarray(lay.cube_pos)[base],
                               atol=checks.PICK_PLACE_BASE_MOVE)
    assert out["pen_cubes"].max() < checks.PICK_PLACE_PEN_CUBES
    # parked cubes stayed parked, out of the observation
    parked = np.asarray(lay.cube_mask) < 0.5
    assert np.all(np.abs(qpos[parked][:, 1:] - np.asarray(PARK[1:])) < 0.1)
    slots = out["obs"][:, :, ROBOT_DIM : ROBOT_DIM + CUBE_DIM * env.n_cubes].reshape(
        2 * T, B, env.n_cubes, CUBE_DIM
    )
    assert np.all(slots[:, parked] == -1.0)
    # the benchmark's summary of the same rollout agrees
    metrics = checks.pick_place_metrics(env, lay, final, out)
    assert metrics["pick_place_ok"] and metrics["pick_place_success_rate"] == 1.0, metrics


def test_six_cube_tower_stays_put(env, constructed):
    _, _, out = constructed
    n = 6
    pos = out["obs"][:, 0, ROBOT_DIM : ROBOT_DIM + CUBE_DIM * n].reshape(-1, n, CUBE_DIM)[..., :3]
    settled = 7  # 0.56 s
    ten_s = settled + 125  # + 10 s
    drift = np.abs(pos[settled : ten_s + 1] - pos[settled]).max()
    assert drift < checks.TOWER_DRIFT, drift
    # the benchmark's measure of the same: settle 0.56 s, then 10 s
    np.testing.assert_allclose(checks.tower_drift(env, out["obs"][:, 0]), drift)
    assert checks.tower_metrics(env, {k: v[:, :1] for k, v in out.items()})["tower_ok"]


def test_success_fires_exactly_under_the_three_conditions(env, constructed):
    """A: in place, hand far -> success once the fresh tower has settled (its soft
    contacts bounce for ~3 steps), then throughout. B: in place and at rest but the hand
    holds it -> never. C: another cube on the goal, target falling -> never (and the
    episode truncates at its own limit). D: dropped onto the goal -> not while it
    falls, then success once it rests."""
    _, state, out = constructed
    s = out["success"]
    assert s[4:, 0].all() and not s[:4, 0].all()
    assert not s[:, 1].any() and out["obs"][:, 1, :3].std(0).max() < 1e-3
    assert not s[:, 2].any()
    assert s[0, 3] == 0.0 and s[:, 3].any()
    assert 0 < s[:, 3].argmax() < 12
    # the reward (position + id) agrees with the success flag wherever the state
    # conditions (hand clear, cube at rest) hold
    goal = np.asarray(state.info["goal"])
    achieved = out["obs"][:, :, -2 * env.goal_size : -env.goal_size]
    reward = np.asarray(env.reward(jnp.asarray(achieved), jnp.asarray(goal)[None]))
    assert reward[:, 1].all() and not reward[:, 2].any()
    eef_far = np.linalg.norm(out["obs"][:, :, :3] - goal[None, :, :3], axis=-1) > 0.1
    np.testing.assert_array_equal(s, reward * eef_far * out["at_rest"])
    # the contract's success under the state's own goal is the env's success (task
    # reduction judges by it): never while the cube is held at the goal (B)
    np.testing.assert_array_equal(out["success_under_goal"], s)
    # own time limits: C (started 3 steps before it) truncates on its 3rd step, B (never
    # successful) on its 100th; successes (A, D) are not truncations
    trunc = out["truncation"]
    assert not trunc[:2, 2].any() and trunc[2:, 2].all() and out["done"][2, 2] == 1.0
    assert not trunc[:99, 1].any() and trunc[99:, 1].all()
    assert not trunc[:, [0, 3]].any()


def test_velocity_rest_check_agrees_with_simulating_ahead(env, constructed):
    """The velocity criterion against the original's: the target moves < 1 mm over the
    next 0.24 s (3 control steps holding still, the copy-and-simulate look-ahead)."""
    _, state, out = constructed
    target = np.asarray(state.info["goal"])[:, 3:].argmax(-1)
    cubes = out["obs"][:, :, ROBOT_DIM : ROBOT_DIM + CUBE_DIM * env.n_cubes].reshape(
        5 * T, B, env.n_cubes, CUBE_DIM
    )
    pos = cubes[:, np.arange(B), target, :3]  # [t, b, 3]
    still_ahead = np.linalg.norm(pos[3:] - pos[:-3], axis=-1) < 1e-3
    at_rest = out["at_rest"][:-3] > 0.5
    # settled tower and held cube: at rest by both; falling cube (C) and dropped cube (D)
    assert at_rest[4:, 0].all() and still_ahead[4:, 0].all()
    assert at_rest[2:, 1].all() and still_ahead[2:, 1].all()
    assert not at_rest[0, 2] and not still_ahead[0, 2] and not at_rest[0, 3]
    # they differ at most on the steps where a cube comes to rest (past vs future)
    for b in range(B):
        assert (at_rest[:, b] != still_ahead[:, b]).sum() <= 3, b


def test_snapshot_and_restore(env, programs, random_play):
    _, final, _ = random_play
    snap = jax.vmap(env.snapshot)(final)
    assert isinstance(snap, Snapshot)
    restored = programs["restore"](snap, final.info["goal"])
    np.testing.assert_array_equal(restored.obs, final.obs)
    assert np.all(restored.info["steps"] == 0) and not restored.done.any()
    np.testing.assert_array_equal(restored.info["time_limit"], final.info["time_limit"])
    # the restored episode continues exactly as the original would
    pair = jax.tree.map(lambda a, b: jnp.concatenate([a[:2], b[:2]]), final, restored)
    _, out = _run(programs, pair, [HOLD] * B, jax.random.PRNGKey(6), 1)
    np.testing.assert_allclose(out["obs"][:, 2:], out["obs"][:, :2], atol=1e-5)
    # toward another goal: a present non-base cube at some position
    other = np.asarray(final.info["goal"]).copy()
    tid = other[0, 3:].argmax()
    other[0, 3:] = np.eye(env.n_cubes)[(tid + 1) % env.n_cubes]
    other[0, :3] = [0.4, 0.1, HALF]
    moved = programs["restore"](snap, jnp.asarray(other))
    np.testing.assert_array_equal(moved.obs[0, -env.goal_size :], other[0])
    flags = np.asarray(moved.obs[0, ROBOT_DIM : ROBOT_DIM + CUBE_DIM * env.n_cubes]).reshape(
        -1, CUBE_DIM
    )[:, -1]
    assert flags.argmax() == (tid + 1) % env.n_cubes


# -------------------------------------------------------- goal operations
def test_relabel_and_reward(env, random_play):
    _, _, out = random_play
    obs = jnp.asarray(out["obs"].reshape(-1, env.observation_size))
    n, g = env.n_cubes, env.goal_size
    achieved = env.achieved_goal(obs)
    # relabelled to its own achieved goal, every transition is rewarded
    same = env.relabel(obs, achieved)
    assert env.reward(env.achieved_goal(same), achieved).all()
    np.testing.assert_array_equal(same[..., -g:], achieved)
    # relabelled to a goal naming another cube: flags and achieved goal follow it
    other_id = (env.goal_id(achieved) + 1) % n
    other = jnp.concatenate([jnp.full((obs.shape[0], 3), 0.4), jax.nn.one_hot(other_id, n)], -1)
    rel = env.relabel(obs, other)
    _, cubes, _ = Stacking.tokens(rel, n)
    np.testing.assert_array_equal(jnp.argmax(cubes[..., -1], -1), other_id)
    np.testing.assert_allclose(
        env.achieved_goal(rel)[:, :3], cubes[jnp.arange(obs.shape[0]), other_id, :3]
    )
    back = env.relabel(rel, obs[..., -g:])
    np.testing.assert_allclose(back, obs)
    # reward: within 3 cm and the same cube
    d = env.goal_distance(env.achieved_goal(rel), other)
    np.testing.assert_array_equal(
        env.reward(env.achieved_goal(rel), other), (d < 0.03).astype(jnp.float32)
    )
    wrong_id = achieved.at[:, 3:].set(jax.nn.one_hot(other_id, n))
    assert not env.reward(achieved, wrong_id).any()
    assert env.reward(achieved, achieved.at[:, 0].add(0.029)).all()
    assert not env.reward(achieved, achieved.at[:, 0].add(0.031)).any()


def test_imagine_subgoal_bounds_and_projection(env, random_play):
    start, _, _ = random_play
    state = _take(start, 0)
    n, g = env.n_cubes, env.goal_size
    goal = state.info["goal"]
    tid = int(env.goal_id(goal))
    movable = (np.asarray(state.info["cube_mask"]) > 0.5) & (
        np.asarray(state.info["base_mask"]) < 0.5
    )
    other = int(np.flatnonzero(movable & (np.arange(n) != tid))[0]) if movable.sum() > 1 else tid
    for cube_id in {tid, other}:
        sub = jnp.concatenate([jnp.array([0.3, 0.1, 0.125]), jax.nn.one_hot(cube_id, n)])
        obs = env.imagine(state, sub)
        before = Stacking.tokens(state.obs, n)[1]
        after = Stacking.tokens(obs, n)[1]
        np.testing.assert_allclose(after[cube_id, :3], sub[:3])
        np.testing.assert_allclose(after[cube_id, 3:6], sub[:3] - state.obs[:3], atol=1e-6)
        np.testing.assert_array_equal(after[cube_id, 6:], before[cube_id, 6:])
        keep = np.arange(n) != cube_id
        np.testing.assert_array_equal(after[keep], before[keep])
        np.testing.assert_array_equal(obs[:ROBOT_DIM], state.obs[:ROBOT_DIM])
        np.testing.assert_array_equal(obs[-g:], goal)
        expected = sub[:3] if cube_id == tid else state.obs[-2 * g : -2 * g + 3]
        np.testing.assert_allclose(obs[-2 * g : -2 * g + 3], expected)
    # imagining every cube where it is changes nothing
    here = jnp.concatenate([Stacking.tokens(state.obs, n)[1][tid, :3], jax.nn.one_hot(tid, n)])
    np.testing.assert_allclose(env.imagine(state, here), state.obs, atol=1e-6)
    low, high = env.subgoal_bounds(state)
    assert low.shape == high.shape == (g,)
    np.testing.assert_allclose(low[2], HALF)
    np.testing.assert_allclose(high[2], HALF + 2 * HALF * (n - 1))
    # projection: position clipped, id snapped to a present non-base cube
    wild = jnp.concatenate(
        [jnp.array([1.0, -1.0, 1.0]), jax.random.normal(jax.random.PRNGKey(0), (n,))]
    )
    proj = env.project_subgoal(state, wild)
    assert np.all(proj[:3] >= low[:3]) and np.all(proj[:3] <= high[:3])
    assert proj[3:].sum() == 1 and movable[int(proj[3:].argmax())]
    for bad in np.flatnonzero(~movable):  # base or absent cubes are never chosen
        assert movable[int(env.project_subgoal(state, wild.at[3 + bad].set(100.0))[3:].argmax())]



def _placeable(env, state, sub) -> bool:
    """On the table (z = half a cube), or on top of the cubes standing at the goal's
    xy, centred there."""
    cubes = np.asarray(Stacking.tokens(state.obs, env.n_cubes)[1][:, :3])
    present = np.asarray(state.info["cube_mask"]) > 0.5
    sid, goal_xy = int(np.argmax(sub[3:])), np.asarray(state.info["goal"][:2])
    if abs(sub[2] - HALF) < 1e-6 and np.linalg.norm(sub[:2] - goal_xy) >= 0.05:
        return True
    column = present & (np.arange(env.n_cubes) != sid)
    column &= np.linalg.norm(cubes[:, :2] - goal_xy, axis=-1) < HALF
    return bool(np.allclose(sub[:2], goal_xy) and np.isclose(sub[2], tower_height(column.sum())))


def test_projected_subgoals_are_placeable(env, samples):
    """Sub-goals drawn uniformly over the box (as the CEM's first population) and
    projected lie on the table or on top of the goal's tower, never in the air."""
    proj = jax.jit(jax.vmap(env.project_subgoal, in_axes=(None, 0)))
    rng = np.random.default_rng(0)
    towers = 0
    for b in range(8):
        state = _take(samples, b)
        low, high = (np.asarray(x) for x in env.subgoal_bounds(state))
        raw = rng.uniform(low, high, size=(256, env.goal_size)).astype(np.float32)
        # a quarter aimed at the goal's tower
        raw[:64, :2] = np.asarray(state.info["goal"][:2]) + rng.uniform(-0.03, 0.03, (64, 2))
        subs = np.asarray(proj(state, jnp.asarray(raw)))
        assert all(_placeable(env, state, sub) for sub in subs), b
        n_base = int(np.asarray(state.info["base_mask"]).sum())
        on_tower = subs[:64]
        goal_xy = np.broadcast_to(state.info["goal"][:2], (64, 2))
        np.testing.assert_allclose(on_tower[:, :2], goal_xy)
        assert np.all(on_tower[:, 2] >= float(tower_height(n_base)) - 1e-6)
        towers += n_base > 0
    assert towers >= 2  # some of the tasks had a base to build on
    # the old box (floating cubes) stays available
    box = dataclasses.replace(env.config, subgoal_heights="box")
    wild = jnp.concatenate([jnp.array([0.4, 0.1, 0.2]), jax.nn.one_hot(0, env.n_cubes)])
    floating = Stacking(box).project_subgoal(_take(samples, 0), wild)
    np.testing.assert_allclose(floating[2], 0.2)


def test_named_task(env):
    start, goal = env.task("stack_all")
    assert start.shape == (env.start_size,) and goal.shape == (env.goal_size,)
    state = jax.jit(env.reset_task)(jax.random.PRNGKey(0), start, goal)
    assert int(state.info["n_to_stack"]) == env.n_cubes and int(state.info["time_limit"]) == 300
    np.testing.assert_allclose(goal[2], HALF + 2 * HALF * (env.n_cubes - 1))
    with pytest.raises(KeyError):
        env.task("stack_everything")


# --------------------------------------------------------------- slow tests
def _rollout_env(env, batch_layouts, modes, chunks, key):
    """Compiles a rollout for ``env`` and runs it from hand-made layouts."""
    prog = {"rollout": make_rollout(env, T)}
    lay = stack_layouts(batch_layouts)
    start, goal = jax.vmap(env.compose)(lay)
    state = jax.jit(jax.vmap(env.reset_task))(
        jax.random.split(key, len(batch_layouts)), start, goal
    )
    return lay, state, _run(prog, state, modes, key, chunks)


@pytest.mark.slow
def test_simulated_rest_check_gives_the_same_successes(env, constructed):
    """rest_check='simulate' (the original's look-ahead on a copy of the state) succeeds
    on the same constructed states as the velocity criterion; the velocity criterion,
    which looks back over the last control step, fires up to 2 steps later."""
    sim = Stacking(rest_check="simulate")
    _, _, (_, out) = _rollout_env(
        sim, _constructed_layouts(sim), [HOLD] * B, 5, jax.random.PRNGKey(4)
    )
    fast = constructed[2]["success"]
    slow = out["success"]
    assert not slow[:, 1].any() and not slow[:, 2].any()
    for b in (0, 3):
        assert slow[:, b].any() and 0 <= int(fast[:, b].argmax()) - int(slow[:, b].argmax()) <= 2
        assert slow[fast[:, b].argmax() + 1 :, b].all()


@pytest.mark.slow
def test_fidelity_preset_4ms():
    """4 ms x 20 substeps, 6 iterations: the same stacking, tighter contacts.

    Measured bounds (``benchmarks/stacking_fidelity_rate.py``, AMD EPYC 2-core CPU,
    2026-12-22; ``experiments/results/stacking.md``): over the four layouts and 22
    shifted copies (23 runs of 4 envs), the script succeeded on >= 3 of 4 envs in every run (85
    of 92 envs), all 4 in 16 of 23 runs, this test's own layouts 3 of 4 (env 2 fails, the
    same every run: the rollout is deterministic, the layouts decide); the deepest
    penetrations were 1.0e-2 m (cube-cube) and 8.2e-3 m (hand-cube), in runs where a
    failing env knocked cubes over (runs where all 4 succeed: 5.4e-4 and 3.2e-3)."""
    hifi = Stacking(timestep=0.004, substeps=20, solver_iterations=6)
    _, _, (_, out) = _rollout_env(
        hifi, _scripted_layouts(hifi), [SCRIPTED] * B, 2, jax.random.PRNGKey(3)
    )
    assert out["success"].any(axis=0).sum() >= B - 1
    assert out["pen_cubes"].max() < 2e-2 and out["pen_hand"].max() < 1.5e-2
    _, _, (_, out) = _rollout_env(
        hifi, _constructed_layouts(hifi), [HOLD] * B, 5, jax.random.PRNGKey(4)
    )
    n = hifi.n_cubes
    pos = out["obs"][:, 0, ROBOT_DIM : ROBOT_DIM + CUBE_DIM * n].reshape(-1, n, CUBE_DIM)[..., :3]
    assert np.abs(pos[7:133] - pos[7]).max() < 1e-3


@pytest.mark.slow
def test_three_cube_env_stacks():
    small = Stacking(n_cubes=3)
    layouts = [
        layout(small, (0.45, 0.05), 1, [(0.3, -0.15), (0.55, -0.2)]),
        layout(small, (0.5, -0.1), 2, [(0.3, 0.15)]),
        layout(small, (0.35, 0.1), 1, [(0.55, -0.15)], absent=(2,)),
        layout(small, (0.4, -0.15), 0, [(0.55, 0.2), (0.3, 0.2)]),
    ]
    _, _, (_, out) = _rollout_env(small, layouts, [SCRIPTED] * B, 2, jax.random.PRNGKey(9))
    assert out["obs"].shape[-1] == small.observation_size == ROBOT_DIM + 3 * CUBE_DIM + 12
    assert out["success"].any(axis=0).all()  # level 1 on towers of 1 and 2, and on the table


@pytest.mark.slow
def test_long_random_play(env, samples):
    """Episodes twice as long (128 steps, 16 more tasks) within the same bounds; the fast
    test_random_play_is_finite_and_cubes_do_not_interpenetrate covers 32 64-step ones."""
    prog = {"rollout": make_rollout(env, T)}
    outs = []
    for k in range(4):
        start = _take(samples, slice(B * (k + 1), B * (k + 2)))
        outs.append(
            _run(prog, start, [RANDOM, NOISY, RANDOM, NOISY], jax.random.PRNGKey(20 + k), 4)[1]
        )
    out = jax.tree.map(lambda *x: np.concatenate(x, axis=1), *outs)
    m = checks.random_play_metrics(out)
    assert m["random_play_ok"], m


# ---------------------------------------------------------------- arm variant
def test_arm_kinematics_match_the_scene_and_ik_reaches_the_workspace():
    arm = Stacking(variant="arm")
    assert arm.observation_size == Stacking().observation_size and arm.action_size == 4
    m, d = arm.mj_model, mujoco.MjData(arm.mj_model)
    fk = jax.jit(panda_fk)
    site = m.site("eef").id
    for q in np.random.default_rng(0).uniform(-1.5, 1.5, (5, 7)):
        d.qpos[:7] = q
        mujoco.mj_kinematics(m, d)
        pos, rot = fk(jnp.asarray(q, jnp.float32))
        np.testing.assert_allclose(pos, d.site_xpos[site], atol=1e-5)
        np.testing.assert_allclose(rot, d.site_xmat[site].reshape(3, 3), atol=1e-5)
    ik = jax.jit(jax.vmap(lambda t: dls_ik(jnp.asarray(PANDA_HOME), t, jnp.eye(3), 60, 0.05)))
    corners = jnp.asarray(
        np.stack(np.meshgrid(*zip(WORKSPACE_LOW, WORKSPACE_HIGH, strict=True)), -1).reshape(-1, 3),
        jnp.float32,
    )
    pos, rot = jax.vmap(panda_fk)(ik(corners))
    np.testing.assert_allclose(pos, corners, atol=1e-4)
    np.testing.assert_allclose(rot, np.broadcast_to(np.eye(3), rot.shape), atol=1e-3)


def test_arm_reset_puts_the_hand_at_the_start():
    arm = Stacking(variant="arm")
    state = jax.jit(jax.vmap(arm.reset))(jax.random.split(jax.random.PRNGKey(0), 64))
    np.testing.assert_allclose(state.obs[:, :3], state.info["eef_target"], atol=1e-4)
    np.testing.assert_allclose(state.obs[:, 3:6], 0.0, atol=1e-3)  # pointing down
    assert np.all(np.isfinite(state.obs))


@pytest.mark.slow
def test_arm_stacks_through_the_discrete_actions():
    arm = Stacking(variant="arm")
    _, _, (_, out) = _rollout_env(
        arm, _scripted_layouts(arm), [SCRIPTED] * B, 3, jax.random.PRNGKey(3)
    )
    assert out["success"].any(axis=0).all()
    assert out["pen_cubes"].max() < 2e-3
    assert np.abs(out["obs"][..., 3:6]).max() < 0.05  # the hand stays pointing down
    _, _, (_, out) = _rollout_env(
        arm, _scripted_layouts(arm), [RANDOM, NOISY, RANDOM, NOISY], 2, jax.random.PRNGKey(8)
    )
    assert np.all(np.isfinite(out["obs"])) and out["pen_cubes"].max() < 5e-3


@pytest.mark.slow
def test_reduction_needs_the_release_and_stops_at_the_tasks_own_limit(env):
    """The target held at the goal (constructed state B) is in place by position, but
    the env's success needs the hand away: holding still, task reduction toward that
    goal never succeeds, and it stops at the 1-cube task's 100 steps, not the 6-cube
    env's 300 (the buffer keeps 300)."""
    from pair_jax.blocks import reduction

    start, goal = env.compose(_constructed_layouts(env)[1])
    state = jax.jit(env.reset_task)(jax.random.PRNGKey(0), start, goal)
    assert float(env.reward(state.info["achieved_goal"], goal)) == 1.0
    assert float(env.success(state, goal)) == 0.0

    def hold(obs, rng):
        bins = jnp.full((obs.shape[0], 4), (env.action_bins - 1) // 2, jnp.int32)
        return bins, bins_to_action(bins, env.action_bins)

    run = jax.jit(reduction.execute_reduction, static_argnums=(0, 1, 6))
    res = run(env, hold, env.snapshot(state), goal, goal, jax.random.PRNGKey(1),
              env.episode_length)
    assert env.episode_length == 300 and res.episode.mask.shape == (300,)
    assert not bool(res.success) and not bool(res.reached_subgoal)
    assert int(res.env_steps) == 100 and int(res.episode.length) == 100

