"""Full checkpoints: orbax ``CheckpointManager`` steps, guarded by digests.

A step ``runs/<name>/checkpoints/<step>/`` holds three orbax items: ``state`` (the arrays
of ``pack(state)``, keyed by tree path), ``meta`` (format version, config, counters) and
``integrity`` (the sha256 of every array and of ``meta``). Orbax writes the step apart and
renames it when complete, and keeps the newest ``keep``; then ``files.sha256`` records
the digest of each of its files. Orbax checks no digest, so restoring does: the files
(before orbax reads anything: a damaged file is named, not a TensorStore error), the
format version, the config (only ``RESUMABLE_FIELDS`` may differ), the shapes and the
arrays read (even without ``files.sha256``). ``CorruptCheckpointError`` names what is
damaged and the older steps a resume could use instead.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from envs_mjx.base import MJX_INTEGRATION
from pair_jax.config import TrainConfig

FORMAT_VERSION = 1
FILES = "files.sha256"
PHYSICS = "env_state.pipeline_state."
"""where a state holds its envs' physics"""

RESUMABLE_FIELDS = {  # config fields that may change between a run and its resumption
    "run.total_env_steps", "run.checkpoint_every", "run.keep_checkpoints",
    "run.eval_episodes", "run.eval_every", "run.progress", "run.runs_dir",
    "run.memory_limit_gb", "run.export_every", "run.resume_from", "run.init_from",
    # a checkpoint written on N devices / processes resumes on M
    "parallel.num_devices", "parallel.distributed", "parallel.coordinator_address",
    "parallel.num_processes", "parallel.process_id",
}


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used for the requested run."""


class CorruptCheckpointError(CheckpointError):
    """A checkpoint whose files or arrays differ from the digests recorded when saved."""


def derived_physics(name: str, kept: tuple[str, ...] = MJX_INTEGRATION) -> bool:
    """Whether leaf ``name`` (dotted, or a tree-path string) is a field of the envs'
    physics that the next step recomputes: not among ``kept`` (the env's
    ``GoalEnv.integration_fields``; default: an ``mjx.Data``'s). A checkpoint leaves it
    out and it restores as zeros (``compact.strip``)."""
    name = name.lstrip(".")
    return name.startswith(PHYSICS) and name[len(PHYSICS):].split(".")[0] not in kept


def flat_config(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """A config's nested dict (``TrainConfig.to_dict``) as ``{dotted field: value}``."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flat_config(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = tuple(v) if isinstance(v, list) else v
    return out


def config_differences(saved: dict[str, Any], current: TrainConfig) -> list[str]:
    """One line per non-resumable field that differs; a field the saved config lacks
    (added to pair-jax since) counts as its default, so older runs resume."""
    a, b = flat_config(saved), flat_config(current.to_dict())
    defaults = flat_config(TrainConfig().to_dict())
    return [f"  {key}: checkpoint has {va!r}, this run asks for {vb!r}"
            for key in sorted(set(a) | set(b)) if key not in RESUMABLE_FIELDS
            if (va := a.get(key, defaults.get(key, "<missing>"))) != (vb := b.get(key, "<missing>"))]


def read_run_config(path: str) -> TrainConfig:
    """The ``TrainConfig`` of a run's ``config.json``; a ``CheckpointError`` naming it."""
    try:
        with open(path) as f:
            return TrainConfig.from_dict(json.load(f))
    except (ValueError, TypeError, KeyError) as e:
        raise CheckpointError(f"{path} is not a readable run config ({type(e).__name__}: "
                              f"{str(e).splitlines()[0] if str(e) else ''}); restore it "
                              "from a copy, or start a new run") from None


# ------------------------------------------------------------------ digests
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


def _file_digest(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def _files(step_dir: str) -> list[str]:
    rels = (os.path.relpath(os.path.join(d, n), step_dir)
            for d, _, names in os.walk(step_dir) for n in names)
    return sorted(r for r in rels if not r.startswith(FILES))


def write_files_record(step_dir: str) -> None:
    """Writes ``files.sha256`` of a finalised step, its own digest last (tmp, rename)."""
    lines = [f"{_file_digest(os.path.join(step_dir, rel))}  {rel}\n" for rel in _files(step_dir)]
    lines.append(f"{hashlib.sha256(''.join(lines).encode()).hexdigest()}  {FILES}\n")
    tmp = os.path.join(step_dir, f"{FILES}.tmp{os.getpid()}")
    with open(tmp, "w") as f:
        f.writelines(lines)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, os.path.join(step_dir, FILES))


def damaged_files(step_dir: str) -> list[str] | None:
    """Files of ``step_dir`` that differ from its ``files.sha256`` or are missing; None
    if it has no such record (files added later are not orbax's, and ignored)."""
    path = os.path.join(step_dir, FILES)
    if not os.path.exists(path):
        return None
    try:
        with open(path, "rb") as f:
            lines = f.read().decode("ascii").splitlines(keepends=True)
        own = hashlib.sha256("".join(lines[:-1]).encode()).hexdigest()
        if not lines or lines[-1] != f"{own}  {FILES}\n":
            raise ValueError("own digest")
        want = dict(reversed(line.rstrip("\n").split("  ", 1)) for line in lines[:-1])
        if any(len(d) != 64 or set(d) - set("0123456789abcdef") for d in want.values()):
            raise ValueError("digest")
    except (ValueError, UnicodeDecodeError):
        return [f"file {FILES}"]
    present = set(_files(step_dir))
    return [f"file {rel}" + ("" if rel in present else " (missing)")
            for rel, digest in sorted(want.items())
            if rel not in present or _file_digest(os.path.join(step_dir, rel)) != digest]


def damaged_arrays(packed: dict[str, Any], record: dict[str, Any]) -> list[str]:
    """Names of the arrays read whose digest differs from ``record`` (or that it lacks)."""
    want = record.get("arrays", {})
    bad = [f"array {k}" for k, v in packed.items() if k not in want or (
        (got := array_digest(v)) is not None and want[k] is not None and got != want[k])]
    return bad + [f"array {k} (missing)" for k in sorted(set(want) - set(packed))]


# ------------------------------------------------------------------ the manager
class Checkpointer:
    """One run's full checkpoints under ``directory`` (orbax keeps the newest ``keep``)."""

    def __init__(self, directory: str, keep: int):
        self.directory = os.path.abspath(directory)
        self._manager = ocp.CheckpointManager(self.directory, options=ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=True, enable_async_checkpointing=False))

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        return sorted(self._manager.all_steps())

    def save(self, step: int, state: Any, config: TrainConfig, counters: dict[str, Any]) -> None:
        """Saves ``state`` (arrays; empty ones are left out) with the config and counters."""
        meta = {"format_version": FORMAT_VERSION, "config": config.to_dict(), **counters}
        packed = pack(state)
        record = {"arrays": {k: array_digest(v) for k, v in packed.items()},
                  "meta": json_digest(meta)}
        self._manager.save(step, args=ocp.args.Composite(
            state=ocp.args.StandardSave(packed), meta=ocp.args.JsonSave(meta),
            integrity=ocp.args.JsonSave(record)))
        self._manager.wait_until_finished()
        if jax.process_index() == 0:
            write_files_record(os.path.join(self.directory, str(step)))

    def corrupt(self, step: int, damaged: list[str]) -> CorruptCheckpointError:
        where = os.path.join(self.directory, str(step))
        shown = ", ".join(damaged[:5]) + (f" and {len(damaged) - 5} more" if len(damaged) > 5
                                          else "")
        older = [s for s in self.all_steps() if s < step]
        hint = (f"older checkpoints: {', '.join(map(str, older))}; remove {where} to resume "
                f"(or evaluate) from checkpoint {older[-1]} instead" if older else
                "no older checkpoint exists; start a new run (another run.name)")
        return CorruptCheckpointError(f"checkpoint {where} is damaged: {shown} (checked "
                                      f"against the digests recorded when it was saved); {hint}")

    def record(self, step: int) -> tuple[dict, dict]:
        """``(meta, integrity record)`` of step ``step``, its files verified first."""
        where = os.path.join(self.directory, str(step))
        _ignore_abandoned_reads()  # before reading: they can arrive before orbax raises
        damaged = damaged_files(where)
        if damaged:
            raise self.corrupt(step, damaged)
        try:
            got = self._manager.restore(step, args=ocp.args.Composite(
                meta=ocp.args.JsonRestore(), integrity=ocp.args.JsonRestore()))
        except Exception as e:  # noqa: BLE001  (orbax raises several types)
            if damaged is None and not os.path.isdir(os.path.join(where, "integrity")):
                raise CheckpointError(f"checkpoint {where} has no integrity record (an older "
                                      "pair-jax wrote it): export it with that version "
                                      "(pair-jax export) and resume from the file, or start "
                                      "a new run") from e
            raise self.corrupt(step, ["metadata (unreadable)"]) from e
        if json_digest(got["meta"]) != got["integrity"].get("meta"):
            raise self.corrupt(step, ["item meta"])
        return got["meta"], got["integrity"]

    def restore(self, step: int, abstract_state: Any, config: TrainConfig,
                may_lack: Callable[[str], bool] = derived_physics) -> tuple[Any, dict]:
        """``(state, meta)`` of step ``step``, shaped and placed like ``abstract_state``;
        a leaf the step lacks restores as zeros where ``may_lack(name)``, else is refused."""
        where = os.path.join(self.directory, str(step))
        meta, record = self.record(step)
        if meta.get("format_version") != FORMAT_VERSION:
            raise CheckpointError(f"checkpoint {where} has format version "
                                  f"{meta.get('format_version')!r}; this pair-jax reads "
                                  f"version {FORMAT_VERSION}")
        diffs = config_differences(meta["config"], config)
        if diffs:
            raise CheckpointError(
                f"checkpoint {where} was written by a run with a different config:\n"
                + "\n".join(diffs) + "\nUse another run name (run.name) to start a new run, "
                "or the same settings to resume; the checkpoint was left untouched.")
        want = pack(abstract_state)
        lacking = [k for k in want if k not in record.get("arrays", {})]
        needed = [k for k in lacking if not may_lack(k)]
        if needed:
            raise CheckpointError(f"checkpoint {where} lacks arrays this run needs: "
                                  f"{', '.join(needed[:5])}"
                                  + (f" and {len(needed) - 5} more" if len(needed) > 5 else ""))
        want = {k: v for k, v in want.items() if k not in lacking}
        try:
            packed = self._manager.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(want)))["state"]
        except Exception as e:  # noqa: BLE001
            raise self.corrupt(step, ["array data (unreadable)"]) from e
        shapes = lambda t: jax.tree.map(lambda x: (x.shape, str(x.dtype)), t)  # noqa: E731
        if shapes(packed) != shapes(want):
            raise CheckpointError(f"checkpoint {where} holds arrays of other shapes than this run")
        damaged = damaged_arrays(packed, record)
        if damaged:
            raise self.corrupt(step, damaged)
        return unpack(packed, abstract_state), meta

    def close(self) -> None:
        self._manager.close()


def _ignore_abandoned_reads() -> None:
    """Drops the 'Event loop is closed' errors of the array reads orbax abandons when a
    sibling read fails (else printed as 'Exception ignored'); every other unraisable goes
    on to the hook that was there. Installed once."""
    previous = sys.unraisablehook
    if getattr(previous, "_drops_abandoned_reads", False):
        return

    def hook(u):
        if not (u.object is None and isinstance(u.exc_value, RuntimeError)
                and str(u.exc_value) == "Event loop is closed"):
            previous(u)

    hook._drops_abandoned_reads = True
    sys.unraisablehook = hook


def pack(state: Any) -> dict[str, Any]:
    """The non-empty leaves of ``state`` keyed by their tree path (orbax can't save empties)."""
    return {jax.tree_util.keystr(p): x
            for p, x in jax.tree_util.tree_flatten_with_path(state)[0] if x.size}


def unpack(packed: dict[str, Any], abstract: Any) -> Any:
    """Inverse of ``pack``: the tree of ``abstract``, empties as zeros, placed like the
    outputs of the run's jitted ``init`` and ``step`` (the abstract leaf's sharding, else
    uncommitted), so that the first call after a resume does not compile again."""
    paths, treedef = jax.tree_util.tree_flatten_with_path(abstract)

    def place(x, value):
        sharding = getattr(x, "sharding", None)
        if sharding is None:
            return jnp.asarray(np.asarray(value))
        if isinstance(value, jax.Array) and value.sharding == sharding:
            return value  # already there (and maybe spanning processes: no host copy)
        return jax.device_put(value, sharding)

    return jax.tree_util.tree_unflatten(treedef, [
        place(x, packed.get(jax.tree_util.keystr(p), np.zeros(x.shape, x.dtype)))
        for p, x in paths])
