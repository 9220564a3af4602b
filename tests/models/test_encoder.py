"""The keypoint encoder (models/encoder.py): spatial softmax, spread, unprojection, bf16."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpnerf_jax.envs.camera import project
from kpnerf_jax.models.encoder import KeypointEncoder, heatmap_spread, spatial_softmax

from _helpers import _camera


@pytest.mark.parametrize("row,col", [(0, 0), (5, 11), (15, 3), (7, 7)])
def test_spatial_softmax_of_a_delta_returns_its_location(row, col):
  logits = jnp.full((16, 16, 2), -1e4).at[row, col, 0].set(0.0).at[3, 9, 1].set(0.0)
  heat, uv = spatial_softmax(logits)
  np.testing.assert_allclose(np.asarray(uv[0]), [col + 0.5, row + 0.5], atol=1e-4)
  np.testing.assert_allclose(np.asarray(uv[1]), [9.5, 3.5], atol=1e-4)
  np.testing.assert_allclose(np.asarray(heat.sum(axis=(0, 1))), 1.0, atol=1e-5)


def test_heatmap_spread_against_numpy_and_known_maps():
  """sqrt(Var u + Var v) in map units: a numpy re-derivation on random heatmaps; a delta gives 0,
  a uniform 16 x 16 map sqrt((1 - 1/256) / 6), two equal peaks half a map apart 0.25; the
  gradient is finite at a delta."""
  logits = jax.random.normal(jax.random.PRNGKey(0), (3, 12, 16, 4)) * 3
  heat, _ = spatial_softmax(logits)
  h = np.asarray(heat, np.float64)
  u = (np.arange(16) + 0.5) / 16
  v = (np.arange(12) + 0.5) / 12
  U, V = np.meshgrid(u, v)  # (12, 16)
  mu = np.einsum("nhwk,hw->nk", h, U)
  mv = np.einsum("nhwk,hw->nk", h, V)
  ref = np.sqrt(
    np.einsum(
      "nhwk,nkhw->nk",
      h,
      (U[None, None] - mu[..., None, None]) ** 2 + (V[None, None] - mv[..., None, None]) ** 2,
    )
  )
  np.testing.assert_allclose(np.asarray(heatmap_spread(heat)), ref, rtol=1e-4)
  known = np.zeros((16, 16, 3), np.float32)
  known[5, 9, 0] = 1.0
  known[:, :, 1] = 1.0 / 256
  known[8, 2, 2] = known[8, 10, 2] = 0.5
  np.testing.assert_allclose(
    np.asarray(heatmap_spread(jnp.asarray(known))),
    [0.0, np.sqrt((1 - 1 / 256) / 6), 0.25],
    atol=2e-5,
  )
  delta = jnp.full((16, 16, 1), -1e4).at[4, 4, 0].set(0.0)
  g = jax.grad(lambda l: jnp.sum(heatmap_spread(spatial_softmax(l)[0]) ** 2))(delta)
  assert np.all(np.isfinite(np.asarray(g)))


def test_keypoints_project_back_to_their_pixels_and_depths():
  K, c2w = _camera()
  enc = KeypointEncoder(num_keypoints=6, features=(8, 8), strides=(1, 2))
  image = jax.random.uniform(jax.random.PRNGKey(0), (32, 32, 3))
  params = enc.init(jax.random.PRNGKey(1), image, K, c2w)
  out = enc.apply(params, image, K, c2w)
  assert (
    out["keypoints"].shape == (6, 3) and out["uv"].shape == (6, 2) and out["spread"].shape == (6,)
  )
  uv, depth = project(out["keypoints"], K, c2w)
  np.testing.assert_allclose(np.asarray(uv), np.asarray(out["uv"]), atol=1e-3)
  np.testing.assert_allclose(np.asarray(depth), np.asarray(out["depth"]), atol=1e-5)
  assert np.all((np.asarray(out["uv"]) >= 0) & (np.asarray(out["uv"]) <= 32))


def test_bf16_encoder_keypoints_within_a_pixel_of_float32():
  """`encoder_bf16` (set by --bf16): the backbone's convolutions in bfloat16, the heads and the
  spatial softmax in float32. Same parameters, same image: keypoints within 0.05 px and 1 mm of
  depth of the float32 encoder's (the stated tolerance), and different (the flag acts)."""
  K, c2w = _camera(32)
  image = jax.random.uniform(jax.random.PRNGKey(0), (32, 32, 3))
  enc32 = KeypointEncoder(num_keypoints=6, features=(16, 16, 32), strides=(1, 2, 1))
  enc16 = enc32.clone(dtype=jnp.bfloat16)
  params = enc32.init(jax.random.PRNGKey(1), image, K, c2w)
  # A depth head that is not zero (its initial value), so depth differences can show.
  params = jax.tree_util.tree_map_with_path(
    lambda path, p: p + 0.05 if "depth" in jax.tree_util.keystr(path) else p, params
  )
  a, b = enc32.apply(params, image, K, c2w), enc16.apply(params, image, K, c2w)
  du = np.abs(np.asarray(a["uv"]) - np.asarray(b["uv"])).max()
  dz = np.abs(np.asarray(a["depth"]) - np.asarray(b["depth"])).max()
  assert 0 < du < 0.05 and dz < 1e-3, (du, dz)
  assert b["keypoints"].dtype == jnp.float32


def test_depth_coords_let_the_depth_map_depend_on_where_a_pixel_is():
  """Without `depth_coords` the depth head is translation-equivariant: on a plain image its depth
  map is one value at every interior pixel (a block has one depth wherever it stands). With it
  (the head's last layer made nonzero, as training would) the map varies across the image, and
  the keypoints still project back onto their pixels and depths."""
  K, c2w = _camera(32)
  image = jnp.full((32, 32, 3), 0.4)
  for coords in (False, True):
    enc = KeypointEncoder(num_keypoints=2, features=(8, 8), strides=(1, 2), depth_coords=coords)
    params = enc.init(jax.random.PRNGKey(1), image, K, c2w)
    params = jax.tree_util.tree_map_with_path(
      lambda path, p: p + 0.05 if "'depth'" in jax.tree_util.keystr(path) else p, params
    )
    out, inter = enc.apply(
      params, image, K, c2w, capture_intermediates=lambda m, _: m.name == "depth"
    )
    dmap = np.asarray(inter["intermediates"]["depth"]["__call__"][0])[2:-2, 2:-2]  # interior
    if coords:
      assert np.ptp(dmap[:, :, 0]) > 1e-2
      uv, depth = project(out["keypoints"], K, c2w)
      np.testing.assert_allclose(np.asarray(uv), np.asarray(out["uv"]), atol=1e-3)
      np.testing.assert_allclose(np.asarray(depth), np.asarray(out["depth"]), atol=1e-5)
    else:
      assert np.ptp(dmap[:, :, 0]) < 1e-6 and np.abs(dmap).max() > 1e-3


def test_keypoint_plane_puts_each_keypoint_on_its_plane_through_its_pixel():
  """With `keypoint_plane` the encoder has no depth head; keypoint i projects back onto its
  pixel and lies at the height plane_height + depth_scale * plane_offset_i in every image; the
  rendering's gradient reaches the offsets (finite, nonzero), so the heights are learned."""
  K, c2w = _camera(32)
  images = jax.random.uniform(jax.random.PRNGKey(2), (3, 32, 32, 3))
  enc = KeypointEncoder(
    num_keypoints=3, features=(8, 8), strides=(1, 2), keypoint_plane=True, plane_height=0.02
  )
  params = enc.init(jax.random.PRNGKey(1), images[0], K, c2w)
  assert "depth" not in params["params"] and params["params"]["plane_offset"].shape == (3,)
  params = {"params": {**params["params"], "plane_offset": jnp.array([0.0, 0.1, -0.05])}}
  out = jax.vmap(lambda im: enc.apply(params, im, K, c2w))(images)
  np.testing.assert_allclose(
    np.asarray(out["keypoints"][..., 2]),
    np.broadcast_to([0.02, 0.02 + 0.2 * 0.1, 0.02 - 0.2 * 0.05], (3, 3)),
    atol=1e-5,
  )
  uv, depth = project(out["keypoints"], K, c2w)
  np.testing.assert_allclose(np.asarray(uv), np.asarray(out["uv"]), atol=1e-3)
  np.testing.assert_allclose(np.asarray(depth), np.asarray(out["depth"]), rtol=1e-5)
  g = jax.grad(lambda p: jnp.sum(enc.apply(p, images[0], K, c2w)["keypoints"] ** 2))(params)
  go = np.asarray(g["params"]["plane_offset"])
  assert np.all(np.isfinite(go)) and np.all(np.abs(go) > 1e-6), go
