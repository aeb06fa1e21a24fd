"""Transition batches and AWAC's replay buffer (a fixed-capacity ring of online steps).

``dataset_transitions`` flattens the demonstration dataset into the same
``TransitionBatch`` (a demonstration's last step is terminal), for AWAC's offline step.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from pair_jax.blocks.episodes import EpisodeStore, store_valid_steps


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
