"""The curriculum inside training (probe env with known per-level success), the adaptive
online phase, resume with the curriculum, env options and the stacking preset."""

from __future__ import annotations

import io

import jax
import numpy as np
import pytest

import envs_mjx
from pair_jax import cli, config, env_options, presets
from pair_jax.blocks import curriculum
from pair_jax.run import logs
from pair_jax.run import loop
from pair_jax.run.build import make_trainer
from pair_jax.run.ckpt import config_differences
from tests.level_env import LevelLine
from tests.test_phase import assert_same_run_state
from tests import one_lane

envs_mjx.registry.setdefault("level_line", LevelLine)


def level_cfg(tmp_path=None, easy: int = 3, **changes) -> config.TrainConfig:
    cfg = config.TrainConfig(
        env="level_line", algo="ppo", env_options=(f"easy_levels={easy}",),
        ppo=config.PPOConfig(num_envs=16, unroll_length=4, num_minibatches=2, num_epochs=1),
        network=config.NetworkConfig(policy_hidden=(8,), value_hidden=(8,)),
        curriculum=config.CurriculumConfig(enabled=True, n_levels=3, window=64, min_episodes=16),
        run=config.RunConfig(name="lv", runs_dir=str(tmp_path or "runs"), progress=False,
                             eval_every=0, checkpoint_every=1),
        pair=config.PAIRConfig(online_steps=4 * 64, reduction=config.ReductionConfig(enabled=False),
                               stores=config.StoreConfig(demo_capacity=64, failure_capacity=32),
                               bc=config.BCConfig(epochs=1, batch_size=16)),
    )
    return config.replace(cfg, **changes)


def _calls(trainer, n: int):
    ts = one_lane.start(trainer, 0)
    out = []
    for _ in range(n):
        ts, m = one_lane.step(trainer, ts)
        out.append((jax.device_get(ts), jax.device_get(m)))
    return out


# ------------------------------------------------------------------ in training
def test_forced_success_advances_one_level_per_iteration():
    trainer = make_trainer(level_cfg(easy=3))
    calls = _calls(trainer, 3)
    # every episode succeeds at once: each iteration ends >= 16 episodes, all successes
    assert [int(ts.curriculum.level) for ts, _ in calls] == [2, 3, 3]
    for ts, m in calls:
        assert m["curriculum/level"] == int(ts.curriculum.level)
        probs = curriculum.level_probs(trainer.cfg.curriculum, ts.curriculum.level,
                                       trainer.hp.curriculum)
        np.testing.assert_allclose(ts.env_state.info["task_params"],
                                   np.tile(probs, (16, 1)), atol=1e-7)
    for i in (1, 2, 3):
        assert calls[-1][1][f"curriculum/success_level_{i}"] == 1.0


def test_levels_of_ended_episodes_are_their_own():
    """Only level 1 succeeds: the per-level windows must say exactly 1, 0, 0 (reading a
    level after the auto-reset would file level-1 successes under new levels)."""
    trainer = make_trainer(level_cfg(easy=1))
    calls = _calls(trainer, 4)
    levels = [int(ts.curriculum.level) for ts, _ in calls]
    assert levels == [2, 2, 2, 2]  # mean success ~0.4 at level 2 < 0.6
    assert bool(calls[0][0].curriculum.switch_offline)  # advanced, level 2 success 0 < 0.5
    assert not any(bool(ts.curriculum.switch_offline) for ts, _ in calls[1:])
    m = calls[-1][1]
    assert m["curriculum/success_level_1"] == 1.0
    assert m["curriculum/success_level_2"] == m["curriculum/success_level_3"] == 0.0
    counts = np.asarray(calls[-1][0].curriculum.per_level.count)
    assert counts.min() > 0  # every level was seen


# ------------------------------------------------------- adaptive online phase
def test_adaptive_online_phase_ends_on_switch_offline():
    batch = 16 * 4
    adaptive = _calls(make_trainer(level_cfg(easy=1, algo="pair",
                                              **{"pair.online_adaptive": True})), 2)
    # N_online is 4 iterations; phase 1 advances the level at its first iteration (success at level 2 is 0): it
    # stops there; phase 2 stays at level 2 and runs the full N_online
    assert [int(m["online/iterations"]) for _, m in adaptive] == [1, 4]
    assert [int(ts.env_steps) for ts, _ in adaptive] == [batch, 5 * batch]
    assert [int(ts.phase) for ts, _ in adaptive] == [1, 2]
    ts1, m1 = adaptive[0]
    assert int(ts1.curriculum.level) == 2 and m1["curriculum/level"] == 2.0
    # the episodes of that one iteration reached the stores; BC ran on them
    assert m1["episodes"] > 0 and int(ts1.demos.valid.sum()) > 0 and np.isfinite(m1["loss/bc"])
    assert bool(m1["finite_params"]) and bool(adaptive[1][1]["finite_params"])


def test_no_augmentation_or_offline_phase_below_the_start_level():
    """The authors' stacking: reduction and BC start at 2 cubes (pair.offline_start_level).
    Only level 1 succeeds, so the level reaches 2 in the first phase and never 3."""
    def calls(start):
        cfg = level_cfg(easy=1, algo="pair", **{"pair.online_adaptive": True,
                                                "pair.offline_start_level": start})
        return _calls(make_trainer(cfg), 2)

    for start, active in ((3, [0.0, 0.0]), (2, [1.0, 1.0])):
        out = calls(start)
        assert [int(ts.curriculum.level) for ts, _ in out] == [2, 2]
        assert [float(m["offline/active"]) for _, m in out] == active
        assert [int(m["bc/steps"]) > 0 for _, m in out] == [a > 0 for a in active]
        assert [int(m["data/failures"]) > 0 for _, m in out] == [a > 0 for a in active]
        assert all(bool(m["finite_params"]) for _, m in out)
    with pytest.raises(config.ConfigError, match="pair.offline_start_level"):
        level_cfg(algo="pair", **{"pair.offline_start_level": 0}).validate()


def test_pair_resume_with_curriculum_equals_uninterrupted_run(tmp_path):
    def cfg(root, steps):
        return level_cfg(root, easy=1, algo="pair", **{"pair.online_adaptive": True,
                                                       "run.total_env_steps": steps})

    full = loop.train(cfg(tmp_path / "a", 9 * 64), out=io.StringIO())["state"]
    assert int(full.phase) == 3  # 1 + 4 + 4 online iterations
    loop.train(cfg(tmp_path / "b", 5 * 64), out=io.StringIO())
    log = io.StringIO()
    resumed = loop.train(cfg(tmp_path / "b", 9 * 64), out=log)["state"]
    assert "resuming" in log.getvalue()
    # the stores a checkpoint leaves out are compared on their valid slots
    assert_same_run_state(full, resumed, make_trainer(cfg(tmp_path / "a", 9 * 64)))
    assert int(resumed.curriculum.recent.count) > 0
    header = (tmp_path / "b" / "lv" / "metrics.csv").read_text().splitlines()[0].split(",")
    assert {"curriculum/level", "curriculum/success_level_3", "online/iterations"} <= set(header)
    line = logs.progress_line({"iteration": 1, "env_steps": 64, "steps_per_s": 1.0,
                                "train_success": 0.5, "curriculum/level": 2.0,
                                "online/iterations": 1.0})
    assert "level 2 | online 1 it" in line


@pytest.mark.parametrize("algo", ["ppo", "pair"])
def test_staged_run_reuses_one_compiled_program(tmp_path, algo):
    """``train(cfg, trainer=...)`` resumes from the checkpoint without compiling the
    training call again (restored arrays are like the compiled call's outputs)."""
    cfg = level_cfg(tmp_path, easy=1, algo=algo, **{"run.total_env_steps": 5 * 64})
    trainer = make_trainer(cfg)
    loop.train(cfg, out=io.StringIO(), trainer=trainer)
    log = io.StringIO()
    ts = loop.train(config.replace(cfg, **{"run.total_env_steps": 12 * 64}), out=log,
                     trainer=trainer)["state"]
    assert "resuming" in log.getvalue() and int(ts.env_steps) >= 12 * 64
    assert trainer.program.jit_step.jitted._cache_size() == 1
    with pytest.raises(ValueError, match="ppo.learning_rate"):
        loop.train(config.replace(cfg, **{"ppo.learning_rate": 0.5}), trainer=trainer)


# ---------------------------------------------------------- config, env options
def test_env_options_are_typed_by_the_env_config():
    c = config.replace(presets.preset("stacking", "cpu"),
                       env_options=("n_cubes=3", "variant=arm", "min_active=none",
                                    "solimp=0.9,0.95,0.001", "shuffle_ids=false"))
    assert env_options.env_overrides(c.env, c.env_options) == {"n_cubes": 3, "variant": "arm", "min_active": None,
                                       "solimp": (0.9, 0.95, 0.001), "shuffle_ids": False}
    for opts, match in [(("n_cubes=x",), "env_options: n_cubes='x'"),
                        (("nope=1",), "'stacking' has no option 'nope'"),
                        (("variant=hand",), r"must be one of \('gripper', 'arm'\)"),
                        (("n_cubes",), "is not KEY=VALUE"),
                        (("n_cubes=2", "n_cubes=3"), "given twice"),
                        (("solimp=1,2",), "needs 3 comma-separated values")]:
        with pytest.raises(config.ConfigError, match=match):
            config.replace(c, env_options=opts).validate()
    # the probe env has no config class: Python literals
    assert env_options.env_overrides(level_cfg().env, level_cfg().env_options) == {"easy_levels": 3}


def test_cli_sets_env_options_and_curriculum():
    cfg = cli.parse_train_args(["--env", "stacking", "--scale", "cpu", "--env-options",
                                "n_cubes=3", "variant=arm", "--curriculum.n-levels", "3",
                                "--network.token-blocks", "1"])
    assert cfg.env_options == ("n_cubes=3", "variant=arm") and cfg.curriculum.n_levels == 3
    assert cfg.network.kind == "tokens" and cfg.network.token_blocks == 1
    assert config.TrainConfig.from_dict(cfg.to_dict()) == cfg.validate()


def test_stacking_presets_and_their_checks():
    gpu, cpu = presets.preset("stacking", "gpu").validate(), presets.preset("stacking", "cpu")
    # paper: 64 workers x 4096 steps per PPO iteration, transformer, curriculum, adaptive
    assert gpu.ppo.num_envs * gpu.ppo.unroll_length == 64 * 4096
    assert gpu.network.kind == "tokens" and gpu.network.token_width == 64
    assert gpu.network.token_blocks == 2 and gpu.network.token_heads == 1
    assert gpu.curriculum.enabled and gpu.curriculum.n_levels == 6 and gpu.pair.online_adaptive
    assert gpu.ppo.intrinsic_alpha == 0.5 and gpu.pair.bc.batch_size == 64
    assert config.TrainConfig.from_dict(gpu.to_dict()) == gpu
    with pytest.raises(config.ConfigError, match="pair.online_adaptive"):
        config.replace(cpu, **{"curriculum.enabled": False}).validate()
    with pytest.raises(config.ConfigError, match="curriculum: .*min_episodes"):
        config.replace(cpu, **{"curriculum.min_episodes": 0}).validate()
    with pytest.raises(config.ConfigError, match="curriculum.n_levels: 2 levels, but env"):
        make_trainer(config.replace(cpu, env_options=("n_cubes=3",)))
    with pytest.raises(config.ConfigError, match="env_options: .*n_cubes must be in"):
        make_trainer(config.replace(cpu, env_options=("n_cubes=99",)))
    with pytest.raises(config.ConfigError, match="curriculum.enabled: env 'push' has no"):
        make_trainer(config.replace(presets.preset("push", "cpu"), algo="ppo",
                                     **{"curriculum.enabled": True, "curriculum.n_levels": 1}))


def test_older_checkpoint_configs_resume():
    """A saved config without the fields added since (env_options, curriculum, ...)
    matches a run that leaves them at their defaults."""
    cfg = presets.preset("push", "cpu")
    saved = cfg.to_dict()
    for key in ("env_options", "curriculum"):
        del saved[key]
    del saved["pair"]["online_adaptive"]
    assert config_differences(saved, cfg) == []
    changed = config.replace(cfg, env_options=("substeps=3",))
    assert config_differences(saved, changed) == [
        "  env_options: checkpoint has (), this run asks for ('substeps=3',)"]
