"""The stacking physics benchmark and its acceptance checks on the CPU: the checks'
metrics on hand-made rollouts; every lever is a valid config; ``gpu_stacking.sh``
parses and its dry run names the commands it would run; (slow) the worker path at tiny
sizes (2 cubes, 2 envs, 2 steps): timing, breakdown and checks fill the row, and a
broken setting is reported as failing."""

from __future__ import annotations

import os
import shlex
import subprocess
import sys

from types import SimpleNamespace

import numpy as np
import pytest

from envs_mjx.stacking import CUBE_DIM, HALF, ROBOT_DIM, Stacking, checks, tower_height

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import stacking_physics as sp  # noqa: E402

#: fingers that cannot squeeze and contacts softer than a sponge (1 s time constant):
#: nothing can be picked, and a tower sinks into itself and the table
BROKEN = {"n_cubes": 2, "finger_force": 0.0, "solref_timeconst": 1.0}


def test_levers_are_valid_configs():
    """Every LEVERS entry (and the combination of all) builds a 6-cube scene: a typo in
    a field name or value fails here, not on the GPU."""
    for name, overrides in sp.LEVERS.items():
        env = Stacking(n_cubes=6, **overrides)
        for key, value in overrides.items():
            assert getattr(env.config, key) == value, name
    assert sp.combine(["16ms x 5 substeps", "palm_condim=1 (own group)"]) == {
        "timestep": 0.016, "substeps": 5, "palm_condim": 1}
    with pytest.raises(SystemExit, match="unknown lever"):
        sp.combine(["warp speed"])


def _outputs(env, steps: int, batch: int) -> dict:
    """Rollout outputs of ``batch`` envs holding a 2-cube tower at (0.45, 0) perfectly still."""
    obs = np.zeros((steps, batch, env.observation_size), np.float32)
    for i in range(env.n_cubes):
        at = ROBOT_DIM + CUBE_DIM * i
        obs[..., at : at + 3] = [0.45, 0.0, float(tower_height(i))]
    zeros = np.zeros((steps, batch), np.float32)
    return {"obs": obs, "success": zeros.copy(), "pen_cubes": zeros.copy()}


def test_metrics_judge_hand_made_rollouts():
    """The metrics on hand-made outputs: a still tower passes; one whose top cube creeps
    2 mm after settling, or turns NaN, fails; a pick-and-place that succeeds too early,
    or leaves the base moved, fails; the bounds are the tests'."""
    env = Stacking(n_cubes=2)  # 80 ms control: settle 7 steps, then 125 steps (10 s)
    out = _outputs(env, 140, 2)
    top = ROBOT_DIM + CUBE_DIM + 2  # cube 1's z
    out["obs"][7:, 1, top] += np.linspace(0.0, 0.002, 133)
    np.testing.assert_allclose(checks.tower_drift(env, out["obs"]), [0.0, 0.002 * 125 / 132],
                               atol=1e-6)
    still = {k: v[:, :1] for k, v in out.items()}
    assert checks.tower_metrics(env, still)["tower_ok"]
    m = checks.tower_metrics(env, out)
    assert not m["tower_ok"] and m["tower_drift_m"] == pytest.approx(0.002 * 125 / 132, abs=1e-6)
    still["obs"][50, 0, 0] = np.nan
    assert not checks.tower_metrics(env, still)["tower_ok"]
    with pytest.raises(ValueError, match="more than 132 steps"):
        checks.tower_drift(env, out["obs"][:100])

    # pick and place: cube 0 the base at (0.45, 0), cube 1 placed on it; eef 16 cm above
    lay = checks.stack_layouts([checks.layout(env, (0.45, 0.0), 1, [(0.3, 0.1)])] * 2)
    out = _outputs(env, 64, 2)
    out["obs"][:, :, 2] = 0.075 + 0.16  # the eef above the goal
    out["obs"][:, :, :2] = [0.45, 0.0]
    goal = np.array([[0.45, 0.0, 0.075, 0.0, 1.0]] * 2, np.float32)
    qpos = np.zeros((2, 5 + 14), np.float32)
    qpos[:, 5:8] = [0.45, 0.0, HALF]
    final = SimpleNamespace(info={"goal": goal}, pipeline_state=SimpleNamespace(qpos=qpos))
    out["success"][20:, 0] = 1.0
    out["success"][30:, 1] = 1.0
    m = checks.pick_place_metrics(env, lay, final, out)
    assert m["pick_place_ok"] and m["pick_place_success_rate"] == 1.0, m
    out["success"][5:, 1] = 1.0  # before a pick, a carry and a release could be done
    m = checks.pick_place_metrics(env, lay, final, out)
    assert not m["pick_place_ok"] and m["pick_place_too_early"] == 1
    out["success"][:30, 1] = 0.0
    qpos[1, 5] += 2 * checks.PICK_PLACE_BASE_MOVE  # the base knocked 6 mm aside
    m = checks.pick_place_metrics(env, lay, final, out)
    assert not m["pick_place_ok"] and m["pick_place_base_move_m"] == pytest.approx(0.006, abs=1e-6)


@pytest.mark.slow
def test_worker_row_on_a_broken_setting_fails_the_checks():
    """One worker call (timing, breakdown, checks at 2 envs): the row has every stage's
    fields, and a scene that can neither grip nor hold a tower fails both checks
    (about 200 s on 2 shared CPU cores: six programs compile)."""
    rows = []
    row = sp.measure_point(BROKEN, num_envs=2, steps=2, repeats=1, check_envs=2,
                           with_breakdown=True, emit=rows.append)
    assert [r["stage"] for r in rows] == ["timed", "breakdown", "checked"]
    assert set(sp.ROW_FIELDS) - {"point", "timed_out"} <= set(row), \
        set(sp.ROW_FIELDS) - set(row)
    assert row["n_cubes"] == 2 and row["num_envs"] == 2 and row["finger_force"] == 0.0
    assert row["control_steps_per_s"] > 0 and row["physics_step_ms"] > 0
    assert 0 < row["collision_frac"] and 0 < row["solve_frac"]
    assert row["pick_place_ok"] is False and row["pick_place_success_rate"] == 0.0
    assert row["tower_ok"] is False and row["tower_drift_m"] > checks.TOWER_DRIFT
    line = sp.format_row({"point": "broken", **row})
    assert "FAIL" in line and "broken" in line


@pytest.mark.slow
def test_worker_row_on_the_default_scene_passes_the_checks():
    """The default physics at 2 cubes passes both checks (the bounds are the tests')."""
    row = sp.measure_point({"n_cubes": 2}, num_envs=2, steps=2, repeats=1, check_envs=4)
    assert row["tower_ok"] and row["pick_place_ok"], row
    assert row["tower_drift_m"] < checks.TOWER_DRIFT and row["pick_place_success_rate"] == 1.0


def test_gpu_stacking_script_parses_and_dry_runs(tmp_path):
    script = os.path.join(ROOT, "benchmarks", "gpu_stacking.sh")
    subprocess.run(["bash", "-n", script], check=True)
    env = {**os.environ, "OUT": str(tmp_path), "DRY_RUN": "1", "PYTHON": sys.executable}
    subprocess.run(["bash", script], check=True, env=env, capture_output=True, timeout=60)
    cmds = [ln[4:] for ln in open(tmp_path / "log.txt") if ln.startswith("CMD ")]
    assert len(cmds) == 4, cmds
    for c in cmds:  # each a valid command line of the benchmark, bounded per point
        argv = shlex.split(c)
        args = sp.build_parser().parse_args(argv[argv.index(os.path.join(
            ROOT, "benchmarks", "stacking_physics.py")) + 1:])
        assert args.point_timeout and args.out.startswith(str(tmp_path)) and args.csv
    assert all("stacking_physics.py" in c and "--point-timeout" in c for c in cmds)
    assert "--sweep cubes" in cmds[0] and "--num-envs 4096" in cmds[0]
    assert "--num-envs 16384" in cmds[1]
    assert "--sweep levers" in cmds[2] and "--check-envs 64" in cmds[2]
    assert "--breakdown" in cmds[3]
    # a chosen subset of levers, names with spaces kept whole
    env["LEVERS"], env["PARTS"] = "default;16ms x 5 substeps", "levers"
    os.remove(tmp_path / "log.txt")
    subprocess.run(["bash", script], check=True, env=env, capture_output=True, timeout=60)
    (cmd,) = [ln[4:] for ln in open(tmp_path / "log.txt") if ln.startswith("CMD ")]
    argv = shlex.split(cmd)
    assert argv[argv.index("--levers") + 1 : argv.index("--num-envs")] == [
        "default", "16ms x 5 substeps"]
