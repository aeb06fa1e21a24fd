"""The hyperparameters a step reads by arithmetic alone, as their own pytree.

A config (``pair_jax.config``) is static: sizes, loop lengths and switches, Python values
that the compiled program is built from. The settings of ``FIELDS`` are also read only
by arithmetic inside the step (no shape, no Python branch on their value), so they travel
apart from it as ``Hyper``, a pytree whose leaves are scalars: ``of(cfg)`` holds the
config's numbers (constants of a one-lane program), and a sweep (``run.sweep``,
``pair_jax.sweep``) replaces the swept leaves by traced ``[L]`` values that one ``vmap``
maps over together with the seeds (``pair_jax.trainers.program``, ``Program.step_lanes``). A step takes the config
through the parts it was built from and ``Hyper`` as an argument: ``step(state, hp)``;
every block takes its section (``PPOHyper``, ...) as a required argument.

A leaf that is ``None`` (``pair.bc.weight_clip`` unset: no clip) is no leaf at all; a
block branches on whether a setting is given, never on whether it is traced.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

from flax import struct

FIELDS: dict[str, tuple[str, str]] = {
    "ppo.learning_rate": ("ppo.learning_rate", "PPO's Adam learning rate"),
    "ppo.adam_eps": ("ppo.adam_eps", "PPO's Adam epsilon"),
    "ppo.max_grad_norm": ("ppo.max_grad_norm", "PPO's global-norm clip"),
    "ppo.gamma": ("ppo.gamma", "discount"),
    "ppo.gae_lambda": ("ppo.gae_lambda", "GAE lambda"),
    "ppo.clip_eps": ("ppo.clip_eps", "policy ratio clip"),
    "ppo.value_clip_eps": ("ppo.value_clip_eps", "value clip"),
    "ppo.value_coef": ("ppo.value_coef", "value loss weight"),
    "ppo.entropy_coef": ("ppo.entropy_coef", "entropy bonus weight"),
    "ppo.intrinsic_alpha": ("ppo.intrinsic_alpha",
                            "scale of the value-difference intrinsic reward"),
    "pair.sl_coef": ("sl_coef", "SIL / SIR: weight of the SL loss"),
    "pair.sl_value_coef": ("sl_value_coef", "SIL / SIR: weight of the SL value loss"),
    "pair.bc.beta": ("bc.beta", "BC weight temperature"),
    "pair.bc.weight_clip": ("bc.weight_clip", "BC weight clip"),
    "pair.bc.ent_coef": ("bc.ent_coef", "BC entropy bonus"),
    "pair.bc.log_prob_floor": ("bc.log_prob_floor", "BC log-probability floor"),
    "pair.bc.learning_rate": ("bc.learning_rate", "BC's Adam learning rate"),
    "pair.bc.max_grad_norm": ("bc.max_grad_norm", "BC's global-norm clip"),
    "pair.reduction.cem.init_std": ("cem_init_std",
                                    "CEM's first-population noise (fraction of the box)"),
    "pair.awac.actor_lr": ("awac.actor_lr", "AWAC actor learning rate"),
    "pair.awac.critic_lr": ("awac.critic_lr", "AWAC critic learning rate"),
    "pair.awac.tau": ("awac.tau", "AWAC target Polyak rate"),
    "pair.awac.temperature": ("awac.temperature", "AWAC weight temperature"),
    "pair.awac.weight_clip": ("awac.weight_clip", "AWAC weight clip"),
    "curriculum.current_prob": ("curriculum.current_prob", "probability of the current level"),
    "curriculum.advance_threshold": ("curriculum.advance_threshold",
                                     "success that advances the level"),
    "curriculum.offline_threshold": ("curriculum.offline_threshold",
                                     "success below which advancing switches offline"),
    "curriculum.level_threshold_cap": ("curriculum.level_threshold_cap",
                                       "cap of the code variant's per-level threshold"),
}
"""config field -> (its place in ``Hyper``, what it is): every setting a sweep may vary"""


def _section_of(cls, cfg: Any):
    """The section's numbers as ``cfg`` (its config section, fields of the same names)
    holds them: what a block called with a config alone computes with."""
    return cls(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(cls)})


@struct.dataclass
class PPOHyper:
    """PPO's numbers (``ppo.*``): optimiser, returns, losses, intrinsic reward."""

    of = classmethod(_section_of)

    learning_rate: Any
    adam_eps: Any
    max_grad_norm: Any
    gamma: Any
    gae_lambda: Any
    clip_eps: Any
    value_clip_eps: Any
    value_coef: Any
    entropy_coef: Any
    intrinsic_alpha: Any


@struct.dataclass
class BCHyper:
    """The offline phase's numbers (``pair.bc.*``)."""

    of = classmethod(_section_of)

    beta: Any
    weight_clip: Any
    ent_coef: Any
    log_prob_floor: Any
    learning_rate: Any
    max_grad_norm: Any


@struct.dataclass
class AWACHyper:
    """AWAC's numbers (``pair.awac.*``)."""

    of = classmethod(_section_of)

    actor_lr: Any
    critic_lr: Any
    tau: Any
    temperature: Any
    weight_clip: Any


@struct.dataclass
class CurriculumHyper:
    """The curriculum's numbers (``curriculum.*``)."""

    of = classmethod(_section_of)

    current_prob: Any
    advance_threshold: Any
    offline_threshold: Any
    level_threshold_cap: Any


@struct.dataclass
class Hyper:
    """Every setting of ``FIELDS``, by section (see the module docstring)."""

    ppo: PPOHyper
    bc: BCHyper
    awac: AWACHyper
    curriculum: CurriculumHyper
    sl_coef: Any
    sl_value_coef: Any
    cem_init_std: Any


SECTIONS = {"ppo": PPOHyper, "bc": BCHyper, "awac": AWACHyper, "curriculum": CurriculumHyper}


def _get(cfg: Any, dotted: str) -> Any:
    return functools.reduce(getattr, dotted.split("."), cfg)


def of(cfg: Any) -> Hyper:
    """``cfg``'s (a ``TrainConfig``'s) settings of ``FIELDS``, as Python numbers."""
    flat = {place: _get(cfg, name) for name, (place, _) in FIELDS.items()}
    sections = {s: cls(**{p.partition(".")[2]: v for p, v in flat.items()
                          if p.partition(".")[0] == s})
                for s, cls in SECTIONS.items()}
    return Hyper(**sections, **{p: v for p, v in flat.items() if "." not in p})


def with_values(hp: Hyper, values: dict[str, Any]) -> Hyper:
    """``hp`` with ``values`` (config field -> number or traced scalar) in their places."""
    for name, value in values.items():
        section, _, leaf = FIELDS[name][0].rpartition(".")
        if section:
            hp = hp.replace(**{section: getattr(hp, section).replace(**{leaf: value})})
        else:
            hp = hp.replace(**{leaf: value})
    return hp
