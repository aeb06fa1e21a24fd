"""Exact resume at the AntMaze and stacking presets (tiny scale), and what their full
checkpoints hold of the physics and of the episodes in progress.

A run interrupted after two calls and resumed from its checkpoint ends bit for bit where
the uninterrupted run does, every leaf (the episodes in progress are written whole): PAIR
on each env here; every other algorithm in one slow test. The checkpoint keeps of the
physics only MuJoCo's integration state: drop one more field (``qacc_warmstart``, the
constraint solver's warm start) and the resumed run differs.
"""

from __future__ import annotations

import io

import numpy as np
import pytest

from envs_mjx.base import MJX_INTEGRATION
from pair_jax import algorithms, config, presets
from pair_jax.run import loop
from pair_jax.run.ckpt import store
from pair_jax.run.build import make_trainer
from tests.test_offline import TINY_AWAC, TINY_DT
from tests.test_phase import assert_same_run_state

TINY_PAIR = {"pair.stores.demo_capacity": 16, "pair.stores.failure_capacity": 8,
             "pair.reduction.cem.population": 16, "pair.reduction.chunk": 0,
             "pair.bc.epochs": 1, "pair.bc.batch_size": 8, "run.progress": False,
             "run.eval_every": 0, "run.checkpoint_every": 1, "run.name": "tiny"}


def tiny(env: str, runs_dir, algo: str = "pair", **changes) -> config.TrainConfig:
    """A tiny run of ``env``'s CPU preset: 4 envs x 4 steps a PPO iteration, one
    iteration a call, episodes longer than a call (so some are in progress at every
    checkpoint)."""
    cfg = presets.preset(env, "cpu")
    base = {"ppo.num_envs": 4, "ppo.unroll_length": 4, "ppo.num_minibatches": 2,
            "ppo.num_epochs": 1, "run.iterations_per_call": 1, "pair.online_steps": 16,
            "run.runs_dir": str(runs_dir), "algo": algo, **TINY_PAIR}
    if env == "stacking":
        base.update({"env_options": ("n_cubes=2", "horizon_short=6"), "network.token_width": 16,
                     "curriculum.window": 8, "curriculum.min_episodes": 8,
                     "pair.online_adaptive": False})
    else:
        base.update({"env_options": ("episode_length=6",), "network.policy_hidden": (16,),
                     "network.value_hidden": (16,)})
    base.update({"phasic_awac": TINY_AWAC, "phasic_dt": TINY_DT}.get(algo, {}))
    base.update(changes)
    return config.replace(cfg, **base)


def interrupted_and_whole(env: str, tmp_path, algo: str = "pair", calls: int = 4):
    """``(trainer, whole, part, resumed)``: an uninterrupted run of ``calls`` calls, the
    same run stopped after 2 calls and resumed to the end (one trainer: one compile)."""
    cfg = tiny(env, tmp_path / "a", algo)
    trainer = make_trainer(cfg)
    first = loop.train(config.replace(cfg, **{"run.total_env_steps": 1}), out=io.StringIO(),
                        trainer=trainer)
    steps = int(first["state"].env_steps)  # env steps of one call (PAIR: plus reduction's)
    rows = lambda d: (d / "tiny" / "metrics.csv").read_text().strip().splitlines()  # noqa: E731
    whole_cfg = config.replace(cfg, **{"run.runs_dir": str(tmp_path / "w"),
                                       "run.total_env_steps": calls * steps})
    whole = loop.train(whole_cfg, out=io.StringIO(), trainer=trainer)["state"]
    marks = [int(float(r.split(",")[0])) for r in rows(tmp_path / "w")[1:]]
    assert len(marks) >= 3, marks
    part_cfg = config.replace(whole_cfg, **{"run.runs_dir": str(tmp_path / "p")})
    part = loop.train(config.replace(part_cfg, **{"run.total_env_steps": marks[1]}),
                       out=io.StringIO(), trainer=trainer)["state"]
    log = io.StringIO()
    resumed = loop.train(part_cfg, out=log, trainer=trainer)["state"]
    assert "resuming" in log.getvalue()
    return trainer, whole, part, resumed, part_cfg


# ------------------------------------------------------------ PAIR on each env
@pytest.mark.slow  # 2-3 minutes of MJX compiling each on 2 cores: make test-all
@pytest.mark.parametrize("env", ["stacking", "antmaze"])
def test_pair_resume_equals_uninterrupted_run(tmp_path, env, monkeypatch):
    trainer, whole, part, resumed, part_cfg = interrupted_and_whole(env, tmp_path)
    assert_same_run_state(whole, resumed, trainer)
    assert int(np.asarray(part.assembler.current.length).max()) > 0  # episodes in progress
    ckpt = store.Checkpointer(str(tmp_path / "p" / "tiny" / "checkpoints"), 10)
    saved = set(ckpt.meta(2)["arrays"])  # the meta item names every array
    ckpt.close()
    physics = {k for k in saved if k.startswith(".env_state.pipeline_state.")}
    assert physics and all(k.split(".")[3] in MJX_INTEGRATION for k in physics)
    assert ".assembler.current.obs" in saved  # the episodes in progress, whole
    if env != "stacking":
        return
    # the check can fail: without the solver's warm start the resumed run differs
    monkeypatch.setattr(type(trainer.env), "integration_fields", lambda self, pipeline_state:
                        tuple(f for f in MJX_INTEGRATION if f != "qacc_warmstart"))
    cut = config.replace(part_cfg, **{"run.runs_dir": str(tmp_path / "c")})
    marks = [int(float(r.split(",")[0])) for r in
             (tmp_path / "p" / "tiny" / "metrics.csv").read_text().strip().splitlines()[1:]]
    loop.train(config.replace(cut, **{"run.total_env_steps": marks[1]}), out=io.StringIO(),
                trainer=trainer)
    wrong = loop.train(cut, out=io.StringIO(), trainer=trainer)["state"]
    with pytest.raises(AssertionError):
        assert_same_run_state(whole, wrong, trainer)


# --------------------------------------------------- every other algorithm (slow)
OTHERS = [(env, a) for env in ("stacking", "antmaze") for a in algorithms.ALGORITHMS
          if a != "pair"]


@pytest.mark.slow
@pytest.mark.parametrize("env,algo", OTHERS)
def test_resume_equals_uninterrupted_run_every_algo(tmp_path, env, algo):
    trainer, whole, _, resumed, _ = interrupted_and_whole(env, tmp_path, algo)
    assert_same_run_state(whole, resumed, trainer)
