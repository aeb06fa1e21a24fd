"""One runner for the paper's figures and tables: a named experiment is a list of runs.

Usage (from the repository root; re-running the same command resumes):
  python experiments/run.py --list                            # the experiments, runs, groups
  python experiments/run.py push-fig5 --time-budget 540       # GPU: Figure 5, 3 seeds a run
  python experiments/run.py antmaze-fig7 --runs pair ppo      # some runs of an experiment
  python experiments/run.py stacking-table1 --no-group        # every run its own program
  python experiments/run.py push-fig5 --scale cpu --total-env-steps 4096 --seeds 1  # CPU smoke
  python experiments/run.py push-fig5 --report-only           # CSV + PNG of what exists
  python experiments/run.py stacking-table1 -- --env-options variant=arm   # extra train flags

Each run is ``pair-jax train`` of the experiment's env preset at ``--scale`` with the run's
algorithm and flags, all its seeds in one program (``run.num_seeds``), under
``<runs-dir>/<experiment>/<run>/`` (metrics.csv, checkpoints). The runner trains the runs
in order, each in stages of ``stage_env_steps`` samples (a stage ends at the first
compiled call past its target, with a checkpoint); evaluation is the trainer's own,
every ``eval_every`` calls and at the end of every stage (deterministic policy on
``run.eval_episodes`` fresh tasks, the env's named tasks, and a curriculum's top level).
A run stops at ``total_env_steps`` or once its seeds' mean evaluation success has been at
least ``stop_success`` for ``stop_after`` evaluations in a row. No stage starts that
would pass ``--time-budget`` seconds (judged from 1.2 times the last stage of the same
program less its compilation, or, for a program's first stage, from the time already spent); the next command continues
where this one stopped (same machine: the run directories are the state). On a fresh
machine, ``--resume-from DIR`` continues every program from ``DIR/<label>.pair``: after
every stage the runner leaves each program's portable file (pair_jax.run.ckpt.portable:
parameters, optimisers, counters, RNG, config and its metrics CSV so far; no env states
or stores) in ``<out>/ckpt/``, so a long experiment is a chain of bounded commands, each
on a fresh machine, each given the previous command's ``ckpt/`` folder.

Groups: runs whose configs are equal but in ``pair_jax.config.SWEEPABLE`` fields (and their
name), with ``pair_no_rint`` read as ``pair`` with ``ppo.intrinsic_alpha`` 0 (the same
numbers), train as one program, a sweep (``run.sweep``) with one variant per run, when
they are a full grid of the values they vary (``plan``; ``--list`` shows the groups:
Table 1's PAIR with PAIR w/o r_int and SIR with SIR w/o r_int, Fig. 8's PAIR with PAIR
w/o r_int). A group's members are named in the experiment's order, ``a+b``: its
directory ``<runs-dir>/<experiment>/a+b/`` (metrics.csv with ``variant`` and the swept
fields' columns, and ``group.json``: each member's variant) and its portable file
``<out>/ckpt/a__b.pair`` (``+`` written ``__``: the device sends no ``+`` back); it
trains where its first member stands, until every member is done. ``--runs`` trains the
selected members of a group only (one selected: the plain run, in its own directory);
``--no-group`` trains every run on its own. A group is split
into its runs on a machine where it has not started and one of its runs has (that run
goes on), or where its program would not fit the device's memory (the estimate of
``pair_jax.run.memory``, lanes being variants x seeds: Fig. 8's pair + pair_no_rint at the
GPU scale needs about 92 GiB, so on an 80 GiB H100 its runs train apart).

Seeds apart: an experiment with ``seeds_apart`` (AntMaze's Fig. 7 and 8: three PAIR lanes
of the GPU preset ran out of an H100's 80 GB, one takes about 30 GB), or ``--seeds-apart``,
trains each seed of a program as a program of its own, one after another: seed k of run
``a`` in ``<runs-dir>/<experiment>/a.seed<k>/`` with its portable file ``a.seed<k>.pair``;
the report gathers the seeds' rows under the run's label (its ``seed`` column the seed).

After every stage the runner rewrites, under ``--out`` (``experiments/results``):
- ``<experiment>.csv``: one row per evaluation and seed of each run (the members of a
  group under their own labels and algorithms; a run's rows come from its furthest-trained
  copy, its own directory or a group's): experiment, run, algo, seed, env_steps, wall_s
  (training wall-clock of that run's program so far, compilation included), samples_per_s
  (of that seed; its seeds, and a group's runs, train together, so the program's
  throughput is the sum over them), eval_success, ``eval_success_<task>`` for each named
  task, and the curriculum's columns where the env has one: per level n,
  ``eval_success_level_<n>``
  (deterministic policy, fresh tasks of level n) beside ``train_success_level_<n>`` (the
  stochastic policy's success over its last 500 training episodes at level n, the
  authors' ``eval_stack_<n>``: the number Table 1 reports);
- ``<experiment>.png``: success against samples, one panel per success column, one curve
  per run (mean over seeds, min-max band);
- ``<experiment>.json``: per run its final samples, wall-clock, samples/s, final success
  (mean, min, max over seeds; per level both kinds on curriculum envs) and samples to
  reach 0.5 / 0.9 mean success, with the device, versions and date.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


@dataclasses.dataclass(frozen=True)
class Run:
    """One curve of an experiment: an algorithm and the train flags it adds."""

    label: str
    """the run's name (its directory, its rows' ``run``, its curve)"""
    algo: str
    """``--algo`` of pair-jax train"""
    flags: tuple[str, ...] = ()
    """further ``pair-jax train`` flags"""
    env_options: tuple[str, ...] = ()
    """``KEY=VALUE`` env options added to the preset's at either scale (``variant=arm``)"""
    online_factor: float = 1.0
    """``pair.online_steps`` (N_online) as this multiple of the scale's preset (Fig. 8b's
    phase lengths: the same ratio at either scale)"""


@dataclasses.dataclass(frozen=True)
class Experiment:
    """A paper figure or table: runs on one env, to one sample budget."""

    env: str
    """env preset"""
    runs: tuple[Run, ...]
    """the curves, trained in this order"""
    total_env_steps: int
    """samples per run (per seed) at gpu scale"""
    stage_env_steps: int
    """samples per stage at gpu scale (a stage is at least one compiled call)"""
    seeds: int = 3
    """seeds per run, trained in one program"""
    stop_success: float | None = None
    """stop a run once its mean eval success is at least this ..."""
    stop_after: int = 3
    """... for this many evaluations in a row"""
    cpu_total_env_steps: int = 8192
    """samples per run at cpu scale (a smoke run)"""
    note: str = ""
    """what the paper reports, for the summary"""
    flags: tuple[str, ...] = ()
    """``pair-jax train`` flags of every run (before the run's own)"""
    env_options: tuple[str, ...] = ()
    """``KEY=VALUE`` env options of every run (before the run's own)"""
    seeds_apart: bool = False
    """train each seed as its own program (``<run>.seed<k>``), one after another: the
    lanes of all seeds in one program do not fit one card"""


_FIG6 = (
    Run("pair", "pair"),
    Run("awac-scratch", "phasic_awac"),
    Run("awac-warm", "phasic_awac", ("--pair.warm-start.enabled",)),
    # the paper gives no DT batch size; 256 keeps its offline phase short
    Run("dt-scratch", "phasic_dt", ("--pair.bc.batch-size", "256")),
    Run("dt-warm", "phasic_dt", ("--pair.bc.batch-size", "256", "--pair.warm-start.enabled")),
)

_MEAN_ENTROPY = ("--ppo.entropy-reduction", "mean")
_AUTHORS = ("--network.activation", "relu", *_MEAN_ENTROPY)


def _log_std(init: float, low: float, high: float) -> tuple[str, ...]:
    """Flags of a Gaussian policy's initial log-std and its clamp."""
    return ("--network.init-log-std", str(init), "--network.log-std-bounds", str(low), str(high))


# std 0.37 at most (1.1 m of travel in an episode of zero-mean noise, no ant flipped)
_CLAMP1 = (*_MEAN_ENTROPY, *_log_std(-1, -5, -1))
# the first GPU run's noise (log-std -0.5, entropy summed over the 8 dimensions) capped
# at its start; every exploration field given, so that no preset change moves these runs
_OLD_NOISE_CAPPED = ("--ppo.entropy-reduction", "sum", *_log_std(-0.5, -5, -0.5))


# AntMaze's distance curriculum (envs_mjx.antmaze goal_radii): goals within 3, 6, 10, 16 m
# of the start, then the paper's uniform task; the curriculum's paper rule over 5 levels
_RADII = ("goal_radii=3,6,10,16",)
_DISTANCE_CURRICULUM = ("--curriculum.enabled", "--curriculum.n-levels", "5")


EXPERIMENTS: dict[str, Experiment] = {
    "push-fig5": Experiment(
        "push", (Run("pair", "pair"), Run("sil", "sil"), Run("ppo", "ppo"), Run("gcsl", "gcsl"),
                 Run("gcsl_buffer", "gcsl_buffer")),
        total_env_steps=20_000_000, stage_env_steps=2_000_000,
        # a call is 163,840 samples: every 2nd (the preset's 10th left every method at
        # >= 0.9 at its first evaluation on the H100)
        flags=("--run.eval-every", "2"),
        note="Fig. 5: PAIR above SIL above PPO; GCSL fast at first, lower at the end"),
    "push-fig6": Experiment(
        "push", _FIG6, total_env_steps=20_000_000, stage_env_steps=2_000_000,
        flags=("--run.eval-every", "2"),
        note="Fig. 6: phasic AWAC from scratch far below warm-started; phasic DT warm-started "
             "near PAIR with higher variance"),
    "antmaze-fig7": Experiment(
        "antmaze", (Run("pair", "pair"), Run("sir", "sir"), Run("sil", "sil"),
                    Run("gcsl", "gcsl"), Run("ppo", "ppo")),
        total_env_steps=100_000_000, stage_env_steps=10_000_000,
        stop_success=0.9, stop_after=3, cpu_total_env_steps=8192,
        # every method with the distance curriculum: without it no method's ant travels
        # (antmaze-ladder, experiments/results/antmaze-diagnosis.md; docs/departures.md)
        flags=_DISTANCE_CURRICULUM, env_options=_RADII,
        # three PAIR lanes of the GPU preset ran out of an H100's 80 GB (2026-12-22:
        # experiments/results/antmaze-fig7/log-3seeds-oom.txt); one seed takes ~30 GB
        seeds_apart=True,
        note="Fig. 7: only methods with task reduction reach non-zero hard-task success, "
             "PAIR best; GCSL fails (here every method with the distance curriculum)"),
    "pointmaze-fig7": Experiment(
        "pointmaze", (Run("pair", "pair"), Run("sil", "sil"), Run("ppo", "ppo")),
        total_env_steps=20_000_000, stage_env_steps=2_000_000, seeds=2,
        cpu_total_env_steps=150_000,
        note="Fig. 7 on a point mass (not in the paper): the paper's AntMaze finding is that "
             "only methods with task reduction reach non-zero hard-task success, PAIR best"),
    "antmaze-fig8": Experiment(
        "antmaze", (Run("pair", "pair"), Run("pair_no_rint", "pair_no_rint"),
                    Run("pair_no_reduction", "pair_no_reduction"),
                    Run("pair_no_relabel", "pair_no_relabel"),
                    Run("pair-online-x4", "pair", online_factor=4),
                    Run("pair-online-x0.25", "pair", online_factor=0.25)),
        total_env_steps=100_000_000, stage_env_steps=10_000_000,
        stop_success=0.9, stop_after=3, flags=_DISTANCE_CURRICULUM, env_options=_RADII,
        seeds_apart=True,  # as antmaze-fig7's
        note="Fig. 8: no reduction hurts most, no r_int slows PAIR, no relabeling barely "
             "matters; phases must not switch too often (here with the distance curriculum)"),
    "antmaze-explore": Experiment(
        # the authors' MLP Gaussian (policies/mlp.py of their onpolicy_algorithm): ReLU,
        # mean layer gain 0.01, log-std initialised to -1 and clamped to [-5, 0], entropy
        # averaged over action dimensions; in their units, on policy actions in [-1, 1]
        # ("scaled": ScaleActionWrapper) or on raw torques in [-30, 30] (log 30 = 3.40
        # lower here, "raw"); which one their AntMaze used is not public
        # the pairs that differ only in the entropy weight train as one sweep program
        "antmaze", (Run("pair-clamp1-mean", "pair", _CLAMP1),
                    Run("pair-clamp1-ent0", "pair", (*_CLAMP1, "--ppo.entropy-coef", "0")),
                    Run("pair-authors-scaled", "pair", _AUTHORS + _log_std(-1, -5, 0)),
                    Run("pair-noise-capped", "pair", _OLD_NOISE_CAPPED),
                    Run("pair-ent0", "pair", (*_OLD_NOISE_CAPPED, "--ppo.entropy-coef", "0")),
                    Run("pair-authors-raw", "pair", _AUTHORS + _log_std(-4.4, -8.4, -3.4))),
        total_env_steps=30_000_000, stage_env_steps=10_000_000, seeds=1,
        cpu_total_env_steps=8192,
        note="diagnosis, not a paper figure: with the preset's exploration (log-std -0.5, "
             "unclamped, entropy 0.01 summed over the 8 dimensions) PAIR's entropy rose from "
             "8.0 to 12.1 in 1e8 samples and success stayed at 0.08 (H100, 2026-12-17)"),
    "antmaze-ladder": Experiment(
        # issue 42's ladder: what makes the sparse-reward ant travel, each option alone and
        # in the promising combinations, 2e7 samples and one seed a rung, the most
        # promising first (experiments/results/antmaze-diagnosis.md)
        "antmaze", (Run("ppo-curriculum", "ppo", _DISTANCE_CURRICULUM, _RADII),
                    Run("pair-curriculum", "pair", _DISTANCE_CURRICULUM, _RADII),
                    # the authors' code composes the two values by min, the paper by product:
                    # with a discounted sparse value the product is flat along a route
                    # (0.99^t1 * 0.99^t2) and the min peaks at its middle (antmaze.md)
                    Run("pair-curriculum-min", "pair",
                        (*_DISTANCE_CURRICULUM, "--pair.reduction.composition", "min"), _RADII),
                    Run("ppo-all", "ppo", _DISTANCE_CURRICULUM,
                        (*_RADII, "unhealthy_end=true", "on_success=continue")),
                    Run("pair-curriculum-unhealthy", "pair", _DISTANCE_CURRICULUM,
                        (*_RADII, "unhealthy_end=true")),
                    Run("ppo-continue", "ppo", env_options=("on_success=continue",)),
                    Run("ppo-unhealthy", "ppo", env_options=("unhealthy_end=true",)),
                    Run("pair-unhealthy", "pair", env_options=("unhealthy_end=true",))),
        total_env_steps=20_000_000, stage_env_steps=10_000_000, seeds=1,
        cpu_total_env_steps=4096,
        note="diagnosis, not a paper figure: with the paper's env PPO (sparse) and PAIR "
             "reach 0.03 uniform success in 1e7-2e7 samples, the ant ending as far from its "
             "goal as it started (H100/H200, 2026-12-22)"),
    "stacking-table1": Experiment(
        "stacking", (Run("pair", "pair"), Run("pair_no_rint", "pair_no_rint"),
                     Run("sir", "sir"), Run("sir_no_rint", "sir", ("--ppo.intrinsic-alpha", "0")),
                     Run("sil", "sil"),
                     # the paper's Panda arm under end-effector control (docs/departures.md)
                     Run("pair-arm", "pair", env_options=("variant=arm",))),
        total_env_steps=150_000_000, stage_env_steps=10_000_000, cpu_total_env_steps=4096,
        note="Table 1 (6 cubes, 7.5e7 / 1.5e8 samples): PAIR 0.693 / 0.955, PAIR w/o r_int "
             "0.493 / 0.952, SIR 0.026 / 0.815, SIR w/o r_int 0.003 / 0.688, SIL 0 / 0"),
    "stacking-bootstrap": Experiment(
        # the authors' route to level 1 (issue 43; experiments/results/stacking.md): their
        # pick-and-place task (PPO, as their config/pick_and_place.py; PAIR with relabeling
        # and every failure reducible: sub-goals on the table) and level 1 with the hand
        # clearance relaxed, scheduled to 0 by the curriculum (then the curriculum goes on)
        "stacking",
        (Run("pickplace-ppo", "ppo", ("--curriculum.no-enabled",),
             env_options=("task=pick_and_place",)),
         # relabeling on and every failure reducible (the preset reduces only >= 2 cubes)
         Run("pickplace-pair", "pair", ("--curriculum.no-enabled", "--pair.no-online-adaptive",
                                        "--pair.relabel.enabled", "--pair.reduction.min-level",
                                        "1"),
             env_options=("task=pick_and_place",)),
         Run("cl-pair", "pair", ("--curriculum.cl-ratio-step", "0.25"),
             env_options=("cl_ratio=0.5",))),
        total_env_steps=20_000_000, stage_env_steps=10_000_000, seeds=1,
        cpu_total_env_steps=4096,
        note="not a paper figure: the authors' bootstrap (their stack-6 run starts from a "
             "pretrained stack-1 model, after a pick-and-place policy); from scratch, PAIR "
             "stayed at 0.000 on level 1 for 1.05e7 samples (H200, 2026-12-22)"),
}
"""every named experiment"""

BASE_FIELDS = ("experiment", "run", "algo", "seed", "env_steps", "wall_s", "samples_per_s",
               "eval_success")


def run_config(name: str, exp: Experiment, run: Run, args, extra: list[str]):
    """The ``TrainConfig`` of one run of the experiment."""
    from pair_jax import cli, presets

    total = args.total_env_steps or (exp.total_env_steps if args.scale == "gpu"
                                     else exp.cpu_total_env_steps)
    added = (*exp.env_options, *run.env_options)
    preset = presets.preset(exp.env, args.scale)
    options = ("--env-options", *preset.env_options, *added) if added else ()
    if run.online_factor != 1:
        options += ("--pair.online-steps", str(round(preset.pair.online_steps * run.online_factor)))
    return cli.parse_train_args([
        "--env", exp.env, "--scale", args.scale, "--algo", run.algo, *exp.flags, *run.flags,
        *options,
        "--run.name", run.label, "--run.runs-dir", os.path.join(args.runs_dir, name),
        "--run.num-seeds", str(args.seeds or exp.seeds), "--run.seed", str(args.seed),
        "--run.total-env-steps", str(total), *extra,
    ])


@dataclasses.dataclass(frozen=True)
class Group:
    """Runs trained as one program: one run, or runs whose configs differ only in
    ``pair_jax.config.SWEEPABLE`` fields, trained as one sweep (``run.sweep``)."""

    runs: tuple[Run, ...]
    """the members, in training order"""
    sweep: tuple[str, ...] = ()
    """the program's ``run.sweep`` entries (empty: one run)"""
    variant_of: tuple[int, ...] = ()
    """each member's variant (index into ``pair_jax.sweep.variants(sweep)``)"""
    seed: int | None = None
    """the one seed this program trains (``seeds_apart``); None: all the run's seeds"""

    @property
    def label(self) -> str:
        """the program's name, its directory's (``a+b`` for a group, ``a.seed1`` for one
        seed trained apart; its portable file is ``portable_name``'s)"""
        return "+".join(r.label for r in self.runs) + (
            "" if self.seed is None else f"{SEED_APART}{self.seed}")


SEED_APART = ".seed"
"""between a program's runs and its seed, for a seed trained apart (``pair.seed1``)"""


def seeds_apart(exp: Experiment, args) -> bool:
    """Whether the experiment (or ``--seeds-apart``) trains each seed as its own program."""
    return exp.seeds_apart or getattr(args, "seeds_apart", False)


def apart(exp: Experiment, group: Group, args) -> list[Group]:
    """The programs of a group: itself, or one per seed where seeds train apart."""
    if not seeds_apart(exp, args) or group.seed is not None:
        return [group]
    return [dataclasses.replace(group, seed=args.seed + k)
            for k in range(args.seeds or exp.seeds)]


GROUP_FILE = "group.json"
"""in a group's directory: its members' labels and variants (what the report reads)"""


def comparable(cfg):
    """``cfg`` with an algorithm that differs from another only by lacking the intrinsic
    reward written as that one with ``ppo.intrinsic_alpha`` 0 (``pair_no_rint``: ``pair``;
    ``algorithms.intrinsic_alpha`` is the only reader of ``Algorithm.intrinsic``): the
    same numbers, and a config a sweep can hold beside the other's."""
    from pair_jax import algorithms, config

    mine = algorithms.ALGORITHMS[cfg.algo]
    if mine.intrinsic:
        return cfg
    for other in algorithms.ALGORITHMS.values():
        if other.intrinsic and dataclasses.replace(mine, name=other.name, intrinsic=True) == other:
            return config.replace(cfg, algo=other.name, **{"ppo.intrinsic_alpha": 0.0})
    return cfg


def sweep_group(runs: list[Run], cfgs: list) -> Group | None:
    """The runs as one sweep, given their ``comparable`` configs (equal but in sweepable
    fields and ``run.name``): the fields they vary, each member one point of the grid of
    those fields' values; None where they vary none or are not a full grid."""
    import math

    from pair_jax import config, sweep
    from pair_jax.run.ckpt.store import flat_config

    flat = [flat_config(c.to_dict()) for c in cfgs]
    fields = [f for f in config.SWEEPABLE if len({fl[f] for fl in flat}) > 1]
    if any(fl[f] is None for fl in flat for f in fields):  # None (no clip) is no number
        return None
    values = {f: list(dict.fromkeys(float(fl[f]) for fl in flat)) for f in fields}
    points = [tuple(float(fl[f]) for f in fields) for fl in flat]
    if not fields or len(set(points)) != len(runs) \
            or len(runs) != math.prod(len(v) for v in values.values()):
        return None
    entries = tuple(f"{f}={','.join(repr(v) for v in values[f])}" for f in fields)
    grid = [tuple(v[f] for f in fields) for v in sweep.variants(entries)]
    return Group(tuple(runs), entries, tuple(grid.index(p) for p in points))


def plan(name: str, exp: Experiment, runs: list[Run], args, extra: list[str]) -> list[Group]:
    """The programs that train ``runs`` (a selection of the experiment's, in training
    order): those whose ``comparable`` configs are equal but in sweepable fields (and
    ``run.name``) and form a full grid of the values they vary are one group (its members
    in the experiment's order, which names it), trained where its first selected member
    stands; every other run on its own (all of them with ``--no-group``)."""
    from pair_jax import config
    from pair_jax.run.ckpt.store import flat_config

    if getattr(args, "no_group", False):
        return [Group((r,)) for r in runs]
    cfgs = {r.label: comparable(run_config(name, exp, r, args, extra)) for r in runs}
    buckets: dict[tuple, list[Run]] = {}
    for r in sorted(runs, key=list(exp.runs).index):
        flat = flat_config(cfgs[r.label].to_dict())
        if flat["run.sweep"]:  # a run that sweeps already trains on its own
            buckets[("alone", r.label)] = [r]
            continue
        key = tuple(sorted((k, repr(v)) for k, v in flat.items()
                           if k not in config.SWEEPABLE and k != "run.name"))
        buckets.setdefault(key, []).append(r)
    groups = []
    for members in buckets.values():
        g = sweep_group(members, [cfgs[r.label] for r in members]) if len(members) > 1 else None
        groups.extend([g] if g else [Group((r,)) for r in members])
    return sorted(groups, key=lambda g: min(runs.index(r) for r in g.runs))


def group_config(name: str, exp: Experiment, group: Group, args, extra: list[str]):
    """The ``TrainConfig`` of a group's program: its one run's, or the first member's
    ``comparable`` config with the group's ``run.sweep`` under the group's label."""
    from pair_jax import config

    cfg = run_config(name, exp, group.runs[0], args, extra)
    if group.seed is not None:
        cfg = config.replace(cfg, **{"run.seed": group.seed, "run.num_seeds": 1,
                                     "run.name": group.label})
    if len(group.runs) == 1:
        return cfg
    return config.replace(comparable(cfg), **{"run.sweep": group.sweep,
                                               "run.name": group.label})


CKPT = "ckpt"
"""the folder under --out of the runs' portable files (one ``<run>.pair`` each)"""


def portable_name(label: str) -> str:
    """A program's portable file name: its label with a group's ``+`` written ``__``
    (``a__b.pair``), since the device machine does not send back a file whose name holds
    ``+``."""
    from pair_jax.run.ckpt import portable

    return label.replace("+", "__") + portable.SUFFIX


def portable_source(resume_from: str, label: str) -> str:
    """The program's portable file in ``--resume-from`` (``""``: none there); a group's
    file written before 2026-12-22 as ``a+b.pair`` is read too."""
    from pair_jax.run.ckpt import portable

    for name in (portable_name(label), label + portable.SUFFIX):
        path = os.path.join(resume_from, name)
        if resume_from and os.path.exists(path):
            return path
    return ""


def started(runs_dir: str, label: str, resume_from: str) -> bool:
    """A program of this label has state to continue: its directory's metrics, or its
    portable file in ``--resume-from``."""
    return os.path.exists(os.path.join(runs_dir, label, "metrics.csv")) or bool(
        portable_source(resume_from, label))


def settle(name: str, exp: Experiment, group: Group, args, extra: list[str]
           ) -> tuple[list[Group], str]:
    """The programs a planned group trains as on this machine, and why it is split (``""``:
    it is not): a group that has not started is split where one of its members has
    started on its own (that run goes on) or where its program would not fit the
    device's memory (``pair_jax.run.memory``; the runs on their own may)."""
    from pair_jax.run import memory
    from pair_jax.run.build import make_trainer

    if len(group.runs) == 1:
        return [group], ""
    runs_dir = os.path.join(args.runs_dir, name)
    alone = [Group((r,)) for r in group.runs]
    if started(runs_dir, group.label, args.resume_from):
        return [group], ""
    begun = [r.label for r in group.runs if started(runs_dir, r.label, args.resume_from)]
    if begun:
        return alone, f"{', '.join(begun)} started on its own"
    problem = memory.problem(make_trainer(group_config(name, exp, group, args, extra),
                                          check_memory=False))
    return ([group], "") if problem is None else (alone, problem.split(";")[0])


def variant_rows(rows: list[dict], variant: int) -> list[dict]:
    """The metrics rows of one variant of a sweep's program."""
    return [r for r in rows if r.get("variant") not in (None, "")
            and int(float(r["variant"])) == variant]


def member_rows(group: Group, run: Run, rows: list[dict]) -> list[dict]:
    """The metrics rows of one member of a group's program (all of them for a run on its
    own)."""
    if len(group.runs) == 1:
        return rows
    return variant_rows(rows, group.variant_of[group.runs.index(run)])


def read_metrics(run_dir: str, name: str = "metrics.csv") -> list[dict]:
    """A run's metrics.csv rows (empty for a run not started); with ``levels.csv``
    (curriculum envs) its per-level evaluations are joined to the row of the same
    variant (a group's), seed and env steps as ``eval_success_level_<n>``."""
    def rows_of(path):
        if not os.path.exists(path):
            return []
        with open(path, newline="") as f:
            return list(csv.DictReader(f))

    rows = rows_of(os.path.join(run_dir, name))
    def key(r):
        return r.get("variant") or "0", r.get("seed") or "0", r["env_steps"]

    levels = {key(r): r for r in rows_of(os.path.join(run_dir, LEVELS))}
    for r in rows:
        r.update({k: v for k, v in levels.get(key(r), {}).items()
                  if k.startswith("eval_success_level_")})
    return rows


LEVELS = "levels.csv"
"""per-level evaluations of a curriculum run, beside its metrics.csv"""


def evaluate_levels(trainer, ts, run_dir: str) -> None:
    """Appends every lane's success on fresh tasks of each curriculum level (the
    trainer's own evaluation) to ``run_dir/levels.csv``, keyed by seed (and variant, for a
    group's sweep) and env steps."""
    import jax
    import numpy as np

    from pair_jax import sweep

    n = trainer.curriculum.n_levels
    steps = np.atleast_1d(np.asarray(jax.device_get(ts.env_steps)))
    swept = len(trainer.variants) > 1
    # the seed column as in metrics.csv: absent (read as 0) for a one-lane run
    lanes = trainer.lanes if len(steps) > 1 else [sweep.Lane(0, 0)]
    success = {f"eval_success_level_{lv}": trainer.program.evaluate(
        ts, 100 + lv, task_params=jax.nn.one_hot(lv - 1, n))["success"] for lv in range(1, n + 1)}
    path = os.path.join(run_dir, LEVELS)
    new = not os.path.exists(path)
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, [*(["variant"] if swept else []), "seed", "env_steps", *success])
        if new:
            w.writeheader()
        for k, lane in enumerate(lanes):
            w.writerow({**({"variant": lane.variant} if swept else {}), "seed": lane.seed,
                        "env_steps": int(steps[k]),
                        **{c: float(v[k]) for c, v in success.items()}})


CURRICULUM_LEVEL, TRAIN_LEVEL = "curriculum/success_level_", "train_success_level_"
"""metrics.csv's per-level training success (the curriculum's windows) and its name in
the experiment's CSV and summary"""


def evaluation_rows(name: str, run: Run, rows: list[dict]) -> list[dict]:
    """The experiment CSV's rows of one run: its evaluations, with the run's training
    wall-clock summed over the commands (``wall_s`` restarts with each resume)."""
    out, offset, last_wall = [], {}, {}
    for r in rows:
        seed = r.get("seed") or "0"
        wall = float(r["wall_s"])
        if wall < last_wall.get(seed, 0.0):  # a new train() call: its clock restarted
            offset[seed] = offset.get(seed, 0.0) + last_wall[seed]
        last_wall[seed] = wall
        if r.get("eval_success") in (None, ""):
            continue
        total_wall = offset.get(seed, 0.0) + wall
        env_steps = int(float(r["env_steps"]))
        row = {"experiment": name, "run": run.label, "algo": run.algo, "seed": int(seed),
               "env_steps": env_steps, "wall_s": round(total_wall, 1),
               "samples_per_s": round(env_steps / max(total_wall, 1e-9))}
        row.update({k: v for k, v in r.items()
                    if k.startswith("eval_success") or k.startswith("curriculum/")})
        # the authors' eval_stack_<n> (pair.py detailed_stats): success of the last 500
        # training episodes of the stochastic policy at level n, beside the deterministic
        # evaluation eval_success_level_<n>
        row.update({TRAIN_LEVEL + k[len(CURRICULUM_LEVEL):]: v for k, v in r.items()
                    if k.startswith(CURRICULUM_LEVEL)})
        out.append(row)
    return out


def mean_by_evaluation(rows: list[dict], column: str = "eval_success") -> list[tuple[int, float]]:
    """``(env_steps, mean over seeds)`` per evaluation of one run (evaluations are
    matched by their order, seeds of one program evaluating together)."""
    by_seed: dict[int, list[dict]] = {}
    for r in rows:
        by_seed.setdefault(r["seed"], []).append(r)
    n = min(len(v) for v in by_seed.values()) if by_seed else 0
    out = []
    for i in range(n):
        evs = [v[i] for v in by_seed.values()]
        out.append((min(e["env_steps"] for e in evs),
                    sum(float(e[column]) for e in evs) / len(evs)))
    return out


def final_rows(rows: list[dict]) -> list[dict]:
    """Each seed's last evaluation row."""
    last: dict[int, dict] = {}
    for r in rows:
        if r["seed"] not in last or r["env_steps"] >= last[r["seed"]]["env_steps"]:
            last[r["seed"]] = r
    return [last[s] for s in sorted(last)]


def should_stop(exp: Experiment, rows: list[dict], total: int) -> bool:
    """Every seed has spent ``total`` samples, or the seeds' mean success has held
    ``stop_success`` for ``stop_after`` evaluations."""
    if rows and min(r["env_steps"] for r in final_rows(rows)) >= total:
        return True
    means = mean_by_evaluation(rows)
    if exp.stop_success is None or len(means) < exp.stop_after:
        return False
    return all(m >= exp.stop_success for _, m in means[-exp.stop_after:])


def copies(runs_dir: str, label: str) -> list[tuple[str, int | None, int | None]]:
    """Where a run's metrics may be, as ``(directory, variant, seed)``: its own directory
    (variant None), every group directory whose ``group.json`` lists it (its variant), and
    each of those trained for one seed apart (``<program>.seed<k>``: seed k; else None)."""
    out: list[tuple[str, int | None, int | None]] = [(os.path.join(runs_dir, label), None, None)]
    for d in sorted(os.listdir(runs_dir)) if os.path.isdir(runs_dir) else ():
        program, sep, k = d.rpartition(SEED_APART)
        seed = int(k) if sep and k.isdigit() else None
        path = os.path.join(runs_dir, d)
        if seed is not None and program == label:
            out.append((path, None, seed))
        elif d != label and os.path.exists(os.path.join(path, GROUP_FILE)):
            with open(os.path.join(path, GROUP_FILE)) as f:
                variants = json.load(f)["variants"]
            if label in variants:
                out.append((path, int(variants[label]), seed))
    return out


def run_metrics(runs_dir: str, label: str) -> tuple[list[dict], bool]:
    """A run's metrics rows, and whether they are its own directory's file as it is
    (False: a group's member or seeds trained apart, a CSV of their own for the plot). All
    seeds in one program: its furthest-trained copy (``copies``; a tie goes to the first).
    Seeds trained apart (where there are any): each seed's furthest-trained copy, its
    rows' ``seed`` the program's."""
    best: dict[int | None, tuple[int, list[dict], bool]] = {}
    for path, variant, seed in copies(runs_dir, label):
        rows = read_metrics(path)
        if variant is not None:
            rows = variant_rows(rows, variant)
        steps = max((int(float(r["env_steps"])) for r in rows), default=-1)
        if rows and steps > best.get(seed, (-1,))[0]:
            if seed is not None:
                rows = [{**r, "seed": str(seed)} for r in rows]
            best[seed] = (steps, rows, variant is None and seed is None)
    seeds = sorted(k for k in best if k is not None)
    if not seeds:
        return (best[None][1], best[None][2]) if None in best else ([], True)
    return [r for k in seeds for r in best[k][1]], False


def write_report(name: str, exp: Experiment, args) -> tuple[str, str | None, str]:
    """Rewrites the experiment's CSV, PNG and JSON summary; returns their paths. Each run's
    rows come from its furthest-trained copy (``run_metrics``: its own directory or a
    group's), or from each of its seeds trained apart."""
    import tempfile

    from pair_jax import plotting

    runs_dir = os.path.join(args.runs_dir, name)
    rows, per_run, curves = [], {}, {}
    split = tempfile.TemporaryDirectory()  # a group member's rows, as a CSV of its own
    for run in exp.runs:
        metrics, own = run_metrics(runs_dir, run.label)
        r = evaluation_rows(name, run, metrics)
        if r:
            per_run[run.label] = r
            rows.extend(r)
            curves[run.label] = os.path.join(runs_dir, run.label)
            if not own:  # no variant column: one curve (a lane per seed), named by the file
                curves[run.label] = os.path.join(split.name, run.label + ".csv")
                columns = [k for k in dict.fromkeys(k for m in metrics for k in m)
                           if k != "variant"]
                with open(curves[run.label], "w", newline="") as f:
                    w = csv.DictWriter(f, columns, restval="", extrasaction="ignore")
                    w.writeheader()
                    w.writerows(metrics)
    os.makedirs(args.out, exist_ok=True)
    columns = list(BASE_FIELDS) + sorted({k for r in rows for k in r} - set(BASE_FIELDS))
    csv_path = os.path.join(args.out, f"{name}.csv")
    with open(csv_path, "w", newline="") as f:
        w = csv.DictWriter(f, columns, restval="")
        w.writeheader()
        w.writerows(rows)
    png_path = None
    success_columns = [c for c in columns if c.startswith("eval_success")]
    train_columns = [c for c in columns if c.startswith(TRAIN_LEVEL)]
    dirs = list(curves.values())
    if dirs:
        try:
            png_path = plotting.plot_panels(dirs, os.path.join(args.out, f"{name}.png"),
                                            success_columns, title=f"{name} ({exp.env})")
        except (plotting.MissingDependency, ValueError) as e:
            print(f"[{name}] no plot: {e}", file=sys.stderr)
    split.cleanup()
    json_path = os.path.join(args.out, f"{name}.json")
    with open(json_path, "w") as f:
        json.dump(summary(name, exp, per_run, success_columns + train_columns,
                          seeds_apart(exp, args)), f, indent=2)
    return csv_path, png_path, json_path


def summary(name: str, exp: Experiment, per_run: dict[str, list[dict]],
            success_columns: list[str], seeds_apart: bool = False) -> dict:
    """The experiment's JSON summary: per run, its last evaluation and its speed
    (``seeds_apart``: the seeds trained one after another, their clocks add up)."""
    import jax

    from benchmarks.workers import versions
    from pair_jax import __version__

    runs = {}
    for label, rows in per_run.items():
        final = final_rows(rows)
        walls = [r["wall_s"] for r in final]
        wall = sum(walls) if seeds_apart else max(walls)  # together: one clock
        info = {"seeds": len(final), "env_steps": min(r["env_steps"] for r in final),
                "wall_s": wall, "seeds_apart": seeds_apart,
                "samples_per_s_all_seeds": round(sum(r["env_steps"] for r in final)
                                                 / max(wall, 1e-9))}
        for col in success_columns:
            vals = [float(r[col]) for r in final if r.get(col) not in (None, "")]
            if vals:
                info[col] = {"mean": sum(vals) / len(vals), "min": min(vals), "max": max(vals)}
        means = mean_by_evaluation(rows)
        for threshold in (0.5, 0.9):
            hit = [s for s, m in means if m >= threshold]
            info[f"samples_to_{threshold}"] = hit[0] if hit else None
        runs[label] = info
    return {"experiment": name, "env": exp.env, "paper": exp.note,
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(),
            "device": jax.devices()[0].device_kind, "backend": jax.default_backend(),
            "versions": {"pair_jax": __version__, **versions()},
            "runs": runs}


def write_group_file(group: Group, run_dir: str) -> None:
    """``group.json`` in a group's directory: its sweep and each member's variant."""
    os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, GROUP_FILE), "w") as f:
        json.dump({"sweep": list(group.sweep),
                   "variants": {r.label: v for r, v in zip(group.runs, group.variant_of)}},
                  f, indent=2)


def group_done(exp: Experiment, group: Group, metrics: list[dict], name: str,
               total: int) -> bool:
    """Every member of the program has trained to its end (``should_stop``)."""
    for run in group.runs:
        rows = evaluation_rows(name, run, member_rows(group, run, metrics))
        if not rows or not should_stop(exp, rows, total):
            return False
    return True


def train_group(name: str, exp: Experiment, group: Group, args, extra: list[str],
                deadline: float, first_stage_s: float = 0.0) -> tuple[str, float]:
    """Trains one program (a run, or a group's sweep) in stages until every member is done
    or the deadline; returns ``('done' or 'stopped', seconds of its first stage)``.
    ``first_stage_s``: what the first stage (compilation included) is expected to take,
    e.g. the last program's."""
    from pair_jax import config
    from pair_jax.run.build import make_trainer
    from pair_jax.run import loop
    from pair_jax.run.ckpt import portable
    from pair_jax.run.logs import CompileClock

    cfg = group_config(name, exp, group, args, extra)
    cfg.validate()
    total = cfg.run.total_env_steps
    run_dir = os.path.join(cfg.run.runs_dir, cfg.run_name())
    if len(group.runs) > 1:
        write_group_file(group, run_dir)
    source = portable_source(args.resume_from, group.label)
    if source:  # a run directory's checkpoint wins over the file
        header, _ = portable.load(source)
        portable.check_config(source, header, cfg)
        os.makedirs(run_dir, exist_ok=True)
        portable.restore_logs(header, run_dir)  # the rows the stages below go on from
        cfg = config.replace(cfg, **{"run.resume_from": os.path.abspath(source)})
    stage = args.stage_env_steps or (exp.stage_env_steps if args.scale == "gpu"
                                     else max(total // 2, 1))
    trainer, last_stage, first = None, first_stage_s, None
    while True:
        metrics = read_metrics(run_dir)
        if group_done(exp, group, metrics, name, total):
            return "done", first or first_stage_s
        now = time.time()
        if now + 1.2 * last_stage > deadline or now >= deadline:
            return "stopped", first or first_stage_s
        done = max((int(float(r["env_steps"])) for r in metrics
                    if r.get("eval_success") not in (None, "")), default=0)
        target = min(total, done + stage)
        if trainer is None:
            trainer = make_trainer(cfg)
        clock, t0 = CompileClock(), time.time()
        # train() returns once every seed has spent `target` samples
        result = loop.train(config.replace(cfg, **{"run.total_env_steps": target}),
                             trainer=trainer)
        ts = result["state"]
        last_stage = time.time() - t0
        first = first or last_stage  # what the next program's first stage may take
        last_stage -= clock.seconds()  # this program's next stage compiles nothing
        clock.close()
        if trainer.curriculum is not None:
            evaluate_levels(trainer, ts, run_dir)
        export_stage(cfg, group.label, ts, result["calls"], run_dir, args.out)
        write_report(name, exp, args)




def export_stage(cfg, label: str, ts, calls: int, run_dir: str, out: str) -> str:
    """Writes the program's portable file (with its metrics.csv / levels.csv so far) to
    ``<out>/ckpt/<label>.pair`` (a run's label, or a group's ``a__b``), what
    ``--resume-from <out>/ckpt`` continues from."""
    import jax
    import numpy as np

    from pair_jax.run.ckpt import portable

    steps = [int(x) for x in np.atleast_1d(np.asarray(jax.device_get(ts.env_steps)))]
    path = os.path.join(out, CKPT, portable_name(label))
    portable.export(path, ts, cfg, {"calls": calls, "env_steps": min(steps),
                                    "seed_env_steps": steps}, run_dir)
    return path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="experiments/run.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("experiment", nargs="?", help="a name from --list")
    p.add_argument("--list", action="store_true", help="list the experiments and exit")
    p.add_argument("--runs", nargs="+", default=None,
                   help="only these runs (labels), trained in this order (a group trains "
                        "its selected members only)")
    p.add_argument("--no-group", action="store_true",
                   help="train every run as its own program (no grouping of runs that "
                        "differ only in sweepable fields into one sweep)")
    p.add_argument("--scale", default="gpu", choices=("cpu", "gpu"), help="preset scale")
    p.add_argument("--seeds", type=int, default=0, help="seeds per run (0: the experiment's)")
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument("--seeds-apart", action="store_true",
                   help="train each seed as its own program (<run>.seed<k>), one after "
                        "another (the experiment's seeds_apart)")
    p.add_argument("--total-env-steps", type=int, default=0,
                   help="samples per run (0: the experiment's for the scale)")
    p.add_argument("--stage-env-steps", type=int, default=0,
                   help="samples per stage (0: the experiment's; cpu: half the run)")
    p.add_argument("--time-budget", type=float, default=float("inf"),
                   help="seconds this command may train; no stage starts that would pass it")
    p.add_argument("--runs-dir", default=os.path.join(ROOT, "runs", "experiments"))
    p.add_argument("--out", default=os.path.join(ROOT, "experiments", "results"))
    p.add_argument("--report-only", action="store_true", help="only rewrite CSV, PNG, JSON")
    p.add_argument("--resume-from", default="",
                   help="a folder of portable files <run>.pair (an earlier command's "
                        "<out>/ckpt) to continue the runs from on this machine; a run "
                        "directory's own checkpoint wins")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    parser = build_parser()
    args = parser.parse_args(argv[: argv.index("--")] if "--" in argv else argv)
    if args.list or not args.experiment:
        for name, exp in EXPERIMENTS.items():
            if args.list:  # the programs: a group as [a + b: its sweep]
                names = [g.runs[0].label if len(g.runs) == 1 else
                         f"[{' + '.join(r.label for r in g.runs)}: {' '.join(g.sweep)}]"
                         for g in plan(name, exp, list(exp.runs), args, extra)]
            else:
                names = [r.label for r in exp.runs]
            print(f"{name:<16} {exp.env:<9} {', '.join(names)}")
        return 0 if args.list else 2
    if args.experiment not in EXPERIMENTS:
        print(f"error: experiment: unknown {args.experiment!r}; known: {sorted(EXPERIMENTS)}",
              file=sys.stderr)
        return 2
    exp = EXPERIMENTS[args.experiment]
    labels = [r.label for r in exp.runs]
    unknown = sorted(set(args.runs or ()) - set(labels))
    if unknown:
        print(f"error: --runs: {unknown} are not runs of {args.experiment}; its runs: {labels}",
              file=sys.stderr)
        return 2

    import jax

    jax.config.update("jax_compilation_cache_dir",
                      os.environ.get("PAIR_JAX_CACHE", os.path.join(ROOT, ".jax_cache")))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    from pair_jax import config
    from pair_jax.run import loop
    from pair_jax.run.ckpt import store

    deadline = time.time() + args.time_budget
    status, first_stage_s = {}, 0.0
    if not args.report_only:
        by_label = {r.label: r for r in exp.runs}
        runs = [by_label[label] for label in args.runs] if args.runs else list(exp.runs)
        try:
            groups = plan(args.experiment, exp, runs, args, extra)
        except config.ConfigError as e:
            print(f"error: invalid config: {e}", file=sys.stderr)
            return 2
        programs = []
        for planned in groups:
            try:
                settled, why = settle(args.experiment, exp, planned, args, extra)
            except config.ConfigError as e:
                print(f"error: {planned.label}: invalid config: {e}", file=sys.stderr)
                return 2
            if why:
                print(f"[{args.experiment}] {planned.label}: each run on its own ({why})",
                      flush=True)
            programs.extend(p for g in settled for p in apart(exp, g, args))
        for group in programs:
            try:
                status[group.label], first_stage_s = train_group(
                    args.experiment, exp, group, args, extra, deadline, first_stage_s)
            except config.ConfigError as e:
                print(f"error: {group.label}: invalid config: {e}", file=sys.stderr)
                return 2
            except (store.CheckpointError, loop.NonFiniteError) as e:
                print(f"error: {group.label}: {e}", file=sys.stderr)
                return 1
            print(f"[{args.experiment}] {group.label}: {status[group.label]}", flush=True)
    paths = write_report(args.experiment, exp, args)
    print("wrote " + ", ".join(p for p in paths if p))
    if any(s != "done" for s in status.values()):
        print(f"[{args.experiment}] time budget spent; run the same command again to continue")
    return 0


if __name__ == "__main__":
    sys.exit(main())
