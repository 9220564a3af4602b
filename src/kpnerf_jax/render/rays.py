"""Rays, samples along them, and positional encoding (paper Section II-A).

Shapes use `...` for any leading batch axes. Cameras follow MuJoCo/OpenGL axes (see
`kpnerf_jax.envs.camera`): the camera looks along -z, image u right, v down.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Rays:
  origins: jax.Array  # (..., 3) world
  directions: jax.Array  # (..., 3) world, unit length
  near: jax.Array  # (...,) distance where sampling starts
  far: jax.Array  # (...,) distance where it ends
  hit: jax.Array  # (...,) bool: the ray crosses the scene box at all


def pixel_centres(height: int, width: int, xp=jnp):
  """Every pixel's centre (height * width, 2) as (u right, v down), row by row; pixel (0, 0)'s
  centre is (0.5, 0.5). `xp`: jax.numpy or numpy."""
  v, u = xp.meshgrid(xp.arange(height) + 0.5, xp.arange(width) + 0.5, indexing="ij")
  return xp.stack([u, v], axis=-1).reshape(height * width, 2)


def pixel_directions(uv: jax.Array, K: jax.Array, c2w: jax.Array) -> jax.Array:
  """Unit world directions (..., 3) through pixel coordinates uv (..., 2) (u right, v down)."""
  x = (uv[..., 0] - K[0, 2]) / K[0, 0]
  y = -(uv[..., 1] - K[1, 2]) / K[1, 1]
  local = jnp.stack([x, y, -jnp.ones_like(x)], axis=-1)
  d = jnp.matmul(local, c2w[:3, :3].T, precision="highest")  # geometry: not TF32
  return d / jnp.linalg.norm(d, axis=-1, keepdims=True)


def box_bounds(
  origins: jax.Array, directions: jax.Array, lo: jax.Array, hi: jax.Array, min_near: float = 1e-3
) -> tuple[jax.Array, jax.Array, jax.Array]:
  """(near, far, hit) of rays against the axis-aligned box [lo, hi] (slab method)."""
  safe = jnp.where(jnp.abs(directions) < 1e-9, jnp.where(directions < 0, -1e-9, 1e-9), directions)
  inv = 1.0 / safe
  t0 = (lo - origins) * inv
  t1 = (hi - origins) * inv
  near = jnp.maximum(jnp.max(jnp.minimum(t0, t1), axis=-1), min_near)
  far = jnp.min(jnp.maximum(t0, t1), axis=-1)
  hit = far > near
  # A missed ray gets a short interval at the camera, never one at a huge slab distance.
  near = jnp.where(hit, near, min_near)
  return near, jnp.where(hit, far, near + 1e-3), hit


def make_rays(uv: jax.Array, K: jax.Array, c2w: jax.Array, lo: jax.Array, hi: jax.Array) -> Rays:
  """Rays through pixels uv (..., 2) of a camera (K, c2w), bounded by the scene box."""
  d = pixel_directions(uv, K, c2w)
  o = jnp.broadcast_to(c2w[:3, 3], d.shape)
  near, far, hit = box_bounds(o, d, lo, hi)
  return Rays(origins=o, directions=d, near=near, far=far, hit=hit)


@jax.named_scope("stratified_samples")
def stratified_samples(key: jax.Array | None, near: jax.Array, far: jax.Array, n: int) -> jax.Array:
  """n sorted distances (..., n) in [near, far]: one uniform draw per equal bin, or the bin
  centres when `key` is None (evaluation)."""
  edges = jnp.linspace(0.0, 1.0, n + 1)
  lo, hi = edges[:-1], edges[1:]
  shape = near.shape + (n,)
  if key is None:
    u = jnp.broadcast_to(0.5 * (lo + hi), shape)
  else:
    u = lo + (hi - lo) * jax.random.uniform(key, shape)
  return near[..., None] + (far - near)[..., None] * u


@jax.named_scope("positional_encoding")
def positional_encoding(x: jax.Array, num_freqs: int, include_input: bool = True) -> jax.Array:
  """gamma(x) = [x, sin(2^l pi x), cos(2^l pi x)]_{l<L} (NeRF): (..., D) -> (..., D(2L+1))."""
  if num_freqs == 0:
    return x if include_input else x[..., :0]
  scales = 2.0 ** jnp.arange(num_freqs) * jnp.pi
  xb = (x[..., None, :] * scales[:, None]).reshape(x.shape[:-1] + (-1,))
  enc = jnp.concatenate([jnp.sin(xb), jnp.cos(xb)], axis=-1)
  return jnp.concatenate([x, enc], axis=-1) if include_input else enc


@jax.named_scope("sample_pdf")
def sample_pdf(key: jax.Array | None, bins: jax.Array, weights: jax.Array, n: int) -> jax.Array:
  """n distances (..., n) drawn from the piecewise-constant pdf `weights` (..., B) over the B
  intervals of `bins` (..., B + 1): hierarchical (coarse-to-fine) sampling of NeRF."""
  w = weights + 1e-5
  pdf = w / jnp.sum(w, axis=-1, keepdims=True)
  cdf = jnp.concatenate(
    [jnp.zeros_like(pdf[..., :1]), jnp.minimum(1.0, jnp.cumsum(pdf, axis=-1))], -1
  )
  shape = weights.shape[:-1] + (n,)
  if key is None:
    u = jnp.broadcast_to(jnp.linspace(0.0, 1.0, n + 2)[1:-1], shape)
  else:
    u = jax.random.uniform(key, shape)
  # searchsorted(cdf, u, side="right") as a count of the cdf's entries <= u: one fused compare
  # and sum over the B + 1 entries, where a binary search is a loop of gathers.
  idx = jnp.sum(cdf[..., None, :] <= u[..., None], axis=-1)
  below = jnp.clip(idx - 1, 0, cdf.shape[-1] - 1)
  above = jnp.clip(idx, 0, cdf.shape[-1] - 1)
  c0 = jnp.take_along_axis(cdf, below, -1)
  c1 = jnp.take_along_axis(cdf, above, -1)
  b0 = jnp.take_along_axis(bins, below, -1)
  b1 = jnp.take_along_axis(bins, above, -1)
  t = jnp.clip(jnp.where(c1 - c0 > 1e-9, (u - c0) / (c1 - c0), 0.0), 0.0, 1.0)
  return jax.lax.stop_gradient(b0 + t * (b1 - b0))


@jax.named_scope("sort_samples")
def sort_samples(s: jax.Array, *values: jax.Array) -> tuple[jax.Array, ...]:
  """Distances s (..., N) sorted along the ray, and each of `values` (..., N, ...) (the field's
  density and colour at them) in the same order: (s sorted, *values permuted)."""
  order = jnp.argsort(s, axis=-1)
  out = [jnp.take_along_axis(s, order, axis=-1)]
  for v in values:
    idx = order.reshape(order.shape + (1,) * (v.ndim - s.ndim))
    out.append(jnp.take_along_axis(v, idx, axis=s.ndim - 1))
  return tuple(out)
