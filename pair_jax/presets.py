"""The paper's settings for each env (Table 2, Appendix B.3), at GPU and CPU scale.

``preset(env, scale)`` is the config ``pair-jax train --env ENV --scale SCALE`` starts
from; every field can then be changed on the command line. ``scale="gpu"`` keeps the
paper's batch per PPO iteration spread over many parallel envs; ``scale="cpu"`` is a
small run of the same algorithm (for antmaze and stacking only a pipeline check,
``CPU_SMOKE_PRESETS``).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from pair_jax.config import (
    AWACConfig,
    BCConfig,
    CEMConfig,
    CurriculumConfig,
    NetworkConfig,
    RelabelConfig,
    PAIRConfig,
    PPOConfig,
    ReductionConfig,
    RunConfig,
    StoreConfig,
    TrainConfig,
)
from pair_jax.errors import ConfigError


# ----------------------------------------------------------------------- presets
def preset(env: str, scale: Literal["cpu", "gpu"] = "cpu") -> TrainConfig:
    """The paper's settings for ``env`` (Table 2, Appendix B.3).

    ``scale="gpu"`` keeps the paper's batch per PPO iteration (N_worker x N_steps)
    spread over many parallel envs; ``scale="cpu"`` is a small run that finishes in
    minutes on a laptop-class CPU with the same algorithmic settings.
    """
    if env not in PRESETS:
        raise ConfigError(f"env: no preset for {env!r}; presets exist for {sorted(PRESETS)}")
    return PRESETS[env](scale)


def _push(scale: str) -> TrainConfig:
    # Paper: 4 workers x 4096 steps = 16384 transitions per PPO iteration, MLP 400-300,
    # N_online = 10 * 2^14 (10 PPO iterations per phase). PAIR on Push uses goal
    # relabeling only (Sec. 6.1): task reduction is off unless asked for.
    no_reduction = ReductionConfig(enabled=False, chunk=1024 if scale == "gpu" else 0)
    # BC's log-prob floor -14 (the authors' stacking value; their Push config is not
    # public): the floor the Push figure of experiments/results/push.md ran with
    bc = BCConfig(log_prob_floor=-14.0)
    if scale == "gpu":
        ppo = PPOConfig(num_envs=1024, unroll_length=16, intrinsic_alpha=0.5)
        run = RunConfig(total_env_steps=20_000_000, iterations_per_call=10, eval_episodes=1024)
        pair = PAIRConfig(online_steps=10 * 2**14, reduction=no_reduction, bc=bc,
                          stores=StoreConfig(demo_capacity=16384, failure_capacity=4096))
    else:
        ppo = PPOConfig(num_envs=64, unroll_length=32, num_minibatches=8, num_epochs=4,
                        learning_rate=1e-3, intrinsic_alpha=0.5)
        run = RunConfig(total_env_steps=200_000, iterations_per_call=4, eval_every=5)
        pair = PAIRConfig(online_steps=10 * 2048, reduction=no_reduction, bc=bc,
                          stores=StoreConfig(demo_capacity=2048, failure_capacity=512))
    return TrainConfig(env="push", algo="pair", ppo=ppo, network=NetworkConfig(), run=run, pair=pair)


def _antmaze(scale: str) -> TrainConfig:
    # Paper: 64 workers x 4096 steps = 262144 transitions per PPO iteration, MLP 256-256,
    # Gaussian policy with state-independent log-std; N_online = 20 * 2^18 (20 PPO
    # iterations per phase); relabeling and task reduction (sub-goal = torso xy).
    # Exploration (issue 37, docs/departures.md): a Gaussian on [-1, 1] whose log-std
    # starts at -1 and is clamped to [-5, -1] (std <= 0.37, 11 N m: an ant under zero-mean
    # noise of that scale travels 1.1 m an episode and none flips), the entropy bonus
    # averaged over the 8 action dimensions as in the authors' policy. The first GPU run's
    # noise (log-std -0.5 unclamped, the bonus summed) grew until a quarter of the ants
    # ended upside down, and PAIR stayed at chance.
    net = NetworkConfig(policy_hidden=(256, 256), value_hidden=(256, 256), init_log_std=-1.0,
                        log_std_bounds=(-5.0, -1.0))
    explore = {"entropy_reduction": "mean"}
    if scale == "gpu":
        ppo = PPOConfig(num_envs=4096, unroll_length=64, intrinsic_alpha=0.5, **explore)
        run = RunConfig(total_env_steps=200_000_000, iterations_per_call=4, eval_episodes=1024)
        # >= 5.2M / 500 = 10486 episodes per phase; reduction in 3 chunks of 4096 tasks
        pair = PAIRConfig(online_steps=20 * 2**18,
                          stores=StoreConfig(demo_capacity=32768, failure_capacity=12288),
                          reduction=ReductionConfig(chunk=4096))
    else:
        ppo = PPOConfig(num_envs=16, unroll_length=64, num_minibatches=4, num_epochs=4,
                        intrinsic_alpha=0.5, **explore)
        run = RunConfig(total_env_steps=20_480, iterations_per_call=2, eval_every=5,
                        eval_episodes=8)
        pair = PAIRConfig(online_steps=4 * 1024,
                          stores=StoreConfig(demo_capacity=64, failure_capacity=16),
                          reduction=ReductionConfig(cem=CEMConfig(population=256)))
    # The authors' AntMaze code is not public; where their PAIR class has a default, it is
    # followed: no BC log-prob floor (pair.py line 23, log_prob_clip_min=-inf; the -14 of
    # their stacking config is 4 heads x -3.5 and does not carry to an 8-D Gaussian).
    # phasic AWAC switches phases as often as PAIR does (B.2.1 says so for Push)
    # On the GPU eight BC steps a trip of the offline loop (the same steps, in the same
    # order): a late phase's 0.6 million 64-sample steps cost the card a loop test each
    # trip, and seed 2 of antmaze-fig7 ran its late phases 18% faster per BC step with 8
    # (H200, 2026-12-24, experiments/results/antmaze.md); the CPU gains nothing from it
    bc = dataclasses.replace(pair.bc, log_prob_floor=None, unroll=8 if scale == "gpu" else 1)
    pair = dataclasses.replace(pair, awac=AWACConfig(online_steps=pair.online_steps), bc=bc)
    return TrainConfig(env="antmaze", algo="pair", ppo=ppo, network=net, run=run, pair=pair)


def _stacking(scale: str) -> TrainConfig:
    # Paper (Sec. 6.3, B.1.3, B.3): 64 workers x 4096 steps = 262144 transitions per PPO
    # iteration; object-token transformer (2 blocks, 1 head, width 64) with separate
    # policy and critic; curriculum on the cubes to stack (70% current level, advance
    # at mean success 0.6) with an adaptive N_online: the online phase ends when the
    # curriculum advances while success at the new level is below 0.5. The paper gives
    # no upper bound; 20 PPO iterations, the authors' fixed interval (config/stacking_pair.py
    # data_interval=20, reduction_strategy="fixed_interval"), is the most a phase runs.
    # The authors' settings this follows (IrisLi17/onpolicy_algorithm):
    #   reduction.min_level=2     only failures of >= 2 cubes reduced (task_reduction.py 181-182)
    #   offline_start_level=2     no reduction, no BC below 2 cubes (pair.py 123-128, 150-154)
    #   self_success_ratio=0.1    keep_success_ratio (pair.py 22, 296-302)
    #   relabel off               config/stacking_pair.py train.relabel=False
    #   bc.log_prob_floor=-14     config/stacking_pair.py log_prob_clip_min=-4 * 3.5
    #   bc.ent_coef 0.01, intrinsic_alpha 0.5: bc_ent_coef, pred_rew_coef of that config
    # and where it differs: the adaptive N_online (the paper's; --pair.no-online-adaptive
    # gives the fixed 20 iterations), BC's own Adam with clipping (docs/departures.md).
    net = NetworkConfig(kind="tokens")
    stacking_pair = dict(self_success_ratio=0.1, offline_start_level=2,
                         relabel=RelabelConfig(enabled=False))
    if scale == "gpu":
        ppo = PPOConfig(num_envs=4096, unroll_length=64, intrinsic_alpha=0.5)
        run = RunConfig(total_env_steps=150_000_000, eval_episodes=512, eval_every=5)
        pair = PAIRConfig(online_steps=20 * 2**18, online_adaptive=True, **stacking_pair,
                          stores=StoreConfig(demo_capacity=16384, failure_capacity=8192),
                          reduction=ReductionConfig(chunk=512, min_level=2),
                          bc=BCConfig(log_prob_floor=-14.0))
        return TrainConfig(env="stacking", algo="pair", ppo=ppo, network=net, run=run,
                           pair=pair, curriculum=CurriculumConfig(enabled=True, n_levels=6))
    ppo = PPOConfig(num_envs=16, unroll_length=32, num_minibatches=4, num_epochs=2,
                    intrinsic_alpha=0.5)
    run = RunConfig(total_env_steps=16 * 2048, eval_every=4, eval_episodes=8)
    pair = PAIRConfig(online_steps=4 * 512, online_adaptive=True, **stacking_pair,
                      stores=StoreConfig(demo_capacity=64, failure_capacity=16),
                      reduction=ReductionConfig(cem=CEMConfig(population=64), min_level=2),
                      bc=BCConfig(epochs=2, log_prob_floor=-14.0))
    cur = CurriculumConfig(enabled=True, n_levels=2, window=100, min_episodes=20)
    return TrainConfig(env="stacking", env_options=("n_cubes=2",), algo="pair", ppo=ppo,
                       network=net, run=run, pair=pair, curriculum=cur)


def _pointmaze(scale: str) -> TrainConfig:
    # Not in the paper: AntMaze's maze, tasks and PAIR settings (relabeling, task
    # reduction with sub-goal = the point's xy, r_int alpha 0.5) for a point mass, whose
    # 60-step episodes are short and whose physics is cheap; the CPU preset is a real
    # run (experiments/results/pointmaze.md), not a pipeline check.
    if scale == "gpu":
        net = NetworkConfig(policy_hidden=(256, 256), value_hidden=(256, 256))
        ppo = PPOConfig(num_envs=2048, unroll_length=32, intrinsic_alpha=0.5)
        run = RunConfig(total_env_steps=20_000_000, iterations_per_call=4, eval_episodes=1024)
        # 10 PPO iterations a phase: >= 655,360 / 60 = 10923 episodes
        pair = PAIRConfig(online_steps=10 * 2**16,
                          stores=StoreConfig(demo_capacity=32768, failure_capacity=12288),
                          reduction=ReductionConfig(chunk=4096))
    else:
        net = NetworkConfig(policy_hidden=(64, 64), value_hidden=(64, 64))
        ppo = PPOConfig(num_envs=64, unroll_length=32, num_minibatches=4, num_epochs=4,
                        learning_rate=1e-3, intrinsic_alpha=0.5)
        run = RunConfig(total_env_steps=300_000, iterations_per_call=4, eval_every=2,
                        eval_episodes=64)
        # 8 PPO iterations a phase: >= 16,384 / 60 = 273 episodes
        pair = PAIRConfig(online_steps=8 * 2048,
                          stores=StoreConfig(demo_capacity=2048, failure_capacity=512),
                          reduction=ReductionConfig(cem=CEMConfig(population=256)))
    pair = dataclasses.replace(pair, awac=AWACConfig(online_steps=pair.online_steps))
    return TrainConfig(env="pointmaze", algo="pair", ppo=ppo, network=net, run=run, pair=pair)


PRESETS = {"push": _push, "antmaze": _antmaze, "stacking": _stacking,
           "pointmaze": _pointmaze}
"""the preset builder ``fn(scale) -> TrainConfig`` of each env"""

CPU_SMOKE_PRESETS = frozenset({"antmaze", "stacking"})
"""envs whose CPU preset only checks the pipeline (too small to solve the task)"""
