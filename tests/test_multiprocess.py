"""Two processes, one mesh: ``tests/multiprocess_driver.py`` run as processes 0 and 1 of
a ``jax.distributed`` run on this machine (2 CPU host devices each, gloo collectives)
ends with the parameters of the one-process run, in both processes; its checkpoint
(written by both) resumes in this one-device process."""

import io
import os
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest

from pair_jax.run import loop
from pair_jax.run.ckpt import store
from pair_jax.run.build import make_trainer
from pair_jax.run.ckpt import Checkpointer
from tests.multiprocess_driver import STEPS
from tests.test_train import tiny_push

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_equal_one(tmp_path):
    port = _free_port()
    env = {**os.environ, "JAX_PLATFORMS": "cpu",
           "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    for name in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        env.pop(name, None)
    runs = tmp_path / "runs"
    driver = os.path.join(ROOT, "tests", "multiprocess_driver.py")
    procs = [subprocess.Popen([sys.executable, driver, str(i), str(port), str(runs),
                               str(tmp_path / f"p{i}.npz")], cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for i in range(2)]
    outs = [p.communicate(timeout=900)[0] for p in procs]
    for p, out in zip(procs, outs, strict=True):
        assert p.returncode == 0, out[-4000:]
    one = loop.train(tiny_push(tmp_path / "one", **{"run.total_env_steps": STEPS}),
                      out=io.StringIO())["state"]
    expected = {jax.tree_util.keystr(p): np.asarray(x)
                for p, x in jax.tree_util.tree_leaves_with_path(one.params)}
    for i in range(2):
        got = np.load(tmp_path / f"p{i}.npz")
        assert int(got["devices"]) == 4 and int(got["env_steps"]) == STEPS
        for key, value in expected.items():
            np.testing.assert_allclose(got[key], value, rtol=1e-5, atol=1e-6,
                                       err_msg=f"process {i}: {key}")
    # one process logged; the two-process checkpoint restores on this single device
    run = runs / "tiny"
    rows = (run / "metrics.csv").read_text().strip().splitlines()
    assert [int(r.split(",")[0]) for r in rows[1:]] == [STEPS // 3, 2 * STEPS // 3, STEPS]
    cfg = tiny_push(runs, **{"run.total_env_steps": STEPS})
    ckpt = Checkpointer(str(run / "checkpoints"), 3)
    state, meta = ckpt.restore(3, make_trainer(cfg).program.abstract_state(), cfg)
    ckpt.close()
    assert meta["env_steps"] == STEPS
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(one), jax.tree_util.tree_leaves(state),
                            strict=True):
        if store.derived_physics(jax.tree_util.keystr(path)):
            continue  # not in a checkpoint: the next step recomputes it
        if np.issubdtype(np.asarray(a).dtype, np.inexact):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6, err_msg=jax.tree_util.keystr(path))
        else:
            np.testing.assert_array_equal(a, b, err_msg=jax.tree_util.keystr(path))
