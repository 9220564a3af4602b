"""The camera math (envs/camera.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpnerf_jax import camera_matrices, sample_moving_pose
from kpnerf_jax.config import CameraConfig
from kpnerf_jax.envs import camera as cam_lib


def _matrices(xp, pos, target=(0.0, 0.0, 0.05)):
  """K and c2w of a 45-degree camera at `pos` looking at `target`, 64 x 48 pixels."""
  cam = cam_lib.Camera(
    pos=xp.asarray(pos),
    xmat=cam_lib.look_at(xp.asarray(pos), xp.asarray(target), xp=xp),
    fovy=xp.asarray(45.0),
  )
  return camera_matrices(cam, 64, 48, xp=xp)


@pytest.mark.parametrize("xp", [np, jnp], ids=["numpy", "jax"])
def test_project_unproject_are_inverses(xp):
  rng = np.random.default_rng(0)
  K, c2w = _matrices(xp, [0.3, -0.5, 0.4])
  uv = xp.asarray(rng.uniform(0, 64, (100, 2)))
  depth = xp.asarray(rng.uniform(0.2, 2.0, 100))
  pts = cam_lib.unproject(uv, depth, K, c2w, xp=xp)
  uv2, depth2 = cam_lib.project(pts, K, c2w, xp=xp)
  np.testing.assert_allclose(np.asarray(uv2), np.asarray(uv), atol=1e-3)
  np.testing.assert_allclose(np.asarray(depth2), np.asarray(depth), atol=1e-5)
  R = np.asarray(c2w[:3, :3])
  np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-6)


@pytest.mark.parametrize("xp", [np, jnp], ids=["numpy", "jax"])
def test_ray_plane_depth_puts_the_pixel_on_the_plane(xp):
  """At `ray_plane_depth`, a pixel's point is on the plane z = height and on its pixel's ray (a
  direct re-derivation: the camera centre plus t times the world ray, t solved for z in float64);
  a ray that rises away from a plane below the camera, or one parallel to it, gets a finite,
  clipped depth instead of a negative or infinite one."""
  rng = np.random.default_rng(1)
  pos = [0.2, -0.6, 0.5]
  K, c2w = _matrices(xp, pos)
  uv = rng.uniform(0, [64, 48], (50, 2))
  height = rng.uniform(-0.02, 0.2, 50)
  depth = cam_lib.ray_plane_depth(xp.asarray(uv), xp.asarray(height), K, c2w, xp=xp)
  pts = np.asarray(cam_lib.unproject(xp.asarray(uv), depth, K, c2w, xp=xp))
  Kn, c = np.asarray(K, np.float64), np.asarray(c2w, np.float64)
  ray = (
    np.stack(
      [(uv[:, 0] - Kn[0, 2]) / Kn[0, 0], -(uv[:, 1] - Kn[1, 2]) / Kn[1, 1], -np.ones(50)], -1
    )
    @ c[:3, :3].T
  )
  t = (height - c[2, 3]) / ray[:, 2]
  np.testing.assert_allclose(pts, c[:3, 3] + t[:, None] * ray, atol=1e-5)
  np.testing.assert_allclose(pts[:, 2], height, atol=1e-5)
  np.testing.assert_allclose(np.asarray(depth), t, rtol=1e-5)
  # a ray above the horizon (the top of a camera looking level) never meets the table
  K, c2w = _matrices(xp, pos, target=(0.2, 1.0, 0.5))
  far = np.asarray(
    cam_lib.ray_plane_depth(xp.asarray([[32.0, 0.5], [32.0, 24.0]]), 0.0, K, c2w, xp=xp)
  )
  assert np.all(np.isfinite(far)) and np.all(far > 0) and np.all(far <= 1e3), far


def test_pixel_rays_pass_through_pixel_centres():
  pos = jnp.array([0.0, -0.6, 0.5])
  cam = cam_lib.Camera(pos=pos, xmat=cam_lib.look_at(pos, jnp.zeros(3)), fovy=jnp.asarray(40.0))
  W, H = 20, 12
  origins, dirs = cam_lib.pixel_rays(cam, W, H)
  K, c2w = camera_matrices(cam, W, H)
  uv, depth = cam_lib.project(origins + 0.7 * dirs, K, c2w)
  vv, uu = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
  np.testing.assert_allclose(np.asarray(uv[..., 0]), uu, atol=1e-4)
  np.testing.assert_allclose(np.asarray(uv[..., 1]), vv, atol=1e-4)
  assert np.all(np.asarray(depth) > 0)
  np.testing.assert_allclose(np.linalg.norm(np.asarray(dirs), axis=-1), 1.0, atol=1e-6)


def test_moving_poses_lie_on_the_cap_and_look_at_the_centre():
  cfg = CameraConfig()
  cams = jax.vmap(lambda k: sample_moving_pose(k, cfg))(
    jax.random.split(jax.random.PRNGKey(0), 200)
  )
  rel = np.asarray(cams.pos) - np.asarray(cfg.center)
  r = np.linalg.norm(rel, axis=-1)
  assert np.all((r >= cfg.radius[0] - 1e-5) & (r <= cfg.radius[1] + 1e-5))
  el = np.degrees(np.arcsin(rel[:, 2] / r))
  assert np.all((el >= cfg.elevation_deg[0] - 1e-3) & (el <= cfg.elevation_deg[1] + 1e-3))
  forward = -np.asarray(cams.xmat)[:, :, 2]
  np.testing.assert_allclose(forward, -rel / r[:, None], atol=1e-5)
