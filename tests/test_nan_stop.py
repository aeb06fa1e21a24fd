"""NaN in the physics, end to end: a run whose env starts producing NaN observations
after k steps stops saying where (observations), and keeps its last good checkpoint
untouched (the same bytes as before, equal to a clean run's state at that point)."""

import io
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx
from pair_jax import config
from pair_jax.run import loop
from pair_jax.run.build import make_trainer
from pair_jax.run.ckpt import Checkpointer
from tests.probe_env import LineReach

PER_CALL = 2 * 8 * 8  # 2 iterations of 8 envs x 8 steps
NAN_AFTER = 2 * 2 * 8  # steps of each env: the third call sees NaN


class NaNLineReach(LineReach):
    """LineReach whose observations turn NaN after ``nan_after`` steps of an env slot.

    The clock lives in ``state.metrics``, which ``AutoReset`` carries over resets (it
    replaces the physics, observation and info only), so it counts every step of the
    slot across episodes.
    """

    name = "nan_line_reach"
    nan_after = NAN_AFTER

    def reset_task(self, rng, start, goal):
        state = super().reset_task(rng, start, goal)
        return state.replace(metrics={"clock": jnp.zeros((), jnp.int32)})

    def step(self, state, action):
        clock = state.metrics["clock"] + 1
        state = super().step(state, action)
        obs = jnp.where(clock > self.nan_after, jnp.nan, state.obs)
        return state.replace(obs=obs, metrics={"clock": clock})


envs_mjx.registry.setdefault("nan_line_reach", NaNLineReach)
envs_mjx.registry.setdefault("line_reach", LineReach)


def tiny(tmp, env):
    return config.TrainConfig(
        env=env, algo="ppo",
        ppo=config.PPOConfig(num_envs=8, unroll_length=8, num_minibatches=2, num_epochs=1),
        network=config.NetworkConfig(policy_hidden=(16,), value_hidden=(16,)),
        run=config.RunConfig(name="nan", runs_dir=str(tmp), total_env_steps=5 * PER_CALL,
                             iterations_per_call=2, checkpoint_every=1, eval_every=0,
                             progress=False),
    )


def _files(directory):
    out = {}
    for root, _, names in os.walk(directory):
        for name in names:
            path = os.path.join(root, name)
            with open(path, "rb") as f:
                out[os.path.relpath(path, directory)] = f.read()
    return out


def test_nan_observations_stop_the_run_and_keep_the_last_checkpoint(tmp_path):
    cfg = tiny(tmp_path, "nan_line_reach")
    run = tmp_path / "nan"
    with pytest.raises(loop.NonFiniteError,
                       match=r"NaN/inf in observations \(the physics produced NaN/inf\).* "
                             r"iteration 6; stopping without saving"):
        loop.train(cfg, out=io.StringIO())
    ckpts = run / "checkpoints"
    assert sorted(os.listdir(ckpts)) == ["1", "2"]
    rows = (run / "metrics.csv").read_text().strip().splitlines()
    assert [int(r.split(",")[0]) for r in rows[1:]] == [PER_CALL, 2 * PER_CALL]
    # checkpoint 2 holds the state of a clean run after 2 calls (the clock is the only
    # difference between the envs, and it sits outside what the learner sees)
    clean_cfg = config.replace(tiny(tmp_path / "clean", "line_reach"),
                               **{"run.total_env_steps": 2 * PER_CALL})
    clean = loop.train(clean_cfg, out=io.StringIO())["state"]
    trainer = make_trainer(cfg)
    ckpt = Checkpointer(str(ckpts), 3)
    saved, meta = ckpt.restore(2, trainer.program.abstract_state(), cfg)
    ckpt.close()
    assert meta["env_steps"] == 2 * PER_CALL
    for a, b in zip(jax.tree_util.tree_leaves(clean.params), jax.tree_util.tree_leaves(saved.params),
                    strict=True):
        np.testing.assert_array_equal(a, b)
    # started again, the run resumes from checkpoint 2, meets the NaN again, and leaves
    # the checkpoint directory as it was, byte for byte
    before = _files(ckpts)
    log = io.StringIO()
    with pytest.raises(loop.NonFiniteError, match="observations"):
        loop.train(cfg, out=log)
    assert "resuming" in log.getvalue()
    assert _files(ckpts) == before
