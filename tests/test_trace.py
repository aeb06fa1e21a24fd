"""experiments/trace.py on the chain probe: the path it prints and writes is the one the
policy walks (its achieved goal from the start, step by step, cut at each episode's end);
a bad name or number is refused in one line."""

from __future__ import annotations

import csv
import importlib.util
import os

import numpy as np
import pytest

import envs_mjx
from pair_jax import config
from pair_jax.run import ckpt
from pair_jax.run.build import make_trainer
from tests.chain_env import ChainEnv

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_spec = importlib.util.spec_from_file_location("experiments_trace",
                                               os.path.join(ROOT, "experiments", "trace.py"))
trace = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(trace)


def _export(directory, algo: str) -> str:
    cfg = config.TrainConfig(
        env="chain", algo=algo,
        network=config.NetworkConfig(policy_hidden=(8,), value_hidden=(8,)),
        ppo=config.PPOConfig(num_envs=4, unroll_length=4, num_minibatches=2, num_epochs=1),
        pair=config.PAIRConfig(online_steps=16,
                               stores=config.StoreConfig(demo_capacity=8, failure_capacity=4),
                               reduction=config.ReductionConfig(
                                   chunk=4, cem=config.CEMConfig(population=8))),
        run=config.RunConfig(progress=False)).validate()
    state = make_trainer(cfg).program.init()
    path = str(directory / f"chain-{algo}.pair")
    ckpt.export(path, state, cfg, {"calls": 1, "env_steps": 16, "seed_env_steps": [16]})
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    envs_mjx.registry["chain"] = ChainEnv
    directory = tmp_path_factory.mktemp("trace")
    yield {algo: _export(directory, algo) for algo in ("ppo", "pair")}
    del envs_mjx.registry["chain"]


@pytest.fixture(scope="module")
def portable_file(files):
    return files["ppo"]


def test_the_trace_is_the_policys_walk_from_the_start_to_each_end(portable_file, tmp_path,
                                                                   capsys):
    goals, lengths, solved, achieved, env_steps = trace.trace(trace.load(portable_file), "far", 3)
    env = ChainEnv()
    assert env_steps == 16 and achieved.shape == (env.episode_length + 1, 3, 1)
    np.testing.assert_array_equal(goals, np.full((3, 1), env.size - 1.0))
    np.testing.assert_array_equal(achieved[0], np.zeros((3, 1)))  # the task's start
    steps = np.abs(np.diff(achieved[..., 0], axis=0))
    assert set(np.unique(steps)) <= {0.0, 1.0}  # a chain moves one cell a step at most
    assert trace.main([portable_file, "--task", "far", "--episodes", "3", "--every", "5"]) == 0
    printed = capsys.readouterr().out
    assert "chain-ppo.pair at 16 env steps: goal (9.0,)" in printed and "t=  20" in printed
    # fresh tasks: some start at their goal or next to it and end early
    goals, lengths, solved, achieved, _ = trace.trace(trace.load(portable_file), None, 16)
    assert solved.any() and (lengths < env.episode_length).any()
    out = str(tmp_path / "trace.csv")
    assert trace.main([portable_file, "--episodes", "16", "--csv", out]) == 0
    table = list(csv.DictReader(open(out)))
    assert len(table) == int(np.sum(lengths)) + 16  # steps 0 .. length of each episode
    for e in range(16):
        walk = [float(r["achieved_0"]) for r in table if r["episode"] == str(e)]
        np.testing.assert_array_equal(walk, achieved[: lengths[e] + 1, e, 0])
        if solved[e]:
            assert abs(walk[-1] - goals[e, 0]) < 0.5  # the last row is where it succeeded


def test_unknown_task_and_bad_numbers_are_one_line(portable_file, capsys):
    assert trace.main([portable_file, "--task", "nowhere"]) == 2
    err = capsys.readouterr().err.strip()
    assert "nowhere" in err and "far" in err and len(err.splitlines()) == 1
    assert trace.main([portable_file, "--every", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--every" in err and len(err.splitlines()) == 1


def test_reduction_reports_the_cem_subgoal_of_each_traced_task(files, capsys):
    red = trace.reduce_task(trace.load(files["pair"]), "far", 4)
    env = ChainEnv()
    assert red["value"].shape == red["score"].shape == (4,) and red["subgoal"].shape == (4, 1)
    assert ((red["subgoal"] >= 0) & (red["subgoal"] <= env.size - 1)).all()  # on the chain
    assert trace.main([files["pair"], "--task", "far", "--episodes", "4", "--reduction"]) == 0
    assert "reduction: value of the task" in capsys.readouterr().out
    # the composition in place of the run's: each score is its sub-goal's composed value
    # under that composition; one CEM iteration (the default) scores one draw, the same
    # for both, so the min's best is at least the product's (values clipped to [0, 1])
    import jax

    from pair_jax.blocks import reduction
    from pair_jax.blocks.evaluate import start_states

    trainer, params, meta = trace.load(files["pair"])
    assert trainer.cfg.pair.reduction.cem.iterations == 1
    k_reset, _ = jax.random.split(jax.random.PRNGKey(3))
    starts = start_states(trainer.env, k_reset, 4, "far")
    # the untrained critic's values are below 0, clipped to 0 by both compositions: move
    # its sparse head's bias so that the start's value is 0.5 (the others vary about it)
    shift = 0.5 - trainer.value_fn(params)(starts.obs)[0]
    head = params["value"]["params"]["Dense_1"]
    params = {**params, "value": {"params": {**params["value"]["params"], "Dense_1": {
        **head, "bias": head["bias"].at[1].add(shift)}}}}
    policy = (trainer, params, meta)
    out = {}
    for comp in ("product", "min"):
        out[comp] = red = trace.reduce_task(policy, "far", 4, composition=comp)
        for e in range(4):
            s = jax.tree.map(lambda x: x[e], starts)
            again = reduction.composed_values(trainer.env, trainer.value_fn(params), s,
                                              red["subgoal"][e][None], comp)
            np.testing.assert_allclose(red["score"][e], again[0], rtol=1e-5, atol=1e-6)
    assert (out["min"]["score"] >= out["product"]["score"] - 1e-6).all()
    assert (out["min"]["score"] > out["product"]["score"]).any()  # values inside (0, 1)
    assert trace.main([files["pair"], "--task", "far", "--episodes", "4", "--reduction",
                       "--composition", "min"]) == 0
    assert trace.main([files["ppo"], "--task", "far", "--reduction"]) == 2  # no reduction
    err = capsys.readouterr().err.strip()
    assert "--reduction" in err and "ppo" in err and len(err.splitlines()) == 1


def test_values_are_the_critics_of_the_first_start_toward_each_goal(files, capsys):
    import jax

    from pair_jax.blocks.evaluate import start_states

    policy = trace.load(files["pair"])
    trainer, params, _ = policy
    k_reset, _ = jax.random.split(jax.random.PRNGKey(3))
    starts = start_states(trainer.env, k_reset, 16, None)
    goals, _, _, achieved, _ = trace.trace(policy, None, 16, seed=3)
    np.testing.assert_array_equal(achieved[0, 0], starts.info["achieved_goal"][0])
    own = float(goals[0, 0])  # the first traced task's own goal
    direct = trainer.nets.values(params, starts.obs)[1][0]
    vs = trace.route_values(policy, None, [(own,), (0.0,), (9.0,)], 16, seed=3)
    assert vs.shape == (3,)
    np.testing.assert_allclose(vs[0], direct, rtol=1e-5, atol=1e-6)  # its own goal: as it is
    assert len(set(np.round(vs, 6))) > 1  # the goal reaches the critic
    assert trace.main([files["pair"], "--episodes", "2", "--values", "0", "9"]) == 0
    assert "values of the first start: " in capsys.readouterr().out
    assert trace.main([files["pair"], "--values", "1,2"]) == 2  # the chain's goal is 1 number
    err = capsys.readouterr().err.strip()
    assert "--values" in err and len(err.splitlines()) == 1
