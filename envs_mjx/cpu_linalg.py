"""The CPU's Cholesky through XLA's own expansion, not LAPACK (avoids a 2-core hang).

MJX factorises the mass matrix (and Newton's Hessian) with ``jax.scipy.linalg.
cho_factor``. On the CPU, JAX lowers that to LAPACK's ``potrf`` through an FFI call
that spreads a batch over XLA's intra-op thread pool (``ParallelBatchMap``); with
2 CPU threads, one jitted vmapped ``Stacking.step`` (6 cubes, batch >= 12) then
never returns: both threads wait inside ``lapack_spotrf_ffi`` (jax/jaxlib 0.10.2,
mujoco-mjx 3.17.0; docs/troubleshooting.md). Lowering ``cholesky`` on the CPU to
the plain HLO ``cholesky`` op (the lowering JAX uses where no LAPACK call exists;
XLA expands it into ordinary loops) has no such call. It is registered for the CPU
platform only: GPU programs keep cuSOLVER. ``ENVS_MJX_LAPACK_CHOLESKY=1`` keeps
JAX's LAPACK lowering.
"""

from __future__ import annotations

import os
import warnings


def use_hlo_cholesky_on_cpu() -> bool:
    """Registers the HLO lowering of ``cholesky`` for the CPU; False if not done."""
    if os.environ.get("ENVS_MJX_LAPACK_CHOLESKY", "") not in ("", "0"):
        return False
    try:
        cholesky_lowering_on_cpu(hlo=True)
    except (ImportError, AttributeError) as e:  # JAX moved its internals
        warnings.warn(f"envs_mjx: could not route the CPU's Cholesky around LAPACK ({e}); "
                      "batched stacking steps may hang on a 2-core CPU", stacklevel=2)
        return False
    return True


def cholesky_lowering_on_cpu(hlo: bool) -> None:
    """Lowers the CPU's ``cholesky`` through the HLO op (``hlo``) or LAPACK (JAX's own):
    for tests that compare the two, or hold physics bounds to the LAPACK reference."""
    from jax._src.interpreters import mlir
    from jax._src.lax import linalg

    rule = linalg._cholesky_lowering if hlo else linalg._cholesky_cpu_lowering
    mlir.register_lowering(linalg.cholesky_p, rule, platform="cpu")
