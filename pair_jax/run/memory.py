"""Device memory a config needs, estimated before anything is compiled.

``estimate(cfg)`` takes its sizes from the run's own abstract state: ``jax.eval_shape``
of the trainer's ``init`` (``pair_jax.trainers``, so the env's options and every
kind of network are what training allocates; nothing is computed), and adds the
largest temporaries of an iteration: the rollout's ``Transition [T, B]`` (built from the
state's shapes: tracing an env step would cost seconds), the flat PPO batch and its
shuffled copy (``eval_shape`` of ``blocks.ppo.ppo_batch``), the minibatch activations, the CEM
population of one reduction chunk and its two-segment rollouts, the evaluation envs
(and their policy's carry), the gradients of both optimisers. Parts are keyed by the
config fields that size them; everything is multiplied by the lanes (``run.num_seeds`` x
``run.sweep``'s variants). With
several devices the batch-sized parts are split over the data axis
(``pair_jax.blocks.sharding``). ``problem(trainer)`` (part of ``make_trainer``'s pre-flight) compares the
per-device sum with the device's memory (``memory_stats()['bytes_limit']``, or
``run.memory_limit_gb``) and, when it does not fit, says so naming the fields of the
largest parts. Activations are estimated from the networks' widths, not
measured, so a config that passes can still run out of memory; one that fails cannot
fit. How far it is from XLA's own analysis of the compiled step is what
``benchmarks/memory_probe.py`` prints: on the AntMaze GPU preset (PAIR, 2026-12-22) the
CPU's analysis is 1.6x this estimate (the step's state is an argument and an output, not
donated; the temporaries are larger), and three seeds that this estimated at 46 GiB ran
out of an H100's 80 GB (``benchmarks/results/memory-probe-*.json``).
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp

from pair_jax import algorithms, sweep
from pair_jax.blocks.ppo import ppo_batch
from pair_jax.blocks.rollout import Transition
from pair_jax.config import TrainConfig
from pair_jax.nets.actor import actor_of
from pair_jax.nets.dt import batch_context
from pair_jax.trainers.parts import build
from pair_jax.trainers.checks import make_env

GiB = 2**30
F32 = 4

ENVS = "ppo.num_envs (env states)"
ROLLOUT = "ppo.num_envs x ppo.unroll_length (rollout and PPO batch)"
MINIBATCH = "ppo.num_envs x ppo.unroll_length / ppo.num_minibatches (minibatch activations)"
EPISODES = "ppo.num_envs x env episode_length (episodes in progress)"
DEMOS = "pair.stores.demo_capacity x env episode_length (demonstration dataset)"
FAILURES = "pair.stores.failure_capacity x env episode_length (failure buffer)"
REPLAY = "pair.awac.replay_capacity (replay buffer)"
AWAC_BATCH = "pair.awac.batch_size (AWAC minibatch activations)"
CEM = "pair.reduction.cem.population x pair.reduction.chunk (CEM population)"
REDUCTION = "pair.reduction.chunk (reduction rollouts)"
PARAMS = "network.policy_hidden / value_hidden (parameters, gradients, Adam)"
EVAL = "run.eval_episodes (evaluation envs)"

REPLICATED = (PARAMS, EVAL)
"""parts that every device holds whole; the others are split on the data axis"""


def _bytes(tree: Any) -> int:
    return sum(math.prod(x.shape) * jnp.dtype(x.dtype).itemsize
               for x in jax.tree_util.tree_leaves(tree))


def rollout_shape(trainer, state) -> Any:
    """The abstract ``Transition [T, B]`` of one online round of ``trainer`` from ``state``
    (``T``: ``ppo.unroll_length``, phasic AWAC's ``pair.awac.unroll_length``), built from
    the state's shapes without tracing an env step (which costs seconds of CPU time)."""
    cfg = trainer.cfg
    t = cfg.pair.awac.unroll_length if is_awac(trainer) else cfg.ppo.unroll_length
    env_state = state.env_state
    b = env_state.obs.shape[0]
    obs = env_state.obs
    if cfg.algo == "phasic_dt":  # the transformer's input: each env's episode context
        cur, dt = state.assembler.current, cfg.pair.dt
        obs = jax.eval_shape(lambda c, o: batch_context(c.obs, c.action, c.reward, c.length, o,
                                                        dt.context, dt.target_return),
                             cur, env_state.obs)
    shape, dtype = trainer.nets.dist.action_shape_dtype()

    def steps(x, lead=(t, b)):
        return jax.tree.map(lambda a: jax.ShapeDtypeStruct(lead + a.shape[1:], a.dtype), x)

    scalar = jax.ShapeDtypeStruct((t, b), jnp.float32)
    env = trainer.env
    level = env.episode_level(env_state.info)
    ended = jax.eval_shape(lambda k: env.episode_diagnostics(env.reset(k)),
                           jax.random.PRNGKey(0))
    return Transition(
        obs=steps(obs), action=jax.ShapeDtypeStruct((t, b) + shape, dtype), log_prob=scalar,
        reward=scalar, success=scalar, truncation=scalar, done=scalar, next_obs=steps(obs),
        achieved_goal=jax.ShapeDtypeStruct((t, b, trainer.env.goal_size), jnp.float32),
        level=None if level is None else steps(level),
        ended={name: scalar for name in ended})


def ppo_batch_shape(trainer, state, tr) -> Any:
    """The abstract flat PPO batch ``blocks.ppo.ppo_batch`` builds from ``tr``."""
    return jax.eval_shape(lambda p, t: ppo_batch(trainer.nets, p, t, trainer.cfg.ppo,
                                                 trainer.hp.ppo, intrinsic_on=False)[0],
                          state.params, tr)


def is_awac(trainer) -> bool:
    """Whether ``trainer`` learns online with AWAC (``pair_jax.trainers.awac``)."""
    return algorithms.ALGORITHMS[trainer.cfg.algo].online == "awac"


_PROBE = 97
"""the batch of the traced forward passes (a prime, so that no other axis matches it)"""


def _batched_outputs(jaxpr, out: list[int]) -> None:
    """Bytes of every value in ``jaxpr`` (and its sub-programs) whose leading axis is
    the probe batch."""
    for eqn in jaxpr.eqns:
        for v in eqn.outvars:
            shape = getattr(v.aval, "shape", ())
            if shape and shape[0] == _PROBE:
                out.append(math.prod(shape) * jnp.dtype(v.aval.dtype).itemsize)
        for p in eqn.params.values():
            for sub in (p if isinstance(p, (tuple, list)) else (p,)):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    _batched_outputs(inner, out)


def activation_bytes(trainer, params, obs) -> tuple[int, int]:
    """``(kept, peak)`` bytes per sample of the networks' forward pass, read off its
    traced program (``jax.make_jaxpr``, nothing computed) on a probe batch of ``obs``
    (one step's policy input, any leading shape stripped): ``kept`` sums every
    intermediate of the policy and the critic (what a gradient step keeps for its
    backward pass; an upper bound, as XLA fuses elementwise steps), ``peak`` is twice
    the critic's largest intermediate (a forward pass without gradient)."""

    probe = jax.tree.map(lambda a: jax.ShapeDtypeStruct((_PROBE,) + a.shape, a.dtype), obs)
    nets = trainer.nets

    def sizes(fn):
        out: list[int] = []
        _batched_outputs(jax.make_jaxpr(fn)(params, probe).jaxpr, out)
        return out or [0]

    policy = sizes(lambda p, o: nets.policy_out(p, o))
    # phasic AWAC's critics are Q networks of the same widths as its actor
    value = policy if is_awac(trainer) else sizes(lambda p, o: nets.values(p, o))
    return -(-(sum(policy) + sum(value)) // _PROBE), -(-2 * max(value) // _PROBE)


def estimate(cfg: TrainConfig, num_devices: int = 1, trainer=None) -> dict[str, int]:
    """Bytes per device of the run's large buffers, keyed by the config fields that
    size them, on a data axis of ``num_devices`` (``pair_jax.blocks.sharding``).

    ``trainer``: a trainer of ``cfg`` already built (default: one is built here, without
    checks or compiling anything). Every part is multiplied by the run's lanes
    (``run.num_seeds`` x ``run.sweep``'s variants).
    """
    if trainer is None:
        trainer = build(cfg.validate(), make_env(cfg))
    s = trainer.one_seed_abstract()  # shared with the trainer's shardings
    p = cfg.ppo
    length = trainer.env.episode_length
    algo = getattr(trainer, "algo", None)
    parts: dict[str, int] = {}
    # the stepped and the freshly reset state of every env (AutoReset computes both)
    env_state = _bytes(s.env_state)
    per_env = env_state // p.num_envs
    parts[ENVS] = 2 * env_state
    # Transition [T, B] + the flat PPO batch and its shuffled copy + the critic's
    # activations over obs and next_obs
    tr = rollout_shape(trainer, s)
    steps = math.prod(tr.reward.shape)
    one_obs = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape[2:], a.dtype), tr.obs)
    kept, peak = activation_bytes(trainer, s.params, one_obs)
    rollout = _bytes(tr)
    if algo is None or algo.online_rl:
        # + the flat batch and its shuffled copy + the critic's pass over obs and next_obs
        rollout += 2 * _bytes(ppo_batch_shape(trainer, s, tr)) + steps * peak
        parts[MINIBATCH] = steps // p.num_minibatches * kept
    parts[ROLLOUT] = rollout
    grads = _bytes(s.params)  # the PPO update's gradients
    if algo is not None:
        episode = _bytes(s.assembler) // p.num_envs
        parts[EPISODES] = _bytes(s.assembler)
        # the dataset, plus the BC weights and values of each of its steps
        parts[DEMOS] = _bytes(s.demos) + 2 * cfg.pair.stores.demo_capacity * length * F32
        parts[FAILURES] = (2 if algo.relabel else 1) * _bytes(s.failures)
        if is_awac(trainer):
            parts[REPLAY] = _bytes(s.replay)
            # actor and twin critics on a minibatch of replay or dataset transitions
            parts[AWAC_BATCH] = 2 * cfg.pair.awac.batch_size * kept
        grads += _bytes(s.params["policy"])  # the offline phase's gradients
        if algo.reduction:
            r = cfg.pair.reduction
            chunk = r.chunk or cfg.pair.stores.failure_capacity
            obs = trainer.env.observation_size
            # two imagined observations per candidate and a critic pass over them
            parts[CEM] = chunk * r.cem.population * (2 * obs * F32 + peak)
            # the two-segment execution: envs and the stitched episodes of a chunk
            parts[REDUCTION] = chunk * (2 * per_env + episode)
    parts[PARAMS] = _bytes(s.params) + _bytes(s.opt_state) + grads + _bytes(
        getattr(s, "bc_opt_state", ()))
    e = cfg.run.eval_episodes
    evaluation = 2 * e * per_env
    if e:
        eval_state = jax.tree.map(lambda x: jax.ShapeDtypeStruct((e,) + x.shape[1:], x.dtype),
                                  s.env_state)
        actor = actor_of(trainer.nets)
        evaluation += _bytes(jax.eval_shape(lambda prm, st: actor.init(prm, st, length),
                                            s.params, eval_state))
    parts[EVAL] = evaluation
    lanes = len(sweep.lanes(cfg.run))
    return {k: v * lanes // (1 if k in REPLICATED else num_devices)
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


def problem(trainer) -> str | None:
    """Why ``trainer``'s config cannot fit its devices' memory (see the module docstring),
    or None; None also where no limit is known (the CPU without run.memory_limit_gb)."""
    cfg = trainer.cfg
    devices = list(trainer.mesh.devices.flat)
    if cfg.run.memory_limit_gb > 0:
        limit, where = int(cfg.run.memory_limit_gb * GiB), "run.memory_limit_gb"
    else:
        found = device_memory_limit(devices[0])
        if found is None:
            return None
        limit, where = found[0], f"the memory of the device ({found[1]})"
    parts = estimate(cfg, len(devices), trainer)
    total = sum(parts.values())
    if total <= limit:
        return None
    largest = sorted(parts.items(), key=lambda kv: -kv[1])[:3]
    listed = "; ".join(f"{name}: {_gib(b)}" for name, b in largest)
    variants = len(sweep.variants(cfg.run.sweep))
    seeds = f" for run.num_seeds = {cfg.run.num_seeds} seeds" if cfg.run.num_seeds > 1 else ""
    if variants > 1:
        seeds += f" x {variants}" if seeds else f" for {variants}"
        seeds += " run.sweep variants"
    if len(devices) > 1:
        seeds += f" per device of {len(devices)}"
    return (f"memory: the config needs about {_gib(total)}{seeds}, more than {where} "
            f"({_gib(limit)}); the largest parts: {listed}. Lower those fields (or "
            "run.num_seeds, run.sweep), or set run.memory_limit_gb if the estimate is wrong.")
