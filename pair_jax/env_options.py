"""``--env-options KEY=VALUE`` strings, typed by the env's own config class.

``env_overrides(env, options)`` turns ``TrainConfig.env_options`` into the keyword arguments of
``envs_mjx.make(cfg.env, ...)``; a malformed, repeated or unknown key, or a value of
the wrong type, is a ``ConfigError`` naming ``env_options``.
"""

from __future__ import annotations

import ast
import dataclasses
import types
import typing
from typing import Any, Literal

import envs_mjx
from pair_jax.errors import ConfigError


# ------------------------------------------------------------------ env options
def env_config_class(env: str) -> type | None:
    """The config dataclass an env's constructor takes (its ``config`` argument), if any."""
    init = envs_mjx.registry[env].__init__
    try:
        hint = typing.get_type_hints(init).get("config")
    except (NameError, TypeError):
        return None
    candidates = typing.get_args(hint) or (hint,)
    return next((c for c in candidates if dataclasses.is_dataclass(c)), None)


def env_overrides(env: str, options: tuple[str, ...]) -> dict[str, Any]:
    """The keyword overrides of env ``env`` from ``options`` (a ``TrainConfig``'s
    ``env_options``: ``KEY=VALUE`` strings).

    Values are typed by the field types of the env's config class (int, float, bool,
    str, Literal choices, ``X | None``, tuples as comma-separated values); an env
    without a config class gets Python literals (else the raw string). Raises
    ConfigError naming ``env_options`` for a malformed, repeated or unknown key or a
    value of the wrong type.
    """
    if env not in envs_mjx.registry:
        raise ConfigError(f"env: unknown env {env!r}; known envs: {sorted(envs_mjx.registry)}")
    klass = env_config_class(env)
    hints = typing.get_type_hints(klass) if klass is not None else {}
    out: dict[str, Any] = {}
    for item in options:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"env_options: {item!r} is not KEY=VALUE")
        if key in out:
            raise ConfigError(f"env_options: {key!r} is given twice")
        if klass is not None and key not in hints:
            raise ConfigError(f"env_options: {env!r} has no option {key!r}; its options: "
                              f"{sorted(f.name for f in dataclasses.fields(klass))}")
        try:
            out[key] = _parse_value(text.strip(), hints[key]) if key in hints else _literal(text)
        except ValueError as e:
            raise ConfigError(f"env_options: {key}={text!r}: {e}") from None
    return out


def physics_batch(cfg: Any) -> int:
    """The most envs one vectorised physics call of ``cfg``'s run steps: its seeds times
    the largest of the rollout batch, the warm start's, the evaluation episodes and the
    reduction's chunk of failed tasks (what MuJoCo Warp's shared contact pool is sized
    for, ``warp_worlds``)."""
    red = cfg.pair.reduction
    failures = red.chunk or cfg.pair.stores.failure_capacity
    batch = max(cfg.ppo.num_envs, cfg.pair.warm_start.num_envs, cfg.run.eval_episodes,
                failures)
    return cfg.run.num_seeds * batch


def with_physics_batch(cfg: Any, overrides: dict[str, Any]) -> dict[str, Any]:
    """``overrides`` with ``warp_worlds = physics_batch(cfg)`` added when the env runs on
    MuJoCo Warp (``impl=warp``) and ``warp_worlds`` was not given."""
    if overrides.get("impl") != "warp" or overrides.get("warp_worlds"):
        return overrides
    return {**overrides, "warp_worlds": physics_batch(cfg)}


def _literal(text: str) -> Any:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _parse_value(text: str, hint: Any) -> Any:
    """``text`` as a value of type ``hint``; raises ValueError saying what was expected."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is Literal:
        if text not in args:
            raise ValueError(f"must be one of {args}")
        return text
    if origin in (typing.Union, types.UnionType):
        if type(None) in args and text.lower() == "none":
            return None
        rest = [a for a in args if a is not type(None)]
        for a in rest:
            try:
                return _parse_value(text, a)
            except ValueError:
                pass
        raise ValueError(f"must be one of the types {rest} or None")
    if origin is tuple:
        parts = [p.strip() for p in text.strip("()").split(",") if p.strip()]
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_parse_value(p, args[0]) for p in parts)
        if len(parts) != len(args):
            raise ValueError(f"needs {len(args)} comma-separated values")
        return tuple(_parse_value(p, a) for p, a in zip(parts, args))
    if hint is bool:
        if text.lower() in ("true", "1", "yes"):
            return True
        if text.lower() in ("false", "0", "no"):
            return False
        raise ValueError("must be true or false")
    if hint is int:
        return int(text)
    if hint is float:
        return float(text)
    if hint is str:
        return text
    raise ValueError(f"options of type {hint} cannot be set from the command line")
