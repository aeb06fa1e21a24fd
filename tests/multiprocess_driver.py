"""One process of the two-process run of ``tests/test_multiprocess.py``.

``python tests/multiprocess_driver.py PROCESS_ID PORT RUNS_DIR OUT.npz`` trains the tiny
Push config of ``tests/test_train.py`` as process ``PROCESS_ID`` of 2 (coordinator on
``localhost:PORT``; each process has the host devices ``XLA_FLAGS`` gives it) and
saves the final parameters, as this process sees them, to ``OUT.npz``.
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax
import numpy as np

from pair_jax.run import loop
from pair_jax.run import parallel
from tests.test_train import tiny_push

STEPS = 3 * 2 * 8 * 8  # 3 calls of tiny_push


def main(process_id: int, port: int, runs_dir: str, out: str) -> None:
    cache = os.environ.get("PAIR_JAX_CACHE")
    if cache:
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    cfg = tiny_push(runs_dir, **{
        "run.total_env_steps": STEPS, "parallel.coordinator_address": f"localhost:{port}",
        "parallel.num_processes": 2, "parallel.process_id": process_id})
    parallel.initialize(cfg.parallel)
    assert jax.process_count() == 2 and jax.device_count() == 2 * jax.local_device_count()
    state = loop.train(cfg)["state"]
    leaves = jax.tree_util.tree_leaves_with_path(jax.device_get(state.params))
    np.savez(out, **{jax.tree_util.keystr(p): np.asarray(x) for p, x in leaves},
             env_steps=np.asarray(state.env_steps), devices=jax.device_count())


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4])
