"""Hyperparameter variants in one program (``run.sweep``): scalar settings that change no
shape and no loop length, trained side by side with the seeds.

``run.sweep`` holds entries ``FIELD=v1,v2,...`` (``FIELD`` a dotted config path, ``-`` or
``_``); the run's *variants* are the grid of their values, the first entry varying
slowest. The run's state has one *lane* per variant and seed on its leading axis: lane
``v * run.num_seeds + k`` is variant ``v`` with seed ``run.seed + k``, and moves as a
run of ``variant_config(cfg, variants(cfg)[v])`` with that seed would (the values reach
the compiled step as traced leaves of its hyperparameters, ``pair_jax.hyper.Hyper``: see
``pair_jax.trainers.program``).

Only the fields of ``pair_jax.config.SWEEPABLE`` (declared with ``config.swept``) may be
swept: each is read by arithmetic alone inside the compiled step (no Python branch, no
shape). A field that sizes an array or a loop (``ppo.num_envs``, ``pair.online_steps``,
...) or switches a block on or off is refused with one line naming it, by
``TrainConfig.validate``.

This module knows nothing of ``TrainConfig`` but its field names (it sits below
``pair_jax.config``, whose ``validate`` checks the swept names and every variant).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from typing import Any

import jax
import numpy as np

from pair_jax.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class Lane:
    """One entry of a run's leading state axis: a variant and a seed."""

    variant: int
    """index into ``variants(cfg)``"""
    seed: int
    """the seed (``run.seed + k``)"""


def _field(name: str) -> str:
    return name.strip().replace("-", "_")


def parse(entries: tuple[str, ...]) -> tuple[tuple[str, tuple[float, ...]], ...]:
    """``run.sweep``'s entries as ``((field, values), ...)``; ``ConfigError`` naming the
    entry that is malformed, has fewer than two values, or repeats a field (which fields
    may be swept is ``TrainConfig.validate``'s check: this module knows no config)."""
    out: list[tuple[str, tuple[float, ...]]] = []
    for entry in entries:
        name, eq, rest = entry.partition("=")
        name = _field(name)
        if not eq or not name or not rest.strip():
            raise ConfigError(f"run.sweep: {entry!r} is not FIELD=v1,v2,... "
                              "(e.g. ppo.intrinsic-alpha=0,0.5)")
        try:
            values = tuple(float(v) for v in rest.split(","))
        except ValueError:
            raise ConfigError(f"run.sweep: {entry!r}: the values must be numbers") from None
        if len(values) < 2 or not all(math.isfinite(v) for v in values):
            raise ConfigError(f"run.sweep: {entry!r}: give two or more finite values (one "
                              f"value: set --{name.replace('_', '-')} instead)")
        if name in (n for n, _ in out):
            raise ConfigError(f"run.sweep: {name} is swept twice; give its values in one entry")
        out.append((name, values))
    return tuple(out)


def variants(entries: tuple[str, ...]) -> list[dict[str, float]]:
    """The variants of ``run.sweep``'s entries: the grid of their values, the first entry
    varying slowest (``[{}]``: no sweep)."""
    parsed = parse(entries)
    names = [n for n, _ in parsed]
    return [dict(zip(names, combo)) for combo in itertools.product(*(v for _, v in parsed))]


def lanes(run: Any) -> list[Lane]:
    """Every lane of a run (its ``RunConfig``: seeds and sweep), in the order of its
    state's leading axis."""
    seeds = range(run.seed, run.seed + run.num_seeds)
    return [Lane(v, s) for v in range(len(variants(run.sweep))) for s in seeds]


def swept_fields(cfg: Any) -> list[str]:
    """The fields ``cfg``'s sweep varies (empty without one)."""
    return [name for name, _ in parse(cfg.run.sweep)]


def _replace(obj: Any, dotted: str, value: Any) -> Any:
    head, _, rest = dotted.partition(".")
    if not rest:
        return dataclasses.replace(obj, **{head: value})
    return dataclasses.replace(obj, **{head: _replace(getattr(obj, head), rest, value)})


def variant_config(cfg: Any, values: dict[str, float]) -> Any:
    """The config of one variant on its own: ``values`` (numbers) set, no sweep (what a
    separate run of that variant would be given)."""
    for name, value in values.items():
        cfg = _replace(cfg, name, value)
    return _replace(cfg, "run.sweep", ())


def label(values: dict[str, float]) -> str:
    """``field=value`` of a variant, comma separated (``""``: no sweep)."""
    return ",".join(f"{name}={value:g}" for name, value in values.items())


def variant_lanes(cfg: Any, variant: int | None) -> list[int]:
    """The lanes (positions on the state's leading axis, ``lanes``) of ``variant`` of
    ``cfg``'s sweep, in seed order; every lane for None. ``ConfigError`` naming
    ``--variant`` and the valid range when the run has no such variant or no sweep."""
    if variant is None:
        return list(range(len(lanes(cfg.run))))
    grid = variants(cfg.run.sweep)
    if len(grid) == 1:
        raise ConfigError(f"--variant {variant}: this run has no sweep (run.sweep is empty), "
                          "so there is no variant to pick; leave --variant out")
    if not 0 <= variant < len(grid):
        listed = "; ".join(f"{v}: {label(values)}" for v, values in enumerate(grid))
        raise ConfigError(f"--variant {variant}: out of range; this run's sweep has variants "
                          f"0 to {len(grid) - 1} ({listed})")
    return [k for k, lane in enumerate(lanes(cfg.run)) if lane.variant == variant]


def take_lanes(tree: Any, lanes_: list[int], num_lanes: int) -> Any:
    """The part of a run's state (or parameters) that lanes ``lanes_`` hold, as a run of
    those lanes alone holds it: one lane without the lane axis, several with it."""
    if lanes_ == list(range(num_lanes)):
        return tree
    if len(lanes_) == 1:
        return jax.tree.map(lambda x: x[lanes_[0]], tree)
    return jax.tree.map(lambda x: x[np.asarray(lanes_)], tree)


def one_variant(cfg: Any, state: Any, counters: dict[str, Any], variant: int
                ) -> tuple[Any, Any, dict[str, Any]]:
    """Variant ``variant`` of a sweep run as a run of its own (what ``pair-jax export
    --variant`` writes): its config (its values set, no sweep), its lanes' state and
    counters (``seed_env_steps`` cut to its lanes, ``env_steps`` their least)."""
    mine = variant_lanes(cfg, variant)
    steps = [int(counters["seed_env_steps"][k]) for k in mine]
    return (variant_config(cfg, variants(cfg.run.sweep)[variant]),
            take_lanes(state, mine, len(lanes(cfg.run))),
            {**counters, "seed_env_steps": steps, "env_steps": min(steps)})
