"""The paths a GPU run takes, on the CPU.

A GPU reports its memory, so ``make_trainer``'s pre-flight runs the memory estimate there
(and only there): every preset at its **gpu** scale, shrunk only in its batch sizes,
is validated here under a faked 80 GiB device. Every ``--algo`` completes one compiled
call of ``pair_jax.run.loop.train`` with evaluation on (``run.eval_every = 1``) on a tiny
config of the pure-JAX probe env ``line_reach`` (one compile per algorithm; MJX Push
would cost minutes of compiling each); every trainer advances the curriculum (probe env with levels, evaluation
on the hardest level included). The expensive envs (AntMaze, stacking with object
tokens and the curriculum) run one call each at their gpu preset shrunk in batch
sizes (slow).
"""

from __future__ import annotations

import io

import jax
import numpy as np
import pytest

import envs_mjx
from pair_jax.nets import dt as dt_nets
from pair_jax import algorithms, config, presets
from pair_jax.run import loop
from pair_jax.run import memory
from pair_jax.run.build import make_trainer
from tests.level_env import LevelLine
from tests.probe_env import LineReach
from tests.test_phase import tiny_line

envs_mjx.registry.setdefault("level_line", LevelLine)

ALGOS = tuple(algorithms.ALGORITHMS)

# the algorithms' own knobs at tiny sizes (phasic AWAC: its own collection; DT: a small
# transformer)
SMALL = {
    "phasic_awac": {"pair.awac.online_steps": 2 * 8 * 16, "pair.awac.unroll_length": 16,
                    "pair.awac.updates_per_iteration": 2, "pair.awac.offline_updates": 2,
                    "pair.awac.batch_size": 16, "pair.awac.replay_capacity": 1024},
    "phasic_dt": {"pair.dt.embed": 16, "pair.dt.layers": 1, "pair.dt.extractor_hidden": (16,)},
}


def fake_device(monkeypatch, gib: float):
    monkeypatch.setattr(memory, "device_memory_limit",
                        lambda device=None: (int(gib * memory.GiB), "Fake GPU"))


def gpu_shrunk(env: str, **changes) -> config.TrainConfig:
    """``preset(env, "gpu")`` with only its batch sizes shrunk (envs, stores, CEM,
    reduction chunk, evaluation episodes, N_online): the same env, episode lengths,
    networks, curriculum and switches."""
    cfg = presets.preset(env, "gpu")
    small = {"ppo.num_envs": 8, "ppo.unroll_length": 8, "ppo.num_minibatches": 2,
             "ppo.num_epochs": 1, "run.eval_episodes": 4, "run.iterations_per_call": 1,
             "pair.online_steps": 2 * 64, "pair.awac.online_steps": 2 * 64,
             "pair.awac.replay_capacity": 256, "pair.awac.batch_size": 16,
             "pair.awac.updates_per_iteration": 2, "pair.awac.offline_updates": 2,
             "pair.stores.demo_capacity": 16, "pair.stores.failure_capacity": 8,
             "pair.reduction.chunk": 4, "pair.reduction.cem.population": 16,
             "pair.bc.batch_size": 64, "pair.bc.epochs": 1}
    small.update(changes)
    return config.replace(cfg, **small)


# ----------------------------------------------------------------- validation
@pytest.mark.parametrize("env", ["push", "antmaze", "stacking"])
def test_gpu_presets_shrunk_in_batch_validate_under_a_gpu_limit(monkeypatch, env):
    fake_device(monkeypatch, 80)
    cfg = gpu_shrunk(env)
    trainer = make_trainer(cfg)  # static checks, the pre-flight and the memory estimate
    assert cfg.run.memory_limit_gb == 0  # the limit came from the (fake) device
    # the estimate was taken from the trainer of this very config (tokens included)
    parts = memory.estimate(cfg, trainer=trainer)
    assert 0 < sum(parts.values()) < memory.GiB
    # a device far too small refuses it, naming the fields of the largest parts
    fake_device(monkeypatch, 1e-4)
    with pytest.raises(config.ConfigError, match=r"memory: .* more than the memory of the "
                                                 r"device \(Fake GPU\).*largest parts: \w+\."):
        make_trainer(cfg)


def test_curriculum_with_phasic_awac_on_stacking_validates(monkeypatch):
    """Phasic AWAC advances the curriculum now: stacking's curriculum is accepted."""
    fake_device(monkeypatch, 80)
    make_trainer(gpu_shrunk("stacking", algo="phasic_awac", **{"pair.online_adaptive": False}))


# ------------------------------------------------ every algorithm, eval on
def tiny(tmp, algo: str) -> config.TrainConfig:
    # line_reach (a pure-JAX probe env with reduction's imagine / restore): Push costs
    # about 3 minutes of CPU compiling per algorithm, 11 algorithms would take half an hour
    return tiny_line(tmp, algo=algo,
                     **{"run.eval_every": 1, "run.eval_episodes": 4, "run.total_env_steps": 1,
                        "run.iterations_per_call": 1, "run.name": algo},
                     **SMALL.get(algo, {}))


FAST = ("ppo", "pair")
"""in the fast suite: the PPO trainer and PAIR's (phasic AWAC and DT, the other trainer
classes, run one call with evaluation in the curriculum test below); the ablations and
baselines are switches over PAIR's trainer, and each costs a compile (30-170 s on a
loaded 2-core CPU), so they run with the slow tests"""


@pytest.mark.parametrize("algo", [a if a in FAST else pytest.param(a, marks=pytest.mark.slow)
                                  for a in ALGOS])
def test_every_algo_completes_a_call_with_evaluation(tmp_path, algo):
    cfg = tiny(tmp_path, algo)
    out = loop.train(cfg, out=io.StringIO())
    m = out["metrics"]
    assert 0.0 <= m["eval_success"] <= 1.0  # evaluated after the call
    assert np.isfinite(m["train_success"]) and m["env_steps"] >= 1
    rows = (tmp_path / algo / "metrics.csv").read_text().splitlines()
    assert len(rows) == 2 and "eval_success" in rows[0].split(",")


# --------------------------------------- every trainer advances the curriculum
def level_cfg(tmp, algo: str) -> config.TrainConfig:
    cfg = config.TrainConfig(
        env="level_line", env_options=("easy_levels=3",), algo=algo,
        ppo=config.PPOConfig(num_envs=16, unroll_length=4, num_minibatches=2, num_epochs=1),
        network=config.NetworkConfig(policy_hidden=(8,), value_hidden=(8,)),
        curriculum=config.CurriculumConfig(enabled=True, n_levels=3, window=64,
                                           min_episodes=16),
        run=config.RunConfig(name=algo, runs_dir=str(tmp), progress=False, eval_every=1,
                             eval_episodes=4, total_env_steps=1),
        pair=config.PAIRConfig(online_steps=2 * 64,
                               reduction=config.ReductionConfig(enabled=False),
                               stores=config.StoreConfig(demo_capacity=64, failure_capacity=32),
                               bc=config.BCConfig(epochs=1, batch_size=16)),
    )
    return config.replace(cfg, **{
        "pair.awac.online_steps": 2 * 64, "pair.awac.unroll_length": 4,
        "pair.awac.updates_per_iteration": 1, "pair.awac.offline_updates": 1,
        "pair.awac.batch_size": 16, "pair.awac.replay_capacity": 256,
        "pair.dt.embed": 8, "pair.dt.layers": 1, "pair.dt.extractor_hidden": (8,)})


@pytest.mark.parametrize("algo", ["phasic_awac", pytest.param("phasic_dt", marks=pytest.mark.slow)])
def test_phasic_awac_and_dt_advance_the_curriculum(tmp_path, algo):
    """Every episode of level_line succeeds at once: two online rounds of 16 episodes
    each advance the level twice (phasic AWAC used to stay at level 1; phasic DT's
    rollout carried no levels), and evaluation on the hardest level passes
    task_params to the policy's evaluation (phasic DT: evaluation off here, as its two
    evaluation programs cost minutes of compiling; its evaluation with task_params is
    traced below and run in the slow train() matrix)."""
    cfg = level_cfg(tmp_path, algo)
    if algo == "phasic_dt":
        cfg = config.replace(cfg, **{"run.eval_every": 0})
    out = loop.train(cfg, out=io.StringIO())
    assert int(out["state"].curriculum.level) == 3
    m = out["metrics"]
    assert m["curriculum/level"] == 3
    if algo == "phasic_awac":
        assert m["eval_success_level_3"] == 1.0


# ------------------------------------------------------- the expensive envs
@pytest.mark.slow
def test_antmaze_gpu_preset_one_call_with_evaluation(tmp_path):
    cfg = gpu_shrunk("antmaze", **{"run.runs_dir": str(tmp_path), "run.name": "ant",
                                  "run.progress": False, "run.eval_every": 1,
                                  "run.total_env_steps": 1})
    m = loop.train(cfg, out=io.StringIO())["metrics"]
    # 8 envs x 128 steps end no 500-step episode: the call is one phase without data
    assert {"eval_success", "eval_success_hard"} <= set(m)


@pytest.mark.slow
def test_stacking_gpu_preset_one_call_with_evaluation(tmp_path):
    """Six cubes, object tokens, the curriculum and the adaptive online phase."""
    cfg = gpu_shrunk("stacking", **{"run.runs_dir": str(tmp_path), "run.name": "stack",
                                   "run.progress": False, "run.eval_every": 1,
                                   "run.total_env_steps": 1})
    out = loop.train(cfg, out=io.StringIO())
    m = out["metrics"]
    assert out["state"].params["policy"] is not None and "eval_success_level_6" in m
    assert m["curriculum/level"] >= 1 and np.isfinite(m["loss/bc"])


def test_dt_trainer_builds_everything_from_its_own_networks(tmp_path):
    """The several-lane evaluation (the program's) plays the decision transformer, and
    the one-lane evaluation takes task_params (shapes only: no compile).
    The DT trainer used to replace its networks after the base class had built these from
    the MLPs, and its own evaluation took no task_params."""

    trainer = make_trainer(tiny(tmp_path, "phasic_dt"))
    assert isinstance(trainer.nets, dt_nets.DTNetworks)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    params = jax.eval_shape(jax.vmap(lambda k: trainer.init(k, trainer.hp)), keys).params
    lanes = jax.vmap(trainer.evaluate)  # as the program's evaluation of several lanes
    assert jax.eval_shape(lanes, params, keys)["success"].shape == (2,)
    one = trainer.one_seed_abstract().params
    task_params = trainer.env.default_task_params()
    out = jax.eval_shape(lambda p, k: trainer.evaluate(p, k, task_params=task_params), one,
                         keys[0])
    assert out["success"].shape == ()


def test_dt_actor_carries_the_episode_history():
    """DT's actor as ``evaluate.play`` steps it: after t steps its carry holds the t
    observations it acted on, its actions and the rewards of the steps before the last
    (each reward arrives with the next state), and its step count."""

    env = LineReach()
    cfg = config.replace(config.TrainConfig(), **{"pair.dt.embed": 8, "pair.dt.layers": 1,
                                                 "pair.dt.extractor_hidden": (8,)})
    nets = dt_nets.make_dt_networks(cfg, env.action_size, env.action_bins, env.episode_length)
    params = nets.init(jax.random.PRNGKey(0), env.observation_size)
    state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(1), 2))
    actor = nets.actor(deterministic=False)
    carry = actor.init(params, state, env.episode_length)
    seen, rewards = [], []
    act, step = jax.jit(actor.act), jax.jit(jax.vmap(env.step))
    for t in range(3):
        seen.append(np.asarray(state.obs))
        carry, action = act(params, carry, state, jax.random.PRNGKey(10 + t))
        state = step(state, action)
        rewards.append(np.asarray(state.reward))
    h_obs, h_act, h_rew, count = map(np.asarray, carry)
    np.testing.assert_array_equal(count, [3, 3])
    np.testing.assert_array_equal(h_obs[:, :3], np.stack(seen, 1))
    assert not h_obs[:, 3:].any() and not h_act[:, 3:].any()
    np.testing.assert_array_equal(h_rew[:, :2], np.stack(rewards[:2], 1))
    assert not h_rew[:, 2:].any()
