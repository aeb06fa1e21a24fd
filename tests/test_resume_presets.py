"""Exact resume at the AntMaze and stacking presets (tiny scale), and what their full
checkpoints hold of the physics and of the episodes in progress.

A run interrupted after two calls and resumed from its checkpoint ends bit for bit where
the uninterrupted run does (the episodes in progress compared on their recorded steps):
PAIR on each env here; every other algorithm in one slow test. The checkpoint keeps of
the physics only MuJoCo's integration state: drop one more field (``qacc_warmstart``,
the constraint solver's warm start) and the resumed run differs. The packed episodes in
progress come back bit for bit on their recorded steps (synthetic stacking episodes,
no physics), and are written whole when they would not.
"""

from __future__ import annotations

import io
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

import envs_mjx
from envs_mjx.base import MJX_INTEGRATION
from pair_jax import algorithms, config, presets
from pair_jax.blocks.episodes import EpisodeAssembler, Episodes
from pair_jax.run import loop
from pair_jax.run.ckpt import compact, store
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
    saved = set(ckpt.record(2)[1]["arrays"])  # the integrity record names every array
    ckpt.close()
    physics = {k for k in saved if k.startswith(".env_state.pipeline_state.")}
    assert physics and all(k.split(".")[3] in MJX_INTEGRATION for k in physics)
    assert ".assembler.packed.obs" in saved and ".assembler.current.obs" not in saved
    assert ".assembler.packed.reward" not in saved and ".assembler.packed.mask" not in saved
    assert (".assembler.packed.achieved_goal" in saved) == (env == "antmaze")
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


# ------------------------------------------------- packed episodes (no physics)
def _episodes(env, rng, batch=3, length=5):
    """Episodes in progress as the assembler holds them: observations consistent under
    their goals (cube 1 of slot 2 absent), achieved goals those of the next observation,
    rewards 0 and stale junk past each length."""
    n, obs_size, g = env.n_cubes, env.observation_size, env.goal_size
    goal = np.zeros((batch, g), np.float32)
    goal[:, :3] = rng.uniform(0.1, 0.4, (batch, 3))
    goal[np.arange(batch), 3 + np.arange(batch) % n] = 1.0
    goal[2, 3:] = np.eye(n)[0]  # slot 2's target: cube 0 (cube 1 absent)
    raw = rng.uniform(0.05, 0.5, (batch, length + 1, obs_size)).astype(np.float32)
    cubes = raw[..., 11:11 + 16 * n].reshape(batch, length + 1, n, 16)
    cubes[2, :, 1] = -1.0
    raw[..., 11:11 + 16 * n] = cubes.reshape(batch, length + 1, -1)
    obs = np.asarray(env.relabel(jnp.asarray(raw), jnp.asarray(
        np.broadcast_to(goal[:, None], (batch, length + 1, g)))))
    lengths = np.array([0, 2, length - 1], np.int32)
    ag = np.array(env.achieved_goal(jnp.asarray(obs[:, 1:])))
    current = obs[np.arange(batch), lengths]
    stale = np.arange(length)[None, :] >= lengths[:, None]
    seq = obs[:, :length].copy()
    seq[stale] = rng.normal(size=(int(stale.sum()), obs_size))
    ag[stale] = 7.0
    reward = np.where(stale, 1.0, 0.0).astype(np.float32)
    cur = Episodes(obs=jnp.asarray(seq), action=jnp.asarray(rng.integers(0, 21, (batch, length,
                                                                                  4)), jnp.int32),
                   achieved_goal=jnp.asarray(ag), reward=jnp.asarray(reward),
                   mask=jnp.zeros((batch, length), bool), length=jnp.asarray(lengths),
                   goal=jnp.asarray(goal), success=jnp.zeros(batch, bool),
                   start=jnp.zeros((batch, 2)), start_achieved_goal=jnp.zeros((batch, g)),
                   provenance=jnp.zeros(batch, jnp.int32))
    return cur, jnp.asarray(current)


def _columns_relabel_ignores(env) -> tuple[int, ...]:
    """The observation columns that, set to -1, change no entry of ``relabel``'s output
    (column by column, then all together; random observations and goals)."""
    obs_size, goal_size = int(env.observation_size), int(env.goal_size)
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.normal(size=(32, obs_size)), jnp.float32)
    goal = jnp.asarray(rng.normal(size=(32, goal_size)), jnp.float32)
    relabel = jax.jit(env.relabel)
    want = np.asarray(relabel(obs, goal))

    def same(cols):
        return np.array_equal(np.asarray(relabel(obs.at[:, cols].set(-1.0), goal)), want)

    found = [j for j in range(obs_size) if same([j])]
    assert same(found)
    return tuple(found)


@pytest.mark.parametrize("name,options", [("push", {}), ("antmaze", {}), ("pointmaze", {}),
                                          ("stacking", {"n_cubes": 2}), ("line_reach", {})])
def test_relabel_columns_are_the_columns_relabel_rewrites(name, options):
    """What a checkpoint leaves out of the episodes in progress (the env's
    ``relabel_columns``) is exactly what ``relabel`` never needs."""
    from tests.probe_env import LineReach

    envs_mjx.registry.setdefault("line_reach", LineReach)
    env = envs_mjx.make(name, **options)
    assert tuple(env.relabel_columns()) == _columns_relabel_ignores(env)


def test_packed_episodes_come_back_exactly_on_their_recorded_steps():
    env = envs_mjx.make("stacking", n_cubes=2)
    trainer = types.SimpleNamespace(env=env)
    cur, current = _episodes(env, np.random.default_rng(0))
    kept, fill = compact.obs_codec(env)
    n, g = env.n_cubes, env.goal_size
    flags = [11 + 16 * i + 15 for i in range(n)]
    assert sorted(set(range(env.observation_size)) - set(kept.tolist())) == \
        flags + list(range(env.observation_size - 2 * g, env.observation_size)) and fill == -1
    packed = compact.pack_episodes(trainer, cur, current)
    assert packed.obs.shape == cur.obs.shape[:-1] + (len(kept),)
    assert packed.action.dtype == jnp.int8 and packed.reward.size == packed.mask.size == 0
    assert packed.achieved_goal.size == 0
    like = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), cur)
    back = compact.unpack_episodes(trainer, packed, current, like)
    steps = np.arange(cur.obs.shape[1]) < np.asarray(cur.length)[:, None]
    for field in ("obs", "action", "achieved_goal", "reward"):
        want, got = np.asarray(getattr(cur, field)), np.asarray(getattr(back, field))
        assert got.dtype == want.dtype and got.shape == want.shape
        np.testing.assert_array_equal(got[steps], want[steps], err_msg=field)
    np.testing.assert_array_equal(np.asarray(back.mask), False)
    # the abstract form has the packed shapes
    shaped = compact.pack_episodes(trainer, like, jax.ShapeDtypeStruct(current.shape,
                                                                        current.dtype))
    assert jax.tree.map(lambda x: (x.shape, x.dtype), shaped) == \
        jax.tree.map(lambda x: (x.shape, x.dtype), packed)


@pytest.mark.parametrize("damage", [
    lambda c: c.replace(obs=c.obs.at[1, 1, -1].add(1.0)),  # a goal entry unlike the goal
    lambda c: c.replace(achieved_goal=c.achieved_goal.at[2, 0, 0].add(1.0)),
    lambda c: c.replace(reward=c.reward.at[1, 0].set(1.0)),  # a success mid-episode
    lambda c: c.replace(mask=c.mask.at[0, 0].set(True)),
])
def test_episodes_that_would_not_come_back_are_written_whole(damage):
    env = envs_mjx.make("stacking", n_cubes=2)
    trainer = types.SimpleNamespace(env=env)
    cur, current = _episodes(env, np.random.default_rng(1))
    assert compact.pack_episodes(trainer, cur, current) is not None
    stale = cur.replace(obs=cur.obs.at[0, 3, -1].add(1.0))  # past length: not read
    assert compact.pack_episodes(trainer, stale, current) is not None
    assert compact.pack_episodes(trainer, damage(cur), current) is None
    trainer.algo = None
    for episodes, kind in ((cur, compact.PackedAssembler), (damage(cur), EpisodeAssembler)):
        state = _State(assembler=EpisodeAssembler(current=episodes), env_state=_Env(obs=current))
        assert isinstance(compact.strip(trainer, state).assembler, kind)


@struct.dataclass
class _Env:
    obs: jax.Array


@struct.dataclass
class _State:
    assembler: EpisodeAssembler
    env_state: _Env
