"""The speed benchmarks of issue 16 (benchmarks/speed.py, phase_split.py, brax_ppo.py)
and the config options of their levers, at tiny sizes on the CPU.

The benchmark modes run on the chain env (tests/chain_env.py, registered with a tiny
preset for this module) so that nothing compiles MJX; what they measure is not
checked (no timed tests), only that each mode writes its record with the keys the
README's tables read. The levers' options are checked for what they change.
"""

from __future__ import annotations

import glob
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx
from pair_jax.blocks import augment
from pair_jax import config, presets
from pair_jax.blocks import ppo
from pair_jax.config import BCConfig, CEMConfig, NetworkConfig, PAIRConfig, PPOConfig, ReductionConfig, RunConfig, StoreConfig, TrainConfig
from pair_jax.hyper import PPOHyper
from pair_jax.nets.networks import make_networks
from tests.chain_env import ChainEnv

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from benchmarks import bc_loop, phase_split, speed, throughput  # noqa: E402
from tests import one_lane


class ShortChain(ChainEnv):
    """Episodes of 6 steps, so that a phase of 2 x 4 steps ends (and fails) some."""

    def __init__(self):
        super().__init__(size=8, episode_length=6)


def _chain_preset(scale: str) -> TrainConfig:
    ppo_cfg = PPOConfig(num_envs=8, unroll_length=4, num_minibatches=2, num_epochs=1,
                        intrinsic_alpha=0.5)
    pair = PAIRConfig(online_steps=2 * 32,
                      stores=StoreConfig(demo_capacity=16, failure_capacity=8),
                      reduction=ReductionConfig(chunk=4, cem=CEMConfig(population=8)),
                      bc=BCConfig(epochs=1, batch_size=8))
    net = NetworkConfig(policy_hidden=(16,), value_hidden=(16,))
    return TrainConfig(env="chain", ppo=ppo_cfg, network=net, pair=pair,
                       run=RunConfig(iterations_per_call=2, progress=False))


@pytest.fixture(scope="module", autouse=True)
def chain_registered():
    envs_mjx.registry["chain"] = ShortChain
    presets.PRESETS["chain"] = _chain_preset
    yield
    del envs_mjx.registry["chain"]
    presets.PRESETS.pop("chain", None)


def _argv(tmp_path, *extra: str) -> list[str]:
    return ["--env", "chain", "--scale", "cpu", "--num-envs", "8", "--unroll", "4",
            "--minibatches", "2", "--epochs", "1", "--iterations", "2", "--repeats", "1",
            "--in-process", "--out", str(tmp_path), *extra]


def _args(tmp_path, *extra: str):
    return throughput.build_parser().parse_args(_argv(tmp_path, *extra))


def _record(tmp_path, stem: str) -> dict:
    (path,) = glob.glob(os.path.join(str(tmp_path), f"{stem}-*.json"))
    with open(path) as f:
        return json.load(f)


# ------------------------------------------------------------------ the modes
@pytest.mark.slow  # ~35-120 s on a busy 2-core CPU
def test_breakdown_writes_every_part(tmp_path):
    prof = str(tmp_path / "prof")
    assert throughput.main(_argv(tmp_path, "--breakdown", "--profile-dir", prof)) == 0
    rec = _record(tmp_path, "breakdown-chain")
    assert rec["benchmark"] == "throughput_breakdown"
    (row,) = rec["rows"]
    assert set(row["parts"]) == {"rollout", "physics", "gae", "update", "iteration"}
    for part in row["parts"].values():
        assert part["seconds"] > 0 and part["compile_s"] > 0 and part["steps_per_s"] > 0
    shares = [row["parts"][k]["share"] for k in ("rollout", "gae", "update")]
    assert sum(shares) == pytest.approx(1.0)
    assert row["adam_steps"] == 2 and row["batch"] == 32 and row["minibatch"] == 16
    assert row["profile"]["dir"] == prof and row["profile"]["bytes"] > 0
    assert any(p["top"] for p in row["profile"]["processes"].values())
    assert not glob.glob(os.path.join(ROOT, "benchmarks", "results", "breakdown-chain-*"))


@pytest.mark.slow  # ~60-160 s on a busy 2-core CPU
def test_levers_record(tmp_path):
    assert speed.main(_args(tmp_path, "--levers", "unroll64", "donate")) == 0
    rec = _record(tmp_path, "levers-chain")
    assert [r["lever"] for r in rec["rows"]] == ["default", "unroll64", "donate"]
    for r in rec["rows"]:
        assert r["steps_per_s"] > 0 and r["compile_s"] > 0 and "peak_gpu_bytes" in r
    assert rec["rows"][0]["over_default"] == 1.0
    by = {r["lever"]: r for r in rec["rows"]}
    # unroll 64: the same Adam steps (epochs x minibatches), so minibatches 64 / 4 = 16x
    # bigger, and the same samples per call (2 x 4 // 64 -> at least one iteration)
    assert by["unroll64"]["unroll_length"] == 64 and by["unroll64"]["num_minibatches"] == 2
    assert by["unroll64"]["minibatch"] == 16 * by["default"]["minibatch"]
    assert by["unroll64"]["iterations_per_call"] == 1


@pytest.mark.slow
def test_levers_write_one_row_each(tmp_path):
    levers = ["bf16", "flatten_adam", "fuse_policy_value", "minibatch_gather", "code_levers"]
    assert speed.main(_args(tmp_path, "--levers", *levers)) == 0
    rec = _record(tmp_path, "levers-chain")
    assert [r["lever"] for r in rec["rows"]] == ["default", *levers]
    for r in rec["rows"]:
        assert r["steps_per_s"] > 0 and r["compile_s"] > 0 and "peak_gpu_bytes" in r
        assert r["over_default"] > 0


@pytest.mark.parametrize("mode", ["levers", "seeds"])
def test_a_part_cut_short_keeps_its_finished_points(tmp_path, monkeypatch, mode):
    """The GPU script kills a part at its timeout: the record on disk must already hold
    every point measured before the kill (the H100 run of 2026-12-17 lost 9 levers)."""
    calls = []

    def fake_measure(args, spec, label, xla_flags=""):
        if len(calls) == 2:
            raise KeyboardInterrupt("killed by the part's timeout")
        calls.append(label)
        return {"lever": spec.get("lever"), "num_seeds": spec.get("num_seeds", 1),
                "steps_per_s": 10.0 * len(calls), "steps_per_s_per_seed": 10.0,
                "compile_s": 1.0, "peak_gpu_bytes": None}

    monkeypatch.setattr(speed, "_measure", fake_measure)
    flags = ("--levers", "bf16", "donate") if mode == "levers" else ("--seeds", "1", "2", "4")
    with pytest.raises(KeyboardInterrupt):
        speed.main(_args(tmp_path, *flags))
    rec = _record(tmp_path, f"{mode}-chain")
    assert len(rec["rows"]) == 2
    if mode == "levers":
        assert [r["lever"] for r in rec["rows"]] == ["default", "bf16"]
        assert rec["rows"][1]["over_default"] == 2.0


def test_unknown_lever_is_one_clear_error(tmp_path, capsys):
    assert speed.main(_args(tmp_path, "--levers", "warp_drive")) == 2
    assert "--levers: unknown ['warp_drive']" in capsys.readouterr().err


@pytest.mark.slow  # ~60-160 s on a busy 2-core CPU
def test_seeds_rows(tmp_path):
    assert speed.main(_args(tmp_path, "--seeds", "1", "2")) == 0
    rec = _record(tmp_path, "seeds-chain")
    assert [r["num_seeds"] for r in rec["rows"]] == [1, 2]
    assert rec["num_envs_per_seed"] == 8
    for r in rec["rows"]:
        assert r["steps_per_s"] == pytest.approx(r["num_seeds"] * r["steps_per_s_per_seed"])
    assert rec["rows"][0]["over_one_seed"] == pytest.approx(1.0)


@pytest.mark.slow  # ~60-160 s on a busy 2-core CPU
def test_phase_split_parts_and_ratio(tmp_path):
    assert phase_split.main(["--env", "chain", "--scale", "cpu", "--repeats", "1",
                             "--out", str(tmp_path)]) == 0
    rec = _record(tmp_path, "phase-split-chain")
    (row,) = rec["rows"]
    assert set(row["parts"]) == set(phase_split.PARTS)
    assert sum(p["share"] for p in row["parts"].values()) == pytest.approx(1.0)
    assert row["online_iterations"] == 2 and row["parts"]["online"]["env_steps"] == 64
    assert row["cem_share"] == row["parts"]["cem_search"]["share"]
    assert row["phase_samples_per_s"] > 0 and row["ppo_samples_per_s"] > 0
    assert row["phase_over_ppo"] == pytest.approx(
        row["phase_samples_per_s"] / row["ppo_samples_per_s"])
    assert row["phase_env_steps"] == 64 + row["reduction_env_steps"]
    assert row["failures"] > 0 and row["reduction_env_steps"] > 0  # reduction really ran


@pytest.mark.slow  # ~60-160 s on a busy 2-core CPU
def test_phase_split_without_reduction(tmp_path):
    assert phase_split.main(["--env", "chain", "--scale", "cpu", "--no-reduction",
                             "--repeats", "1", "--out", str(tmp_path)]) == 0
    (row,) = _record(tmp_path, "phase-split-chain")["rows"]
    assert "cem_search" not in row["parts"] and row["cem_share"] == 0.0
    assert row["reduction_env_steps"] == 0


@pytest.mark.slow  # ~60-160 s on a busy 2-core CPU
def test_phase_split_from_a_portable_file(tmp_path, capsys):
    """``--from`` starts the phase from a run's portable file: its config, its networks
    (not a fresh init's); a file of several lanes is refused in one line."""
    from pair_jax.run import ckpt
    from pair_jax.run.build import make_trainer

    cfg = phase_split.phase_config("chain", "cpu")
    state = make_trainer(cfg).program.init()
    state = state.replace(params=jax.tree.map(lambda x: x + 0.5, state.params))
    path = str(tmp_path / "run.pair")
    ckpt.export(path, state, cfg, {"calls": 3, "env_steps": 192, "seed_env_steps": [192]})
    got, start = phase_split.from_portable(path)
    assert got.to_dict() == cfg.to_dict()
    jax.tree.map(np.testing.assert_array_equal, start.params, state.params)
    assert phase_split.main(["--from", path, "--repeats", "0", "--no-whole-phase",
                             "--out", str(tmp_path)]) == 0
    (row,) = _record(tmp_path, "phase-split-chain")["rows"]
    assert row["from"] == path and row["online_iterations"] == 2
    # QUEUE.md's command: the file's config with a resumable field changed
    assert phase_split.main(["--from", path, "--repeats", "0", "--no-whole-phase", "--set",
                             "pair.bc.unroll=2", "--out", str(tmp_path / "unroll2")]) == 0
    assert _record(tmp_path / "unroll2", "phase-split-chain")["overrides"] == ["pair.bc.unroll=2"]
    two = config.replace(cfg, **{"run.num_seeds": 2})
    ckpt.export(path, make_trainer(two).program.init(), two, {"calls": 0, "env_steps": 0})
    capsys.readouterr()
    assert phase_split.main(["--from", path, "--out", ""]) == 2
    err = capsys.readouterr().err
    assert "--from" in err and "several lanes" in err and len(err.strip().splitlines()) == 1


def test_bc_loop_times_the_offline_step_on_the_transitions_asked_for(tmp_path, capsys):
    """``bc_loop.py``: the store holds exactly ``--transitions`` valid steps (capped at its
    size), each unroll takes ceil(transitions / batch) steps of one epoch, and the record
    carries a row per point; an unroll below 1 is refused in one line."""
    from pair_jax.blocks.episodes import store_valid_steps
    from pair_jax.run.build import make_trainer

    trainer = make_trainer(phase_split.phase_config("chain", "cpu"))
    demos = trainer.init(jax.random.PRNGKey(0), trainer.hp, warm=False).demos
    for want in (37, 10_000):
        got = bc_loop.filled_demos(demos, want, jax.random.PRNGKey(1))
        assert int(jnp.sum(store_valid_steps(got))) == min(want, demos.data.mask.size)
        assert bool(jnp.all(got.valid == (got.data.length > 0)))
    assert bc_loop.main(["--env", "chain", "--scale", "cpu", "--transitions", "37",
                         "--unroll", "1", "3", "--flags", "", "--repeats", "1",
                         "--in-process", "--out", str(tmp_path)]) == 0
    rows = _record(tmp_path, "bc-loop-chain")["rows"]
    assert [r["unroll"] for r in rows] == [1, 3]
    assert all(r["steps"] == -(-37 // 8) and r["transitions"] == 37 for r in rows)
    # times are recorded, not judged (a tiny chain's 5 steps can time as fast as its 1)
    assert all(r["us_per_step"] >= 0 and r["fixed_seconds"] >= 0 and r["compile_s"] > 0
               for r in rows)
    capsys.readouterr()
    assert bc_loop.main(["--unroll", "0", "--out", ""]) == 2
    err = capsys.readouterr().err
    assert "--unroll" in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow  # two worker processes of PointMaze's CPU preset, ~40 s
def test_bc_loop_runs_each_flag_set_in_its_own_worker(tmp_path):
    assert bc_loop.main(["--env", "pointmaze", "--scale", "cpu", "--transitions", "640",
                         "--unroll", "2", "--flags", ";--xla_cpu_enable_fast_math=false",
                         "--repeats", "1", "--out", str(tmp_path)]) == 0
    rows = _record(tmp_path, "bc-loop-pointmaze")["rows"]
    assert [r["xla_flags"].endswith("--xla_cpu_enable_fast_math=false") for r in rows] == [
        False, True]
    assert [r["steps"] for r in rows] == [10, 10]


def _exact_value(obs):
    """A value of the chain that float rounding cannot change: ``1 - |g - s| / 16`` on the
    integer positions (dyadic, exact in float32, and so are their products and minima)."""
    return 1.0 - jnp.abs(jnp.round(obs[..., -1]) - jnp.round(obs[..., 0])) / 16.0


@pytest.mark.slow  # over a minute on 2 cores: make test-all runs it
def test_search_and_execute_match_reduce_failures(monkeypatch):
    """The split's search + execution are the phase's reduction cut in two: same keys,
    same sub-goal scores, successes and env steps.

    The two sides are different XLA programs, so their floats may differ in the last bits;
    equal integers are asserted only where no float decides them: the policy is scripted
    (steps toward the goal in the observation, 2 cells at most: integer arithmetic) and
    the value exact (``_exact_value``), so every score is exact and every sub-goal is a
    rounded CEM candidate (the two programs' candidates may differ by rounding, and pick
    another sub-goal only where one lies within that rounding of a half-integer)."""
    from pair_jax.run.build import make_trainer
    from tests.chain_env import toward_goal_act

    cfg = phase_split.phase_config("chain", "cpu")
    trainer = make_trainer(cfg)
    ps = one_lane.start(trainer, 0)
    ps, _ = one_lane.step(trainer, ps)  # a phase: the failure buffer is filled
    valid = np.asarray(augment.reducible(trainer.env, ps.failures, 1))
    assert valid.sum() > 0
    act = toward_goal_act(reach=2)
    monkeypatch.setattr(type(trainer), "act_fn", lambda self, params: act)
    monkeypatch.setattr(type(trainer), "value_fn", lambda self, params: _exact_value)
    key = jax.random.PRNGKey(3)
    res, scores = augment.reduce_failures(trainer.env, act, _exact_value, ps.failures, key,
                                          cfg.pair.reduction, trainer.hp)
    subgoals, my_scores = phase_split.search_all(trainer, ps, key)
    out = phase_split.execute_all(trainer, ps, subgoals, key)
    assert subgoals.shape == (8, 1)
    np.testing.assert_array_equal(my_scores, scores)  # exact: dyadic values
    np.testing.assert_array_equal(out.env_steps, res.env_steps)
    np.testing.assert_array_equal(out.success, res.success)
    np.testing.assert_array_equal(np.asarray(out.env_steps)[~valid], 0)
    assert np.all(np.asarray(out.env_steps)[valid] >= 1)
    # the scripted policy solves short tasks only: reduction decides some
    assert 0 < int(np.asarray(res.success)[valid].sum())


# ------------------------------------------------------------- the lever options
def _obs(n=32, size=6, seed=0):
    return jax.random.normal(jax.random.PRNGKey(seed), (n, size))


@pytest.mark.parametrize("bins", [None, 5])
def test_bf16_compute_close_to_f32_and_params_stay_f32(bins):
    f32 = make_networks(NetworkConfig(policy_hidden=(64, 32), value_hidden=(64, 32)), 3, bins)
    bf16 = make_networks(NetworkConfig(policy_hidden=(64, 32), value_hidden=(64, 32),
                                       compute_dtype="bfloat16"), 3, bins)
    params = f32.init(jax.random.PRNGKey(0), 6)
    params_bf = bf16.init(jax.random.PRNGKey(0), 6)
    for a, b in zip(jax.tree.leaves(ppo.trainable(params)),
                    jax.tree.leaves(ppo.trainable(params_bf)), strict=True):
        assert b.dtype == jnp.float32
        np.testing.assert_array_equal(a, b)  # same init: only the compute differs
    obs = _obs()
    v32, v16 = f32.values(params, obs), bf16.values(params, obs)
    assert v16[0].dtype == jnp.float32
    np.testing.assert_allclose(v16[0], v32[0], atol=0.05, rtol=0.05)
    out32 = jax.tree.leaves(f32.policy_out(params, obs))[0]
    out16 = jax.tree.leaves(bf16.policy_out(params, obs))[0]
    assert out16.dtype == jnp.float32
    np.testing.assert_allclose(out16, out32, atol=0.02)
    assert not np.array_equal(np.asarray(v16[0]), np.asarray(v32[0]))  # really bf16
    # the gradients (and so Adam's state) are float32
    rest = {"obs_stats": params["obs_stats"]}
    grads = jax.grad(lambda p: bf16.values({**p, **rest}, obs)[0].sum())(ppo.trainable(params))
    assert {g.dtype for g in jax.tree.leaves(grads["value"])} == {jnp.dtype(jnp.float32)}


def test_bad_compute_dtype_is_one_clear_error():
    cfg = config.replace(presets.preset("push", "cpu"), **{"network.compute_dtype": "float16"})
    with pytest.raises(config.ConfigError, match="network.compute_dtype"):
        cfg.validate()
    cfg = config.replace(presets.preset("push", "cpu"), **{"ppo.minibatch_gather": "batch"})
    with pytest.raises(config.ConfigError, match="ppo.minibatch_gather"):
        cfg.validate()


@pytest.mark.parametrize("bins", [None, 5])
def test_fused_policy_value_matches_two_calls(bins):
    nets = make_networks(NetworkConfig(policy_hidden=(24, 16), value_hidden=(24, 16)), 3, bins)
    params = nets.init(jax.random.PRNGKey(1), 6)
    obs = _obs()
    out, (vt, vs) = nets.policy_and_values(params, obs)
    ref_out = nets.policy_out(params, obs)
    ref_vt, ref_vs = nets.values(params, obs)
    for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(ref_out), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(vt, ref_vt, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(vs, ref_vs, rtol=1e-5, atol=1e-6)


def _update_setup(bins=5, **ppo_changes):
    nets = make_networks(NetworkConfig(policy_hidden=(16,), value_hidden=(16,)), 2, bins)
    params = nets.init(jax.random.PRNGKey(0), 4)
    n = 32
    k = jax.random.split(jax.random.PRNGKey(1), 6)
    batch = ppo.Batch(
        obs=jax.random.normal(k[0], (n, 4)),
        action=jax.random.randint(k[1], (n, 2), 0, bins),
        log_prob=-jnp.abs(jax.random.normal(k[2], (n,))) - 1.0,
        advantage=jax.random.normal(k[3], (n,)),
        return_total=jax.random.normal(k[4], (n,)),
        return_sparse=jax.random.uniform(k[5], (n,)),
        value_total=jnp.zeros((n,)), value_sparse=jnp.zeros((n,)),
    )
    cfg = PPOConfig(num_minibatches=4, num_epochs=2, **ppo_changes)
    opt = ppo.make_optimizer(cfg, PPOHyper.of(cfg))
    return nets, params, batch, cfg, opt


def _run_update(**ppo_changes):
    nets, params, batch, cfg, opt = _update_setup(**ppo_changes)
    opt_state = opt.init(ppo.trainable(params))
    return ppo.update(params, opt_state, batch, jax.random.PRNGKey(2), nets, opt, cfg,
                      PPOHyper.of(cfg))


def _assert_trees_close(a, b, **tol):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(x, y, **tol)


def test_flatten_adam_same_update():
    p_ref, _, m_ref = _run_update()
    p_flat, s_flat, m_flat = _run_update(flatten_adam=True)
    _assert_trees_close(p_flat, p_ref, rtol=1e-5, atol=1e-6)
    _assert_trees_close(m_flat, m_ref, rtol=1e-4, atol=1e-6)
    # the optimiser state really is one vector per moment
    leaves = [x for x in jax.tree.leaves(s_flat) if x.ndim == 1]
    total = sum(x.size for x in jax.tree.leaves(ppo.trainable(p_ref)))
    assert any(x.size == total for x in leaves)


def test_minibatch_gather_same_update():
    """Gathering each minibatch in its step visits the same minibatches in the same
    order as gathering the shuffled batch once per epoch."""
    p_ref, _, m_ref = _run_update()
    p_mb, _, m_mb = _run_update(minibatch_gather="minibatch")
    _assert_trees_close(p_mb, p_ref, rtol=1e-5, atol=1e-6)
    _assert_trees_close(m_mb, m_ref, rtol=1e-5, atol=1e-6)
    # and both differ from no update at all (the check can fail)
    _, params, *_ = _update_setup()
    assert not np.allclose(p_ref["value"]["params"]["Dense_0"]["kernel"],
                           params["value"]["params"]["Dense_0"]["kernel"])


def test_fused_loss_same_update():
    p_ref, _, m_ref = _run_update()
    p_fused, _, m_fused = _run_update(fuse_policy_value=True)
    _assert_trees_close(p_fused, p_ref, rtol=1e-4, atol=1e-6)
    _assert_trees_close(m_fused, m_ref, rtol=1e-4, atol=1e-6)


# ------------------------------------------------------------ brax side by side
@pytest.mark.slow
def test_brax_side_by_side_record(tmp_path):
    from benchmarks import brax_ppo

    assert brax_ppo.main(["--env", "chain", "--scale", "cpu", "--num-envs", "8", "--unroll", "4",
                          "--minibatches", "2", "--epochs", "1", "--hidden", "16",
                          "--iterations", "3", "--out", str(tmp_path)]) == 0
    rec = _record(tmp_path, "brax-ppo-chain")
    assert rec["ours_steps_per_s"] > 0 and rec["brax_steps_per_s"] > 0
    assert rec["ours_over_brax"] == pytest.approx(rec["ours_steps_per_s"] / rec["brax_steps_per_s"])
    assert [r["trainer"] for r in rec["rows"]] == ["ours", "brax"]
    assert rec["rows"][1]["epochs"] == 3


# ------------------------------------------------------------------ the GPU script
def test_gpu_script_commands_parse(tmp_path):
    """Every command of benchmarks/gpu_speed.sh (DRY_RUN) is accepted by its parser, and
    every lever it names exists."""
    import shlex
    import subprocess

    from benchmarks import brax_ppo

    env = {**os.environ, "DRY_RUN": "1", "OUT": str(tmp_path), "PYTHON": "python3"}
    subprocess.run(["bash", os.path.join(ROOT, "benchmarks", "gpu_speed.sh")], env=env,
                   check=True, capture_output=True)
    with open(tmp_path / "log.txt") as f:
        commands = [shlex.split(ln[4:]) for ln in f if ln.startswith("CMD ")]
    parsers = {"throughput.py": throughput.build_parser(), "phase_split.py":
               phase_split.build_parser(), "brax_ppo.py": brax_ppo.build_parser()}
    seen = set()
    for cmd in commands:
        script = os.path.basename(cmd[1])
        args = parsers[script].parse_args(cmd[2:])
        assert args.out == str(tmp_path)
        if script == "throughput.py" and args.levers is not None:
            assert set(args.levers) <= set(speed.LEVERS)
        seen.add(script)
    assert len(commands) == 8 and seen == set(parsers)


def test_measuring_parent_takes_no_gpu_memory_from_its_workers(monkeypatch, tmp_path):
    """On a GPU the parent of the measuring workers checks configs (the memory estimate
    asks the device) and names the device: with the card preallocated by it, a worker
    failed to create its cuSolver handle (H100, 2026-12-15). The parent preallocates
    nothing; a worker gets the caller's own setting back."""
    from benchmarks import throughput, workers

    monkeypatch.delenv("XLA_PYTHON_CLIENT_PREALLOCATE", raising=False)
    monkeypatch.setattr(workers, "WORKER_PREALLOCATE", None)
    throughput.parent_process()
    import os

    assert os.environ["XLA_PYTHON_CLIENT_PREALLOCATE"] == "false"
    env = throughput.worker_env("--xla_foo=1")
    assert "XLA_PYTHON_CLIENT_PREALLOCATE" not in env
    assert env["XLA_FLAGS"].endswith("--xla_foo=1")
    monkeypatch.setattr(workers, "WORKER_PREALLOCATE", "true")  # the user's own choice
    assert throughput.worker_env()["XLA_PYTHON_CLIENT_PREALLOCATE"] == "true"
    probe = tmp_path / "probe.py"
    probe.write_text("import json, os\n"
                     "print('RESULT ' + json.dumps(os.environ.get('XLA_PYTHON_CLIENT_PREALLOCATE')))\n")
    assert throughput.run_worker(str(probe), [], "env probe") == "true"


@pytest.mark.slow  # two worker processes, ~60-120 s on a busy 2-core CPU
def test_sweep_rows(tmp_path):
    """The GPU queue's sweep part (issue 29): K seeds alone, then with two variants."""
    assert speed.main(_args(tmp_path, "--seeds", "1", "--sweep", "ppo.intrinsic-alpha=0,0.5")) == 0
    rec = _record(tmp_path, "seeds-chain")
    alone, swept = rec["rows"]
    assert (alone["lanes"], alone["variants"], alone["sweep"]) == (1, 1, [])
    assert (swept["lanes"], swept["variants"]) == (2, 2)
    assert swept["sweep"] == ["ppo.intrinsic-alpha=0,0.5"]
    assert swept["over_no_sweep"] == pytest.approx(
        swept["seconds_per_call"] / alone["seconds_per_call"])
