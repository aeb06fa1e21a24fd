"""Hyperparameter variants in one program (``run.sweep``): a lane of a sweep is the run of
its variant alone, bit for bit; resume; refused fields; every sweepable field traces."""

import csv
import dataclasses
import functools
import io
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx
from pair_jax import cli, config, hyper, sweep
from pair_jax.run import loop
from pair_jax.run.ckpt import portable, store
from pair_jax.run.build import make_trainer
from pair_jax.run.ckpt import CheckpointError
from tests.level_env import LevelLine
from tests.probe_env import LineReach
from tests.test_phase import tiny_line
from tests.test_train import tiny_push

envs_mjx.registry.setdefault("line_reach", LineReach)
envs_mjx.registry.setdefault("level_line", LevelLine)

PER_CALL = 128  # tiny_push: 8 envs x 8 steps x 2 iterations
LRS = (1e-3, 3e-4)
SWEEP = {"run.sweep": ("ppo.learning-rate=1e-3,3e-4",), "run.seed": 3, "run.name": ""}
COMPARED = ("env_steps", "iteration", "seed", "train_success", "loss/total", "entropy",
            "grad_norm", "reward/intrinsic")


def assert_same_lanes(a, b, what=""):
    """Leaves equal bit for bit, but the physics a restored state recomputes
    (``store.derived_physics``)."""
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves(b),
                            strict=True):
        name = jax.tree_util.keystr(path)
        if not store.derived_physics(name):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=what + name)


def rows(run_dir):
    with open(run_dir / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def push_sweep(tmp_path_factory):
    """A sweep of two learning rates (3 calls, stopped after 2 and resumed), and the
    two-seed run of each learning rate alone (3 calls): the same lane count (vmap over
    another number of lanes may round matmuls otherwise, as ``tests/test_seeds.py`` allows)."""
    root = tmp_path_factory.mktemp("sweep")
    alone = [loop.train(tiny_push(root / f"lr{lr}", **{**SWEEP, "run.sweep": (),
                                                       "run.num_seeds": 2,
                                                       "ppo.learning_rate": lr,
                                                       "run.total_env_steps": 3 * PER_CALL}),
                        out=io.StringIO()) for lr in LRS]
    first = tiny_push(root / "sw", **SWEEP, **{"run.total_env_steps": 2 * PER_CALL,
                                               "run.export_every": 1})
    loop.train(first, out=io.StringIO())
    log = io.StringIO()
    swept = loop.train(config.replace(first, **{"run.total_env_steps": 3 * PER_CALL,
                                                "run.progress": True, "run.eval_every": 3}),
                       out=log)
    return alone, swept, log.getvalue(), first


def test_a_lane_equals_its_variant_run_bit_for_bit(push_sweep):
    alone, swept, log, _ = push_sweep
    assert "resuming" in log
    state = swept["state"]
    assert np.asarray(state.env_steps).tolist() == [3 * PER_CALL] * 2
    for v, run in enumerate(alone):  # lane v: seed 3 of learning rate v
        lane = jax.tree.map(lambda x, v=v: x[v], state)
        seed3 = jax.tree.map(lambda x: x[0], run["state"])
        assert_same_lanes(seed3, lane, what=f"lr {LRS[v]}: ")
    # the variants are different runs
    kernel = max(jax.tree_util.tree_leaves(state.params["policy"]), key=lambda x: x.size)
    assert not np.array_equal(kernel[0], kernel[1])


def test_rows_name_the_variant_and_equal_the_separate_runs(push_sweep):
    alone, swept, log, _ = push_sweep
    run_dir = swept["run_dir"]
    assert run_dir.endswith("push-ppo-s3-x2")
    got = rows(Path(run_dir))
    # 3 calls x 2 lanes, the resumed run's rows after the checkpoint only once
    assert len(got) == 6
    assert [(r["variant"], r["seed"]) for r in got[:2]] == [("0", "3"), ("1", "3")]
    assert {float(r["ppo.learning_rate"]) for r in got if r["variant"] == "1"} == {3e-4}
    for v, run in enumerate(alone):
        mine = [{k: r[k] for k in COMPARED} for r in got if r["variant"] == str(v)]
        theirs = [{k: r[k] for k in COMPARED} for r in rows(Path(run["run_dir"]))
                  if r["seed"] == "3"]
        assert mine == theirs
    # the progress line: both variants with their mean and range over the seeds
    last = log.strip().splitlines()[-1]
    assert "2 variants x 1 seed |" in last and "ppo.learning_rate=0.001:" in last
    assert "ppo.learning_rate=0.0003:" in last and " eval " in last


def test_a_sweep_resumes_from_its_portable_file(push_sweep, tmp_path):
    _, swept, _, first = push_sweep
    source = portable.run_file(first)
    header, leaves = portable.load(source)
    assert header["config"]["run"]["sweep"] == list(first.run.sweep)
    cfg = config.replace(first, **{"run.runs_dir": str(tmp_path), "run.resume_from": source,
                                   "run.total_env_steps": 4 * PER_CALL, "run.export_every": 0})
    result = loop.train(cfg, out=io.StringIO())
    assert np.asarray(result["state"].env_steps).tolist() == [4 * PER_CALL] * 2
    assert len(rows(Path(result["run_dir"]))) == 8


def test_a_changed_sweep_does_not_resume(push_sweep):
    _, swept, _, first = push_sweep
    other = config.replace(first, **{"run.sweep": ("ppo.learning_rate=1e-3,1e-2",),
                                     "run.name": "push-ppo-s3-x2"})
    with pytest.raises(CheckpointError, match="run.sweep"):
        loop.train(other, out=io.StringIO())


# ------------------------------------------------------------------- the entries
@pytest.mark.parametrize("entry,match", [
    ("ppo.num_envs=8,16", "run.sweep: ppo.num_envs cannot be swept"),
    ("pair.online_steps=256,512", "run.sweep: pair.online_steps cannot be swept"),
    ("ppo.gamma", "is not FIELD=v1,v2"),
    ("ppo.gamma=0.9", "give two or more finite values"),
    ("ppo.gamma=0.9,x", "the values must be numbers"),
])
def test_bad_entries_are_refused_naming_the_field(entry, match):
    with pytest.raises(config.ConfigError, match=match):
        config.replace(tiny_push("runs"), **{"run.sweep": (entry,)}).validate()


def test_a_variant_that_is_not_a_valid_config_is_refused():
    cfg = config.replace(tiny_push("runs"), **{"run.sweep": ("ppo.gamma=0.9,1.5",)})
    with pytest.raises(config.ConfigError,
                       match=r"run.sweep variant ppo.gamma=1.5: ppo.gamma: 1.5 is outside"):
        cfg.validate()


def test_the_cli_sweep_flags_are_the_grid():
    cfg = cli.train_config(["--env", "push", "--scale", "cpu", "--sweep",
                            "ppo.intrinsic-alpha=0,0.5", "--sweep", "ppo.entropy_coef=0,0.01"])
    assert cfg.run.sweep == ("ppo.intrinsic-alpha=0,0.5", "ppo.entropy_coef=0,0.01")
    assert sweep.variants(cfg.run.sweep) == [
        {"ppo.intrinsic_alpha": a, "ppo.entropy_coef": e} for a in (0, 0.5) for e in (0, 0.01)]
    cfg.validate()
    assert [(lane.variant, lane.seed) for lane in sweep.lanes(cfg.run)] == [(v, 0) for v in range(4)]
    alone = sweep.variant_config(cfg, sweep.variants(cfg.run.sweep)[3])
    assert alone.run.sweep == () and alone.ppo.intrinsic_alpha == 0.5


# ------------------------------------------------------- every field traces
def _trace(cfg, fields):
    """Traces two lanes' init and step of ``cfg`` with ``fields`` traced (a ``vmap`` over
    their hyperparameters, as ``trainers.program`` maps a sweep's lanes)."""
    trainer = make_trainer(cfg)
    values = {name: jnp.asarray([0.25, 0.5], jnp.float32) for name in fields}
    keys = jnp.stack([jax.random.PRNGKey(0), jax.random.PRNGKey(1)])

    def hp(v):
        return hyper.with_values(trainer.hp, v)

    state = jax.eval_shape(jax.vmap(lambda k, v: trainer.init(k, hp(v))), keys, values)
    _, metrics = jax.eval_shape(jax.vmap(lambda s, v: trainer.step(s, hp(v))), state, values)
    assert metrics["finite_params"].shape == (2,)


PPO_FIELDS = [f for f in config.SWEEPABLE if f.startswith(("ppo.", "curriculum."))]
PAIR_FIELDS = [f for f in config.SWEEPABLE if f.startswith(("ppo.", "pair.bc.", "pair.reduction."))]
SIL_FIELDS = ["pair.sl_coef", "pair.sl_value_coef", "pair.bc.log_prob_floor", "ppo.gamma"]
AWAC_FIELDS = [f for f in config.SWEEPABLE if f.startswith("pair.awac.")] + ["ppo.gamma"]


def test_every_sweepable_field_is_traced_somewhere():
    assert set(config.SWEEPABLE) == set(PPO_FIELDS + PAIR_FIELDS + SIL_FIELDS + AWAC_FIELDS)


def test_ppo_and_curriculum_fields_trace(tmp_path):
    from tests.test_curriculum_train import level_cfg
    _trace(level_cfg(tmp_path), PPO_FIELDS)


@pytest.mark.parametrize("algo,fields", [("pair", PAIR_FIELDS), ("sir", SIL_FIELDS),
                                         ("phasic_awac", AWAC_FIELDS)])
def test_phasic_fields_trace(tmp_path, algo, fields):
    changes = {"pair.awac.online_steps": 256, "pair.awac.replay_capacity": 512,
               "pair.awac.batch_size": 32, "pair.awac.updates_per_iteration": 2,
               "pair.awac.offline_updates": 2} if algo == "phasic_awac" else {}
    _trace(tiny_line(tmp_path, algo=algo, **changes), fields)


# ------------------------------------------------------------- PAIR's phases
def test_pair_no_rint_is_the_alpha_0_variant_of_pair(tmp_path):
    """The runner trains Table 1's "w/o r_int" rows as PAIR's ``ppo.intrinsic_alpha = 0``
    variant: bit for bit the lanes of ``pair_no_rint`` (same lane count)."""
    steps = {"run.total_env_steps": 600, "run.seed": 5, "run.name": ""}
    swept = loop.train(tiny_line(tmp_path / "a", **steps,
                                 **{"run.sweep": ("ppo.intrinsic_alpha=0,0.5",)}),
                       out=io.StringIO())
    alone = loop.train(tiny_line(tmp_path / "b", algo="pair_no_rint", **steps,
                                 **{"run.num_seeds": 2}), out=io.StringIO())
    assert int(swept["state"].phase[0]) >= 2
    assert_same_lanes(jax.tree.map(lambda x: x[0], alone["state"]),
                      jax.tree.map(lambda x: x[0], swept["state"]))
    got = rows(Path(swept["run_dir"]))
    assert {r["ppo.intrinsic_alpha"] for r in got} == {"0.0", "0.5"}
    assert all(float(r["reward/intrinsic"]) == 0 for r in got if r["variant"] == "0")
    assert any(float(r["reward/intrinsic"]) != 0 for r in got if r["variant"] == "1")


def _primitives(jaxpr):
    """Every equation of ``jaxpr`` and of the jaxprs inside its equations (maps, scans)."""
    for eqn in jaxpr.eqns:
        yield eqn
        for value in eqn.params.values():
            inner = getattr(value, "jaxpr", None)
            if inner is not None:
                yield from _primitives(getattr(inner, "jaxpr", inner))


def test_the_lanes_start_one_after_another_without_a_batched_qr():
    """A run's start (orthogonal initialisers: QR) maps over the lanes instead of vmapping:
    a batched LAPACK ``geqrf`` on XLA's CPU thread pool never returned on 2 cores (a
    two-seed Push run with 400-300 networks hung before its first call)."""
    cfg = config.replace(tiny_push("runs"), **{"network.policy_hidden": (400, 300),
                                               "network.value_hidden": (400, 300),
                                               "run.sweep": ("ppo.entropy_coef=0,0.01",),
                                               "run.num_seeds": 2})
    trainer = make_trainer(cfg)
    program = trainer.program
    jaxpr = jax.make_jaxpr(program.init_lanes)(program.keys, program.values)
    qr = [e for e in _primitives(jaxpr.jaxpr) if e.primitive.name in ("geqrf", "qr")]
    assert qr and all(v.aval.ndim == 2 for e in qr for v in e.invars)


@dataclasses.dataclass(frozen=True)
class _Declared:
    documented: float = config.swept(1.0)
    """a swept field with its doc"""
    bare: float = config.swept(2.0, place="x.bare")
    plain: int = 3
    """not swept"""


def _hyper_leaves(cls, prefix=""):
    out = []
    for f in dataclasses.fields(cls):
        sub = hyper.SECTIONS.get(f.name) if not prefix else None
        out += _hyper_leaves(sub, f.name + ".") if sub else [prefix + f.name]
    return out


def test_one_declaration_per_swept_setting():
    """A sweepable setting is declared once, on its config field (``config.swept``):
    ``SWEEPABLE`` (the sweep's list and the CLI's help) and ``Hyper``'s leaves are derived
    from it; every one has its doc, its place is a leaf of ``Hyper`` holding the field's
    value, and no leaf of ``Hyper`` lacks a declaration."""
    assert config.sweepable_fields(_Declared) == {
        "documented": config.Sweepable("documented", "a swept field with its doc"),
        "bare": config.Sweepable("x.bare", "")}  # what the check below refuses
    cfg = config.TrainConfig()
    hp = hyper.of(cfg)
    places = [s.place for s in config.SWEEPABLE.values()]
    assert sorted(places) == sorted(_hyper_leaves(hyper.Hyper))
    for name, s in config.SWEEPABLE.items():
        assert s.doc, f"{name}: a swept field without its docstring"
        section, _, leaf = s.place.rpartition(".")
        held = getattr(getattr(hp, section) if section else hp, leaf)
        assert held == functools.reduce(getattr, name.split("."), cfg), name
    assert set(config.SWEEPABLE) >= {"ppo.learning_rate", "pair.bc.beta", "pair.sl_coef",
                                     "pair.reduction.cem.init_std", "curriculum.current_prob"}
    assert "ppo.num_envs" not in config.SWEEPABLE
