"""Shared test set-up: CPU only, float32, and JAX's persistent compilation cache.

MJX programs take tens of seconds to compile on the CPU, so every compiled program
is cached on disk (``$PAIR_JAX_CACHE`` or ``.jax_cache/`` at the repo root) and
reused by later tests and later runs; tests share compiled functions through
module-scoped fixtures.

``PAIR_JAX_COMPILES=FILE`` writes, per test (its fixtures' set-up included), the
wall and CPU seconds (the process's, all threads: less sensitive than wall time to
other load on the machine), the number of XLA compiles and their seconds (tracing and
lowering apart), and the persistent cache's hits and misses, slowest first.
"""

import os
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import pytest  # noqa: E402

_CACHE = os.environ.get(
    "PAIR_JAX_CACHE", os.path.join(os.path.dirname(os.path.dirname(__file__)), ".jax_cache")
)
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

_REPORT = os.environ.get("PAIR_JAX_COMPILES")
_COLUMNS = ("wall_s", "cpu_s", "compiles", "compile_s", "trace_lower_s", "cache_hits",
            "cache_misses")
_rows: dict[str, dict[str, float]] = {}
_now: dict[str, float] = {}


def _on_duration(event: str, secs: float, **_) -> None:
    if event == "/jax/core/compile/backend_compile_duration":
        _now["compiles"] = _now.get("compiles", 0) + 1
        _now["compile_s"] = _now.get("compile_s", 0.0) + secs
    elif event in ("/jax/core/compile/jaxpr_trace_duration",
                   "/jax/core/compile/jaxpr_to_mlir_module_duration"):
        _now["trace_lower_s"] = _now.get("trace_lower_s", 0.0) + secs


def _on_event(event: str, **_) -> None:
    if event == "/jax/compilation_cache/cache_hits":
        _now["cache_hits"] = _now.get("cache_hits", 0) + 1
    elif event == "/jax/compilation_cache/cache_misses":
        _now["cache_misses"] = _now.get("cache_misses", 0) + 1


if _REPORT:
    jax.monitoring.register_event_duration_secs_listener(_on_duration)
    jax.monitoring.register_event_listener(_on_event)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    if not _REPORT:
        yield
        return
    _now.clear()
    start, cpu = time.perf_counter(), time.process_time()
    yield
    _rows[item.nodeid] = {"wall_s": time.perf_counter() - start,
                          "cpu_s": time.process_time() - cpu, **_now}
    _write("a", item.nodeid, _rows[item.nodeid])


def _write(mode: str, test: str, row: dict) -> None:
    with open(_REPORT, mode) as f:
        if mode == "w":
            f.write("\t".join(("test",) + _COLUMNS) + "\n")
        if test:
            f.write("\t".join([test] + [f"{row.get(c, 0):.1f}" if c.endswith("_s")
                                        else str(int(row.get(c, 0))) for c in _COLUMNS]) + "\n")


def pytest_sessionstart(session):
    if _REPORT:
        _write("w", "", {})


def pytest_sessionfinish(session, exitstatus):
    """Rewrites the report sorted, slowest first (until then: one row per finished test)."""
    if not _REPORT or not _rows:
        return
    _write("w", "", {})
    for test, row in sorted(_rows.items(), key=lambda kv: -kv[1]["wall_s"]):
        _write("a", test, row)
