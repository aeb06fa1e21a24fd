"""What a full checkpoint holds: only the state that the next call reads, exactly.

``strip`` turns a state into what ``Checkpointer.save`` writes and ``fill`` undoes it on
restore (``pair_jax.run.ckpt.save`` / ``restore``):

* dead stores (``dead_fields``): every phase starts by clearing the failure buffer, and
  the dataset too unless the algorithm keeps it; held empty, back as zeros (their
  ``added`` counters and ``next_index`` are kept).
* env physics: of each env's ``mjx.Data`` only MuJoCo's integration state (the env's
  ``GoalEnv.integration_fields``), all that ``mjx.step`` reads; the derived fields are
  recomputed by the next step and come back as zeros.
* the episodes in progress (``pack_episodes``): the observation columns the env's
  ``relabel`` rewrites (``GoalEnv.relabel_columns``) are left out and recomputed under the
  episode's goal, the achieved goals where the observation holds them, the rewards (0 on
  every recorded step of an episode in progress) and the mask; discrete actions as int8.
  ``strip`` checks that they come back bit for bit and writes them whole where not.
"""

from __future__ import annotations

from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from pair_jax.blocks.sharding import dotted, place, to_host, under
from pair_jax.config import TrainConfig
from pair_jax.run.ckpt.store import derived_physics


def dead_fields(trainer) -> tuple[str, ...]:
    """Dotted fields of ``trainer``'s state that the next compiled call does not read:
    the failure buffer always, the dataset unless the algorithm keeps it (none for PPO)."""
    algo = getattr(trainer, "algo", None)
    if algo is None:
        return ()
    dead = ("failures.data", "failures.valid")
    if not algo.keep_dataset:
        dead += ("demos.data", "demos.valid")
    return dead


def physics_fields(trainer, state: Any) -> tuple[str, ...] | None:
    """The fields of the envs' physics state that a checkpoint of ``state`` holds (the
    env's ``integration_fields``; None: all of them, or a state without envs)."""
    physics = getattr(getattr(state, "env_state", None), "pipeline_state", None)
    return None if physics is None else trainer.env.integration_fields(physics)


def _empty(x):
    if isinstance(x, jax.ShapeDtypeStruct):
        return jax.ShapeDtypeStruct((0,), x.dtype)
    return np.zeros((0,), x.dtype)


def strip(trainer, state: Any, pack: bool = True) -> Any:
    """``state`` (arrays or ``ShapeDtypeStruct``s) as a checkpoint holds it: its dead
    fields and derived physics as empty arrays, its episodes in progress packed
    (``pack_episodes``; ``pack=False``: whole)."""
    dead, physics = dead_fields(trainer), physics_fields(trainer, state)

    def one(path, x):
        name = dotted(path)
        derived = physics is not None and derived_physics(name, physics)
        return _empty(x) if under(name, dead) or derived else x

    out = jax.tree_util.tree_map_with_path(one, state)
    asm = getattr(out, "assembler", None)
    if pack and asm is not None and hasattr(asm, "current"):
        packed = pack_episodes(trainer, asm.current, state.env_state.obs)
        if packed is not None:
            out = out.replace(assembler=PackedAssembler(packed=packed))
    return out


def fill(trainer, state: Any, abstract: Any) -> Any:
    """Inverse of ``strip`` on restore: every leaf held empty as zeros (an empty store,
    derived physics) and the packed episodes unpacked, shaped and placed like
    ``abstract`` (``Program.abstract_state``)."""
    asm = getattr(state, "assembler", None)
    if isinstance(asm, PackedAssembler):
        cur = unpack_episodes(trainer, asm.packed, state.env_state.obs,
                              abstract.assembler.current)
        state = state.replace(assembler=abstract.assembler.replace(current=cur))

    def one(x, a):
        if x.shape == a.shape or int(np.prod(x.shape)):
            return x
        return place(np.zeros(a.shape, a.dtype), a)  # held empty

    return jax.tree_util.tree_map(one, state, abstract)


# ------------------------------------------------------ episodes in progress
@struct.dataclass
class PackedAssembler:
    """An ``EpisodeAssembler`` as a checkpoint holds it (``pack_episodes``)."""

    packed: Any


def obs_codec(env) -> tuple[np.ndarray, float] | None:
    """``(kept, fill)`` of the episodes' observations: the column indices a checkpoint
    holds and the value the others take before ``relabel`` rewrites them (the env's
    ``relabel_columns``); ``None`` when ``relabel`` rewrites none."""
    dropped = set(env.relabel_columns())
    if not dropped:
        return None
    kept = [j for j in range(int(env.observation_size)) if j not in dropped]
    return np.asarray(kept, np.int32), -1.0


def _bits(x: jax.Array) -> jax.Array:
    """``x`` as integers of its width (bitwise comparison: -0.0 and NaNs distinct)."""
    if jnp.issubdtype(x.dtype, jnp.floating):
        return jax.lax.bitcast_convert_type(x, {2: jnp.int16, 4: jnp.int32, 8: jnp.int64}[
            x.dtype.itemsize])
    return x


def _next_obs(obs: jax.Array, length: jax.Array, current_obs: jax.Array) -> jax.Array:
    """The observation after each recorded step ``[..., L, O]``: the next step's, and
    the env's current observation after the last one."""
    steps = jnp.arange(obs.shape[-2])
    last = (steps == length[..., None] - 1)[..., None]
    ahead = jnp.concatenate([obs[..., 1:, :], obs[..., -1:, :]], axis=-2)
    return jnp.where(last, current_obs[..., None, :], ahead)


def _achieved_goal_fn(env):
    """The env's ``achieved_goal(obs)`` where its observations hold the achieved goal."""
    fn = getattr(env, "achieved_goal", None)
    probe = jax.ShapeDtypeStruct((int(env.observation_size),), jnp.float32)
    return fn if fn is not None and jax.eval_shape(fn, probe) is not None else None


def _narrow_actions(env, action):
    bins = getattr(env, "action_bins", None)
    if bins and bins <= 127 and jnp.issubdtype(action.dtype, jnp.integer):
        return jnp.int8
    return None


def pack_episodes(trainer, cur: Any, current_obs: Any) -> Any:
    """The episodes in progress ``cur`` (``Episodes`` ``[..., B, L, ...]``, arrays or
    ``ShapeDtypeStruct``s) as a checkpoint holds them (see the module docstring);
    ``current_obs``: the envs' observations now ``[..., B, O]``. Returns ``None`` for
    concrete episodes that would not come back bit for bit (kept whole then)."""
    env = trainer.env
    codec = obs_codec(env)
    ag_of_obs = _achieved_goal_fn(env)
    narrow = _narrow_actions(env, cur.action)
    if isinstance(cur.obs, jax.ShapeDtypeStruct):
        def like(x, shape, dtype=None):
            return jax.ShapeDtypeStruct(shape, dtype or x.dtype,
                                        sharding=getattr(x, "sharding", None))
        obs = cur.obs if codec is None else like(cur.obs, cur.obs.shape[:-1] + (len(codec[0]),))
        action = cur.action if narrow is None else like(cur.action, cur.action.shape, narrow)
        ag = _empty(cur.achieved_goal) if ag_of_obs is not None else cur.achieved_goal
        return cur.replace(obs=obs, action=action, achieved_goal=ag, reward=_empty(cur.reward),
                           mask=_empty(cur.mask))
    kept = None if codec is None else tuple(codec[0].tolist())
    exact, packed = _pack_checked(env, kept, narrow, cur, current_obs)
    if not bool(to_host(exact)):
        return None
    return packed.replace(reward=_empty(cur.reward), mask=_empty(cur.mask),
                          achieved_goal=_empty(cur.achieved_goal) if ag_of_obs is not None
                          else packed.achieved_goal)


@partial(jax.jit, static_argnums=(0, 1, 2))
def _pack_checked(env, kept: tuple[int, ...] | None, narrow, cur, current_obs):
    """``(exact, packed)``: ``cur`` packed (observation columns ``kept``, actions as
    ``narrow``) and whether unpacking gives its recorded steps back bit for bit."""
    codec = None if kept is None else (np.asarray(kept, np.int32), -1.0)
    packed = cur.replace(
        obs=cur.obs if codec is None else jnp.take(cur.obs, jnp.asarray(codec[0]), axis=-1),
        action=cur.action if narrow is None else cur.action.astype(narrow))
    back = _unpack(env, codec, _achieved_goal_fn(env), narrow, packed, current_obs, cur)
    steps = jnp.arange(cur.obs.shape[-2]) < cur.length[..., None]  # [..., B, L]

    def agree(x, y):
        same = _bits(x) == _bits(y)
        return jnp.all(same | ~steps.reshape(steps.shape + (1,) * (x.ndim - steps.ndim)))

    exact = (agree(back.obs, cur.obs) & agree(back.action, cur.action)
             & agree(back.achieved_goal, cur.achieved_goal)
             & agree(back.reward, cur.reward) & ~jnp.any(cur.mask))
    return exact, packed


def _unpack(env, codec, ag_of_obs, narrow, packed, current_obs, like):
    """The episodes of ``packed`` whole (``like``: their shapes)."""
    obs = packed.obs
    if codec is not None:
        kept, fill_value = codec
        obs = jnp.full(like.obs.shape, fill_value, like.obs.dtype).at[..., kept].set(obs)
        goal = jnp.broadcast_to(packed.goal[..., None, :], obs.shape[:-1] + packed.goal.shape[-1:])
        obs = env.relabel(obs, goal)
    action = packed.action.astype(like.action.dtype)
    if ag_of_obs is not None:
        ag = ag_of_obs(_next_obs(obs, packed.length, current_obs))
    else:
        ag = packed.achieved_goal
    return packed.replace(obs=obs, action=action, achieved_goal=ag,
                          reward=jnp.zeros(like.reward.shape, like.reward.dtype),
                          mask=jnp.zeros(like.mask.shape, like.mask.dtype))


def unpack_episodes(trainer, packed: Any, current_obs: Any, like: Any) -> Any:
    """Inverse of ``pack_episodes``, placed like ``like`` (the abstract episodes)."""
    env = trainer.env
    codec = obs_codec(env)
    ag_of_obs = _achieved_goal_fn(env)
    narrow = None if packed.action.dtype == like.action.dtype else packed.action.dtype
    if packed.obs.shape == like.obs.shape:
        codec = None

    def fn(p, o):
        return _unpack(env, codec, ag_of_obs, narrow, p, o, like)

    if getattr(like.obs, "sharding", None) is not None:  # the run's mesh
        return jax.jit(fn, out_shardings=jax.tree.map(lambda a: a.sharding, like))(
            packed, current_obs)
    # uncommitted, as ``store.unpack`` places leaves (else the step compiles again)
    return jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), jax.jit(fn)(packed, current_obs))


def restore_full(ckpt, step: int, trainer, cfg: TrainConfig):
    """``Checkpointer.restore`` of a checkpoint written with ``strip``: ``(state, meta)``."""
    abstract = trainer.program.abstract_state()
    saved = set(ckpt.record(step)[1].get("arrays", {}))
    packed = any(k.startswith(".assembler.packed.") for k in saved)
    physics = physics_fields(trainer, abstract)
    may_lack = (lambda name: False) if physics is None else partial(derived_physics,
                                                                    kept=physics)
    state, meta = ckpt.restore(step, strip(trainer, abstract, pack=packed), cfg, may_lack)
    return fill(trainer, state, abstract), meta
