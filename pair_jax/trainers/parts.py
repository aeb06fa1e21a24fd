"""The one table from an algorithm's named parts to their implementations.

``pair_jax.algorithms`` says which parts an algorithm runs, by name
(``Algorithm.trainer``, ``.networks``, ``.online``, ``.offline``); the dicts below
resolve the names, and ``build(cfg, env)`` composes the trainer from them:

==========  =====================================================================
part        implementations
==========  =====================================================================
trainer     ``ppo``: PPOTrainer (PPO iterations); ``phase``: PhaseTrainer (phases)
networks    ``default``: ``network.kind``'s actor and critic, ``blocks.collect.collect``;
            ``dt``: the decision transformer, ``blocks.collect.collect_dt``
online      ``ppo``: PPOOnline (PPO, SIL's joined loss, or no update for GCSL);
            ``awac``: AWACOnline (replay buffer, AWAC steps)
offline     ``awbc``: advantage-weighted (or plain) BC; ``awac``: AWAC steps on the
            dataset (with the online learner's networks); ``dt``: the
            transformer's supervised learning
==========  =====================================================================
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

from envs_mjx.base import GoalEnv
from pair_jax import algorithms, hyper
from pair_jax.blocks.collect import collect, collect_dt
from pair_jax.blocks.ppo import make_optimizer
from pair_jax.config import TrainConfig
from pair_jax.nets.networks import make_networks
from pair_jax.trainers.awac import AWACOnline, awac_offline
from pair_jax.trainers.base import Trainer
from pair_jax.trainers.dt import dt_networks, dt_offline
from pair_jax.trainers.phase import CollectFn, OfflineStep, PhaseTrainer, PPOOnline, awbc_offline
from pair_jax.trainers.ppo import PPOTrainer


def default_networks(cfg: TrainConfig, env: GoalEnv):
    """``network.kind``'s actor and two-head critic for ``env``'s actions."""
    tokenize = env.object_tokens if cfg.network.kind == "tokens" else None
    return make_networks(cfg.network, env.action_size, env.action_bins, tokenize)


@dataclass(frozen=True)
class NetworksPart:
    """Networks and the collection that feeds them."""

    build: Callable[[TrainConfig, GoalEnv], Any]
    """``build(cfg, env) -> networks``"""
    collect: CollectFn
    """the online phase's collection with these networks"""


NETWORKS: dict[str, NetworksPart] = {
    "default": NetworksPart(default_networks, collect),
    "dt": NetworksPart(dt_networks, collect_dt),
}
"""``Algorithm.networks`` -> networks and collection"""

ONLINE: dict[str, Callable[[TrainConfig, GoalEnv, Any, Any], Any]] = {
    "ppo": PPOOnline, "awac": AWACOnline}
"""``Algorithm.online`` -> the online learner's class (built from the config, env,
networks and PPO's optimiser): ``unroll_length``, ``learner`` (an
``trainers.iteration.Learner``) and ``init(state, rng) -> state``"""

OFFLINE: dict[str, Callable[[TrainConfig, Any, Any], OfflineStep]] = {
    "awbc": awbc_offline, "awac": awac_offline, "dt": dt_offline}
"""``Algorithm.offline`` -> the offline step's builder ``(cfg, networks, online learner)
-> step``"""


def build(cfg: TrainConfig, env: GoalEnv) -> Trainer:
    """The trainer of ``cfg`` on ``env``, composed from the algorithm's parts.

    Runs no checks: ``pair_jax.run.make_trainer`` validates the config, runs the
    pre-flight checks and then calls this.
    """
    algo = algorithms.ALGORITHMS[cfg.algo]
    nets = NETWORKS[algo.networks].build(cfg, env)
    if algo.trainer == "ppo":
        return PPOTrainer(cfg, env, nets)
    optimizer = make_optimizer(cfg.ppo, hyper.of(cfg).ppo)  # init's, at the config's numbers
    online = ONLINE[algo.online](cfg, env, nets, optimizer)
    return PhaseTrainer(cfg, env, nets, collect=NETWORKS[algo.networks].collect,
                        online=online, offline=OFFLINE[algo.offline](cfg, nets, online),
                        optimizer=optimizer)
