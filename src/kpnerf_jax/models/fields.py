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
from kpnerf_jax.config import FieldConfig
from kpnerf_jax.render.rays import positional_encoding


# The fields whose input holds the local encoding {x - kp_i} of eq. (6): KP-NeRF, and KP-NeRF
# whose points are the learned keypoints and the robot's known points.
LOCAL_MODELS = ("kpnerf", "kpnerf_robot")

# Rematerialisation of the trunk (`FieldConfig.remat`): what the backward pass keeps of the
# trunk's forward pass, as `jax.checkpoint` policies; the rest it computes again from the trunk's
# inputs. None: no checkpoint, XLA keeps what it likes (the default). The values, the gradients
# and the parameter tree are the same under each.
REMAT_POLICIES = {
  "none": None,
  "trunk": jax.checkpoint_policies.nothing_saveable,  # only the trunk's inputs
  "trunk_dots": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,  # and its matmuls' outputs
}
assert tuple(REMAT_POLICIES) == FieldConfig.REMATS


def field_input_parts(
  kind: str,
  x: jax.Array,
  cond: jax.Array,
  pos_freqs: int,
  kp_freqs: int,
  use_position: bool = True,
  locality: float = 0.0,
) -> tuple[list[jax.Array], list[jax.Array]]:
  """The trunk's input for points x (..., 3) and the scene's condition, in two lists of parts
  whose concatenation (per-point parts first) is the input: the parts that vary with the point,
  each (..., D_i), and those that are the same for every point of the scene, each (E_j,)
  (the nerfs' embedding, kpnerf_nolocal's encoded keypoints), so a layer can multiply them once
  per scene (`PartsDense`).

  cond: keypoints (k, 3) for kpnerf and kpnerf_nolocal (for kpnerf_robot the learned keypoints
  and the robot's points, (k + m, 3)), an embedding (E,) for the nerfs. `use_position=False` drops
  x itself from the local-encoding fields' input. `locality` > 0 scales keypoint i's part of the
  local encoding by exp(-|x - kp_i|^2 / (2 locality^2)) (scene units), so a keypoint speaks only
  for points near it.
  """
  local_kind = kind in LOCAL_MODELS
  points = [positional_encoding(x, pos_freqs)] if (use_position or not local_kind) else []
  if local_kind:
    local = x[..., None, :] - cond  # (..., k, 3): eq. (6)
    # Offsets span [-2, 2]; halved, the lowest frequency (period 2) does not alias d with d +- 2.
    enc = positional_encoding(0.5 * local, kp_freqs)  # (..., k, D)
    if locality > 0:
      enc = enc * jnp.exp(-jnp.sum(local**2, axis=-1) / (2 * locality**2))[..., None]
    return points + [enc.reshape(x.shape[:-1] + (-1,))], []
  if kind == "kpnerf_nolocal":
    return points, [positional_encoding(cond, kp_freqs).reshape(-1)]  # eq. (7)
  if kind in ("nerf", "nerf_lowdim"):
    return points, [cond]
  raise ValueError(f"unknown field {kind!r}")


def field_inputs(
  kind: str,
  x: jax.Array,
  cond: jax.Array,
  pos_freqs: int,
  kp_freqs: int,
  use_position: bool = True,
  locality: float = 0.0,
) -> jax.Array:
  """The trunk's input (..., D) for points x (..., 3): `field_input_parts` concatenated, the
  scene's parts broadcast to every point."""
  points, scene = field_input_parts(kind, x, cond, pos_freqs, kp_freqs, use_position, locality)
  scene = [jnp.broadcast_to(c, x.shape[:-1] + c.shape) for c in scene]
  return jnp.concatenate(points + scene, axis=-1)


class PartsDense(nn.Module):
  """nn.Dense of the concatenation of `parts` along their last axis, without broadcasting the
  parts that hold fewer points: parts (..., D_i) whose leading axes broadcast against each other
  -> (..., features). Consecutive parts of the full leading shape are concatenated and multiplied
  together; a smaller part (a scene's embedding (E,), a ray's view encoding (R, 1, D)) is
  multiplied by its rows of the kernel once, and the sum broadcast. The parameters ('kernel'
  (sum D_i, features), 'bias') and their initialisation are nn.Dense's over the concatenation,
  so checkpoints of either load in the other; the result equals it to rounding."""

  features: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, *parts: jax.Array) -> jax.Array:
    widths = [p.shape[-1] for p in parts]
    kernel = self.param(
      "kernel", nn.initializers.lecun_normal(), (sum(widths), self.features), jnp.float32
    )
    bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
    kernel = kernel.astype(self.dtype)
    full = jnp.broadcast_shapes(*(p.shape[:-1] for p in parts))
    groups, start = [], 0  # (first kernel row, [parts]) runs: full-shape parts run together
    for p, w in zip(parts, widths):
      if groups and p.shape[:-1] == full and groups[-1][1][-1].shape[:-1] == full:
        groups[-1][1].append(p)
      else:
        groups.append((start, [p]))
      start += w
    small = bias.astype(self.dtype)  # the bias and the smaller parts' products, added first
    big = []
    for first, ps in groups:
      x = ps[0] if len(ps) == 1 else jnp.concatenate([q.astype(self.dtype) for q in ps], -1)
      y = jnp.dot(x.astype(self.dtype), kernel[first : first + x.shape[-1]])
      if ps[0].shape[:-1] == full:
        big.append(y)
      else:
        small = small + y
    out = big[0] if big else jnp.broadcast_to(small, full + (self.features,))
    for y in big[1:]:
      out = out + y
    return out + small if big else out


class Field(nn.Module):
  """(x (..., 3), d, cond) -> (sigma (...,), rgb (..., 3)). d: unit directions broadcastable
  against x, per point (..., 3) or per ray (R, 1, 3) for x (R, N, 3): a ray's view encoding is
  then computed once for its N points."""

  kind: str = "kpnerf"
  width: int = 128
  depth: int = 4
  pos_freqs: int = 6
  kp_freqs: int = 4
  view_freqs: int = 2
  use_position: bool = True
  locality: float = 0.0  # scene units; see field_inputs
  dtype: Any = jnp.float32  # matmul dtype; bfloat16 halves the trunk's cost on a GPU
  remat: str = "none"  # REMAT_POLICIES: what the backward pass keeps of the trunk

  @nn.compact
  def __call__(self, x: jax.Array, d: jax.Array, cond: jax.Array) -> tuple[jax.Array, jax.Array]:
    # The name scopes (field_inputs, trunk, heads) only name the work for `bench profile`.
    with jax.named_scope("field_inputs"):
      points, scene = field_input_parts(
        self.kind, x, cond, self.pos_freqs, self.kp_freqs, self.use_position, self.locality
      )
      # One cast of the input to the matmul dtype, shared by the first layer and the skip.
      points = [p.astype(self.dtype) for p in points]
    dense = lambda n, name: nn.Dense(n, dtype=self.dtype, param_dtype=jnp.float32, name=name)
    layer = lambda n, name: PartsDense(n, dtype=self.dtype, name=name)

    def trunk(mdl: nn.Module, points: list, scene: list) -> jax.Array:
      # `mdl` is this module (flax's lifted remat passes it): the layers keep their names here.
      h = None
      for i in range(self.depth):
        if i == 0:
          h = layer(self.width, "trunk_0")(*points, *scene)
        elif i == self.depth // 2:  # the skip: the input again beside h
          h = layer(self.width, f"trunk_{i}")(h, *points, *scene)
        else:
          h = dense(self.width, f"trunk_{i}")(h)
        h = nn.relu(h)
      return h

    if self.remat not in REMAT_POLICIES:
      raise ValueError(f"unknown remat {self.remat!r}; choose one of {', '.join(REMAT_POLICIES)}")
    if self.remat != "none":  # the same layers and parameters, under jax.checkpoint
      trunk = nn.remat(trunk, policy=REMAT_POLICIES[self.remat])
    with jax.named_scope("trunk"):
      h = trunk(self, points, scene)
    with jax.named_scope("heads"):
      sigma = jax.nn.softplus(dense(1, "sigma")(h)[..., 0].astype(jnp.float32) - 1.0)
      feat = dense(self.width, "feature")(h)
      view = positional_encoding(d, self.view_freqs).astype(feat.dtype)
      c = nn.relu(layer(self.width // 2, "view")(feat, view))
      rgb = jax.nn.sigmoid(dense(3, "rgb")(c).astype(jnp.float32))
    return sigma, rgb

  def trunk_flops(self, num_keypoints: int, embed_dim: int = 0) -> int:
    """Multiply-adds x 2 of one point through the network as it runs (for benchmark reports):
    the parts of the input that are the same for the whole scene (the nerfs' embedding,
    kpnerf_nolocal's keypoints) and the view direction, multiplied once per scene or ray, are
    not counted. `num_keypoints`: the points of the condition (k, or k + m for kpnerf_robot);
    `embed_dim` is not needed any more (kept for callers)."""
    d_in = point_input_width(
      self.kind, num_keypoints, self.pos_freqs, self.kp_freqs, self.use_position
    )
    flops, n_in = 0, d_in
    for i in range(self.depth):
      if i == self.depth // 2 and i > 0:
        n_in += d_in
      flops += n_in * self.width
      n_in = self.width
    flops += self.width * 1 + self.width * self.width
    flops += self.width * (self.width // 2) + (self.width // 2) * 3
    return 2 * flops


def point_input_width(
  kind: str, num_keypoints: int, pos_freqs: int, kp_freqs: int, use_position: bool = True
) -> int:
  """Width of the per-point parts of `field_input_parts` (what a layer multiplies per point)."""
  pos_in = 3 * (2 * pos_freqs + 1)
  if kind in LOCAL_MODELS:
    return (pos_in if use_position else 0) + num_keypoints * 3 * (2 * kp_freqs + 1)
  return pos_in


class ProposalField(nn.Module):
  """The proposal MLP of mip-NeRF 360's online distillation (Barron et al. 2022, Sec. 3):
  (x (..., 3), cond) -> density (...,) >= 0, no colour. Its input is the field's
  (`field_input_parts`: x and the scene's condition, encoded alike); width x depth ReLU layers.
  It is trained only to bound the field's weights (`volume.interlevel_loss`)."""

  kind: str = "kpnerf"
  width: int = 64
  depth: int = 2
  pos_freqs: int = 6
  kp_freqs: int = 4
  use_position: bool = True
  locality: float = 0.0
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, cond: jax.Array) -> jax.Array:
    with jax.named_scope("field_inputs"):  # names the work for `bench profile`
      points, scene = field_input_parts(
        self.kind, x, cond, self.pos_freqs, self.kp_freqs, self.use_position, self.locality
      )
      points = [p.astype(self.dtype) for p in points]
    h = nn.relu(PartsDense(self.width, dtype=self.dtype, name="layer_0")(*points, *scene))
    for i in range(1, self.depth):
      h = nn.relu(nn.Dense(self.width, dtype=self.dtype, name=f"layer_{i}")(h))
    out = nn.Dense(1, dtype=self.dtype, name="sigma")(h)[..., 0].astype(jnp.float32)
    return jax.nn.softplus(out - 1.0)

  def flops(self, num_keypoints: int) -> int:
    """Multiply-adds x 2 of one point through the proposal MLP as it runs (see trunk_flops)."""
    d_in = point_input_width(
      self.kind, num_keypoints, self.pos_freqs, self.kp_freqs, self.use_position
    )
    return 2 * (d_in * self.width + (self.depth - 1) * self.width**2 + self.width)
