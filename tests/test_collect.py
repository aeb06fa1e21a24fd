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
    return out


def test_files_land_where_the_queue_keeps_them(tmp_path):
    root = tmp_path / "repo"
    assert collect.main([str(_files_at(tmp_path)), "antmaze-fig7", "--tag", "p-1",
                         "--root", str(root)]) == 0
    res = root / "experiments" / "results" / "antmaze-fig7"
    assert (res / "ckpt" / "ppo.seed1.pair").read_bytes() == b"P1"
    assert (res / "ckpt" / "ppo.seed2.pair").read_bytes() == b"P2"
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
