"""`python -m kpnerf_jax ...` is the `kpnerf` command (for hosts that run the package from src/)."""

from kpnerf_jax.cli import entry

entry()
