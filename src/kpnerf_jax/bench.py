"""Benchmarks: batched env-steps/s and rendered frames/s on whatever device JAX sees."""

from __future__ import annotations

import platform
import sys
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from kpnerf_jax.data.generate import package_versions
from kpnerf_jax.data.rollout import fixed_camera, make_frame_renderer, moving_cameras
from kpnerf_jax.config import CameraConfig, RenderConfig
from kpnerf_jax.envs.base import make_env
from kpnerf_jax.envs.raycast import GeomPoses, raycaster as make_raycaster


def _time(fn: Callable[[], Any], repeats: int) -> float:
  """Best-of-`repeats` seconds of `fn()` after one warm-up (compile) call."""
  jax.block_until_ready(fn())
  best = float("inf")
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    best = min(best, time.perf_counter() - t0)
  return best


def device_info() -> dict[str, Any]:
  dev = jax.devices()[0]
  return {"platform": dev.platform, "device_kind": dev.device_kind, "device_count": jax.device_count(),
          "host": platform.machine(), "python": sys.version.split()[0], "packages": package_versions()}


def bench_sim(tasks=("block", "door"), batches=(1, 16, 64), render_batches=(1, 16),
              sizes=(64, 128), steps: int = 20, repeats: int = 3,
              log: Callable[[str], None] = print) -> dict[str, Any]:
  """env-steps/s of `vmap(env.step)` scanned over `steps` control steps, and frames/s of
  `vmap(render)` over moving-camera views of as many different scenes."""
  results: dict[str, Any] = {"device": device_info(), "steps_per_call": steps, "repeats": repeats,
                             "shadow_rays": RenderConfig().shadows,
                             "sim": [], "render": []}
  for task in tasks:
    env = make_env(task)
    raycaster = make_raycaster(env, RenderConfig())
    for b in batches:
      keys = jax.random.split(jax.random.PRNGKey(0), b)
      states = jax.jit(jax.vmap(env.reset))(keys)
      actions = jax.random.uniform(jax.random.PRNGKey(1), (steps, b, 3), minval=-1, maxval=1)

      @jax.jit
      def run(s, a):
        return jax.lax.scan(lambda s, a_t: (jax.vmap(env.step)(s, a_t), None), s, a)[0]

      sec = _time(lambda: run(states, actions), repeats)
      row = {"task": task, "batch": b, "env_steps_per_s": b * steps / sec,
             "physics_steps_per_s": b * steps * env.cfg.frame_skip / sec}
      results["sim"].append(row)
      log(f"sim    {task:5s} batch {b:5d}: {row['env_steps_per_s']:12,.0f} env-steps/s "
          f"({row['physics_steps_per_s']:,.0f} physics steps/s)")
    for b in render_batches:
      keys = jax.random.split(jax.random.PRNGKey(0), b)
      poses = GeomPoses.of(jax.jit(jax.vmap(env.reset))(keys).data)
      cams = moving_cameras(CameraConfig(), jax.random.PRNGKey(2), b)
      for size in sizes:
        render = make_frame_renderer(raycaster, size)
        sec = _time(lambda: render(poses, cams), repeats)
        row = {"task": task, "batch": b, "size": size, "frames_per_s": b / sec,
               "rays_per_s": b * size * size / sec}
        results["render"].append(row)
        log(f"render {task:5s} batch {b:5d} {size}x{size}: {row['frames_per_s']:10,.1f} frames/s "
            f"({row['rays_per_s']:,.0f} rays/s)")
  return results
