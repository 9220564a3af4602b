"""F_dyn: the forward model of the representation under an action (paper Section II-C, eq. 8).

    z_{t+1} = F_dyn(z_t, a_t) = z_t + unwhiten(MLP(whiten(z_t), a_t))

z is a flat representation vector (D,): the k keypoints in metres (k*3) or an embedding. The MLP
sees z and the action normalised by training-set statistics and predicts the whitened change of
z. `rollout` feeds it its own predictions for H steps (a `lax.scan`); `multistep_loss` is eq. (8)
in whitened units, so every coordinate of z counts alike whatever its scale:

    L_dyn = sum_{h=1..H} || (zhat_{t+h} - z_{t+h}) / std(z) ||^2,   zhat_t = z_t.

Everything here is unbatched and pure; vmap over windows or CEM samples outside.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


REL_SCALE = 0.1  # metres: the unit of the hand-relative inputs (`Dynamics.relative`)


def hand_relative(z: jax.Array, relative: int) -> jax.Array:
  """(relative * 3,) each of the first `relative` keypoints of z (D,) less the fingertip (z's last
  three numbers), in units of REL_SCALE: where each object is from the hand that pushes it."""
  kp = z[: 3 * relative].reshape(relative, 3)
  return ((kp - z[-3:]) / REL_SCALE).reshape(-1)


class Dynamics(nn.Module):
  """An MLP (depth hidden layers of width, ReLU) from (whitened z, action) to the whitened dz.

  `relative` k > 0 (not in the paper): the MLP also sees the first k keypoints less the
  fingertip (`hand_relative`, from the raw z: a z of k keypoints then the fingertip), so contact,
  which depends on where an object is from the hand, need not be learned from absolute positions."""

  dim: int
  width: int = 512
  depth: int = 4
  relative: int = 0

  @nn.compact
  def __call__(self, z: jax.Array, a: jax.Array, raw: jax.Array | None = None) -> jax.Array:
    h = jnp.concatenate([z, a], axis=-1)
    if self.relative:
      h = jnp.concatenate([h, hand_relative(z if raw is None else raw, self.relative)], axis=-1)
    for i in range(self.depth):
      h = nn.relu(nn.Dense(self.width, name=f"hidden_{i}")(h))
    # Start at "nothing changes": a zero last layer.
    return nn.Dense(self.dim, kernel_init=nn.initializers.zeros, name="out")(h)


@struct.dataclass
class Normaliser:
  """Training-set statistics of z, the action and the one-step change dz."""

  z_mean: jax.Array
  z_std: jax.Array
  a_mean: jax.Array
  a_std: jax.Array
  dz_mean: jax.Array
  dz_std: jax.Array

  @classmethod
  def fit(
    cls, z: np.ndarray, a: np.ndarray, dz: np.ndarray, eps: float = 1e-6, rel: float = 1e-2
  ) -> "Normaliser":
    """From arrays of states (N, D), actions (N, A) and changes (N, D). Each spread is floored at
    `rel` x the mean spread of its array (and `eps`), so a coordinate that barely moves (a
    keypoint that stands still, a dead latent) is not blown up by its jitter."""

    def f(x):
      std = x.std(0)
      floor = max(eps, rel * float(std.mean())) if std.size else eps
      return jnp.asarray(x.mean(0), jnp.float32), jnp.asarray(np.maximum(std, floor), jnp.float32)

    (zm, zs), (am, as_), (dm, ds) = f(z), f(a), f(dz)
    return cls(z_mean=zm, z_std=zs, a_mean=am, a_std=as_, dz_mean=dm, dz_std=ds)


def predict(
  model: Dynamics, params: Any, norm: Normaliser, z: jax.Array, a: jax.Array
) -> jax.Array:
  """One step: z (D,), a (A,) -> z_{t+1} (D,)."""
  out = model.apply(params, (z - norm.z_mean) / norm.z_std, (a - norm.a_mean) / norm.a_std, z)
  return z + out * norm.dz_std + norm.dz_mean


def rollout(
  model: Dynamics, params: Any, norm: Normaliser, z0: jax.Array, actions: jax.Array
) -> jax.Array:
  """z0 (D,), actions (H, A) -> predictions (H, D): zhat_{t+1..t+H}, each from the last."""

  def body(z, a):
    z = predict(model, params, norm, z, a)
    return z, z

  return jax.lax.scan(body, z0, actions)[1]


def multistep_loss(
  model: Dynamics,
  params: Any,
  norm: Normaliser,
  z0: jax.Array,
  actions: jax.Array,
  targets: jax.Array,
) -> tuple[jax.Array, jax.Array]:
  """Eq. (8) for one window: (loss, per-step squared error (H,)), both whitened by std(z)."""
  pred = rollout(model, params, norm, z0, actions)
  per_step = jnp.sum(jnp.square((pred - targets) / norm.z_std), axis=-1)
  return jnp.sum(per_step), per_step
