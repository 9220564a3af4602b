"""`kpnerf data`: exploration rollouts in MJX, rendered by the JAX ray caster, stored on disk.

Data flow: `make_env` -> `vmap(rollout)` (a `lax.scan` of `env.step` under the exploration
policy) -> frames of geom poses -> rendered in chunks from the fixed camera and, for `multi`,
from a moving camera posed per frame -> `store.Writer`. One jitted rollout call and one jitted
render function of a fixed chunk shape, so the number of compiles does not grow with the data.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import pathlib
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from kpnerf_jax import config as config_lib
from kpnerf_jax._util import padded_chunks
from kpnerf_jax.config import DataConfig
from kpnerf_jax.data import store
from kpnerf_jax.data.rollout import (
  batched_rollout,
  fixed_camera,
  make_frame_renderer,
  moving_cameras,
)
from kpnerf_jax.envs.base import make_env
from kpnerf_jax.envs.camera import Camera, camera_to_world, intrinsics
from kpnerf_jax.envs.raycast import raycaster as make_raycaster
from kpnerf_jax.errors import KpnerfError

PACKAGES = ("kpnerf-jax", "jax", "jaxlib", "flax", "mujoco", "mujoco-mjx", "numpy")


def package_versions() -> dict[str, str]:
  out = {}
  for name in PACKAGES:
    try:
      out[name] = importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
      out[name] = "not installed"
  return out


def episode_splits(cfg: DataConfig) -> dict[str, list[int]]:
  """Episodes shuffled by the seed, then cut into test, val and train (each >= 1 if possible)."""
  order = np.random.default_rng(cfg.seed).permutation(cfg.episodes)
  n_test = max(1, round(cfg.test_fraction * cfg.episodes)) if cfg.episodes >= 3 else 0
  n_val = max(1, round(cfg.val_fraction * cfg.episodes)) if cfg.episodes >= 3 else 0
  test, val, train = order[:n_test], order[n_test : n_test + n_val], order[n_test + n_val :]
  return {k: sorted(int(e) for e in v) for k, v in (("train", train), ("val", val), ("test", test))}


def _render_all(
  render,
  poses,
  cams: Camera,
  chunk: int,
  desc: str,
  progress: bool,
  rgb_out: np.ndarray,
  seg_out: np.ndarray,
) -> None:
  """Renders frames in chunks of a fixed shape (the last one padded) into the output arrays."""
  n = rgb_out.shape[0]
  bar = tqdm(
    total=n, desc=desc, unit="frame", disable=not progress, file=sys.stderr, dynamic_ncols=True
  )
  for start, count, idx in padded_chunks(n, chunk):
    take = lambda a: jnp.asarray(np.asarray(a)[idx])
    rgb, seg = render(jax.tree.map(take, poses), jax.tree.map(take, cams))
    rgb_out[start : start + count] = np.asarray(rgb)[:count]
    seg_out[start : start + count] = np.asarray(seg)[:count]
    bar.update(count)
  bar.close()


def generate(
  cfg: DataConfig, out: str | os.PathLike, overwrite: bool = False, progress: bool = True
) -> dict[str, Any]:
  """Writes the dataset of `cfg` to `out` (atomically) and returns its meta."""
  out = pathlib.Path(out)
  store.check_destination(out, overwrite)
  env = make_env(cfg.env)
  raycaster = make_raycaster(env, cfg.render)
  key = jax.random.PRNGKey(cfg.seed)
  k_roll, k_cam = jax.random.split(key)
  E, T, S = cfg.episodes, cfg.steps, cfg.size
  N = E * T

  t0 = time.perf_counter()
  frames = jax.block_until_ready(batched_rollout(env, cfg.explore, k_roll, E, T))
  sim_s = time.perf_counter() - t0
  flat = jax.tree.map(lambda a: np.asarray(a).reshape((N,) + a.shape[2:]), frames)

  fixed = fixed_camera(env)
  render = make_frame_renderer(raycaster, S)
  chunk = min(cfg.render.chunk, N)
  stats: dict[str, Any] = {"moving_fraction": float(flat.moved.mean()), "sim_seconds": sim_s}

  with store.atomic_folder(out, overwrite) as tmp:
    w = store.Writer(tmp)
    fixed_cams = jax.tree.map(lambda a: np.broadcast_to(np.asarray(a), (N,) + np.shape(a)), fixed)
    t0 = time.perf_counter()
    _render_all(
      render,
      flat.poses,
      fixed_cams,
      chunk,
      f"{cfg.env} fixed",
      progress,
      w.allocate("fixed_rgb", (N, S, S, 3), np.uint8),
      w.allocate("fixed_seg", (N, S, S), np.int16),
    )
    camera_meta: dict[str, Any] = {
      "fixed": {
        "fovy": float(fixed.fovy),
        "K": np.asarray(intrinsics(fixed.fovy, S, S)).tolist(),
        "c2w": np.asarray(camera_to_world(fixed)).tolist(),
      }
    }
    if cfg.views == "multi":
      cams = jax.tree.map(np.asarray, moving_cameras(cfg.camera, k_cam, N))
      _render_all(
        render,
        flat.poses,
        cams,
        chunk,
        f"{cfg.env} moving",
        progress,
        w.allocate("moving_rgb", (N, S, S, 3), np.uint8),
        w.allocate("moving_seg", (N, S, S), np.int16),
      )
      w.put("moving_c2w", np.asarray(jax.vmap(camera_to_world)(cams), np.float32))
      camera_meta["moving"] = {
        "fovy": cfg.camera.fovy_deg,
        "K": np.asarray(intrinsics(cfg.camera.fovy_deg, S, S)).tolist(),
      }
    render_s = time.perf_counter() - t0
    views = 2 if cfg.views == "multi" else 1
    stats.update(render_seconds=render_s, frames_per_second=N * views / max(render_s, 1e-9))
    w.put("action", flat.action.astype(np.float32))
    w.put("qpos", flat.qpos.astype(np.float32))
    for name, value in flat.truth.items():
      w.put(name, value.astype(np.float32))
    w.put("moved", flat.moved.astype(np.bool_))
    w.put("episode", np.repeat(np.arange(E, dtype=np.int32), T))
    w.put("step", np.tile(np.arange(T, dtype=np.int32), E))
    # Timings differ run to run; keep them out of meta.json so that the same seed gives the
    # same bytes, and return them to the caller instead.
    meta = w.finish(
      {
        "config": config_lib.to_dict(cfg),
        "env_config": config_lib.to_dict(env.cfg),
        "seed": cfg.seed,
        "counts": {"episodes": E, "steps": T, "frames": N},
        "image_size": S,
        "cameras": camera_meta,
        "packages": package_versions(),
        "splits": episode_splits(cfg),
        "geoms": [env.mj_model.geom(i).name for i in range(env.mj_model.ngeom)],
        "stats": {"moving_fraction": stats["moving_fraction"]},
      }
    )
  return dict(meta, run_stats=stats, path=str(out))


def ensure(
  cfg: DataConfig, out: str | os.PathLike, progress: bool = True, verify: bool = True
) -> store.Dataset:
  """The dataset of `cfg` at `out`, generated if missing. An existing one must have been made from
  `cfg`: a folder left by another preset, other overrides or an older default fails in one line
  instead of silently feeding a run."""
  out = pathlib.Path(out)
  if not (out / store.META).exists():
    generate(cfg, out, progress=progress)
  ds = store.load(out, verify=verify)
  want = json.loads(json.dumps(config_lib.to_dict(cfg)))
  have = config_lib.fill_defaults(DataConfig, ds.meta["config"])
  differ = config_lib.differences(have, want)
  if differ:
    raise KpnerfError(
      f"{out} holds a dataset made with other settings than asked for (differing: "
      f"{', '.join(differ)}); delete it or name another folder"
    )
  return ds
