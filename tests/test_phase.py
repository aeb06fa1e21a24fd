"""The phase loop and the algorithm switches: configs and CLI, the offline phase and
the joined SL loss on hand-made data, one whole PAIR phase on Push with the
dataset / failure buffer / counters checked against what the phase saw, and a PAIR
run resumed from a checkpoint equal to an uninterrupted one."""

from __future__ import annotations

import dataclasses
import io
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from envs_mjx.antmaze import AntMaze
from envs_mjx.base import Snapshot
from envs_mjx.push import Push
import envs_mjx
from pair_jax.blocks import bc
from pair_jax.blocks import sil as sil_loss_mod
from pair_jax import algorithms, cli, config, presets
from pair_jax.blocks import ppo
from pair_jax.hyper import BCHyper, PPOHyper
from pair_jax.blocks.episodes import ONLINE, REDUCTION, RELABELED, Episodes, store_add, store_init
from pair_jax.nets.networks import make_networks
from pair_jax.run import loop
from pair_jax.run.build import make_trainer
from pair_jax.trainers import phase
from pair_jax.trainers.ppo import PPOTrainer
from tests.probe_env import LineReach
from tests import one_lane


class NearPush(Push):
    """Push with the hand starting next to the puck, goals near it and 20-step
    episodes, so that a random policy pushes, succeeds and fails in a tiny run."""

    name = "push_near"

    def __init__(self, **overrides):
        super().__init__(**{"hand_center": (0.07, 0.0), "goal_half": 0.1,
                            "episode_length": 20, **overrides})


envs_mjx.registry.setdefault("line_reach", LineReach)
envs_mjx.registry.setdefault("push_near", NearPush)


# ----------------------------------------------------------------- config, CLI
def test_algo_is_checked_against_the_algorithm_table():
    # ``algo`` is a name of the registry (one registered at run time is one too:
    # docs/adding-an-algorithm.md); its --help names every built-in algorithm
    import inspect
    import re

    doc = re.search(r'algo: str = "pair"\n\s*"""(.*?)"""', inspect.getsource(config), re.S)
    assert all(re.search(rf"\b{name}\b", doc.group(1)) for name in algorithms.ALGORITHMS)
    with pytest.raises(config.ConfigError, match="unknown algorithm 'nope'"):
        config.TrainConfig(algo="nope").validate()
    a = algorithms.ALGORITHMS
    assert a["pair"].relabel and a["pair"].reduction and a["pair"].offline_bc
    assert not a["pair_no_reduction"].reduction and not a["pair_no_relabel"].relabel
    assert not a["gcsl"].online_rl and not a["gcsl"].weighted_bc and a["gcsl_buffer"].keep_dataset
    assert a["sir"].joint_sl and a["sir"].reduction and not a["sil"].reduction
    assert not any(a[n].offline_bc for n in ("ppo", "sil", "sir"))


def test_presets_follow_table_2():
    push, ant = presets.preset("push", "gpu"), presets.preset("antmaze", "gpu")
    assert push.pair.online_steps == 10 * 2**14 and ant.pair.online_steps == 20 * 2**18
    pair = lambda c: config.replace(c, algo="pair")  # noqa: E731
    push_plan, ant_plan = algorithms.plan(pair(push)), algorithms.plan(pair(ant))
    assert push_plan.online_iterations == 10 and ant_plan.online_iterations == 20
    # the paper's Push PAIR relabels only; AntMaze PAIR relabels and reduces
    assert not push_plan.algo.reduction and push_plan.algo.relabel
    assert ant_plan.algo.reduction
    for c in (push, ant, presets.preset("push"), presets.preset("antmaze")):
        assert c.ppo.intrinsic_alpha == 0.5 and c.pair.bc.batch_size == 64
        assert c.pair.bc.epochs == 10 and c.pair.bc.beta == 1.0
        for name in algorithms.ALGORITHMS:
            if name != "sir" or c.env == "antmaze":
                config.replace(c, algo=name).validate()
    sil = config.replace(ant, algo="sil")
    assert algorithms.ALGORITHMS["sil"].intrinsic and algorithms.plan(sil).phases_per_call == 4
    assert not algorithms.ALGORITHMS["pair_no_rint"].intrinsic
    assert config.TrainConfig.from_dict(ant.to_dict()) == ant


@pytest.mark.parametrize("changes,match", [
    ({"algo": "pair", "pair.online_steps": 1000},
     r"pair.online_steps: N_online = 1000 is not a multiple of the PPO batch .* = 2048"),
    ({"algo": "sir"}, "pair.reduction.enabled: algo 'sir'"),
    ({"algo": "pair", "pair.reduction.chunk": 300}, "pair.reduction.chunk: 300 does not divide"),
    ({"algo": "gcsl", "pair.bc.beta": 0.0}, "pair.bc.beta: must be > 0"),
    ({"algo": "pair", "pair.stores.demo_capacity": 0}, "pair.stores.demo_capacity"),
    ({"algo": "pair", "pair.reduction.cem.elite_frac": 2.0}, "pair.reduction.cem.elite_frac"),
])
def test_validation_names_the_pair_field(changes, match):
    with pytest.raises(config.ConfigError, match=match):
        config.replace(presets.preset("push", "cpu"), **changes).validate()
    if changes.get("algo") != "sir":  # ppo ignores the pair settings
        config.replace(presets.preset("push", "cpu"), **{**changes, "algo": "ppo"}).validate()


def test_cli_lists_and_parses_the_pair_fields(capsys):
    with pytest.raises(SystemExit):
        cli.parse_train_args(["--env", "push", "--algo", "pair", "--help"])
    text = capsys.readouterr().out
    for flag in ("--pair.online-steps", "--pair.reduction.enabled",
                 "--pair.reduction.cem.population", "--pair.bc.weight-clip",
                 "--pair.stores.failure-capacity", "--pair.sl-coef",
                 "gcsl_buffer", "pair_no_rint"):
        assert flag in text, flag
    assert "N_online" in text
    cfg = cli.parse_train_args(["--env", "push", "--scale", "cpu", "--algo", "sir",
                                "--pair.reduction.enabled", "--pair.sl-coef", "0.2"])
    assert cfg.algo == "sir" and cfg.pair.reduction.enabled and cfg.pair.sl_coef == 0.2
    assert cfg.validate().pair.online_steps == presets.preset("push", "cpu").pair.online_steps


def test_trainer_dispatches_on_algo():
    base = config.TrainConfig(env="line_reach", algo="ppo", ppo=config.PPOConfig(num_envs=4, unroll_length=8,
                                                                     num_minibatches=2),
                              pair=config.PAIRConfig(online_steps=64))
    assert type(make_trainer(base)) is PPOTrainer
    for name in ("pair", "gcsl", "sil"):
        t = make_trainer(config.replace(base, algo=name))
        assert isinstance(t, phase.PhaseTrainer) and t.algo.name == name
    assert make_trainer(config.replace(base, algo="pair")).online_iterations == 2
    with pytest.raises(config.ConfigError, match="pair.reduction.horizon"):
        make_trainer(config.replace(base, algo="pair", **{"pair.reduction.horizon": 7}))


# ------------------------------------------------------ offline phase, SL loss
def _line_store(episodes: list[tuple[float, float, list[int]]], capacity: int, length: int):
    """A store of LineReach demonstrations given as (start, goal, action bins)."""
    store = store_init(capacity, length, jnp.zeros(2), jnp.zeros(1, jnp.int32), jnp.zeros(1),
                       Snapshot(qpos=jnp.zeros(1), qvel=jnp.zeros(1)))
    for start, goal, bins in episodes:
        n = len(bins)
        pos = start + 0.1 * np.cumsum([0] + [b - 1 for b in bins])
        obs = np.zeros((length, 2), np.float32)
        obs[:n, 0], obs[:n, 1] = pos[:n], goal
        ach = np.zeros((length, 1), np.float32)
        ach[:n, 0] = pos[1:]
        act = np.zeros((length, 1), np.int32)
        act[:n, 0] = bins
        rew = np.zeros(length, np.float32)
        rew[n - 1] = 1.0
        ep = Episodes(obs=jnp.asarray(obs), action=jnp.asarray(act), achieved_goal=jnp.asarray(ach),
                      reward=jnp.asarray(rew), mask=jnp.arange(length) < n,
                      length=jnp.asarray(n, jnp.int32), goal=jnp.asarray([goal], jnp.float32),
                      success=jnp.asarray(True), start=Snapshot(qpos=jnp.asarray([start]),
                                                                qvel=jnp.zeros(1)),
                      start_achieved_goal=jnp.asarray([start], jnp.float32),
                      provenance=jnp.asarray(ONLINE, jnp.int32))
        store = store_add(store, jax.tree.map(lambda x: x[None], ep), jnp.ones(1, bool))
    return store


@pytest.fixture(scope="module")
def line_nets():
    nets = make_networks(config.NetworkConfig(policy_hidden=(16,), value_hidden=(16,)), 1, 3)
    return nets, nets.init(jax.random.PRNGKey(0), 2)


@pytest.mark.parametrize("weighted", [True, False])
def test_offline_bc_trains_only_the_policy(line_nets, weighted):
    nets, params = line_nets
    # 3 demonstrations (5 + 3 + 2 = 10 transitions) in a store of 4 slots of length 6
    store = _line_store([(0.0, 0.5, [2] * 5), (0.3, 0.0, [0] * 3), (-0.2, 0.0, [2, 2])], 4, 6)
    cfg = config.BCConfig(epochs=30, batch_size=4, learning_rate=1e-2)
    opt = bc.make_bc_optimizer(cfg, BCHyper.of(cfg))
    run = jax.jit(bc.offline_bc, static_argnums=(0, 1, 6, 7, 8, 9, 10))
    new, opt_state, m = run(nets, opt, params, opt.init(params["policy"]), store,
                            jax.random.PRNGKey(1), cfg, 0.99, 0.95, weighted, BCHyper.of(cfg))
    assert int(m["bc/steps"]) == 30 * math.ceil(10 / 4)  # empty slots cost no steps
    jax.tree.map(np.testing.assert_array_equal, new["value"], params["value"])
    jax.tree.map(np.testing.assert_array_equal, new["obs_stats"], params["obs_stats"])
    obs, act = store.data.obs[:3, :2], store.data.action[:3, :2]
    before = nets.dist.log_prob(nets.policy_out(params, obs), act)
    after = nets.dist.log_prob(nets.policy_out(new, obs), act)
    assert bool((after > before + 0.5).all()), (before, after)
    if weighted:
        assert float(m["bc/weight_max"]) > float(m["bc/weight_mean"]) > 0
    else:
        assert float(m["bc/weight_mean"]) == float(m["bc/weight_max"]) == 1.0


def test_unrolled_offline_bc_takes_the_same_steps(line_nets):
    # 10 transitions in minibatches of 4: 3 steps an epoch, so unroll 2 leaves one over a
    # trip each epoch and unroll 4 runs every step in the loop of what is left
    nets, params = line_nets
    store = _line_store([(0.0, 0.5, [2] * 5), (0.3, 0.0, [0] * 3), (-0.2, 0.0, [2, 2])], 4, 6)
    run = jax.jit(bc.offline_bc, static_argnums=(0, 1, 6, 7, 8, 9, 10))
    out = {}
    for unroll in (1, 2, 4):
        cfg = config.BCConfig(epochs=5, batch_size=4, learning_rate=1e-2, unroll=unroll)
        opt = bc.make_bc_optimizer(cfg, BCHyper.of(cfg))
        out[unroll] = run(nets, opt, params, opt.init(params["policy"]), store,
                          jax.random.PRNGKey(1), cfg, 0.99, 0.95, True, BCHyper.of(cfg))
    for unroll in (2, 4):
        assert int(out[unroll][2]["bc/steps"]) == int(out[1][2]["bc/steps"]) == 15
        # the same steps in the same order: equal but for the compiler's float rounding
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6),
                     out[unroll], out[1])
    with pytest.raises(config.ConfigError, match="bc.unroll"):
        config.BCConfig(unroll=0).validate()


def test_offline_bc_logs_the_floored_fraction_and_may_leave_gradients_unclipped(line_nets):
    nets, params = line_nets
    store = _line_store([(0.0, 0.5, [2] * 5), (0.3, 0.0, [0] * 3)], 4, 6)
    run = jax.jit(bc.offline_bc, static_argnums=(0, 1, 6, 7, 8, 9, 10))
    fracs = {}
    for floor in (0.0, None):  # every log-prob of 3 bins is below 0; none is below -inf
        cfg = config.BCConfig(epochs=1, batch_size=4, log_prob_floor=floor)
        opt = bc.make_bc_optimizer(cfg, BCHyper.of(cfg))
        _, _, m = run(nets, opt, params, opt.init(params["policy"]), store,
                      jax.random.PRNGKey(1), cfg, 0.99, 0.95, True, BCHyper.of(cfg))
        fracs[floor] = float(m["bc/floored_frac"])
    assert fracs == {0.0: 1.0, None: 0.0}
    # no clipping (the authors' train_from_dataset): same optimiser state, larger steps
    clipped = config.BCConfig(max_grad_norm=1e-6, learning_rate=1e-2)
    free = dataclasses.replace(clipped, max_grad_norm=None)
    free.validate()
    states = [bc.make_bc_optimizer(c, BCHyper.of(c)).init(params["policy"])
              for c in (clipped, free)]
    assert jax.tree.structure(states[0]) == jax.tree.structure(states[1])
    moved = []
    for c in (clipped, free):
        opt = bc.make_bc_optimizer(c, BCHyper.of(c))
        new, _, _ = run(nets, opt, params, opt.init(params["policy"]), store,
                        jax.random.PRNGKey(1), dataclasses.replace(c, epochs=1), 0.99, 0.95, True,
                        BCHyper.of(c))
        moved.append(float(optax.tree.norm(jax.tree.map(jnp.subtract, new["policy"],
                                                        params["policy"]))))
    assert moved[1] > 10 * moved[0] > 0
    with pytest.raises(config.ConfigError, match="bc.max_grad_norm"):
        config.BCConfig(max_grad_norm=0.0).validate()


def test_sample_sl_batch_and_joint_loss(line_nets):
    nets, params = line_nets
    store = _line_store([(0.0, 0.5, [2] * 5), (0.3, 0.0, [0] * 3)], 4, 6)
    sl = jax.jit(sil_loss_mod.sample_sl_batch, static_argnums=(2, 3))(jax.random.PRNGKey(0), store, 256,
                                                               0.9)
    assert bool(sl.mask.all())
    starts = {0.0: 5, 0.3: 3}  # the returns are gamma^(steps to the end)
    for o, a, r in zip(np.asarray(sl.obs), np.asarray(sl.action), np.asarray(sl.ret), strict=True):
        ep = 0 if o[1] == 0.5 else 1
        t = round(abs(o[0] - [0.0, 0.3][ep]) / 0.1)
        assert a[0] == [2, 0][ep] and r == pytest.approx(0.9 ** ([5, 3][ep] - 1 - t))
    assert len({tuple(o) for o in np.asarray(sl.obs)}) == sum(starts.values())
    empty = _line_store([], 4, 6)
    sl0 = sil_loss_mod.sample_sl_batch(jax.random.PRNGKey(0), empty, 8, 0.9)
    assert not bool(sl0.mask.any())
    loss0, m0 = sil_loss_mod.sil_loss(params, nets, sl0, 0.01, -14.0)
    assert float(loss0) == 0.0

    rl = ppo.Batch(obs=sl.obs, action=sl.action, log_prob=jnp.zeros(256), advantage=sl.ret,
                   return_total=sl.ret, return_sparse=sl.ret, value_total=jnp.zeros(256),
                   value_sparse=jnp.zeros(256))
    pcfg = config.PPOConfig()
    joint = sil_loss_mod.JointBatch(rl=rl, sl=sl)
    rl_loss, _ = ppo.ppo_loss(params, nets, rl, pcfg, PPOHyper.of(pcfg))
    sil, _ = sil_loss_mod.sil_loss(params, nets, sl, 0.01, -14.0)
    total, m = sil_loss_mod.joint_loss(params, nets, joint, pcfg, PPOHyper.of(pcfg), sl_coef=0.1,
                                       sl_value_coef=0.01, log_prob_floor=-14.0)
    np.testing.assert_allclose(total, rl_loss + 0.1 * sil, rtol=1e-6)
    assert float(sil) > 0 and "loss/sl" in m and joint.obs.shape == (256, 2)


# ------------------------------------------------------------- PAIR on Push
def tiny_pair(tmp, env="push_near", **changes):
    cfg = presets.preset("push", "cpu")
    base = {
        "env": env, "algo": "pair",
        "ppo.num_envs": 8, "ppo.unroll_length": 24, "ppo.num_minibatches": 2, "ppo.num_epochs": 1,
        "network.policy_hidden": (16,), "network.value_hidden": (16,),
        "pair.online_steps": 2 * 8 * 24, "pair.stores.demo_capacity": 96,
        "pair.stores.failure_capacity": 32, "pair.reduction.enabled": True,
        "pair.reduction.chunk": 16, "pair.reduction.cem.population": 64,
        "pair.bc.epochs": 2, "pair.bc.batch_size": 16,
        "run.checkpoint_every": 1, "run.eval_every": 0, "run.runs_dir": str(tmp),
        "run.name": "tiny", "run.progress": False,
    }
    base.update(changes)
    return config.replace(cfg, **base)


@pytest.fixture(scope="module")
def push_phase(tmp_path_factory):
    trainer = make_trainer(tiny_pair(tmp_path_factory.mktemp("push")))
    ps0 = one_lane.start(trainer, 3)
    ps1, metrics = one_lane.step(trainer, ps0)
    return trainer, ps1, jax.device_get(ps1), jax.device_get(metrics)


def test_one_pair_phase_on_push_fills_the_stores(push_phase):
    trainer, _, ps, m = push_phase
    env = trainer.env
    assert int(ps.phase) == 1 and int(ps.iteration) == 2
    assert bool(m["finite_obs"]) and bool(m["finite_params"])
    online = 2 * 8 * 24
    # failures: every online episode that ended without success, none lost
    fails, fvalid = ps.failures.data, ps.failures.valid
    n_fail = int(m["episodes"] - m["successes"])
    assert 0 < n_fail <= 32 and int(fvalid.sum()) == n_fail == int(m["data/failures"])
    assert not fails.success[fvalid].any() and not fails.reward[fvalid].any()
    np.testing.assert_array_equal(fails.length[fvalid], env.episode_length)  # time limit
    np.testing.assert_array_equal(fails.start.qpos[fvalid][:, 2:4],
                                  fails.start_achieved_goal[fvalid])
    # the dataset: online successes, relabeled failures, reduced failed tasks
    counts = np.bincount(ps.demos.data.provenance[ps.demos.valid], minlength=3)
    assert counts[ONLINE] == int(m["successes"]) > 0
    last = fails.achieved_goal[np.arange(32), np.maximum(fails.length - 1, 0)]
    moved = np.linalg.norm(last - fails.start_achieved_goal, axis=-1) >= env.success_threshold
    assert counts[RELABELED] == int((fvalid & moved).sum()) == int(m["relabel/kept"]) > 0
    assert counts[REDUCTION] == int(m["reduction/successes"])
    np.testing.assert_array_equal(counts, [m["data/online"], m["data/relabeled"],
                                           m["data/reduction"]])
    d, dvalid = ps.demos.data, ps.demos.valid
    for i in np.flatnonzero(dvalid):
        n = int(d.length[i])
        assert d.success[i] and d.reward[i, n - 1] == 1 and d.reward[i].sum() == 1
        assert float(env.reward(d.achieved_goal[i, n - 1], d.goal[i])) == 1.0
        np.testing.assert_array_equal(d.obs[i, :n, -2:], np.broadcast_to(d.goal[i], (n, 2)))
        if d.provenance[i] == REDUCTION:  # started from a failed task's first state
            same = (fails.start.qpos == d.start.qpos[i]).all(-1) & (fails.goal == d.goal[i]).all(-1)
            assert (same & fvalid).any()
    # samples: reduction's count toward env_steps and are counted apart
    steps = int(m["reduction/env_steps"])
    assert 0 < steps <= n_fail * env.episode_length
    assert int(ps.reduction_steps) == steps == int(m["reduction_steps"])
    assert int(ps.env_steps) == online + steps
    # the offline phase ran over the whole dataset
    transitions = int(ps.demos.data.mask[dvalid].sum())
    assert int(m["data/transitions"]) == transitions
    assert int(m["bc/steps"]) == 2 * math.ceil(transitions / 16)
    assert np.isfinite(m["loss/bc"]) and np.isfinite(m["loss/total"])


def test_pair_phase_dataset_is_rebuilt_each_phase(push_phase):
    trainer, ps_device, ps, _ = push_phase
    ps2, m2 = jax.device_get(one_lane.step(trainer, ps_device))
    counts = np.bincount(ps2.demos.data.provenance[ps2.demos.valid], minlength=3)
    np.testing.assert_array_equal(counts, [m2["data/online"], m2["data/relabeled"],
                                           m2["data/reduction"]])
    assert counts[ONLINE] == int(m2["successes"])  # only this phase's successes
    assert int(ps2.failures.valid.sum()) == int(m2["episodes"] - m2["successes"])
    assert int(ps2.env_steps) == int(ps.env_steps) + 2 * 8 * 24 + int(m2["reduction/env_steps"])
    assert int(ps2.phase) == 2 and int(ps2.reduction_steps) > int(ps.reduction_steps)
    # the cumulative counters of the stores remember both phases
    np.testing.assert_array_equal(
        ps2.demos.added, np.asarray(ps.demos.added) + counts)


# ------------------------------------------------------------ exact resume
def tiny_line(tmp, **changes):
    cfg = config.TrainConfig(
        env="line_reach", algo="pair",
        ppo=config.PPOConfig(num_envs=8, unroll_length=16, num_minibatches=2, num_epochs=2,
                             intrinsic_alpha=0.5),
        network=config.NetworkConfig(policy_hidden=(16,), value_hidden=(16,)),
        run=config.RunConfig(name="tiny", runs_dir=str(tmp), checkpoint_every=1, eval_every=0,
                             progress=False),
        pair=config.PAIRConfig(online_steps=2 * 128,
                               stores=config.StoreConfig(demo_capacity=48, failure_capacity=16),
                               reduction=config.ReductionConfig(cem=config.CEMConfig(population=32),
                                                                chunk=8),
                               bc=config.BCConfig(epochs=2, batch_size=32)),
    )
    return config.replace(cfg, **changes)


def test_pair_resume_equals_uninterrupted_run(tmp_path):
    # a phase is 256 online steps plus what reduction spends (not known in advance)
    full = loop.train(tiny_line(tmp_path / "a", **{"run.total_env_steps": 1000}),
                       out=io.StringIO())["state"]
    assert int(full.phase) >= 3, int(full.phase)
    rows = (tmp_path / "a" / "tiny" / "metrics.csv").read_text().strip().splitlines()
    after_two = int(float(rows[2].split(",")[0]))  # env_steps after phase 2
    part = loop.train(tiny_line(tmp_path / "b", **{"run.total_env_steps": after_two}),
                       out=io.StringIO())["state"]
    assert int(part.phase) == 2
    log = io.StringIO()
    resumed = loop.train(tiny_line(tmp_path / "b", **{"run.total_env_steps": 1000}),
                          out=log)["state"]
    assert "resuming" in log.getvalue()
    # the checkpoints leave out the stores that the next phase clears (pair_jax.run.ckpt.portable)
    assert_same_run_state(full, resumed, make_trainer(tiny_line(tmp_path / "a")))
    assert int(resumed.reduction_steps) > 0 and int(resumed.demos.valid.sum()) > 0
    rows = (tmp_path / "b" / "tiny" / "metrics.csv").read_text().strip().splitlines()
    header = rows[0].split(",")
    assert {"phase", "data/relabeled", "reduction/env_steps", "loss/bc"} <= set(header)
    phases = [int(float(r.split(",")[header.index("phase")])) for r in rows[1:]]
    assert phases == list(range(1, int(full.phase) + 1))


def assert_same_run_state(a, b, trainer) -> None:
    """Every leaf equal; leaves of a store ``strip`` leaves out only on its valid slots."""
    from pair_jax.run.ckpt import compact  # noqa: PLC0415

    dead = compact.dead_fields(trainer)
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves(b),
                            strict=True):
        name = ".".join(str(getattr(k, "name", getattr(k, "key", k))) for k in path)
        store = name.split(".")[0]
        if any(name.startswith(f + ".") for f in dead if f.endswith(".data")):
            valid = np.asarray(getattr(a, store).valid)
            np.testing.assert_array_equal(valid, np.asarray(getattr(b, store).valid))
            x, y = np.asarray(x)[valid], np.asarray(y)[valid]
        np.testing.assert_array_equal(x, y, err_msg=name)


# --------------------------------------------------------------- the baselines
@pytest.mark.parametrize("algo", ["sir", "gcsl_buffer"])
def test_baselines_keep_their_dataset_and_switch_blocks(tmp_path, algo):
    cfg = tiny_line(tmp_path, algo=algo, **{"run.iterations_per_call": 2,
                                           "pair.stores.demo_capacity": 256})
    trainer = make_trainer(cfg)
    ps0 = one_lane.start(trainer, 0)
    ps1, m1 = one_lane.step(trainer, ps0)
    ps2, m2 = jax.device_get(one_lane.step(trainer, ps1))
    batch = 8 * 16
    counts = np.bincount(ps2.demos.data.provenance[ps2.demos.valid], minlength=3)
    np.testing.assert_array_equal(counts, ps2.demos.added)  # nothing cleared, nothing lost
    if algo == "sir":  # a phase is one PPO iteration + augmentation; 2 per call
        assert int(ps2.phase) == 4 and int(ps2.iteration) == 4
        assert counts[REDUCTION] > 0 and counts[RELABELED] > 0
        assert int(ps2.env_steps) == 4 * batch + int(ps2.reduction_steps)
        assert "loss/sl" in m2 and "loss/bc" not in m2 and np.isfinite(m2["loss/sl"])
    else:  # no RL: the critic and PPO's optimiser never move; plain BC each phase
        assert int(ps2.phase) == 2 and int(ps2.iteration) == 2 * 2
        assert counts[REDUCTION] == 0 and counts[RELABELED] > 0
        jax.tree.map(np.testing.assert_array_equal, ps2.params["value"], ps0.params["value"])
        jax.tree.map(np.testing.assert_array_equal, ps2.opt_state, ps0.opt_state)
        assert "loss/total" not in m2 and m2["bc/weight_max"] == 1.0
        assert int(ps2.env_steps) == 2 * 2 * batch and int(ps2.reduction_steps) == 0


# ------------------------------------------------------------------- learning
def test_pair_learns_line_reach(tmp_path):
    cfg = tiny_line(tmp_path, **{
        "ppo.num_envs": 32, "ppo.unroll_length": 32, "ppo.num_minibatches": 4,
        "ppo.num_epochs": 4, "ppo.learning_rate": 3e-3,
        "network.policy_hidden": (32, 32), "network.value_hidden": (32, 32),
        "pair.online_steps": 4 * 1024, "pair.stores.demo_capacity": 1024,
        "pair.stores.failure_capacity": 256, "pair.reduction.chunk": 64,
        "pair.reduction.cem.population": 64, "pair.bc.epochs": 4, "pair.bc.batch_size": 64,
        "pair.bc.learning_rate": 1e-3,
        "run.total_env_steps": 48 * 1024, "run.eval_episodes": 256, "run.checkpoint_every": 100,
    })
    trainer = make_trainer(cfg)
    before = float(trainer.evaluate(one_lane.start(trainer, 0).params,
                                    jax.random.PRNGKey(1))["success"])
    result = loop.train(cfg, out=io.StringIO())
    params = result["state"].params
    after = float(trainer.evaluate(params, jax.random.PRNGKey(1))["success"])
    far = float(trainer.evaluate(params, jax.random.PRNGKey(1), task="far")["success"])
    # run seeds 0-3 (AMD EPYC, 2026-12-17): before 0.13-0.42, after 1.0, far 1.0, 1747-2472
    # reduction steps each; the bounds leave 0.18 and 0.1 of margin, as test_train's
    assert before < 0.6 and after > 0.9 and far == 1.0, (before, after, far)
    assert int(result["state"].reduction_steps) > 0


# ------------------------------------------------------------------ slow tests
class ShortAntMaze(AntMaze):
    """AntMaze with 16-step episodes (one phase finishes several of them)."""

    name = "antmaze_short"

    def __init__(self, **overrides):
        super().__init__(**{"episode_length": 16, **overrides})


envs_mjx.registry.setdefault("antmaze_short", ShortAntMaze)


@pytest.mark.slow
def test_one_pair_phase_on_antmaze(tmp_path):
    cfg = config.replace(presets.preset("antmaze", "cpu"), **{
        "env": "antmaze_short", "algo": "pair", "ppo.num_envs": 4, "ppo.unroll_length": 16,
        "ppo.num_minibatches": 2, "ppo.num_epochs": 1,
        "network.policy_hidden": (16,), "network.value_hidden": (16,),
        "pair.online_steps": 2 * 64, "pair.stores.demo_capacity": 32,
        "pair.stores.failure_capacity": 8, "pair.reduction.cem.population": 16,
        "pair.bc.epochs": 1, "pair.bc.batch_size": 16,
    })
    trainer = make_trainer(cfg)
    ps, m = jax.device_get(one_lane.step(trainer, one_lane.start(trainer, 0)))
    assert bool(m["finite_obs"]) and bool(m["finite_params"])
    n_fail = int(m["episodes"] - m["successes"])
    assert int(ps.failures.valid.sum()) == n_fail == 8  # 4 envs x 2 episodes of 16 steps
    assert ps.demos.data.action.dtype == np.float32 and ps.demos.data.action.shape[-1] == 8
    assert "qacc_warmstart" in ps.failures.data.start.extra
    assert int(ps.env_steps) == 128 + int(ps.reduction_steps) and int(ps.reduction_steps) > 0
    counts = np.bincount(ps.demos.data.provenance[ps.demos.valid], minlength=3)
    np.testing.assert_array_equal(counts, [m["data/online"], m["data/relabeled"],
                                           m["data/reduction"]])
    assert np.isfinite(m["loss/bc"]) or counts.sum() == 0
