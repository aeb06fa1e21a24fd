"""The PPO trainer (``--algo ppo``): a compiled call is ``run.iterations_per_call`` PPO
iterations fused into one ``lax.scan``.

A PPO iteration (rollout scan -> GAE -> epochs x minibatches) is one pure function of
``TrainState``. With ``curriculum.enabled`` every iteration ends with one curriculum
update on the episodes its rollout ended, whose probabilities become the
``task_params`` that every env's next reset draws from; a call's metrics carry the
curriculum's state at its end (``curriculum/level``, ``curriculum/success_level_<n>``).
"""

from __future__ import annotations

import jax

from pair_jax.blocks import ppo, sharding
from pair_jax.blocks.curriculum import curriculum_metrics
from pair_jax.blocks.rollout import episode_stats, rollout
from pair_jax.blocks.tree import all_finite, summarize
from pair_jax.trainers.base import Trainer, TrainState


class PPOTrainer(Trainer):
    """PPO with the value-difference intrinsic reward on the critic's total head."""

    def init(self, rng: jax.Array) -> TrainState:
        """A fresh run: new parameters, optimiser and fresh tasks (``Trainer.fresh``)."""
        return self.fresh(rng)

    def iteration(self, ts: TrainState) -> tuple[TrainState, dict]:
        """One PPO iteration: collect ``num_envs x unroll_length``, then update."""
        cfg = self.cfg.ppo
        rng, k_roll, k_update = jax.random.split(ts.rng, 3)
        env_state, tr = rollout(
            self.auto_env, self.nets, ts.params, ts.env_state, k_roll, cfg.unroll_length
        )
        tr = sharding.constrain(tr, axis=1)  # [T, B]: the envs' axis on the devices
        batch, reward_metrics = ppo.ppo_batch(self.nets, ts.params, tr, cfg)
        params, opt_state, loss_metrics = ppo.update(
            ts.params, ts.opt_state, batch, k_update, self.nets, self.optimizer, cfg
        )
        params = self.nets.update_obs_stats(params, tr.obs)
        metrics = {**episode_stats(tr), **reward_metrics, **loss_metrics}
        metrics["finite_params"] = all_finite(params)
        cur_state, env_state = self.advance_curriculum(ts.curriculum, env_state, tr)
        ts = ts.replace(
            params=params,
            opt_state=opt_state,
            env_state=env_state,
            rng=rng,
            env_steps=ts.env_steps + self.steps_per_iteration,
            iteration=ts.iteration + 1,
            curriculum=cur_state,
        )
        return ts, metrics

    def _train_call(self, ts: TrainState):
        ts, metrics = jax.lax.scan(
            lambda t, _: self.iteration(t), ts, None, length=self.cfg.run.iterations_per_call
        )
        return ts, {**summarize(metrics), **curriculum_metrics(self.curriculum, ts.curriculum)}
