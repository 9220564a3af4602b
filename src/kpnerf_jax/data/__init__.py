"""Datasets: exploration rollouts rendered to disk, and the loader."""

from kpnerf_jax.data.generate import generate
from kpnerf_jax.data.store import Dataset, load

__all__ = ["Dataset", "generate", "load"]
