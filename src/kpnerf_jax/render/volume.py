"""Volume rendering: the quadrature of the paper's equations (2)-(4), and the loss (5)."""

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


def photometric_loss(
  pred: jax.Array, target: jax.Array, mask: jax.Array | None = None
) -> jax.Array:
  """Eq. (5), sum_r ||C(r) - C_hat(r)||^2, as the mean over rays (and channels)."""
  err = jnp.sum((pred - target) ** 2, axis=-1) / pred.shape[-1]
  if mask is None:
    return jnp.mean(err)
  return jnp.sum(err * mask) / jnp.maximum(jnp.sum(mask), 1.0)
