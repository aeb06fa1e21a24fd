"""A run killed with SIGKILL and started again ends exactly where an uninterrupted one does."""

import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from pair_jax import config
from pair_jax.run.build import make_trainer
from pair_jax.run.ckpt import Checkpointer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ARGS = [
    "--env", "push", "--scale", "cpu", "--algo", "ppo", "--ppo.num-envs", "8", "--ppo.unroll-length", "8",
    "--ppo.num-minibatches", "2", "--ppo.num-epochs", "1", "--network.policy-hidden", "16",
    "--network.value-hidden", "16", "--run.iterations-per-call", "1", "--run.checkpoint-every", "1",
    "--run.eval-every", "0", "--run.total-env-steps", str(64 * 40), "--run.name", "k",
]


def _cmd(runs_dir):
    return [sys.executable, "-m", "pair_jax", "train", *ARGS, "--run.runs-dir", str(runs_dir)]


def _env():
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    env.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(ROOT, ".jax_cache"))
    return env


def _final_params(runs_dir):
    cfg = config.TrainConfig.from_dict(
        __import__("json").load(open(os.path.join(runs_dir, "k", "config.json"))))
    trainer = make_trainer(cfg)
    ckpt = Checkpointer(os.path.join(runs_dir, "k", "checkpoints"), 3)
    state, meta = ckpt.restore(ckpt.latest_step(), trainer.program.abstract_state(), cfg)
    ckpt.close()
    return state, meta


@pytest.mark.slow
def test_sigkill_then_resume_matches_uninterrupted(tmp_path):
    full, killed = tmp_path / "full", tmp_path / "killed"
    subprocess.run(_cmd(full), check=True, env=_env(), capture_output=True)

    proc = subprocess.Popen(_cmd(killed), env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    ckpts = killed / "k" / "checkpoints"
    deadline = time.time() + 300
    while time.time() < deadline:  # kill once a few checkpoints exist, mid-run
        if ckpts.exists() and len([d for d in os.listdir(ckpts) if d.isdigit()]) >= 3:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    out = subprocess.run(_cmd(killed), check=True, env=_env(), capture_output=True, text=True)
    assert "resuming" in out.stdout

    a, meta_a = _final_params(full)
    b, meta_b = _final_params(killed)
    assert meta_a["env_steps"] == meta_b["env_steps"] == 64 * 40
    jax.tree_util.tree_map(np.testing.assert_array_equal, a.params, b.params)
