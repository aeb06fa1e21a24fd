"""Device memory a config needs, estimated before anything is compiled.

``estimate(cfg)`` adds up the large buffers of a run from the config's capacities and
the env's sizes (observation, action, goal, episode length, one env state, one
snapshot; taken from ``jax.eval_shape``, so nothing is computed): the env states, the
rollout and PPO batch ``[num_envs, unroll]``, PAIR's episodes in progress, dataset and
failure buffer ``[capacity, episode_length]``, the CEM population of task reduction,
parameters with gradients and Adam moments, all times ``run.num_seeds``.
With several devices the batch-sized parts are split over the data axis
(``pair_jax.parallel``). ``check(cfg)`` (called by ``TrainConfig.validate``) compares the
per-device sum with the device's
memory (``memory_stats()['bytes_limit']``, or ``run.memory_limit_gb``) and raises
``ConfigError`` naming the fields of the largest parts when it does not fit. It is an
estimate of the main buffers, not of every temporary, so a config that passes can
still run out of memory; one that fails cannot fit.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import jax
import jax.numpy as jnp

import envs_mjx
from pair_jax.config import ConfigError, TrainConfig

GiB = 2**30
F32 = 4


def _bytes(tree: Any) -> int:
    return sum(math.prod(x.shape) * jnp.dtype(x.dtype).itemsize
               for x in jax.tree_util.tree_leaves(tree))


@lru_cache(maxsize=16)
def env_sizes(name: str) -> dict[str, int]:
    """Sizes of env ``name``: observation, goal, episode length, bytes of one
    auto-resetting env state and of one start snapshot."""
    from envs_mjx.wrappers import AutoReset

    env = envs_mjx.make(name)
    state = jax.eval_shape(AutoReset(env).reset, jax.random.PRNGKey(0))
    raw = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    snapshot = jax.eval_shape(env.snapshot, raw)
    return {"obs": env.observation_size, "goal": env.goal_size, "action": env.action_size,
            "bins": env.action_bins, "episode_length": env.episode_length,
            "state_bytes": _bytes(state), "snapshot_bytes": _bytes(snapshot)}


def network_sizes(cfg: TrainConfig, sizes: dict[str, int]) -> tuple[int, int, int]:
    """``(all parameters, policy parameters, bytes of one policy action)`` of the
    config's networks."""
    from pair_jax.networks import make_networks

    nets = make_networks(cfg.network, sizes["action"], sizes["bins"])
    params = jax.eval_shape(lambda k: nets.init(k, sizes["obs"]), jax.random.PRNGKey(0))

    def count(tree):
        return sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(tree))

    shape, dtype = nets.dist.action_shape_dtype()
    return count(params), count(params["policy"]), math.prod(shape) * jnp.dtype(dtype).itemsize


REPLICATED = ("network.policy_hidden / value_hidden (parameters, gradients, Adam)",
              "run.eval_episodes (evaluation envs)")
"""parts that every device holds whole; the others are split on the data axis"""


def estimate(cfg: TrainConfig, num_devices: int = 1) -> dict[str, int]:
    """Bytes per device of the run's large buffers, keyed by the config fields that
    size them, on a data axis of ``num_devices`` (``pair_jax.parallel``).

    Every part is multiplied by ``run.num_seeds``.
    """
    s = env_sizes(cfg.env)
    p, net = cfg.ppo, cfg.network
    obs, goal, length = s["obs"], s["goal"], s["episode_length"]
    n_params, n_policy, action = network_sizes(cfg, s)
    value_width = sum(net.value_hidden)
    steps = p.num_envs * p.unroll_length
    parts: dict[str, int] = {}
    # the stepped and the freshly reset state of every env (AutoReset computes both)
    parts["ppo.num_envs (env states)"] = 2 * p.num_envs * s["state_bytes"]
    # Transition [T, B] + the flat PPO batch and its shuffled copy + the critic's
    # activations over obs and next_obs
    transition = 2 * obs * F32 + action + goal * F32 + 5 * F32
    ppo_batch = 2 * (obs * F32 + action + 6 * F32)
    parts["ppo.num_envs x ppo.unroll_length (rollout and PPO batch)"] = steps * (
        transition + ppo_batch + 2 * value_width * F32)
    mb = steps // p.num_minibatches
    parts["ppo.num_envs x ppo.unroll_length / ppo.num_minibatches (minibatch activations)"] = (
        3 * mb * (sum(net.policy_hidden) + value_width) * F32)
    opt = 4 * n_params * F32  # parameters, gradients, two Adam moments
    if cfg.algo != "ppo":
        from pair_jax import algorithms

        algo = algorithms.resolve(cfg)
        opt += 3 * n_policy * F32  # the offline phase's gradients and Adam moments
        step = obs * F32 + action + goal * F32 + F32 + 1  # obs, action, achieved, reward, mask
        episode = length * step + s["snapshot_bytes"] + 2 * goal * F32 + 16
        parts["ppo.num_envs x env episode_length (episodes in progress)"] = (
            p.num_envs * episode)
        caps = cfg.pair.stores
        # the dataset, plus the BC weights and values of each of its steps
        parts["pair.stores.demo_capacity x env episode_length (demonstration dataset)"] = (
            caps.demo_capacity * (episode + 2 * length * F32))
        relabel_copy = 2 if algo.relabel else 1
        parts["pair.stores.failure_capacity x env episode_length (failure buffer)"] = (
            relabel_copy * caps.failure_capacity * episode)
        if algo.reduction:
            r = cfg.pair.reduction
            chunk = r.chunk or caps.failure_capacity
            # two imagined observations and two critic passes per candidate
            parts["pair.reduction.cem.population x pair.reduction.chunk (CEM population)"] = (
                chunk * r.cem.population * (2 * obs + 2 * value_width) * F32)
            # the two-segment execution: envs and the stitched episodes of a chunk
            parts["pair.reduction.chunk (reduction rollouts)"] = chunk * (
                2 * s["state_bytes"] + episode)
    parts["network.policy_hidden / value_hidden (parameters, gradients, Adam)"] = opt
    parts["run.eval_episodes (evaluation envs)"] = 2 * cfg.run.eval_episodes * s["state_bytes"]
    return {k: v * cfg.run.num_seeds // (1 if k in REPLICATED else num_devices)
            for k, v in parts.items()}


def device_memory_limit(device=None) -> tuple[int, str] | None:
    """``(bytes, device kind)`` that JAX's allocator may use on ``device`` (default: the
    first), or None where the backend does not say (the CPU)."""
    try:
        device = device or jax.devices()[0]
        stats = device.memory_stats()
    except Exception:  # noqa: BLE001  (a backend without memory statistics)
        return None
    if not stats or not stats.get("bytes_limit"):
        return None
    return int(stats["bytes_limit"]), device.device_kind


def _gib(n: float) -> str:
    return f"{n / GiB:.2f} GiB"


def check(cfg: TrainConfig) -> None:
    """Raises ConfigError when ``estimate(cfg)`` exceeds the memory limit (see the module
    docstring); does nothing where no limit is known."""
    from pair_jax import parallel

    devices = parallel.devices(cfg)
    if cfg.run.memory_limit_gb > 0:
        limit, where = int(cfg.run.memory_limit_gb * GiB), "run.memory_limit_gb"
    else:
        found = device_memory_limit(devices[0])
        if found is None:
            return
        limit, where = found[0], f"the memory of the device ({found[1]})"
    parts = estimate(cfg, len(devices))
    total = sum(parts.values())
    if total <= limit:
        return
    largest = sorted(parts.items(), key=lambda kv: -kv[1])[:3]
    listed = "; ".join(f"{name}: {_gib(b)}" for name, b in largest)
    seeds = f" for run.num_seeds = {cfg.run.num_seeds} seeds" if cfg.run.num_seeds > 1 else ""
    if len(devices) > 1:
        seeds += f" per device of {len(devices)}"
    raise ConfigError(
        f"memory: the config needs about {_gib(total)}{seeds}, more than {where} "
        f"({_gib(limit)}); the largest parts: {listed}. Lower those fields (or "
        "run.num_seeds), or set run.memory_limit_gb if the estimate is wrong."
    )
