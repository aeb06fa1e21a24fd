"""The offline-RL variants of PAIR's SL phase (paper Sec. 6.1, B.2, B.3): the pluggable
offline step, phasic AWAC, phasic DT and the warm-start dataset.

Checked: the algorithm table and config validation; DT contexts by hand and against a
Python reference over a real rollout; the transformer reads only the visible past;
the replay ring and the dataset's transitions; each offline step lowers its own loss
on a fixed tiny dataset; the warm-start builder keeps only successful, consistently
relabeled episodes; one phase of each variant end to end (Push and the line probe).
"""

from __future__ import annotations

import io
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from envs_mjx.wrappers import AutoReset
import envs_mjx
from pair_jax.blocks import awac as awac_blocks
from pair_jax.blocks import replay
from pair_jax.nets import q as q_nets
from pair_jax import algorithms, config, presets
from pair_jax.blocks import warm_start
from pair_jax.blocks.episodes import ONLINE, RELABELED, episode_start, store_init, store_valid_steps
from pair_jax.nets.networks import ActionDist, make_networks
from pair_jax.run import loop
from pair_jax.run.build import make_trainer
from pair_jax.run.ckpt import Checkpointer
from pair_jax.nets import dt as dt_nets
from pair_jax.trainers import awac, parts
from pair_jax.trainers import dt
from pair_jax.trainers import phase
from pair_jax.trainers.ppo import PPOTrainer
from tests.test_phase import _line_store, tiny_line, tiny_pair
from tests import one_lane

def _adam_steps(opt_state) -> int:
    """The step count of the (single) Adam inside an optax state."""
    is_adam = lambda x: isinstance(x, optax.ScaleByAdamState)  # noqa: E731
    (adam,) = [s for s in jax.tree.leaves(opt_state, is_leaf=is_adam) if is_adam(s)]
    return int(adam.count)


TINY_DT = {"pair.dt.embed": 16, "pair.dt.layers": 1, "pair.dt.extractor_hidden": (16,)}
TINY_AWAC = {"pair.awac.online_steps": 2 * 8 * 8, "pair.awac.unroll_length": 8,
             "pair.awac.updates_per_iteration": 4, "pair.awac.offline_updates": 8,
             "pair.awac.batch_size": 32, "pair.awac.replay_capacity": 512}


# ------------------------------------------------------------- table, configs
def test_variants_in_the_algorithm_table():
    a = algorithms.ALGORITHMS
    assert (a["phasic_awac"].online, a["phasic_awac"].offline) == ("awac", "awac")
    assert (a["phasic_dt"].online, a["phasic_dt"].offline) == ("ppo", "dt")
    assert a["pair"].offline == "awbc" and set(parts.OFFLINE) == {"awbc", "awac", "dt"}
    for algo in a.values():  # every named part has an implementation
        assert algo.networks in parts.NETWORKS and algo.online in parts.ONLINE
        assert algo.offline in parts.OFFLINE and algo.trainer in ("ppo", "phase")
    push = presets.preset("push", "gpu")
    awac_cfg = config.replace(push, algo="phasic_awac")
    dt_cfg = config.replace(push, algo="phasic_dt")
    # B.2.1: AWAC switches after 200k samples; DT does PAIR's PPO iterations per phase
    awac_plan, dt_plan = algorithms.plan(awac_cfg), algorithms.plan(dt_cfg)
    assert awac_plan.online_steps == 200 * 1024
    assert awac_plan.online_iterations == 200 * 1024 // (1024 * 8) == 25
    assert dt_plan.online_iterations == algorithms.plan(
        config.replace(push, algo="pair")).online_iterations == 10
    assert awac_plan.warm_start_transitions == 15_000
    assert dt_plan.warm_start_transitions == 55_000
    for c in (awac_cfg, dt_cfg):  # Push: relabeling only, no intrinsic reward for AWAC
        r = algorithms.plan(c).algo
        assert r.relabel and not r.reduction and r.phasic
    assert not algorithms.ALGORITHMS[awac_cfg.algo].intrinsic
    assert algorithms.ALGORITHMS[dt_cfg.algo].intrinsic
    base = tiny_line("/tmp/unused")
    awac_t = make_trainer(config.replace(base, algo="phasic_awac"))
    assert isinstance(awac_t, phase.PhaseTrainer) and isinstance(awac_t.online, awac.AWACOnline)
    assert isinstance(awac_t.offline, awac.AWACOffline) and awac_t.offline.model is awac_t.online.model
    dt_t = make_trainer(config.replace(base, algo="phasic_dt"))
    assert isinstance(dt_t.nets, dt_nets.DTNetworks) and dt_t.offline.inputs is not None
    pair_t = make_trainer(config.replace(base, algo="pair"))
    assert isinstance(pair_t.online, phase.PPOOnline) and pair_t.offline.inputs is None
    assert isinstance(make_trainer(config.replace(base, algo="ppo")), PPOTrainer)
    assert config.TrainConfig.from_dict(awac_cfg.to_dict()) == awac_cfg


@pytest.mark.parametrize("changes,match", [
    ({"algo": "phasic_awac", "pair.awac.online_steps": 1000},
     r"pair.awac.online_steps: N_online = 1000 is not a multiple of the collection"),
    ({"algo": "phasic_awac", "pair.awac.replay_capacity": 100}, "pair.awac.replay_capacity"),
    ({"algo": "phasic_awac", "pair.awac.tau": 0.0}, r"pair.awac.tau: must be in \(0, 1\]"),
    ({"algo": "phasic_dt", "pair.dt.heads": 3}, "pair.dt.heads: 3 does not divide"),
    ({"algo": "sil", "pair.warm_start.enabled": True}, "pair.warm_start.enabled: algo 'sil'"),
    ({"algo": "phasic_dt", "pair.warm_start.transitions": 0}, "pair.warm_start.transitions"),
])
def test_variant_validation_names_the_field(changes, match):
    with pytest.raises(config.ConfigError, match=match):
        config.replace(presets.preset("push", "cpu"), **changes).validate()


def test_warm_start_must_fit_the_dataset(tmp_path):
    cfg = tiny_line(tmp_path, algo="phasic_dt", **{"pair.warm_start.enabled": True,
                                                   "pair.warm_start.transitions": 48 * 30 + 1})
    with pytest.raises(config.ConfigError, match="pair.warm_start.transitions: 1441 steps"):
        make_trainer(cfg)


# ------------------------------------------------------------------ contexts
def test_episode_context_by_hand():
    length, k = 8, 5
    obs = np.stack([np.arange(length), 100 + np.arange(length)], -1).astype(np.float32)
    act = (np.arange(length) % 3)[:, None].astype(np.int32) + 1
    rew = np.zeros(length, np.float32)
    rew[5] = 1.0
    rew[7] = 5.0  # past the current step: never read
    cur = np.array([-1.0, -2.0], np.float32)
    c = jax.device_get(dt_nets.episode_context(obs, act, rew, jnp.int32(2), cur, k, 1.0))
    np.testing.assert_array_equal(c.mask, [0, 0, 1, 1, 1])
    np.testing.assert_array_equal(c.obs, [[0, 0], [0, 0], obs[0], obs[1], cur])
    np.testing.assert_array_equal(c.action[:, 0], [0, 0, act[0, 0], act[1, 0], 0])
    np.testing.assert_array_equal(c.timestep, [0, 0, 0, 1, 2])
    np.testing.assert_array_equal(c.rtg, [0, 0, 1, 1, 1])
    c = jax.device_get(dt_nets.episode_context(obs, act, rew, jnp.int32(7), cur, k, 1.0))
    np.testing.assert_array_equal(c.mask, [1] * 5)
    np.testing.assert_array_equal(c.obs, [obs[3], obs[4], obs[5], obs[6], cur])
    np.testing.assert_array_equal(c.action[:, 0], [act[3, 0], act[4, 0], act[5, 0], act[6, 0], 0])
    np.testing.assert_array_equal(c.timestep, [3, 4, 5, 6, 7])
    np.testing.assert_array_equal(c.rtg, [1, 1, 1, 0, 0])  # the reward of step 5 is spent
    c0 = jax.device_get(dt_nets.episode_context(obs, act, rew, jnp.int32(0), cur, k, 1.0))
    np.testing.assert_array_equal(c0.mask, [0, 0, 0, 0, 1])
    np.testing.assert_array_equal(c0.obs[-1], cur)


def test_transformer_reads_only_the_visible_past():
    cfg = config.replace(config.TrainConfig(), **{**TINY_DT, "pair.dt.layers": 2})
    nets = dt_nets.make_dt_networks(cfg, 2, 3, 10)
    params = nets.init(jax.random.PRNGKey(0), 3)
    rng = np.random.default_rng(0)
    ctx = dt_nets.Context(obs=jnp.asarray(rng.normal(size=(1, 5, 3)), jnp.float32),
                     action=jnp.asarray(rng.integers(0, 3, (1, 5, 2)), jnp.int32),
                     rtg=jnp.ones((1, 5)), timestep=jnp.asarray([[0, 0, 0, 1, 2]]),
                     mask=jnp.asarray([[False, False, True, True, True]]))

    @jax.jit
    def outputs(c):
        v_total, v_sparse = nets.values(params, c)
        return jnp.concatenate([jnp.ravel(nets.policy_out(params, c)), jnp.ravel(v_total),
                                jnp.ravel(v_sparse)])

    ref = outputs(ctx)
    hidden = ctx.replace(obs=ctx.obs.at[0, :2].set(7.0), action=ctx.action.at[0, :2].set(2)
                         .at[0, 4].set(1), rtg=ctx.rtg.at[0, :2].set(-3.0))
    np.testing.assert_allclose(outputs(hidden), ref, atol=1e-5)  # padding, current action
    seen = ctx.replace(obs=ctx.obs.at[0, 2].set(7.0))
    assert np.abs(outputs(seen) - ref).max() > 1e-3  # the past is read
    seen = ctx.replace(action=ctx.action.at[0, 3].set((ctx.action[0, 3] + 1) % 3))
    assert np.abs(outputs(seen) - ref).max() > 1e-3
    # batched leading shapes [T, B] come back as they went in
    batch = jax.tree.map(lambda x: jnp.broadcast_to(x, (4, 3) + x.shape[1:]), ctx)
    assert jax.eval_shape(nets.policy_out, params, batch).shape == (4, 3, 2, 3)
    assert jax.eval_shape(nets.values, params, batch)[0].shape == (4, 3)


@pytest.fixture(scope="module")
def line_dt(tmp_path_factory):
    cfg = tiny_line(tmp_path_factory.mktemp("dt"), algo="phasic_dt",
                    **{**TINY_DT, "ppo.unroll_length": 40, "pair.online_steps": 8 * 40})
    trainer = make_trainer(cfg)
    return trainer, one_lane.start(trainer, 0)


def test_dt_rollout_contexts_equal_a_reference_loop(line_dt):
    trainer, ps = line_dt
    k = trainer.cfg.pair.dt.context
    length = trainer.cfg.ppo.unroll_length
    _, tr = jax.device_get(jax.jit(lambda s, key: trainer.collect(s, key, length))(
        ps, jax.random.PRNGKey(1)))
    steps, envs = tr.done.shape
    assert tr.done.any(axis=0).all()  # every env ended an episode
    for b in range(envs):
        hist = []  # (obs, action) of the episode in progress
        for t in range(steps):
            c = jax.tree.map(lambda x: x[t, b], tr.obs)
            n = len(hist)
            assert c.mask.tolist() == [False] * max(k - 1 - n, 0) + [True] * min(n + 1, k)
            past = hist[-(k - 1):] if k > 1 else []
            want_obs = [o for o, _ in past] + [c.obs[-1]]
            np.testing.assert_array_equal(c.obs[k - len(want_obs):], np.stack(want_obs))
            for j, (_, a) in enumerate(past):
                np.testing.assert_array_equal(c.action[k - 1 - len(past) + j], a)
            assert c.timestep[-1] == n and (c.rtg[c.mask] == 1.0).all()
            nc = jax.tree.map(lambda x: x[t, b], tr.next_obs)
            np.testing.assert_array_equal(nc.obs[:-1][c.mask[1:]], c.obs[1:][c.mask[1:]])
            np.testing.assert_array_equal(nc.action[-2], tr.action[t, b])
            assert nc.timestep[-1] == n + 1 and nc.rtg[-1] == 1.0 - tr.reward[t, b]
            if t > 0 and not tr.done[t - 1, b]:  # the current obs is the last step's next obs
                np.testing.assert_array_equal(c.obs[-1], tr.next_obs.obs[t - 1, b, -1])
            hist.append((c.obs[-1], tr.action[t, b]))
            if tr.done[t, b]:
                hist = []


# ------------------------------------------------------------- AWAC buffers
def test_replay_ring_and_dataset_transitions():
    rep = replay.replay_init(5, jnp.zeros(2), jnp.zeros(1, jnp.int32))

    def rows(start, n):
        v = jnp.arange(start, start + n, dtype=jnp.float32)
        return replay.TransitionBatch(obs=jnp.stack([v, v], -1), action=v[:, None].astype(jnp.int32),
                                    reward=v, next_obs=jnp.stack([v, v], -1) + 1,
                                    terminal=v > 100, mask=jnp.zeros(n, bool))

    assert not bool(replay.replay_sample(rep, jax.random.PRNGKey(0), 4).mask.any())
    rep = replay.replay_add(rep, rows(0, 3))
    rep = replay.replay_add(rep, rows(3, 3))  # wraps: slot 0 now holds 5
    np.testing.assert_array_equal(rep.data.reward, [5, 1, 2, 3, 4])
    assert int(rep.size) == 5 and int(rep.next_index) == 1 and bool(rep.data.mask.all())
    s = replay.replay_sample(rep, jax.random.PRNGKey(0), 64)
    assert set(np.asarray(s.reward).tolist()) == {1, 2, 3, 4, 5} and bool(s.mask.all())
    np.testing.assert_array_equal(s.next_obs, s.obs + 1)
    with pytest.raises(ValueError, match="do not fit"):
        replay.replay_add(rep, rows(0, 6))

    store = _line_store([(0.0, 0.3, [2] * 3), (0.3, 0.0, [0] * 2)], 4, 5)
    d = jax.device_get(replay.dataset_transitions(store))
    assert d.mask.sum() == 5 and d.terminal.sum() == 2
    obs = np.asarray(store.data.obs)
    for e, n in ((0, 3), (1, 2)):
        for t in range(n):
            i = e * 5 + t
            assert d.mask[i] and d.terminal[i] == (t == n - 1) and d.reward[i] == (t == n - 1)
            if t < n - 1:
                np.testing.assert_array_equal(d.next_obs[i], obs[e, t + 1])


def test_expected_q_is_exact_for_small_categorical_spaces():
    cfg = config.TrainConfig(network=config.NetworkConfig(policy_hidden=(8,), value_hidden=(8,)))
    nets = make_networks(cfg.network, 2, 3)
    model = q_nets.make_awac_networks(nets, cfg)
    assert model.table.shape == (9, 2)
    q_params = model.q.init(jax.random.PRNGKey(0), jnp.zeros((1, 4)), jnp.zeros((1, 2)))
    obs = jax.random.normal(jax.random.PRNGKey(1), (3, 4))
    logits = jax.random.normal(jax.random.PRNGKey(2), (3, 2, 3))
    exact = jax.jit(model.expected_q)(q_params, obs, logits, None)
    p = np.asarray(jax.nn.softmax(logits, -1))
    pairs = jnp.asarray([[a0, a1] for a0 in range(3) for a1 in range(3)])
    q_min = np.asarray(jax.jit(jax.vmap(lambda a: model.q_values(
        q_params, obs, jnp.broadcast_to(a, (3, 2))).min(0)))(pairs))  # [9, 3]
    want = sum(p[:, 0, a0] * p[:, 1, a1] * q_min[i] for i, (a0, a1) in enumerate(pairs.tolist()))
    np.testing.assert_allclose(exact, want, rtol=1e-5, atol=1e-6)
    sampled = jax.jit(q_nets.AWACNetworks(nets, model.q, None, 4096).expected_q)(
        q_params, obs, logits, jax.random.PRNGKey(3))
    np.testing.assert_allclose(sampled, want, atol=0.05)


# --------------------------------------------- each offline step lowers its loss
def _nll(trainer, params, store):
    """Mean -log pi of the dataset's actions (contexts for DT)."""
    valid = np.asarray(store_valid_steps(store)).reshape(-1)
    idx = jnp.asarray(np.flatnonzero(valid))
    action = store.data.action.reshape((-1,) + store.data.action.shape[2:])[idx]
    if isinstance(trainer.nets, dt_nets.DTNetworks):
        x = dt.dataset_contexts(store, idx, trainer.cfg.pair.dt)
    else:
        x = store.data.obs.reshape((-1, store.data.obs.shape[-1]))[idx]
    return -float(trainer.nets.dist.log_prob(trainer.nets.policy_out(params, x), action).mean())


OFFLINE_CASES = {
    "awbc": ("pair", {"pair.bc.epochs": 30, "pair.bc.batch_size": 4,
                      "pair.bc.learning_rate": 1e-2}),
    "dt": ("phasic_dt", {**TINY_DT, "pair.bc.epochs": 30, "pair.bc.batch_size": 4,
                         "pair.bc.learning_rate": 3e-3}),
    "awac": ("phasic_awac", {"pair.awac.offline_updates": 300, "pair.awac.batch_size": 8,
                             "pair.awac.actor_lr": 3e-3, "pair.awac.critic_lr": 3e-3,
                             "pair.awac.tau": 0.05}),
}


@pytest.mark.parametrize("step", sorted(OFFLINE_CASES))
def test_offline_step_lowers_its_loss(tmp_path, step):
    algo, changes = OFFLINE_CASES[step]
    trainer = make_trainer(tiny_line(tmp_path, algo=algo, **changes))
    assert trainer.algo.offline == step
    ps = one_lane.start(trainer, 0)
    store = _line_store([(0.0, 0.5, [2] * 5), (0.3, 0.0, [0] * 3), (-0.2, 0.0, [2, 2])], 4, 6)
    offline = jax.jit(lambda s, d, k: trainer.offline(s, d, k, trainer.hp))
    new, metrics = offline(ps, store, jax.random.PRNGKey(1))
    before, after = _nll(trainer, ps.params, store), _nll(trainer, new.params, store)
    assert after < before - 0.3, (before, after)
    assert all(np.isfinite(v) for v in jax.device_get(metrics).values())
    if step == "awac":  # the critics fit the dataset's TD targets too
        data = replay.dataset_transitions(store)
        loss = lambda p: float(awac_blocks.awac_losses(trainer.online.model, p, data, jax.random.PRNGKey(2),  # noqa: E731
                                                trainer.cfg.pair.awac, 0.99, trainer.hp.awac)["loss/awac_critic"])
        assert loss(new.params) < 0.5 * loss(ps.params), (loss(ps.params), loss(new.params))
        assert int(metrics["awac_offline/transitions"]) == 10
        assert _adam_steps(new.opt_state["critic"]) == 300
    else:  # only the policy (DT: the whole shared transformer) moved
        jax.tree.map(np.testing.assert_array_equal, new.params["obs_stats"],
                     ps.params["obs_stats"])
        assert int(metrics["bc/steps"]) == 30 * math.ceil(10 / 4)
        if step == "awbc":
            jax.tree.map(np.testing.assert_array_equal, new.params["value"], ps.params["value"])


# ------------------------------------------------------------------ warm start
def test_warm_start_yields_only_successful_relabeled_episodes():
    env = envs_mjx.make("push_near")
    dist = ActionDist(env.action_size, env.action_bins)
    s0 = env.reset(jax.random.PRNGKey(0))
    st = episode_start(env, s0)
    store = store_init(64, env.episode_length, s0.obs, jnp.zeros(2, jnp.int32), st.goal,
                       st.snapshot)
    cfg = config.WarmStartConfig(num_envs=16, unroll_length=20, max_rounds=20)
    build = jax.jit(lambda s, k: warm_start.build(env, AutoReset(env), dist, s, k, cfg, 300))
    out, m = jax.device_get(build(store, jax.random.PRNGKey(1)))
    d, v = out.data, out.valid
    total = int(d.mask[v].sum())
    assert 300 - env.episode_length < total <= 300 and int(m["warm_start/transitions"]) == total
    counts = np.bincount(d.provenance[v], minlength=3)
    assert counts[ONLINE] > 0 and counts[RELABELED] > 0 and counts.sum() == int(v.sum())
    np.testing.assert_array_equal(out.added, counts)
    assert int(m["warm_start/env_steps"]) == int(m["warm_start/rounds"]) * 16 * 20
    for i in np.flatnonzero(v):
        n = int(d.length[i])
        assert d.success[i] and d.mask[i].sum() == n
        # reward 1 exactly at the last step, and it is the env's own reward for the goal
        rewards = np.asarray(env.reward(d.achieved_goal[i, :n], d.goal[i][None]))
        np.testing.assert_array_equal(rewards, np.eye(n)[n - 1])
        np.testing.assert_array_equal(d.reward[i, :n], rewards)
        np.testing.assert_array_equal(d.obs[i, :n, -2:], np.broadcast_to(d.goal[i], (n, 2)))
        np.testing.assert_array_equal(d.obs[i, 0, :4], d.start.qpos[i][:4])  # from its start
        np.testing.assert_array_equal(d.start_achieved_goal[i], d.start.qpos[i][2:4])
        assert ((d.action[i, :n] >= 0) & (d.action[i, :n] < 3)).all()
        if d.provenance[i] == RELABELED:  # a goal it reached, not met at the start
            assert float(env.reward(d.start_achieved_goal[i], d.goal[i])) == 0.0
        else:  # a random-policy success on its own task
            assert d.provenance[i] == ONLINE


# -------------------------------------------------------- phases end to end
@pytest.fixture(scope="module")
def awac_push(tmp_path_factory):
    """One phasic AWAC call on Push: ``(cfg, trainer, ps0, ps, metrics)``."""
    cfg = tiny_pair(tmp_path_factory.mktemp("awac"), algo="phasic_awac",
                    **{"pair.reduction.enabled": False, **TINY_AWAC})
    trainer = make_trainer(cfg)
    ps0 = one_lane.start(trainer, 3)
    ps, m = jax.device_get(one_lane.step(trainer, ps0))
    return cfg, trainer, ps0, ps, m


def test_phasic_awac_phase_on_push(awac_push, tmp_path):
    cfg, trainer, ps0, ps, m = awac_push
    assert isinstance(ps, phase.PhaseState) and ps.replay is not None
    assert bool(m["finite_params"]) and bool(m["finite_obs"])
    online = 2 * 8 * 8
    assert int(ps.phase) == 1 and int(ps.iteration) == 2 and int(ps.env_steps) == online
    # every online step went into the replay buffer, successes as terminal
    r = ps.replay
    assert int(r.size) == online and r.data.mask.sum() == online
    np.testing.assert_array_equal(r.data.terminal[:online], r.data.reward[:online] > 0.5)
    np.testing.assert_array_equal(r.data.obs[:online, -2:], r.data.next_obs[:online, -2:])
    # the dataset: this phase's successes and relabeled failures, all used offline
    counts = np.bincount(ps.demos.data.provenance[ps.demos.valid], minlength=3)
    assert counts[ONLINE] == int(m["successes"]) and counts.sum() > 0
    np.testing.assert_array_equal(counts, [m["data/online"], m["data/relabeled"], 0])
    assert int(m["awac_offline/transitions"]) == int(m["data/transitions"])
    # updates: 2 rounds x 4 online, 8 offline; targets trail the critics
    assert _adam_steps(ps.opt_state["critic"]) == _adam_steps(ps.opt_state["actor"]) == 16
    q, qt, q0 = ps.params["q"], ps.params["q_target"], ps0.params["q"]
    leaf = lambda t: np.asarray(jax.tree.leaves(t)[0])  # noqa: E731
    assert 0 < np.abs(leaf(qt) - leaf(q0)).max() < np.abs(leaf(q) - leaf(q0)).max()
    for key in ("loss/awac_critic", "loss/awac_actor", "loss/awac_offline_critic"):
        assert np.isfinite(m[key])
    assert "loss/total" not in m and "bc/steps" not in m
    # the whole state (replay buffer included) survives a checkpoint
    ckpt = Checkpointer(str(tmp_path / "ck"), 1)
    ckpt.save(1, ps, cfg.to_dict(), {"calls": 1, "env_steps": int(ps.env_steps)})
    restored, _ = ckpt.restore(1, trainer.program.abstract_state(), cfg)
    ckpt.close()
    for a, b in zip(jax.tree.leaves(ps), jax.tree.leaves(restored), strict=True):
        np.testing.assert_array_equal(a, b)


# slow: one more compiled MJX rollout. Fast, phasic AWAC's evaluation runs on the line
# probe (test_gpu_paths.py::test_phasic_awac_and_dt_advance_the_curriculum[phasic_awac])
# and evaluation on Push in test_seeds.py (PPO, 2 seeds)
@pytest.mark.slow
def test_phasic_awac_evaluates_on_push(awac_push):
    _, trainer, _, ps, _ = awac_push
    assert 0.0 <= float(trainer.evaluate(ps.params, jax.random.PRNGKey(0))["success"]) <= 1.0


@pytest.mark.slow  # over a minute on 2 cores: make test-all runs it
def test_phasic_dt_phase_warm_started_on_line(tmp_path):
    cfg = tiny_line(tmp_path, algo="phasic_dt",
                    **{**TINY_DT, "pair.warm_start.enabled": True,
                       "pair.warm_start.transitions": 200, "pair.warm_start.num_envs": 16,
                       "pair.warm_start.unroll_length": 30, "pair.bc.batch_size": 32})
    trainer = make_trainer(cfg)
    ps0 = jax.device_get(one_lane.start(trainer, 0))
    # the run starts from the offline phase on the warm-start dataset
    warm = int(ps0.demos.data.mask[ps0.demos.valid].sum())
    assert 200 - 30 < warm <= 200 and int(ps0.env_steps) == 0
    assert _adam_steps(ps0.bc_opt_state) == 2 * math.ceil(warm / 32)
    ps, m = jax.device_get(one_lane.step(trainer, jax.device_put(ps0)))
    assert int(ps.phase) == 1 and int(ps.env_steps) == 2 * 128
    counts = np.bincount(ps.demos.data.provenance[ps.demos.valid], minlength=3)
    assert counts[ONLINE] == int(m["successes"])  # rebuilt from this phase's data
    assert int(m["bc/steps"]) == 2 * math.ceil(int(m["data/transitions"]) / 32)
    assert np.isfinite(m["loss/total"]) and np.isfinite(m["loss/bc"]) and m["reward/intrinsic"] != 0
    assert _adam_steps(ps.bc_opt_state) == _adam_steps(ps0.bc_opt_state) + int(m["bc/steps"])
    assert 0.0 <= float(trainer.evaluate(ps.params, jax.random.PRNGKey(0))["success"]) <= 1.0


@pytest.mark.slow
def test_phasic_dt_phase_warm_started_on_push(tmp_path):
    cfg = tiny_pair(tmp_path, algo="phasic_dt",
                    **{**TINY_DT, "pair.reduction.enabled": False,
                       "pair.warm_start.enabled": True, "pair.warm_start.transitions": 200,
                       "pair.warm_start.num_envs": 16, "pair.warm_start.unroll_length": 20})
    trainer = make_trainer(cfg)
    ps0 = jax.device_get(one_lane.start(trainer, 0))
    warm = int(ps0.demos.data.mask[ps0.demos.valid].sum())
    assert 200 - 20 < warm <= 200
    assert _adam_steps(ps0.bc_opt_state) == 2 * math.ceil(warm / 16)
    ps, m = jax.device_get(one_lane.step(trainer, jax.device_put(ps0)))
    assert int(ps.phase) == 1 and int(ps.env_steps) == 2 * 8 * 24 and bool(m["finite_params"])
    counts = np.bincount(ps.demos.data.provenance[ps.demos.valid], minlength=3)
    np.testing.assert_array_equal(counts, [m["data/online"], m["data/relabeled"], 0])
    assert int(m["bc/steps"]) == 2 * math.ceil(int(m["data/transitions"]) / 16)
    assert np.isfinite(m["loss/total"]) and np.isfinite(m["loss/bc"])


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["phasic_awac", "phasic_dt"])
def test_variant_learns_line_reach(tmp_path, algo):
    changes = {
        "ppo.num_envs": 32, "ppo.unroll_length": 32, "ppo.num_minibatches": 4,
        "ppo.num_epochs": 4, "ppo.learning_rate": 3e-3,
        "network.policy_hidden": (32, 32), "network.value_hidden": (32, 32),
        "pair.online_steps": 4 * 1024, "pair.stores.demo_capacity": 1024,
        "pair.stores.failure_capacity": 256, "pair.bc.epochs": 4, "pair.bc.batch_size": 64,
        "pair.bc.learning_rate": 1e-3, "pair.dt.embed": 32, "pair.dt.layers": 1,
        "pair.dt.extractor_hidden": (32,), "pair.awac.online_steps": 4 * 1024,
        "pair.awac.unroll_length": 32, "pair.awac.updates_per_iteration": 32,
        "pair.awac.offline_updates": 256, "pair.awac.batch_size": 256,
        "pair.awac.replay_capacity": 100_000, "pair.awac.actor_lr": 1e-3,
        "pair.awac.critic_lr": 1e-3, "pair.awac.tau": 0.02,
        "run.total_env_steps": 24 * 1024, "run.eval_episodes": 256, "run.checkpoint_every": 100,
    }
    cfg = tiny_line(tmp_path, algo=algo, **changes)
    trainer = make_trainer(cfg)
    before = float(trainer.evaluate(one_lane.start(trainer, 0).params,
                                    jax.random.PRNGKey(1))["success"])
    params = loop.train(cfg, out=io.StringIO())["state"].params
    after = float(trainer.evaluate(params, jax.random.PRNGKey(1))["success"])
    far = float(trainer.evaluate(params, jax.random.PRNGKey(1), task="far")["success"])
    # run seeds 0-2 (AMD EPYC 2-core CPU, 2026-12-17; seed 0 is this test's): phasic AWAC
    # before 0.31-0.42, phasic DT before 0.40-0.46, after 1.0 and far 1.0 each;
    # the bounds are test_train's: 0.14 above the worst untrained and 0.1 below the worst
    # trained success
    assert before < 0.6 and after > 0.9 and far == 1.0, (before, after, far)



def test_awac_update_takes_the_token_policy_through_the_networks():
    """AWAC's actor and critic targets call the policy as ``Networks.policy_out`` does
    (normalised, then cut into tokens): on stacking's token networks the update traces
    (shapes only, nothing compiled); it raised TypeError when it applied the policy
    module to flat observations."""
    cfg = config.replace(presets.preset("stacking", "cpu"), algo="phasic_awac",
                         **{"pair.online_adaptive": False, **TINY_AWAC})
    trainer = make_trainer(cfg)
    ps = trainer.one_seed_abstract()
    n, obs = 8, trainer.env.observation_size
    shape, dtype = trainer.nets.dist.action_shape_dtype()
    batch = replay.TransitionBatch(
        obs=jax.ShapeDtypeStruct((n, obs), jnp.float32),
        action=jax.ShapeDtypeStruct((n,) + shape, dtype),
        reward=jax.ShapeDtypeStruct((n,), jnp.float32),
        next_obs=jax.ShapeDtypeStruct((n, obs), jnp.float32),
        terminal=jax.ShapeDtypeStruct((n,), bool), mask=jax.ShapeDtypeStruct((n,), bool))
    online = trainer.online
    params, _, metrics = jax.eval_shape(
        lambda p, o, b, k: awac_blocks.awac_update(online.model, online.optimizers, p, o, b, k,
                                                   cfg.pair.awac, cfg.ppo.gamma,
                                                   trainer.hp.awac),
        ps.params, ps.opt_state, batch, jax.random.PRNGKey(1))
    assert jax.tree.structure(params) == jax.tree.structure(ps.params)
    assert metrics["loss/awac_actor"].shape == ()
