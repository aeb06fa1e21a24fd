"""Phasic AWAC (paper Sec. 6.1 and Appendix B.2.1): AWAC updates online and offline.

AWAC (Nair et al., 2020) trains an actor ``pi(a|s,g)`` and twin critics
``Q_1, Q_2(s, a, g)`` with Polyak-averaged targets:

- critics: ``0.5 sum_j (Q_j(s, a) - y)^2``, ``y = r + gamma (1 - term)
  E_{a' ~ pi(s')} min_j Q'_j(s', a')`` (no bootstrap on success, bootstrap on a
  time-limit end);
- actor: ``-mean(w * log pi(a|s))`` with ``w = exp(A / lambda)``, ``A = min_j
  Q_j(s, a) - E_{a' ~ pi(s)} min_j Q_j(s, a')``; by default the weights are a
  softmax over the minibatch times its size, as the reference implementation does
  (``pair.awac.normalize_weights``);
- targets: ``Q' <- tau Q + (1 - tau) Q'`` after every step.

``E_pi`` is exact for a categorical policy whose joint actions can be enumerated
(Push: 3 x 3 = 9), else a mean over ``pair.awac.num_action_samples`` samples.
Critics read the env action in ``[-1, 1]`` (bins mapped as the env maps them)
next to the normalised observation.

"Original AWAC performs a single fine-tuning phase after offline pretraining ...
Following the phasic framework of PAIR, we alternate between offline and online
AWAC updates": a phase here is

1. online (``AWACTrainer.iteration``, ``pair.awac.online_steps / (num_envs x
   unroll)`` rounds; B.2.1: "switches from online to offline training after
   collecting 200k online samples"): collect with the stochastic actor, every step
   into a replay buffer of ``replay_capacity`` transitions (a ring), ended
   episodes into the dataset / failure buffer as PAIR does, then
   ``updates_per_iteration`` AWAC steps on uniform replay minibatches;
2. augmentation: failed episodes relabeled into the dataset (PAIR's ``augment``);
3. offline (``awac_offline``): ``offline_updates`` AWAC steps on uniform
   minibatches of the dataset's transitions (the phase's successful
   demonstrations; a demonstration's last step is terminal).

The same actor, critics and Adam states carry through both kinds of update. The
replay buffer holds online transitions only (the dataset is not copied into it).
"""

from __future__ import annotations

import dataclasses
import itertools
from functools import partial
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from pair_jax import algorithms, phase
from pair_jax.config import AWACConfig, TrainConfig
from pair_jax.episodes import EpisodeStore, store_valid_steps
from pair_jax.networks import MLP, ActionDist, Networks
from pair_jax.rollout import episode_stats
from pair_jax.train import all_finite

MAX_ENUMERATED_ACTIONS = 256
"""joint discrete actions up to which E_pi Q is computed exactly"""
_STEP_METRICS = ("loss/awac_critic", "loss/awac_actor", "awac/nll", "awac/q", "awac/target",
                 "awac/advantage", "awac/weight_max", "awac/actor_grad_norm",
                 "awac/critic_grad_norm")
"""what ``awac_update`` reports"""


# -------------------------------------------------------------------- critics
class TwinQ(nn.Module):
    """Two independent MLP critics ``Q_j(s, a)``: ``[..., O] x [..., A] -> [2, ...]``."""

    hidden: tuple[int, ...]
    activation: str

    @nn.compact
    def __call__(self, obs, action):
        x = jnp.concatenate([obs, action.astype(obs.dtype)], axis=-1)
        twin = nn.vmap(MLP, variable_axes={"params": 0}, split_rngs={"params": True},
                       in_axes=None, out_axes=0, axis_size=2)
        return twin(self.hidden, 1, self.activation)(x)[..., 0]


def joint_action_table(dist: ActionDist) -> np.ndarray | None:
    """Every joint action ``[J, A]`` (int bins) of a small categorical space, else None."""
    if dist.bins is None or dist.bins ** dist.action_size > MAX_ENUMERATED_ACTIONS:
        return None
    return np.asarray(list(itertools.product(range(dist.bins), repeat=dist.action_size)),
                      np.int32)


@dataclasses.dataclass(frozen=True)
class AWACNetworks:
    """The actor (``pair_jax.networks.Networks``' policy), the twin critics and how to
    take expectations over the policy. ``params``: ``{'policy', 'q', 'q_target',
    'obs_stats'}``."""

    nets: Networks
    q: TwinQ
    table: Any  # np.ndarray [J, A] | None
    num_samples: int

    @property
    def dist(self) -> ActionDist:
        return self.nets.dist

    def norm(self, params, obs):
        return self.nets._norm(params, obs)

    def q_values(self, q_params, obs_n, action):
        """``[2, ...]`` of normalised observations and *policy* actions."""
        return self.q.apply(q_params, obs_n, self.dist.to_env_action(action))

    def expected_q(self, q_params, obs_n, out, rng):
        """``E_{a ~ pi} min_j Q_j(s, a)`` ``[N]`` for policy outputs ``out`` at ``obs_n [N, O]``."""
        n = obs_n.shape[0]
        if self.table is not None:
            table = jnp.asarray(self.table)  # [J, A]
            logp = jax.nn.log_softmax(out, axis=-1)  # [N, A, bins]
            dims = jnp.arange(table.shape[1])[None, :]
            lp = jnp.sum(logp[:, dims, table], axis=-1)  # [N, J]
            j = table.shape[0]
            obs = jnp.broadcast_to(obs_n[:, None], (n, j, obs_n.shape[-1]))
            q = self.q_values(q_params, obs, jnp.broadcast_to(table[None], (n,) + table.shape))
            return jnp.sum(jnp.exp(lp) * q.min(axis=0), axis=-1)
        keys = jax.random.split(rng, self.num_samples)
        actions = jax.vmap(lambda k: self.dist.sample(out, k))(keys)  # [S, N, ...]
        obs = jnp.broadcast_to(obs_n[None], (self.num_samples,) + obs_n.shape)
        return self.q_values(q_params, obs, actions).min(axis=0).mean(axis=0)



def make_awac_networks(nets: Networks, cfg: TrainConfig) -> AWACNetworks:
    net = cfg.network
    return AWACNetworks(nets, TwinQ(tuple(net.value_hidden), net.activation),
                        joint_action_table(nets.dist), cfg.pair.awac.num_action_samples)


def make_optimizer(lr: float, max_grad_norm: float) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(max_grad_norm), optax.adam(lr))


# ---------------------------------------------------------------- transitions
@struct.dataclass
class TransitionBatch:
    """Transitions ``[N, ...]``: ``terminal`` = no bootstrap (success); ``mask`` = real."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminal: jax.Array
    mask: jax.Array


@struct.dataclass
class Replay:
    """A ring buffer of online transitions; ``data.mask`` marks filled slots."""

    data: TransitionBatch
    next_index: jax.Array
    size: jax.Array

    @property
    def capacity(self) -> int:
        return self.data.reward.shape[0]


def replay_init(capacity: int, obs: jax.Array, action: jax.Array) -> Replay:
    """An empty buffer shaped after unbatched examples ``obs [O]`` and ``action [...]``."""
    z = lambda x: jnp.zeros((capacity,) + tuple(x.shape), x.dtype)  # noqa: E731
    data = TransitionBatch(obs=z(obs), action=z(action), reward=jnp.zeros(capacity),
                           next_obs=z(obs), terminal=jnp.zeros(capacity, bool),
                           mask=jnp.zeros(capacity, bool))
    return Replay(data=data, next_index=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def replay_add(replay: Replay, batch: TransitionBatch) -> Replay:
    """Writes the ``N <= capacity`` rows of ``batch`` at the ring's head (its ``mask`` is
    ignored: every row is a real transition)."""
    cap, n = replay.capacity, batch.reward.shape[0]
    if n > cap:
        raise ValueError(f"{n} transitions do not fit a replay buffer of {cap}")
    idx = (replay.next_index + jnp.arange(n)) % cap
    batch = batch.replace(mask=jnp.ones((n,), bool))
    data = jax.tree.map(lambda buf, x: buf.at[idx].set(x), replay.data, batch)
    return replay.replace(data=data,
                          next_index=((replay.next_index + n) % cap).astype(jnp.int32),
                          size=jnp.minimum(replay.size + n, cap).astype(jnp.int32))


def replay_sample(replay: Replay, rng: jax.Array, num: int) -> TransitionBatch:
    """``num`` transitions uniformly (with replacement) from the filled slots (all
    masked out while the buffer is empty)."""
    idx = jax.random.randint(rng, (num,), 0, jnp.maximum(replay.size, 1))
    return jax.tree.map(lambda x: x[idx], replay.data)


def dataset_transitions(demos: EpisodeStore) -> TransitionBatch:
    """The dataset's steps as flat transitions ``[C * L]``.

    ``next_obs`` of step ``t`` is the stored observation of step ``t + 1``; a
    last step is kept only if it is terminal (reward 1: every demonstration ends
    so), since the observation after it is not stored.
    """
    d = demos.data
    valid = store_valid_steps(demos)
    length = d.max_length
    last = jnp.arange(length)[None, :] == (d.length - 1)[:, None]
    terminal = d.reward > 0.5
    next_obs = jnp.concatenate([d.obs[:, 1:], d.obs[:, -1:]], axis=1)
    flat = lambda x: x.reshape((-1,) + x.shape[2:])  # noqa: E731
    return TransitionBatch(obs=flat(d.obs), action=flat(d.action),
                           reward=flat(d.reward).astype(jnp.float32), next_obs=flat(next_obs),
                           terminal=flat(terminal), mask=flat(valid & (~last | terminal)))


# --------------------------------------------------------------------- update
def awac_update(model: AWACNetworks, optimizers, params, opt_state, batch: TransitionBatch,
                rng: jax.Array, cfg: AWACConfig, gamma: float):
    """One AWAC step (critics, actor, Polyak targets) on a minibatch ``[N]``.

    ``optimizers`` and ``opt_state`` are ``{'actor', 'critic'}``; losses are means
    over ``batch.mask``. Returns ``(params, opt_state, metrics)``.
    """
    k_next, k_v = jax.random.split(rng)
    mask = batch.mask.astype(jnp.float32)
    n = jnp.maximum(jnp.sum(mask), 1.0)
    obs_n = model.norm(params, batch.obs)
    next_n = model.norm(params, batch.next_obs)
    policy = model.nets.policy

    next_out = policy.apply(params["policy"], next_n)
    v_next = model.expected_q(params["q_target"], next_n, next_out, k_next)
    target = jax.lax.stop_gradient(
        batch.reward + gamma * (1.0 - batch.terminal.astype(jnp.float32)) * v_next)

    def critic_loss(q_params):
        q = model.q_values(q_params, obs_n, batch.action)  # [2, N]
        return 0.5 * jnp.sum(mask * jnp.sum((q - target) ** 2, axis=0)) / n, q

    out = policy.apply(params["policy"], obs_n)
    q_data = model.q_values(params["q"], obs_n, batch.action).min(axis=0)
    v = model.expected_q(params["q"], obs_n, jax.lax.stop_gradient(out), k_v)
    adv = q_data - v
    if cfg.normalize_weights:
        logits = jnp.where(batch.mask, adv / cfg.temperature, -1e30)
        weights = jax.nn.softmax(logits) * n
    else:
        weights = jnp.exp(adv / cfg.temperature)
    if cfg.weight_clip is not None:
        weights = jnp.minimum(weights, cfg.weight_clip)
    weights = jax.lax.stop_gradient(jnp.where(batch.mask, weights, 0.0))

    def actor_loss(policy_params):
        log_prob = model.dist.log_prob(policy.apply(policy_params, obs_n), batch.action)
        return -jnp.sum(weights * log_prob) / n, -jnp.sum(mask * log_prob) / n

    (l_critic, q), g_critic = jax.value_and_grad(critic_loss, has_aux=True)(params["q"])
    (l_actor, nll), g_actor = jax.value_and_grad(actor_loss, has_aux=True)(params["policy"])
    up_c, st_c = optimizers["critic"].update(g_critic, opt_state["critic"], params["q"])
    up_a, st_a = optimizers["actor"].update(g_actor, opt_state["actor"], params["policy"])
    new_q = optax.apply_updates(params["q"], up_c)
    new_target = optax.incremental_update(new_q, params["q_target"], cfg.tau)
    params = {**params, "policy": optax.apply_updates(params["policy"], up_a), "q": new_q,
              "q_target": new_target}
    metrics = {
        "loss/awac_critic": l_critic,
        "loss/awac_actor": l_actor,
        "awac/nll": nll,
        "awac/q": jnp.sum(mask * q.mean(axis=0)) / n,
        "awac/target": jnp.sum(mask * target) / n,
        "awac/advantage": jnp.sum(mask * adv) / n,
        "awac/weight_max": jnp.max(weights),
        "awac/actor_grad_norm": optax.tree.norm(g_actor),
        "awac/critic_grad_norm": optax.tree.norm(g_critic),
    }
    assert tuple(metrics) == _STEP_METRICS
    return params, {"actor": st_a, "critic": st_c}, metrics


def awac_losses(model: AWACNetworks, params, batch: TransitionBatch, rng: jax.Array,
                cfg: AWACConfig, gamma: float) -> dict:
    """The metrics ``awac_update`` would report on ``batch`` at ``params`` (no step)."""
    opt = optax.sgd(0.0)
    state = {"actor": opt.init(params["policy"]), "critic": opt.init(params["q"])}
    return awac_update(model, {"actor": opt, "critic": opt}, params, state, batch, rng, cfg,
                       gamma)[2]


# ------------------------------------------------------------- offline step
def awac_offline(trainer: "AWACTrainer", ps: "AWACState", demos: EpisodeStore, rng: jax.Array
                 ) -> tuple["AWACState", dict]:
    """AWAC's offline step: ``pair.awac.offline_updates`` AWAC steps on minibatches drawn
    uniformly from the dataset's transitions (skipped when the dataset is empty)."""
    cfg = trainer.cfg.pair.awac
    if cfg.offline_updates == 0:
        return ps, {}
    data = dataset_transitions(demos)
    valid = data.mask
    count = jnp.sum(valid.astype(jnp.int32))
    (index,) = jnp.nonzero(valid, size=valid.shape[0], fill_value=0)
    update = partial(awac_update, trainer.model, trainer.awac_optimizers, cfg=cfg,
                     gamma=trainer.cfg.ppo.gamma)

    def step(carry, key):
        params, opt_state = carry
        k_idx, k_update = jax.random.split(key)
        i = index[jax.random.randint(k_idx, (cfg.batch_size,), 0, jnp.maximum(count, 1))]
        batch = jax.tree.map(lambda x: x[i], data)
        params, opt_state, m = update(params=params, opt_state=opt_state, batch=batch,
                                      rng=k_update)
        return (params, opt_state), m

    def run(carry):
        carry, m = jax.lax.scan(step, carry, jax.random.split(rng, cfg.offline_updates))
        return carry, jax.tree.map(jnp.mean, m)

    def skip(carry):
        return carry, {k: jnp.zeros((), jnp.float32) for k in _STEP_METRICS}

    (params, opt_state), metrics = jax.lax.cond(count > 0, run, skip,
                                                (ps.params, ps.opt_state))
    metrics = {k.replace("awac/", "awac_offline/").replace("loss/awac_", "loss/awac_offline_"): v
               for k, v in metrics.items()}
    metrics["awac_offline/transitions"] = count
    return ps.replace(params=params, opt_state=opt_state), metrics


phase.OFFLINE_STEPS["awac"] = awac_offline


# -------------------------------------------------------------------- trainer
@struct.dataclass
class AWACState(phase.PhaseState):
    """``PhaseState`` plus the replay buffer; ``opt_state`` is ``{'actor', 'critic'}``
    (shared by online and offline updates) and ``bc_opt_state`` is empty."""

    replay: Replay = struct.field(kw_only=True)  # after PhaseState's defaulted fields


class AWACTrainer(phase.PhaseTrainer):
    """The phase loop with AWAC online (replay buffer) and offline (dataset)."""

    def __init__(self, cfg: TrainConfig, **kwargs):
        super().__init__(cfg, **kwargs)
        a = cfg.pair.awac
        self.model = make_awac_networks(self.nets, cfg)
        self.awac_optimizers = {"actor": make_optimizer(a.actor_lr, a.max_grad_norm),
                                "critic": make_optimizer(a.critic_lr, a.max_grad_norm)}
        self.steps_per_iteration = algorithms.collection_size(cfg)

    def initial_state(self, rng: jax.Array) -> AWACState:
        """The actor of a fresh ``PhaseState``, new twin critics (targets equal), empty
        replay buffer."""
        ps = super().initial_state(rng)
        obs_size = self.env.observation_size
        q_params = self.model.q.init(jax.random.fold_in(rng, 1), jnp.zeros((1, obs_size)),
                                     jnp.zeros((1, self.env.action_size)))
        params = {"policy": ps.params["policy"], "q": q_params, "q_target": q_params,
                  "obs_stats": ps.params["obs_stats"]}
        opt_state = {"actor": self.awac_optimizers["actor"].init(params["policy"]),
                     "critic": self.awac_optimizers["critic"].init(q_params)}
        shape, dtype = self.nets.dist.action_shape_dtype()
        replay = replay_init(self.cfg.pair.awac.replay_capacity, ps.env_state.obs[0],
                             jnp.zeros(shape, dtype))
        fields = {f.name: getattr(ps, f.name) for f in dataclasses.fields(ps)}
        fields.update(params=params, opt_state=opt_state, bc_opt_state=())
        return AWACState(**fields, replay=replay)

    def iteration(self, ps: AWACState) -> tuple[AWACState, dict]:
        """One online round: collect ``num_envs x pair.awac.unroll_length`` (episodes to
        the stores, steps to the replay buffer), then ``updates_per_iteration`` AWAC
        steps on replay minibatches, then the curriculum's update (if there is one)."""
        cfg = self.cfg.pair.awac
        rng, k_roll, k_update = jax.random.split(ps.rng, 3)
        env_state, asm, demos, failures, tr = phase.collect(
            self.auto_env, self.nets, ps.params, ps.env_state, ps.assembler, ps.demos,
            ps.failures, k_roll, cfg.unroll_length)
        flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), tr)
        replay = replay_add(ps.replay, TransitionBatch(
            obs=flat.obs, action=flat.action, reward=flat.reward, next_obs=flat.next_obs,
            terminal=flat.success > 0.5, mask=jnp.ones_like(flat.reward, bool)))
        params = self.nets.update_obs_stats(ps.params, tr.obs)
        update = partial(awac_update, self.model, self.awac_optimizers, cfg=cfg,
                         gamma=self.cfg.ppo.gamma)

        def step(carry, key):
            params, opt_state = carry
            k_sample, k_step = jax.random.split(key)
            batch = replay_sample(replay, k_sample, cfg.batch_size)
            params, opt_state, m = update(params=params, opt_state=opt_state, batch=batch,
                                          rng=k_step)
            return (params, opt_state), m

        (params, opt_state), m = jax.lax.scan(
            step, (params, ps.opt_state), jax.random.split(k_update, cfg.updates_per_iteration))
        metrics = {**episode_stats(tr), **jax.tree.map(jnp.mean, m),
                   "replay/size": replay.size, "finite_params": all_finite(params)}
        cur_state, env_state = self.advance_curriculum(ps.curriculum, env_state, tr)
        ps = ps.replace(params=params, opt_state=opt_state, env_state=env_state, assembler=asm,
                        curriculum=cur_state,
                        demos=demos, failures=failures, replay=replay, rng=rng,
                        env_steps=ps.env_steps + self.steps_per_iteration,
                        iteration=ps.iteration + 1)
        return ps, metrics


__all__ = ["AWACNetworks", "AWACState", "AWACTrainer", "Replay", "TransitionBatch", "TwinQ",
           "awac_losses", "awac_offline", "awac_update", "dataset_transitions",
           "joint_action_table", "make_awac_networks", "replay_add", "replay_init",
           "replay_sample"]
