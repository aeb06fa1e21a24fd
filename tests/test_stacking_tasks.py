"""The stacking env's bootstrap options (issue 43): ``task=pick_and_place`` (the authors'
BulletPickAndPlace-v1) and the hand-clearance relaxation ``cl_ratio`` with the
curriculum's schedule to 0. Sampling invariants, and the success test on constructed
states (reset only: no physics step), hand-checked; the slow test trains pick-and-place
with PPO on the CPU until its success rises above 0."""

from __future__ import annotations

import io
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx.stacking import HALF, PARK, Stacking
from envs_mjx.stacking.checks import layout, stack_layouts
from pair_jax.blocks import curriculum as cur
from pair_jax.config import CurriculumConfig
from pair_jax.hyper import CurriculumHyper

N_SAMPLE = 512


@pytest.fixture(scope="module")
def pick() -> Stacking:
    return Stacking(n_cubes=3, task="pick_and_place")


@pytest.fixture(scope="module")
def relaxed() -> Stacking:
    return Stacking(n_cubes=3, cl_ratio=0.5)


# ------------------------------------------------------------ pick-and-place
def test_pick_and_place_samples_the_authors_tasks(pick):
    start, goal = jax.jit(jax.vmap(pick.sample_task))(
        jax.random.split(jax.random.PRNGKey(0), N_SAMPLE))
    s = jax.vmap(pick._parse_start)(start)
    assert pick.start_size == start.shape[-1] == 5 + 5 * 3 and pick.tasks == {}
    assert pick.success_threshold == 0.05
    assert np.all(s["n_to_stack"] == 1) and np.all(s["base_mask"] == 0)
    on_table = np.isclose(goal[:, 2], HALF)
    assert 0.4 < on_table.mean() < 0.6  # half the goals on the table
    assert goal[:, 2].max() <= 0.425 and goal[:, 2].min() >= HALF - 1e-6
    holding = np.asarray(s["finger"]) > 0
    assert not np.any(holding & on_table)  # only in-air goals start in the gripper
    assert 0.35 < holding[~on_table].mean() < 0.65  # half of them
    n_active = np.asarray(s["cube_mask"]).sum(-1)
    assert set(np.unique(n_active)) == {1, 2, 3}  # 1..n_cubes cubes take part
    target = np.argmax(np.asarray(goal[:, 3:]), -1)
    pos = np.asarray(s["cube_pos"])
    mask = np.asarray(s["cube_mask"]) > 0.5
    assert np.all(mask[np.arange(N_SAMPLE), target])  # the target takes part
    np.testing.assert_allclose(pos[~mask], np.broadcast_to(PARK, pos[~mask].shape))
    held = pos[np.arange(N_SAMPLE), target]
    np.testing.assert_allclose(held[holding], np.asarray(s["eef"])[holding], atol=1e-6)
    # table cubes lie on the table, none on the goal's footprint
    table = mask & ~(holding[:, None] & (np.arange(3)[None] == target[:, None]))
    assert np.allclose(pos[table][:, 2], HALF)
    d = np.abs(pos[..., :2] - np.asarray(goal)[:, None, :2])
    assert not np.any(table & np.all(d < 2 * HALF, axis=-1))
    held = Stacking(n_cubes=3, task="pick_and_place", pick_place_air_prob=1.0, in_gripper_prob=1.0)
    start, goal = jax.jit(jax.vmap(held.sample_task))(jax.random.split(jax.random.PRNGKey(1), 64))
    assert np.all(goal[:, 2] > HALF) and np.all(start[:, 3] == HALF)  # all in the air, held


def _placed(env, offsets, eef_far=True):
    """Layouts whose target (cube 0, alone) sits at the goal (0.45, 0, z) + offset, the
    hand far away or right above it (``eef_far=False``)."""
    lays = []
    for dx, z in offsets:
        lay = layout(env, (0.45, 0.0), 0, [(0.45 + dx, 0.0)], absent=(1, 2),
                     eef=(0.3, -0.2, 0.15) if eef_far else (0.45 + dx, 0.0, z + 0.03))
        lay = lay.replace(cube_pos=lay.cube_pos.at[0].set(jnp.array([0.45 + dx, 0.0, z])),
                          goal_height=jnp.float32(z) if env.config.task != "stack" else None)
        lays.append(lay)
    return stack_layouts(lays)


def test_pick_and_place_success_is_5cm_with_no_clearance_or_rest(pick):
    # cube 4.9 / 5.1 cm from the goal, on the table and at 0.3 m (in the air: it would
    # fall, but success reads the state as it is); the hand right above the cube
    offsets = [(0.049, HALF), (0.051, HALF), (0.049, 0.3), (0.051, 0.3)]
    start, goal = jax.vmap(pick.compose)(_placed(pick, offsets, eef_far=False))
    np.testing.assert_allclose(goal[:, 2], [HALF, HALF, 0.3, 0.3])
    state = jax.jit(jax.vmap(pick.reset_task))(jax.random.split(jax.random.PRNGKey(0), 4),
                                               start, goal)
    state = state.replace(info={**state.info, "cube_rest": jnp.zeros_like(
        state.info["cube_rest"])})  # not at rest: pick-and-place does not ask
    np.testing.assert_array_equal(jax.vmap(pick.success)(state, goal), [1, 0, 1, 0])
    stack = Stacking(n_cubes=3)  # the stacking success of the same states: 3 cm, hand clear
    start, goal = jax.vmap(stack.compose)(_placed(stack, [(0.029, HALF), (0.029, HALF)]))
    state = jax.jit(jax.vmap(stack.reset_task))(jax.random.split(jax.random.PRNGKey(0), 2),
                                                start, goal)
    np.testing.assert_array_equal(jax.vmap(stack.success)(state, goal), [1, 1])


# ---------------------------------------------------------------- cl_ratio
def test_cl_ratio_relaxes_the_clearance_at_level_one_only(relaxed):
    assert relaxed.start_size == 5 + 5 * 3 + 1
    np.testing.assert_allclose(relaxed.default_task_params(), [1 / 3, 1 / 3, 1 / 3, 0.5])
    # the target in place, the hand 7 cm above the goal: clear of 0.1 * (1 - 0.5) only
    lay = _placed(relaxed, [(0.0, HALF)] * 3, eef_far=False)
    lay = lay.replace(eef=lay.eef.at[:, 2].set(HALF + 0.07))
    start, goal = jax.vmap(relaxed.compose)(lay)
    np.testing.assert_allclose(start[:, -1], 0.5)  # the option's value
    start = start.at[1, -1].set(0.2)  # the episode's own (a schedule's): clearance 8 cm
    state = jax.jit(jax.vmap(relaxed.reset_task))(jax.random.split(jax.random.PRNGKey(0), 3),
                                                  start, goal)
    np.testing.assert_allclose(state.info["cl_ratio"], [0.5, 0.2, 0.5])
    ok = jax.vmap(relaxed.success)(state, goal)
    np.testing.assert_array_equal(ok, [1, 0, 1])
    # at n_to_stack = 2 the clearance is the paper's 10 cm
    two = state.replace(info={**state.info, "n_to_stack": jnp.array([2, 2, 1])})
    np.testing.assert_array_equal(jax.vmap(relaxed.success)(two, goal), [0, 0, 1])
    snap = jax.vmap(relaxed.snapshot)(state)
    again = jax.vmap(relaxed.restore)(snap, goal)
    np.testing.assert_allclose(again.info["cl_ratio"], [0.5, 0.2, 0.5])
    # the default env (cl_ratio 0): the same states fail, nothing added
    plain = Stacking(n_cubes=3)
    assert plain.start_size == 20 and plain.default_task_params().shape == (3,)
    start, goal = jax.vmap(plain.compose)(lay)
    st = jax.jit(jax.vmap(plain.reset_task))(jax.random.split(jax.random.PRNGKey(0), 3),
                                             start, goal)
    assert "cl_ratio" not in st.info
    np.testing.assert_array_equal(jax.vmap(plain.success)(st, goal), [0, 0, 0])


def test_task_params_carry_the_episodes_cl_ratio(relaxed):
    keys = jax.random.split(jax.random.PRNGKey(1), 8)
    state = jax.jit(jax.vmap(relaxed.reset, in_axes=(0, None)))(
        keys, jnp.array([1.0, 0.0, 0.0, 0.25]))
    np.testing.assert_allclose(state.info["cl_ratio"], 0.25)
    assert np.all(state.info["n_to_stack"] == 1)
    state = jax.jit(jax.vmap(relaxed.reset, in_axes=(0, None)))(
        keys, jnp.array([1.0, 0.0, 0.0]))  # level probabilities only: the option's
    np.testing.assert_allclose(state.info["cl_ratio"], 0.5)


def test_curriculum_lowers_cl_ratio_to_zero_before_leaving_level_one():
    cfg = CurriculumConfig(n_levels=3, window=100, min_episodes=100, cl_ratio_step=0.25)
    hp = CurriculumHyper.of(cfg)
    update = jax.jit(lambda s, x: cur.update(cfg, s, jnp.ones(100, jnp.int32), x,
                                             jnp.ones(100, bool), hp))
    assert cur.initial_cl_ratio(cfg, np.array([0.2, 0.3, 0.5])) is None
    state = cur.init(cfg, cur.initial_cl_ratio(cfg, np.array([0.2, 0.3, 0.5, 0.5])))
    np.testing.assert_allclose(cur.probs(cfg, state, hp), [0.7, 0.15, 0.15, 0.5])
    seen = []
    for _ in range(3):
        state, p = update(state, jnp.ones(100))
        seen.append((int(state.level), float(p[-1]), bool(state.advanced)))
        assert int(state.recent.count) == 0  # emptied, as on an advance
    assert seen == [(1, 0.25, False), (1, 0.0, False), (2, 0.0, True)]
    state, p = update(state, jnp.zeros(100))  # below the threshold: nothing moves
    assert int(state.level) == 2 and float(p[-1]) == 0.0
    assert cur.metrics(cfg, state)["curriculum/cl_ratio"] == 0.0
    plain = cur.init(cfg)  # without a relaxation: as before, n_levels probabilities
    assert plain.cl_ratio is None and cur.probs(cfg, plain, hp).shape == (3,)
    assert "curriculum/cl_ratio" not in cur.metrics(cfg, plain)


def test_evaluation_under_a_cl_ratio_schedule_is_of_the_task_itself(relaxed):
    """Training draws the schedule's relaxation; an evaluation draws cl_ratio 0 (the
    stacking task), on fresh tasks and at the hardest level, and none without a schedule."""
    from pair_jax.run.loop import eval_task_params

    trainer = types.SimpleNamespace(env=relaxed, cl_ratio0=0.5)
    fresh = eval_task_params(trainer)
    np.testing.assert_allclose(fresh, [1 / 3, 1 / 3, 1 / 3, 0.0], rtol=1e-6)
    top = eval_task_params(trainer, jax.nn.one_hot(2, 3))
    np.testing.assert_allclose(top, [0, 0, 1, 0])
    state = jax.jit(relaxed.reset)(jax.random.PRNGKey(0), top)
    assert float(state.info["cl_ratio"]) == 0.0
    plain = types.SimpleNamespace(env=relaxed, cl_ratio0=None)
    assert eval_task_params(plain) is None and eval_task_params(plain, top) is top


def test_the_curriculum_check_tells_a_relaxation_from_a_missing_level():
    import dataclasses

    from pair_jax import presets
    from pair_jax.trainers.checks import curriculum_problem

    cfg = presets.preset("stacking", "cpu")  # 2 levels
    cur = dataclasses.replace(cfg.curriculum, n_levels=2)
    assert curriculum_problem(cur, Stacking(n_cubes=2, cl_ratio=0.5), "stacking") is None
    assert curriculum_problem(cur, Stacking(n_cubes=2), "stacking") is None
    # 3 cubes, no relaxation: 3 probabilities are not 2 levels and a cl_ratio
    assert "curriculum.n_levels: 2 levels" in curriculum_problem(cur, Stacking(n_cubes=3),
                                                                 "stacking")


# ------------------------------------------------- a tiny run gets successes
PICK_PLACE_ARGS = [
    "--env", "stacking", "--scale", "cpu", "--algo", "ppo", "--network.kind", "mlp",
    "--env-options", "n_cubes=1", "task=pick_and_place", "in_gripper_prob=1.0",
    "pick_place_air_prob=1.0", "--curriculum.no-enabled",
    "--ppo.num-envs", "64", "--ppo.unroll-length", "16", "--ppo.learning-rate", "1e-3",
    "--ppo.num-epochs", "4", "--run.iterations-per-call", "8", "--run.eval-every", "0",
    "--run.total-env-steps", "32768", "--run.name", "pp", "--run.no-progress",
]
"""PPO on one-cube pick-and-place, every goal in the air and the cube starting in the
gripper: 4 calls of 8 iterations x 64 envs x 16 steps"""
PICK_PLACE_MIN_SUCCESSES = 2
"""measured (AMD EPYC 2-core CPU, 2026-12-22, experiments/results/stacking.md): this
run had 5 successful episodes (2, 1, 0, 2 a call; it repeats exactly on one machine),
the same settings with the token network 9: about 7 expected, and fewer than 2 has
probability under 1% for a Poisson count of 7"""


@pytest.mark.slow
def test_pick_and_place_ppo_gets_successes_on_the_cpu(tmp_path):
    """What level 1 lacks (0 of 256 episodes of every initial behaviour,
    ``benchmarks/stacking_probe.py``): PPO on pick-and-place records successes in its
    first 32,768 samples, through the trainer's own rollout and metrics."""
    import csv

    from pair_jax import cli
    from pair_jax.run import loop

    cfg = cli.parse_train_args(PICK_PLACE_ARGS + ["--run.runs-dir", str(tmp_path)])
    out = loop.train(cfg, out=io.StringIO())
    assert out["metrics"]["env_steps"] >= cfg.run.total_env_steps
    with open(tmp_path / "pp" / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    steps = np.diff([0] + [int(r["env_steps"]) for r in rows])
    successes = sum(float(r["reward/env"]) * n for r, n in zip(rows, steps))  # reward 1 a success
    assert round(successes) >= PICK_PLACE_MIN_SUCCESSES, [r["train_success"] for r in rows]
    assert max(float(r["train_success"]) for r in rows) > 0


def test_no_episode_starts_with_the_fingers_in_the_tower():
    """The hand starts above a tower it overlaps: its finger tips (1 cm below the eef
    point) clear the tower's top wherever the gripper's footprint overlaps the tower."""
    from envs_mjx.stacking import FINGER_HALF, FINGER_Z, PALM_HALF
    from envs_mjx.stacking.config import StackingConfig
    from envs_mjx.stacking.tasks import sample_layout

    cfg = StackingConfig(n_cubes=6)
    keys = jax.random.split(jax.random.PRNGKey(3), 4096)
    probs = jnp.full((6,), 1 / 6)
    lay = jax.jit(jax.vmap(lambda k: sample_layout(k, probs, cfg)))(keys)
    held = np.asarray(lay.finger) > 0
    top = 2 * HALF * np.asarray(lay.base_mask).sum(-1)
    tips = np.asarray(lay.eef)[:, 2] + FINGER_Z - FINGER_HALF[2]
    d = np.abs(np.asarray(lay.eef)[:, :2] - np.asarray(lay.base_xy))
    over = (d[:, 0] < PALM_HALF[0] + HALF) & (d[:, 1] < PALM_HALF[1] + HALF)
    assert (~held & over).sum() > 0 and (top >= 0.15).sum() > 0  # both are drawn
    assert not np.any(~held & over & (top > tips)), np.flatnonzero(~held & over & (top > tips))
