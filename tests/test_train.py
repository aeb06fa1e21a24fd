"""The run: config validation, CLI, exact resume, checkpoint errors, NaN stops, learning."""

import io
import os
import shutil

import jax
import numpy as np
import pytest

import envs_mjx
from pair_jax import cli, config, presets
from pair_jax.run import loop
from pair_jax.run.build import make_trainer
from pair_jax.run.ckpt import CheckpointError
from tests.probe_env import LineReach
from tests import one_lane

envs_mjx.registry.setdefault("line_reach", LineReach)


def tiny_push(tmp_path, **changes):
    cfg = presets.preset("push", "cpu")
    base = {
        "algo": "ppo", "ppo.num_envs": 8, "ppo.unroll_length": 8, "ppo.num_minibatches": 2, "ppo.num_epochs": 2,
        "network.policy_hidden": (32, 32), "network.value_hidden": (32, 32),
        "run.iterations_per_call": 2, "run.checkpoint_every": 1, "run.eval_every": 0,
        "run.runs_dir": str(tmp_path), "run.name": "tiny", "run.progress": False,
        "ppo.intrinsic_alpha": 0.5,
    }
    base.update(changes)
    return config.replace(cfg, **base)


# ------------------------------------------------------------------------- config
def test_impossible_batch_split_is_refused():
    cfg = config.replace(presets.preset("push"), **{"ppo.num_envs": 10, "ppo.unroll_length": 3,
                                                  "ppo.num_minibatches": 4})
    with pytest.raises(config.ConfigError, match="ppo.num_minibatches.*30.*not divisible"):
        cfg.validate()


@pytest.mark.parametrize("field,value,match", [
    ("env", "nope", "env: unknown env 'nope'; known envs"),
    ("ppo.num_envs", 0, "ppo.num_envs: must be a positive integer"),
    ("ppo.gamma", 1.5, r"ppo.gamma: 1.5 is outside \[0.0, 1.0\]"),
    ("ppo.learning_rate", 0.0, "ppo.learning_rate: must be > 0"),
    ("ppo.entropy_coef", -1.0, "ppo.entropy_coef: must be >= 0"),
    ("run.name", "a/b", "run.name"),
])
def test_validation_names_the_field(field, value, match):
    with pytest.raises(config.ConfigError, match=match):
        config.replace(presets.preset("push"), **{field: value}).validate()


def test_config_json_round_trip():
    cfg = presets.preset("push", "gpu")
    assert config.TrainConfig.from_dict(cfg.to_dict()) == cfg


def test_cli_overrides_every_field():
    cfg = cli.parse_train_args(["--env", "push", "--scale", "cpu", "--ppo.num-envs", "16",
                                "--network.policy-hidden", "8", "8", "--run.name", "x"])
    assert cfg.ppo.num_envs == 16 and cfg.network.policy_hidden == (8, 8) and cfg.run.name == "x"
    assert cfg.ppo.learning_rate == presets.preset("push", "cpu").ppo.learning_rate


def test_cli_help_lists_fields(capsys):
    with pytest.raises(SystemExit):
        cli.parse_train_args(["--help"])
    text = capsys.readouterr().out
    assert "--ppo.num-minibatches" in text and "minibatches per epoch" in text


def test_cli_rejects_invalid_config(capsys, tmp_path):
    rc = cli.main(["train", "--ppo.num-envs", "3", "--ppo.num-minibatches", "7",
                   "--run.runs-dir", str(tmp_path)])
    assert rc == 2 and "ppo.num_minibatches" in capsys.readouterr().err


# ---------------------------------------------------------------- resume exactly
@pytest.fixture(scope="module")
def resumed_pair(tmp_path_factory):
    """An uninterrupted 3-call run and a run stopped after 2 calls then resumed."""
    root = tmp_path_factory.mktemp("resume")
    steps = 3 * 2 * 64
    full = loop.train(tiny_push(root / "a", **{"run.total_env_steps": steps}), out=io.StringIO())
    loop.train(tiny_push(root / "b", **{"run.total_env_steps": 2 * 2 * 64}), out=io.StringIO())
    log = io.StringIO()
    resumed = loop.train(tiny_push(root / "b", **{"run.total_env_steps": steps}), out=log)
    return full, resumed, log.getvalue(), root


def test_resume_equals_uninterrupted_run(resumed_pair):
    full, resumed, log, _ = resumed_pair
    assert "resuming" in log
    assert int(full["state"].env_steps) == int(resumed["state"].env_steps) == 384
    jax.tree_util.tree_map(np.testing.assert_array_equal, full["state"].params,
                           resumed["state"].params)
    jax.tree_util.tree_map(np.testing.assert_array_equal, full["state"].opt_state,
                           resumed["state"].opt_state)


def test_run_dir_contents(resumed_pair):
    _, _, _, root = resumed_pair
    run = root / "b" / "tiny"
    rows = (run / "metrics.csv").read_text().strip().splitlines()
    assert rows[0].startswith("env_steps,") and len(rows) == 1 + 3
    assert [int(r.split(",")[0]) for r in rows[1:]] == [128, 256, 384]
    assert (run / "config.json").exists()
    assert sorted(os.listdir(run / "checkpoints")) == ["1", "2", "3"]


def test_mismatched_config_is_refused_and_checkpoint_kept(resumed_pair):
    _, _, _, root = resumed_pair
    run = root / "b" / "tiny"
    before = sorted(os.listdir(run / "checkpoints"))
    cfg = tiny_push(root / "b", **{"run.total_env_steps": 10_000, "ppo.learning_rate": 0.123})
    with pytest.raises(CheckpointError, match=r"ppo.learning_rate: checkpoint has 0.001, this run asks for 0.123"):
        loop.train(cfg, out=io.StringIO())
    assert sorted(os.listdir(run / "checkpoints")) == before


def test_corrupted_checkpoint_is_refused(resumed_pair):
    _, _, _, root = resumed_pair
    broken = root / "broken"
    shutil.copytree(root / "b", broken)
    ckpt_dir = broken / "tiny" / "checkpoints" / "3" / "state"
    for dirpath, _, files in os.walk(ckpt_dir):
        for name in files:
            if not name.startswith("_"):
                with open(os.path.join(dirpath, name), "wb") as f:
                    f.write(b"garbage")
    cfg = tiny_push(broken, **{"run.total_env_steps": 10_000})
    with pytest.raises(CheckpointError, match="is damaged: .*file state/"):
        loop.train(cfg, out=io.StringIO())


def test_nonfinite_metrics_stop_with_location():
    good = {"finite_obs": True, "finite_params": True, "loss/total": 1.0, "loss/policy": 0.5}
    loop.check_finite(good, 3)
    with pytest.raises(loop.NonFiniteError, match="losses loss/policy"):
        loop.check_finite({**good, "loss/policy": float("nan")}, 3)
    with pytest.raises(loop.NonFiniteError, match="observations"):
        loop.check_finite({**good, "finite_obs": False}, 3)


# ------------------------------------------------------------------------ learning
def test_ppo_learns_line_reach(tmp_path):
    cfg = config.TrainConfig(
        env="line_reach", algo="ppo",
        ppo=config.PPOConfig(num_envs=32, unroll_length=32, num_minibatches=4, num_epochs=4,
                             learning_rate=3e-3, intrinsic_alpha=0.5),
        network=config.NetworkConfig(policy_hidden=(32, 32), value_hidden=(32, 32)),
        run=config.RunConfig(name="probe", runs_dir=str(tmp_path), total_env_steps=40 * 1024,
                             iterations_per_call=8, eval_every=100, eval_episodes=256,
                             progress=False, checkpoint_every=100),
    )
    trainer = make_trainer(cfg)
    ts0 = one_lane.start(trainer, 0)
    before = float(trainer.evaluate(ts0.params, jax.random.PRNGKey(1))["success"])
    result = loop.train(cfg, out=io.StringIO())
    after = float(trainer.evaluate(result["state"].params, jax.random.PRNGKey(1))["success"])
    far = float(trainer.evaluate(result["state"].params, jax.random.PRNGKey(1), task="far")["success"])
    # run seeds 0-4 (AMD EPYC, 2026-12-17): before 0.13-0.42, after 1.0, far 1.0 each; the
    # bounds leave 0.18 above the worst untrained and 0.1 below the worst trained success
    assert before < 0.6
    assert after > 0.9 and far == 1.0, (before, after, far)
