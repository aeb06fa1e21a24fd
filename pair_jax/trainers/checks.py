"""The checks a config needs its env for (the env's shapes, tokens, levels), and the env.

``make_env(cfg)`` builds the env of ``cfg`` (``ConfigError`` on bad ``env_options``);
``problems(cfg, env)`` lists, one line each naming the field, everything that
cannot run with that env. ``pair_jax.run.build`` reports them with the device checks,
all at once, before anything is built.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import envs_mjx
from envs_mjx.base import GoalEnv
from pair_jax import algorithms
from pair_jax.algorithms import Plan
from pair_jax.blocks import curriculum
from pair_jax.config import (CurriculumConfig, NetworkConfig, PAIRConfig, ParallelConfig,
                             TrainConfig)
from pair_jax.env_options import env_overrides, with_physics_batch
from pair_jax.errors import ConfigError


def make_env(cfg: TrainConfig) -> GoalEnv:
    """The env of ``cfg`` with its ``env_options``; ConfigError naming ``env_options``
    if the env refuses them."""
    # a ConfigError of its own for malformed options
    overrides = env_overrides(cfg.env, cfg.env_options)
    overrides = with_physics_batch(cfg, overrides)  # impl=warp: the pool sized from the batch
    try:
        return envs_mjx.make(cfg.env, **overrides)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"env_options: {e}") from None


def tokens_problem(network: NetworkConfig, env: GoalEnv) -> str | None:
    """``network.kind = 'tokens'`` needs the env's ``object_tokens``."""
    if network.kind != "tokens":
        return None
    obs = jax.ShapeDtypeStruct((env.observation_size,), jnp.float32)
    try:
        jax.eval_shape(env.object_tokens, obs)
    except NotImplementedError as e:
        return f"network.kind: 'tokens' needs object tokens: {e}"
    return None


def curriculum_problem(cur: CurriculumConfig, env: GoalEnv, name: str) -> str | None:
    """The curriculum needs the env's episode levels and one probability per level (``name``:
    the env's, for the message)."""
    if not cur.enabled:
        return None
    info = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).info
    if env.episode_level(info) is None:
        return (f"curriculum.enabled: env {name!r} has no curriculum levels (its "
                "episode_level is None)")
    shape = getattr(jax.eval_shape(env.default_task_params), "shape", None)
    relaxed = shape == (cur.n_levels + 1,) and curriculum.initial_cl_ratio(
        cur, np.asarray(env.default_task_params())) is not None
    if shape != (cur.n_levels,) and not relaxed:
        return (f"curriculum.n_levels: {cur.n_levels} levels, but env {name!r} takes "
                f"task_params of shape {shape} (stacking: one probability per cube count, "
                f"set --curriculum.n-levels to its n_cubes; antmaze: len(goal_radii) + 1)")
    return None


def phase_problems(plan: Plan, pair: PAIRConfig, env: GoalEnv) -> list[str]:
    """What a phasic algorithm (``plan``, under the ``pair`` settings) cannot do with this
    env's episodes."""
    algo = plan.algo
    if algo.trainer != "phase":
        return []
    out = []
    capacity = pair.stores.demo_capacity
    if pair.warm_start.enabled and capacity * env.episode_length < plan.warm_start_transitions:
        out.append(
            f"pair.warm_start.transitions: {plan.warm_start_transitions} steps cannot fit "
            f"pair.stores.demo_capacity = {capacity} episodes of at most "
            f"{env.episode_length} steps")
    horizon = pair.reduction.horizon
    if algo.reduction and horizon not in (None, env.episode_length):
        out.append(f"pair.reduction.horizon: {horizon} != the env's episode_length "
                   f"{env.episode_length} (reduced episodes go into the same dataset)")
    if algo.reduction and algo.networks == "dt":
        out.append("pair.reduction.enabled: phasic DT does not run task reduction (its "
                   "policy needs an episode context)")
    return out


def reward_problem(algo: str, env: GoalEnv, name: str) -> str | None:
    """Only PPO learns from a reward that is not the sparse success (``GoalEnv.
    sparse_reward``): the other algorithms store, relabel or reduce episodes under it."""
    if env.sparse_reward or algo == "ppo":
        return None
    return (f"env_options: env {name!r} with these options rewards more than success (a "
            f"diagnosis setting, e.g. reward=dense or on_success=continue) and {algo} stores, "
            "relabels or reduces episodes under the sparse reward: use --algo ppo, or the "
            "sparse reward")


def backend_problem(parallel: ParallelConfig, env: GoalEnv) -> str | None:
    """MuJoCo Warp's call is not partitioned over devices (no ``shard_map`` here): an
    ``impl=warp`` env runs on one device of one process."""
    physics = getattr(env, "physics", None)
    if physics is None or not physics.warp:
        return None
    devices = parallel.num_devices or len(jax.devices())
    if devices > 1 or parallel.num_processes > 1:
        return (f"parallel.num_devices: env option impl=warp runs on one device ({devices} "
                "asked for; MuJoCo Warp's call is not partitioned over devices): set "
                "--parallel.num-devices 1 or impl=jax")
    return None


def problems(cfg: TrainConfig, env: GoalEnv) -> list[str]:
    """Every problem of ``cfg`` with ``env`` (empty: it can be built)."""
    found = [tokens_problem(cfg.network, env), curriculum_problem(cfg.curriculum, env, cfg.env),
             reward_problem(cfg.algo, env, cfg.env), backend_problem(cfg.parallel, env)]
    return [p for p in found if p] + phase_problems(algorithms.plan(cfg), cfg.pair, env)
