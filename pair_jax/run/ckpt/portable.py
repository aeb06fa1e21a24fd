"""The portable checkpoint: one small file per run, to continue it anywhere.

One file (``export`` / ``load``) of what a run learned: parameters, optimiser states,
observation statistics, the curriculum, counters, RNG and the config, with the run's
CSVs so far; no env physics, episodes in progress, stores or replay buffer, so a run
resumed from it (``run.resume_from``) starts fresh tasks in every env, on any machine
and device count. Layout::

    b"PAIRJAX-PORTABLE\\n" | 8-byte little-endian header length | header JSON | payload

The payload is an ``.npz`` of the kept leaves keyed by tree path; the header holds the
format version, config, counters, logs, the payload's length and a sha256 of header and
payload: a truncated, corrupted or foreign file is refused (``PortableError``).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import pathlib
import struct
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pair_jax.blocks import sharding
from pair_jax.blocks.sharding import dotted, place, to_host, under
from pair_jax.config import TrainConfig
from pair_jax.run.ckpt import store
from pair_jax.run.ckpt.store import CheckpointError

MAGIC = b"PAIRJAX-PORTABLE\n"
FORMAT_VERSION = 1
SUFFIX = ".pair"
NOT_PORTABLE = ("env_state", "assembler", "demos.data", "demos.valid", "failures.data",
                "failures.valid", "replay")
"""tree paths (dotted prefixes) a portable file leaves out: per-env and per-episode data"""
LOGS = ("metrics.csv", "levels.csv")
"""logs of the run directory carried in the file (restored where the run has none)"""
PORTABLE_RESUMABLE = {"run.name", "run.resume_from", "run.export_every"}
"""config fields a portable resume may change besides the full checkpoint's"""


class PortableError(CheckpointError):
    """A portable checkpoint that cannot be read or used for the requested run."""


def run_file(cfg: TrainConfig) -> str:
    """Where ``run.export_every`` writes a run's portable file: ``runs/<name>/<name>.pair``."""
    return os.path.join(cfg.run.runs_dir, cfg.run_name(), cfg.run_name() + SUFFIX)


def _digest(header: dict, payload: bytes) -> str:
    h = hashlib.sha256(json.dumps(header, sort_keys=True).encode())
    h.update(payload)  # not joined to the header's bytes: no copy of the payload
    return h.hexdigest()


def export(path: str, state: Any, cfg: TrainConfig, counters: dict[str, Any],
           run_dir: str | None = None, logs: dict[str, str] | None = None) -> int:
    """Writes the portable file of ``state`` to ``path`` (a temporary file, renamed); it
    carries ``logs`` (name -> text), else ``run_dir``'s. Returns its size in bytes."""
    leaves = {jax.tree_util.keystr(p): to_host(x) for p, x in
              jax.tree_util.tree_flatten_with_path(state)[0] if not under(dotted(p), NOT_PORTABLE)}
    buf = io.BytesIO()
    np.savez(buf, **{f"a{i}": v for i, v in enumerate(leaves.values())})
    payload = buf.getvalue()
    header = {"format_version": FORMAT_VERSION, "config": cfg.to_dict(), "counters": counters,
              "keys": list(leaves), "payload_bytes": len(payload),
              "logs": (read_logs(run_dir) if logs is None and run_dir else logs) or {}}
    header["sha256"] = _digest(header, payload)
    head = json.dumps(header).encode()
    data = MAGIC + struct.pack("<Q", len(head)) + head + payload
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp-{os.getpid()}"
    pathlib.Path(tmp).write_bytes(data)
    os.replace(tmp, path)
    return len(data)


def load(path: str) -> tuple[dict, dict[str, np.ndarray]]:
    """``(header, leaves)`` of a portable file; ``PortableError`` if it is not one, is
    truncated or corrupted, or has another format version."""
    try:
        data = pathlib.Path(path).read_bytes()
    except OSError as e:
        raise PortableError(f"portable checkpoint {path}: {e.strerror}") from None
    if not data.startswith(MAGIC):
        raise PortableError(f"{path} is not a pair-jax portable checkpoint (no header)")
    n = len(MAGIC)
    try:
        (size,) = struct.unpack("<Q", data[n:n + 8])
        header = json.loads(data[n + 8:n + 8 + size])
    except (struct.error, ValueError):
        raise PortableError(f"portable checkpoint {path} is truncated or corrupted "
                            "(unreadable header)") from None
    if header.get("format_version") != FORMAT_VERSION:
        raise PortableError(f"portable checkpoint {path} has format version "
                            f"{header.get('format_version')!r}; this pair-jax reads "
                            f"version {FORMAT_VERSION}")
    payload = data[n + 8 + size:]
    if len(payload) != header.get("payload_bytes"):
        raise PortableError(f"portable checkpoint {path} is truncated: {len(payload)} of "
                            f"{header.get('payload_bytes')} payload bytes")
    want = header.pop("sha256", None)
    if _digest(header, payload) != want:
        raise PortableError(f"portable checkpoint {path} is corrupted (sha256 differs)")
    with np.load(io.BytesIO(payload)) as z:
        return header, {k: z[f"a{i}"] for i, k in enumerate(header["keys"])}


def check_config(path: str, header: dict, cfg: TrainConfig) -> None:
    """``PortableError`` listing the fields where ``cfg`` differs from the file's config
    beyond what a resume may change."""
    store.check_config(f"portable checkpoint {path}", header["config"], cfg,
                       "Use the file's settings to resume from it; nothing was written.",
                       PortableError, store.RESUMABLE_FIELDS | PORTABLE_RESUMABLE, has="file")


def resume_state(trainer, path: str, header: dict, leaves: dict[str, np.ndarray]) -> Any:
    """The run's state from a portable file: fresh envs and stores (no warm start; tasks
    drawn from the file's RNG) placed like the run's state, and every leaf the file holds."""
    del header  # the caller checked it (``check_config``)
    program = trainer.program
    rng = jnp.asarray(np.asarray(leaves.get(".rng")))
    keys = jax.random.fold_in(rng, 0x5EED) if rng.ndim == 1 else \
        jax.vmap(lambda k: jax.random.fold_in(k, 0x5EED))(rng)
    fresh = sharding.OnMesh(trainer.mesh, partial(program.init_lanes, warm=False),
                            out_shardings=program.state_sharding())(keys, program.values)
    missing = sorted(set(leaves) - {jax.tree_util.keystr(p) for p, _ in
                                    jax.tree_util.tree_flatten_with_path(fresh)[0]})
    if missing:
        raise PortableError(f"portable checkpoint {path} holds arrays this run lacks: "
                            f"{missing[:5]}")
    return tree_like(path, leaves, fresh, keep=True)


def tree_like(path: str, leaves: dict[str, np.ndarray], like: Any, prefix: str = "",
              keep: bool = False) -> Any:
    """``like`` (arrays or shapes) with each leaf that a portable file's ``leaves`` hold
    (keyed ``prefix`` + its tree path), placed like it; ``PortableError`` naming one of
    other shape or dtype, or one they lack (unless ``keep``: it stays as in ``like``)."""
    flat, treedef = jax.tree_util.tree_flatten_with_path(like)
    out = []
    for p, x in flat:
        k = prefix + jax.tree_util.keystr(p)
        v = leaves.get(k)
        if v is None and not keep:
            raise PortableError(f"portable checkpoint {path} lacks {k} of shape {x.shape}")
        if v is not None and (v.shape != x.shape or v.dtype != x.dtype):
            raise PortableError(f"portable checkpoint {path}: {k} has shape {v.shape} "
                                f"{v.dtype}, this run needs {x.shape} {x.dtype}")
        out.append(x if v is None else place(v, x))
    return jax.tree_util.tree_unflatten(treedef, out)


def read_logs(run_dir: str) -> dict[str, str]:
    """The run directory's ``LOGS`` that exist, as text."""
    return {name: pathlib.Path(run_dir, name).read_text() for name in LOGS
            if os.path.exists(os.path.join(run_dir, name))}


def restore_logs(header: dict, run_dir: str) -> list[str]:
    """Writes the file's logs into ``run_dir`` where it has none; returns their names."""
    logs = {name: text for name, text in header.get("logs", {}).items()
            if name in LOGS and not os.path.exists(os.path.join(run_dir, name))}
    for name, text in logs.items():
        pathlib.Path(run_dir, name).write_text(text)
    return list(logs)
