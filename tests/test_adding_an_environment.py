"""docs/adding-an-environment.md: its toy env runs, keeps the GoalEnv contract and trains
through ``pair-jax train``; its contract table names every public member of ``GoalEnv``
(no more, no fewer) and readers that exist.

The toy env is the page's one ```python toy-env block, executed as the module ``toy_env``;
it registers ``toy_point`` (``envs_mjx.registry``) and its preset (``presets.PRESETS``),
which the module fixture removes again at the end.
"""

from __future__ import annotations

import csv
import math
import os
import re
import sys
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx
from envs_mjx.base import MJX_INTEGRATION, GoalEnv
from pair_jax import cli, config, presets
from pair_jax.env_options import env_overrides
from pair_jax.errors import ConfigError
from pair_jax.trainers import checks
from tests import doc_page, one_lane
from tests.goal_contract import (
    assert_imagine_moves_only_the_xy,
    assert_success_is_reward,
    batched_fns,
    random_rollout,
    tiny_pair_config,
)

PAGE = os.path.join(doc_page.ROOT, "docs", "adding-an-environment.md")
B = 4  # the contract checks' batch
LIMIT = 10  # their episode length


def _text() -> str:
    return doc_page.text(PAGE)


def _toy_source() -> str:
    return doc_page.tagged_block(PAGE, "toy-env")


def _contract_rows() -> list[list[str]]:
    return doc_page.contract_rows(PAGE)


_member = doc_page.member
_source_path = doc_page.source_path


@pytest.fixture(scope="module")
def toy():
    module = types.ModuleType("toy_env")
    module.__file__ = PAGE
    sys.modules["toy_env"] = module  # dataclasses look their module up
    try:
        exec(compile(_toy_source(), f"{PAGE}:toy-env", "exec"), module.__dict__)
        yield module
    finally:
        envs_mjx.registry.pop("toy_point", None)
        presets.PRESETS.pop("toy_point", None)
        sys.modules.pop("toy_env", None)


@pytest.fixture(scope="module")
def env(toy):
    return envs_mjx.make("toy_point", episode_length=LIMIT)


@pytest.fixture(scope="module")
def fns(env):
    return batched_fns(env)


@pytest.fixture(scope="module")
def rollout(fns):
    actions = jax.random.uniform(jax.random.PRNGKey(1), (LIMIT + 2, B, 2), minval=-1, maxval=1)
    return actions, random_rollout(fns, actions)


# -------------------------------------------------------------- the page itself
def test_the_table_names_every_public_member_of_goal_env():
    rows = _contract_rows()
    named = [_member(r[0]) for r in rows]
    public = {n for n in dir(GoalEnv) if not n.startswith("_")}
    assert len(named) == len(set(named)), "a member is named twice"
    assert set(named) == public, (f"missing from the table: {sorted(public - set(named))}; "
                                  f"not members of GoalEnv: {sorted(set(named) - public)}")
    must = {_member(r[0]) for r in rows if "**must**" in r[1]}
    assert must == set(GoalEnv.__abstractmethods__), "**must** marks the abstract members"


def test_the_named_readers_exist_and_read_the_member():
    wrong = doc_page.readers_that_do_not_read(PAGE, 3)
    for path, ident in re.findall(r"`([\w/]+\.py)` `(\w+)`", _text()):
        with open(_source_path(path)) as f:
            if not re.search(rf"^\s*(def|class) {ident}\b", f.read(), re.M):
                wrong.append(f"{path} has no {ident}")
    assert not wrong, "\n".join(wrong)


def test_every_python_block_compiles():
    for k, block in enumerate(doc_page.python_blocks(PAGE)):
        compile(block, f"{PAGE}:block {k}", "exec")


# ------------------------------------------------------------- the toy env
def test_the_toy_registers_and_keeps_the_shapes(toy, env, rollout):
    assert envs_mjx.registry["toy_point"] is toy.ToyPoint and isinstance(env, GoalEnv)
    assert env.observation_size == 6 and env.action_size == 2 and env.goal_size == 2
    _, states = rollout
    for s in states:
        assert s.obs.shape == (B, 6) and s.obs.dtype == jnp.float32
        np.testing.assert_array_equal(env.desired_goal(s.obs), s.info["goal"])
        np.testing.assert_array_equal(env.achieved_goal(s.obs), s.info["achieved_goal"])
        np.testing.assert_array_equal(s.reward, s.info["success"])
        np.testing.assert_array_equal(s.done, np.maximum(s.info["success"], s.info["truncation"]))
    np.testing.assert_array_equal(states[0].obs[:, 2:4], 0.0)  # at rest at the start
    np.testing.assert_array_equal(states[LIMIT].done, 1.0)  # the time limit, or success before
    assert int(states[LIMIT].info["steps"][0]) == LIMIT
    assert env.integration_fields(states[0].pipeline_state) == MJX_INTEGRATION
    diag = jax.vmap(env.episode_diagnostics)(states[-1])
    assert set(diag) == {"goal_distance", "speed"}


def test_the_toy_success_is_its_reward(env, rollout):
    assert_success_is_reward(env, rollout[1])


def test_the_toy_snapshot_restores_and_replays(env, fns, rollout):
    actions, states = rollout
    snap = jax.vmap(env.snapshot)(states[3])
    goal = jnp.tile(jnp.array([0.5, -0.5]), (B, 1))
    state = fns.restore(snap, goal)
    np.testing.assert_array_equal(state.obs[:, :-2], states[3].obs[:, :-2])
    np.testing.assert_array_equal(state.obs[:, -2:], goal)
    np.testing.assert_array_equal(state.info["steps"], 0)
    for a in actions[3:8]:
        state = fns.step(state, a)
    np.testing.assert_allclose(state.obs[:, :-2], states[8].obs[:, :-2], atol=1e-6)


def test_the_toy_relabels_imagines_and_projects(env, fns, rollout):
    s = rollout[1][5]
    goal = s.info["achieved_goal"] + 0.3
    obs = env.relabel(s.obs, goal)
    np.testing.assert_array_equal(obs[:, :-2], s.obs[:, :-2])
    np.testing.assert_array_equal(env.desired_goal(obs), goal)
    assert_imagine_moves_only_the_xy(env, s, jnp.tile(jnp.array([0.25, 0.75]), (B, 1)))
    low, high = env.subgoal_bounds(None)
    np.testing.assert_array_equal(low, [-1.0, -1.0])
    inside = jnp.array([0.2, 0.1])
    np.testing.assert_array_equal(fns.project(jnp.stack([jnp.array([3.0, -3.0]), inside])),
                                  jnp.stack([jnp.array([1.0, -1.0]), inside]))
    start, goal = env.task("across")
    first = fns.reset_task(jax.random.split(jax.random.PRNGKey(2), B),
                           jnp.tile(start, (B, 1)), jnp.tile(goal, (B, 1)))
    np.testing.assert_allclose(first.obs[0], [-0.8, -0.8, 0.0, 0.0, 0.8, 0.8])


def test_the_toy_options_and_preset(toy):
    cfg = presets.preset("toy_point", "cpu")
    opts = env_overrides(cfg.env, ("speed=2", "half=0.5", "impl=jax"))
    assert opts == {"speed": 2.0, "half": 0.5, "impl": "jax"}
    with pytest.raises(ConfigError, match="has no option 'sped'"):
        env_overrides(cfg.env, ("sped=2",))
    with pytest.raises(ConfigError, match="substeps"):
        checks.make_env(config.replace(cfg, env_options=("substeps=0",)))
    for scale in ("cpu", "gpu"):
        c = presets.preset("toy_point", scale).validate()
        assert c.env == "toy_point" and c.algo == "pair"
    assert checks.problems(cfg, checks.make_env(cfg)) == []  # PAIR's needs of the env


# ------------------------------------------------------------- training on it
def test_ppo_trains_on_the_toy_through_pair_jax_train(toy, tmp_path):
    argv = ["train", "--env", "toy_point", "--scale", "cpu", "--algo", "ppo", "--debug",
            "--ppo.num-envs", "8", "--ppo.unroll-length", "20", "--ppo.num-minibatches", "2",
            "--ppo.num-epochs", "1", "--network.policy-hidden", "16",
            "--network.value-hidden", "16", "--run.total-env-steps", "320",
            "--run.eval-every", "1", "--run.eval-episodes", "8", "--run.no-progress",
            "--run.runs-dir", str(tmp_path), "--run.name", "toy",
            "--env-options", "episode_length=20"]
    assert cli.main(argv) == 0
    with open(tmp_path / "toy" / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 and int(rows[-1]["env_steps"]) == 320
    for r in rows:  # the env's diagnostics, named task and distance bands reach the metrics
        for key in ("ended/speed", "eval_ended/speed", "eval_ended/goal_distance",
                    "eval_success_across", "eval_dist_0_0.5/tasks", "eval_dist_1_inf/success"):
            assert math.isfinite(float(r[key])), key
        shares = sum(float(r[f"eval_dist_{b}/tasks"]) for b in ("0_0.5", "0.5_1", "1_inf"))
        assert shares == pytest.approx(1.0)


@pytest.mark.slow
def test_a_pair_phase_reduces_the_toy_tasks(toy, tmp_path):
    from pair_jax.run.build import make_trainer

    cfg = tiny_pair_config(presets.preset("toy_point", "cpu"), tmp_path, episode_length=20)
    trainer = make_trainer(cfg)
    _, m = jax.device_get(one_lane.step(trainer, one_lane.start(trainer, 0)))
    assert bool(m["finite_obs"]) and bool(m["finite_params"])
    assert int(m["reduction/tasks"]) > 0 and int(m["reduction/env_steps"]) > 0
