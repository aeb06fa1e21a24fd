"""A hash of the whole state and metrics after init and two steps, per ``--algo`` and with
lanes: what a restructuring must leave unchanged (run by hand, not a test: the hashes
depend on the CPU's float rounding, so compare two trees on the same machine).

    python -m tests.state_hash before.json            # on the old tree
    python -m tests.state_hash after.json             # on the new one
    python -m tests.state_hash after.json pair ppo    # some cases only
    python -m tests.state_hash after.json --skip final_diagnostics   # leave out leaves
        # whose path names a key (one the old tree's state did not have)

Each case is the probe env's tiny PAIR config (``tests.test_phase.tiny_line``) with the
changes below: every algorithm, the warm start, sweeps over every sweepable field in
groups (with seeds), and the curriculum (PPO, a sweep of its thresholds, PAIR with seeds).
Prints one line per case and writes ``{case: [state after init, state and metrics after
each step]}``. (The trainer redesign of 2026-12-19 was checked with these cases, the old
tree's hashes taken through its own calls, ``init_run`` and ``run_call``: all 25 equal.)
"""

from __future__ import annotations

import hashlib
import json
import sys
import tempfile
import time

import jax
import numpy as np

import envs_mjx
from pair_jax import algorithms
from pair_jax.run.build import make_trainer
from tests.level_env import LevelLine
from tests.probe_env import LineReach
from tests.test_offline import TINY_AWAC
from tests.test_phase import tiny_line

envs_mjx.registry.setdefault("line_reach", LineReach)
envs_mjx.registry.setdefault("level_line", LevelLine)

LEVELS = {"env": "level_line", "curriculum.enabled": True, "curriculum.n_levels": 3,
          "curriculum.min_episodes": 8, "curriculum.window": 16}
CASES: dict[str, dict] = {name: {"algo": name} for name in algorithms.ALGORITHMS}
CASES.update({
    "phasic_awac": {"algo": "phasic_awac", **TINY_AWAC},
    "pair_warm": {"algo": "pair", "pair.warm_start.enabled": True,
                  "pair.warm_start.transitions": 256},
    "pair_lanes": {"algo": "pair", "run.num_seeds": 2,
                   "run.sweep": ("ppo.clip-eps=0.1,0.2", "pair.bc.beta=0.5,1")},
    "pair_lanes2": {"algo": "pair", "run.sweep": (
        "ppo.learning-rate=1e-3,3e-4", "pair.bc.learning-rate=1e-3,1e-4",
        "pair.reduction.cem.init-std=0.1,0.3")},
    "pair_lanes3": {"algo": "pair", "run.sweep": (
        "pair.bc.weight-clip=5,20", "pair.bc.log-prob-floor=-10,-14", "pair.bc.ent-coef=0,0.01")},
    "ppo_lanes": {"algo": "ppo", "run.sweep": (
        "ppo.value-clip-eps=0,0.2", "ppo.entropy-coef=0,0.01", "ppo.intrinsic-alpha=0,0.5")},
    "ppo_lanes2": {"algo": "ppo", "run.sweep": (
        "ppo.gamma=0.98,0.99", "ppo.gae-lambda=0.9,0.95", "ppo.max-grad-norm=0.5,1")},
    "ppo_lanes3": {"algo": "ppo", "run.sweep": ("ppo.adam-eps=1e-5,1e-8", "ppo.value-coef=0.5,1")},
    "sir_lanes": {"algo": "sir", "run.num_seeds": 2,
                  "run.sweep": ("pair.sl-coef=0.1,1", "pair.sl-value-coef=0.01,0.1")},
    "awac_lanes": {"algo": "phasic_awac", **TINY_AWAC, "run.sweep": (
        "pair.awac.tau=0.005,0.01", "pair.awac.temperature=1,3", "pair.awac.actor-lr=1e-3,3e-4")},
    "awac_lanes2": {"algo": "phasic_awac", **TINY_AWAC, "run.sweep": (
        "pair.awac.critic-lr=1e-3,3e-4", "pair.awac.weight-clip=5,20")},
    "cur_ppo": {**LEVELS, "algo": "ppo"},
    "cur_lanes": {**LEVELS, "algo": "ppo", "run.sweep": (
        "curriculum.current-prob=0.5,0.7", "curriculum.advance-threshold=0.5,0.8")},
    "cur_lanes2": {**LEVELS, "algo": "ppo", "curriculum.variant": "code", "run.sweep": (
        "curriculum.offline-threshold=0.1,0.2", "curriculum.level-threshold-cap=0.7,0.9")},
    "cur_pair": {**LEVELS, "algo": "pair", "run.num_seeds": 2},
})


SKIP: tuple[str, ...] = ()
"""keys whose leaves ``digest`` leaves out (``--skip KEY``, repeatable)"""


def digest(tree) -> str:
    """sha256 (16 hex digits) of every leaf's path, bytes and dtype (but those under a key
    of ``SKIP``)."""
    h = hashlib.sha256()
    for path, x in jax.tree_util.tree_leaves_with_path(tree):
        if any(f"'{key}'" in jax.tree_util.keystr(path) for key in SKIP):
            continue
        a = np.asarray(jax.device_get(x))
        h.update(jax.tree_util.keystr(path).encode() + a.tobytes() + str(a.dtype).encode())
    return h.hexdigest()[:16]


def hashes(trainer) -> list[str]:
    """The state after ``program.init()``, then the state and metrics after each of two
    ``program.step`` calls."""
    state = trainer.program.init()
    out = [digest(state)]
    for _ in range(2):
        state, metrics, _ = trainer.program.step(state, 10**9)
        out += [digest(state), digest(metrics)]
    return out


def main(path: str, names: list[str]) -> None:
    tmp = tempfile.mkdtemp()
    result = {}
    for name in names or list(CASES):
        t0 = time.time()
        result[name] = hashes(make_trainer(tiny_line(f"{tmp}/{name}", **CASES[name])))
        print(name, result[name], f"{time.time() - t0:.0f}s", flush=True)
    with open(path, "w") as f:
        json.dump(result, f, indent=1)


def _split_skips(argv: list[str]) -> tuple[list[str], tuple[str, ...]]:
    """``argv`` without its ``--skip KEY`` pairs, and those keys."""
    rest, skips = [], []
    it = iter(argv)
    for a in it:
        if a == "--skip":
            skips.append(next(it))
        else:
            rest.append(a)
    return rest, tuple(skips)


if __name__ == "__main__":
    args, SKIP = _split_skips(sys.argv[1:])
    main(args[0], args[1:])
