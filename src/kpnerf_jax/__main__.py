"""`python -m kpnerf_jax ...` is the `kpnerf` command (for hosts that run the package from src/)."""

import sys

from kpnerf_jax.cli import main

sys.exit(main())
