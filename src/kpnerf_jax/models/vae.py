"""The 2-D baseline of Section III-C: a variational autoencoder of fixed-camera images.

    q(z | O) = N(mu(O), diag(exp(logvar(O)))),   O_hat = decoder(z),
    L = sum_pixels (O - O_hat)^2 / (2 sigma^2) + beta * KL(q(z | O) || N(0, I)),

averaged over a batch. The planner and the dynamics use mu(O) as the representation (dim
`latent`, by default 18: as many numbers as 6 keypoints, "a latent of comparable size").
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from kpnerf_jax.models.encoder import Backbone


class VAE(nn.Module):
  size: int  # image side; a multiple of 8
  latent: int = 18
  features: Sequence[int] = (32, 32, 64, 64)
  strides: Sequence[int] = (1, 2, 1, 1)
  decoder_features: Sequence[int] = (64, 32, 32)  # three x2 upsamplings from size / 8

  def setup(self):
    self.backbone = Backbone(self.features, self.strides)
    self.down = nn.Conv(self.features[-1], (3, 3), strides=(2, 2))
    self.heads = nn.Dense(2 * self.latent)
    s = self.size // 8
    self.dec_in = nn.Dense(s * s * self.decoder_features[0])
    self.ups = [nn.ConvTranspose(f, (4, 4), strides=(2, 2)) for f in self.decoder_features]
    self.dec_out = nn.Conv(3, (3, 3))

  def encode(self, image: jax.Array) -> tuple[jax.Array, jax.Array]:
    """image (..., S, S, 3) in [0, 1] -> (mu, logvar), each (..., latent)."""
    feat = nn.relu(self.down(self.backbone(image * 2.0 - 1.0)))
    h = self.heads(feat.reshape(feat.shape[:-3] + (-1,)))
    mu, logvar = jnp.split(h, 2, axis=-1)
    return mu, jnp.clip(logvar, -10.0, 5.0)

  def decode(self, z: jax.Array) -> jax.Array:
    """z (..., latent) -> image (..., S, S, 3) in [0, 1]."""
    s = self.size // 8
    h = nn.relu(self.dec_in(z)).reshape(z.shape[:-1] + (s, s, self.decoder_features[0]))
    for up in self.ups:
      h = nn.relu(up(h))
    return nn.sigmoid(self.dec_out(h))

  def __call__(self, image: jax.Array, key: jax.Array) -> dict[str, jax.Array]:
    mu, logvar = self.encode(image)
    z = mu + jnp.exp(0.5 * logvar) * jax.random.normal(key, mu.shape)
    return {"mu": mu, "logvar": logvar, "recon": self.decode(z)}


def kl_divergence(mu: jax.Array, logvar: jax.Array) -> jax.Array:
  """KL(N(mu, exp(logvar)) || N(0, I)) summed over the last axis."""
  return 0.5 * jnp.sum(jnp.exp(logvar) + mu**2 - 1.0 - logvar, axis=-1)
