"""experiments/collect.py: a GPU command's files land where the queue keeps them, a
tarball with an unsafe member writes nothing, and the report is rebuilt over every run."""

from __future__ import annotations

import importlib.util
import io
import os
import tarfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_spec = importlib.util.spec_from_file_location("collect", os.path.join(ROOT, "experiments", "collect.py"))
collect = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(collect)


def _tgz(path, files: dict[str, bytes]) -> None:
    with tarfile.open(path, "w:gz") as tar:
        for name, data in files.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))


def _files_at(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    _tgz(out / "ckpt.tgz", {"ckpt/ppo.seed1.pair": b"P1", "ckpt/ppo.seed2.pair": b"P2"})
    _tgz(out / "metrics.tgz", {"ppo.seed1/metrics.csv": b"m1", "./ppo.seed1/levels.csv": b"l1"})
    (out / "log.txt").write_text("log")
    (out / "antmaze-fig7.json").write_text("{}")
    (out / "antmaze-fig7.csv").write_text("the command's own report: rebuilt, not copied")
    (out / "jax-cache.tgz").write_bytes(b"cache")
    (out / "bc-loop-h100.json").write_text("{}")
    (out / "ppo.seed0.pair").write_bytes(b"P0")  # exported on its own
    return out


def test_files_land_where_the_queue_keeps_them(tmp_path):
    root = tmp_path / "repo"
    assert collect.main([str(_files_at(tmp_path)), "antmaze-fig7", "--tag", "p-1",
                         "--root", str(root)]) == 0
    res = root / "experiments" / "results" / "antmaze-fig7"
    assert (res / "ckpt" / "ppo.seed1.pair").read_bytes() == b"P1"
    assert (res / "ckpt" / "ppo.seed2.pair").read_bytes() == b"P2"
    assert (res / "ckpt" / "ppo.seed0.pair").read_bytes() == b"P0"
    assert (res / "ppo.seed1-metrics.csv").read_bytes() == b"m1"
    assert (res / "ppo.seed1-levels.csv").read_bytes() == b"l1"
    assert (res / "log-p-1.txt").read_text() == "log"
    assert (res / "antmaze-fig7-p-1.json").read_text() == "{}"
    assert not (res / "antmaze-fig7.csv").exists()
    assert (root / ".gpucache" / "jax-cache.tgz").read_bytes() == b"cache"
    assert (root / "benchmarks" / "results" / "bc-loop-h100.json").exists()


def test_an_unsafe_member_writes_nothing_of_its_tarball(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    _tgz(out / "ckpt.tgz", {"ckpt/ppo.seed1.pair": b"P1", "ckpt/../../evil.pair": b"x"})
    root = tmp_path / "repo"
    assert collect.main([str(out), "antmaze-fig7", "--tag", "t", "--root", str(root)]) == 2
    assert "evil" in capsys.readouterr().err
    assert not (root / "experiments").exists() and not (tmp_path / "evil.pair").exists()
    _tgz(out / "ckpt.tgz", {"ckpt/ppo.seed1.pair": b"P1", "ckpt/..": b"x"})
    assert collect.main([str(out), "antmaze-fig7", "--tag", "t", "--root", str(root)]) == 2
    assert not (root / "experiments").exists()
    assert collect.main([str(out), "antmaze-fig7", "--tag", "bad/tag", "--root", str(root)]) == 2
    assert collect.main([str(tmp_path / "none"), "antmaze-fig7", "--tag", "t"]) == 2


def test_the_report_is_rebuilt_over_every_run_with_a_file(tmp_path, monkeypatch):
    ckpt = tmp_path / "experiments" / "results" / "antmaze-fig8" / "ckpt"
    ckpt.mkdir(parents=True)
    for name in ("pair.seed0.pair", "pair.seed1.pair", "pair__pair_no_rint.seed0.pair",
                 "gcsl.pair", "notes.txt"):
        (ckpt / name).write_bytes(b"")
    assert collect.report_runs(str(ckpt)) == ["gcsl", "pair", "pair_no_rint"]
    calls = []
    monkeypatch.setattr(collect.subprocess, "call", lambda cmd, cwd: calls.append(cmd) or 0)
    assert collect.rebuild_report("antmaze-fig8", str(tmp_path)) == 0
    cmd = calls[0]
    assert cmd[2:7] == ["antmaze-fig8", "--runs", "gcsl", "pair", "pair_no_rint"]
    assert cmd[cmd.index("--time-budget") + 1] == "0"
    assert cmd[cmd.index("--resume-from") + 1] == str(ckpt)
    assert collect.rebuild_report("push-fig5", str(tmp_path)) == 1  # no file: no report


def test_a_packed_job_is_one_file_and_files_like_the_rest(tmp_path):
    """``PACK=1 bash experiments/gpu_job.sh`` (here the runner's --report-only over a run
    directory, on the CPU) leaves one ``<experiment>-job.tgz``; collect files its log,
    report JSON and the run's metrics and levels CSVs."""
    import subprocess
    import sys

    runs = tmp_path / "runs" / "push-fig5" / "ppo"
    runs.mkdir(parents=True)
    (runs / "metrics.csv").write_text("env_steps,wall_s,steps_per_s,eval_success\n100,1.0,100,0.5\n")
    (runs / "levels.csv").write_text("env_steps,level\n")
    out = tmp_path / "out"
    out.mkdir()
    env = {**os.environ, "PACK": "1", "OUT": str(out), "WHEELS": str(tmp_path / "no-wheels"),
           "PAIR_JAX_CACHE": str(tmp_path / "cache"),
           "PATH": os.path.dirname(sys.executable) + os.pathsep + os.environ["PATH"]}
    done = subprocess.run(["bash", os.path.join(ROOT, "experiments", "gpu_job.sh"), "push-fig5",
                           "--report-only", "--runs-dir", str(tmp_path / "runs")],
                          env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    assert sorted(os.listdir(out)) == ["push-fig5-job.tgz"]
    root = tmp_path / "repo"
    assert collect.main([str(out), "push-fig5", "--tag", "j-1", "--root", str(root)]) == 0
    res = root / "experiments" / "results" / "push-fig5"
    assert (res / "ppo-metrics.csv").read_text().startswith("env_steps,wall_s")
    assert (res / "ppo-levels.csv").exists() and (res / "push-fig5-j-1.json").exists()
    assert "wrote" in (res / "log-j-1.txt").read_text()
    assert not (res / "push-fig5.csv").exists()  # rebuilt by --report, not copied


def test_a_job_file_with_its_portable_files_and_an_unsafe_one(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    _tgz(out / "antmaze-fig7-job.tgz", {"./ckpt/ppo.seed1.pair": b"P1", "./log.txt": b"log"})
    (out / "jax-cache.tgz").write_bytes(b"cache")
    root = tmp_path / "repo"
    assert collect.main([str(out), "antmaze-fig7", "--tag", "j", "--root", str(root)]) == 0
    res = root / "experiments" / "results" / "antmaze-fig7"
    assert (res / "ckpt" / "ppo.seed1.pair").read_bytes() == b"P1"
    assert (res / "log-j.txt").read_text() == "log"
    assert (root / ".gpucache" / "jax-cache.tgz").read_bytes() == b"cache"
    _tgz(out / "antmaze-fig7-job.tgz", {"ckpt/ppo.seed1.pair": b"X", "runs/a/b.csv": b"x"})
    root2 = tmp_path / "repo2"
    assert collect.main([str(out), "antmaze-fig7", "--tag", "j", "--root", str(root2)]) == 2
    assert not root2.exists()
