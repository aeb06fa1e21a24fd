"""The PPO trainer (``--algo ppo``): a compiled call is ``run.iterations_per_call`` PPO
iterations fused into one ``lax.scan``.

A PPO iteration (rollout scan -> GAE -> epochs x minibatches) is the shared
``trainers.iteration.Iteration`` with a plain rollout and ``PPOLearner``: one pure
function of ``TrainState`` and the hyperparameters. With ``curriculum.enabled`` every iteration ends with one
curriculum update on the episodes its rollout ended, whose probabilities become the
``task_params`` that every env's next reset draws from; a call's metrics carry the
curriculum's state at its end (``curriculum/level``, ``curriculum/success_level_<n>``).
"""

from __future__ import annotations

from functools import partial

import jax

from pair_jax.blocks.curriculum import curriculum_metrics
from pair_jax.blocks.rollout import Transition, rollout
from pair_jax.blocks.tree import summarize, values
from pair_jax.hyper import Hyper
from pair_jax.trainers.base import Trainer, TrainState
from pair_jax.trainers.iteration import Iteration, PPOLearner


def rollout_into(auto_env, nets, length: int, ts: TrainState, rng: jax.Array
                 ) -> tuple[TrainState, Transition]:
    """``length`` steps of every env with the state's policy: ``(state, transitions
    [length, B])`` (the PPO iteration's collection)."""
    env_state, tr = rollout(auto_env, nets, ts.params, ts.env_state, rng, length)
    return ts.replace(env_state=env_state), tr


class PPOTrainer(Trainer):
    """PPO with the value-difference intrinsic reward on the critic's total head."""

    def __init__(self, cfg, env, nets):
        super().__init__(cfg, env, nets)
        self.iteration = Iteration(
            collect=partial(rollout_into, self.auto_env, nets, cfg.ppo.unroll_length),
            learner=PPOLearner(nets, cfg.ppo, self.plan.algo.intrinsic),
            update_obs_stats=nets.update_obs_stats, curriculum=self.curriculum,
            steps=self.steps_per_iteration)
        """one PPO iteration: ``(state, hp) -> (state, metrics)``"""

    def step(self, ts: TrainState, hp: Hyper):
        """``run.iterations_per_call`` PPO iterations: ``(state, metrics of the call)``."""
        ts, metrics = jax.lax.scan(
            lambda t, _: self.iteration(t, hp), ts, None, length=self.cfg.run.iterations_per_call
        )
        return ts, {**values(summarize(metrics)),
                    **curriculum_metrics(self.curriculum, ts.curriculum)}
