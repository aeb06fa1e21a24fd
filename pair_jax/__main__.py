"""``python -m pair_jax ...`` is the ``pair-jax`` command."""

import sys

from pair_jax.cli import main

sys.exit(main())
