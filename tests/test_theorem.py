"""Theorem 5.3 / Appendix A on the paper's own chain: PAIR needs ~log D phases to
solve every reachable state-goal pair, phasic SL without task reduction (GCSL) ~D.

The MDP is footnote 3's: states ``0 .. D`` on a chain plus an absorbing trap
``D + 1``; of the 2 actions one advances along the chain, the other falls into the
trap. As Appendix A assumes, every reachable pair ``(s, g)``, ``s < g``, is rolled
out once per phase, and the initial policy reaches every one-step goal; elsewhere
an unlearned policy acts uniformly at random (Lemma A.3's hard case).

The policy and value are tables (networks would make the test slow, and the
theorem is about the data, not the function class), but the data path is the
real one: the rollouts become ``Episodes`` in ``EpisodeStore``s, the failures go
through ``phase.augment`` (``relabel.relabel_episodes``, ``reduction.reduce_tasks``
with its CEM search over ``V(s0, sB) * V(sB, g)`` and two-segment execution from
the restored first state), and the offline phase weights every stored transition
with ``bc.episode_gae`` / ``bc.bc_weights`` and fits the tabular policy by weighted
maximum likelihood (the argmax of the summed weights of each action per (s, g)),
keeping the previous action where the dataset has no data (fine-tuning). The
value table is each phase's Monte-Carlo estimate from its own rollouts
(``gamma^(steps - 1)`` on success, as a critic would fit it).
"""

from __future__ import annotations

import functools
import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from envs_mjx.base import GoalEnv, Snapshot, State, bins_to_action
from pair_jax import algorithms, hyper
from pair_jax.blocks import bc
from pair_jax.config import CEMConfig, PAIRConfig, ReductionConfig, RelabelConfig, TrainConfig
from pair_jax.trainers import phase
from pair_jax.blocks.episodes import (
    ONLINE,
    Episodes,
    store_add,
    store_init,
    store_valid_steps,
    zero_padding,
)

TRAP_ACTION, ADVANCE = 0, 1
GAMMA, LAM, BETA = 0.99, 0.95, 1.0


class TrapChain(GoalEnv):
    """Footnote 3's MDP: advance ``s -> s + 1`` (from ``D``: into the trap) or fall into
    the absorbing trap ``D + 1``. Observation ``[s, goal]``; 2 action bins."""

    name = "trap_chain"
    goal_size = 1
    start_size = 1
    action_bins = 2
    success_threshold = 0.5

    def __init__(self, depth: int):
        self.depth = depth
        self.trap = depth + 1
        self.episode_length = depth + 1
        self.tasks = {}

    @property
    def action_size(self) -> int:
        return 1

    def sample_task(self, rng, task_params=None):
        k1, k2 = jax.random.split(rng)
        s = jax.random.randint(k1, (1,), 0, self.depth)
        return s.astype(jnp.float32), jax.random.randint(k2, (1,), s + 1, self.depth + 1
                                                         ).astype(jnp.float32)

    def reset_task(self, rng, start, goal):
        del rng
        pos, goal = jnp.asarray(start, jnp.float32), jnp.asarray(goal, jnp.float32)
        return self.initial_state({"pos": pos}, jnp.concatenate([pos, goal]), goal, pos)

    def step(self, state: State, action):
        pos = state.pipeline_state["pos"]
        advance = (action > 0) & (pos < self.depth)
        pos = jnp.where(advance, pos + 1.0, float(self.trap))
        return self.finish_step(state, {"pos": pos}, jnp.concatenate([pos, state.info["goal"]]),
                                pos)

    def snapshot(self, state):
        pos = state.pipeline_state["pos"]
        return Snapshot(qpos=pos, qvel=jnp.zeros_like(pos))

    def restore(self, snapshot, goal):
        return self.reset_task(None, snapshot.qpos, goal)

    def imagine(self, state, subgoal):
        return jnp.concatenate([subgoal, state.info["goal"]])

    def subgoal_bounds(self, state):
        return jnp.zeros((1,)), jnp.full((1,), float(self.depth))

    def project_subgoal(self, state, subgoal):
        low, high = self.subgoal_bounds(state)
        return jnp.clip(jnp.round(subgoal), low, high)


@struct.dataclass
class Table:
    """A tabular goal-conditioned policy: ``known[s, g]`` pairs act ``action[s, g]``,
    the others uniformly at random."""

    known: jax.Array
    action: jax.Array


def initial_table(depth: int) -> Table:
    """pi_0 reaches every one-step goal (Appendix A's assumption), nothing else."""
    n = depth + 2
    s = np.arange(n - 1)
    known = np.zeros((n, n), bool)
    known[s[:-1], s[:-1] + 1] = True
    return Table(known=jnp.asarray(known), action=jnp.full((n, n), ADVANCE, jnp.int32))


def table_act(table: Table):
    def act(obs, rng):
        s, g = obs[:, 0].astype(jnp.int32), obs[:, -1].astype(jnp.int32)
        explore = jax.random.randint(rng, s.shape, 0, 2)
        bins = jnp.where(table.known[s, g], table.action[s, g], explore)[:, None]
        return bins, bins_to_action(bins, 2)

    return act


def table_value(values: jax.Array):
    def value_fn(obs):
        return values[obs[..., 0].astype(jnp.int32), obs[..., -1].astype(jnp.int32)]

    return value_fn


def rollout_pairs(env: TrapChain, act, starts, goals, rng) -> Episodes:
    """One episode per task ``(starts[i], goals[i])``, as store-format ``Episodes``."""
    length = env.episode_length
    state0 = jax.vmap(lambda s, g: env.reset_task(None, s[None], g[None]))(starts, goals)

    def body(carry, key):
        state, ended = carry
        bins, env_action = act(state.obs, key)
        nxt = jax.vmap(env.step)(state, env_action)
        record = (state.obs, bins, nxt.info["achieved_goal"], nxt.reward, ~ended)
        return (nxt, ended | (nxt.done > 0.5)), record

    _, (obs, action, achieved, reward, live) = jax.lax.scan(
        body, (state0, jnp.zeros(starts.shape, bool)), jax.random.split(rng, length))
    batch_major = partial(jnp.swapaxes, axis1=0, axis2=1)
    live = batch_major(live)
    num = starts.shape[0]
    return zero_padding(Episodes(
        obs=batch_major(obs), action=batch_major(action), achieved_goal=batch_major(achieved),
        reward=batch_major(reward), mask=live, length=jnp.sum(live, 1).astype(jnp.int32),
        goal=goals[:, None], success=jnp.sum(batch_major(reward) * live, 1) > 0,
        start=jax.vmap(env.snapshot)(state0), start_achieved_goal=starts[:, None],
        provenance=jnp.full((num,), ONLINE, jnp.int32),
    ))


def monte_carlo_values(env: TrapChain, eps: Episodes) -> jax.Array:
    """``V[s, g]``: ``gamma^(steps - 1)`` where this phase's rollout of (s, g) succeeded."""
    n = env.depth + 2
    s = eps.start_achieved_goal[:, 0].astype(jnp.int32)
    g = eps.goal[:, 0].astype(jnp.int32)
    v = jnp.where(eps.success, GAMMA ** (eps.length - 1).astype(jnp.float32), 0.0)
    return jnp.eye(n).at[s, g].set(v)  # V(s, s) = 1: already there


def tabular_bc(table: Table, demos, values) -> Table:
    """Weighted max-likelihood on the dataset: per (s, g), the action of largest summed
    weight ``exp((R - V) / beta)`` (GAE advantage); pairs without data keep theirs."""
    n = table.known.shape[0]
    valid = store_valid_steps(demos)
    s = demos.data.obs[..., 0].astype(jnp.int32)
    g = demos.data.obs[..., -1].astype(jnp.int32)
    a = demos.data.action[..., 0]
    v = jnp.where(valid, values[s, g], 0.0)
    adv, _ = bc.episode_gae(demos.data.reward, v, valid, jnp.zeros(valid.shape[0]), GAMMA, LAM)
    w = jnp.where(valid, bc.bc_weights(adv, BETA), 0.0)
    score = jnp.zeros((n, n, 2)).at[s, g, a].add(w)
    has = score.sum(-1) > 0
    return Table(known=table.known | has,
                 action=jnp.where(has, jnp.argmax(score, -1), table.action).astype(jnp.int32))


@functools.lru_cache(maxsize=None)
def make_phase(depth: int, algo_name: str):
    """One jitted phase of ``algo_name`` ("pair" or "gcsl") on the chain of ``depth``."""
    env = TrapChain(depth)
    algo = algorithms.ALGORITHMS[algo_name]
    cfg = PAIRConfig(relabel=RelabelConfig(strategy="random"),
                     reduction=ReductionConfig(cem=CEMConfig(population=512)))
    hp = hyper.of(TrainConfig(pair=cfg))
    pairs = np.array([(s, g) for s in range(depth) for g in range(s + 1, depth + 1)], np.float32)
    starts, goals = jnp.asarray(pairs[:, 0]), jnp.asarray(pairs[:, 1])
    num = len(pairs)

    @jax.jit
    def run(table: Table, rng):
        k_roll, k_aug = jax.random.split(rng)
        act = table_act(table)
        eps = rollout_pairs(env, act, starts, goals, k_roll)
        values = monte_carlo_values(env, eps)
        ex = jax.tree.map(lambda x: x[0, 0], (eps.obs, eps.action, eps.achieved_goal))
        snap = jax.tree.map(lambda x: x[0], eps.start)

        def store(cap):
            return store_init(cap, env.episode_length, ex[0], ex[1], ex[2], snap)

        demos = store_add(store(3 * num), eps, eps.success)
        failures = store_add(store(num), eps, ~eps.success)
        demos, metrics, steps = phase.augment(env, act, table_value(values), demos, failures,
                                              k_aug, algo, cfg, hp)
        return tabular_bc(table, demos, values), {**metrics, "reduction_steps": steps}

    return run


def solved_pairs(table: Table, depth: int) -> np.ndarray:
    """``[s, g]`` bool: following the learned actions from s reaches g for sure."""
    known, action = np.asarray(table.known), np.asarray(table.action)
    out = np.zeros((depth + 1, depth + 1), bool)
    for s in range(depth):
        for g in range(s + 1, depth + 1):
            p = s
            while p < g and known[p, g] and action[p, g] == ADVANCE:
                p += 1
            out[s, g] = p == g
    return out


def phases_to_solve(depth: int, algo_name: str, seed: int, max_phases: int):
    """Phases until every reachable pair is solved (``max_phases + 1`` if never), the
    learned reach ``l_k`` after each phase, and the reduction demonstrations made."""
    run = make_phase(depth, algo_name)
    table, reach, reduced = initial_table(depth), [], 0
    for k in range(1, max_phases + 1):
        table, metrics = run(table, jax.random.PRNGKey(1000 * seed + k))
        reduced += int(metrics.get("data/reduction", 0))
        solved = solved_pairs(table, depth)
        # l_k: every pair with g - s <= l_k is solved
        reach.append(next((d - 1 for d in range(1, depth + 1)
                           if not all(solved[s, s + d] for s in range(depth + 1 - d))), depth))
        if reach[-1] == depth:
            return k, reach, reduced
    return max_phases + 1, reach, reduced


DEPTHS = (4, 8, 16, 32)
SEEDS = (0, 1, 2, 3)


@pytest.fixture(scope="module")
def phase_counts():
    """``{algo: {D: [(phases, reach, reduced) per seed]}}``."""
    return {
        "pair": {d: [phases_to_solve(d, "pair", s, 12) for s in SEEDS] for d in DEPTHS},
        "gcsl": {d: [phases_to_solve(d, "gcsl", s, 4 * d) for s in SEEDS] for d in DEPTHS},
    }


def test_pair_needs_log_d_phases(phase_counts):
    runs = phase_counts["pair"]
    for d, per_seed in runs.items():
        for k, reach, reduced in per_seed:
            assert k <= math.ceil(math.log2(d)), (d, k, reach)
            # Lemma A.1: from l_0 = 1 the reach at least doubles every phase
            assert all(r >= min(2 ** (i + 1), d) for i, r in enumerate(reach)), (d, reach)
            assert reduced > 0  # the reduction path made demonstrations
    means = np.array([np.mean([r[0] for r in runs[d]]) for d in DEPTHS])
    assert means[-1] - means[0] <= 3.5, means  # about +1 phase per doubling of D


def test_phasic_sl_without_reduction_needs_about_d_phases(phase_counts):
    runs = phase_counts["gcsl"]
    depths = np.array(DEPTHS, float)
    means = np.array([np.mean([r[0] for r in runs[d]]) for d in DEPTHS])
    assert all(r[2] == 0 for d in DEPTHS for r in runs[d])  # no reduction data
    assert (means <= 4 * depths).all(), means  # it does solve everything
    assert (means[1:] >= 0.4 * depths[1:]).all(), means
    # linear, not logarithmic: 4x the depth is about 4x the phases (PAIR: + 2)
    assert means[-1] / means[1] >= 2.4, means
    assert np.polyfit(depths, means, 1)[0] >= 0.5, means
    pair = np.mean([r[0] for r in phase_counts["pair"][32]])
    assert means[-1] >= 3 * pair, (means, pair)
