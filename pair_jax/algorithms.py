"""PAIR, its ablations and the baselines as one set of switches over the same blocks.

Every algorithm is an ``Algorithm``: which of the shared blocks (PPO updates, the
intrinsic reward, relabeling, task reduction, the offline BC phase, the SL loss
joined to PPO's) it uses. ``plan(cfg)`` ands an algorithm's switches with the
config's own (``pair.relabel.enabled``, ``pair.reduction.enabled``,
``pair.keep_dataset``), so a preset can turn a block off for every algorithm (the
Push preset turns task reduction off, as the paper's Push PAIR does) and the
ablations turn it off whatever the preset says, and works out once the numbers that
follow from them (a ``Plan``: rounds per phase, phases per call, ...). ``ppo`` runs the plain PPO trainer
(``pair_jax.trainers.ppo``); every other algorithm runs the phase trainer
(``pair_jax.trainers.phase``).

========================  ==  ====  =======  ======  =======  =====  ======  ====
algorithm                 RL  rint  relabel  reduce  offline  w-BC   joint   keep
========================  ==  ====  =======  ======  =======  =====  ======  ====
pair                      x   x     x        x       x        x
pair_no_rint              x         x        x       x        x
pair_no_reduction         x   x     x                x        x
pair_no_relabel           x   x              x       x        x
ppo                       x   x
sil                       x   x     x                                x       x
sir                       x   x     x        x                       x       x
gcsl                                x                x
gcsl_buffer                         x                x                       x
phasic_awac               A         x                A
phasic_dt                 x   x     x                DT
========================  ==  ====  =======  ======  =======  =====  ======  ====

(RL: PPO updates in the online phase (A: AWAC updates from a replay buffer
instead, ``pair_jax.trainers.awac``); rint: value-difference intrinsic reward; offline: an
offline phase after each online phase, by default advantage-weighted BC (A:
offline AWAC updates on the dataset; DT: return-conditioned supervised learning
of a decision transformer, ``pair_jax.trainers.dt``, whose policy also acts and is trained
by PPO online); w-BC: advantage weights in it, else plain BC; joint: SIL's SL
loss on the dataset added to PPO's with ``pair.sl_coef``, augmenting after every
PPO iteration; keep: the dataset is a ring buffer kept across phases instead of
being rebuilt each phase.)

The parts are named here and resolved in one table, ``pair_jax.trainers.parts``:
``Algorithm.trainer`` the trainer (``ppo`` or ``phase``), ``Algorithm.networks`` the
networks with their collection (``default`` or ``dt``), ``Algorithm.online`` the
online learner (``ppo`` or ``awac``) and ``Algorithm.offline`` the offline step, one
signature ``step(state, dataset, rng, hp) -> (state, metrics)`` (``awbc``, ``awac``,
``dt``). A new algorithm is an entry of ``ALGORITHMS`` naming its parts
(``docs/adding-an-algorithm.md``). ``pair.warm_start`` (any phasic algorithm) first fills the
dataset with a random policy's successes and relabeled failures and runs one
offline phase on it (paper Sec. 6.1, B.2.1).

This module reads configs but does not import ``pair_jax.config`` (which imports it).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Algorithm:
    """What one ``--algo`` does, as switches over the shared blocks."""

    name: str
    """the --algo name"""
    online_rl: bool = True
    """PPO updates in the online phase (False: the policy only collects data)"""
    intrinsic: bool = True
    """the value-difference intrinsic reward (scale ppo.intrinsic_alpha)"""
    relabel: bool = False
    """relabel failed episodes into demonstrations"""
    reduction: bool = False
    """reduce failed tasks into demonstrations (costs env steps)"""
    offline_bc: bool = False
    """phasic: an offline BC phase after every online phase of pair.online_steps"""
    weighted_bc: bool = True
    """BC weights exp((R - V) / beta); False: plain BC (GCSL has no critic)"""
    joint_sl: bool = False
    """SIL's SL loss joined to PPO's with pair.sl_coef; augment after every PPO iteration"""
    keep_dataset: bool = False
    """the dataset is kept across phases (else rebuilt from the latest phase's data)"""
    trainer: str = "phase"
    """the trainer: 'phase' (pair_jax.trainers.phase) or 'ppo' (pair_jax.trainers.ppo)"""
    networks: str = "default"
    """the networks: 'default' (network.kind's actor and critic) or 'dt' (a decision
    transformer acting on episode contexts)"""
    online: str = "ppo"
    """the online learner: 'ppo' (PPOOnline) or 'awac' (AWACOnline, replay buffer)"""
    offline: str = "awbc"
    """the offline step: 'awbc' (weighted BC, pair_jax.blocks.bc), 'awac' (offline AWAC
    updates), 'dt' (decision-transformer supervised learning)"""

    @property
    def phasic(self) -> bool:
        return self.offline_bc


_PAIR = Algorithm("pair", relabel=True, reduction=True, offline_bc=True)
_SIL = Algorithm("sil", relabel=True, joint_sl=True, keep_dataset=True)
_GCSL = Algorithm("gcsl", online_rl=False, intrinsic=False, relabel=True, offline_bc=True,
                  weighted_bc=False)

ALGORITHMS: dict[str, Algorithm] = {
    a.name: a
    for a in [
        _PAIR,
        dataclasses.replace(_PAIR, name="pair_no_rint", intrinsic=False),
        dataclasses.replace(_PAIR, name="pair_no_reduction", reduction=False),
        dataclasses.replace(_PAIR, name="pair_no_relabel", relabel=False),
        Algorithm("ppo", trainer="ppo"),
        _SIL,
        dataclasses.replace(_SIL, name="sir", reduction=True),
        _GCSL,
        dataclasses.replace(_GCSL, name="gcsl_buffer", keep_dataset=True),
        # Sec. 6.1 / B.2: the offline-RL variants (Push: relabeling only, as PAIR there)
        Algorithm("phasic_awac", online_rl=False, intrinsic=False, relabel=True,
                  offline_bc=True, weighted_bc=False, online="awac", offline="awac"),
        Algorithm("phasic_dt", relabel=True, offline_bc=True, weighted_bc=False,
                  networks="dt", offline="dt"),
    ]
}
"""Every algorithm by name (the choices of ``TrainConfig.algo``)."""


WARM_START_TRANSITIONS = {"awac": 15_000, "dt": 55_000}
"""the warm-start dataset sizes of B.2.1 by offline step (env steps)"""


@dataclass(frozen=True)
class Plan:
    """What ``cfg.algo`` runs under one config: its switches and its numbers, worked out
    once (``plan(cfg)``)."""

    algo: Algorithm
    """the algorithm's switches anded with the config's (see the module docstring)"""
    round_size: int
    """transitions per online round: PPO's batch ``num_envs x unroll_length``, or AWAC's
    ``num_envs x pair.awac.unroll_length``"""
    online_steps: int
    """N_online: ``pair.online_steps``, or ``pair.awac.online_steps`` for AWAC online"""
    online_iterations: int
    """PPO iterations (or collection rounds) per phase: N_online / round, or 1 for the
    non-phasic algorithms (sil, sir augment after every iteration)"""
    phases_per_call: int
    """phases fused into one compiled call: 1 for the phasic algorithms, else
    ``run.iterations_per_call`` (a phase of sil / sir is one PPO iteration)"""
    warm_start_transitions: int
    """the warm-start dataset size: ``pair.warm_start.transitions``, or B.2.1's size for
    the offline step (15k for AWAC, 55k for DT and the others)"""
    problem: str | None
    """why ``cfg.algo`` cannot run under the config, naming the field (None: it can)"""


def plan(cfg: Any) -> Plan:
    """The ``Plan`` of ``cfg`` (a ``TrainConfig``): the one reader of the config here."""
    base, p = ALGORITHMS[cfg.algo], cfg.pair
    a = dataclasses.replace(
        base,
        relabel=base.relabel and p.relabel.enabled,
        reduction=base.reduction and p.reduction.enabled,
        keep_dataset=base.keep_dataset or p.keep_dataset,
    )
    awac = a.online == "awac"
    unroll = p.awac.unroll_length if awac else cfg.ppo.unroll_length
    size = cfg.ppo.num_envs * unroll
    steps = p.awac.online_steps if awac else p.online_steps
    problem = None
    if a.phasic and steps % size:
        field = "pair.awac.online_steps" if awac else "pair.online_steps"
        what = "the collection num_envs x pair.awac.unroll_length" if awac else \
            "the PPO batch num_envs x unroll_length"
        problem = (f"{field}: N_online = {steps} is not a multiple of {what} = "
                   f"{cfg.ppo.num_envs} x {unroll} = {size}")
    elif p.warm_start.enabled and not a.phasic:
        problem = f"pair.warm_start.enabled: algo {cfg.algo!r} has no offline phase to warm-start"
    elif awac and size > p.awac.replay_capacity:
        problem = (f"pair.awac.replay_capacity: {p.awac.replay_capacity} is smaller than one "
                   f"collection round ({size} transitions)")
    elif cfg.algo == "sir" and not a.reduction:
        problem = ("pair.reduction.enabled: algo 'sir' imitates reduction data, but task "
                   "reduction is off (the Push preset turns it off, as the paper's Push PAIR "
                   "does); pass --pair.reduction.enabled")
    ws = p.warm_start.transitions
    if ws is None:
        ws = WARM_START_TRANSITIONS.get(a.offline, 55_000)
    return Plan(
        algo=a, round_size=size, online_steps=steps,
        online_iterations=steps // size if a.phasic else 1,
        phases_per_call=1 if a.phasic else cfg.run.iterations_per_call,
        warm_start_transitions=ws, problem=problem)
