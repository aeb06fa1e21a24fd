"""The physics backend of an env: MJX's JAX implementation or MuJoCo Warp, chosen per env.

Every MJX env takes the same five options (fields of its config class, so
``--env-options impl=warp warp_contacts=128`` sets them):

* ``impl``: ``"jax"`` (default) or ``"warp"`` (``mjx.put_model(m, impl="warp")``; needs
  the optional ``warp-lang``: ``pip install 'pair-jax[warp]'``, i.e. ``mujoco-mjx[warp]``).
* ``warp_worlds``: how many worlds (envs) one vectorised call may step at most; the
  contact pool Warp shares across all worlds is ``warp_worlds x warp_contacts``
  (``naconmax``). ``pair_jax`` sets it from the run's largest batch when not given.
* ``warp_contacts``: contacts per world on average (0: the JAX backend's fixed contact
  slots for the scene, which MJX-JAX solves every step whether active or not).
* ``warp_njmax``: constraint rows per world (``njmax``; 0: the JAX backend's rows).
* ``warp_graph_mode``: Warp's graph capture (``"auto"``: MJX's choice, JAX on the CPU
  and Warp's CUDA graphs on a GPU; ``"jax"``, ``"warp"``, ``"none"``).

MuJoCo Warp drops contacts or rows beyond its capacity and only prints a warning. An
env under Warp therefore records in ``info["physics_overflow"]`` (int32 bits,
``CONTACTS`` / ``ROWS``) whether any physics step of the control step exceeded them;
``overflow_message(bits)`` is the one line that names the option to raise. Under JAX
that entry is absent and the states are what they always were.

Under Warp the contact arrays of ``mjx.Data`` (``data._impl.contact__*``) are one
pool shared by all worlds of a vectorised call, not one slice per env: merge states
with ``Data.where`` (``select``), never a tree-wide ``jnp.where``, and index or stack
states through ``take``.
"""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass
from typing import Any, Literal

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

IMPLS = ("jax", "warp")
GRAPH_MODES = ("auto", "jax", "warp", "none")
#: ``info["physics_overflow"]`` bits
CONTACTS = 1
ROWS = 2
OVERFLOW_KEY = "physics_overflow"


class CapacityError(RuntimeError):
    """MuJoCo Warp ran out of contact or constraint capacity; the message names the option."""


def warp_installed() -> bool:
    """Whether MuJoCo Warp can be used (``warp-lang`` importable)."""
    with contextlib.redirect_stdout(io.StringIO()):
        import mujoco.mjx.warp as mjxw
    return bool(mjxw.WARP_INSTALLED)


@dataclass(frozen=True)
class Physics:
    """An env's MJX model and template data on one backend, with Warp's capacities."""

    impl: str
    """``"jax"`` or ``"warp"``"""
    sys: Any
    """the ``mjx.Model``"""
    data0: Any
    """the template ``mjx.Data`` every episode starts from"""
    worlds: int = 0
    """Warp: worlds the contact pool is sized for (0 under JAX)"""
    contacts: int = 0
    """Warp: contacts per world (the pool is ``worlds x contacts``)"""
    njmax: int = 0
    """Warp: constraint rows per world"""

    @property
    def warp(self) -> bool:
        return self.impl == "warp"

    @property
    def naconmax(self) -> int:
        """Warp's contact pool across all worlds (0 under JAX)."""
        return self.worlds * self.contacts

    # ----------------------------------------------------------- stepping
    def overflow(self, data: mjx.Data) -> jax.Array:
        """This physics step's overflow bits (int32; unbatched under vmap, 0 under JAX):
        the contact pool's count (which Warp keeps counting past the pool) against
        ``naconmax``, the world's constraint rows against ``njmax``."""
        if not self.warp:
            return jnp.zeros((), jnp.int32)
        impl = data._impl
        contacts = (jnp.max(impl.nacon) > self.naconmax).astype(jnp.int32) * CONTACTS
        rows = (jnp.max(impl.nefc) > self.njmax).astype(jnp.int32) * ROWS
        return contacts | rows

    def step(self, data: mjx.Data) -> mjx.Data:
        """One physics step."""
        return mjx.step(self.sys, data)

    def substeps(self, data: mjx.Data, n: int) -> tuple[mjx.Data, jax.Array]:
        """``n`` physics steps: ``(data, overflow bits of any of them)``."""

        def body(_, carry):
            d, bits = carry
            d = mjx.step(self.sys, d)
            return d, bits | self.overflow(d)

        return jax.lax.fori_loop(0, n, body, (data, jnp.zeros((), jnp.int32)))

    def info(self, bits: jax.Array | None = None) -> dict:
        """The state's info entry (``{}`` under JAX; ``bits`` default 0)."""
        if not self.warp:
            return {}
        return {OVERFLOW_KEY: jnp.zeros((), jnp.int32) if bits is None else bits}

    def message(self, bits: int) -> str:
        """``overflow_message`` with this env's capacities."""
        return overflow_message(bits, self)


def overflow_message(bits: int, physics: Physics | None = None) -> str:
    """One line saying which of Warp's capacities overflowed and the option to raise."""
    have = "" if physics is None else f" ({physics.worlds} worlds x {physics.contacts})"
    rows = "" if physics is None else f" ({physics.njmax})"
    parts = []
    if bits & CONTACTS:
        parts.append(f"contacts beyond the pool warp_worlds x warp_contacts{have}: raise env "
                     "option warp_contacts (or warp_worlds to the largest batch)")
    if bits & ROWS:
        parts.append(f"constraint rows beyond warp_njmax{rows} in a world: raise env option "
                     "warp_njmax")
    return "physics (impl=warp) overflowed, MuJoCo Warp dropped " + "; ".join(parts)


def check_options(config: Any) -> None:
    """Raises ValueError naming the field for an impossible backend option of ``config``."""
    if config.impl not in IMPLS:
        raise ValueError(f"impl: {config.impl!r} is not one of {IMPLS}")
    if config.warp_graph_mode not in GRAPH_MODES:
        raise ValueError(f"warp_graph_mode: {config.warp_graph_mode!r} is not one of "
                         f"{GRAPH_MODES}")
    for name in ("warp_worlds", "warp_contacts", "warp_njmax"):
        if getattr(config, name) < 0:
            raise ValueError(f"{name}: must be >= 0, got {getattr(config, name)}")
    if config.impl == "warp" and not warp_installed():
        raise ValueError("impl: 'warp' needs warp-lang (pip install 'pair-jax[warp]', which is "
                         "'mujoco-mjx[warp]')")


#: worlds the contact pool is sized for when neither the option nor the caller says
DEFAULT_WORLDS = 1024


@dataclass(frozen=True)
class BackendOptions:
    """The physics backend's options, shared by every MJX env's config (see the module
    docstring)."""

    impl: Literal["jax", "warp"] = "jax"
    """MJX implementation: 'jax' (MJX-JAX) or 'warp' (MuJoCo Warp; needs warp-lang)"""
    warp_worlds: int = 0
    """Warp: most worlds (envs) one vectorised call steps; the shared contact pool is
    warp_worlds x warp_contacts (0: the run's largest batch, else 1024)"""
    warp_contacts: int = 0
    """Warp: contacts per world on average (0: the JAX backend's contact slots)"""
    warp_njmax: int = 0
    """Warp: constraint rows per world (0: the JAX backend's rows)"""
    warp_graph_mode: Literal["auto", "jax", "warp", "none"] = "auto"
    """Warp: graph capture ('auto': JAX on the CPU, Warp's CUDA graphs on a GPU)"""


def build(mj_model: mujoco.MjModel, config: Any, device: jax.Device) -> Physics:
    """The ``Physics`` of ``mj_model`` under ``config``'s backend options (``impl``,
    ``warp_worlds``, ``warp_contacts``, ``warp_njmax``, ``warp_graph_mode``)."""
    check_options(config)
    sys_jax = mjx.put_model(mj_model, impl="jax", device=device)
    data_jax = mjx.make_data(sys_jax, impl="jax", device=device)
    if config.impl == "jax":
        return Physics("jax", sys_jax, data_jax)
    worlds = config.warp_worlds or DEFAULT_WORLDS
    contacts = config.warp_contacts or max(1, int(data_jax._impl.contact.dist.shape[0]))
    njmax = config.warp_njmax or max(1, int(data_jax._impl.efc_J.shape[0]))
    with contextlib.redirect_stdout(io.StringIO()):
        import mujoco.mjx.warp as mjxw
    graph = None if config.warp_graph_mode == "auto" else \
        getattr(mjxw.types.GraphMode, config.warp_graph_mode.upper())
    sys_ = mjx.put_model(mj_model, impl="warp", device=device, graph_mode=graph)
    sys_ = _quiet_solver_limits(sys_)
    data0 = mjx.make_data(mj_model, impl="warp", device=device, naconmax=worlds * contacts,
                          njmax=njmax)
    return Physics("warp", sys_, data0, worlds, contacts, njmax)


def _quiet_solver_limits(sys_: mjx.Model) -> mjx.Model:
    """``sys_`` without Warp's printed warnings for reaching the solver's iteration
    limits (our scenes run 1-8 iterations on purpose, as MJX-JAX does silently); the
    capacity warnings stay."""
    from mujoco.mjx.third_party.mujoco_warp._src.types import OverflowType

    opt = sys_.opt
    quiet = int(opt._impl.warn_overflow) & ~int(OverflowType.ITERATIONS
                                                 | OverflowType.LS_ITERATIONS)
    return sys_.replace(opt=opt.replace(_impl=opt._impl.replace(warn_overflow=quiet)))


# ------------------------------------------------------- batched states
def select(pred: jax.Array, new: Any, old: Any) -> Any:
    """``new`` where ``pred`` else ``old``, leaf by leaf, for one env (under vmap): an
    ``mjx.Data`` merges with its own ``where`` (Warp's shared contact pool is kept
    from ``old``), anything else with ``jnp.where``."""
    if isinstance(new, mjx.Data):
        return old.where(pred, new)
    return jax.tree_util.tree_map(lambda a, b: jnp.where(pred, a, b), new, old)


def take(data: Any, index) -> Any:
    """Env ``index`` of a batched pytree that may hold Warp ``mjx.Data``: per-world leaves
    are indexed, the shared contact pool is kept whole."""

    def pick(path, x):
        name = _field(path)
        if name is not None and name in _SHARED:
            return x
        return x[index]

    return jax.tree_util.tree_map_with_path(pick, data)


def _field(path) -> str | None:
    """The ``DataWarp`` field name of a leaf path ending in ``_impl.<field>``, else None."""
    keys = [getattr(k, "name", None) for k in path]
    if len(keys) >= 2 and keys[-2] == "_impl":
        return keys[-1]
    return None


def _shared_fields() -> frozenset:
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            from mujoco.mjx.warp import types as wtypes
        return frozenset(wtypes.DATA_NON_VMAP)
    except ImportError:  # pragma: no cover - mujoco-mjx always ships the module
        return frozenset()


_SHARED = _shared_fields()

