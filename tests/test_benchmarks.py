"""CPU smoke runs of the scripts under ``benchmarks/``: each at tiny sizes, writing its
JSON into a temporary directory (``--out``), never into ``benchmarks/results/``.

Fast: ``throughput.py`` and ``scaling.py`` in this process (``--in-process``) on a preset
of the pure-JAX probe env ``line_reach``, which plumbs every part of the scripts
(config, trainer, timing, JSON) without MJX compiles. Slow: every script as a user runs
it, in a subprocess (its own workers included), on its real env at tiny sizes.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

import envs_mjx
from pair_jax import config, presets
from tests.probe_env import LineReach

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
envs_mjx.registry.setdefault("line_reach", LineReach)

THROUGHPUT_ROW = {"env", "num_envs", "unroll_length", "physics_steps_per_s", "e2e_steps_per_s",
                  "e2e_compile_s", "e2e_over_physics", "peak_gpu_bytes", "network"}
SCALING_ROW = {"env", "algo", "devices", "num_envs", "steps_per_s", "steps_per_s_per_device",
               "compile_s", "speedup", "scaling_efficiency"}
RECORD = {"benchmark", "date", "device", "versions", "rows"}


def _line_preset(scale: str) -> config.TrainConfig:
    return config.TrainConfig(
        env="line_reach", network=config.NetworkConfig(policy_hidden=(8,), value_hidden=(8,)),
        ppo=config.PPOConfig(num_envs=4, unroll_length=4, num_minibatches=2, num_epochs=1),
        pair=config.PAIRConfig(online_steps=16,
                               stores=config.StoreConfig(demo_capacity=8, failure_capacity=4),
                               reduction=config.ReductionConfig(
                                   cem=config.CEMConfig(population=8), chunk=4)))


presets.PRESETS["line_reach"] = _line_preset


def _records(out_dir) -> list[dict]:
    files = sorted(os.listdir(out_dir))
    assert files, f"nothing written to {out_dir}"
    return [json.load(open(os.path.join(out_dir, f))) for f in files]


def _check(record: dict, row_keys: set[str], rows: int = 1) -> None:
    assert RECORD <= set(record), set(record) ^ RECORD
    assert len(record["rows"]) == rows
    for row in record["rows"]:
        assert row_keys <= set(row), row_keys - set(row)


def test_throughput_script_in_process(tmp_path):
    import throughput

    argv = ["--env", "line_reach", "--num-envs", "4", "--unroll", "4", "--iterations", "1",
            "--minibatches", "2", "--epochs", "1", "--physics-steps", "2", "--repeats", "1",
            "--in-process", "--out", str(tmp_path)]
    assert throughput.main(argv) == 0
    (record,) = _records(tmp_path)
    assert record["benchmark"] == "throughput"
    _check(record, THROUGHPUT_ROW)
    assert record["rows"][0]["batch"] == 16 and record["rows"][0]["e2e_steps_per_s"] > 0


@pytest.mark.parametrize("algo", ["ppo", pytest.param("pair", marks=pytest.mark.slow)])
def test_scaling_script_in_process(tmp_path, algo):
    import scaling

    argv = ["--env", "line_reach", "--algo", algo, "--devices", "1", "--envs-per-device", "4",
            "--repeats", "1", "--in-process", "--out", str(tmp_path)]
    assert scaling.main(argv) == 0
    (record,) = _records(tmp_path)
    _check(record, SCALING_ROW)
    assert record["rows"][0]["scaling_efficiency"] == 1.0


def _run(script: str, *args: str, timeout: int = 1800) -> None:
    env = {**os.environ, "PYTHONPATH": ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""),
           "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", script), *args],
                          capture_output=True, text=True, env=env, timeout=timeout, check=False)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]


@pytest.mark.slow
def test_throughput_script_on_push(tmp_path):
    _run("throughput.py", "--env", "push", "--scale", "cpu", "--num-envs", "4", "--unroll", "4",
         "--iterations", "1", "--minibatches", "2", "--epochs", "1", "--physics-steps", "2",
         "--repeats", "1", "--out", str(tmp_path))
    (record,) = _records(tmp_path)
    _check(record, THROUGHPUT_ROW)


@pytest.mark.slow
def test_stacking_physics_script(tmp_path):
    _run("stacking_physics.py", "--point", "n_cubes=1", "--num-envs", "2", "--steps", "2",
         "--repeats", "1", "--out", str(tmp_path))
    (record,) = _records(tmp_path)
    _check(record, {"point", "num_envs", "n_cubes", "variant", "control_steps_per_s",
                    "compile_s", "finite", "peak_gpu_bytes"})
    assert record["rows"][0]["finite"]


@pytest.mark.slow
def test_scaling_script_on_push(tmp_path):
    _run("scaling.py", "--env", "push", "--scale", "cpu", "--devices", "1",
         "--envs-per-device", "4", "--unroll", "4", "--iterations", "1", "--minibatches", "2",
         "--repeats", "1", "--out", str(tmp_path))
    (record,) = _records(tmp_path)
    _check(record, SCALING_ROW)


@pytest.mark.slow
def test_brax_ppo_script_on_push(tmp_path):
    _run("brax_ppo.py", "--env", "push", "--num-envs", "8", "--unroll", "4", "--iterations", "1",
         "--minibatches", "2", "--epochs", "1", "--hidden", "8", "--out", str(tmp_path))
    (record,) = _records(tmp_path)
    assert {"benchmark", "device", "env", "ours_steps_per_s", "brax_steps_per_s",
            "ours_over_brax"} <= set(record)


@pytest.mark.slow
def test_rest_check_agreement_script(capsys):
    """The two rest checks compared on a tiny batch (4 cubes, the towers' least): one JSON
    object whose counts add up in every group."""
    import rest_check_agreement

    assert rest_check_agreement.main(["--batch", "4", "--chunks", "1", "--horizon", "2",
                                      "--n-cubes", "4"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["batch"] == 4 and result["control_steps"] == 2
    for name in (*rest_check_agreement.GROUPS, "all"):
        for part in ("target", "target_decisive", "every_cube"):
            c = result[name][part]
            assert 0 <= c["vel_rest_sim_not"] + c["sim_rest_vel_not"] + c["both_rest"] <= c["states"]
    # one env of each group, two control steps: the target cube is compared at each step
    assert result["all"]["target"]["states"] == 4 * 2
    assert sum(result[g]["target"]["states"] for g in rest_check_agreement.GROUPS) == 8
