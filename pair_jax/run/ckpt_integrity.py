"""Checkpoint integrity: digests recorded at save time, verified on restore.

Two records guard each checkpoint step directory:

* ``integrity`` (an orbax JSON item, so written inside the step before orbax
  finalises it: a half-written step never has one that matches): the sha256 of
  every saved array (its dtype, shape and host bytes) and of the ``meta`` item.
  Restoring recomputes them from the arrays it read, so data that loads is the
  data that was saved.
* ``files.sha256`` (written atomically once the step is complete): the sha256 of
  every file of the step (orbax's array data, metadata and manifests). Restoring
  checks them before orbax reads anything, so a damaged or missing file is named
  instead of surfacing as a TensorStore error or as silently changed values.

Arrays a process cannot see whole (several-process runs) are not hashed.
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Any

import numpy as np

FILES = "files.sha256"


def array_digest(x: Any) -> str | None:
    """sha256 of ``x``'s dtype, shape and bytes; None for an array not fully addressable."""
    if not getattr(x, "is_fully_addressable", True):
        return None
    a = np.ascontiguousarray(np.asarray(x))
    h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.data if a.size else b"")
    return h.hexdigest()


def json_digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()


def record(packed: dict[str, Any], meta: dict[str, Any]) -> dict[str, Any]:
    """The ``integrity`` item of a checkpoint of ``packed`` arrays and ``meta``."""
    return {"arrays": {k: array_digest(v) for k, v in packed.items()}, "meta": json_digest(meta)}


def damaged_arrays(packed: dict[str, Any], rec: dict[str, Any]) -> list[str]:
    """Names of the restored arrays whose digest differs from ``rec`` (or that it lacks)."""
    want = rec.get("arrays", {})
    bad = []
    for k, v in packed.items():
        got = array_digest(v)
        if k not in want or (got is not None and want[k] is not None and got != want[k]):
            bad.append(f"array {k}")
    bad += [f"array {k} (missing)" for k in sorted(set(want) - set(packed))]
    return bad


def _file_digest(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def _files(step_dir: str) -> list[str]:
    out = []
    for dirpath, _, names in os.walk(step_dir):
        for name in names:
            rel = os.path.relpath(os.path.join(dirpath, name), step_dir)
            if rel != FILES and not rel.startswith(FILES + "."):
                out.append(rel)
    return sorted(out)


def write_files_record(step_dir: str) -> None:
    """Writes ``files.sha256`` of a finalised step (atomically: tmp file, then rename)."""
    lines = [f"{_file_digest(os.path.join(step_dir, rel))}  {rel}\n" for rel in _files(step_dir)]
    # the record's own digest last, so that damage to it is named as such
    lines.append(f"{hashlib.sha256(''.join(lines).encode()).hexdigest()}  {FILES}\n")
    tmp = os.path.join(step_dir, f"{FILES}.tmp{os.getpid()}")
    with open(tmp, "w") as f:
        f.writelines(lines)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, os.path.join(step_dir, FILES))


def damaged_files(step_dir: str) -> list[str] | None:
    """Files of ``step_dir`` that differ from its ``files.sha256`` or are missing; None
    if the step has no such record (files added later are not orbax's, and ignored)."""
    path = os.path.join(step_dir, FILES)
    if not os.path.exists(path):
        return None
    want: dict[str, str] = {}
    try:
        with open(path, "rb") as f:
            lines = f.read().decode("ascii").splitlines(keepends=True)
        own = hashlib.sha256("".join(lines[:-1]).encode()).hexdigest()
        if not lines or lines[-1] != f"{own}  {FILES}\n":
            raise ValueError("own digest")
        for line in lines[:-1]:
            digest, rel = line.rstrip("\n").split("  ", 1)
            if len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest):
                raise ValueError(digest)
            want[rel] = digest
    except (ValueError, UnicodeDecodeError):
        return [f"file {FILES}"]
    bad = []
    present = set(_files(step_dir))
    for rel, digest in sorted(want.items()):
        if rel not in present:
            bad.append(f"file {rel} (missing)")
        elif _file_digest(os.path.join(step_dir, rel)) != digest:
            bad.append(f"file {rel}")
    return bad
