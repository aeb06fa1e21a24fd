"""Checkpoints that hold only what a resume reads, and portable checkpoints.

Full checkpoints leave out the stores a phase boundary clears, and a run resumed from
one equals an uninterrupted run for every algorithm (the stores compared on their valid
slots: the empty slots of a cleared store hold whatever an earlier phase left there, or
zeros after a resume). Portable files: their size at GPU-scale shapes, refusals of
mismatched, truncated, corrupted and foreign files with nothing written, and (slow) a
run continued from one in a new process that learns the probe and whose counters and
CSV continue without gaps or duplicates.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import types

import jax
import numpy as np
import pytest

import envs_mjx
from pair_jax import algorithms, cli, config, presets
from pair_jax.blocks import sharding
from pair_jax.run.ckpt import store
from pair_jax.run import loop
from pair_jax.run.ckpt import compact, portable, restore
from pair_jax.run.build import make_trainer
from tests.probe_env import LineReach
from tests.test_offline import TINY_AWAC, TINY_DT
from tests.test_phase import assert_same_run_state, tiny_line

envs_mjx.registry.setdefault("line_reach", LineReach)
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _nbytes(tree) -> int:
    return sum(int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize
               for x in jax.tree_util.tree_leaves(tree))


# ------------------------------------------------------------ what is dead
@pytest.mark.parametrize("algo,dead", [
    ("ppo", ()),
    ("pair", ("failures.data", "failures.valid", "demos.data", "demos.valid")),
    ("gcsl_buffer", ("failures.data", "failures.valid")),  # keeps its dataset
    ("sil", ("failures.data", "failures.valid")),
])
def test_dead_fields_follow_keep_dataset(algo, dead):
    cfg = config.replace(presets.preset("push"), algo=algo)
    algo_ = None if algo == "ppo" else algorithms.plan(cfg).algo
    assert compact.dead_fields(types.SimpleNamespace(algo=algo_)) == dead


def test_full_checkpoint_leaves_out_the_stores(tmp_path):
    cfg = tiny_line(tmp_path, **{"run.total_env_steps": 1})
    trainer = make_trainer(cfg)
    abstract = trainer.program.abstract_state()
    stripped = compact.strip(trainer, abstract)
    assert _nbytes(stripped) == _nbytes(abstract) - _nbytes(abstract.demos.data) \
        - _nbytes(abstract.demos.valid) - _nbytes(abstract.failures.data) \
        - _nbytes(abstract.failures.valid)
    assert _nbytes(stripped.demos.added) == _nbytes(abstract.demos.added)  # counters kept
    assert stripped.assembler == abstract.assembler  # the episodes in progress, whole


# ------------------------------------------------- exact resume, every algorithm
FAST = ("gcsl_buffer", "phasic_awac")
ALGOS = [a if a in FAST else pytest.param(a, marks=pytest.mark.slow)
         for a in algorithms.ALGORITHMS if a not in ("pair", "ppo")]  # those: test_phase/train


@pytest.mark.parametrize("algo", ALGOS)
def test_resume_equals_uninterrupted_run_every_algo(tmp_path, algo):
    total = 1000
    tiny = TINY_AWAC if algo == "phasic_awac" else TINY_DT if algo == "phasic_dt" else {}
    cfg = tiny_line(tmp_path / "a", algo=algo, **{"run.total_env_steps": total, **tiny})
    trainer = make_trainer(cfg)  # one compile for the three runs
    full = loop.train(cfg, out=io.StringIO(), trainer=trainer)["state"]
    rows = (tmp_path / "a" / "tiny" / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) >= 4, rows  # at least 3 calls
    after_two = int(float(rows[2].split(",")[0]))
    part_cfg = config.replace(cfg, **{"run.runs_dir": str(tmp_path / "b")})
    loop.train(config.replace(part_cfg, **{"run.total_env_steps": after_two}),
                out=io.StringIO(), trainer=trainer)
    log = io.StringIO()
    resumed = loop.train(part_cfg, out=log, trainer=trainer)["state"]
    assert "resuming" in log.getvalue()
    assert_same_run_state(full, resumed, trainer)


# ------------------------------------------------------------ sizes (no GPU)
@pytest.fixture(scope="module")
def gpu_shapes():
    out = {}
    for env in ("antmaze", "stacking"):
        trainer = make_trainer(config.replace(presets.preset(env, "gpu"), algo="pair"))
        out[env] = (trainer, trainer.one_seed_abstract())
    return out


@pytest.mark.parametrize("env", ["antmaze", "stacking"])
def test_gpu_preset_sizes(gpu_shapes, env):
    trainer, abstract = gpu_shapes[env]
    portable_bytes = sum(_nbytes(x) for path, x in jax.tree_util.tree_leaves_with_path(abstract)
                         if not sharding.under(sharding.dotted(path), portable.NOT_PORTABLE))
    assert portable_bytes < 16e6, portable_bytes
    full, stripped = _nbytes(abstract), compact.strip(trainer, abstract)
    assert _nbytes(stripped.demos.data) == _nbytes(stripped.failures.data) == 0  # no stores
    physics = _nbytes(stripped.env_state.pipeline_state)
    assert physics < 0.05 * _nbytes(abstract.env_state.pipeline_state)
    # in memory: antmaze 8.3%, stacking 13.1% (push 11.8%) of the full state; orbax
    # compresses the arrays on disk (packing the episodes in progress bought 1% there)
    assert _nbytes(stripped) <= 0.14 * full
    print(f"{env}: full checkpoint {full / 1e6:.1f} MB before, {_nbytes(stripped) / 1e6:.1f} "
          f"MB now ({100 * _nbytes(stripped) / full:.1f}%: physics "
          f"{_nbytes(abstract.env_state.pipeline_state) / 1e6:.1f} -> {physics / 1e6:.1f} MB, "
          f"episodes in progress {_nbytes(stripped.assembler) / 1e6:.1f} MB); "
          f"portable {portable_bytes / 1e6:.2f} MB")


# ------------------------------------------------------------ refusals
@pytest.fixture(scope="module")
def ppo_file(tmp_path_factory):
    root = tmp_path_factory.mktemp("portable")
    cfg = probe_cfg(root / "runs")
    trainer = make_trainer(cfg)
    state = trainer.program.init()
    path = str(root / "x.pair")
    portable.export(path, state, cfg, {"calls": 0, "env_steps": 0, "seed_env_steps": [0]})
    return cfg, path, root


def probe_cfg(runs_dir, **changes):
    cfg = config.TrainConfig(
        env="line_reach",
        ppo=config.PPOConfig(num_envs=32, unroll_length=32, num_minibatches=4, num_epochs=4,
                             learning_rate=3e-3, intrinsic_alpha=0.5),
        network=config.NetworkConfig(policy_hidden=(32, 32), value_hidden=(32, 32)),
        run=config.RunConfig(name="probe", runs_dir=str(runs_dir), total_env_steps=40 * 1024,
                             iterations_per_call=8, eval_every=100, eval_episodes=256,
                             progress=False, checkpoint_every=1, keep_checkpoints=10),
    )
    return config.replace(cfg, **changes)


def _refused(cfg, path, match, root):
    run = root / "target" / "probe"
    run.mkdir(parents=True, exist_ok=True)
    (run / "metrics.csv").write_text("env_steps,iteration\n8,1\n")
    cfg = config.replace(cfg, **{"run.runs_dir": str(root / "target"), "run.resume_from": path})
    with pytest.raises(portable.PortableError, match=match):
        loop.train(cfg, out=io.StringIO())
    assert (run / "metrics.csv").read_text() == "env_steps,iteration\n8,1\n"  # untouched
    assert not (run / "config.json").exists()
    assert not (run / "checkpoints").exists() or not os.listdir(run / "checkpoints")


def test_mismatched_file_is_refused_listing_fields(ppo_file):
    cfg, path, root = ppo_file
    other = config.replace(cfg, **{"network.policy_hidden": (16,), "ppo.num_envs": 64})
    _refused(other, path, r"(?s)different config.*network.policy_hidden: file has \(32, 32\)"
             r".*ppo.num_envs: file has 32, this run asks for 64", root)


@pytest.mark.parametrize("damage,match", [
    (lambda b: b[:-100], "truncated"),
    (lambda b: b[:len(portable.MAGIC) + 20], "truncated"),
    (lambda b: b[:-10] + bytes(10), "corrupted"),
    (lambda b: b"PK\x03\x04" + b[4:], "not a pair-jax portable checkpoint"),
])
def test_damaged_or_foreign_file_is_refused(ppo_file, tmp_path, damage, match):
    cfg, path, root = ppo_file
    bad = tmp_path / "bad.pair"
    bad.write_bytes(damage(open(path, "rb").read()))
    with pytest.raises(portable.PortableError, match=match):
        portable.load(str(bad))
    _refused(cfg, str(bad), match, root)


@pytest.mark.parametrize("change,match", [
    (lambda s: s.replace(env_steps=np.zeros((3,), np.int32)),
     r"\.env_steps has shape \(3,\) int32, this run needs \(\) int32"),
    (lambda s: s.replace(iteration=np.zeros((), np.float32)),
     r"\.iteration has shape \(\) float32, this run needs \(\) int32"),
    (lambda s: s.replace(curriculum={"level": np.zeros((), np.int32)}),
     r"holds arrays this run lacks: \[\"\.curriculum\['level'\]\"\]"),
])
def test_file_of_other_arrays_is_refused_naming_them(ppo_file, tmp_path, change, match):
    """The config check passes (the same config), the arrays do not: the resume names the
    array and writes nothing."""
    cfg, _, root = ppo_file
    state = jax.device_get(make_trainer(cfg).program.init())
    bad = str(tmp_path / "other.pair")
    portable.export(bad, change(state), cfg, {"calls": 0, "env_steps": 0, "seed_env_steps": [0]})
    _refused(cfg, bad, match, root)


def test_unreadable_run_config_is_refused_naming_it(tmp_path):
    from pair_jax.run.ckpt import CheckpointError, load

    (tmp_path / "config.json").write_text('{"algo": "ppo", "ppo": {"num_envs": ')
    with pytest.raises(CheckpointError, match=r"config\.json is not a readable run config"):
        load.run_config(str(tmp_path))


# ------------------------------------------------------ continue elsewhere (slow)
DRIVER = """
import io, json, sys
import envs_mjx
from tests.probe_env import LineReach
envs_mjx.registry.setdefault("line_reach", LineReach)
from pair_jax import config
from pair_jax.run import loop
from pair_jax.run.build import make_trainer
cfg = config.TrainConfig.from_dict(json.loads(sys.argv[1]))
trainer = make_trainer(cfg)
loop.train(cfg, out=sys.stdout, trainer=trainer)
print("step programs", trainer.program.jit_step.jitted._cache_size())
"""


@pytest.mark.slow
def test_run_continues_from_a_portable_file_in_a_new_process(tmp_path, capsys):
    per_call = 8 * 32 * 32
    first = probe_cfg(tmp_path / "one", algo="ppo", **{"run.total_env_steps": 2 * per_call,
                                                        "run.export_every": 1})
    loop.train(first, out=io.StringIO())
    path = portable.run_file(first)
    assert os.path.getsize(path) < 1e6
    moved = str(tmp_path / "moved.pair")
    os.replace(path, moved)  # "another machine": only the file goes along
    second = probe_cfg(tmp_path / "two", algo="ppo", **{"run.resume_from": moved})
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    res = subprocess.run([sys.executable, "-c", DRIVER, json.dumps(second.to_dict())],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "resuming from" in res.stdout and "step programs 1" in res.stdout
    run = tmp_path / "two" / "probe"
    with open(run / "metrics.csv") as f:
        import csv

        rows = list(csv.DictReader(f))
    assert [int(r["env_steps"]) for r in rows] == [per_call * k for k in range(1, 6)]
    assert [int(r["iteration"]) for r in rows] == [8 * k for k in range(1, 6)]
    assert [r["resumed_from"] for r in rows] == ["", "", "moved.pair", "moved.pair",
                                                 "moved.pair"]
    assert sorted(os.listdir(run / "checkpoints"), key=int) == ["3", "4", "5"]  # calls go on
    # learns as the uninterrupted run of test_train.test_ppo_learns_line_reach must
    trainer = make_trainer(second)
    ckpt = store.Checkpointer(str(run / "checkpoints"), 10)
    ts, meta = restore(ckpt, 5, trainer, second)
    ckpt.close()
    after = float(trainer.evaluate(ts.params, jax.random.PRNGKey(1))["success"])
    far = float(trainer.evaluate(ts.params, jax.random.PRNGKey(1), task="far")["success"])
    assert after > 0.9 and far == 1.0, (after, far)
    # `pair-jax export` of the run directory: the counters go on
    assert cli.main(["export", str(run), "-o", str(tmp_path / "again.pair")]) == 0
    header, _ = portable.load(str(tmp_path / "again.pair"))
    assert header["counters"]["calls"] == 5 and header["counters"]["env_steps"] == 5 * per_call
    # evaluate accepts the file as well as a run directory
    assert cli.main(["evaluate", moved, "--episodes", "16"]) == 0
    assert f"at {2 * per_call:,} env steps" in capsys.readouterr().out
