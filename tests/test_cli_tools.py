"""The CLI's tools: help, TensorBoard events, progress line, plot, render, bench.

One tiny Push run (the same shapes as tests/test_train.py's, so the two share their
compiled programs through the persistent cache) is trained through the CLI, cut
back to an earlier checkpoint as if killed before its last save, and resumed; the
other tests read its directory.
"""

import io
import json
import os
import shutil
import struct
import subprocess
import sys

import numpy as np
import pytest

from pair_jax import cli, render
from pair_jax.run import logs

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = [
    "--env", "push", "--scale", "cpu", "--algo", "ppo", "--ppo.num-envs", "8", "--ppo.unroll-length", "8",
    "--ppo.num-minibatches", "2", "--ppo.num-epochs", "2", "--network.policy-hidden", "32", "32",
    "--network.value-hidden", "32", "32", "--run.iterations-per-call", "2",
    "--run.checkpoint-every", "1", "--run.eval-every", "0", "--ppo.intrinsic-alpha", "0.5",
    "--run.name", "tiny",
]
PER_CALL = 2 * 8 * 8  # env steps per compiled call


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """``runs/tiny`` after 3 calls, its 3rd checkpoint deleted, then resumed to 3 calls."""
    runs = tmp_path_factory.mktemp("runs")
    args = TINY + ["--run.runs-dir", str(runs), "--run.total-env-steps", str(3 * PER_CALL)]
    assert cli.main(["train", *args]) == 0
    run = runs / "tiny"
    shutil.rmtree(run / "checkpoints" / "3")  # as if killed after logging call 3, before saving
    first_files = sorted(f for f in os.listdir(run) if f.startswith("events.out.tfevents."))
    assert cli.main(["train", *args]) == 0
    return run, first_files


# --------------------------------------------------------------------------- help
def test_help_lists_every_subcommand(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in ("train", "evaluate", "render", "bench", "plot"):
        assert f"  {name} " in out
    assert cli.main(["nope"]) == 2
    assert "unknown command 'nope'" in capsys.readouterr().err
    for name in ("render", "bench", "plot"):
        with pytest.raises(SystemExit) as e:
            cli.main([name, "--help"])
        assert e.value.code == 0
        assert f"usage: pair-jax {name}" in capsys.readouterr().out


def test_python_dash_m_is_the_cli():
    out = subprocess.run([sys.executable, "-m", "pair_jax", "--help"], capture_output=True,
                         text=True, cwd=ROOT, env=dict(os.environ, PYTHONPATH=ROOT), check=True)
    assert "render" in out.stdout and "bench" in out.stdout


# ------------------------------------------------------------------ progress line
def test_progress_line_shows_named_task_eval_and_curriculum_level():
    row = {"env_steps": 4096, "iteration": 3, "steps_per_s": 1234.0, "train_success": 0.25,
           "eval_success": 0.5, "eval_success_hard": 0.125, "curriculum/level": 2.0}
    line = logs.progress_line(row)
    assert "eval 0.500" in line and "eval hard 0.125" in line and "level 2" in line
    assert line.index("eval 0.500") < line.index("eval hard") < line.index("level")
    assert "level 1.75" in logs.progress_line({**row, "curriculum/level": 1.75})
    plain = logs.progress_line({k: row[k] for k in list(row)[:4]})
    assert "eval" not in plain and "level" not in plain


# ------------------------------------------------------------------- TensorBoard
def _read_events(path):
    """The ``Event`` protos of one event file (TFRecord: length, crc, data, crc)."""
    from tensorboardX.proto import event_pb2

    events = []
    with open(path, "rb") as f:
        while header := f.read(8):
            (length,) = struct.unpack("Q", header)
            f.read(4)
            data = f.read(length)
            f.read(4)
            events.append(event_pb2.Event.FromString(data))
    return events


def _scalars(run):
    """``{tag: [(step, value)]}`` as TensorBoard shows it: files in order, and a
    SessionLog START at step s drops everything logged before it at steps >= s."""
    from tensorboardX.proto import event_pb2

    out: dict[str, list] = {}
    for name in sorted(f for f in os.listdir(run) if f.startswith("events.out.tfevents.")):
        for ev in _read_events(run / name):
            if ev.HasField("session_log") and ev.session_log.status == event_pb2.SessionLog.START:
                out = {t: [(s, v) for s, v in pts if s < ev.step] for t, pts in out.items()}
            for val in ev.summary.value:
                out.setdefault(val.tag, []).append((ev.step, val.simple_value))
    return out


def test_tensorboard_events_have_the_metrics_and_resume_at_the_checkpoint(run_dir):
    run, first_files = run_dir
    files = sorted(f for f in os.listdir(run) if f.startswith("events.out.tfevents."))
    assert len(first_files) == 1 and len(files) == 2  # the resumed run adds a file
    scalars = _scalars(run)
    for tag in ("train_success", "steps_per_s", "iteration", "loss/total", "loss/policy",
                "entropy", "reward/env", "wall_s"):
        assert tag in scalars, sorted(scalars)
    assert "env_steps" not in scalars  # it is the step
    assert [s for s, _ in scalars["iteration"]] == [PER_CALL, 2 * PER_CALL, 3 * PER_CALL]
    assert [v for _, v in scalars["iteration"]] == [2.0, 4.0, 6.0]
    # the interrupted run's row at step 3 was logged twice; the resumed file purges it
    raw_steps = [e.step for e in _read_events(run / files[0]) if e.summary.value
                 and e.summary.value[0].tag == "iteration"]
    assert raw_steps == [PER_CALL, 2 * PER_CALL, 3 * PER_CALL]
    starts = [e.step for e in _read_events(run / files[1]) if e.HasField("session_log")]
    assert starts == [2 * PER_CALL + 1]
    # the CSV agrees with the events
    rows = (run / "metrics.csv").read_text().strip().splitlines()
    assert [int(r.split(",")[0]) for r in rows[1:]] == [PER_CALL, 2 * PER_CALL, 3 * PER_CALL]


def test_fresh_run_removes_stale_event_files(tmp_path):
    stale = tmp_path / "events.out.tfevents.1.old"
    stale.write_bytes(b"x")
    log = logs.TensorBoardLog(str(tmp_path), None)
    log.append({"env_steps": 10, "iteration": 1, "train_success": 0.5})
    log.close()
    names = os.listdir(tmp_path)
    assert "events.out.tfevents.1.old" not in names and len(names) == 1
    assert _scalars(tmp_path) == {"iteration": [(10, 1.0)], "train_success": [(10, 0.5)]}


# --------------------------------------------------------------------------- plot
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def test_plot_writes_a_png(run_dir, tmp_path, capsys):
    run, _ = run_dir
    out = tmp_path / "plots" / "success.png"
    assert cli.main(["plot", str(run), str(run / "metrics.csv"), "-o", str(out),
                     "--metric", "train_success", "--title", "tiny"]) == 0
    assert out.read_bytes()[:8] == PNG_SIGNATURE
    from PIL import Image

    with Image.open(out) as im:
        im.verify()
    with Image.open(out) as im:
        assert im.format == "PNG" and im.size[0] > 100 and im.size[1] > 100
    assert cli.main(["plot", str(run), "-o", str(tmp_path / "x.png"), "--metric", "nope"]) == 1
    assert "no run" in capsys.readouterr().err


def test_experiments_plot_is_a_wrapper(run_dir, tmp_path):
    run, _ = run_dir
    out = tmp_path / "w.png"
    subprocess.run([sys.executable, os.path.join(ROOT, "experiments", "plot.py"), str(run),
                    "-o", str(out), "--metric", "loss/total", "--no-ylim"], check=True,
                   capture_output=True)
    assert out.read_bytes()[:8] == PNG_SIGNATURE


def test_plot_without_matplotlib_says_how_to_install(monkeypatch, tmp_path):
    from pair_jax import plotting

    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    with pytest.raises(plotting.MissingDependency, match=r"pip install -e '.\[plot\]'"):
        plotting.plot([str(tmp_path)], str(tmp_path / "x.png"), "eval_success")


# ------------------------------------------------------------------------- render
@pytest.fixture(scope="module")
def gl():
    """MuJoCo's OpenGL backend, or a skip saying why none works here."""
    import mujoco

    try:
        backend = render.select_gl()
        r = render.make_renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 16, 16)
        r.close()
    except render.RenderError as e:
        pytest.skip(f"no OpenGL backend for MuJoCo's renderer on this machine "
                    f"(CI installs libosmesa6): {e}")
    return backend


def _host_episode(env, qpos_list, goal):
    import mujoco

    datas = []
    for qpos in qpos_list:
        d = mujoco.MjData(env.mj_model)
        d.qpos[:] = qpos
        mujoco.mj_forward(env.mj_model, d)
        datas.append(d)
    return datas


@pytest.mark.parametrize("marker", ["site", "scene"])
def test_goal_is_drawn_in_every_frame(gl, marker):
    import envs_mjx

    env = envs_mjx.make("push")
    qpos = np.array([0.2, 0.0, 0.0, 0.0])
    goals = np.array([[-0.15, 0.15], [0.15, -0.15]])
    eps = render.Episodes(data=[_host_episode(env, [qpos, qpos], g) for g in goals],
                          goals=goals, lengths=np.array([1, 1]), success=np.array([False, True]))
    frames = render.draw(env, eps, width=96, height=80, marker=marker, hold=1)
    assert len(frames) == 6 and frames[0].shape == (80, 96, 3) and frames[0].dtype == np.uint8
    a, b = frames[0].astype(int), frames[3].astype(int)  # first frames: no border
    # same physics, different goal: the frames differ, and the goal pixels are green
    moved = np.abs(a - b).sum(-1) > 30
    assert moved.sum() > 20
    green_a = (a[..., 1] > a[..., 0] + 30) & (a[..., 1] > a[..., 2] + 30)
    green_b = (b[..., 1] > b[..., 0] + 30) & (b[..., 1] > b[..., 2] + 30)
    assert green_a.sum() > 10 and green_b.sum() > 10
    ya, xa = np.argwhere(green_a).mean(0)
    yb, xb = np.argwhere(green_b).mean(0)
    assert xa < xb and ya < yb  # goal 1 at (-x, +y): left and far (up); goal 2 right and near
    # the last frame of an episode has a border: red for a failure, green for a success
    assert tuple(frames[1][0, 0]) == tuple(frames[2][0, 0]) == (220, 40, 40)
    assert tuple(frames[4][0, 0]) == tuple(frames[5][0, 0]) == (40, 200, 40)
    assert tuple(frames[0][0, 0]) != (220, 40, 40)


@pytest.mark.slow  # over a minute on 2 cores: make test-all runs it
@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # imageio's ffmpeg reader
def test_render_writes_videos_with_the_expected_frame_count(gl, run_dir, tmp_path, capsys):
    run, _ = run_dir
    hold, episodes, cap = 2, 2, 5
    mp4 = tmp_path / "v.mp4"
    res = render.render(str(run), str(mp4), episodes=episodes, max_steps=cap, width=64,
                        height=48, hold=hold, backend=gl, log=io.StringIO())
    assert len(res["lengths"]) == episodes and all(1 <= n <= cap for n in res["lengths"])
    expected = sum(n + 1 + hold for n in res["lengths"])
    assert res["frames"] == expected and res["fps"] == pytest.approx(20.0)
    if render.mp4_available():
        import imageio.v2 as imageio

        assert res["path"] == str(mp4)
        with imageio.get_reader(str(mp4)) as reader:
            assert reader.count_frames() == expected
            assert reader.get_data(0).shape == (48, 64, 3)
    else:
        assert res["path"].endswith(".gif")
    # through the CLI, from one checkpoint directory, to a GIF
    gif = tmp_path / "v.gif"
    assert cli.main(["render", str(run / "checkpoints" / "1"), "-o", str(gif), "--episodes",
                     str(episodes), "--max-steps", str(cap), "--width", "64", "--height", "48",
                     "--hold", str(hold), "--fps", "10"]) == 0
    out = capsys.readouterr().out
    assert "checkpoint 1 at 128 env steps" in out and f"wrote {gif}" in out
    lengths = [int(line.split("after ")[1].split()[0]) for line in out.splitlines()
               if line.startswith("episode ")]
    from PIL import Image

    with Image.open(gif) as im:
        assert im.format == "GIF" and im.size == (64, 48)
        durations = []
        for i in range(im.n_frames):  # identical consecutive frames are merged, durations added
            im.seek(i)
            durations.append(im.info["duration"])
    assert sum(durations) == 100 * sum(n + 1 + hold for n in lengths)


def test_render_refuses_what_is_not_a_run(tmp_path, capsys):
    assert cli.main(["render", str(tmp_path)]) == 1
    assert "neither a run directory" in capsys.readouterr().err


# -------------------------------------------------------------------------- bench
def test_bench_runs_at_tiny_size(tmp_path, capsys):
    rc = cli.main(["bench", "--env", "push", "--scale", "cpu", "--num-envs", "8", "--unroll", "8",
                   "--iterations", "2", "--minibatches", "2", "--epochs", "2", "--hidden", "32",
                   "32", "--physics-steps", "4", "--repeats", "1", "--in-process",
                   "--out", str(tmp_path)])
    assert rc == 0
    assert "e2e PPO" in capsys.readouterr().out
    (name,) = os.listdir(tmp_path)
    record = json.loads((tmp_path / name).read_text())
    (row,) = record["rows"]
    assert row["num_envs"] == 8 and row["batch"] == 64 and row["policy_hidden"] == [32, 32]
    assert row["physics_steps_per_s"] > 0 and row["e2e_steps_per_s"] > 0
    assert record["platform"] == "cpu"
