"""The 2-core CPU hang: a vmapped 6-cube stacking step at batch 16 must finish.

With JAX's LAPACK Cholesky, this step never returned on a 2-core CPU (both XLA
threads waiting in ``lapack_spotrf_ffi``); ``envs_mjx.cpu_linalg`` lowers the CPU's
Cholesky without LAPACK. Run in a subprocess with a timeout, so that a regression
fails instead of hanging the suite.
"""

import os
import subprocess
import sys
import textwrap

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STEP = textwrap.dedent("""
    import os, jax
    if os.environ.get("PAIR_JAX_CACHE"):
        jax.config.update("jax_compilation_cache_dir", os.environ["PAIR_JAX_CACHE"])
    import envs_mjx
    env = envs_mjx.make("stacking", n_cubes=6)
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 16))
    step = jax.jit(jax.vmap(env.step))
    for _ in range(2):
        state = step(state, jax.numpy.zeros((16, env.action_size)))
    print("finite", bool(jax.numpy.isfinite(state.obs).all()), flush=True)
""")


def test_hlo_cholesky_lowering_is_registered_for_the_cpu_only():
    from jax._src.interpreters import mlir
    from jax._src.lax import linalg

    import envs_mjx  # noqa: F401  (registers it)

    rules = mlir._platform_specific_lowerings
    assert rules["cpu"][linalg.cholesky_p].rule is linalg._cholesky_lowering
    assert rules["cuda"][linalg.cholesky_p].rule is not linalg._cholesky_lowering


@pytest.mark.slow
def test_six_cube_stacking_step_at_batch_16_finishes_on_the_cpu():
    env = {**os.environ, "PYTHONPATH": ROOT, "JAX_PLATFORMS": "cpu"}
    try:
        out = subprocess.run([sys.executable, "-c", STEP], env=env, capture_output=True,
                             text=True, timeout=900)
    except subprocess.TimeoutExpired:
        pytest.fail("a 6-cube stacking step at batch 16 did not finish in 900 s (the "
                    "2-core CPU Cholesky hang?)")
    assert "finite True" in out.stdout, out.stderr[-2000:]


def test_hlo_and_lapack_cholesky_agree_to_float32_rounding():
    """The CPU-safe lowering changes no result beyond float32 rounding: the factors and
    solves of a batch of SPD systems (condition up to ~1e5, like a contact Hessian)."""
    import jax
    import jax.numpy as jnp
    import jax.scipy.linalg as jsl
    import numpy as np

    from envs_mjx import cpu_linalg

    rng = np.random.default_rng(0)
    a = rng.normal(size=(16, 24, 24)).astype(np.float32)
    m = a @ a.transpose(0, 2, 1) + 1e-2 * np.eye(24, dtype=np.float32)
    b = rng.normal(size=(16, 24)).astype(np.float32)

    def solve(m, b):  # what MJX does with the mass matrix and Newton's Hessian
        return jnp.linalg.cholesky(m), jsl.cho_solve(jsl.cho_factor(m), b)

    out = {}
    try:
        for hlo in (False, True):
            cpu_linalg.cholesky_lowering_on_cpu(hlo)
            out[hlo] = jax.device_get(jax.jit(jax.vmap(solve))(m, b))  # traced afresh
    finally:
        cpu_linalg.use_hlo_cholesky_on_cpu()
    (l_ref, x_ref), (l_hlo, x_hlo) = out[False], out[True]
    assert np.abs(np.triu(l_hlo, 1)).max() == 0.0
    np.testing.assert_allclose(l_hlo, l_ref, rtol=0, atol=1e-5 * np.abs(l_ref).max())
    # the solve amplifies rounding by the condition number
    np.testing.assert_allclose(x_hlo, x_ref, rtol=0, atol=1e-3 * np.abs(x_ref).max())
    np.testing.assert_allclose(np.einsum("nij,nj->ni", m, x_hlo), b, atol=1e-2)
