"""The memory estimate of ``make_trainer``'s pre-flight: its parts against the real buffers
of a run's state, a config too large for a (faked) device refused with the fields
that dominate, a configured cap, and no check where the device's memory is unknown."""

import jax
import numpy as np
import pytest

import envs_mjx
from pair_jax.blocks import bc
from pair_jax import config, presets
from pair_jax.run import memory
from pair_jax.run.build import make_trainer
from tests.probe_env import LineReach

envs_mjx.registry.setdefault("line_reach", LineReach)

ENVS, ROLLOUT, DEMOS = memory.ENVS, memory.ROLLOUT, memory.DEMOS
FAILURES, CEM, PARAMS = memory.FAILURES, memory.CEM, memory.PARAMS


def _bytes(tree):
    return sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(tree))


def fake_device(monkeypatch, gib: float):
    monkeypatch.setattr(memory, "device_memory_limit",
                        lambda device=None: (int(gib * memory.GiB), "Fake GPU"))


def tiny_pair(**changes):
    base = config.TrainConfig(
        env="line_reach", algo="pair",
        ppo=config.PPOConfig(num_envs=8, unroll_length=16, num_minibatches=2),
        network=config.NetworkConfig(policy_hidden=(16,), value_hidden=(16,)),
        pair=config.PAIRConfig(online_steps=256,
                               stores=config.StoreConfig(demo_capacity=48, failure_capacity=16),
                               reduction=config.ReductionConfig(
                                   cem=config.CEMConfig(population=32), chunk=8)))
    return config.replace(base, **changes)


def test_parts_match_the_state_of_a_run():
    cfg = tiny_pair()
    trainer = make_trainer(cfg)
    state = trainer.one_seed_abstract()
    parts = memory.estimate(cfg)
    # line_reach: obs 2, goal 1, one int32 action bin, 30-step episodes, value MLP (16,);
    # the transition's diagnostics: the goal distance where an episode ends (4 bytes)
    assert parts[ROLLOUT] == 128 * ((2 * 2 * 4 + 4 + 4 + 20 + 4) + 2 * (8 + 4 + 24)
                                    + 2 * 16 * 4)
    assert parts[ENVS] == 2 * _bytes(state.env_state)
    assert parts[CEM] == 8 * 32 * (2 * 2 + 2 * 16) * 4
    # the stores' parts are the stores (+ the dataset's BC weights and values, and the
    # failure buffer's relabeled copy)
    assert parts[DEMOS] == _bytes(state.demos) + 2 * 48 * 30 * 4
    assert parts[FAILURES] == 2 * _bytes(state.failures)
    n_params = sum(x.size for x in jax.tree_util.tree_leaves(state.params))
    n_policy = sum(x.size for x in jax.tree_util.tree_leaves(state.params["policy"]))
    # parameters, gradients, two Adam moments of both optimisers (the observation
    # statistics have no moments; the optimisers have step counters)
    np.testing.assert_allclose(parts[PARAMS], (4 * n_params + 3 * n_policy) * 4, rtol=0.03)
    four = memory.estimate(config.replace(cfg, **{"run.num_seeds": 4}))
    assert four == {k: 4 * v for k, v in parts.items()}
    # a sweep's lanes: variants x seeds
    sweep = {"run.num_seeds": 2, "run.sweep": ("ppo.intrinsic_alpha=0,0.5",)}
    assert memory.estimate(config.replace(cfg, **sweep)) == four
    ppo_parts = memory.estimate(config.replace(cfg, algo="ppo"))
    assert DEMOS not in ppo_parts and CEM not in ppo_parts


@pytest.mark.parametrize("algo", ["ppo", "phasic_dt"])
def test_rollout_part_is_the_traced_rollout(algo):
    """The Transition the estimate builds from the state's shapes is the one a traced
    rollout returns (DT: its episode contexts), and its PPO batch the traced one."""
    from pair_jax.blocks.rollout import rollout

    cfg = tiny_pair(algo=algo, **({"pair.dt.embed": 8, "pair.dt.extractor_hidden": (8,),
                                   "pair.dt.layers": 1} if algo == "phasic_dt" else {}))
    trainer = make_trainer(cfg)
    state = trainer.one_seed_abstract()
    key = jax.random.PRNGKey(0)
    if algo == "ppo":
        traced = jax.eval_shape(lambda s, k: rollout(trainer.auto_env, trainer.nets, s.params,
                                                     s.env_state, k, 16)[1], state, key)
    else:
        traced = jax.eval_shape(lambda s, k: trainer.collect(s, k, cfg.ppo.unroll_length)[-1], state, key)
    built = memory.rollout_shape(trainer, state)
    assert jax.tree.structure(built) == jax.tree.structure(traced)
    for a, b in zip(jax.tree.leaves(built), jax.tree.leaves(traced), strict=True):
        assert (a.shape, a.dtype) == (b.shape, b.dtype)


def test_absurd_config_is_refused_naming_the_fields(monkeypatch):
    fake_device(monkeypatch, 80)
    for env in ("push", "antmaze"):  # the paper's GPU presets fit
        for algo in ("ppo", "pair"):
            make_trainer(config.replace(presets.preset(env, "gpu"), algo=algo))
    huge = config.replace(presets.preset("push", "gpu"), algo="ppo", **{"ppo.num_envs": 2**20,
                                                         "ppo.unroll_length": 512})
    with pytest.raises(config.ConfigError,
                       match=r"memory: .* more than the memory of the device \(Fake GPU\) "
                             r"\(80.00 GiB\); the largest parts: ppo.num_envs x "
                             r"ppo.unroll_length \(rollout and PPO batch\)"):
        make_trainer(huge)
    cem = config.replace(presets.preset("antmaze", "gpu"), algo="pair",
                         **{"pair.reduction.cem.population": 2**16})
    with pytest.raises(config.ConfigError, match=r"largest parts: pair.reduction.cem.population "
                                                 r"x pair.reduction.chunk"):
        make_trainer(cem)
    seeds = config.replace(presets.preset("antmaze", "gpu"), algo="pair", **{"run.num_seeds": 8})
    with pytest.raises(config.ConfigError, match="for run.num_seeds = 8 seeds"):
        make_trainer(seeds)
    swept = config.replace(seeds, **{"run.num_seeds": 4, "run.sweep": ("pair.bc.beta=1,2",)})
    with pytest.raises(config.ConfigError, match="for run.num_seeds = 4 seeds x 2 run.sweep "
                                                 "variants"):
        make_trainer(swept)
    # a configured cap replaces the device's limit (here: a larger one)
    make_trainer(config.replace(huge, **{"run.memory_limit_gb": 10_000.0}))


def test_configured_cap_and_unknown_device():
    assert memory.device_memory_limit() is None  # the CPU reports no limit: no check
    cfg = tiny_pair()
    make_trainer(cfg)
    with pytest.raises(config.ConfigError, match=r"more than run.memory_limit_gb \(0.00 GiB\)"):
        make_trainer(config.replace(cfg, **{"run.memory_limit_gb": 1e-6}))
    with pytest.raises(config.ConfigError, match="run.memory_limit_gb: must be >= 0"):
        config.replace(cfg, **{"run.memory_limit_gb": -1.0}).validate()


def reference_bytes(cfg) -> int:
    """What the estimate must come near: eval_shape of the trainer's init plus the
    temporaries named here, each shaped by eval_shape where a function gives it."""
    from pair_jax.blocks import ppo

    trainer = make_trainer(cfg, check_memory=False)
    state = trainer.one_seed_abstract()
    tr = memory.rollout_shape(trainer, state)  # = the traced rollout (test above)
    batch = jax.eval_shape(lambda p, t: ppo.ppo_batch(trainer.nets, p, t, cfg.ppo,
                                                             trainer.hp.ppo)[0],
                           state.params, tr)
    grads = jax.eval_shape(lambda prm, b: jax.grad(lambda t: ppo.ppo_loss(
        {**prm, **t}, trainer.nets, b, cfg.ppo, trainer.hp.ppo)[0])(ppo.trainable(prm)),
        state.params, batch)
    total = (_bytes(state) + _bytes(state.env_state)  # + AutoReset's freshly reset states
             + _bytes(tr) + 2 * _bytes(batch) + _bytes(grads))
    one_obs = jax.ShapeDtypeStruct(tr.obs.shape[2:], tr.obs.dtype)
    kept, peak = memory.activation_bytes(trainer, state.params, one_obs)
    steps = cfg.ppo.num_envs * cfg.ppo.unroll_length
    total += steps // cfg.ppo.num_minibatches * kept + steps * peak  # the activations
    if cfg.algo != "ppo":
        weights = jax.eval_shape(lambda p, d: bc.dataset_weights(
            trainer.nets, p, d, cfg.pair.bc, 0.99, 0.95, True, trainer.hp.bc), state.params,
            state.demos)
        values = jax.eval_shape(lambda p, o: bc.dataset_values(trainer.nets, p, o),
                                state.params, state.demos.data.obs)
        total += _bytes(weights) + _bytes(values) + _bytes(state.failures)  # relabeled copy
        total += _bytes(state.params["policy"])  # the offline phase's gradients
        if trainer.algo.reduction:
            r = cfg.pair.reduction
            # the imagined observations of one chunk's CEM population, critic passes on them
            total += r.chunk * r.cem.population * (
                2 * trainer.env.observation_size * 4 + peak)
    return total


@pytest.mark.parametrize("env,algo", [("push", "pair"), ("push", "ppo"), ("antmaze", "pair"),
                                      ("stacking", "pair")])
def test_gpu_presets_fit_and_the_estimate_is_near_the_state(monkeypatch, env, algo):
    fake_device(monkeypatch, 80)
    cfg = config.replace(presets.preset(env, "gpu"), algo=algo)
    trainer = make_trainer(cfg)  # the pre-flight: it fits the faked 80 GiB
    estimated = sum(memory.estimate(cfg, trainer=trainer).values())
    reference = reference_bytes(cfg)
    print(f"{env} {algo}: estimate {estimated / memory.GiB:.2f} GiB, reference "
          f"{reference / memory.GiB:.2f} GiB")
    assert 0.75 * reference <= estimated <= 1.25 * reference, (estimated, reference)
    assert estimated < 80 * memory.GiB


def test_env_options_size_the_estimate():
    """A 3-cube arm scene is estimated as its own state, not the default scene's."""
    base = presets.preset("stacking", "gpu")
    small = config.replace(base, env_options=("n_cubes=3", "variant=arm"),
                           **{"curriculum.n_levels": 3})
    parts, small_parts = memory.estimate(base), memory.estimate(small)
    trainer = make_trainer(small)
    state = trainer.one_seed_abstract()
    assert trainer.env.n_cubes == 3 and trainer.env.config.variant == "arm"
    assert small_parts[ENVS] == 2 * _bytes(state.env_state) != parts[ENVS]
    length = trainer.env.episode_length
    assert small_parts[DEMOS] == _bytes(state.demos) + 2 * 16384 * length * 4 != parts[DEMOS]


def test_memory_probe_reads_xla_analysis_of_the_step():
    """benchmarks/memory_probe.py lowers the step on the abstract state and reports XLA's
    analysis beside the estimate: the state is an argument and an output of the step
    (it is not donated), and the estimate's parts are the ones ``estimate`` gives."""
    import importlib.util
    import os

    path = os.path.join(os.path.dirname(os.path.dirname(__file__)), "benchmarks",
                        "memory_probe.py")
    spec = importlib.util.spec_from_file_location("memory_probe", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    cfg = tiny_pair()
    got = mod.probe(cfg)
    # (a few leaves XLA does not read or write may drop out: 0.14% of this state)
    assert got["xla"]["argument"] >= 0.99 * got["state"] > 0
    assert got["xla"]["output"] >= 0.99 * got["state"]
    assert got["xla_total"] >= got["xla"]["temp"] > 0
    want = {k: v / mod.GiB for k, v in memory.estimate(cfg).items()}
    assert got["estimate"] == pytest.approx(want)
