"""Volume rendering: the quadrature of the paper's equations (2)-(4), the loss (5), and the
proposal sampler's interlevel loss (mip-NeRF 360, CVPR 2022, eqs. 12-13)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Composite:
  rgb: jax.Array  # (..., 3)   C_hat(r), eq. (2), with the background behind
  depth: jax.Array  # (...,)   expected distance sum_i T_i alpha_i s_i
  opacity: jax.Array  # (...,)   accumulated alpha sum_i T_i alpha_i
  weights: jax.Array  # (..., N) T_i alpha_i


def alpha_and_transmittance(
  sigma: jax.Array, s: jax.Array, far: jax.Array
) -> tuple[jax.Array, jax.Array]:
  """alpha_i = 1 - exp(-sigma_i delta_i) (eq. 4) and T_i = exp(-sum_{j<i} sigma_j delta_j)
  (eq. 3), with delta_i = s_{i+1} - s_i and the last interval ending at `far`.

  sigma (..., N) >= 0, s (..., N) sorted, far (...,) -> alpha (..., N), T (..., N).
  """
  s_next = jnp.concatenate([s[..., 1:], far[..., None]], axis=-1)
  delta = jnp.maximum(s_next - s, 0.0)
  tau = sigma * delta
  alpha = -jnp.expm1(-tau)  # 1 - exp(-tau), exact for small tau
  acc = jnp.cumsum(tau, axis=-1)
  T = jnp.exp(-jnp.concatenate([jnp.zeros_like(acc[..., :1]), acc[..., :-1]], axis=-1))
  return alpha, T


@jax.named_scope("composite")
def composite(
  sigma: jax.Array, rgb: jax.Array, s: jax.Array, far: jax.Array, background: jax.Array
) -> Composite:
  """C_hat(r) = sum_i T_i alpha_i c_i + (1 - sum_i T_i alpha_i) * background (eqs. 2-4).

  sigma (..., N), rgb (..., N, 3), s (..., N), far (...,), background (3,).
  """
  alpha, T = alpha_and_transmittance(sigma, s, far)
  w = T * alpha
  opacity = jnp.sum(w, axis=-1)
  colour = jnp.sum(w[..., None] * rgb, axis=-2) + (1.0 - opacity[..., None]) * background
  depth = jnp.sum(w * s, axis=-1)
  return Composite(rgb=colour, depth=depth, opacity=opacity, weights=w)


def interval_bound(t: jax.Array, t_hat: jax.Array, w_hat: jax.Array) -> jax.Array:
  """The proposal's bound on each interval of a histogram, mip-NeRF 360 (Barron et al., CVPR 2022)
  eq. (12): bound(t_hat, w_hat, T_i) = sum of w_hat_j over the proposal intervals
  [t_hat_j, t_hat_{j+1}) that overlap T_i = [t_i, t_{i+1}) (t_hat_j < t_{i+1}, t_hat_{j+1} > t_i).

  t (..., N + 1) sorted edges of N intervals, t_hat (..., M + 1) sorted edges and w_hat (..., M)
  weights of the proposal's M intervals -> (..., N).
  """
  c = jnp.concatenate([jnp.zeros_like(w_hat[..., :1]), jnp.cumsum(w_hat, axis=-1)], axis=-1)
  # The overlapping j are first <= j < last: first counts the proposal intervals that end at or
  # before t_i, last those that start before t_{i+1}.
  first = jnp.sum(t_hat[..., None, 1:] <= t[..., :-1, None], axis=-1)
  last = jnp.sum(t_hat[..., None, :-1] < t[..., 1:, None], axis=-1)
  bound = jnp.take_along_axis(c, last, axis=-1) - jnp.take_along_axis(c, first, axis=-1)
  return jnp.maximum(bound, 0.0)


@jax.named_scope("interlevel_loss")
def interlevel_loss(
  t: jax.Array, w: jax.Array, t_hat: jax.Array, w_hat: jax.Array, eps: float = 1.2e-7
) -> jax.Array:
  """The proposal loss of mip-NeRF 360 (CVPR 2022), eq. (13): sum_i max(0, w_i - bound_i)^2 / w_i
  with bound_i of eq. (12) (`interval_bound`), per ray. Zero where the proposal's histogram
  (t_hat, w_hat) bounds the field's (t, w) from above, positive where it does not. The field's
  histogram and the proposal's edges are held fixed (stop_gradient): the loss trains w_hat alone.

  t (..., N + 1), w (..., N), t_hat (..., M + 1), w_hat (..., M) -> (...,).
  """
  t, w, t_hat = (jax.lax.stop_gradient(a) for a in (t, w, t_hat))
  bound = interval_bound(t, t_hat, w_hat)
  return jnp.sum(jnp.maximum(0.0, w - bound) ** 2 / (w + eps), axis=-1)


def photometric_loss(
  pred: jax.Array, target: jax.Array, mask: jax.Array | None = None
) -> jax.Array:
  """Eq. (5), sum_r ||C(r) - C_hat(r)||^2, as the mean over rays (and channels)."""
  err = jnp.sum((pred - target) ** 2, axis=-1) / pred.shape[-1]
  if mask is None:
    return jnp.mean(err)
  return jnp.sum(err * mask) / jnp.maximum(jnp.sum(mask), 1.0)
