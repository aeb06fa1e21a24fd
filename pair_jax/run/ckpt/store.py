"""Full checkpoints: orbax ``CheckpointManager`` steps, guarded by a record of digests.

A step ``runs/<name>/checkpoints/<step>/`` holds two orbax items: ``state`` (the arrays of
``pack(state)``, keyed by tree path) and ``meta`` (format version, config, counters, the
arrays' names). Orbax writes the step apart, renames it when complete and keeps the newest
``keep``; then ``files.sha256`` records the digest of each of its files. Orbax checks no
digest, so restoring does, before orbax reads anything (a damaged file is named, not a
TensorStore error): a step whose files differ from the record, or that has none (its save
was stopped before it finished), is refused (``CorruptCheckpointError``, naming the older
steps a resume could use instead); so are another format version, another config (only
``RESUMABLE_FIELDS`` may differ) and, by orbax's metadata of the step, arrays it lacks
(unless ``may_lack``) or holds with other shapes or dtypes (``CheckpointError``).
"""

from __future__ import annotations

import hashlib
import os
import pathlib
from typing import Any, Callable

import jax
import numpy as np
import orbax.checkpoint as ocp

from envs_mjx.base import MJX_INTEGRATION
from pair_jax.blocks.sharding import place
from pair_jax.config import TrainConfig

FORMAT_VERSION = 2
FILES = "files.sha256"
PHYSICS = "env_state.pipeline_state."
"""where a state holds its envs' physics"""

RESUMABLE_FIELDS = {  # config fields that may change between a run and its resumption
    "run.total_env_steps", "run.checkpoint_every", "run.keep_checkpoints",
    "run.eval_episodes", "run.eval_every", "run.progress", "run.runs_dir",
    "run.memory_limit_gb", "run.export_every", "run.resume_from", "run.init_from",
    "pair.bc.unroll",  # the same BC steps, fewer loop trips
    # a checkpoint written on N devices / processes resumes on M
    "parallel.num_devices", "parallel.distributed", "parallel.coordinator_address",
    "parallel.num_processes", "parallel.process_id",
}


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used for the requested run."""


class CorruptCheckpointError(CheckpointError):
    """A checkpoint whose files differ from the digests recorded when it was saved."""


def derived_physics(name: str, kept: tuple[str, ...] = MJX_INTEGRATION) -> bool:
    """Whether leaf ``name`` (dotted, or a tree-path string) is a field of the envs'
    physics that the next step recomputes: not among ``kept`` (the env's
    ``GoalEnv.integration_fields``; default: an ``mjx.Data``'s). A checkpoint leaves it
    out and it restores as zeros (``compact.strip``)."""
    name = name.lstrip(".")
    return name.startswith(PHYSICS) and name[len(PHYSICS):].split(".")[0] not in kept


# ------------------------------------------------------------------ configs
def flat_config(d: dict[str, Any]) -> dict[str, Any]:
    """A config's nested dict (``TrainConfig.to_dict``) as ``{dotted field: value}``."""
    flat = ocp.tree.to_flat_dict(d, sep=".", is_leaf=lambda v: not isinstance(v, dict))
    return {k: tuple(v) if isinstance(v, list) else v for k, v in flat.items()}


def config_differences(saved: dict[str, Any], current: TrainConfig,
                       resumable=RESUMABLE_FIELDS, has: str = "checkpoint") -> list[str]:
    """One line per field not in ``resumable`` that differs (``has``: what the saved
    config is called); a field the saved config lacks (added to pair-jax since) counts
    as its default, so older runs resume."""
    a, b = flat_config(saved), flat_config(current.to_dict())
    defaults = flat_config(TrainConfig().to_dict())
    return [f"  {key}: {has} has {va!r}, this run asks for {vb!r}"
            for key in sorted(set(a) | set(b)) if key not in resumable
            if (va := a.get(key, defaults.get(key, "<missing>")))
            != (vb := b.get(key, "<missing>"))]


def check_config(what: str, saved: dict[str, Any], current: TrainConfig, hint: str,
                 error: type[CheckpointError] = CheckpointError, resumable=RESUMABLE_FIELDS,
                 has: str = "checkpoint") -> None:
    """``error`` naming ``what`` and listing where ``current`` differs from its config
    (``config_differences``), then ``hint``."""
    diffs = config_differences(saved, current, resumable, has)
    if diffs:
        raise error(f"{what} was written by a run with a different config:\n"
                    + "\n".join(diffs) + f"\n{hint}")


# ------------------------------------------------------------------ the files' record
def _file_digest(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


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


def damaged_files(step_dir: str) -> list[str]:
    """Files of ``step_dir`` that differ from its ``files.sha256`` or are missing (the
    record itself when absent or damaged); ``[]``: intact. Files added later are not
    orbax's, and ignored."""
    path = os.path.join(step_dir, FILES)
    if not os.path.exists(path):
        return [f"file {FILES} (missing: its save was stopped before it finished)"]
    try:
        lines = pathlib.Path(path).read_bytes().decode("ascii").splitlines(keepends=True)
        own = hashlib.sha256("".join(lines[:-1]).encode()).hexdigest()
        if not lines or lines[-1] != f"{own}  {FILES}\n":
            raise ValueError("own digest")
        want = dict(reversed(line.rstrip("\n").split("  ", 1)) for line in lines[:-1])
    except (ValueError, UnicodeDecodeError):
        return [f"file {FILES}"]
    present = set(_files(step_dir))
    return [f"file {rel}" + ("" if rel in present else " (missing)")
            for rel, digest in sorted(want.items())
            if rel not in present or _file_digest(os.path.join(step_dir, rel)) != digest]


# ------------------------------------------------------------------ the manager
class Checkpointer:
    """One run's full checkpoints under ``directory`` (orbax keeps the newest ``keep``)."""

    def __init__(self, directory: str, keep: int):
        self.directory = os.path.abspath(directory)
        self._manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(
                max_to_keep=keep, create=True, enable_async_checkpointing=False),
            item_handlers={"state": ocp.StandardCheckpointHandler(),  # their metadata
                           "meta": ocp.JsonCheckpointHandler()})

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def save(self, step: int, state: Any, config: dict, counters: dict[str, Any]) -> None:
        """Saves ``state`` (arrays; empty ones left out), ``config`` (its dict) and ``counters``."""
        packed = pack(state)
        meta = {"format_version": FORMAT_VERSION, "config": config, "arrays": sorted(packed),
                **counters}
        self._manager.save(step, args=ocp.args.Composite(
            state=ocp.args.StandardSave(packed), meta=ocp.args.JsonSave(meta)))
        self._manager.wait_until_finished()
        if jax.process_index() == 0:
            write_files_record(os.path.join(self.directory, str(step)))

    def meta(self, step: int) -> dict:
        """The ``meta`` item of step ``step``, its files verified and format version checked."""
        where = os.path.join(self.directory, str(step))
        damaged = damaged_files(where)
        if damaged:
            shown = ", ".join(damaged[:5]) + (f" and {len(damaged) - 5} more"
                                              if len(damaged) > 5 else "")
            older = sorted(s for s in self._manager.all_steps() if s < step)
            hint = (f"older checkpoints: {', '.join(map(str, older))}; remove {where} to "
                    f"resume (or evaluate) from checkpoint {older[-1]} instead" if older else
                    "no older checkpoint exists; start a new run (another run.name)")
            raise CorruptCheckpointError(f"checkpoint {where} is damaged: {shown} (checked "
                                         "against the digests recorded when it was saved); "
                                         f"{hint}")
        meta = self._manager.restore(step, args=ocp.args.Composite(
            meta=ocp.args.JsonRestore()))["meta"]
        if meta.get("format_version") != FORMAT_VERSION:
            raise CheckpointError(f"checkpoint {where} has format version "
                                  f"{meta.get('format_version')!r}; this pair-jax reads "
                                  f"version {FORMAT_VERSION}: export it (pair-jax export) "
                                  "with the pair-jax that wrote it and resume from the "
                                  "file, or start a new run")
        return meta

    def restore(self, step: int, abstract_state: Any, config: TrainConfig,
                may_lack: Callable[[str], bool] = derived_physics) -> tuple[Any, dict]:
        """``(state, meta)`` of step ``step``, shaped and placed like ``abstract_state``;
        a leaf the step lacks restores as zeros where ``may_lack(name)``, else is refused."""
        where = os.path.join(self.directory, str(step))
        meta = self.meta(step)
        check_config(f"checkpoint {where}", meta["config"], config,
                     "Use another run name (run.name) to start a new run, or the same "
                     "settings to resume; the checkpoint was left untouched.")
        want, saved = pack(abstract_state), self._manager.item_metadata(step)["state"]
        needed = [k for k in want if k not in saved and not may_lack(k)]
        other = [k for k, x in want.items()
                 if k in saved and (saved[k].shape, saved[k].dtype) != (x.shape, x.dtype)]
        for names, problem in ((needed, "lacks arrays this run needs"),
                               (other, "holds arrays of other shapes or dtypes than this run")):
            if names:
                raise CheckpointError(f"checkpoint {where} {problem}: {', '.join(names[:5])}"
                                      + (f" and {len(names) - 5} more" if len(names) > 5 else ""))
        packed = self._manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(
            {k: x for k, x in want.items() if k in saved})))["state"]
        return unpack(packed, abstract_state), meta

    def close(self) -> None:
        self._manager.close()


def pack(state: Any) -> dict[str, Any]:
    """The non-empty leaves of ``state`` keyed by their tree path (orbax can't save empties)."""
    return {jax.tree_util.keystr(p): x
            for p, x in jax.tree_util.tree_flatten_with_path(state)[0] if x.size}


def unpack(packed: dict[str, Any], abstract: Any) -> Any:
    """Inverse of ``pack``: the tree of ``abstract``, empties as zeros, placed like the
    outputs of the run's jitted ``init`` and ``step`` (``sharding.place``), so that the
    first call after a resume does not compile again."""
    paths, treedef = jax.tree_util.tree_flatten_with_path(abstract)
    return jax.tree_util.tree_unflatten(treedef, [
        place(packed.get(jax.tree_util.keystr(p), np.zeros(x.shape, x.dtype)), x)
        for p, x in paths])
