"""Shardings of a run's state over its devices, and ``constrain`` inside a program.

A run's devices form a ``Mesh`` with one axis, ``"data"``. The trainers compile their
calls with ``jax.jit`` and in/out shardings from ``state_shardings``: the fields of the
state that hold a batch (the envs, PAIR's episodes in progress and both stores) are
split on their batch axis, everything else (parameters, optimiser states, RNG,
counters) is replicated. Inside, ``constrain`` pins the large intermediates (PPO's
minibatches, task reduction's chunk of tasks and its CEM populations) to the data
axis. The program is the one-device program: XLA's SPMD partitioner inserts the
collectives, so gradients, the running observation statistics and the advantage
normalisation are reduced over the global batch, and a run on N devices equals the
one-device run on the same global batch up to float rounding. One device is a mesh
of size one, with no code path of its own. Processes and the device checks of a
config are ``pair_jax.run.parallel``.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from pair_jax.config import ParallelConfig
from pair_jax.errors import ConfigError


AXIS = "data"
"""the mesh axis that batches are split on"""


# ---------------------------------------------------------------------- devices
def devices(parallel: ParallelConfig) -> list:
    """The devices of the run's data axis: the first ``parallel.num_devices`` of
    ``jax.devices()`` (every process's), or all of them."""
    visible = jax.devices()
    n = parallel.num_devices or len(visible)
    if n > len(visible):
        raise ConfigError(f"parallel.num_devices: {n} devices asked for, {len(visible)} visible")
    return visible[:n]


def make_mesh(parallel: ParallelConfig) -> Mesh:
    """The run's ``Mesh`` with the one axis ``"data"`` (``devices``)."""
    return Mesh(np.asarray(devices(parallel)), (AXIS,))


# -------------------------------------------------------------------- shardings
def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def batch_spec(axis: int) -> PartitionSpec:
    """Dimension ``axis`` on the data axis, the others whole."""
    return PartitionSpec(*([None] * axis), AXIS)


def dotted(path) -> str:
    parts = []
    for key in path:
        for attr in ("name", "key", "idx"):
            if hasattr(key, attr):
                parts.append(str(getattr(key, attr)))
                break
    return ".".join(parts)


def under(name: str, fields) -> bool:
    """Whether the dotted leaf ``name`` is one of the dotted ``fields`` or below one."""
    return any(name == f or name.startswith(f + ".") for f in fields)


def state_shardings(mesh: Mesh, state: Any, fields: tuple[str, ...], axis: int = 0) -> Any:
    """A ``NamedSharding`` for every leaf of ``state`` (arrays or ``ShapeDtypeStruct``):
    dimension ``axis`` on the data axis for the leaves under one of the dotted
    ``fields`` (e.g. ``"env_state"``, ``"demos.data"``), replicated for the rest.
    ``axis`` is 1 for a several-seed state (the seed axis comes first)."""

    def one(path, leaf):
        if under(dotted(path), fields) and len(leaf.shape) > axis:
            return NamedSharding(mesh, batch_spec(axis))
        return replicated(mesh)

    return jax.tree_util.tree_map_with_path(one, state)


def with_shardings(abstract: Any, shardings: Any) -> Any:
    """``ShapeDtypeStruct``s of ``abstract`` carrying ``shardings`` (for restoring)."""
    return jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s),
                        abstract, shardings)


def to_host(x) -> np.ndarray:
    """``x`` on the host (an array spanning processes: its replicated local copy)."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        return np.asarray(x.addressable_data(0))  # replicated over processes
    return np.asarray(jax.device_get(x))


def place(value: Any, like: Any) -> jax.Array:
    """``value`` on the devices with ``like``'s sharding (none: an uncommitted array, as
    a jitted function's outputs without out_shardings are: no second compile)."""
    sharding = getattr(like, "sharding", None)
    if sharding is None:
        return jnp.asarray(np.asarray(value))
    if isinstance(value, jax.Array) and value.sharding == sharding:
        return value  # already there (and maybe spanning processes: no host copy)
    return jax.device_put(value, sharding)


# ----------------------------------------------------------- inside a program
class Tracing(threading.local):
    """The meshes being traced for, innermost last (one stack per thread): ``OnMesh``
    traces its program inside ``using(mesh)``, and ``constrain`` reads ``active``."""

    def __init__(self):
        self.meshes: list[Mesh] = []

    @contextlib.contextmanager
    def using(self, mesh: Mesh):
        """Makes ``mesh`` the one ``constrain`` uses while tracing."""
        self.meshes.append(mesh)
        try:
            yield mesh
        finally:
            self.meshes.pop()

    def active(self) -> Mesh | None:
        return self.meshes[-1] if self.meshes else None


TRACING = Tracing()
"""the one owner of the meshes being traced for"""

using = TRACING.using
active_mesh = TRACING.active


def constrain(tree: Any, axis: int = 0) -> Any:
    """Pins dimension ``axis`` of every leaf of ``tree`` to the data axis of the mesh
    being traced for (``using``); the identity outside a trainer's program or when a
    leaf has no such dimension or the mesh does not divide it."""
    mesh = active_mesh()
    if mesh is None:
        return tree
    size = mesh.shape[AXIS]

    def one(x):
        if x.ndim <= axis or x.shape[axis] % size:
            return x
        return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, batch_spec(axis)))

    return jax.tree.map(one, tree)


class OnMesh:
    """``jax.jit(fun, **shardings)``, built at once, called (and lowered) under
    ``using(mesh)`` so that ``constrain`` inside ``fun`` pins to ``mesh``."""

    def __init__(self, mesh: Mesh, fun: Callable, **shardings: Any):
        self.mesh, self.jitted = mesh, jax.jit(fun, **shardings)

    def __call__(self, *args, **kwargs):
        with using(self.mesh):
            return self.jitted(*args, **kwargs)

    def lower(self, *args, **kwargs):
        with using(self.mesh):
            return self.jitted.lower(*args, **kwargs)
