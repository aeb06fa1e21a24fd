"""PAIR building blocks on a tiny chain env (no MJX): intrinsic reward, episode
assembler and store, relabeling, CEM, task reduction, weighted BC. Everything jitted."""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx.base import Snapshot
from pair_jax.blocks import bc
from pair_jax.blocks import episodes
from pair_jax.blocks import intrinsic
from pair_jax.blocks import reduction
from pair_jax.blocks import relabel
from pair_jax.blocks.episodes import ONLINE, REDUCTION, RELABELED, Episodes
from pair_jax import hyper
from pair_jax.config import CEMConfig, PAIRConfig, ReductionConfig, TrainConfig
from tests.chain_env import LEFT, RIGHT, ChainEnv, toward_goal_act


def reduction_hp(cfg: ReductionConfig) -> hyper.Hyper:
    """The numbers of a one-lane program whose task reduction is ``cfg``."""
    return hyper.of(TrainConfig(pair=PAIRConfig(reduction=cfg)))


# ------------------------------------------------------------------ helpers
def chain_episode(
    env: ChainEnv, start: int, goal: int, moves: list[int], max_length: int
) -> Episodes:
    """An unbatched online episode on the chain from scripted moves (-1, 0, +1)."""
    pos, obs, act, ach, rew = start, [], [], [], []
    for m in moves:
        obs.append([pos, goal])
        pos = min(max(pos + m, 0), env.size - 1)
        act.append([m + 1])
        ach.append([pos])
        rew.append(float(pos == goal))
    n = len(moves)
    pad = max_length - n
    f = lambda x, w: np.asarray(x + [[0] * w] * pad, np.float32)  # noqa: E731
    return Episodes(
        obs=jnp.asarray(f(obs, 2)),
        action=jnp.asarray(np.asarray(act + [[0]] * pad, np.int32)),
        achieved_goal=jnp.asarray(f(ach, 1)),
        reward=jnp.asarray(np.asarray(rew + [0.0] * pad, np.float32)),
        mask=jnp.arange(max_length) < n,
        length=jnp.asarray(n, jnp.int32),
        goal=jnp.asarray([goal], jnp.float32),
        success=jnp.asarray(rew[-1] > 0),
        start=Snapshot(qpos=jnp.asarray([start], jnp.float32), qvel=jnp.zeros((1,))),
        start_achieved_goal=jnp.asarray([start], jnp.float32),
        provenance=jnp.asarray(ONLINE, jnp.int32),
    )


def row(tree, i: int):
    """Entry ``i`` of every leaf, as numpy."""
    return jax.tree.map(lambda x: np.asarray(x[i]), tree)


def stack(eps: list[Episodes]) -> Episodes:
    return jax.tree.map(lambda *x: jnp.stack(x), *eps)


def limited_value(gamma: float, reach: int):
    """V(s, g) = gamma^|s - g| if |s - g| <= reach else 0: a critic that can only
    solve short tasks, read from chain observations ``[..., (pos, goal)]``."""

    def value_fn(obs):
        d = jnp.abs(obs[..., 0] - obs[..., -1])
        return jnp.where(d <= reach + 1e-6, gamma**d, 0.0)

    return value_fn


# ---------------------------------------------------------- intrinsic reward
def test_value_difference_scale_and_episode_end():
    values = jnp.array([[0.1, 0.5], [0.4, 0.9], [0.8, 0.2]])
    next_values = jnp.array([[0.4, 0.9], [0.8, 0.95], [0.7, 0.3]])
    end = jnp.array([[0, 0], [0, 1], [1, 0]])
    f = jax.jit(intrinsic.value_difference)
    np.testing.assert_allclose(f(values, next_values, 0.5), 0.5 * (next_values - values),
                               atol=1e-6)
    np.testing.assert_allclose(f(values, next_values, 0.0), np.zeros((3, 2)))
    expected = np.where(end, 0.0, 0.5 * (next_values - values))
    np.testing.assert_allclose(f(values, next_values, 0.5, end), expected, atol=1e-6)
    # no gradient flows into the critic through the reward
    grad = jax.grad(lambda v: f(v, next_values, 0.5).sum())(values)
    np.testing.assert_allclose(grad, np.zeros((3, 2)))


# ----------------------------------------------------------- episode store
def _id_episodes(ids: list[int], prov: list[int], max_length: int = 3) -> Episodes:
    """Episodes whose every field identifies them: obs = id, length = 1 + id % L."""
    n = len(ids)
    ids_a = jnp.asarray(ids, jnp.float32)
    length = jnp.asarray([1 + i % max_length for i in ids], jnp.int32)
    return Episodes(
        obs=jnp.broadcast_to(ids_a[:, None, None], (n, max_length, 2)),
        action=jnp.broadcast_to(jnp.asarray(ids, jnp.int32)[:, None, None], (n, max_length, 1)),
        achieved_goal=jnp.broadcast_to(ids_a[:, None, None], (n, max_length, 1)),
        reward=jnp.zeros((n, max_length)),
        mask=episodes.step_mask(length, max_length),
        length=length,
        goal=ids_a[:, None],
        success=jnp.ones((n,), bool),
        start=Snapshot(qpos=ids_a[:, None], qvel=jnp.zeros((n, 1))),
        start_achieved_goal=ids_a[:, None],
        provenance=jnp.asarray(prov, jnp.int32),
    )


def test_store_add_matches_python_ring_buffer():
    cap, max_length = 5, 3
    store = episodes.store_init(
        cap,
        max_length,
        jnp.zeros(2),
        jnp.zeros(1, jnp.int32),
        jnp.zeros(1),
        Snapshot(qpos=jnp.zeros(1), qvel=jnp.zeros(1)),
    )
    add = jax.jit(episodes.store_add)
    rng = np.random.RandomState(0)
    ring, ptr, added, next_id = [None] * cap, 0, np.zeros(3, int), 0
    batch_sizes = [4, 3, 8, 2, 4, 12, 1]  # 8 and 12 exceed the capacity in one call
    for n in batch_sizes:
        ids = list(range(next_id, next_id + n)) + [-1] * (12 - n)  # fixed batch: one compile
        keep = np.array([i >= 0 and rng.rand() < 0.7 for i in ids])
        prov = [i % 3 if i >= 0 else 0 for i in ids]
        next_id += n
        store = add(
            store, _id_episodes([max(i, 0) for i in ids], prov, max_length), jnp.asarray(keep)
        )
        for i, k in zip(ids, keep, strict=True):
            if k:
                ring[ptr] = i
                ptr = (ptr + 1) % cap
                added[i % 3] += 1
        expect_valid = np.array([r is not None for r in ring])
        np.testing.assert_array_equal(store.valid, expect_valid)
        assert int(store.next_index) == ptr
        np.testing.assert_array_equal(store.added, added)
        for slot, i in enumerate(ring):
            if i is None:
                continue
            assert float(store.data.obs[slot, 0, 0]) == i
            assert int(store.data.length[slot]) == 1 + i % max_length
            np.testing.assert_array_equal(
                store.data.mask[slot], np.arange(max_length) < 1 + i % max_length
            )
            assert float(store.data.start.qpos[slot, 0]) == i
            assert int(store.data.provenance[slot]) == i % 3
        counts = np.bincount([i % 3 for i in ring if i is not None], minlength=3)
        np.testing.assert_array_equal(episodes.provenance_counts(store), counts)
    assert sum(r is not None for r in ring) == cap  # the ring did wrap
    cleared = episodes.store_clear(store)
    assert not bool(cleared.valid.any()) and int(cleared.next_index) == 0
    with pytest.raises(ValueError, match="episode length"):
        episodes.store_add(store, _id_episodes([0], [0], max_length + 1), jnp.ones(1, bool))


def test_ring_slots_are_distinct_when_a_batch_overflows():
    keep = jnp.array([True, False, True, True, True, False, True, True, True])  # 7 kept
    slots = jax.jit(episodes.ring_slots, static_argnums=2)(jnp.int32(3), keep, 4)
    # kept ranks 0..6 would go to slots 3 0 1 2 3 0 1: only the last 4 are written
    np.testing.assert_array_equal(slots, [4, 4, 4, 4, 2, 4, 3, 0, 1])
    slots = episodes.ring_slots(jnp.int32(1), jnp.array([True, False, True]), 4)
    np.testing.assert_array_equal(slots, [1, 4, 2])


def test_assembler_ends_episodes_at_the_length_limit():
    """Without a done flag an episode is emitted after L steps, then a new one starts."""
    max_length = 3
    start = episodes.EpisodeStart(
        snapshot=Snapshot(qpos=jnp.array([[7.0]]), qvel=jnp.zeros((1, 1))),
        goal=jnp.array([[1.0]]),
        achieved_goal=jnp.array([[7.0]]),
    )
    asm = episodes.assembler_init(start, max_length, jnp.zeros(2), jnp.zeros(1, jnp.int32))
    step = jax.jit(episodes.assembler_step)
    nxt = start.replace(goal=jnp.array([[2.0]]))
    for t in range(5):
        asm, fin, ended = step(
            asm,
            jnp.array([[t, 0.0]]),
            jnp.array([[t]], jnp.int32),
            jnp.array([[t + 1.0]]),
            jnp.zeros(1),
            jnp.zeros(1),
            nxt,
        )
        assert bool(ended[0]) == (t == 2)
        assert int(fin.length[0]) == (t % 3) + 1
        np.testing.assert_array_equal(
            fin.obs[0, :, 0], [t - t % 3 + i if i <= t % 3 else 0 for i in range(3)]
        )
        assert float(fin.goal[0, 0]) == (1.0 if t < 3 else 2.0)
        assert not bool(fin.success[0])


def _python_rollout(size, max_length, tasks, steps):
    """Reference: the chain rollout with auto-reset to scripted tasks, as Python lists.

    Returns the finished episodes (dicts) in step-major, slot-minor order."""
    num = len(tasks)
    cursor = [0] * num
    pos = [tasks[b][0][0] for b in range(num)]
    cur = [
        dict(start=tasks[b][0][0], goal=tasks[b][0][1], obs=[], act=[], ach=[], rew=[])
        for b in range(num)
    ]
    finished = []
    for _ in range(steps):
        for b in range(num):
            c, p, g = cur[b], pos[b], cur[b]["goal"]
            a = int(np.sign(g - p))
            c["obs"].append([p, g])
            p = min(max(p + a, 0), size - 1)
            c["act"].append([a + 1])
            c["ach"].append([p])
            c["rew"].append(float(p == g))
            pos[b] = p
            if p == g or len(c["obs"]) >= max_length:
                c["success"] = p == g
                finished.append(c)
                cursor[b] += 1
                s, g2 = tasks[b][cursor[b]]
                pos[b] = s
                cur[b] = dict(start=s, goal=g2, obs=[], act=[], ach=[], rew=[])
    return finished


def test_assembler_and_stores_match_scripted_rollout():
    size, max_length, num, steps = 8, 4, 3, 16
    demo_cap, fail_cap = 4, 3
    env = ChainEnv(size=size, episode_length=max_length)
    rng = np.random.RandomState(1)
    tasks = rng.randint(0, size, size=(num, steps + 2, 2))  # more than enough per slot
    expected = _python_rollout(size, max_length, tasks.tolist(), steps)
    succ = [e for e in expected if e["success"]]
    fail = [e for e in expected if not e["success"]]
    assert len(succ) > demo_cap and len(fail) > fail_cap  # both rings overwrite

    tasks_j = jnp.asarray(tasks, jnp.float32)
    act = toward_goal_act()

    @jax.jit
    def rollout():
        states = jax.vmap(lambda t: env.reset_task(None, t[:1], t[1:]))(tasks_j[:, 0])
        start = jax.vmap(partial(episodes.episode_start, env))(states)
        asm = episodes.assembler_init(start, max_length, states.obs[0], jnp.zeros((1,), jnp.int32))
        snap = jax.tree.map(lambda x: x[0], start.snapshot)
        make = lambda cap: episodes.store_init(  # noqa: E731
            cap,
            max_length,
            states.obs[0],
            jnp.zeros((1,), jnp.int32),
            states.info["goal"][0],
            snap,
        )
        cursor = jnp.zeros((num,), jnp.int32)

        def body(carry, _):
            states, asm, demos, fails, cursor = carry
            bins, env_action = act(states.obs, None)
            nxt = jax.vmap(env.step)(states, env_action)
            cursor = cursor + nxt.done.astype(jnp.int32)
            task = tasks_j[jnp.arange(num), cursor]
            fresh = jax.vmap(lambda t: env.reset_task(None, t[:1], t[1:]))(task)
            after = episodes.tree_where(nxt.done > 0, fresh, nxt)
            asm, finished, ended = episodes.assembler_step(
                asm,
                states.obs,
                bins,
                nxt.info["achieved_goal"],
                nxt.info["success"],
                nxt.done,
                jax.vmap(partial(episodes.episode_start, env))(after),
            )
            demos, fails = episodes.route_finished(demos, fails, finished, ended)
            return (after, asm, demos, fails, cursor), None

        carry = (states, asm, make(demo_cap), make(fail_cap), cursor)
        (_, _, demos, fails, _), _ = jax.lax.scan(body, carry, None, length=steps)
        return demos, fails

    demos, fails = rollout()

    def check(store, eps, cap):
        ring = [None] * cap
        for i, e in enumerate(eps):
            ring[i % cap] = e
        assert int(store.next_index) == len(eps) % cap
        np.testing.assert_array_equal(store.added, [len(eps), 0, 0])
        np.testing.assert_array_equal(
            episodes.provenance_counts(store), [min(len(eps), cap), 0, 0]
        )
        for slot, e in enumerate(ring):
            assert bool(store.valid[slot]) == (e is not None)
            if e is None:
                continue
            d = row(store.data, slot)
            n = len(e["obs"])
            assert d.length == n and d.success == e["success"] and d.provenance == ONLINE
            np.testing.assert_array_equal(d.mask, np.arange(max_length) < n)
            np.testing.assert_array_equal(d.obs[:n], e["obs"])
            np.testing.assert_array_equal(d.action[:n], e["act"])
            np.testing.assert_array_equal(d.achieved_goal[:n], e["ach"])
            np.testing.assert_array_equal(d.reward[:n], e["rew"])
            assert not d.obs[n:].any() and not d.reward[n:].any()  # zero padding
            assert d.goal[0] == e["goal"] and d.start.qpos[0] == e["start"]
            assert d.start_achieved_goal[0] == e["start"]

    check(demos, succ, demo_cap)
    check(fails, fail, fail_cap)


# ---------------------------------------------------------------- relabeling
def test_relabel_final_and_random_are_consistent():
    env = ChainEnv(size=10, episode_length=8)
    max_length = 8
    # 2 -> 3 4 3 2 3 4 5, toward goal 9: a failure
    fail = chain_episode(env, 2, 9, [1, 1, -1, -1, 1, 1, 1], max_length)
    # 2 -> 3 2: relabeling to the final state is trivial (met at the start)
    trivial = chain_episode(env, 2, 9, [1, -1], max_length)
    # 5 -> 4 3 2 1 0 0 0 0
    full = chain_episode(env, 5, 9, [-1, -1, -1, -1, -1, 0, 0, 0], max_length)
    batch = stack([fail, trivial, full])
    run = jax.jit(relabel.relabel_episodes, static_argnums=(0, 3))

    out, keep = run(env, batch, jax.random.PRNGKey(0), "final")
    np.testing.assert_array_equal(keep, [True, False, True])
    np.testing.assert_array_equal(out.goal[:, 0], [5.0, 2.0, 0.0])
    np.testing.assert_array_equal(out.length, [7, 2, 5])  # 0 first reached at step 4
    np.testing.assert_array_equal(out.reward[0], [0, 0, 0, 0, 0, 0, 1, 0])
    np.testing.assert_array_equal(out.reward[2], [0, 0, 0, 0, 1, 0, 0, 0])
    np.testing.assert_array_equal(out.provenance, [RELABELED] * 3)

    lengths = set()
    for seed in range(20):
        out, keep = run(env, batch, jax.random.PRNGKey(seed), "random")
        for n in range(3):
            e = row(out, n)
            orig = row(batch, n)
            length = int(e.length)
            assert 1 <= length <= int(orig.length)
            g = e.goal
            # the new goal is a reached state, and the prefix is the original one
            assert any((orig.achieved_goal[: orig.length] == g).all(-1))
            np.testing.assert_array_equal(e.mask, np.arange(max_length) < length)
            np.testing.assert_array_equal(e.action[:length], orig.action[:length])
            np.testing.assert_array_equal(e.obs[:length, 0], orig.obs[:length, 0])
            np.testing.assert_array_equal(e.obs[:length, 1], np.full(length, g[0]))
            env_rew = np.asarray(env.reward(jnp.asarray(e.achieved_goal[:length]), jnp.asarray(g)))
            np.testing.assert_array_equal(e.reward[:length], env_rew)
            np.testing.assert_array_equal(env_rew, np.arange(length) == length - 1)
            assert not e.reward[length:].any() and not e.obs[length:].any()
            assert bool(e.success)
            assert bool(keep[n]) == (
                float(env.reward(jnp.asarray(orig.start_achieved_goal), jnp.asarray(g))) == 0
            )
            if n == 0:
                lengths.add(length)
    assert len(lengths) > 2  # "random" really picks different steps


# ------------------------------------------------------------------------ CEM
def test_cem_finds_maximiser_of_composed_gaussians_vmapped():
    a = jnp.array([[0.2, 0.8], [-0.6, 0.1], [0.5, -0.5]])
    b = jnp.array([[0.6, 0.0], [0.2, 0.5], [-0.3, -0.1]])
    low, high = -jnp.ones(2), jnp.ones(2)

    def score(ai, bi, x):  # product of equal Gaussians peaks at the midpoint
        v1 = jnp.exp(-jnp.sum((x - ai) ** 2, -1) / 0.5)
        v2 = jnp.exp(-jnp.sum((x - bi) ** 2, -1) / 0.5)
        return reduction.compose(v1, v2, "product")

    def solve(iterations, population):
        def one(ai, bi, key):
            return reduction.cem_maximize(
                partial(score, ai, bi), low, high, key, population, 0.1, iterations, None
            )

        return jax.jit(jax.vmap(one))(a, b, jax.random.split(jax.random.PRNGKey(0), 3))

    mid = 0.5 * (a + b)
    best, best_score = solve(8, 256)
    np.testing.assert_allclose(best, mid, atol=1e-2)
    shoot, shoot_score = solve(1, 256)  # random shooting: coarser
    assert float(jnp.max(jnp.abs(shoot - mid))) < 0.2
    assert bool(jnp.all(best_score >= shoot_score))
    assert float(jnp.max(jnp.abs(best - mid))) < float(jnp.max(jnp.abs(shoot - mid)))


def test_min_and_product_compositions_pick_different_subgoals():
    # V1 = x, V2 = (1 - x)^2 on [0, 1]: product peaks at 1/3, min at (3 - sqrt 5) / 2
    def solve(op):
        def score(x):
            return reduction.compose(x[:, 0], (1.0 - x[:, 0]) ** 2, op)

        f = jax.jit(
            lambda k: reduction.cem_maximize(
                score, jnp.zeros(1), jnp.ones(1), k, 128, 0.1, 10, None
            )
        )
        return float(f(jax.random.PRNGKey(3))[0][0])

    x_prod, x_min = solve("product"), solve("min")
    assert abs(x_prod - 1 / 3) < 5e-3
    assert abs(x_min - (3 - 5**0.5) / 2) < 5e-3
    with pytest.raises(ValueError, match="composition"):
        reduction.compose(jnp.ones(1), jnp.ones(1), "sum")


def test_cem_returns_best_candidate_of_any_iteration():
    # a narrow high spike at 0.9 and a broad low bump at 0.2: the elites' Gaussian
    # drifts to the bump, but the spike found by the first (uniform) population wins
    def score(x):
        spike = 2.0 * (jnp.abs(x[:, 0] - 0.9) < 0.025)
        return spike + jnp.exp(-((x[:, 0] - 0.2) ** 2) / 0.1)

    f = jax.jit(
        lambda k: reduction.cem_maximize(score, jnp.zeros(1), jnp.ones(1), k, 64, 0.5, 5, None)
    )
    best, best_score = f(jax.random.PRNGKey(0))
    assert abs(float(best[0]) - 0.9) < 0.025 and float(best_score) > 2.0


def test_cem_gaussian_init_and_nan_scores():
    # NaN scores are never picked; Gaussian init (init_std) also converges
    def score(x):
        s = -jnp.sum((x - 0.3) ** 2, -1)
        return jnp.where(x[:, 0] > 0.6, jnp.nan, s)

    f = jax.jit(
        lambda k: reduction.cem_maximize(score, -jnp.ones(2), jnp.ones(2), k, 128, 0.2, 6, 0.3)
    )
    best, best_score = f(jax.random.PRNGKey(0))
    np.testing.assert_allclose(best, [0.3, 0.3], atol=2e-2)
    assert bool(jnp.isfinite(best_score))


# ------------------------------------------------------------- task reduction
def _execute(env, act, start, subgoal, goal, horizon):
    snap = Snapshot(qpos=jnp.array([float(start)]), qvel=jnp.zeros(1))
    f = jax.jit(reduction.execute_reduction, static_argnums=(0, 1, 6))
    return f(
        env,
        act,
        snap,
        jnp.array([float(subgoal)]),
        jnp.array([float(goal)]),
        jax.random.PRNGKey(0),
        horizon,
    )


def test_execute_reduction_stitches_two_segments():
    env = ChainEnv(size=10, episode_length=20)
    act = toward_goal_act()
    res = _execute(env, act, 3, 0, 6, 20)  # 3 -> 0 (3 steps), then 0 -> 6 (6 steps)
    ep = res.episode
    assert bool(res.success) and bool(res.reached_subgoal) and int(res.env_steps) == 9
    assert int(ep.length) == 9 and bool(ep.success) and int(ep.provenance) == REDUCTION
    np.testing.assert_array_equal(ep.obs[:9, 0], [3, 2, 1, 0, 1, 2, 3, 4, 5])
    np.testing.assert_array_equal(ep.obs[:9, 1], np.full(9, 6.0))  # relabeled to g throughout
    np.testing.assert_array_equal(ep.action[:9, 0], [LEFT] * 3 + [RIGHT] * 6)
    np.testing.assert_array_equal(ep.achieved_goal[:9, 0], [2, 1, 0, 1, 2, 3, 4, 5, 6])
    np.testing.assert_array_equal(ep.reward, (np.arange(20) == 8).astype(np.float32))
    np.testing.assert_array_equal(ep.mask, np.arange(20) < 9)
    np.testing.assert_array_equal(ep.goal, [6.0])
    assert float(ep.start.qpos[0]) == 3 and float(ep.start_achieved_goal[0]) == 3
    assert not ep.obs[9:].any()
    # rewards agree with the env's under g
    np.testing.assert_array_equal(ep.reward[:9], env.reward(ep.achieved_goal[:9], ep.goal))

    # one time limit for both segments: 9 steps needed, 8 allowed
    short = _execute(env, act, 3, 0, 6, 8)
    assert not bool(short.success) and bool(short.reached_subgoal) and int(short.env_steps) == 8
    assert not bool(short.episode.reward.any())


def test_execute_reduction_fails_on_unreachable_subgoal():
    env = ChainEnv(size=10, episode_length=20)
    act = toward_goal_act(reach=4)  # solves only tasks of length <= 4
    direct = _execute(env, act, 0, 8, 8, 20)  # the task itself, without reduction
    assert not bool(direct.success) and int(direct.env_steps) == 20
    bad = _execute(env, act, 0, 7, 8, 20)  # sub-goal 7 is out of the policy's reach
    assert not bool(bad.success) and not bool(bad.reached_subgoal)
    assert int(bad.env_steps) == 20 and int(bad.episode.length) == 20
    assert not bool(bad.episode.reward.any()) and not bool(bad.episode.success)
    good = _execute(env, act, 0, 4, 8, 20)  # the midpoint splits it into two short tasks
    assert bool(good.success) and int(good.env_steps) == 8
    np.testing.assert_array_equal(good.episode.obs[:8, 0], np.arange(8))


class DwellChain(ChainEnv):
    """A chain whose success also asks that the position was held for one step (as
    stacking's asks the cube to be at rest): ``reward`` alone says "in place"."""

    def _start(self, pos, goal):
        state = super()._start(pos, goal)
        return state.replace(info={**state.info, "still": jnp.ones((), jnp.float32)})

    def step(self, state, action):
        move = jnp.round(jnp.clip(action, -1.0, 1.0))
        pos = jnp.clip(state.pipeline_state["pos"] + move, 0.0, self.size - 1.0)
        still = (move[0] == 0).astype(jnp.float32)
        success = self.reward(pos, state.info["goal"]) * still
        obs = jnp.concatenate([pos, state.info["goal"]])
        return self.finish_step(state, {"pos": pos}, obs, pos, success=success,
                                info={"still": still})

    def success(self, state, goal):
        return self.reward(state.info["achieved_goal"], goal) * state.info["still"]


def test_execute_reduction_judges_reaching_by_the_envs_success():
    """Sub-goal and goal count as reached when the env's success says so (one more
    step at each), not when the goal-position reward does."""
    env = DwellChain(size=10, episode_length=20)
    res = _execute(env, toward_goal_act(), 3, 0, 6, 20)
    ep = res.episode
    # 3 -> 0 (3 steps), hold (1), 0 -> 6 (6 steps), hold (1)
    assert bool(res.success) and bool(res.reached_subgoal) and int(res.env_steps) == 11
    np.testing.assert_array_equal(ep.obs[:11, 0], [3, 2, 1, 0, 0, 1, 2, 3, 4, 5, 6])
    np.testing.assert_array_equal(ep.reward, (np.arange(20) == 10).astype(np.float32))
    # the horizon binds as before: 11 steps needed, 10 allowed
    short = _execute(env, toward_goal_act(), 3, 0, 6, 10)
    assert not bool(short.success) and bool(short.reached_subgoal)
    assert int(short.env_steps) == 10 and not bool(short.episode.reward.any())


class LimitChain(ChainEnv):
    """A chain whose tasks have their own time limits: 8 steps from positions >= 3,
    else ``episode_length`` (as stacking's depend on the cubes to stack)."""

    def _start(self, pos, goal):
        state = super()._start(pos, goal)
        limit = jnp.where(pos[0] >= 3, 8, self.episode_length).astype(jnp.int32)
        return state.replace(info={**state.info, "time_limit": limit})

    def task_time_limit(self, state):
        return state.info["time_limit"]


def test_execute_reduction_stops_at_the_tasks_own_time_limit():
    env = LimitChain(size=10, episode_length=20)
    act = toward_goal_act()
    res = _execute(env, act, 3, 0, 6, 20)  # needs 9 steps, the task allows 8
    assert not bool(res.success) and bool(res.reached_subgoal) and int(res.env_steps) == 8
    assert res.episode.mask.shape == (20,) and int(res.episode.length) == 8
    np.testing.assert_array_equal(res.episode.mask, np.arange(20) < 8)
    assert not bool(res.episode.reward.any())
    ok = _execute(env, act, 2, 0, 6, 20)  # from 2 the limit is 20: 2 + 6 steps
    assert bool(ok.success) and int(ok.env_steps) == 8


def test_composition_clips_values_to_the_unit_interval():
    """Two negative estimates must lose to two small positive ones (product and min)."""
    first, second = jnp.array([-1.0, 0.1, 2.0]), jnp.array([-1.0, 0.1, 0.5])
    np.testing.assert_allclose(reduction.compose(first, second, "product"), [0.0, 0.01, 0.5])
    np.testing.assert_allclose(reduction.compose(first, second, "min"), [0.0, 0.1, 0.5])
    assert int(jnp.argmax(reduction.compose(first[:2], second[:2], "product"))) == 1
    # in the search: V = 0.1 within 4 steps of the goal, -1 beyond; from 0 to goal 4
    # every sub-goal > 4 scores (-1) x (-1) = 1 unclipped; clipped, one in [0, 4] wins
    env = ChainEnv(size=10, episode_length=20)

    def value_fn(obs):
        return jnp.where(jnp.abs(obs[..., 1] - obs[..., 0]) <= 4, 0.1, -1.0)

    cfg = ReductionConfig(composition="product", cem=CEMConfig(population=64, iterations=1))
    start = env.reset_task(None, jnp.array([0.0]), jnp.array([4.0]))
    search = jax.jit(reduction.search_subgoal, static_argnums=(0, 1, 5))
    subgoal, score = search(env, value_fn, start, jnp.array([4.0]), jax.random.PRNGKey(0), cfg,
                            reduction_hp(cfg))
    assert 0.0 <= float(subgoal[0]) <= 4.0
    np.testing.assert_allclose(score, 0.01, rtol=1e-6)


@pytest.mark.parametrize("composition", ["product", "min"])
def test_search_subgoal_finds_midpoint_and_reduce_tasks(composition):
    env = ChainEnv(size=10, episode_length=20)
    value_fn = limited_value(0.9, reach=4)
    cfg = ReductionConfig(composition=composition, cem=CEMConfig(population=64, iterations=1))
    cfg.validate()

    start = env.reset_task(None, jnp.array([0.0]), jnp.array([8.0]))
    search = jax.jit(reduction.search_subgoal, static_argnums=(0, 1, 5))
    subgoal, score = search(env, value_fn, start, jnp.array([8.0]), jax.random.PRNGKey(0), cfg,
                            reduction_hp(cfg))
    np.testing.assert_array_equal(subgoal, [4.0])
    np.testing.assert_allclose(
        score, 0.9**4 * 0.9**4 if composition == "product" else 0.9**4, rtol=1e-5
    )

    # many failed tasks at once; the last one (0 -> 9) cannot be reduced with reach 4
    starts = jnp.array([[0.0], [1.0], [9.0], [2.0], [0.0]])
    goals = jnp.array([[8.0], [9.0], [1.0], [5.0], [9.0]])
    valid = jnp.array([True, True, True, True, False])
    snaps = Snapshot(qpos=starts, qvel=jnp.zeros_like(starts))
    run = jax.jit(reduction.reduce_tasks, static_argnums=(0, 1, 2, 6))
    res, subgoals, scores = run(
        env, toward_goal_act(reach=4), value_fn, snaps, goals, jax.random.PRNGKey(1), cfg,
        reduction_hp(cfg), None
    )
    np.testing.assert_array_equal(subgoals[:3, 0], [4.0, 5.0, 5.0])
    assert 2.0 <= float(subgoals[3, 0]) <= 5.0  # short task: any point between works
    np.testing.assert_array_equal(res.success, [True, True, True, True, False])
    np.testing.assert_array_equal(res.env_steps, [8, 8, 8, 3, 20])
    assert float(scores[4]) == 0.0
    np.testing.assert_array_equal(res.episode.goal, goals)
    np.testing.assert_array_equal(
        res.episode.obs[:, :, 1], np.broadcast_to(goals, (5, 20)) * res.episode.mask
    )
    np.testing.assert_array_equal(res.episode.reward.sum(1), [1, 1, 1, 1, 0])
    res_v, _, _ = run(
        env, toward_goal_act(reach=4), value_fn, snaps, goals, jax.random.PRNGKey(1), cfg,
        reduction_hp(cfg), valid
    )
    np.testing.assert_array_equal(res_v.env_steps, [8, 8, 8, 3, 0])

    # the stitched demos go straight into an episode store
    store = episodes.store_init(
        8, 20, start.obs, jnp.zeros((1,), jnp.int32), goals[0], env.snapshot(start)
    )
    store = jax.jit(episodes.store_add)(store, res.episode, res.success)
    np.testing.assert_array_equal(episodes.provenance_counts(store), [0, 0, 4])


# ------------------------------------------------------------ weighted BC
def _loop_gae(rewards, values, bootstrap, success, gamma, lam):
    """Hand recursion over one episode (lists)."""
    n = len(rewards)
    adv, nxt = [0.0] * n, 0.0
    for t in reversed(range(n)):
        if t == n - 1:
            next_v = 0.0 if success else bootstrap
        else:
            next_v = values[t + 1]
        delta = rewards[t] + gamma * next_v - values[t]
        nxt = delta + (gamma * lam * nxt if t < n - 1 else 0.0)
        adv[t] = nxt
    return adv


def test_episode_gae_matches_hand_recursion():
    gamma, lam = 0.9, 0.5
    rewards = jnp.array([[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    values = jnp.array([[0.5, 0.6, 0.8, 7.0], [0.2, 0.3, 9.0, 9.0]])  # padding ignored
    mask = jnp.array([[1, 1, 1, 0], [1, 1, 0, 0]], bool)
    bootstrap = jnp.array([5.0, 0.4])
    adv, ret = jax.jit(bc.episode_gae, static_argnums=(4, 5))(
        rewards, values, mask, bootstrap, gamma, lam
    )
    a0 = _loop_gae([0, 0, 1], [0.5, 0.6, 0.8], 5.0, True, gamma, lam)
    a1 = _loop_gae([0, 0], [0.2, 0.3], 0.4, False, gamma, lam)
    np.testing.assert_allclose(adv, [a0 + [0], a1 + [0, 0]], atol=1e-6)
    np.testing.assert_allclose(ret, np.where(mask, np.asarray(adv) + values, 0), atol=1e-6)
    # hand numbers for the successful episode: deltas 0.04, 0.12, 0.2
    np.testing.assert_allclose(
        a0, [0.04 + 0.45 * (0.12 + 0.45 * 0.2), 0.12 + 0.45 * 0.2, 0.2], atol=1e-6
    )


def test_bc_weights_and_loss_hand_computed():
    log_prob = jnp.array([-1.0, -20.0, -0.5, -2.0])
    entropy = jnp.array([1.0, 2.0, 3.0, 4.0])
    adv = jnp.array([0.0, 1.0, -1.0, 0.5])
    mask = jnp.array([1.0, 1.0, 1.0, 0.0])
    beta = 2.0
    w = jax.jit(bc.bc_weights, static_argnums=2)(adv, beta, None)
    np.testing.assert_allclose(w, np.exp([0.0, 0.5, -0.5, 0.25]), rtol=1e-6)
    w_clip = jax.jit(bc.bc_weights, static_argnums=2)(adv, beta, 1.2)
    np.testing.assert_allclose(w_clip, [1.0, 1.2, np.exp(-0.5), 1.2], rtol=1e-6)

    loss_fn = jax.jit(bc.bc_loss)
    loss, m = loss_fn(log_prob, entropy, w, mask, 0.01, -14.0)
    nll = -(1.0 * -1.0 + np.exp(0.5) * -14.0 + np.exp(-0.5) * -0.5) / 3
    np.testing.assert_allclose(m["bc_nll"], nll, rtol=1e-6)
    np.testing.assert_allclose(m["bc_entropy"], 2.0, rtol=1e-6)
    np.testing.assert_allclose(loss, nll - 0.01 * 2.0, rtol=1e-6)
    np.testing.assert_allclose(m["bc_floored_frac"], 1 / 3, rtol=1e-6)
    np.testing.assert_allclose(m["bc_weight_max"], np.exp(0.5), rtol=1e-6)
    # gradient: -w/n on unfloored valid entries, 0 on the floored and masked ones
    g_lp, g_ent = jax.jit(
        jax.grad(lambda lp, e: loss_fn(lp, e, w, mask, 0.01, -14.0)[0], argnums=(0, 1))
    )(log_prob, entropy)
    np.testing.assert_allclose(g_lp, [-1 / 3, 0.0, -np.exp(-0.5) / 3, 0.0], rtol=1e-6)
    np.testing.assert_allclose(g_ent, [-0.01 / 3] * 3 + [0.0], rtol=1e-5)
    # no floor (None, the authors' PAIR default): nothing floored, -20 weighs in
    _, m_none = loss_fn(log_prob, entropy, w, mask, 0.01, None)
    nll_none = -(1.0 * -1.0 + np.exp(0.5) * -20.0 + np.exp(-0.5) * -0.5) / 3
    np.testing.assert_allclose(m_none["bc_nll"], nll_none, rtol=1e-6)
    assert float(m_none["bc_floored_frac"]) == 0.0


def test_shuffled_valid_indices_puts_valid_first():
    valid = jnp.array([True, False, True, True, False, False, True])
    order, n = jax.jit(bc.shuffled_valid_indices)(jax.random.PRNGKey(0), valid)
    assert int(n) == 4
    assert set(np.asarray(order[:4]).tolist()) == {0, 2, 3, 6}
    assert sorted(np.asarray(order).tolist()) == list(range(7))
