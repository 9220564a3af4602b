"""The VAE baseline's model (models/vae.py): the KL term and shapes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpnerf_jax import KpnerfError
from kpnerf_jax.config import vae_config
from kpnerf_jax.data.store import load
from kpnerf_jax.models.vae import VAE, kl_divergence
from kpnerf_jax.train import vae as vae_lib

# --------------------------------------------------------------------------- the VAE


def test_kl_divergence_matches_the_closed_form():
  rng = np.random.default_rng(0)
  mu, logvar = rng.normal(size=(4, 7)), rng.normal(scale=0.8, size=(4, 7))
  got = np.asarray(kl_divergence(jnp.asarray(mu, jnp.float32), jnp.asarray(logvar, jnp.float32)))
  assert got.shape == (4,)
  for i in range(
    4
  ):  # KL(N(mu, S) || N(0, I)) = (tr S + mu'mu - k - log det S) / 2, S = diag(exp(logvar))
    S = np.diag(np.exp(logvar[i]))
    ref = 0.5 * (np.trace(S) + mu[i] @ mu[i] - 7 - np.log(np.linalg.det(S)))
    assert got[i] == pytest.approx(ref, rel=1e-5)
  assert float(kl_divergence(jnp.zeros(5), jnp.zeros(5))) == 0.0
  assert np.all(got > 0)


def test_vae_shapes(tiny_dataset):
  path, meta = tiny_dataset
  size = meta["image_size"]
  cfg = vae_config("tiny", latent=5)
  model = vae_lib.build_vae(cfg, size)
  params = vae_lib.initial_state(model, cfg, vae_lib.make_optimizer(cfg)).params
  images = jnp.asarray(load(path)["fixed_rgb"][:3], jnp.float32) / 255.0
  out = model.apply(params, images, jax.random.PRNGKey(0))
  assert out["mu"].shape == out["logvar"].shape == (3, 5) and out["recon"].shape == images.shape
  assert float(out["recon"].min()) >= 0 and float(out["recon"].max()) <= 1
  mu, _ = model.apply(params, images[0], method=VAE.encode)
  np.testing.assert_allclose(np.asarray(mu), np.asarray(out["mu"][0]), rtol=1e-5, atol=1e-6)
  with pytest.raises(KpnerfError, match="multiple of 8"):
    vae_lib.build_vae(cfg, 20)
