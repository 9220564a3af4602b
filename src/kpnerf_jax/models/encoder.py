"""Image encoders: the keypoint encoder F_enc (paper Section II-B) and the global CNN encoder.

F_enc: a fully convolutional backbone gives k heatmap logits and k depth maps; a spatial
softmax turns each logit map into a probability heatmap H_i; the keypoint's image position is
the expectation of pixel coordinates under H_i and its depth the expectation of the depth map
D_i under H_i; unprojection through the fixed camera gives k 3-D keypoints in world frame.
"""

from __future__ import annotations

from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from kpnerf_jax.envs.camera import ray_plane_depth, unproject


def spatial_softmax(
  logits: jax.Array, temperature: float | jax.Array = 1.0
) -> tuple[jax.Array, jax.Array]:
  """Heatmaps and their expected pixel positions.

  logits (..., h, w, k) -> heatmaps (..., h, w, k) summing to 1 over (h, w), and uv (..., k, 2)
  in the pixel coordinates of the map (u right, v down, centre of pixel (0, 0) at (0.5, 0.5)).
  """
  *batch, h, w, k = logits.shape
  flat = logits.reshape(*batch, h * w, k) / temperature
  heat = jax.nn.softmax(flat, axis=-2).reshape(*batch, h, w, k)
  u = jnp.arange(w) + 0.5
  v = jnp.arange(h) + 0.5
  eu = jnp.einsum("...hwk,w->...k", heat, u)
  ev = jnp.einsum("...hwk,h->...k", heat, v)
  return heat, jnp.stack([eu, ev], axis=-1)


def heatmap_variance(heat: jax.Array) -> jax.Array:
  """Var u + Var v of each heatmap, u and v in units of the map's width and height: heatmaps
  (..., h, w, k) -> (..., k). Centred sums, so a sharp peak gives 0, not float32 round-off."""
  h, w = heat.shape[-3], heat.shape[-2]
  u = (jnp.arange(w) + 0.5) / w
  v = (jnp.arange(h) + 0.5) / h

  def var(p, x):  # p: a marginal (..., n, k) over coordinates x (n,)
    mean = jnp.einsum("...ik,i->...k", p, x)
    return jnp.sum(p * (x[:, None] - mean[..., None, :]) ** 2, axis=-2)

  return var(heat.sum(-3), u) + var(heat.sum(-2), v)


def heatmap_spread(heat: jax.Array) -> jax.Array:
  """How far each heatmap's mass lies from its expected position: sqrt(heatmap_variance),
  (..., h, w, k) -> (..., k). A delta gives 0, a uniform w x w map sqrt((1 - 1/w^2) / 6) (0.408
  for large maps); a keypoint whose mass is split between two places sits between them with a
  large spread."""
  return jnp.sqrt(heatmap_variance(heat) + 1e-12)


class Backbone(nn.Module):
  """Conv-ReLU stack; `strides` set the output resolution; `dtype` the convolutions' (float32
  parameters either way)."""

  features: Sequence[int] = (32, 32, 64, 64)
  strides: Sequence[int] = (1, 2, 1, 1)
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, image: jax.Array) -> jax.Array:
    x = image
    for f, s in zip(self.features, self.strides):
      x = nn.relu(nn.Conv(f, (3, 3), strides=(s, s), padding="SAME", dtype=self.dtype)(x))
    return x


class KeypointEncoder(nn.Module):
  """image (H, W, 3) in [0, 1] -> dict(keypoints (k, 3) world, uv (k, 2) pixels, depth (k,),
  heatmaps (h, w, k), spread (k,): `heatmap_spread`). Batch with vmap or leading axes."""

  num_keypoints: int = 6
  features: Sequence[int] = (32, 32, 64, 64)
  strides: Sequence[int] = (1, 2, 1, 1)
  temperature: float = 1.0
  depth_center: float = 0.7  # metres: the fixed camera's distance to the workspace centre
  depth_scale: float = 0.2  # metres per unit of the depth head (linear, unbounded)
  depth_coords: bool = False  # the depth head sees each map pixel's coordinates (FieldConfig)
  # Planar keypoints (FieldConfig.keypoint_plane): no depth head; keypoint i lies where its
  # pixel's ray meets the horizontal plane z = plane_height + depth_scale * a_i, a_i a learned
  # scalar per keypoint (0 at init), the same in every frame.
  keypoint_plane: bool = False
  plane_height: float = 0.0
  dtype: Any = jnp.float32  # the backbone's convolutions; the heads and the softmax stay float32

  @nn.compact
  def __call__(self, image: jax.Array, K: jax.Array, c2w: jax.Array) -> dict[str, jax.Array]:
    H, W = image.shape[-3], image.shape[-2]
    feat = Backbone(self.features, self.strides, self.dtype)(image * 2.0 - 1.0)
    feat = feat.astype(jnp.float32)
    logits = nn.Conv(self.num_keypoints, (1, 1), name="heat")(feat)
    h, w = logits.shape[-3], logits.shape[-2]
    heat, uv_map = spatial_softmax(logits, self.temperature)
    uv = uv_map * jnp.array([W / w, H / h])  # map pixels -> image pixels
    if self.keypoint_plane:
      offset = self.param("plane_offset", nn.initializers.zeros, (self.num_keypoints,))
      depth = ray_plane_depth(uv, self.plane_height + self.depth_scale * offset, K, c2w)
    else:
      depth_in = feat
      if self.depth_coords:  # CoordConv: (u, v) in [-1, 1] beside the features, one hidden layer
        v, u = jnp.meshgrid(jnp.linspace(-1.0, 1.0, h), jnp.linspace(-1.0, 1.0, w), indexing="ij")
        coords = jnp.broadcast_to(jnp.stack([u, v], axis=-1), feat.shape[:-1] + (2,))
        depth_in = nn.relu(
          nn.Conv(32, (1, 1), name="depth_hidden")(jnp.concatenate([feat, coords], -1))
        )
      depth_map = nn.Conv(
        self.num_keypoints, (1, 1), name="depth", kernel_init=nn.initializers.zeros
      )(depth_in)
      depth = self.depth_center + self.depth_scale * jnp.einsum(
        "...hwk,...hwk->...k", heat, depth_map
      )
    keypoints = unproject(uv, depth, K, c2w)
    return {
      "keypoints": keypoints,
      "uv": uv,
      "depth": depth,
      "heatmaps": heat,
      "spread": heatmap_spread(heat),
    }


class GlobalEncoder(nn.Module):
  """image (H, W, 3) -> embedding (dim,): the NeRF baselines' CNN encoder (the same conv stack,
  one more strided conv, flattened, and a linear layer; flattening keeps where things are)."""

  dim: int = 128
  features: Sequence[int] = (32, 32, 64, 64)
  strides: Sequence[int] = (1, 2, 1, 1)
  dtype: Any = jnp.float32  # the convolutions'; the linear layer stays float32

  @nn.compact
  def __call__(
    self, image: jax.Array, K: jax.Array | None = None, c2w: jax.Array | None = None
  ) -> dict[str, jax.Array]:
    feat = Backbone(self.features, self.strides, self.dtype)(image * 2.0 - 1.0)
    feat = nn.relu(nn.Conv(self.features[-1], (3, 3), strides=(2, 2), dtype=self.dtype)(feat))
    flat = feat.reshape(feat.shape[:-3] + (-1,)).astype(jnp.float32)
    return {"embedding": nn.Dense(self.dim)(flat)}
