"""The tools on a sweep run (``run.sweep``): ``evaluate``, ``render`` and ``export`` pick
one variant with ``--variant`` (refused with one line, exit code 2, nothing written,
when the run has no such variant or no sweep), and ``plot`` draws one curve per
variant.

One tiny Push sweep run (2 learning rates x 2 seeds: 4 lanes, lane ``v * 2 + k`` is
variant ``v``, seed ``k``; 2 compiled calls) is trained once; the tests read it.
Two seeds per variant make variant V's first lane (2 V) differ from lane V, so a
tool that took the variant's index for a lane would fail.
"""

from __future__ import annotations

import csv
import io
import os

import jax
import numpy as np
import pytest

from pair_jax import cli, config, plotting, render, sweep
from pair_jax.errors import ConfigError
from pair_jax.run import logs, loop
from pair_jax.run.ckpt import load, portable
from tests.test_train import tiny_push

PER_CALL = 2 * 8 * 8  # tiny_push: 2 iterations of 8 envs x 8 steps
SWEEP = {"run.sweep": ("ppo.learning_rate=1e-3,3e-4",), "run.name": "", "run.num_seeds": 2,
         "run.total_env_steps": 2 * PER_CALL}
LABELS = ["ppo.learning_rate=0.001", "ppo.learning_rate=0.0003"]


@pytest.fixture(scope="module")
def sweep_run(tmp_path_factory):
    """``(run directory, final state)`` of the tiny sweep run."""
    root = tmp_path_factory.mktemp("sweep")
    result = loop.train(tiny_push(root, **SWEEP), out=io.StringIO())
    return result["run_dir"], result["state"]


def _rows(text: str) -> list[dict]:
    return list(csv.DictReader(io.StringIO(text)))


def _lanes_of(tree, lanes):
    return jax.tree.map(lambda x: np.asarray(x)[np.asarray(lanes)], tree)


def _assert_trees_equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


# ------------------------------------------------------------- picking a variant
def test_variant_lanes_and_their_refusals():
    cfg = tiny_push("/nonexistent", **SWEEP)
    assert sweep.variant_lanes(cfg, None) == [0, 1, 2, 3]
    assert sweep.variant_lanes(cfg, 0) == [0, 1]
    assert sweep.variant_lanes(cfg, 1) == [2, 3]
    for bad in (2, 5, -1):
        with pytest.raises(ConfigError) as e:
            sweep.variant_lanes(cfg, bad)
        assert str(e.value) == (f"--variant {bad}: out of range; this run's sweep has variants "
                                f"0 to 1 (0: {LABELS[0]}; 1: {LABELS[1]})")
    plain = tiny_push("/nonexistent", **{"run.num_seeds": 2})
    assert sweep.variant_lanes(plain, None) == [0, 1]
    with pytest.raises(ConfigError, match=r"^--variant 0: this run has no sweep"):
        sweep.variant_lanes(plain, 0)


def test_evaluate_variant_prints_only_its_lanes(sweep_run, capsys):
    run, _ = sweep_run
    assert cli.main(["evaluate", run, "--episodes", "4", "--variant", "1"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split(" sampled tasks")[0] for line in lines] == [
        f"push (variant 1 ({LABELS[1]}) seed {s})" for s in (0, 1)]
    assert all("over 4 episodes" in line and f"at {2 * PER_CALL:,} env steps" in line
               for line in lines)
    assert cli.main(["evaluate", run, "--episodes", "4"]) == 0  # every lane
    every = capsys.readouterr().out.splitlines()
    assert [line.split(" sampled tasks")[0] for line in every] == [
        f"push (variant {v} ({LABELS[v]}) seed {s})" for v in (0, 1) for s in (0, 1)]
    assert every[2:] == lines  # the same lanes, the same tasks: the same numbers


def test_a_variant_the_run_lacks_is_one_line_and_writes_nothing(sweep_run, tmp_path, capsys):
    run, _ = sweep_run
    before = sorted(os.listdir(run))
    for command in (["evaluate", run, "--episodes", "4"], ["export", run],
                    ["export", run, "-o", str(tmp_path / "x.pair")], ["render", run],
                    ["render", run, "-o", str(tmp_path / "x.mp4")]):
        assert cli.main([*command, "--variant", "5"]) == 2
        err = capsys.readouterr().err
        assert err == (f"error: --variant 5: out of range; this run's sweep has variants 0 to 1 "
                       f"(0: {LABELS[0]}; 1: {LABELS[1]})\n")
    assert sorted(os.listdir(run)) == before and not os.listdir(tmp_path)
    # a run without a sweep: refused before its (absent) checkpoint is read
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "config.json").write_text(tiny_push(tmp_path).to_json())
    assert cli.main(["export", str(plain), "--variant", "0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --variant 0: this run has no sweep") and err.count("\n") == 1
    assert os.listdir(plain) == ["config.json"]


# ---------------------------------------------------------------------- export
def test_export_variant_is_a_run_of_that_variant_alone(sweep_run, capsys):
    run, state = sweep_run
    name = os.path.basename(run)
    assert cli.main(["export", run, "--variant", "1"]) == 0
    path = os.path.join(run, f"{name}-variant1.pair")
    assert f"wrote {path} " in capsys.readouterr().out
    header, _ = portable.load(path)
    cfg = config.TrainConfig.from_dict(header["config"])
    assert cfg.run.sweep == () and cfg.ppo.learning_rate == 3e-4 and cfg.run.num_seeds == 2
    assert cfg == config.replace(tiny_push(os.path.dirname(run), **SWEEP), **{
        "run.sweep": (), "ppo.learning_rate": 3e-4})
    assert header["counters"]["seed_env_steps"] == [2 * PER_CALL] * 2
    # its metrics.csv: variant 1's rows as a two-seed run of it writes them
    mine = _rows(header["logs"]["metrics.csv"])
    with open(os.path.join(run, "metrics.csv"), newline="") as f:
        theirs = [r for r in csv.DictReader(f) if r["variant"] == "1"]
    assert "variant" not in mine[0] and "ppo.learning_rate" not in mine[0] and "seed" in mine[0]
    assert [(r["env_steps"], r["seed"], r["loss/total"]) for r in mine] == \
        [(r["env_steps"], r["seed"], r["loss/total"]) for r in theirs]
    assert len(mine) == 2 * 2
    # read back (evaluate / render read it so): a two-lane run, lanes 2 and 3's parameters
    trainer, params, meta = load.load_policy(path)
    assert trainer.cfg.run.sweep == () and trainer.num_lanes == 2 and meta["env_steps"] == 2 * PER_CALL
    _assert_trees_equal(params, _lanes_of(state.params, [2, 3]))
    # without --variant: the whole sweep, every lane
    assert cli.main(["export", run, "-o", os.path.join(run, "all.pair")]) == 0
    trainer, params, _ = load.load_policy(os.path.join(run, "all.pair"))
    assert trainer.cfg.run.sweep == SWEEP["run.sweep"] and trainer.num_lanes == 4
    _assert_trees_equal(params, state.params)


def test_variant_logs_of_a_one_seed_variant_drop_the_seed_column():
    text = ("env_steps,seed,variant,ppo.gamma,loss\r\n"
            "1,0,0,0.9,a\r\n1,0,1,0.99,b\r\n2,0,0,0.9,c\r\n2,0,1,0.99,d\r\n")
    got = logs.variant_logs({"metrics.csv": text, "levels.csv": "x\r\n1\r\n"}, 1,
                                ["ppo.gamma"], seed_column=False)
    assert got == {"metrics.csv": "env_steps,loss\r\n1,b\r\n2,d\r\n", "levels.csv": "x\r\n1\r\n"}


# ---------------------------------------------------------------------- render
def test_render_shows_the_variants_first_seed(sweep_run):
    run, state = sweep_run
    cfg = load.run_config(run)
    assert [render.pick_lane(cfg, v) for v in (None, 0, 1)] == [0, 0, 2]
    with pytest.raises(ConfigError, match=r"^--variant 2: out of range"):
        render.pick_lane(cfg, 2)
    trainer, params, meta = render.load_policy(run, variant=1)
    assert meta["lane"] == 2 and meta["lane_name"] == f"variant 1 ({LABELS[1]}) seed 0"
    _assert_trees_equal(params, jax.tree.map(lambda x: np.asarray(x)[2], state.params))
    _, params, meta = render.load_policy(run)
    assert meta["lane"] == 0
    _assert_trees_equal(params, jax.tree.map(lambda x: np.asarray(x)[0], state.params))


# ------------------------------------------------------------------------ plot
def test_plot_draws_one_curve_per_variant(sweep_run, tmp_path):
    run, _ = sweep_run
    with open(os.path.join(run, "metrics.csv"), newline="") as f:
        rows = list(csv.DictReader(f))
    got = plotting.curves([run], "loss/total")
    assert list(got) == LABELS  # in the variants' order
    for v, label in enumerate(LABELS):
        c = got[label]
        by_seed = np.asarray([[float(r["loss/total"]) for r in rows
                               if r["variant"] == str(v) and r["seed"] == s] for s in ("0", "1")])
        assert c["seeds"] == 2
        np.testing.assert_array_equal(c["x"], [PER_CALL, 2 * PER_CALL])
        np.testing.assert_allclose(c["mean"], by_seed.mean(0))
        np.testing.assert_allclose(c["min"], by_seed.min(0))
        np.testing.assert_allclose(c["max"], by_seed.max(0))
    # its metrics.csv is the same run; beside a run of another name, the labels say whose
    assert list(plotting.curves([os.path.join(run, "metrics.csv")], "loss/total")) == LABELS
    other = tmp_path / "other-s0"
    other.mkdir()
    (other / "metrics.csv").write_text("env_steps,loss/total\n128,1.0\n256,2.0\n")
    both = plotting.curves([run, str(other)], "loss/total")
    assert list(both) == ["other", *(f"push-ppo {label}" for label in LABELS)]
    out = tmp_path / "sweep.png"
    assert cli.main(["plot", run, "-o", str(out), "--metric", "loss/total", "--no-ylim"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
