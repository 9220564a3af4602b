"""The camera math (envs/camera.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpnerf_jax import camera_matrices, sample_moving_pose
from kpnerf_jax.config import CameraConfig
from kpnerf_jax.envs import camera as cam_lib


@pytest.mark.parametrize("xp", [np, jnp], ids=["numpy", "jax"])
def test_project_unproject_are_inverses(xp):
  rng = np.random.default_rng(0)
  pos = np.array([0.3, -0.5, 0.4])
  cam = cam_lib.Camera(
    pos=xp.asarray(pos),
    xmat=cam_lib.look_at(xp.asarray(pos), xp.asarray([0.0, 0.0, 0.05]), xp=xp),
    fovy=xp.asarray(45.0),
  )
  K, c2w = camera_matrices(cam, 64, 48, xp=xp)
  uv = xp.asarray(rng.uniform(0, 64, (100, 2)))
  depth = xp.asarray(rng.uniform(0.2, 2.0, 100))
  pts = cam_lib.unproject(uv, depth, K, c2w, xp=xp)
  uv2, depth2 = cam_lib.project(pts, K, c2w, xp=xp)
  np.testing.assert_allclose(np.asarray(uv2), np.asarray(uv), atol=1e-3)
  np.testing.assert_allclose(np.asarray(depth2), np.asarray(depth), atol=1e-5)
  R = np.asarray(c2w[:3, :3])
  np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-6)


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
