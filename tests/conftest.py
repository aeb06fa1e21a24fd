"""Shared test set-up: CPU only, float32, and JAX's persistent compilation cache.

MJX programs take tens of seconds to compile on the CPU, so every compiled program
is cached on disk (``$PAIR_JAX_CACHE`` or ``.jax_cache/`` at the repo root) and
reused by later tests and later runs; tests share compiled functions through
module-scoped fixtures.
"""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

_CACHE = os.environ.get(
    "PAIR_JAX_CACHE", os.path.join(os.path.dirname(os.path.dirname(__file__)), ".jax_cache")
)
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
