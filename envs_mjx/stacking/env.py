"""The ``Stacking`` GoalEnv (its step, observation, success, goal operations for
relabeling and task reduction).

Over 500 lines on purpose: one class, whose GoalEnv methods (reset, step, success,
relabeling, snapshots, sub-goals) read best together; its scene, kinematics and task
sampling are the package's other modules.

Action (4-D in ``[-1, 1]``, ``action_bins = 21`` per dimension): ``a[:3] * 0.05`` m
is added to the end-effector target (clipped to the workspace, and to within
``target_lead`` of the hand so a blocked hand cannot wind its target up), and
``(a[3] + 1) / 2 * 0.04`` m is the target opening of each finger.

Observation (as the original; velocities are per control step, i.e. multiplied by
the control period, as the original does):

* robot, 11: eef position 3, eef euler 3 (relative to pointing down: constant 0 in
  the gripper variant), eef linear velocity 3, finger position 1, finger velocity 1;
* per cube slot, 16: position 3, position relative to the eef 3, euler 3 (of the
  cube's orientation reduced by its 24 rotational symmetries), linear velocity 3,
  angular velocity 3 (world frame), is-target flag 1; an absent cube's slot is all
  ``-1``;
* achieved goal ``[target cube position 3, one-hot id n_cubes]``;
* desired goal ``[goal position 3, one-hot id n_cubes]`` (last, as the contract asks).

``goal_size = 3 + n_cubes``. ``Stacking.tokens(obs, n_cubes)`` cuts an observation
into the policy's object tokens (robot token 17 = robot 11 + achieved position +
goal position; cube tokens 16; presence mask); ``state.info['cube_mask']`` holds the
same presence mask. Tasks: ``tasks.sample_layout`` (``task_params`` is the vector of
level probabilities over ``n_to_stack = 1..n_cubes``).

Success: the target cube is within 3 cm of the goal position, the eef is more than
10 cm from the goal, and the cube is at rest. The original decides rest by
simulating 50 more physics steps on a copy of the state (moves < 1 mm);
``rest_check="simulate"`` does exactly that (costing 26 more physics steps per control
step), the default ``"velocity"`` asks that the cube's linear and angular speed
stayed below ``rest_lin_speed`` / ``rest_ang_speed`` throughout the last control
step; looking back rather than ahead, it fires 0-2 control steps later when a cube
comes to rest. ``info['at_rest']`` holds it. Reward 0/1; the episode ends on
success. ``reward(achieved_goal, goal)`` is the position (3 cm) and id part only:
the eef-distance and rest conditions are conditions on the state, outside the goal,
so a relabelled transition's reward is 1 when the named cube was in place.
``success(state, goal)`` is the full success under any goal (each cube's rest flag is
kept in ``info['cube_rest']``); task reduction judges sub-goals and goals by it.
Task reduction's sub-goals (``project_subgoal``) name a present non-base cube and lie
on the table, or on top of the goal's tower when their xy is within
``subgoal_tower_radius`` of the goal's (``subgoal_heights="box"``: anywhere in the box).
``task="pick_and_place"`` (the authors' ``BulletPickAndPlace-v1``): tasks from
``tasks.sample_pick_place``, success (and reward) the target within
``pick_place_threshold`` (5 cm) of the goal, with no clearance or rest condition.
``cl_ratio > 0`` (the authors' ``ArmStack.cl_ratio``): at ``n_to_stack = 1`` the eef
clearance is ``eef_clearance * (1 - cl_ratio)``; the episode's value is the last entry of
``task_params`` when it has ``n_cubes + 1`` entries (a curriculum's schedule), else the
option's, and rides in the start vector (one more entry), ``info['cl_ratio']`` and the
snapshots.
``info['time_limit']`` holds the episode's own limit (``tasks.time_limit``) and
truncation uses it; ``episode_length`` is the largest (for wrappers that need one number).
"""

from __future__ import annotations

import math
from dataclasses import replace

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs_mjx import physics
from envs_mjx.base import GoalEnv, Snapshot, State, local_device
from envs_mjx.stacking.config import StackingConfig, validate
from envs_mjx.stacking.geometry import (
    CUBE_DIM,
    HALF,
    PARK,
    ROBOT_DIM,
    WORKSPACE_HIGH,
    WORKSPACE_LOW,
)
from envs_mjx.stacking.kinematics import (
    PANDA_HOME,
    canonical_cube_quat,
    dls_ik,
    panda_fk,
    quat_rotate,
    quat_to_euler,
)
from envs_mjx.stacking.scene import stacking_xml
from envs_mjx.stacking.tasks import (
    Layout,
    sample_layout,
    sample_pick_place,
    time_limit,
    tower_height,
)


class Stacking(GoalEnv):
    """Cube stacking; see the package and module docstrings."""

    name = "stacking"

    def __init__(self, config: StackingConfig | None = None, **overrides):
        config = config or StackingConfig()
        if overrides:
            config = replace(config, **overrides)
        validate(config)
        self.config = config
        n = config.n_cubes
        self.n_cubes = n
        self.goal_size = 3 + n
        self._pick_place = config.task == "pick_and_place"
        self._relax = config.cl_ratio > 0
        self.start_size = 5 + 5 * n + int(self._relax)
        self.action_bins = config.action_bins
        self.success_threshold = (
            config.pick_place_threshold if self._pick_place else config.goal_threshold
        )
        self.episode_length = int(time_limit(n, config))
        self.xml = stacking_xml(config)
        self.mj_model = mujoco.MjModel.from_xml_string(self.xml)
        self.physics = physics.build(self.mj_model, config, local_device())
        self.sys, self._data0 = self.physics.sys, self.physics.data0
        self._arm = config.variant == "arm"
        # robot joints come first: (hand x, y, z | arm joints 1-7), finger l, finger r
        self._finger = 7 if self._arm else 3
        self._robot_nq = self._robot_nv = self._finger + 2
        park = np.zeros((n, 7), np.float32)
        park[:, :3] = np.asarray(PARK) + np.outer(np.arange(n), [0.2, 0.0, 0.0])
        park[:, 3] = 1.0
        self._park = jnp.asarray(park)
        self._rest_sim_steps = max(1, math.ceil(config.rest_sim_time / config.timestep))
        self.tasks = {} if self._pick_place else {"stack_all": self._stack_all_task()}

    # -------------------------------------------------------------- sizes
    @property
    def action_size(self) -> int:
        return 4

    @property
    def dt(self) -> float:
        """Seconds of simulated time per control step."""
        return float(self.config.timestep * self.config.substeps)

    @property
    def observation_size(self) -> int:
        return ROBOT_DIM + CUBE_DIM * self.n_cubes + 2 * self.goal_size

    # -------------------------------------------------------------- tasks
    def default_task_params(self) -> jax.Array:
        """Level probabilities over ``n_to_stack = 1..n_cubes``: uniform, and with
        ``cl_ratio > 0`` the option's ``cl_ratio`` as an extra last entry.

        Training passes the curriculum's instead (pick-and-place ignores them).
        """
        probs = jnp.full((self.n_cubes,), 1.0 / self.n_cubes, jnp.float32)
        if self._relax:
            return jnp.append(probs, jnp.float32(self.config.cl_ratio))
        return probs

    def sample_task(self, rng, task_params=None):
        params = self.default_task_params() if task_params is None else task_params
        params = jnp.asarray(params, jnp.float32)
        if self._pick_place:
            layout = sample_pick_place(rng, self.config)
        else:
            layout = sample_layout(rng, params[: self.n_cubes], self.config)
        start, goal = self.compose(layout)
        if self._relax:
            extra = params.shape[-1] > self.n_cubes  # a schedule's value, else the option's
            start = start.at[-1].set(params[self.n_cubes] if extra else self.config.cl_ratio)
        return start, goal

    def compose(self, layout: Layout) -> tuple[jax.Array, jax.Array]:
        """``(start, goal)`` of a layout; the goal tops the base tower by ``n_to_stack``.

        ``start = [eef 3, finger 1, cube_pos 3n, cube_mask n, base_mask n,
        n_to_stack 1]``; ``goal = [base_xy, height, one-hot target]``.
        """
        n_base = jnp.sum(layout.base_mask).astype(jnp.int32)
        height = tower_height(n_base + layout.n_to_stack - 1)
        if layout.goal_height is not None:
            height = jnp.asarray(layout.goal_height, jnp.float32)
        goal = jnp.concatenate(
            [layout.base_xy, height[None], jax.nn.one_hot(layout.target, self.n_cubes)]
        )
        start = jnp.concatenate(
            [
                layout.eef,
                jnp.reshape(layout.finger, (1,)),
                jnp.reshape(layout.cube_pos, (-1,)),
                layout.cube_mask,
                layout.base_mask,
                jnp.reshape(layout.n_to_stack, (1,)).astype(jnp.float32),
            ]
        ).astype(jnp.float32)
        if self._relax:  # the option's cl_ratio (sample_task writes the episode's)
            start = jnp.append(start, jnp.float32(self.config.cl_ratio))
        return start, goal.astype(jnp.float32)

    def _parse_start(self, start: jax.Array) -> dict:
        n = self.n_cubes
        return {
            "eef": start[:3],
            "finger": start[3],
            "cube_pos": start[4 : 4 + 3 * n].reshape(n, 3),
            "cube_mask": start[4 + 3 * n : 4 + 4 * n],
            "base_mask": start[4 + 4 * n : 4 + 5 * n],
            "n_to_stack": jnp.round(start[4 + 5 * n]).astype(jnp.int32),
            **({"cl_ratio": start[5 + 5 * n]} if self._relax else {}),
        }

    def reset_task(self, rng, start, goal):
        del rng  # the task fully determines the initial state
        s = self._parse_start(jnp.asarray(start, jnp.float32))
        mask = s["cube_mask"]
        cubes = jnp.concatenate(
            [s["cube_pos"], jnp.tile(jnp.array([1.0, 0, 0, 0]), (self.n_cubes, 1))], -1
        )
        cubes = jnp.where(mask[:, None] > 0.5, cubes, self._park)
        finger = s["finger"]
        finger_ctrl = jnp.maximum(finger - 0.005, 0.0)  # a held cube stays squeezed
        if self._arm:
            home = jnp.asarray(PANDA_HOME, jnp.float32)
            joints = dls_ik(
                home, s["eef"], jnp.eye(3), self.config.ik_reset_iterations, self.config.ik_damping
            )
        else:
            joints = s["eef"]
        qpos = jnp.concatenate([joints, jnp.stack([finger, finger]), cubes.ravel()])
        ctrl = jnp.concatenate([joints, jnp.stack([finger_ctrl, finger_ctrl])])
        extra = {
            "ctrl": ctrl,
            "eef_target": s["eef"],
            "qacc_warmstart": jnp.zeros(self.sys.nv),
            "cube_mask": mask,
            "base_mask": s["base_mask"],
            "n_to_stack": s["n_to_stack"],
            **({"cl_ratio": s["cl_ratio"]} if self._relax else {}),
        }
        return self._start(qpos, jnp.zeros(self.sys.nv), extra, goal)

    def _start(self, qpos, qvel, extra: dict, goal) -> State:
        goal = jnp.asarray(goal, jnp.float32)
        data = self._data0.replace(
            qpos=qpos, qvel=qvel, ctrl=extra["ctrl"], qacc_warmstart=extra["qacc_warmstart"]
        )
        obs = self._obs(data, goal, extra["cube_mask"])
        state = self.initial_state(data, obs, goal, self.achieved_goal(obs))
        # at rest at the start: the cubes' speeds (a reset's are 0), as the velocity test
        v = qvel[self._robot_nv :].reshape(self.n_cubes, 6)
        cube_rest = (
            (jnp.linalg.norm(v[:, :3], axis=-1) < self.config.rest_lin_speed)
            & (jnp.linalg.norm(v[:, 3:], axis=-1) < self.config.rest_ang_speed)
        ).astype(jnp.float32)
        info = {
            **state.info,
            "cube_mask": extra["cube_mask"],
            "base_mask": extra["base_mask"],
            "n_to_stack": extra["n_to_stack"],
            "time_limit": time_limit(extra["n_to_stack"], self.config),
            "eef_target": extra["eef_target"],
            **({"cl_ratio": extra["cl_ratio"]} if self._relax else {}),
            "at_rest": cube_rest[self.goal_id(goal)],
            "cube_rest": cube_rest,
            **self.physics.info(),
        }
        return state.replace(info=info)

    def _stack_all_task(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """The hardest task: all cubes on the table, to be stacked at (0.45, 0)."""
        n = self.n_cubes
        base = np.array([0.45, 0.0])
        grid = [np.array([x, y]) for y in (-0.18, 0.18, -0.06, 0.06) for x in (0.3, 0.42, 0.54)]
        spots = [g for g in grid if np.max(np.abs(g - base)) > 0.06][:n]
        layout = Layout(
            eef=jnp.array([0.3, 0.0, self.config.eef_height]),
            finger=jnp.zeros(()),
            cube_pos=jnp.asarray([[x, y, HALF] for x, y in spots], jnp.float32),
            cube_mask=jnp.ones(n),
            base_mask=jnp.zeros(n),
            target=jnp.asarray(n - 1, jnp.int32),
            n_to_stack=jnp.asarray(n, jnp.int32),
            base_xy=jnp.asarray(base, jnp.float32),
        )
        start, goal = self.compose(layout)
        return tuple(np.asarray(start).tolist()), tuple(np.asarray(goal).tolist())

    def clearance(self, info: dict) -> jax.Array:
        """The episode's eef clearance: ``eef_clearance``, times ``1 - cl_ratio`` at
        ``n_to_stack = 1`` when the relaxation is on."""
        c = jnp.float32(self.config.eef_clearance)
        if not self._relax:
            return c
        return jnp.where(info["n_to_stack"] == 1, c * (1.0 - info["cl_ratio"]), c)

    # ---------------------------------------------------------------- step
    def step(self, state: State, action: jax.Array) -> State:
        cfg = self.config
        data = state.pipeline_state
        ctrl, eef_target = self._control(
            data, state.info["eef_target"], jnp.clip(action, -1.0, 1.0)
        )
        data = data.replace(ctrl=ctrl)
        state = state.replace(info={**state.info, "eef_target": eef_target})
        target = self.goal_id(state.info["goal"])

        def substep(_, carry):
            d, lin, ang, bits = carry
            d = self.physics.step(d)
            v = d.qvel[self._robot_nv :].reshape(self.n_cubes, 6)
            return (
                d,
                jnp.maximum(lin, jnp.linalg.norm(v[:, :3], axis=-1)),
                jnp.maximum(ang, jnp.linalg.norm(v[:, 3:], axis=-1)),
                bits | self.physics.overflow(d),
            )

        zero = jnp.zeros((self.n_cubes,), jnp.float32)
        data, lin, ang, overflow = jax.lax.fori_loop(
            0, cfg.substeps, substep, (data, zero, zero, jnp.zeros((), jnp.int32)))
        data = self._park_absent(data, state.info["cube_mask"])
        obs = self._obs(data, state.info["goal"], state.info["cube_mask"])
        achieved = self.achieved_goal(obs)
        if cfg.rest_check == "simulate":
            cube_rest = self.rests_by_simulation_all(data)
        else:
            cube_rest = (lin < cfg.rest_lin_speed) & (ang < cfg.rest_ang_speed)
        cube_rest = cube_rest.astype(jnp.float32)
        return self.finish_stack_step(state, data, obs, achieved, at_rest=cube_rest[target],
                                cube_rest=cube_rest, overflow=overflow)

    def _control(self, data: mjx.Data, eef_target: jax.Array, action: jax.Array):
        """Actuator targets and the new eef target (moved, kept near the eef, clipped).

        The gripper's hand servos take the eef target itself; the arm's joint servos
        take its damped-least-squares IK solution (hand pointing down), warm-started
        at the previous joint targets.
        """
        cfg = self.config
        eef = self.robot_state(data)[0]
        target = eef_target + action[:3] * cfg.eef_step
        target = jnp.clip(target, eef - cfg.target_lead, eef + cfg.target_lead)
        target = jnp.clip(target, jnp.asarray(WORKSPACE_LOW), jnp.asarray(WORKSPACE_HIGH))
        finger = (action[3] + 1.0) / 2.0 * cfg.finger_max
        if self._arm:
            joints = dls_ik(data.ctrl[:7], target, jnp.eye(3), cfg.ik_iterations, cfg.ik_damping)
        else:
            joints = target
        return jnp.concatenate([joints, jnp.stack([finger, finger])]), target

    def robot_state(self, data: mjx.Data) -> tuple[jax.Array, ...]:
        """``(eef position, eef euler, eef velocity, finger position, finger velocity)``.

        The gripper's hand joints are the eef position; the arm's come from its
        forward kinematics (exact at the current ``qpos``, unlike MJX's site
        positions, which are those of the last substep's start).
        """
        f = self._finger
        if self._arm:
            q, dq = data.qpos[:7], data.qvel[:7]
            (eef, rot), (vel, _) = jax.jvp(panda_fk, (q,), (dq,))
            euler = jnp.stack(
                [
                    jnp.arctan2(rot[2, 1], rot[2, 2]),
                    jnp.arcsin(jnp.clip(-rot[2, 0], -1, 1)),
                    jnp.arctan2(rot[1, 0], rot[0, 0]),
                ]
            )
        else:
            eef, vel, euler = data.qpos[:3], data.qvel[:3], jnp.zeros(3)
        return eef, euler, vel, data.qpos[f], data.qvel[f]

    def _park_absent(self, data: mjx.Data, cube_mask: jax.Array) -> mjx.Data:
        """Puts absent cubes back at their parking spots, at rest (they fall meanwhile)."""
        r, n = self._robot_nq, self.n_cubes
        cubes = jnp.where(cube_mask[:, None] > 0.5, data.qpos[r:].reshape(n, 7), self._park)
        vel = data.qvel[self._robot_nv :].reshape(n, 6) * cube_mask[:, None]
        return data.replace(
            qpos=data.qpos.at[r:].set(cubes.ravel()),
            qvel=data.qvel.at[self._robot_nv :].set(vel.ravel()),
        )

    def rests_by_simulation(self, data: mjx.Data, target: jax.Array) -> jax.Array:
        """The original's rest test: the target moves < ``rest_sim_tol`` over the look-ahead.

        Simulates ``rest_sim_time`` further on a copy of ``data`` with the same
        controls and compares the target cube's position.
        """
        return self.rests_by_simulation_all(data)[target]

    def rests_by_simulation_all(self, data: mjx.Data) -> jax.Array:
        """``rests_by_simulation`` for every cube at once (one look-ahead), ``[n]`` bool."""

        def pos(d):
            return d.qpos[self._robot_nq :].reshape(self.n_cubes, 7)[:, :3]

        future = jax.lax.fori_loop(
            0, self._rest_sim_steps, lambda _, d: self.physics.step(d), data
        )
        return jnp.linalg.norm(pos(future) - pos(data), axis=-1) < self.config.rest_sim_tol

    def _success(self, obs: jax.Array, goal: jax.Array, rest: jax.Array,
                 clearance: jax.Array) -> jax.Array:
        """In place (position and id), eef farther than ``clearance`` from the goal and at
        rest (float 0/1); pick-and-place: in place only.

        ``obs`` must be seen under ``goal`` (its achieved goal names the goal's cube).
        """
        in_place = self.reward(self.achieved_goal(obs), goal)
        if self._pick_place:
            return in_place
        eef_clear = (jnp.linalg.norm(obs[:3] - goal[:3]) > clearance).astype(jnp.float32)
        return in_place * eef_clear * rest

    def finish_stack_step(self, state, data, obs, achieved_goal, *, at_rest=None,
                          cube_rest=None, overflow=None) -> State:
        """``GoalEnv.finish_step`` with stacking's success (in place, eef clear, at rest)
        and the episode's own time limit.

        ``at_rest``: the target's rest flag (default 1); ``cube_rest``: every cube's
        ``[n]`` (default: ``at_rest`` for all), kept in ``info['cube_rest']`` for
        ``success`` under other goals; ``overflow``: the physics' overflow bits (impl=warp).
        """
        goal = state.info["goal"]
        rest = jnp.ones((), jnp.float32) if at_rest is None else at_rest
        if cube_rest is None:
            cube_rest = jnp.full((self.n_cubes,), rest, jnp.float32)
        return self.finish_step(state, data, obs, achieved_goal,
                                self._success(obs, goal, rest, self.clearance(state.info)),
                                state.info["time_limit"],
                                {"at_rest": rest, "cube_rest": cube_rest,
                                 **self.physics.info(overflow)})

    def success(self, state: State, goal: jax.Array) -> jax.Array:
        """The env's success of ``state`` under ``goal``: ``goal``'s cube in place, the eef
        more than ``eef_clearance`` from the goal and that cube at rest (its
        ``info['cube_rest']``); equals ``info['success']`` under the state's own goal."""
        rest = state.info["cube_rest"][self.goal_id(goal)]
        return self._success(self.relabel(state.obs, goal), goal, rest, self.clearance(state.info))

    def task_time_limit(self, state: State) -> jax.Array:
        """The episode's own limit (``info['time_limit']``: by its ``n_to_stack``)."""
        return state.info["time_limit"]

    def episode_level(self, info: dict) -> jax.Array:
        """The curriculum level: the episode's ``n_to_stack``."""
        return info["n_to_stack"]

    def snapshot_level(self, snapshot: Snapshot) -> jax.Array:
        """The ``n_to_stack`` of the episode the snapshot was taken in."""
        return snapshot.extra["n_to_stack"]

    # --------------------------------------------------------- observation
    def _obs(self, data: mjx.Data, goal: jax.Array, cube_mask: jax.Array) -> jax.Array:
        n, r, cdt = self.n_cubes, self._robot_nq, self.dt
        eef, euler, eef_vel, finger, finger_vel = self.robot_state(data)
        robot = jnp.concatenate([eef, euler, eef_vel * cdt, finger[None], finger_vel[None] * cdt])
        cq = data.qpos[r:].reshape(n, 7)
        cv = data.qvel[self._robot_nv :].reshape(n, 6)
        pos, quat = cq[:, :3], cq[:, 3:]
        target = self.goal_id(goal)
        cubes = jnp.concatenate(
            [
                pos,
                pos - eef,
                quat_to_euler(canonical_cube_quat(quat)),
                cv[:, :3] * cdt,
                quat_rotate(quat, cv[:, 3:]) * cdt,  # MuJoCo's free-joint omega is local
                jax.nn.one_hot(target, n)[:, None],
            ],
            axis=-1,
        )
        cubes = jnp.where(cube_mask[:, None] > 0.5, cubes, -1.0)
        achieved = jnp.concatenate([pos[target], goal[3:]])
        return jnp.concatenate([robot, cubes.ravel(), achieved, goal])

    def goal_id(self, goal: jax.Array) -> jax.Array:
        """The cube id a goal names (argmax of its one-hot part); any batch shape."""
        return jnp.argmax(goal[..., 3:], axis=-1).astype(jnp.int32)

    def achieved_goal(self, obs: jax.Array) -> jax.Array:
        """The achieved-goal slice of an observation; any batch shape."""
        return obs[..., -2 * self.goal_size : -self.goal_size]

    @staticmethod
    def tokens(obs: jax.Array, n_cubes: int) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Object tokens for the attention policy, as the original's ``ObsParser``.

        Returns ``(robot [..., 17], cubes [..., n, 16], present [..., n])``: the robot
        token is robot 11 + achieved position 3 + goal position 3; ``present`` is
        True where a cube slot holds a cube (absent slots are all -1).
        """
        g = 3 + n_cubes
        robot = jnp.concatenate(
            [obs[..., :ROBOT_DIM], obs[..., -2 * g : -2 * g + 3], obs[..., -g : -g + 3]], axis=-1
        )
        cubes = obs[..., ROBOT_DIM : ROBOT_DIM + CUBE_DIM * n_cubes]
        cubes = cubes.reshape(cubes.shape[:-1] + (n_cubes, CUBE_DIM))
        return robot, cubes, Stacking.cube_mask_from_obs(obs, n_cubes)

    def object_tokens(self, obs: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """The contract's object tokens: ``tokens(obs, self.n_cubes)``."""
        return self.tokens(obs, self.n_cubes)

    @staticmethod
    def cube_mask_from_obs(obs: jax.Array, n_cubes: int) -> jax.Array:
        """Which cube slots are present (not all -1), ``[..., n]`` bool."""
        cubes = obs[..., ROBOT_DIM : ROBOT_DIM + CUBE_DIM * n_cubes]
        cubes = cubes.reshape(cubes.shape[:-1] + (n_cubes, CUBE_DIM))
        return jnp.any(jnp.abs(cubes + 1.0) > 1e-6, axis=-1)

    @staticmethod
    def cube_mask(state: State) -> jax.Array:
        """Which cube slots take part in ``state``'s episode, ``[..., n]`` float 0/1."""
        return state.info["cube_mask"]

    # ------------------------------------------------------------- contract
    def goal_distance(self, achieved_goal, goal):
        """Position distance, plus 1 m when the goals name different cubes."""
        pos = jnp.linalg.norm(achieved_goal[..., :3] - goal[..., :3], axis=-1)
        other = jnp.argmax(achieved_goal[..., 3:], -1) != jnp.argmax(goal[..., 3:], -1)
        return pos + other.astype(pos.dtype)

    def relabel(self, obs, goal):
        """``obs`` under another goal: desired goal, is-target flags and achieved goal.

        A goal naming another cube changes which slot is flagged as the target and
        whose position is the achieved goal (as the original's ``relabel_obs``).
        """
        n = self.n_cubes
        robot = obs[..., :ROBOT_DIM]
        cubes = obs[..., ROBOT_DIM : ROBOT_DIM + CUBE_DIM * n]
        cubes = cubes.reshape(cubes.shape[:-1] + (n, CUBE_DIM))
        present = self.cube_mask_from_obs(obs, n)
        flag = jax.nn.one_hot(self.goal_id(goal), n)
        cubes = cubes.at[..., -1].set(jnp.where(present, flag, -1.0))
        pos = jnp.take_along_axis(cubes[..., :3], self.goal_id(goal)[..., None, None], axis=-2)[
            ..., 0, :
        ]
        achieved = jnp.concatenate([pos, goal[..., 3:]], axis=-1)
        flat = cubes.reshape(cubes.shape[:-2] + (n * CUBE_DIM,))
        return jnp.concatenate([robot, flat, achieved, goal], axis=-1)

    def snapshot(self, state: State) -> Snapshot:
        d, info = state.pipeline_state, state.info
        extra = {
            "ctrl": d.ctrl,
            "eef_target": info["eef_target"],
            "qacc_warmstart": d.qacc_warmstart,
            "cube_mask": info["cube_mask"],
            "base_mask": info["base_mask"],
            "n_to_stack": info["n_to_stack"],
            **({"cl_ratio": info["cl_ratio"]} if self._relax else {}),
        }
        return Snapshot(qpos=d.qpos, qvel=d.qvel, extra=extra)

    def restore(self, snapshot: Snapshot, goal) -> State:
        """A new episode from ``snapshot`` toward ``goal``; its time limit is the snapshot's."""
        return self._start(snapshot.qpos, snapshot.qvel, snapshot.extra, goal)

    def imagine(self, state: State, subgoal):
        """``state.obs`` with the sub-goal's cube moved to the sub-goal position.

        Position and position relative to the eef change; orientation, velocities,
        robot and desired goal do not. If the moved cube is the goal's cube, the
        achieved goal moves with it.
        """
        n = self.n_cubes
        obs = state.obs
        sid = self.goal_id(subgoal)
        pos = subgoal[:3]
        cubes = obs[ROBOT_DIM : ROBOT_DIM + CUBE_DIM * n].reshape(n, CUBE_DIM)
        row = jnp.concatenate([pos, pos - obs[:3], cubes[sid, 6:]])
        cubes = cubes.at[sid].set(row)
        achieved = self.achieved_goal(obs)
        moved_target = sid == self.goal_id(state.info["goal"])
        achieved = achieved.at[:3].set(jnp.where(moved_target, pos, achieved[:3]))
        return jnp.concatenate([obs[:ROBOT_DIM], cubes.ravel(), achieved, state.info["goal"]])

    def subgoal_bounds(self, state: State):
        """Workspace xy, heights from the table to the top tower level, ids in [0, 1]."""
        n = self.n_cubes
        low = jnp.concatenate([jnp.asarray(WORKSPACE_LOW[:2]), tower_height(0)[None], jnp.zeros(n)])
        high = jnp.concatenate(
            [jnp.asarray(WORKSPACE_HIGH[:2]), tower_height(n - 1)[None], jnp.ones(n)]
        )
        return low, high

    def project_subgoal(self, state: State, subgoal):
        """Snaps the id to a present non-base cube and the position to a placeable one.

        With ``subgoal_heights="placeable"`` (the authors' sub-goal space): a sub-goal
        whose xy lies within ``subgoal_tower_radius`` of the goal's goes on top of the
        goal's tower (xy the goal's, z the level above the other cubes standing within
        a half cube of the goal's xy); any other sits on the table (z = 0.025) at its
        clipped xy. The box's z is then unused. ``"box"``: the position clipped to
        the bounds (the cube may float). Overlap with other cubes is not checked.
        """
        low, high = self.subgoal_bounds(state)
        pos = jnp.clip(subgoal[:3], low[:3], high[:3])
        movable = (state.info["cube_mask"] > 0.5) & (state.info["base_mask"] < 0.5)
        scores = jnp.where(movable, subgoal[3:], -jnp.inf)
        sid = jnp.argmax(scores)
        if self.config.subgoal_heights == "placeable":
            goal_xy = state.info["goal"][:2]
            cubes = self.tokens(state.obs, self.n_cubes)[1][:, :3]
            others = (state.info["cube_mask"] > 0.5) & (jnp.arange(self.n_cubes) != sid)
            column = others & (jnp.linalg.norm(cubes[:, :2] - goal_xy, axis=-1) < HALF)
            near = jnp.linalg.norm(pos[:2] - goal_xy) < self.config.subgoal_tower_radius
            level = jnp.where(near, jnp.sum(column), 0)
            xy = jnp.where(near, goal_xy, pos[:2])
            pos = jnp.concatenate([xy, tower_height(level)[None]])
        return jnp.concatenate([pos, jax.nn.one_hot(sid, self.n_cubes)])
