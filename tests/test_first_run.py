"""A newcomer's first run: PAIR by default, the first line (scale, compilation), the ETA
without compilation, the last lines (what was reached, what next), and (slow) that the
CPU preset of Push learns."""

import io
import math
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pair_jax import cli, config, presets, sweep
from pair_jax.run import logs
from pair_jax.run import loop


# --------------------------------------------------------------- PAIR by default
def test_pair_is_the_default_and_ppo_one_flag_away():
    assert config.TrainConfig().algo == "pair"
    for env in ("push", "antmaze", "stacking"):
        for scale in ("cpu", "gpu"):
            assert presets.preset(env, scale).algo == "pair", (env, scale)
    cfg = cli.parse_train_args(["--env", "push", "--scale", "cpu"])
    assert cfg.algo == "pair" and cfg.run_name() == "push-pair-s0"
    assert cli.parse_train_args(["--env", "push", "--scale", "cpu", "--algo", "ppo"]).algo == "ppo"


# ------------------------------------------------------------------- first line
def test_first_line_names_the_cpu_smoke_preset_and_what_the_gpu_one_needs():
    for env in ("antmaze", "stacking"):
        cfg = presets.preset(env, "cpu")
        line = cli.scale_line(cfg, "cpu", gpu_found=False)
        p, g = cfg.ppo, presets.preset(env, "gpu")
        assert line.startswith(f"[{env}] pair | no GPU found: a small CPU smoke preset "
                               f"({p.num_envs} envs x {p.unroll_length} steps per PPO "
                               f"iteration, {cfg.run.total_env_steps:,} samples)"), line
        assert (f"--scale gpu: {g.ppo.num_envs} envs x {g.ppo.unroll_length} steps per PPO "
                f"iteration, {g.run.total_env_steps:,} samples) needs a CUDA GPU") in line
    push = cli.scale_line(presets.preset("push", "cpu"), "cpu", gpu_found=False)
    assert push.startswith("[push] pair | no GPU found: the CPU preset (64 envs x 32 steps")
    assert "smoke" not in push
    gpu = cli.scale_line(presets.preset("antmaze", "gpu"), "gpu", gpu_found=True)
    assert gpu == ("[antmaze] pair | a GPU found: the paper-scale GPU preset (4096 envs x 64 "
                   "steps per PPO iteration, 200,000,000 samples)")


def test_train_prints_the_scale_line_before_anything_compiles(monkeypatch, capsys, tmp_path):
    called = []

    def fake_train(cfg):
        called.append(capsys.readouterr().out)  # what was printed before training began
        return {"metrics": {}, "run_dir": str(tmp_path / "r")}

    monkeypatch.setattr(loop, "train", fake_train)
    monkeypatch.setattr(cli, "_default_scale", lambda: "cpu")
    assert cli.main(["train", "--env", "antmaze", "--run.runs-dir", str(tmp_path)]) == 0
    assert called[0].splitlines()[0].startswith("[antmaze] pair | no GPU found: a small CPU "
                                                "smoke preset")


# ---------------------------------------------------------- compilation and ETA
def test_union_seconds_counts_nested_spans_once():
    assert logs.union_seconds([]) == 0.0
    assert logs.union_seconds([(5.0, 12.0), (0.0, 10.0), (2.0, 3.0), (20.0, 21.0)]) == 13.0


def test_eta_leaves_out_compilation():
    # 20,480 of 204,800 steps in 70 s, 50 s of them compiling: 20 s per 20,480 steps
    assert logs.eta_seconds(70.0, 50.0, 20_480, 184_320) == pytest.approx(180.0)
    assert logs.eta_seconds(70.0, 0.0, 20_480, 184_320) == pytest.approx(630.0)
    assert logs.eta_seconds(10.0, 2.0, 100, 0) == 0.0
    assert math.isinf(logs.eta_seconds(10.0, 2.0, 0, 100))


def test_compile_clock_counts_a_compile_and_stops_when_closed():
    clock = logs.CompileClock()
    jax.jit(lambda x: jnp.sin(x) * 3.0 + 1.0)(jnp.ones(17)).block_until_ready()
    seen = clock.seconds()
    assert seen > 0
    clock.close()
    jax.jit(lambda x: jnp.cos(x) * 5.0 - 2.0)(jnp.ones(19)).block_until_ready()
    assert clock.seconds() == seen


class _FakeClock:
    """Wall clock and compile clock of a fake run: time moves only inside its step."""

    def __init__(self):
        self.now, self.compiled = 1000.0, 0.0

    def time(self):
        return self.now

    def seconds(self):
        return self.compiled


class _FakeTrainer:
    """1000 env steps a call: the first call takes 60 s, 50 of them compiling; later 10 s."""

    env = SimpleNamespace(tasks={})
    curriculum = None
    lanes = [sweep.Lane(variant=0, seed=0)]
    variants = [{}]
    num_seeds = 1

    def __init__(self, clock):
        self.clock = clock
        self.program = self  # the run's compiled step, faked

    def step(self, ts, total):
        first = int(ts.env_steps) == 0
        self.clock.now += 60.0 if first else 10.0
        self.clock.compiled += 50.0 if first else 0.0
        ts = SimpleNamespace(env_steps=np.int32(ts.env_steps + 1000),
                             iteration=np.int32(ts.iteration + 1))
        metrics = {"successes": np.array([1.0]), "episodes": np.array([4.0]),
                   "finite_obs": np.array([True]), "finite_params": np.array([True])}
        return ts, metrics, np.ones(1, bool)


def test_progress_eta_and_first_line_compilation_on_fake_timings(monkeypatch):
    clock = _FakeClock()
    monkeypatch.setattr(loop, "time", clock)
    cfg = config.replace(config.TrainConfig(), **{"run.total_env_steps": 4000,
                                                  "run.eval_every": 0, "run.name": "x"})
    out = io.StringIO()
    ts = SimpleNamespace(env_steps=np.int32(0), iteration=np.int32(0))
    ckpt = SimpleNamespace(save=lambda *a: None)  # the Checkpointer, faked
    run = loop.start(loop.Run(cfg, _FakeTrainer(clock), ckpt, "unused", out, clock,
                              logs.NullLog(), [logs.NullLog()]), ts)
    loop.run_to_end(run, ts)
    etas = [line.split("| ETA ")[1] for line in out.getvalue().splitlines()]
    # call 1: 10 s of work for 1000 steps, 3000 left; then 20 s / 2000, 30 s / 3000, done
    assert etas == ["0m30s (compilation 50s, not counted)", "0m20s", "0m10s", "0m00s"]


# -------------------------------------------------------------------- last lines
def test_last_lines_say_what_was_reached_and_what_next():
    cfg = presets.preset("push", "cpu")
    result = {"run_dir": "runs/push-pair-s0",
              "metrics": {"env_steps": 204_800, "eval_success": 0.984, "train_success": 0.869}}
    lines = cli.finish_lines(cfg, result, 171.4)
    assert lines[0] == ("[push-pair-s0] done in 171s: 204,800 env steps, evaluation success "
                        "0.984 on 64 fresh tasks, train success 0.869")
    text = "\n".join(lines[1:])
    for part in ("evaluate runs/push-pair-s0", "render runs/push-pair-s0 -o push.mp4",
                 "plot runs/push-pair-s0 -o push.png", 'make train ENV=push ARGS="--scale gpu"'):
        assert part in text, part
    assert "nothing left to run" in cli.finish_lines(cfg, {"run_dir": "r", "metrics": {}}, 1)[0]


# ---------------------------------------------------------------------- learning
@pytest.mark.slow
def test_push_cpu_preset_learns(tmp_path):
    """What `make train ENV=push` runs on a CPU: PAIR reaches evaluation success >= 0.8."""
    cfg = config.replace(presets.preset("push", "cpu"),
                         **{"run.runs_dir": str(tmp_path), "run.progress": False})
    assert cfg.algo == "pair"
    metrics = loop.train(cfg, out=io.StringIO())["metrics"]
    assert metrics["env_steps"] >= cfg.run.total_env_steps
    # seed 0 (the default; AMD EPYC 2-core CPU, 2026-12-15, README): 0.969 on 64 tasks; the
    # bound leaves 0.17, 8 binomial standard deviations of 64 evaluation episodes at 0.97;
    # other seeds' spread is not measured
    assert metrics["eval_success"] >= 0.8, metrics


# ------------------------------------------------------------------ clean output
def test_a_refused_checkpoint_leaves_no_event_loop_is_closed_behind(tmp_path, monkeypatch):
    """A restore that fails mid-read (orbax gives up on the other reads and closes its
    event loop) must not print 'Event loop is closed' later, from tensorstore's thread."""
    import gc
    import os
    import sys
    import time

    from pair_jax.run.ckpt import CheckpointError, Checkpointer

    seen = []
    monkeypatch.setattr(sys, "unraisablehook", seen.append)
    cfg = presets.preset("push", "cpu")
    state = {f"a{i}": jnp.full((64, 300 + i), float(i)) for i in range(60)}
    abstract = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype,
                                                           sharding=a.sharding), state)
    ckpt = Checkpointer(str(tmp_path / "ck"), 1)
    ckpt.save(1, state, cfg.to_dict(), {"calls": 1, "env_steps": 0})
    ckpt.close()
    files = [os.path.join(d, f) for d, _, fs in sorted(os.walk(tmp_path / "ck" / "1" / "state"))
             for f in sorted(fs) if not f.startswith("_") and "manifest" not in f]
    for path in files[2::3]:  # a third of the data files
        with open(path, "wb") as f:
            f.write(b"garbage")
    for _ in range(4):  # the race is lost most times; without the fix: dozens of them
        ckpt = Checkpointer(str(tmp_path / "ck"), 1)
        with pytest.raises(CheckpointError):
            ckpt.restore(1, abstract, cfg)
        ckpt.close()
        time.sleep(0.3)
        gc.collect()
    closed = [u for u in seen if "Event loop is closed" in str(u.exc_value)]
    assert not closed, closed
