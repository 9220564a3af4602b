"""RGB, depth and segmentation images in JAX, by casting one `mjx.ray` per pixel.

The renderer needs only the geoms' world poses (`geom_xpos`, `geom_xmat` of an `mjx.Data`),
so rollouts can emit poses and render later in bounded chunks. Every function is pure and
unbatched: `render(poses, camera)` draws one image; `jax.vmap` it over cameras and scenes.

Shading is Lambertian under the model's first directional light plus the headlight's ambient
term, with an optional shadow ray towards the light. Depth is MuJoCo's: distance along the
camera's viewing axis, `inf` where the ray hits nothing. Segmentation holds the geom id, -1 for
the background, as `mujoco.Renderer`'s segmentation mode does.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from kpnerf_jax._mjx import mjx, mujoco
from kpnerf_jax.config import RenderConfig
from kpnerf_jax.envs.base import full_precision_methods
from kpnerf_jax.envs.camera import Camera, pixel_rays
from kpnerf_jax.errors import KpnerfError

HIDDEN_AT = (0.0, 0.0, -100.0)  # where hidden geoms are put for every ray


@struct.dataclass
class GeomPoses:
  """World poses of every geom: the part of `mjx.Data` that rendering reads."""

  xpos: jax.Array  # (ngeom, 3)
  xmat: jax.Array  # (ngeom, 3, 3)

  @classmethod
  def of(cls, data: Any) -> "GeomPoses":
    return cls(xpos=data.geom_xpos, xmat=data.geom_xmat)


@struct.dataclass
class Image:
  rgb: jax.Array  # (H, W, 3) float32 in [0, 1]
  depth: jax.Array  # (H, W) float32 metres along the viewing axis, inf for background
  seg: jax.Array  # (H, W) int32 geom id, -1 for background


def raycaster(env: Any, cfg: RenderConfig = RenderConfig()) -> "Raycaster":
  """The (cached) renderer of an env's model with `cfg`."""
  return _raycaster(env, cfg)


@functools.lru_cache(maxsize=16)
def _raycaster(env: Any, cfg: RenderConfig) -> "Raycaster":
  return Raycaster(env.mj_model, cfg)


@full_precision_methods
class Raycaster:
  """Renders a fixed MuJoCo model; static model data is read once here. Its geometry is traced at
  full float32 precision (no TensorFloat32 hit points, normals or shadow rays)."""

  def __init__(self, mj_model: mujoco.MjModel, cfg: RenderConfig = RenderConfig()):
    self.cfg = cfg
    self.mjx_model = mjx.put_model(mj_model, impl="jax")
    self._data = mjx.make_data(self.mjx_model, impl="jax")
    rgba = np.array(mj_model.geom_rgba, np.float32)
    has_mat = mj_model.geom_matid >= 0
    rgba[has_mat] = mj_model.mat_rgba[mj_model.geom_matid[has_mat]]
    self.geom_rgb = jnp.asarray(rgba[:, :3])
    self.geom_type = jnp.asarray(mj_model.geom_type, jnp.int32)
    self.geom_size = jnp.asarray(mj_model.geom_size, jnp.float32)
    directional = np.nonzero(mj_model.light_type == mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)[0]
    if directional.size:
      light = directional[0]
      d = np.array(mj_model.light_dir[light], np.float32)
      self.light_dir = jnp.asarray(d / np.linalg.norm(d))
      self.diffuse = float(mj_model.light_diffuse[light].mean())
    else:  # no directional light: shade from above
      self.light_dir = jnp.asarray([0.0, 0.0, -1.0])
      self.diffuse = 0.6
    self.ambient = float(np.mean(mj_model.vis.headlight.ambient))
    self.background = jnp.asarray(cfg.background, jnp.float32)
    names = [mj_model.geom(i).name for i in range(mj_model.ngeom)]
    unknown = [n for n in cfg.hidden if not n or n not in names]  # '' would pick any unnamed geom
    if unknown:
      raise KpnerfError(
        f"cannot hide unknown geom(s) {', '.join(map(repr, unknown))}; this scene's geoms: "
        f"{', '.join(n for n in names if n)}"
      )
    self.hidden = np.array(sorted(names.index(n) for n in set(cfg.hidden)), np.int32)

  def cast(
    self, poses: GeomPoses, origin: jax.Array, direction: jax.Array
  ) -> tuple[jax.Array, jax.Array]:
    """(distance, geom id) of the first hit along a unit ray; (-1, -1) for none."""
    xpos = poses.xpos
    if self.hidden.size:  # far below the scene: no ray from above reaches them
      xpos = xpos.at[self.hidden].set(jnp.asarray(HIDDEN_AT, xpos.dtype))
    data = self._data.replace(geom_xpos=xpos, geom_xmat=poses.xmat)
    return mjx.ray(self.mjx_model, data, origin, direction)

  def normal(self, poses: GeomPoses, geom: jax.Array, point: jax.Array) -> jax.Array:
    """World-frame outward unit normal of `geom` at surface `point`."""
    g = jnp.maximum(geom, 0)
    rot, size = poses.xmat[g], self.geom_size[g]
    p = rot.T @ (point - poses.xpos[g])
    plane = jnp.array([0.0, 0.0, 1.0])
    sphere = p
    capsule = p - jnp.array([0.0, 0.0, 1.0]) * jnp.clip(p[2], -size[1], size[1])
    face = jnp.argmax(jnp.abs(p) / jnp.maximum(size, 1e-9))
    box = jax.nn.one_hot(face, 3) * jnp.sign(p[face])
    t = self.geom_type[g]
    n = jnp.where(
      t == int(mujoco.mjtGeom.mjGEOM_PLANE),
      plane,
      jnp.where(
        t == int(mujoco.mjtGeom.mjGEOM_BOX),
        box,
        jnp.where(t == int(mujoco.mjtGeom.mjGEOM_CAPSULE), capsule, sphere),
      ),
    )
    n = rot @ n
    return n / jnp.maximum(jnp.linalg.norm(n), 1e-9)

  def shade_ray(
    self, poses: GeomPoses, origin: jax.Array, direction: jax.Array, forward: jax.Array
  ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(rgb (3,), depth (), geom id ()) of one camera ray; `forward` is the viewing axis."""
    dist, geom = self.cast(poses, origin, direction)
    hit = geom >= 0
    point = origin + dist * direction
    n = self.normal(poses, geom, point)
    n = jnp.where(jnp.dot(n, direction) > 0, -n, n)  # face the camera
    to_light = -self.light_dir
    lambert = jnp.maximum(jnp.dot(n, to_light), 0.0)
    if self.cfg.shadows:
      shadow_dist, _ = self.cast(poses, point + 1e-4 * n, to_light)
      lambert = jnp.where(shadow_dist >= 0, 0.0, lambert)
    colour = self.geom_rgb[jnp.maximum(geom, 0)] * (self.ambient + self.diffuse * lambert)
    rgb = jnp.where(hit, jnp.clip(colour, 0.0, 1.0), self.background)
    depth = jnp.where(hit, dist * jnp.dot(direction, forward), jnp.inf)
    return rgb, depth, jnp.where(hit, geom, -1).astype(jnp.int32)

  def render(self, poses: GeomPoses, camera: Camera, width: int, height: int) -> Image:
    """One image of the scene at `poses` seen by `camera` (unbatched; vmap outside)."""
    origins, dirs = pixel_rays(camera, width, height)
    forward = -camera.xmat[:, 2]
    flat = lambda a: a.reshape(-1, 3)
    rgb, depth, seg = jax.vmap(self.shade_ray, in_axes=(None, 0, 0, None))(
      poses, flat(origins), flat(dirs), forward
    )
    return Image(
      rgb=rgb.reshape(height, width, 3),
      depth=depth.reshape(height, width),
      seg=seg.reshape(height, width),
    )


def to_uint8(rgb: jax.Array) -> jax.Array:
  """[0, 1] floats -> uint8 pixels (round to nearest)."""
  return jnp.round(jnp.clip(rgb, 0.0, 1.0) * 255.0).astype(jnp.uint8)
