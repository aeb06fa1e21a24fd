"""The hyperparameters a step reads by arithmetic alone, as their own pytree.

A config (``pair_jax.config``) is static: sizes, loop lengths and switches, Python values
that the compiled program is built from. Its sweepable settings (declared so where they
are declared, with ``config.swept``: ``config.SWEEPABLE``) are read only by arithmetic
inside the step (no shape, no Python branch on their value), so they travel apart from it
as ``Hyper``, a pytree whose leaves are scalars, its sections and leaves derived from those
declarations (a field's ``place``): ``of(cfg)`` holds the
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
from operator import attrgetter
from typing import Any

from flax import struct

from pair_jax.config import SWEEPABLE


def _section_of(cls, cfg: Any):
    """The section's numbers as ``cfg`` (its config section, fields of the same names)
    holds them: what a block called with a config alone computes with."""
    return cls(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(cls)})


def _leaves(section: str) -> list[str]:
    """The leaves of one section of ``Hyper`` (``""``: its top level), in declaration
    order."""
    out = []
    for s in SWEEPABLE.values():
        head, dot, leaf = s.place.rpartition(".")
        if head == section and (dot or not section):
            out.append(leaf)
    return out


def _struct(name: str, doc: str, leaves: dict[str, Any], **namespace: Any) -> type:
    """A ``flax.struct`` dataclass of these leaves (a pytree of scalars)."""
    return struct.dataclass(type(name, (), {"__annotations__": leaves, "__doc__": doc,
                                            "__module__": __name__, "__qualname__": name,
                                            **namespace}))


def _section(name: str, section: str, doc: str) -> type:
    return _struct(name, doc, {leaf: Any for leaf in _leaves(section)},
                   of=classmethod(_section_of))


PPOHyper = _section("PPOHyper", "ppo", "PPO's numbers (``ppo.*``): optimiser, returns, "
                    "losses, intrinsic reward.")
BCHyper = _section("BCHyper", "bc", "The offline phase's numbers (``pair.bc.*``).")
AWACHyper = _section("AWACHyper", "awac", "AWAC's numbers (``pair.awac.*``).")
CurriculumHyper = _section("CurriculumHyper", "curriculum",
                           "The curriculum's numbers (``curriculum.*``).")
SECTIONS = {"ppo": PPOHyper, "bc": BCHyper, "awac": AWACHyper, "curriculum": CurriculumHyper}
"""the sections of ``Hyper``: a sweepable field's place is ``<section>.<leaf>`` or a
top-level leaf"""

_stray = [f"{n} (place {s.place!r})" for n, s in SWEEPABLE.items()
          if s.place.count(".") > 1 or s.place.rpartition(".")[0] not in ("", *SECTIONS)]
if _stray:
    raise TypeError(f"swept fields whose place is no leaf of Hyper: {', '.join(_stray)}; "
                    f"give each a place in one of {sorted(SECTIONS)} or a top-level leaf")

Hyper = _struct("Hyper", "Every sweepable field (``pair_jax.config.SWEEPABLE``), by section "
                "(see the module docstring).",
                {**SECTIONS, **{leaf: Any for leaf in _leaves("")}})


def of(cfg: Any) -> Hyper:
    """``cfg``'s (a ``TrainConfig``'s) sweepable settings, as Python numbers."""
    flat = {s.place: attrgetter(name)(cfg) for name, s in SWEEPABLE.items()}
    sections = {s: cls(**{p.partition(".")[2]: v for p, v in flat.items()
                          if p.partition(".")[0] == s})
                for s, cls in SECTIONS.items()}
    return Hyper(**sections, **{p: v for p, v in flat.items() if "." not in p})


def with_values(hp: Hyper, values: dict[str, Any]) -> Hyper:
    """``hp`` with ``values`` (config field -> number or traced scalar) in their places."""
    for name, value in values.items():
        section, _, leaf = SWEEPABLE[name].place.rpartition(".")
        if section:
            hp = hp.replace(**{section: getattr(hp, section).replace(**{leaf: value})})
        else:
            hp = hp.replace(**{leaf: value})
    return hp
