"""docs/adding-an-algorithm.md: its algorithm (REINFORCE with a baseline) registers, trains
through ``pair-jax train --algo reinforce`` and is swept with ``--sweep``; its contract
table names every member of each part it describes (no more, no fewer) and readers that
exist.

The algorithm is the page's one ```python reinforce block, executed as the module
``reinforce``; it registers ``parts.ONLINE["reinforce"]`` and
``algorithms.ALGORITHMS["reinforce"]``, which the module fixture removes again at the end.
It trains on the probe env ``line_reach`` (``tests/probe_env.py``, no physics) with a
tiny preset registered here.
"""

from __future__ import annotations

import ast
import csv
import dataclasses
import inspect
import math
import os
import sys
import types

import pytest

import envs_mjx
from pair_jax import algorithms, cli, config, presets
from pair_jax.trainers import base, iteration, parts, phase
from tests import doc_page
from tests.probe_env import LineReach

PAGE = os.path.join(doc_page.ROOT, "docs", "adding-an-algorithm.md")
_member = doc_page.member


def _public_members(cls) -> set[str]:
    """``cls``'s public class attributes and methods (its own and its bases' in
    ``pair_jax``) and the public attributes its methods assign (``self.x = ...``)."""
    names = set()
    for klass in cls.__mro__:
        if not klass.__module__.startswith("pair_jax"):
            continue
        names |= {n for n in vars(klass) if not n.startswith("_")}
        for node in ast.walk(ast.parse(inspect.getsource(klass))):
            if isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store) \
                    and isinstance(node.value, ast.Name) and node.value.id == "self" \
                    and not node.attr.startswith("_"):
                names.add(node.attr)
    return names


CONTRACT = {
    "`Algorithm`": {f.name for f in dataclasses.fields(algorithms.Algorithm)},
    "online learner": _public_members(phase.PPOOnline),
    "`Learner`": set(iteration.Learner.__annotations__) | {"__call__"},
    "`Trainer`": _public_members(base.Trainer),
    "`TrainState`": {f.name for f in dataclasses.fields(base.TrainState)},
}
"""the table's 'of' column -> the members it must name"""


def _line_preset(scale: str) -> config.TrainConfig:
    del scale
    return config.TrainConfig(
        env="line_reach", network=config.NetworkConfig(policy_hidden=(16,), value_hidden=(16,)),
        ppo=config.PPOConfig(num_envs=8, unroll_length=16, learning_rate=3e-3),
        run=config.RunConfig(total_env_steps=3 * 128, eval_every=1, eval_episodes=8,
                             progress=False),
        pair=config.PAIRConfig(stores=config.StoreConfig(demo_capacity=8, failure_capacity=4)))


@pytest.fixture(scope="module")
def reinforce():
    module = types.ModuleType("reinforce")
    module.__file__ = PAGE
    sys.modules["reinforce"] = module  # dataclasses look their module up
    envs_mjx.registry.setdefault("line_reach", LineReach)
    old_preset = presets.PRESETS.get("line_reach")  # another module's (test_benchmarks)
    presets.PRESETS["line_reach"] = _line_preset
    try:
        exec(compile(doc_page.tagged_block(PAGE, "reinforce"), f"{PAGE}:reinforce", "exec"), module.__dict__)
        yield module
    finally:
        parts.ONLINE.pop("reinforce", None)
        algorithms.ALGORITHMS.pop("reinforce", None)
        sys.modules.pop("reinforce", None)
        if old_preset is None:
            presets.PRESETS.pop("line_reach", None)
        else:
            presets.PRESETS["line_reach"] = old_preset


def _argv(tmp_path, name: str, *extra: str) -> list[str]:
    return ["train", "--env", "line_reach", "--algo", "reinforce", "--scale", "cpu",
            "--run.runs-dir", str(tmp_path), "--run.name", name, *extra]


def _rows(tmp_path, name: str) -> list[dict]:
    with open(tmp_path / name / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


# -------------------------------------------------------------- the page itself
def test_the_table_names_every_member_of_each_part():
    rows = doc_page.contract_rows(PAGE)
    wrong = []
    for of, members in CONTRACT.items():
        named = [_member(r[0]) for r in rows if r[1] == of]
        if len(named) != len(set(named)):
            wrong.append(f"{of}: a member is named twice")
        if set(named) != members:
            wrong.append(f"{of}: missing from the table {sorted(members - set(named))}; "
                         f"not members {sorted(set(named) - members)}")
    unknown = {r[1] for r in rows} - set(CONTRACT)
    assert not unknown, f"rows of no known part: {sorted(unknown)}"
    assert not wrong, "\n".join(wrong)


def test_the_contract_check_catches_a_missing_member(monkeypatch):
    monkeypatch.setitem(CONTRACT, "`Trainer`", CONTRACT["`Trainer`"] | {"new_member"})
    with pytest.raises(AssertionError, match="new_member"):
        test_the_table_names_every_member_of_each_part()


def test_the_named_readers_exist_and_read_the_member():
    wrong = doc_page.readers_that_do_not_read(PAGE, 4)
    assert not wrong, "\n".join(wrong)


def test_every_python_block_compiles():
    for k, block in enumerate(doc_page.python_blocks(PAGE)):
        compile(block, f"{PAGE}:block {k}", "exec")


# ------------------------------------------------------------- the algorithm
def test_the_algorithm_registers(reinforce):
    assert parts.ONLINE["reinforce"] is reinforce.ReinforceOnline
    algo = algorithms.ALGORITHMS["reinforce"]
    assert algo.online == "reinforce" and not algo.phasic and not algo.intrinsic
    cfg = cli.train_config(_argv("/tmp", "x")[1:])  # the arguments after "train"
    assert cfg.algo == "reinforce" and cfg.validate() is not None


def test_it_trains_through_pair_jax_train(reinforce, tmp_path):
    assert cli.main(_argv(tmp_path, "one")) == 0
    rows = _rows(tmp_path, "one")
    assert [int(r["env_steps"]) for r in rows] == [128, 256, 384]
    for r in rows:
        for key in ("loss/total", "loss/policy", "loss/value", "entropy", "eval_success"):
            assert math.isfinite(float(r[key])), key
    assert float(rows[0]["loss/value"]) != float(rows[-1]["loss/value"])  # it learns


def test_it_is_swept_with_sweep(reinforce, tmp_path):
    argv = _argv(tmp_path, "swept", "--sweep", "ppo.entropy_coef=0.0,0.1",
                 "--run.total-env-steps", "256")
    assert cli.main(argv) == 0
    rows = _rows(tmp_path, "swept")
    assert {(r["variant"], float(r["ppo.entropy_coef"])) for r in rows} == {("0", 0.0),
                                                                           ("1", 0.1)}
    last = {r["variant"]: float(r["loss/total"]) for r in rows if int(r["env_steps"]) == 256}
    assert last["0"] != last["1"]  # the lanes read their own entropy weight
