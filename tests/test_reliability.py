"""Reliability: damaged checkpoints refused, one writer per run, one-line CLI errors.

One tiny Push run (tests/test_train.py's shapes, so the compiled programs come from
the persistent cache) gives three checkpoints; the tests damage copies of its last
one byte by byte, hold its run lock from another process, and walk a table of bad
command lines through the CLI in one subprocess.
"""

import io
import json
import os
import shutil
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from pair_jax import cli
from pair_jax.run import ckpt, loop
from pair_jax.run.build import make_trainer
from pair_jax.run.ckpt import CorruptCheckpointError, store
from pair_jax.run.ckpt.lock import RunLock, RunLockedError
from tests.test_train import tiny_push

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STEPS = 3 * 2 * 64


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """``(cfg, run_dir, final state)`` of a 3-call run with checkpoints 1, 2, 3."""
    root = tmp_path_factory.mktemp("reliable")
    cfg = tiny_push(root, **{"run.total_env_steps": STEPS})
    out = loop.train(cfg, out=io.StringIO())
    return cfg, os.path.join(str(root), "tiny"), out["state"]


def restore_last(cfg, run_dir):
    ckpt = store.Checkpointer(os.path.join(run_dir, "checkpoints"), 3)
    try:
        return ckpt.restore(3, make_trainer(cfg).program.abstract_state(), cfg)[0]
    finally:
        ckpt.close()


def files_of(step_dir):
    kinds = {"array data": [], "metadata": [], "manifests": []}
    for dirpath, _, names in os.walk(step_dir):
        for name in names:
            rel = os.path.relpath(os.path.join(dirpath, name), step_dir)
            if "/d/" in rel or rel.startswith("state/d/"):
                kinds["array data"].append(rel)
            elif "manifest" in rel or rel in (store.FILES,) or "commit_success" in rel:
                kinds["manifests"].append(rel)
            else:
                kinds["metadata"].append(rel)
    return kinds


def flip(path, rng):
    """XORs one random byte of ``path`` with a random non-zero value; returns an undo."""
    with open(path, "rb") as f:
        data = bytearray(f.read())
    pos = int(rng.integers(len(data)))
    old = data[pos]
    data[pos] ^= int(rng.integers(1, 256))
    with open(path, "wb") as f:
        f.write(data)

    def undo():
        data[pos] = old
        with open(path, "wb") as f:
            f.write(data)

    return undo


def test_clean_checkpoint_restores_the_saved_state(run):
    cfg, run_dir, state = run
    jax.tree_util.tree_map(np.testing.assert_array_equal, restore_last(cfg, run_dir).params,
                           state.params)


def test_random_byte_corruptions_are_refused(run, tmp_path):
    """Every one of 60 one-byte corruptions (fixed seed) of array data, metadata and
    manifests is refused, naming the file and the older checkpoints."""
    cfg, run_dir, _ = run
    copy = str(tmp_path / "tiny")
    shutil.copytree(run_dir, copy)
    step_dir = os.path.join(copy, "checkpoints", "3")
    rng = np.random.default_rng(0)
    kinds = files_of(step_dir)
    assert all(kinds.values()), kinds
    for kind, names in kinds.items():
        for _ in range(20):
            rel = names[int(rng.integers(len(names)))]
            undo = flip(os.path.join(step_dir, rel), rng)
            assert any(rel in d for d in ckpt.verify(step_dir)), rel  # without a trainer
            with pytest.raises(CorruptCheckpointError) as e:
                restore_last(cfg, copy)
            undo()
            assert f"{rel}" in str(e.value) and "older checkpoints: 1, 2" in str(e.value), kind
            assert f"remove {step_dir}" in str(e.value)
    restore_last(cfg, copy)  # all undone: accepted again
    assert ckpt.verify(step_dir) == []


def test_a_step_without_its_files_record_is_refused(run, tmp_path):
    """A step whose save was stopped between orbax's rename and ``files.sha256`` (nothing
    vouches for its files) is refused before anything is read, naming the record and the
    older checkpoints; ``verify`` says so without a trainer."""
    cfg, run_dir, _ = run
    copy = str(tmp_path / "tiny")
    shutil.copytree(run_dir, copy)
    step_dir = os.path.join(copy, "checkpoints", "3")
    os.remove(os.path.join(step_dir, store.FILES))
    assert ckpt.verify(step_dir) == [f"file {store.FILES} (missing: its save was stopped "
                                     "before it finished)"]
    with pytest.raises(CorruptCheckpointError, match=f"{store.FILES} \\(missing.*older "
                       "checkpoints: 1, 2"):
        restore_last(cfg, copy)


def test_a_step_of_other_arrays_or_format_is_refused(tmp_path, monkeypatch):
    """Arrays the run needs that the step lacks, or holds with other shapes or dtypes
    (orbax alone would raise a bare ValueError for a shape and cast a dtype), and another
    format version are each a ``CheckpointError`` naming them; nothing else is read."""
    from pair_jax import presets

    cfg = presets.preset("push", "cpu")
    sds = jax.ShapeDtypeStruct
    like = {"a": sds((2, 3), np.float32), "b": sds((4,), np.int32)}
    ckpt_ = store.Checkpointer(str(tmp_path / "ck"), 1)
    try:
        ckpt_.save(1, {"a": np.ones((2, 3), np.float32), "b": np.arange(4, dtype=np.int32)},
                   cfg.to_dict(), {"calls": 1})
        state, meta = ckpt_.restore(1, like, cfg)
        np.testing.assert_array_equal(state["b"], np.arange(4))
        assert meta["calls"] == 1 and meta["arrays"] == ["['a']", "['b']"]
        for changed, match in [({"a": sds((2, 4), np.float32)}, r"other shapes.*\['a'\]"),
                               ({"b": sds((4,), np.float32)}, r"or dtypes.*\['b'\]"),
                               ({"c": sds((1,), np.float32)}, r"lacks arrays.*\['c'\]")]:
            with pytest.raises(store.CheckpointError, match=match):
                ckpt_.restore(1, {**like, **changed}, cfg)
        monkeypatch.setattr(store, "FORMAT_VERSION", store.FORMAT_VERSION + 1)
        with pytest.raises(store.CheckpointError, match="has format version 2; this pair-jax"):
            ckpt_.restore(1, like, cfg)
    finally:
        ckpt_.close()


def test_evaluate_exits_nonzero_on_a_damaged_checkpoint(run, tmp_path, capsys):
    _, run_dir, _ = run
    copy = str(tmp_path / "tiny")
    shutil.copytree(run_dir, copy)
    data = files_of(os.path.join(copy, "checkpoints", "3"))["array data"][0]
    flip(os.path.join(copy, "checkpoints", "3", data), np.random.default_rng(2))
    assert cli.main(["evaluate", copy, "--episodes", "4"]) == 1
    err = capsys.readouterr().err
    assert "is damaged" in err and data in err and len(err.strip().splitlines()) == 1


# ------------------------------------------------------------------------ run lock
HOLDER = textwrap.dedent("""
    import sys, time
    from pair_jax.run.ckpt.lock import RunLock
    with RunLock(sys.argv[1]):
        print("held", flush=True)
        time.sleep(120)
""")


def _env():
    return {**os.environ, "PYTHONPATH": ROOT, "JAX_PLATFORMS": "cpu"}


def test_second_writer_is_refused_and_a_dead_holder_taken_over(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(tmp_path)], env=_env(),
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(RunLockedError, match=f"in use by pid {holder.pid} on host"):
            with RunLock(str(tmp_path)):
                pass
    finally:
        holder.kill()  # as kill -9: no clean release
        holder.wait()
    msg = io.StringIO()
    with RunLock(str(tmp_path), out=msg):
        assert json.loads((tmp_path / "run.lock").read_text())["pid"] == os.getpid()
    assert f"taking over {tmp_path / 'run.lock'} from pid {holder.pid}" in msg.getvalue()
    assert (tmp_path / "run.lock").read_text() == ""  # released cleanly
    with RunLock(str(tmp_path), out=msg):  # and free again
        pass


def test_train_refuses_a_held_run_and_leaves_its_checkpoints(run, tmp_path):
    cfg, run_dir, _ = run
    before = sorted(os.listdir(os.path.join(run_dir, "checkpoints")))
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, run_dir], env=_env(),
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(RunLockedError, match=f"pid {holder.pid}"):
            loop.train(cfg, out=io.StringIO())
    finally:
        holder.kill()
        holder.wait()
    assert sorted(os.listdir(os.path.join(run_dir, "checkpoints"))) == before


# ------------------------------------------------------------------ bad inputs
DRIVER = textwrap.dedent("""
    import contextlib, io, json, sys
    from pair_jax import cli
    results = []
    for argv in json.loads(sys.argv[1]):
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            rc = cli.main(argv)
        results.append([rc, err.getvalue()])
    print("RESULTS " + json.dumps(results))
""")


def test_bad_inputs_give_one_line_and_the_exit_code(run, tmp_path):
    cfg, run_dir, _ = run
    runs = str(tmp_path)
    damaged = str(tmp_path / "damaged")
    shutil.copytree(run_dir, damaged)
    flip(os.path.join(damaged, "checkpoints", "3", "meta", "metadata"), np.random.default_rng(3))
    empty = str(tmp_path / "empty")
    shutil.copytree(run_dir, empty)
    shutil.rmtree(os.path.join(empty, "checkpoints"))
    os.makedirs(os.path.join(empty, "checkpoints"))
    bad_json = str(tmp_path / "badjson")
    os.makedirs(bad_json)
    with open(os.path.join(bad_json, "config.json"), "w") as f:
        f.write("{not json")
    rd = ["--run.runs-dir", runs]
    table = [  # argv, exit code, words the one line must hold
        (["train", "--env", "stacking", "--env-options", "n_cubes=0", *rd], 2, "n_cubes"),
        (["train", "--env", "nope", *rd], 2, "'nope'"),
        (["train", "--algo", "nope", *rd], 2, "--algo"),
        (["train", "--ppo.num-envs", "abc", *rd], 2, "--ppo.num-envs"),
        (["train", "--scale", "tpu", *rd], 2, "--scale"),
        (["train", "--ppo.num-envs", "3", "--ppo.num-minibatches", "7", *rd], 2,
         "ppo.num_minibatches"),
        (["train", "--no-such-flag", *rd], 2, "--no-such-flag"),
        (["evaluate", runs], 2, "no config.json"),
        (["evaluate", run_dir, "--episodes", "0"], 2, "--episodes"),
        (["evaluate", run_dir, "--episodes", "x"], 2, "--episodes"),
        (["evaluate", damaged], 1, "meta/metadata"),
        (["evaluate", empty], 1, "no checkpoint"),
        (["evaluate", bad_json], 1, "config.json"),
        (["nope"], 2, "unknown command 'nope'"),
    ]
    out = subprocess.run([sys.executable, "-c", DRIVER, json.dumps([r[0] for r in table])],
                         env=_env(), capture_output=True, text=True, timeout=600)
    line = [x for x in out.stdout.splitlines() if x.startswith("RESULTS ")]
    assert line, out.stdout + out.stderr
    for (argv, code, words), (rc, err) in zip(table, json.loads(line[0][8:]), strict=True):
        lines = [x for x in err.splitlines() if x.strip()]
        if argv == ["nope"]:  # the usage, then the one error line
            lines = lines[-1:]
        assert (rc, len(lines)) == (code, 1), (argv, rc, err)
        assert lines[0].startswith("error: ") and words in lines[0], (argv, err)
        assert "Traceback" not in err


def test_unexpected_errors_are_one_line_unless_debug(monkeypatch, capsys):
    def boom(argv):
        raise RuntimeError("deep inside a library\n  with a second line")

    monkeypatch.setitem(cli.COMMANDS, "train", boom)
    assert cli.main(["train"]) == 1
    err = capsys.readouterr().err
    assert err == ("error: RuntimeError: deep inside a library (unexpected: rerun with "
                   "--debug for the traceback)\n")
    with pytest.raises(RuntimeError, match="deep inside"):
        cli.main(["--debug", "train"])
