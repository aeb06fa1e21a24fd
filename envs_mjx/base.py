"""The GoalEnv contract: goal-conditioned environments as pure functions on MJX.

Every environment follows brax's ``Env`` interface (``reset(rng, task_params=None) ->
State``, ``step(state, action) -> State``, ``observation_size``, ``action_size``), so
brax's wrappers and trainers run on it unchanged, and adds what goal-conditioned learning
needs (see ``GoalEnv``; the contract's table: ``docs/adding-an-environment.md``). Physics
is ``mujoco.mjx`` through ``envs_mjx.physics`` (MJX's JAX implementation or MuJoCo
Warp, an env option); brax contributes only its interface and ``State`` container.

Conventions shared by all environments:

* Actions are real vectors in ``[-1, 1]^action_size``. An env with a discrete
  action space says so with ``action_bins`` (bins per dimension); bin ``k`` of
  ``n`` is the value ``2 k / (n - 1) - 1`` (see ``bins_to_action``).
* The observation is ``[state features, goal]``: its last ``goal_size`` entries are
  the desired goal, so ``relabel`` only rewrites that slice.
* ``state.info`` carries ``goal``, ``achieved_goal``, ``success`` (float 0/1),
  ``steps`` (int32, steps taken in this episode) and ``truncation`` (float 0/1:
  the episode hit its time limit without success). ``state.done`` is
  ``max(success, truncation)``: success terminates, the time limit truncates. An env
  may also end an episode as a failure (``finish_step(..., failure=...)``: AntMaze's
  ``unhealthy_end``): done, neither success nor truncation, so nothing bootstraps from
  it. The terminal steps are therefore ``done * (1 - truncation)``.
"""

from __future__ import annotations

import abc
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
from brax.envs.base import Env, State
from flax import struct
from mujoco import mjx

__all__ = ["MJX_INTEGRATION", "Env", "GoalEnv", "Snapshot", "State", "bins_to_action",
           "load_mjx_model"]


@struct.dataclass
class Snapshot:
    """What is needed to restart an episode from a physical state.

    Attributes:
      qpos: generalised positions, ``[nq]``.
      qvel: generalised velocities, ``[nv]``.
      extra: env-specific task fields (a pytree; empty dict if none).
    """

    qpos: jax.Array
    qvel: jax.Array
    extra: Any = struct.field(default_factory=dict)


MJX_INTEGRATION = ("time", "qpos", "qvel", "act", "history", "qacc_warmstart", "plugin_state",
                   "ctrl", "qfrc_applied", "xfrc_applied", "eq_active", "mocap_pos",
                   "mocap_quat", "userdata")
"""the fields of an ``mjx.Data`` that ``mjx.step`` reads (MuJoCo's
``mjSTATE_INTEGRATION``); ``GoalEnv.integration_fields``"""


def bins_to_action(bins: jax.Array, num_bins: int) -> jax.Array:
    """Maps integer bin indices ``[..., A]`` to values in ``[-1, 1]``."""
    return bins.astype(jnp.float32) * (2.0 / (num_bins - 1)) - 1.0


def local_device() -> jax.Device:
    """This process's first device: where models and template data are put (MJX's own
    default, ``jax.devices()[0]``, belongs to process 0 in a multi-process run)."""
    return jax.local_devices()[0]


def load_mjx_model(xml_path: str) -> tuple[mujoco.MjModel, mjx.Model]:
    """Loads an MJCF file and puts it on this process's device (JAX implementation)."""
    mj_model = mujoco.MjModel.from_xml_path(xml_path)
    return mj_model, mjx.put_model(mj_model, impl="jax", device=local_device())


class GoalEnv(Env, abc.ABC):
    """A goal-conditioned, sparse-reward environment on MJX.

    Subclasses set the class attributes and implement the abstract methods; the
    episode bookkeeping (time limit, success, done, info) lives in ``finish_step``
    and ``initial_state`` so that every env shares one definition of it.
    """

    #: registry name
    name: str = ""
    #: size of the desired / achieved goal vectors
    goal_size: int = 0
    #: size of the vector that ``reset_task`` takes as ``start``
    start_size: int = 0
    #: time limit in env steps
    episode_length: int = 0
    #: bins per action dimension, or None for a continuous action space
    action_bins: int | None = None
    #: success threshold on ``distance(achieved_goal, goal)``
    success_threshold: float = 0.0
    #: named tasks: name -> (start, goal) as nested tuples of floats
    tasks: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {}
    #: the reward is the sparse 0/1 success (what relabeling and task reduction assume);
    #: False for a shaped diagnosis reward (AntMaze's ``reward="dense"``): PPO only
    sparse_reward: bool = True
    #: start-goal distances (``goal_distance``) that split the evaluation's success into
    #: bands (edges, increasing; the last band is open); () for none
    distance_bands: tuple[float, ...] = ()

    # ----------------------------------------------------------------- brax API
    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def observation_size(self) -> int:
        return int(jax.eval_shape(self.reset, jax.random.PRNGKey(0)).obs.shape[-1])

    def reset(self, rng: jax.Array, task_params: Any = None) -> State:
        """Starts an episode on a freshly sampled task.

        ``task_params`` parameterises the task distribution (a curriculum's level
        probabilities, say); ``None`` means ``default_task_params()``.
        """
        rng_task, rng_reset = jax.random.split(rng)
        start, goal = self.sample_task(rng_task, task_params)
        return self.reset_task(rng_reset, start, goal)

    # ------------------------------------------------------------ the contract
    def default_task_params(self) -> Any:
        """Traced parameters of the task distribution (a pytree; ``{}`` if none).

        A curriculum changes them between iterations inside the compiled program;
        the auto-reset wrapper passes them to ``reset`` for every new episode.
        """
        return {}

    @abc.abstractmethod
    def sample_task(self, rng: jax.Array, task_params: Any = None) -> tuple[jax.Array, jax.Array]:
        """Draws ``(start [start_size], goal [goal_size])`` from the task distribution."""

    @abc.abstractmethod
    def reset_task(self, rng: jax.Array, start: jax.Array, goal: jax.Array) -> State:
        """Starts an episode at ``start`` toward ``goal`` (``rng`` for any other noise)."""

    @abc.abstractmethod
    def snapshot(self, state: State) -> Snapshot:
        """The physical state of ``state``, enough to restart an episode from it."""

    @abc.abstractmethod
    def restore(self, snapshot: Snapshot, goal: jax.Array) -> State:
        """Starts a new episode (step count 0) from ``snapshot`` toward ``goal``."""

    @abc.abstractmethod
    def imagine(self, state: State, subgoal: jax.Array) -> jax.Array:
        """The observation of ``state`` as if its goal object stood at ``subgoal``.

        The desired goal in the returned observation is ``state.info['goal']``.
        """

    @abc.abstractmethod
    def subgoal_bounds(self, state: State) -> tuple[jax.Array, jax.Array]:
        """Box ``(low, high)`` of the sub-goal search space, each ``[goal_size]``."""

    def project_subgoal(self, state: State, subgoal: jax.Array) -> jax.Array:
        """Moves a sub-goal into the feasible set (default: clip to the bounds)."""
        low, high = self.subgoal_bounds(state)
        return jnp.clip(subgoal, low, high)

    def goal_distance(self, achieved_goal: jax.Array, goal: jax.Array) -> jax.Array:
        """Distance used for success (default: Euclidean over the last axis)."""
        return jnp.linalg.norm(achieved_goal - goal, axis=-1)

    def reward(self, achieved_goal: jax.Array, goal: jax.Array) -> jax.Array:
        """The sparse 0/1 reward (1 exactly when the goal is reached); any batch shape."""
        return (self.goal_distance(achieved_goal, goal) < self.success_threshold).astype(
            jnp.float32
        )

    def success(self, state: State, goal: jax.Array) -> jax.Array:
        """The env's own success of ``state`` judged under ``goal`` (float 0/1, unbatched).

        What ``state.info['success']`` would say had ``goal`` been the episode's goal;
        task reduction decides "sub-goal reached" and "goal reached" by it. Default:
        ``reward(achieved_goal, goal)``; an env whose success asks more of the state
        than the goal's position (stacking: the hand away, the cube at rest) overrides it.
        """
        return self.reward(state.info["achieved_goal"], goal)

    def task_time_limit(self, state: State) -> jax.Array:
        """The time limit of ``state``'s episode (int32; default ``episode_length``).

        An env whose tasks have limits of their own (stacking: by the cubes to stack)
        returns that task's; a restored state keeps its task's limit.
        """
        return jnp.asarray(self.episode_length, jnp.int32)

    def desired_goal(self, obs: jax.Array) -> jax.Array:
        """The desired goal that observations ``obs [..., O]`` hold: their last
        ``goal_size`` entries (the convention ``relabel`` writes)."""
        return obs[..., -self.goal_size:]

    def episode_diagnostics(self, state: State) -> dict[str, jax.Array]:
        """What tells a learning policy from a stalled one, read from the ``state`` the
        step that ended an episode returned (unbatched; before any auto-reset, so its
        ``info`` is the ended episode's): floats by name, averaged over ended episodes in
        the metrics (``ended/<name>``, ``eval_ended/<name>``). Default: ``goal_distance``
        of the achieved to the desired goal; an env adds its own (AntMaze:
        ``upside_down``, ``travel``, ``max_travel``)."""
        return {"goal_distance": self.goal_distance(state.info["achieved_goal"],
                                                    state.info["goal"])}

    def episode_level(self, info: dict) -> jax.Array | None:
        """The curriculum level (int32, 1-based) of the episode a state's ``info`` belongs
        to, any batch shape; ``None`` (the default): the env has no levels, and
        ``--curriculum.enabled`` is refused. Read from the state before each step
        (``AutoReset`` starts the next episode's in the step that ends one)."""
        return None

    def snapshot_level(self, snapshot: Snapshot) -> jax.Array | None:
        """The level of the episode ``snapshot`` was taken in, any batch shape (what
        ``--pair.reduction.min-level`` compares); ``None`` (the default): no levels."""
        return None

    def relabel(self, obs: jax.Array, goal: jax.Array) -> jax.Array:
        """The observation ``obs`` seen under another desired ``goal``; any batch shape."""
        return jnp.concatenate([obs[..., : -self.goal_size], goal], axis=-1)

    def integration_fields(self, pipeline_state: Any) -> tuple[str, ...] | None:
        """The fields of the physics state ``pipeline_state`` (``State.pipeline_state``,
        arrays or shapes) that the next ``step`` reads; the others are recomputed by it,
        so a checkpoint holds only these (the others restore as zeros). For an
        ``mjx.Data``, MuJoCo's integration state (``MJX_INTEGRATION``): every env here
        reads no other field of it before stepping. None: every field."""
        return MJX_INTEGRATION if isinstance(pipeline_state, mjx.Data) else None

    def achieved_goal(self, obs: jax.Array) -> jax.Array | None:
        """The achieved goal that observations ``obs [..., O]`` hold (``info['achieved_goal']``
        of the state seen), any batch shape; ``None`` (the default) where they do not hold
        it."""
        return None

    def object_tokens(self, obs: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """``obs [..., O]`` cut into ``(robot [..., R], objects [..., N, D], present [..., N])``.

        For object-token networks: the robot's features, one row per object slot and
        which slots hold an object (bool). Envs without objects raise.
        """
        raise NotImplementedError(f"env {self.name!r} does not cut its observations into "
                                  "object tokens")

    def task(self, name: str) -> tuple[jax.Array, jax.Array]:
        """The named task ``(start, goal)``; raises with the known names if unknown."""
        if name not in self.tasks:
            raise KeyError(
                f"env {self.name!r} has no task {name!r}; known tasks: {sorted(self.tasks)}"
            )
        start, goal = self.tasks[name]
        return jnp.asarray(start, jnp.float32), jnp.asarray(goal, jnp.float32)

    # ---------------------------------------------------- shared bookkeeping
    def initial_state(
        self, data: mjx.Data, obs: jax.Array, goal: jax.Array, achieved_goal: jax.Array
    ) -> State:
        """The ``State`` at the start of an episode (no reward, not done)."""
        zero = jnp.zeros((), jnp.float32)
        info = {
            "goal": goal,
            "achieved_goal": achieved_goal,
            "success": zero,
            "steps": jnp.zeros((), jnp.int32),
            "truncation": zero,
        }
        return State(pipeline_state=data, obs=obs, reward=zero, done=zero, metrics={}, info=info)

    def finish_step(
        self, state: State, data: mjx.Data, obs: jax.Array, achieved_goal: jax.Array,
        success: jax.Array | None = None, time_limit: jax.Array | int | None = None,
        info: dict | None = None, failure: jax.Array | None = None,
    ) -> State:
        """Success, reward, time limit and done after one env step.

        ``success`` defaults to ``reward(achieved_goal, goal)``; ``time_limit`` to
        ``episode_length`` (an env whose episodes have limits of their own passes
        them); ``info`` adds env-specific entries to ``state.info``; ``failure`` (float
        0/1, default none) ends the episode without success and without truncation (a
        terminal failure: nothing bootstraps from it), also at the time limit.
        """
        if success is None:
            success = self.reward(achieved_goal, state.info["goal"])
        if time_limit is None:
            time_limit = self.episode_length
        steps = state.info["steps"] + 1
        ended_badly = jnp.zeros((), bool) if failure is None else (failure > 0.5) & (success < 0.5)
        truncation = ((steps >= time_limit) & (success < 0.5) & ~ended_badly).astype(jnp.float32)
        info = {
            **state.info,
            **(info or {}),
            "achieved_goal": achieved_goal,
            "success": success,
            "steps": steps,
            "truncation": truncation,
        }
        done = jnp.maximum(jnp.maximum(success, truncation), ended_badly.astype(jnp.float32))
        return state.replace(pipeline_state=data, obs=obs, reward=success, done=done, info=info)
