"""experiments/run.py: every experiment's runs are valid configs at both scales (the GPU
scale under a faked 80 GiB device), the CSV bookkeeping (wall-clock across resumes,
per-evaluation means, stopping), and a tiny CPU run of the runner end to end."""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import sys

import pytest

from pair_jax.run.build import make_trainer
from tests import one_lane

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _load_runner():
    spec = importlib.util.spec_from_file_location("experiments_run",
                                                  os.path.join(ROOT, "experiments", "run.py"))
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


runner = _load_runner()


def _args(**kw):
    ns = runner.build_parser().parse_args(["push-fig5"])
    for k, v in kw.items():
        setattr(ns, k, v)
    return ns


def _cases():
    """(name, scale) of every experiment; the GPU scale of the MJX-heavy envs is slow (its
    memory estimate traces the env step of each run; tests/test_gpu_paths.py validates
    each preset at its GPU scale in the fast suite)."""
    for name, exp in sorted(runner.EXPERIMENTS.items()):
        yield pytest.param(name, "cpu", id=f"{name}-cpu")
        marks = () if exp.env == "push" else (pytest.mark.slow,)
        yield pytest.param(name, "gpu", id=f"{name}-gpu", marks=marks)


@pytest.mark.parametrize(("name", "scale"), list(_cases()))
def test_every_run_is_a_valid_config(name, scale, tmp_path):
    exp = runner.EXPERIMENTS[name]
    args = _args(scale=scale, runs_dir=str(tmp_path))
    for run in exp.runs:
        cfg = runner.run_config(name, exp, run, args, ["--run.memory-limit-gb", "80"])
        make_trainer(cfg)  # static checks and the pre-flight (devices, env, 80 GiB)
        assert cfg.algo == run.algo and cfg.env == exp.env
        assert cfg.run.num_seeds == exp.seeds
        assert cfg.run.total_env_steps == (exp.total_env_steps if scale == "gpu"
                                           else exp.cpu_total_env_steps)
        assert cfg.run_name() == run.label
        assert cfg.run.runs_dir == os.path.join(str(tmp_path), name)


def _write_metrics(path, rows):
    os.makedirs(path, exist_ok=True)
    with open(os.path.join(path, "metrics.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, sorted({k for r in rows for k in r}), restval="")
        w.writeheader()
        w.writerows(rows)


def test_evaluation_rows_sum_wall_clock_over_resumes():
    run = runner.Run("pair", "pair")
    rows = [  # two seeds; the second command's clock restarts at 0
        {"env_steps": 10, "seed": 0, "wall_s": 5.0, "eval_success": ""},
        {"env_steps": 10, "seed": 1, "wall_s": 5.0, "eval_success": ""},
        {"env_steps": 20, "seed": 0, "wall_s": 9.0, "eval_success": 0.25},
        {"env_steps": 22, "seed": 1, "wall_s": 9.0, "eval_success": 0.75},
        {"env_steps": 30, "seed": 0, "wall_s": 3.0, "eval_success": 1.0,
         "eval_success_hard": 0.5},
        {"env_steps": 31, "seed": 1, "wall_s": 3.0, "eval_success": 0.5,
         "eval_success_hard": 0.0},
    ]
    out = runner.evaluation_rows("x", run, [{k: str(v) for k, v in r.items()} for r in rows])
    assert [r["env_steps"] for r in out] == [20, 22, 30, 31]
    assert [r["wall_s"] for r in out] == [9.0, 9.0, 12.0, 12.0]
    assert out[2]["samples_per_s"] == round(30 / 12.0)
    assert out[2]["eval_success_hard"] == "0.5"
    assert runner.mean_by_evaluation(out) == [(20, 0.5), (30, 0.75)]
    assert [r["env_steps"] for r in runner.final_rows(out)] == [30, 31]


def test_should_stop_on_budget_or_held_success():
    exp = runner.Experiment("push", (), total_env_steps=100, stage_env_steps=10,
                            stop_success=0.9, stop_after=2)
    rows = [{"seed": s, "env_steps": n, "eval_success": v}
            for n, vs in ((10, (0.9, 1.0)), (20, (0.8, 0.9)), (30, (1.0, 0.9)))
            for s, v in enumerate(vs)]
    assert not runner.should_stop(exp, rows, total=100)  # 0.95, 0.85, 0.95: not 2 in a row
    rows += [{"seed": s, "env_steps": 40, "eval_success": 0.95} for s in (0, 1)]
    assert runner.should_stop(exp, rows, total=100)
    plain = runner.Experiment("push", (), total_env_steps=100, stage_env_steps=10)
    assert not runner.should_stop(plain, rows, total=100)
    assert runner.should_stop(plain, rows, total=40)  # every seed spent its samples
    assert not runner.should_stop(plain, rows[:-1], total=40)  # seed 1 has not


def test_report_of_existing_runs(tmp_path):
    pytest.importorskip("matplotlib")
    exp_dir = tmp_path / "runs" / "push-fig5"
    for label, ys in (("pair", (0.5, 1.0)), ("ppo", (0.0, 0.25))):
        _write_metrics(str(exp_dir / label), [
            {"env_steps": 100 * (i + 1), "seed": s, "wall_s": 10.0 * (i + 1),
             "eval_success": y + 0.01 * s, "eval_success_hard": y / 2}
            for i, y in enumerate(ys) for s in (0, 1, 2)])
    args = _args(runs_dir=str(tmp_path / "runs"), out=str(tmp_path / "out"))
    csv_path, png, json_path = runner.write_report("push-fig5", runner.EXPERIMENTS["push-fig5"],
                                                   args)
    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 12 and {r["run"] for r in rows} == {"pair", "ppo"}
    assert list(rows[0])[:8] == list(runner.BASE_FIELDS)
    assert "eval_success_hard" in rows[0]
    assert png and os.path.getsize(png) > 1000
    summary = json.load(open(json_path))
    pair = summary["runs"]["pair"]
    assert pair["seeds"] == 3 and pair["env_steps"] == 200
    assert pair["eval_success"]["min"] == pytest.approx(1.0)
    assert pair["samples_to_0.5"] == 100 and pair["samples_to_0.9"] == 200
    assert summary["runs"]["ppo"]["samples_to_0.5"] is None


def test_unknown_names_are_refused(capsys):
    assert runner.main(["no-such-experiment"]) == 2
    assert "unknown 'no-such-experiment'" in capsys.readouterr().err
    assert runner.main(["push-fig5", "--runs", "pair", "nope"]) == 2
    assert "['nope'] are not runs of push-fig5" in capsys.readouterr().err


@pytest.mark.slow  # over a minute on 2 cores: make test-all runs it
def test_tiny_cpu_run_end_to_end_and_resume(tmp_path):
    """The runner trains PPO on Push (CPU preset, one seed) in two stages, writes its
    CSV/JSON, and a second command with a larger budget continues the same run."""
    common = ["push-fig5", "--scale", "cpu", "--runs", "ppo", "--seeds", "1",
              "--runs-dir", str(tmp_path / "runs"), "--out", str(tmp_path / "out"),
              "--", "--run.eval-episodes", "8", "--run.iterations-per-call", "1",
              "--ppo.num-envs", "32", "--ppo.unroll-length", "16"]  # 512 samples a call
    cut = common.index("--")

    def run(total):
        return runner.main(common[:cut] + ["--total-env-steps", str(total),
                                           "--stage-env-steps", "512"] + common[cut:])

    assert run(1024) == 0
    with open(tmp_path / "out" / "push-fig5.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["env_steps"]) for r in rows] == [512, 1024]
    assert all(r["run"] == "ppo" and r["algo"] == "ppo" and r["eval_success"] for r in rows)
    assert run(1536) == 0
    with open(tmp_path / "out" / "push-fig5.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["env_steps"]) for r in rows] == [512, 1024, 1536]
    walls = [float(r["wall_s"]) for r in rows]
    assert walls == sorted(walls)
    summary = json.load(open(tmp_path / "out" / "push-fig5.json"))
    assert summary["runs"]["ppo"]["env_steps"] == 1536 and summary["backend"] == "cpu"
    # a fresh machine: only out/ckpt/ppo.pair (with its CSV so far) goes along
    assert os.listdir(tmp_path / "out" / "ckpt") == ["ppo.pair"]
    os.replace(tmp_path / "out" / "ckpt", tmp_path / "carried")
    fresh = [a if a != str(tmp_path / "runs") else str(tmp_path / "runs2") for a in common]
    assert runner.main(fresh[:cut] + ["--total-env-steps", "2048", "--stage-env-steps", "512",
                                      "--resume-from", str(tmp_path / "carried")]
                       + fresh[cut:]) == 0
    with open(tmp_path / "out" / "push-fig5.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["env_steps"]) for r in rows] == [512, 1024, 1536, 2048]
    with open(tmp_path / "runs2" / "push-fig5" / "ppo" / "metrics.csv", newline="") as f:
        metrics = list(csv.DictReader(f))
    assert [r["resumed_from"] for r in metrics] == ["", "", "", "ppo.pair"]


def test_per_level_evaluation_joins_the_metrics_rows(tmp_path):
    """On the level probe (levels 1-2 always solved, 3 never) a curriculum run's
    per-level evaluation reads 1, 1, 0, and lands on the metrics row of its env steps."""
    from pair_jax import config
    from tests.test_curriculum_train import level_cfg

    trainer = make_trainer(config.replace(level_cfg(tmp_path, easy=2), algo="ppo",
                                           **{"run.eval_episodes": 16}))
    ts = one_lane.start(trainer, 0)
    run_dir = str(tmp_path / "lv")
    _write_metrics(run_dir, [{"env_steps": 0, "wall_s": 1.0, "eval_success": 0.5},
                             {"env_steps": 64, "wall_s": 2.0, "eval_success": ""}])
    runner.evaluate_levels(trainer, ts, run_dir)
    rows = runner.read_metrics(run_dir)
    assert [rows[0][f"eval_success_level_{n}"] for n in (1, 2, 3)] == ["1.0", "1.0", "0.0"]
    assert "eval_success_level_1" not in rows[1]
    out = runner.evaluation_rows("x", runner.Run("pair", "pair"), rows)
    assert out[0]["eval_success_level_3"] == "0.0"


def test_per_level_evaluation_of_a_sweep_keys_the_variant(tmp_path):
    """A group's (sweep's) per-level evaluations carry the variant, and each joins the
    metrics row of its own variant."""
    from pair_jax import config
    from tests.test_curriculum_train import level_cfg

    trainer = make_trainer(config.replace(level_cfg(tmp_path, easy=2), algo="ppo", **{
        "run.eval_episodes": 16, "run.sweep": ("ppo.entropy-coef=0.01,0",)}))
    ts = trainer.program.init()
    run_dir = str(tmp_path / "lv")
    _write_metrics(run_dir, [{"env_steps": 0, "seed": 0, "variant": v, "wall_s": 1.0,
                              "eval_success": 0.5} for v in (0, 1)])
    runner.evaluate_levels(trainer, ts, run_dir)
    with open(os.path.join(run_dir, runner.LEVELS), newline="") as f:
        levels = list(csv.DictReader(f))
    assert [(r["variant"], r["seed"]) for r in levels] == [("0", "0"), ("1", "0")]
    rows = runner.read_metrics(run_dir)
    assert [r["eval_success_level_3"] for r in rows] == ["0.0", "0.0"]
    assert [r["eval_success_level_1"] for r in rows] == ["1.0", "1.0"]


def test_per_level_training_success_beside_the_evaluation(tmp_path):
    """Table 1's number (the authors' eval_stack_n: the last 500 stochastic training
    episodes of level n) reaches the experiment's CSV and summary as
    train_success_level_<n>, beside the deterministic eval_success_level_<n>."""
    exp_dir = tmp_path / "runs" / "stacking-table1"
    _write_metrics(str(exp_dir / "pair"), [
        {"env_steps": 100 * (i + 1), "seed": s, "wall_s": 10.0 * (i + 1), "eval_success": y,
         "curriculum/success_level_1": 0.9, "curriculum/success_level_2": y / 2}
        for i, y in enumerate((0.5, 1.0)) for s in (0, 1)])
    with open(exp_dir / "pair" / runner.LEVELS, "w", newline="") as f:
        w = csv.DictWriter(f, ["seed", "env_steps", "eval_success_level_1",
                               "eval_success_level_2"])
        w.writeheader()
        w.writerows([{"seed": s, "env_steps": 200, "eval_success_level_1": 1.0,
                      "eval_success_level_2": 0.25} for s in (0, 1)])
    args = _args(runs_dir=str(tmp_path / "runs"), out=str(tmp_path / "out"))
    csv_path, _, json_path = runner.write_report(
        "stacking-table1", runner.EXPERIMENTS["stacking-table1"], args)
    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["train_success_level_2"] for r in rows] == ["0.25", "0.25", "0.5", "0.5"]
    final = json.load(open(json_path))["runs"]["pair"]
    assert final["train_success_level_1"]["mean"] == pytest.approx(0.9)
    assert final["train_success_level_2"]["mean"] == pytest.approx(0.5)
    assert final["eval_success_level_2"]["mean"] == pytest.approx(0.25)


def test_stacking_experiment_runs_the_arm_beside_the_gripper(tmp_path):
    exp = runner.EXPERIMENTS["stacking-table1"]
    by_label = {r.label: r for r in exp.runs}
    for scale, cubes in (("cpu", ("n_cubes=2",)), ("gpu", ())):
        args = _args(scale=scale, runs_dir=str(tmp_path))
        arm = runner.run_config("stacking-table1", exp, by_label["pair-arm"], args, [])
        gripper = runner.run_config("stacking-table1", exp, by_label["pair"], args, [])
        assert arm.env_options == (*cubes, "variant=arm") and gripper.env_options == cubes
        assert arm.algo == gripper.algo == "pair"


def test_antmaze_figures_run_every_method_with_the_distance_curriculum(tmp_path):
    """Figures 7 and 8 and the ladder's curriculum rungs: the preset's env options, then
    goal_radii, with one curriculum level per radius and the uniform task; the ladder's
    other rungs keep the paper's task distribution."""
    for name in ("antmaze-fig7", "antmaze-fig8", "antmaze-ladder"):
        exp = runner.EXPERIMENTS[name]
        for run in exp.runs:
            cfg = runner.run_config(name, exp, run, _args(scale="gpu", runs_dir=str(tmp_path)), [])
            radii = [o for o in cfg.env_options if o.startswith("goal_radii=")]
            if name != "antmaze-ladder" or "curriculum" in run.label or run.label == "ppo-all":
                assert radii == ["goal_radii=3,6,10,16"], (name, run.label)
                assert cfg.curriculum.enabled and cfg.curriculum.n_levels == 5
            else:
                assert not radii and not cfg.curriculum.enabled, (name, run.label)


def test_the_min_rung_is_pair_curriculum_but_for_the_composition(tmp_path):
    """The authors' code composes the reduction's two values by min, the paper by product:
    the ladder's min rung is its PAIR curriculum rung with only that (and its name) changed."""
    import dataclasses

    exp = runner.EXPERIMENTS["antmaze-ladder"]
    by_label = {r.label: r for r in exp.runs}
    args = _args(scale="gpu", runs_dir=str(tmp_path))
    base, other = (runner.run_config("antmaze-ladder", exp, by_label[x], args, [])
                   for x in ("pair-curriculum", "pair-curriculum-min"))
    assert base.pair.reduction.composition == "product"
    assert other.pair.reduction.composition == "min"
    same = dataclasses.replace(other, pair=dataclasses.replace(
        other.pair, reduction=dataclasses.replace(other.pair.reduction, composition="product")),
        run=dataclasses.replace(other.run, name=base.run.name))
    assert same == base


@pytest.mark.slow
def test_antmaze_ladder_rungs_train_end_to_end(tmp_path):
    """The ladder's code paths at CPU scale: PAIR with the curriculum and unhealthy_end,
    PPO with all three options; per-level evaluations and the travel diagnostics land in
    the rows (about 5 minutes of compilation on a 2-core CPU)."""
    out = tmp_path / "out"
    assert runner.main(["antmaze-ladder", "--scale", "cpu", "--runs", "pair-curriculum-unhealthy",
                        "ppo-all", "--total-env-steps", "2048", "--runs-dir",
                        str(tmp_path / "runs"), "--out", str(out)]) == 0
    with open(out / "antmaze-ladder.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert {r["run"] for r in rows} == {"pair-curriculum-unhealthy", "ppo-all"}
    assert all(r["eval_success_level_5"] != "" for r in rows)
    metrics = runner.read_metrics(str(tmp_path / "runs" / "antmaze-ladder" /
                                      "pair-curriculum-unhealthy"))
    assert any(r.get("ended/max_travel") not in (None, "") for r in metrics)
    assert sorted(os.listdir(out / "ckpt")) == ["pair-curriculum-unhealthy.pair", "ppo-all.pair"]


# --- grouping runs that differ only in sweepable fields into one sweep program ---------

def _plan(name, labels=None, **kw):
    exp = runner.EXPERIMENTS[name]
    by_label = {r.label: r for r in exp.runs}
    runs = [by_label[x] for x in labels] if labels else list(exp.runs)
    args = _args(scale="cpu", **kw)
    return runner.plan(name, exp, runs, args, []), exp, args


def _assert_members_are_variants(name, exp, args, group):
    """Each member's variant of the group's config is the member's own config (the
    pair_no_rint algorithm written as pair with ppo.intrinsic_alpha 0), name aside."""
    from pair_jax import config, sweep

    cfg = runner.group_config(name, exp, group, args, [])
    cfg.validate()
    assert cfg.run.sweep == group.sweep and cfg.run_name() == group.label
    variants = sweep.variants(cfg.run.sweep)
    assert sorted(group.variant_of) == list(range(len(variants)))
    for run, v in zip(group.runs, group.variant_of, strict=True):
        own = runner.comparable(runner.run_config(name, exp, run, args, []))
        mine = sweep.variant_config(cfg, variants[v])
        assert config.replace(mine, **{"run.name": ""}) == config.replace(own, **{"run.name": ""})


def test_stacking_groups_the_r_int_ablations():
    """Table 1: PAIR with PAIR w/o r_int and SIR with SIR w/o r_int are one program each;
    SIL (another algorithm) and the arm (another env) train on their own."""
    groups, exp, args = _plan("stacking-table1")
    assert [[r.label for r in g.runs] for g in groups] == [
        ["pair", "pair_no_rint"], ["sir", "sir_no_rint"], ["sil"], ["pair-arm"]]
    assert [g.label for g in groups] == ["pair+pair_no_rint", "sir+sir_no_rint", "sil", "pair-arm"]
    for g in groups[:2]:
        assert len(g.sweep) == 1 and g.sweep[0].startswith("ppo.intrinsic_alpha=")
        assert g.sweep[0].endswith(",0.0") and g.variant_of == (0, 1)
        _assert_members_are_variants("stacking-table1", exp, args, g)
    assert groups[2].sweep == groups[3].sweep == ()


def test_antmaze_groups_form_where_only_sweepable_fields_differ():
    groups, exp, args = _plan("antmaze-fig8")
    assert [g.label for g in groups] == ["pair+pair_no_rint", "pair_no_reduction",
                                         "pair_no_relabel", "pair-online-x4", "pair-online-x0.25"]
    _assert_members_are_variants("antmaze-fig8", exp, args, groups[0])
    # the exploration candidates: the pairs equal but in the entropy weight train as one
    # sweep; the authors' recipes differ in the network (not sweepable)
    groups, exp, args = _plan("antmaze-explore")
    assert [g.label for g in groups] == ["pair-clamp1-mean+pair-clamp1-ent0",
                                         "pair-authors-scaled", "pair-noise-capped+pair-ent0",
                                         "pair-authors-raw"]
    for g in (groups[0], groups[2]):
        assert g.sweep and g.sweep[0].startswith("ppo.entropy_coef=")
        _assert_members_are_variants("antmaze-explore", exp, args, g)


def test_fig8_phase_lengths_are_the_presets_times_their_factor_at_either_scale():
    """Fig. 8b's N_online x4 and x0.25 scale with the preset, so the CPU smoke run trains
    the same ratios the GPU run does (an absolute count made a CPU phase 2e7 samples)."""
    from pair_jax import presets

    exp = runner.EXPERIMENTS["antmaze-fig8"]
    runs = {r.label: r for r in exp.runs}
    for scale in ("cpu", "gpu"):
        base = presets.preset("antmaze", scale).pair.online_steps
        args = _args(scale=scale)
        got = {label: runner.run_config("antmaze-fig8", exp, runs[label], args, []).pair.online_steps
               for label in ("pair", "pair-online-x4", "pair-online-x0.25")}
        assert got == {"pair": base, "pair-online-x4": 4 * base, "pair-online-x0.25": base // 4}
    assert presets.preset("antmaze", "gpu").pair.online_steps == 20 * 2**18  # Table 2


def test_no_group_and_runs_select_the_members():
    groups, _, _ = _plan("stacking-table1", no_group=True)
    labels = [r.label for r in runner.EXPERIMENTS["stacking-table1"].runs]
    assert [g.label for g in groups] == labels
    # a selection trains its members of a group (named in the experiment's order) where
    # the first selected stands; a group of one is the plain run
    groups, _, _ = _plan("stacking-table1", ["sil", "pair_no_rint", "sir", "pair"])
    assert [g.label for g in groups] == ["sil", "pair+pair_no_rint", "sir"]
    assert [len(g.runs) for g in groups] == [1, 2, 1] and groups[2].sweep == ()
    assert runner.group_config("stacking-table1", runner.EXPERIMENTS["stacking-table1"],
                               groups[2], _args(scale="cpu"), []).run.sweep == ()


def _grid_experiment(points):
    """PPO on Push, one run per (learning rate, entropy) point."""
    return runner.Experiment("push", tuple(
        runner.Run(f"r{i}", "ppo", ("--ppo.learning-rate", str(lr), "--ppo.entropy-coef", str(e)))
        for i, (lr, e) in enumerate(points)), total_env_steps=1024, stage_env_steps=512)


def test_a_group_is_a_full_grid_of_its_fields():
    args = _args(scale="cpu")
    full = _grid_experiment([(1e-3, 0.0), (1e-3, 0.01), (3e-4, 0.0), (3e-4, 0.01)])
    (g,) = runner.plan("grid", full, list(full.runs), args, [])
    assert g.sweep == ("ppo.learning_rate=0.001,0.0003", "ppo.entropy_coef=0.0,0.01")
    assert g.variant_of == (0, 1, 2, 3)
    _assert_members_are_variants("grid", full, args, g)
    shuffled = runner.Experiment("push", tuple(full.runs[i] for i in (3, 0, 2, 1)), 1024, 512)
    (g,) = runner.plan("grid", shuffled, list(shuffled.runs), args, [])
    assert [r.label for r in g.runs] == ["r3", "r0", "r2", "r1"]
    _assert_members_are_variants("grid", shuffled, args, g)
    # three corners of the 2 x 2 grid, or two runs of one config: every run on its own
    for points in ([(1e-3, 0.0), (1e-3, 0.01), (3e-4, 0.0)], [(1e-3, 0.0), (1e-3, 0.0)]):
        exp = _grid_experiment(points)
        assert [len(g.runs) for g in runner.plan("grid", exp, list(exp.runs), args, [])] \
            == [1] * len(points)
    # a field set to None (no clip) in one run is no number to sweep
    clips = runner.Experiment("push", (runner.Run("a", "pair"), runner.Run(
        "b", "pair", ("--pair.bc.weight-clip", "2.0"))), total_env_steps=1024, stage_env_steps=512)
    assert [len(g.runs) for g in runner.plan("clips", clips, list(clips.runs), args, [])] == [1, 1]


def test_list_shows_the_groups(capsys):
    assert runner.main(["--list", "--scale", "cpu"]) == 0
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.startswith("stacking-table1"))
    assert "[pair + pair_no_rint: ppo.intrinsic_alpha=" in line
    assert "[sir + sir_no_rint: " in line and line.endswith(", sil, pair-arm")
    assert runner.main(["--list", "--no-group", "--scale", "cpu"]) == 0
    assert "[" not in capsys.readouterr().out


def test_report_splits_a_group_into_its_runs(tmp_path, monkeypatch):
    """A group directory's rows (a variant column) reach the experiment's CSV under the
    original runs' labels and algorithms; each run's furthest-trained copy is reported."""
    pytest.importorskip("matplotlib")
    exp = runner.EXPERIMENTS["stacking-table1"]
    groups, _, _ = _plan("stacking-table1", ["pair", "pair_no_rint"])
    exp_dir = tmp_path / "runs" / "stacking-table1"
    runner.write_group_file(groups[0], str(exp_dir / "pair+pair_no_rint"))
    _write_metrics(str(exp_dir / "pair+pair_no_rint"), [
        {"env_steps": 100 * (i + 1), "seed": 0, "variant": v, "ppo.intrinsic_alpha": a,
         "wall_s": 10.0 * (i + 1), "eval_success": 0.1 * i + v / 2}
        for i in range(3) for v, a in ((0, 0.5), (1, 0.0))])
    _write_metrics(str(exp_dir / "pair"), [  # an older copy of pair on its own: behind
        {"env_steps": 100, "wall_s": 3.0, "eval_success": 0.9}])
    args = _args(runs_dir=str(tmp_path / "runs"), out=str(tmp_path / "out"))
    from pair_jax import plotting

    plotted = []
    plot_panels = plotting.plot_panels

    def recording(paths, *a, **kw):  # the curves, read before the split CSVs go
        plotted.append(list(plotting.curves(paths, "eval_success")))
        return plot_panels(paths, *a, **kw)

    monkeypatch.setattr(plotting, "plot_panels", recording)
    csv_path, png, json_path = runner.write_report("stacking-table1", exp, args)
    assert plotted == [["pair", "pair_no_rint"]]
    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["run"], r["algo"], r["env_steps"]) for r in rows] == [
        ("pair", "pair", "100"), ("pair", "pair", "200"), ("pair", "pair", "300"),
        ("pair_no_rint", "pair_no_rint", "100"), ("pair_no_rint", "pair_no_rint", "200"),
        ("pair_no_rint", "pair_no_rint", "300")]
    assert [float(r["eval_success"]) for r in rows[3:]] == pytest.approx([0.5, 0.6, 0.7])
    assert png and os.path.getsize(png) > 1000
    final = json.load(open(json_path))["runs"]
    assert final["pair"]["eval_success"]["mean"] == pytest.approx(0.2)
    assert final["pair_no_rint"]["eval_success"]["mean"] == pytest.approx(0.7)


def test_a_group_already_begun_apart_or_too_big_trains_apart(tmp_path):
    args = _args(scale="cpu", runs_dir=str(tmp_path), resume_from="")
    exp = _grid_experiment([(1e-3, 0.0), (1e-3, 0.01)])
    (g,) = runner.plan("grid", exp, list(exp.runs), args, [])
    assert runner.settle("grid", exp, g, args, []) == ([g], "")
    programs, why = runner.settle("grid", exp, g, args, ["--run.memory-limit-gb", "1e-6"])
    assert [p.label for p in programs] == ["r0", "r1"] and why.startswith("memory: ")
    _write_metrics(str(tmp_path / "grid" / "r1"), [{"env_steps": 1, "wall_s": 1.0}])
    programs, why = runner.settle("grid", exp, g, args, [])  # r1 goes on on its own
    assert [p.label for p in programs] == ["r0", "r1"] and why == "r1 started on its own"
    _write_metrics(str(tmp_path / "grid" / "r0+r1"), [{"env_steps": 1, "wall_s": 1.0}])
    assert runner.settle("grid", exp, g, args, []) == ([g], "")  # the group goes on


def test_portable_names_carry_no_plus_and_old_names_still_read(tmp_path):
    """A group's portable file is written ``a__b.pair`` (the device machine sends back no
    file whose name holds ``+``); ``--resume-from`` finds it, and an ``a+b.pair`` written
    before that, preferring the new name; a missing file is ``""``."""
    assert runner.portable_name("pair+pair_no_rint") == "pair__pair_no_rint.pair"
    assert runner.portable_name("pair") == "pair.pair"
    assert runner.portable_source(str(tmp_path), "a+b") == ""
    assert runner.portable_source("", "a+b") == ""
    (tmp_path / "a+b.pair").write_bytes(b"old")
    assert runner.portable_source(str(tmp_path), "a+b") == str(tmp_path / "a+b.pair")
    assert runner.started(str(tmp_path / "runs"), "a+b", str(tmp_path))
    (tmp_path / "a__b.pair").write_bytes(b"new")
    assert runner.portable_source(str(tmp_path), "a+b") == str(tmp_path / "a__b.pair")
    assert not runner.started(str(tmp_path / "runs"), "c", str(tmp_path))


def test_tiny_grouped_run_end_to_end_and_resume(tmp_path, monkeypatch):
    """Two PPO runs on Push that differ in the entropy bonus train as one sweep program
    (CPU preset, one seed, two stages), their rows reach the CSV under their own labels,
    and the same command with a larger budget continues the group."""
    exp = runner.Experiment("push", (runner.Run("ppo", "ppo"), runner.Run(
        "ppo-ent0", "ppo", ("--ppo.entropy-coef", "0"))), total_env_steps=1024,
        stage_env_steps=512)
    monkeypatch.setitem(runner.EXPERIMENTS, "tiny-sweep", exp)
    out = tmp_path / "out"
    common = ["tiny-sweep", "--scale", "cpu", "--seeds", "1", "--stage-env-steps", "512",
              "--runs-dir", str(tmp_path / "runs"), "--out", str(out),
              "--", "--run.eval-episodes", "8", "--run.iterations-per-call", "1",
              "--ppo.num-envs", "32", "--ppo.unroll-length", "16",  # 512 samples a call
              # (400, 300) layers: the two-lane init hung on this 2-core CPU (2026-12-17)
              "--network.policy-hidden", "32", "32", "--network.value-hidden", "32", "32"]
    cut = common.index("--")

    def run(total):
        assert runner.main(common[:cut] + ["--total-env-steps", str(total)]
                           + common[cut:]) == 0
        with open(out / "tiny-sweep.csv", newline="") as f:
            return list(csv.DictReader(f))

    rows = run(1024)
    assert [(r["run"], r["algo"], int(r["env_steps"])) for r in rows] == [
        ("ppo", "ppo", 512), ("ppo", "ppo", 1024),
        ("ppo-ent0", "ppo", 512), ("ppo-ent0", "ppo", 1024)]
    group_dir = tmp_path / "runs" / "tiny-sweep" / "ppo+ppo-ent0"
    assert sorted(os.listdir(tmp_path / "runs" / "tiny-sweep")) == ["ppo+ppo-ent0"]
    assert json.load(open(group_dir / runner.GROUP_FILE))["variants"] == {"ppo": 0,
                                                                          "ppo-ent0": 1}
    assert os.listdir(out / "ckpt") == ["ppo__ppo-ent0.pair"]  # no "+": the device drops it
    with open(group_dir / "metrics.csv", newline="") as f:
        metrics = list(csv.DictReader(f))
    assert {(r["variant"], r["ppo.entropy_coef"]) for r in metrics} == {("0", "0.01"),
                                                                       ("1", "0.0")}
    rows = run(1536)
    assert [int(r["env_steps"]) for r in rows] == [512, 1024, 1536] * 2
    summary = json.load(open(out / "tiny-sweep.json"))
    assert set(summary["runs"]) == {"ppo", "ppo-ent0"}
    assert summary["runs"]["ppo-ent0"]["env_steps"] == 1536
    # a fresh machine: the group's portable file alone goes along
    os.replace(out / "ckpt", tmp_path / "carried")
    common[common.index(str(tmp_path / "runs"))] = str(tmp_path / "runs2")
    common[cut:cut] = ["--resume-from", str(tmp_path / "carried")]
    cut = common.index("--")
    rows = run(2048)
    assert [int(r["env_steps"]) for r in rows] == [512, 1024, 1536, 2048] * 2
    with open(tmp_path / "runs2" / "tiny-sweep" / "ppo+ppo-ent0" / "metrics.csv",
              newline="") as f:
        metrics = list(csv.DictReader(f))
    assert [r["resumed_from"] for r in metrics][-2:] == ["ppo__ppo-ent0.pair"] * 2


# --- seeds trained apart (antmaze-fig7 / fig8: three PAIR lanes do not fit 80 GB) -------

def test_seeds_apart_plans_one_program_a_seed():
    exp = runner.EXPERIMENTS["antmaze-fig7"]
    assert exp.seeds_apart and runner.EXPERIMENTS["antmaze-fig8"].seeds_apart
    g = runner.Group((exp.runs[0],))
    programs = runner.apart(exp, g, _args(seeds=0, seed=4))
    assert [p.label for p in programs] == ["pair.seed4", "pair.seed5", "pair.seed6"]
    assert runner.apart(exp, programs[0], _args(seeds=0, seed=4)) == [programs[0]]
    push = runner.EXPERIMENTS["push-fig5"]
    assert runner.apart(push, g, _args(seeds=2)) == [g]  # together unless asked
    assert [p.label for p in runner.apart(push, g, _args(seeds=2, seeds_apart=True))] == [
        "pair.seed0", "pair.seed1"]
    cfg = runner.group_config("push-fig5", push, programs[1], _args(scale="cpu"), [])
    assert (cfg.run.seed, cfg.run.num_seeds, cfg.run.name) == (5, 1, "pair.seed5")


def test_report_gathers_the_seeds_trained_apart(tmp_path):
    """Each seed's directory (``<run>.seed<k>``) reaches the CSV under the run's label with
    its seed; the summary counts the seeds and adds their clocks; a stale all-seeds copy
    and another run whose name starts alike stay out."""
    pytest.importorskip("matplotlib")
    exp_dir = tmp_path / "runs" / "push-fig5"
    for seed, ys in ((0, (0.2, 0.6)), (2, (0.4, 1.0))):
        _write_metrics(str(exp_dir / f"pair.seed{seed}"), [
            {"env_steps": 100 * (i + 1), "wall_s": 10.0 * (i + 1), "eval_success": y}
            for i, y in enumerate(ys)])
    _write_metrics(str(exp_dir / "pair"), [{"env_steps": 900, "wall_s": 1.0,
                                            "eval_success": 0.0}])
    _write_metrics(str(exp_dir / "pair_x.seed1"), [{"env_steps": 50, "wall_s": 1.0,
                                                    "eval_success": 0.5}])
    args = _args(runs_dir=str(tmp_path / "runs"), out=str(tmp_path / "out"))
    csv_path, png, json_path = runner.write_report("push-fig5", runner.EXPERIMENTS["push-fig5"],
                                                   args)
    with open(csv_path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["run"] == "pair"]
    assert [(r["seed"], r["env_steps"], float(r["eval_success"])) for r in rows] == [
        ("0", "100", 0.2), ("0", "200", 0.6), ("2", "100", 0.4), ("2", "200", 1.0)]
    assert png and os.path.getsize(png) > 1000
    pair = json.load(open(json_path))["runs"]["pair"]
    assert pair["seeds"] == 2 and pair["eval_success"]["mean"] == pytest.approx(0.8)
    assert pair["wall_s"] == pytest.approx(20.0)  # one program's clock: not apart here
    args.seeds_apart = True
    pair = json.load(open(runner.write_report("push-fig5", runner.EXPERIMENTS["push-fig5"],
                                              args)[2]))["runs"]["pair"]
    assert pair["wall_s"] == pytest.approx(40.0) and pair["seeds_apart"]


@pytest.mark.slow  # two PPO programs on Push and a resume: a few minutes on 2 cores
def test_tiny_run_with_seeds_apart_end_to_end_and_resume(tmp_path):
    """``--seeds-apart``: each seed trains as its own program and portable file; a fresh
    machine given the files finds both done and reports both seeds."""
    common = ["push-fig5", "--scale", "cpu", "--runs", "ppo", "--seeds", "2", "--seed", "3",
              "--seeds-apart", "--total-env-steps", "512", "--stage-env-steps", "512",
              "--runs-dir", str(tmp_path / "runs"), "--out", str(tmp_path / "out"),
              "--", "--run.eval-episodes", "8", "--run.iterations-per-call", "1",
              "--ppo.num-envs", "32", "--ppo.unroll-length", "16"]  # 512 samples a call
    assert runner.main(common) == 0
    assert sorted(os.listdir(tmp_path / "runs" / "push-fig5")) == ["ppo.seed3", "ppo.seed4"]
    assert sorted(os.listdir(tmp_path / "out" / "ckpt")) == ["ppo.seed3.pair", "ppo.seed4.pair"]

    def seeds():
        with open(tmp_path / "out" / "push-fig5.csv", newline="") as f:
            return [(r["seed"], r["env_steps"]) for r in csv.DictReader(f)]

    assert seeds() == [("3", "512"), ("4", "512")]
    with open(tmp_path / "runs" / "push-fig5" / "ppo.seed4" / "metrics.csv") as f:
        first = list(csv.DictReader(f))[0]
    assert first["eval_success"] != ""
    os.replace(tmp_path / "out" / "ckpt", tmp_path / "carried")
    fresh = [str(tmp_path / "runs2") if a == str(tmp_path / "runs") else a for a in common]
    cut = fresh.index("--")
    assert runner.main(fresh[:cut] + ["--resume-from", str(tmp_path / "carried"),
                                      "--time-budget", "0"] + fresh[cut:]) == 0
    assert seeds() == [("3", "512"), ("4", "512")]
