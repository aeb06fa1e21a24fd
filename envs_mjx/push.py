"""Push: Sawyer-style planar puck pushing on MJX (PAIR paper, Appendix B.1.1).

A hand moves in the plane at a fixed height and pushes a puck, through contact
only, toward a 2-D goal. Observation ``[hand_xy, puck_xy, goal_xy]``; action 2-D in
``[-1, 1]`` with 3 bins per dimension (9 discrete actions), each bin a relative
hand movement of ``-step, 0, +step`` metres per control step. Reward 1 and episode
end when the puck is within 5 cm of the goal; at most 50 steps.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import mujoco

from envs_mjx import physics
from envs_mjx.base import GoalEnv, Snapshot, State, local_device

_ASSET = os.path.join(os.path.dirname(__file__), "assets", "push.xml")


@dataclass(frozen=True)
class PushConfig(physics.BackendOptions):
    """Push task parameters (defaults follow the paper)."""

    episode_length: int = 50
    """time limit in control steps"""
    success_threshold: float = 0.05
    """puck-goal distance (m) under which the episode succeeds"""
    hand_step: float = 0.03
    """commanded hand displacement (m) per control step for action +-1"""
    substeps: int = 5
    """physics steps per control step (10 ms each)"""
    hand_center: tuple[float, float] = (0.2, 0.0)
    """centre of the hand's initial square (right side of the table)"""
    hand_half: float = 0.015
    """half side of the hand's initial square (0.03 m x 0.03 m)"""
    puck_center: tuple[float, float] = (0.0, 0.0)
    """centre of the puck's initial square"""
    puck_half: float = 0.035
    """half side of the puck's initial square (0.07 m x 0.07 m)"""
    goal_half: float = 0.2
    """half side of the goal square (0.4 m x 0.4 m), centred on the table"""


class Push(GoalEnv):
    """Planar pushing; see the module docstring."""

    name = "push"
    goal_size = 2
    start_size = 4
    action_bins = 3

    def __init__(self, config: PushConfig | None = None, **overrides):
        config = config or PushConfig()
        if overrides:
            config = PushConfig(**{**config.__dict__, **overrides})
        if config.substeps < 1 or config.episode_length < 1:
            raise ValueError("PushConfig.substeps and episode_length must be >= 1")
        self.config = config
        self.episode_length = config.episode_length
        self.success_threshold = config.success_threshold
        self.mj_model = mujoco.MjModel.from_xml_path(_ASSET)
        self.physics = physics.build(self.mj_model, config, local_device())
        self.sys, self._data0 = self.physics.sys, self.physics.data0
        control_dt = self.mj_model.opt.timestep * config.substeps
        # velocity command (m/s) that moves the hand hand_step metres per control step
        self._speed = config.hand_step / control_dt
        self.tasks = {}

    @property
    def action_size(self) -> int:
        return 2

    @property
    def dt(self) -> float:
        """Seconds of simulated time per control step."""
        return float(self.mj_model.opt.timestep * self.config.substeps)

    # ------------------------------------------------------------------ tasks
    def sample_task(self, rng, task_params=None):
        del task_params  # one fixed task distribution
        c = self.config
        k_hand, k_puck, k_goal = jax.random.split(rng, 3)
        hand = jnp.asarray(c.hand_center) + jax.random.uniform(
            k_hand, (2,), minval=-c.hand_half, maxval=c.hand_half
        )
        puck = jnp.asarray(c.puck_center) + jax.random.uniform(
            k_puck, (2,), minval=-c.puck_half, maxval=c.puck_half
        )
        goal = jax.random.uniform(k_goal, (2,), minval=-c.goal_half, maxval=c.goal_half)
        return jnp.concatenate([hand, puck]), goal

    def reset_task(self, rng, start, goal):
        del rng  # the task fully determines the initial state
        qpos = jnp.asarray(start, jnp.float32)
        return self._start(qpos, jnp.zeros_like(qpos), goal)

    def _start(self, qpos, qvel, goal) -> State:
        data = self._data0.replace(qpos=qpos, qvel=qvel)
        goal = jnp.asarray(goal, jnp.float32)
        state = self.initial_state(data, self._obs(qpos, goal), goal, qpos[2:4])
        return state.replace(info={**state.info, **self.physics.info()})

    # ------------------------------------------------------------------- step
    def step(self, state: State, action: jax.Array) -> State:
        ctrl = jnp.clip(action, -1.0, 1.0) * self._speed
        data = state.pipeline_state.replace(ctrl=ctrl)
        data, overflow = self.physics.substeps(data, self.config.substeps)
        obs = self._obs(data.qpos, state.info["goal"])
        return self.finish_step(state, data, obs, data.qpos[2:4],
                                info=self.physics.info(overflow))

    @staticmethod
    def _obs(qpos, goal):
        return jnp.concatenate([qpos[:4], goal])

    # --------------------------------------------------------------- contract
    def snapshot(self, state: State) -> Snapshot:
        d = state.pipeline_state
        return Snapshot(qpos=d.qpos, qvel=d.qvel)

    def restore(self, snapshot: Snapshot, goal) -> State:
        return self._start(snapshot.qpos, snapshot.qvel, goal)

    def imagine(self, state: State, subgoal):
        qpos = state.pipeline_state.qpos
        return jnp.concatenate([qpos[:2], subgoal, state.info["goal"]])

    def subgoal_bounds(self, state: State):
        h = self.config.goal_half
        return jnp.full((2,), -h), jnp.full((2,), h)
