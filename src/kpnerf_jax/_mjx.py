"""Imports `mujoco.mjx` quietly.

`mujoco.mjx` 3.17 prints "Failed to import warp" to stdout when the optional Warp backend is
absent. kpnerf_jax uses MJX's JAX backend only, so that line is noise in every CLI output;
this module swallows it once and re-exports the module.
"""

import contextlib
import io

import mujoco

with contextlib.redirect_stdout(io.StringIO()):
  from mujoco import mjx  # noqa: E402

__all__ = ["mujoco", "mjx"]
