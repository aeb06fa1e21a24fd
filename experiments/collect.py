"""File what a GPU command of the queue brought back (``experiments/QUEUE.md``).

Usage:
  python experiments/collect.py FILES_AT antmaze-fig7 --tag s0-1          # file it
  python experiments/collect.py FILES_AT antmaze-fig7 --tag s0-1 --report # and rebuild the report

``FILES_AT`` is the folder the device tool copied ``$OUT`` to. What lands where, under
``--root`` (the repository):

- ``ckpt.tgz`` (``tar czf $OUT/ckpt.tgz -C $OUT ckpt``): its ``ckpt/<file>.pair`` into
  ``experiments/results/<experiment>/ckpt/``, what the chains continue from (a
  ``<file>.pair`` sent on its own, ``pair-jax export -o $OUT/<file>.pair``, too);
- ``metrics.tgz`` (``<run>.seed<k>/metrics.csv`` and ``levels.csv`` of the run directories):
  ``<run>.seed<k>-metrics.csv`` / ``-levels.csv`` beside them;
- ``log.txt`` as ``log-<tag>.txt`` and the runner's ``<experiment>.json`` as
  ``<experiment>-<tag>.json`` (the device's own report: its card and versions);
- ``jax-cache.tgz`` (``SAVE_CACHE=1``) as ``.gpucache/jax-cache.tgz``, to carry next time;
- ``bc-loop-*.json`` and ``phase-split-*.json`` into ``benchmarks/results/``;
- ``<experiment>-job.tgz`` (``PACK=1 bash experiments/gpu_job.sh ...``: all of the job's
  files in one, for a command of several jobs) is unpacked and filed the same way.

The runner's CSV / PNG of the command are not copied: ``--report`` rebuilds them on this
machine from every portable file of the experiment (``run.py ... --time-budget 0``), so the
report holds every run, not only the command's. A tar member that is not a plain file of
a plain name is refused, and nothing of that tarball is written.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tarfile
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_NAME = re.compile(r"^[A-Za-z0-9_-][A-Za-z0-9_.-]*$")  # no "..", no hidden file
_BENCH = re.compile(r"^(bc-loop|phase-split)-[A-Za-z0-9_.-]+\.json$")


def _members(tar: tarfile.TarFile, allowed, shape: str) -> list[tuple[tarfile.TarInfo, list[str]]]:
    """Every plain file of ``tar`` as ``(member, parts)``, its path's plain parts (a leading
    ``./`` dropped) such that ``allowed(parts)``; anything else raises ``ValueError`` naming
    it and ``shape``, before a byte is written. Folders are skipped."""
    out = []
    for m in tar.getmembers():
        parts = [p for p in m.name.split("/") if p not in ("", ".")]
        if m.isdir():
            continue
        if not (m.isfile() and parts and all(_NAME.match(p) for p in parts) and allowed(parts)):
            raise ValueError(f"{tar.name}: member {m.name!r} is not a plain file {shape}: "
                             "nothing of it was written")
        out.append((m, parts))
    return out


def _write(tar: tarfile.TarFile, member: tarfile.TarInfo, dest: str) -> str:
    os.makedirs(os.path.dirname(dest), exist_ok=True)
    with tar.extractfile(member) as src, open(dest, "wb") as dst:
        shutil.copyfileobj(src, dst)
    return dest


def _copy(src: str, dest: str) -> str:
    os.makedirs(os.path.dirname(dest), exist_ok=True)
    shutil.copyfile(src, dest)
    return dest


def _unpack_job(path: str, into: str) -> None:
    """``PACK=1``'s ``<experiment>-job.tgz`` into the folder ``into``: its plain files at
    the top and ``ckpt/<file>``."""
    with tarfile.open(path) as tar:
        for m, parts in _members(tar, lambda p: len(p) == 1 or (len(p) == 2 and p[0] == "ckpt"),
                                 "<name> or ckpt/<name>"):
            _write(tar, m, os.path.join(into, *parts))


def collect(files_at: str, experiment: str, tag: str, root: str = ROOT) -> list[str]:
    """File ``files_at``'s files (the module's doc says where); the paths written."""
    if not _NAME.match(tag):
        raise ValueError(f"--tag {tag!r}: letters, digits, '-', '_' and '.' only")
    if not os.path.isdir(files_at):
        raise FileNotFoundError(f"{files_at}: no such folder (the device tool's files_at)")
    job = os.path.join(files_at, f"{experiment}-job.tgz")
    if os.path.isfile(job):  # PACK=1: the job's files in one, the cache beside it
        with tempfile.TemporaryDirectory() as unpacked:
            _unpack_job(job, unpacked)
            cache = os.path.join(files_at, "jax-cache.tgz")
            if os.path.isfile(cache):
                _copy(cache, os.path.join(unpacked, "jax-cache.tgz"))
            return collect(unpacked, experiment, tag, root)
    results = os.path.join(root, "experiments", "results", experiment)
    written: list[str] = []
    ckpt = os.path.join(files_at, "ckpt.tgz")
    if os.path.isfile(ckpt):
        with tarfile.open(ckpt) as tar:
            for m, (_, name) in _members(tar, lambda p: len(p) == 2 and p[0] == "ckpt",
                                         "ckpt/<name>"):
                written.append(_write(tar, m, os.path.join(results, "ckpt", name)))
    metrics = os.path.join(files_at, "metrics.tgz")
    if os.path.isfile(metrics):
        with tarfile.open(metrics) as tar:
            for m, (run, name) in _members(tar, lambda p: len(p) == 2, "<run>/<name>"):
                stem, ext = os.path.splitext(name)
                written.append(_write(tar, m, os.path.join(results, f"{run}-{stem}{ext}")))
    # a portable file sent on its own, or a job's ckpt/ folder (unpacked)
    for folder in (files_at, os.path.join(files_at, "ckpt")):
        for name in sorted(os.listdir(folder)) if os.path.isdir(folder) else ():
            if name.endswith(".pair") and _NAME.match(name):
                written.append(_copy(os.path.join(folder, name),
                                     os.path.join(results, "ckpt", name)))
    copies = {"log.txt": os.path.join(results, f"log-{tag}.txt"),
              f"{experiment}.json": os.path.join(results, f"{experiment}-{tag}.json"),
              "jax-cache.tgz": os.path.join(root, ".gpucache", "jax-cache.tgz")}
    for name in sorted(os.listdir(files_at)):
        if name in copies:
            written.append(_copy(os.path.join(files_at, name), copies[name]))
        elif _BENCH.match(name):
            written.append(_copy(os.path.join(files_at, name),
                                 os.path.join(root, "benchmarks", "results", name)))
    return written


def report_runs(ckpt_dir: str) -> list[str]:
    """The run names of the portable files in ``ckpt_dir`` (``<run>.seed<k>.pair``,
    ``<run>.pair``, a group's ``a__b.pair``), sorted."""
    runs = set()
    for name in os.listdir(ckpt_dir) if os.path.isdir(ckpt_dir) else ():
        if name.endswith(".pair"):
            stem = re.sub(r"\.seed\d+$", "", name[: -len(".pair")])
            runs.update(stem.split("__"))
    return sorted(runs)


def rebuild_report(experiment: str, root: str = ROOT) -> int:
    """``run.py <experiment> --runs <every run with a file> --time-budget 0``: the report's
    CSV / PNG / JSON from the portable files, on this machine."""
    results = os.path.join(root, "experiments", "results", experiment)
    runs = report_runs(os.path.join(results, "ckpt"))
    if not runs:
        print(f"no portable file in {results}/ckpt: no report", file=sys.stderr)
        return 1
    with tempfile.TemporaryDirectory() as runs_dir:
        cmd = [sys.executable, os.path.join(root, "experiments", "run.py"), experiment,
               "--runs", *runs, "--resume-from", os.path.join(results, "ckpt"),
               "--time-budget", "0", "--out", results, "--runs-dir", runs_dir]
        print("+", " ".join(cmd))
        return subprocess.call(cmd, cwd=root)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("files_at", help="the folder the device tool copied $OUT to")
    p.add_argument("experiment", help="the experiment of experiments/run.py the command ran")
    p.add_argument("--tag", required=True,
                   help="names this command's log and device report (log-<tag>.txt)")
    p.add_argument("--report", action="store_true",
                   help="then rebuild the experiment's CSV / PNG / JSON from its portable files")
    p.add_argument("--root", default=ROOT, help="the repository to file into")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        written = collect(args.files_at, args.experiment, args.tag, args.root)
    except (ValueError, FileNotFoundError, tarfile.TarError) as e:
        print(f"collect: {e}", file=sys.stderr)
        return 2
    for path in written:
        print(os.path.relpath(path, args.root))
    if not written:
        print(f"collect: nothing to file in {args.files_at}", file=sys.stderr)
    return rebuild_report(args.experiment, args.root) if args.report else 0


if __name__ == "__main__":
    sys.exit(main())
