"""Cameras in MuJoCo's convention, and their intrinsics and camera-to-world matrices.

MuJoCo (like OpenGL and the original NeRF code) looks along the camera frame's -z axis, with +x
to the right of the image and +y up. A camera is its world position `pos` (3,), the rotation
`xmat` (3, 3) whose columns are the camera's x, y, z axes in world coordinates (MuJoCo's
`cam_xmat`), and its vertical field of view `fovy` in degrees. Pixel (row v, column u) has its
centre at (u + 0.5, v + 0.5); row 0 is the top of the image, as `mujoco.Renderer` returns it.

The functions take `xp` (numpy or jax.numpy), so the same math serves host code and jitted code.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from kpnerf_jax.config import CameraConfig


@struct.dataclass
class Camera:
  """A pinhole camera. Leaves may carry leading batch axes (for vmap)."""

  pos: jax.Array  # (3,) world position
  xmat: jax.Array  # (3, 3) columns: camera x (right), y (up), z (backwards) in world frame
  fovy: jax.Array  # () vertical field of view, degrees


def _matmul(a: Any, b: Any, xp: Any) -> Any:
  """a @ b, at full float32 precision under jax.numpy (not TensorFloat32; see
  `kpnerf_jax._util.full_precision`)."""
  return xp.matmul(a, b, precision="highest") if xp is jnp else a @ b


def focal(fovy_deg: Any, height: int, xp: Any = jnp) -> Any:
  """Focal length in pixels of a camera with vertical field of view `fovy_deg`."""
  return 0.5 * height / xp.tan(xp.deg2rad(fovy_deg) / 2.0)


def intrinsics(fovy_deg: Any, width: int, height: int, xp: Any = jnp) -> Any:
  """The 3x3 matrix K (OpenCV layout, principal point at the image centre).

  K maps camera coordinates with +z forward and +y down to pixels; `project` and `unproject`
  handle the flip from MuJoCo's frame.
  """
  f = focal(fovy_deg, height, xp)
  zero = xp.zeros_like(f)
  one = xp.ones_like(f)
  return xp.stack(
    [
      xp.stack([f, zero, zero + width / 2.0]),
      xp.stack([zero, f, zero + height / 2.0]),
      xp.stack([zero, zero, one]),
    ]
  )


def camera_to_world(cam: Camera, xp: Any = jnp) -> Any:
  """The 4x4 camera-to-world matrix [xmat | pos] in MuJoCo/OpenGL camera axes."""
  top = xp.concatenate([cam.xmat, cam.pos[:, None]], axis=1)
  return xp.concatenate([top, xp.array([[0.0, 0.0, 0.0, 1.0]], dtype=top.dtype)], axis=0)


def camera_matrices(cam: Camera, width: int, height: int, xp: Any = jnp) -> tuple[Any, Any]:
  """(K, c2w): the intrinsics and camera-to-world matrix that the radiance field uses."""
  return intrinsics(cam.fovy, width, height, xp), camera_to_world(cam, xp)


def look_at(pos: Any, target: Any, up: Any = (0.0, 0.0, 1.0), xp: Any = jnp) -> Any:
  """The `xmat` of a camera at `pos` looking at `target`, with world `up` above the image."""
  pos, target, up = xp.asarray(pos), xp.asarray(target), xp.asarray(up, dtype=pos.dtype)
  z = pos - target
  z = z / xp.linalg.norm(z)
  x = xp.cross(up, z)
  x = x / xp.linalg.norm(x)
  y = xp.cross(z, x)
  return xp.stack([x, y, z], axis=1)


def sample_moving_pose(key: jax.Array, cfg: CameraConfig) -> Camera:
  """A random camera on a spherical cap around `cfg.center`, looking at it."""
  k_az, k_el, k_r = jax.random.split(key, 3)
  az = jnp.deg2rad(
    jax.random.uniform(k_az, (), minval=cfg.azimuth_deg[0], maxval=cfg.azimuth_deg[1])
  )
  el = jnp.deg2rad(
    jax.random.uniform(k_el, (), minval=cfg.elevation_deg[0], maxval=cfg.elevation_deg[1])
  )
  r = jax.random.uniform(k_r, (), minval=cfg.radius[0], maxval=cfg.radius[1])
  center = jnp.asarray(cfg.center)
  pos = center + r * jnp.stack([jnp.cos(el) * jnp.cos(az), jnp.cos(el) * jnp.sin(az), jnp.sin(el)])
  return Camera(pos=pos, xmat=look_at(pos, center), fovy=jnp.asarray(cfg.fovy_deg, jnp.float32))


def pixel_rays(cam: Camera, width: int, height: int, xp: Any = jnp) -> tuple[Any, Any]:
  """Ray origins and unit directions through every pixel centre, each (height, width, 3)."""
  f = focal(cam.fovy, height, xp)
  u = (xp.arange(width) + 0.5 - width / 2.0) / f
  v = -(xp.arange(height) + 0.5 - height / 2.0) / f
  uu, vv = xp.meshgrid(u, v)  # (H, W): x right, y up
  local = xp.stack([uu, vv, -xp.ones_like(uu)], axis=-1)
  dirs = _matmul(local, cam.xmat.T, xp)
  dirs = dirs / xp.linalg.norm(dirs, axis=-1, keepdims=True)
  origins = xp.broadcast_to(cam.pos, dirs.shape)
  return origins, dirs


def project(points: Any, K: Any, c2w: Any, xp: Any = jnp) -> tuple[Any, Any]:
  """World points (..., 3) -> pixel coordinates (..., 2) (u right, v down) and depth (...,).

  Depth is along the viewing axis (MuJoCo's depth image), positive in front of the camera.
  """
  rot, pos = c2w[:3, :3], c2w[:3, 3]
  local = _matmul(points - pos, rot, xp)  # world -> camera frame (x right, y up, -z forward)
  depth = -local[..., 2]
  uv = xp.stack(
    [K[0, 0] * local[..., 0] / depth + K[0, 2], -K[1, 1] * local[..., 1] / depth + K[1, 2]], axis=-1
  )
  return uv, depth


def _pixel_ray(uv: Any, K: Any, xp: Any) -> Any:
  """The camera-frame ray (..., 3) through pixels uv (..., 2), at unit viewing-axis depth."""
  x = (uv[..., 0] - K[0, 2]) / K[0, 0]
  y = -(uv[..., 1] - K[1, 2]) / K[1, 1]
  return xp.stack([x, y, -xp.ones_like(x)], axis=-1)


def unproject(uv: Any, depth: Any, K: Any, c2w: Any, xp: Any = jnp) -> Any:
  """Pixel coordinates (..., 2) at viewing-axis depth (...,) -> world points (..., 3)."""
  local = _pixel_ray(uv, K, xp) * depth[..., None]
  return _matmul(local, c2w[:3, :3].T, xp) + c2w[:3, 3]


def ray_plane_depth(uv: Any, height: Any, K: Any, c2w: Any, xp: Any = jnp) -> Any:
  """The viewing-axis depth (...,) at which the ray through pixel uv (..., 2) meets the horizontal
  plane z = height (world metres, broadcast against uv's batch): `unproject(uv, depth)` then lies
  on that plane. Rays that never reach it (parallel to it, or the plane behind the camera) get
  the depth of a ray 1e-3 below horizontal, clipped to [1e-3, 1e3]: finite, so gradients stay so.
  """
  dz = _matmul(_pixel_ray(uv, K, xp), c2w[:3, :3].T, xp)[..., 2]  # world z per unit depth
  drop = height - c2w[2, 3]  # the plane's height below the camera, negative when below
  # a ray that falls (dz < 0) meets a plane below the camera at drop / dz > 0
  dz = xp.where(drop < 0, xp.minimum(dz, -1e-3), xp.maximum(dz, 1e-3))
  return xp.clip(drop / dz, 1e-3, 1e3)


def named_camera(mj_model: Any, mj_data: Any, name: str) -> Camera:
  """The camera `name` of a MuJoCo model, posed as in `mj_data` (after mj_forward)."""
  import mujoco

  cam_id = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, name)
  if cam_id < 0:
    raise KeyError(f"no camera named {name!r}")
  return Camera(
    pos=np.asarray(mj_data.cam_xpos[cam_id], np.float32),
    xmat=np.asarray(mj_data.cam_xmat[cam_id], np.float32).reshape(3, 3),
    fovy=np.float32(mj_model.cam_fovy[cam_id]),
  )
