"""Radiance fields conditioned on the scene: one trunk, four input encodings (Section II-B).

- `kpnerf`:         x, d and the local encoding {x - kp_i} (eq. 6), each positionally encoded;
- `kpnerf_nolocal`: x, d and the keypoints themselves (eq. 7);
- `nerf`:           x, d and a 128-d global embedding of the fixed image;
- `nerf_lowdim`:    the same with an 18-d embedding (as many numbers as 6 keypoints).

Points and keypoints come in normalised scene coordinates (the scene box mapped to [-1, 1]^3).
The trunk (width x depth, a skip connection half-way) gives density and a feature; a small head
takes the feature and the encoded view direction to colour.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from kpnerf_jax.config import MODELS  # noqa: F401  (the names this module builds inputs for)
from kpnerf_jax.render.rays import positional_encoding


# The fields whose input holds the local encoding {x - kp_i} of eq. (6): KP-NeRF, and KP-NeRF
# whose points are the learned keypoints and the robot's known points.
LOCAL_MODELS = ("kpnerf", "kpnerf_robot")


def field_inputs(
  kind: str,
  x: jax.Array,
  cond: jax.Array,
  pos_freqs: int,
  kp_freqs: int,
  use_position: bool = True,
  locality: float = 0.0,
) -> jax.Array:
  """The trunk's input for points x (P, 3) and the scene's condition.

  cond: keypoints (k, 3) for kpnerf and kpnerf_nolocal (for kpnerf_robot the learned keypoints
  and the robot's points, (k + m, 3)), an embedding (E,) for the nerfs. `use_position=False` drops
  x itself from the local-encoding fields' input. `locality` > 0 scales keypoint i's part of the
  local encoding by exp(-|x - kp_i|^2 / (2 locality^2)) (scene units), so a keypoint speaks only
  for points near it.
  """
  local_kind = kind in LOCAL_MODELS
  parts = [positional_encoding(x, pos_freqs)] if (use_position or not local_kind) else []
  if local_kind:
    local = x[:, None, :] - cond[None, :, :]  # (P, k, 3): eq. (6)
    # Offsets span [-2, 2]; halved, the lowest frequency (period 2) does not alias d with d +- 2.
    enc = positional_encoding(0.5 * local, kp_freqs)  # (P, k, D)
    if locality > 0:
      enc = enc * jnp.exp(-jnp.sum(local**2, axis=-1) / (2 * locality**2))[..., None]
    parts.append(enc.reshape(x.shape[0], -1))
  elif kind == "kpnerf_nolocal":
    enc = positional_encoding(cond, kp_freqs).reshape(-1)  # eq. (7)
    parts.append(jnp.broadcast_to(enc, (x.shape[0], enc.shape[0])))
  elif kind in ("nerf", "nerf_lowdim"):
    parts.append(jnp.broadcast_to(cond, (x.shape[0], cond.shape[0])))
  else:
    raise ValueError(f"unknown field {kind!r}")
  return jnp.concatenate(parts, axis=-1)


class Field(nn.Module):
  """(x (P, 3), d (P, 3), cond) -> (sigma (P,), rgb (P, 3))."""

  kind: str = "kpnerf"
  width: int = 128
  depth: int = 4
  pos_freqs: int = 6
  kp_freqs: int = 4
  view_freqs: int = 2
  use_position: bool = True
  locality: float = 0.0  # scene units; see field_inputs
  dtype: Any = jnp.float32  # matmul dtype; bfloat16 halves the trunk's cost on a GPU

  @nn.compact
  def __call__(self, x: jax.Array, d: jax.Array, cond: jax.Array) -> tuple[jax.Array, jax.Array]:
    inp = field_inputs(
      self.kind, x, cond, self.pos_freqs, self.kp_freqs, self.use_position, self.locality
    )
    dense = lambda n, name: nn.Dense(n, dtype=self.dtype, param_dtype=jnp.float32, name=name)
    h = inp
    for i in range(self.depth):
      if i == self.depth // 2 and i > 0:
        h = jnp.concatenate([h, inp.astype(h.dtype)], axis=-1)
      h = nn.relu(dense(self.width, f"trunk_{i}")(h))
    sigma = jax.nn.softplus(dense(1, "sigma")(h)[..., 0].astype(jnp.float32) - 1.0)
    feat = dense(self.width, "feature")(h)
    view = positional_encoding(d, self.view_freqs).astype(feat.dtype)
    c = nn.relu(dense(self.width // 2, "view")(jnp.concatenate([feat, view], axis=-1)))
    rgb = jax.nn.sigmoid(dense(3, "rgb")(c).astype(jnp.float32))
    return sigma, rgb

  def trunk_flops(self, num_keypoints: int, embed_dim: int) -> int:
    """Multiply-adds x 2 of one point through the network (for benchmark reports);
    `num_keypoints`: the points of the condition (k, or k + m for kpnerf_robot)."""
    kp_in = num_keypoints * 3 * (2 * self.kp_freqs + 1)
    pos_in = 3 * (2 * self.pos_freqs + 1)
    if self.kind in LOCAL_MODELS:
      d_in = (pos_in if self.use_position else 0) + kp_in
    elif self.kind == "kpnerf_nolocal":
      d_in = pos_in + kp_in
    else:
      d_in = pos_in + embed_dim
    flops, n_in = 0, d_in
    for i in range(self.depth):
      if i == self.depth // 2 and i > 0:
        n_in += d_in
      flops += n_in * self.width
      n_in = self.width
    flops += self.width * 1 + self.width * self.width
    flops += (self.width + 3 * (2 * self.view_freqs + 1)) * (self.width // 2) + (
      self.width // 2
    ) * 3
    return 2 * flops
