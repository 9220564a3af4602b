"""The volume-rendering math (render/volume.py) against numpy.

The references below re-derive the paper's equations with explicit Python loops in float64:
  C_hat(r) = sum_i T_i alpha_i c_i + (1 - sum_i T_i alpha_i) * background      (2)
  T_i      = exp(-sum_{j<i} sigma_j (s_{j+1} - s_j))                          (3)
  alpha_i  = 1 - exp(-sigma_i (s_{i+1} - s_i)),  with s_{N+1} = far            (4)
They never call the module under test. Everything runs on small arrays: a few seconds in all.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpnerf_jax.render import volume as volume_lib

from _helpers import ATOL, RTOL

alpha_and_transmittance = jax.jit(volume_lib.alpha_and_transmittance)


composite = jax.jit(volume_lib.composite)


photometric_loss = jax.jit(volume_lib.photometric_loss)


# ----------------------------------------------------------------------------- references


def _ref_composite(sigma, rgb, s, far, background):
  """Eqs. (2)-(4) ray by ray, sample by sample, in float64: (rgb, depth, opacity, weights, T, alpha)."""
  sigma, rgb, s, far, background = (
    np.asarray(a, np.float64) for a in (sigma, rgb, s, far, background)
  )
  batch, n = sigma.shape[:-1], sigma.shape[-1]
  out_rgb, out_depth, out_opacity = np.zeros(batch + (3,)), np.zeros(batch), np.zeros(batch)
  out_w, out_T, out_alpha = np.zeros(batch + (n,)), np.zeros(batch + (n,)), np.zeros(batch + (n,))
  for r in np.ndindex(*batch):
    deltas = [(s[r][i + 1] if i + 1 < n else far[r]) - s[r][i] for i in range(n)]
    colour, depth, opacity = np.zeros(3), 0.0, 0.0
    for i in range(n):
      T = math.exp(-sum(sigma[r][j] * deltas[j] for j in range(i)))  # eq. (3)
      alpha = 1.0 - math.exp(-sigma[r][i] * deltas[i])  # eq. (4)
      w = T * alpha
      colour += w * rgb[r][i]  # eq. (2)
      depth += w * s[r][i]
      opacity += w
      out_w[r][i], out_T[r][i], out_alpha[r][i] = w, T, alpha
    out_rgb[r] = colour + (1.0 - opacity) * background
    out_depth[r], out_opacity[r] = depth, opacity
  return out_rgb, out_depth, out_opacity, out_w, out_T, out_alpha


def _random_ray_inputs(rng, batch, n):
  """Sorted s, far > s_last, sigma mixing zeros / moderate / huge values, rgb and background."""
  near = rng.uniform(0.1, 1.0, batch)
  s = np.sort(near[..., None] + rng.uniform(0.0, 2.0, batch + (n,)), axis=-1)
  far = s[..., -1] + rng.uniform(0.01, 0.5, batch)
  kind = rng.integers(0, 4, batch + (n,))
  sigma = np.select(
    [kind == 0, kind == 1, kind == 2],
    [0.0, rng.uniform(0.0, 5.0, kind.shape), rng.uniform(10.0, 60.0, kind.shape)],
    rng.choice([1e3, 1e6], kind.shape),
  )
  rgb = rng.uniform(0.0, 1.0, batch + (n, 3))
  background = rng.uniform(0.0, 1.0, 3)
  f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
  return f32(sigma), f32(rgb), f32(s), f32(far), f32(background)


# ----------------------------------------------------------------------------- composite


@pytest.mark.parametrize("batch,n", [((), 16), ((7,), 1), ((7,), 5), ((2, 3), 16)])
def test_composite_matches_numpy_loop(batch, n):
  """composite() and alpha_and_transmittance() equal a loop over eqs. (2)-(4) on random rays."""
  rng = np.random.default_rng(100 + 10 * len(batch) + n)
  sigma, rgb, s, far, bg = _random_ray_inputs(rng, batch, n)
  out = composite(
    jnp.asarray(sigma), jnp.asarray(rgb), jnp.asarray(s), jnp.asarray(far), jnp.asarray(bg)
  )
  alpha, T = alpha_and_transmittance(jnp.asarray(sigma), jnp.asarray(s), jnp.asarray(far))
  ref_rgb, ref_depth, ref_opacity, ref_w, ref_T, ref_alpha = _ref_composite(sigma, rgb, s, far, bg)

  assert out.rgb.shape == batch + (3,)
  assert out.depth.shape == out.opacity.shape == batch
  assert out.weights.shape == batch + (n,)
  np.testing.assert_allclose(out.rgb, ref_rgb, atol=ATOL, rtol=RTOL)
  np.testing.assert_allclose(out.depth, ref_depth, atol=ATOL, rtol=RTOL)
  np.testing.assert_allclose(out.opacity, ref_opacity, atol=ATOL, rtol=RTOL)
  np.testing.assert_allclose(out.weights, ref_w, atol=ATOL, rtol=RTOL)
  np.testing.assert_allclose(T, ref_T, atol=ATOL, rtol=RTOL)
  np.testing.assert_allclose(alpha, ref_alpha, atol=ATOL, rtol=RTOL)


def test_composite_single_dense_sample_at_front():
  """A sigma=1e4 sample at the first position gives its colour, opacity ~1 and its depth."""
  n = 8
  s = np.linspace(1.0, 2.0, n, dtype=np.float32)
  sigma = np.zeros(n, np.float32)
  sigma[0] = 1e4
  rgb = np.full((n, 3), 0.5, np.float32)
  rgb[0] = [0.9, 0.1, 0.3]
  out = composite(sigma, rgb, s, np.float32(2.2), np.array([0.0, 1.0, 0.0], np.float32))
  np.testing.assert_allclose(out.rgb, [0.9, 0.1, 0.3], atol=ATOL)
  np.testing.assert_allclose(out.opacity, 1.0, atol=ATOL)
  np.testing.assert_allclose(out.depth, 1.0, atol=ATOL)
  np.testing.assert_allclose(out.weights, np.eye(n)[0], atol=ATOL)


def test_composite_zero_density_is_background():
  """With sigma == 0 everywhere the colour is exactly the background and the opacity exactly 0."""
  rng = np.random.default_rng(1)
  _, rgb, s, far, bg = _random_ray_inputs(rng, (4, 3), 10)
  out = composite(
    np.zeros((4, 3, 10), np.float32),
    jnp.asarray(rgb),
    jnp.asarray(s),
    jnp.asarray(far),
    jnp.asarray(bg),
  )
  np.testing.assert_array_equal(out.rgb, np.broadcast_to(bg, (4, 3, 3)))
  np.testing.assert_array_equal(out.opacity, 0.0)
  np.testing.assert_array_equal(out.weights, 0.0)
  np.testing.assert_array_equal(out.depth, 0.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_composite_weights_are_a_sub_probability(seed):
  """Weights are >= 0, sum to the opacity, and the opacity lies in [0, 1]."""
  rng = np.random.default_rng(seed)
  sigma, rgb, s, far, bg = _random_ray_inputs(rng, (64,), 24)
  out = composite(
    jnp.asarray(sigma), jnp.asarray(rgb), jnp.asarray(s), jnp.asarray(far), jnp.asarray(bg)
  )
  w = np.asarray(out.weights)
  assert np.all(w >= 0.0)
  np.testing.assert_allclose(w.sum(-1), out.opacity, atol=1e-6)
  assert np.all(np.asarray(out.opacity) >= 0.0)
  assert np.all(np.asarray(out.opacity) <= 1.0 + 1e-6)


@pytest.mark.parametrize("first,second", [(1, 4), (0, 7), (5, 6)])
def test_composite_front_most_opaque_sample_wins(first, second):
  """Of two opaque samples (sigma=1e4), the nearer one sets the colour and the depth."""
  n = 8
  s = np.linspace(0.5, 1.5, n, dtype=np.float32)
  sigma = np.zeros(n, np.float32)
  sigma[[first, second]] = 1e4
  rgb = np.zeros((n, 3), np.float32)
  rgb[first], rgb[second] = [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]
  out = composite(sigma, rgb, s, np.float32(1.6), np.array([0.0, 1.0, 0.0], np.float32))
  np.testing.assert_allclose(out.rgb, [1.0, 0.0, 0.0], atol=ATOL)
  np.testing.assert_allclose(out.depth, s[first], atol=ATOL)
  np.testing.assert_allclose(out.weights[second], 0.0, atol=ATOL)


# ----------------------------------------------------------------------------- extremes and gradients


EXTREME_SIGMAS = [0.0, 1e-8, 1.0, 1e3, 1e6, 1e10]


def _scalar_of_composite(sigma, rgb, s, far, bg, coeffs):
  out = volume_lib.composite(sigma, rgb, s, far, bg)
  return (
    jnp.sum(out.rgb * coeffs) + jnp.sum(out.depth) + jnp.sum(out.opacity) + jnp.sum(out.weights**2)
  )


def _loss_of_composite(sigma, rgb, s, far, bg, target):
  return volume_lib.photometric_loss(volume_lib.composite(sigma, rgb, s, far, bg).rgb, target)


_grad_scalar = jax.jit(jax.grad(_scalar_of_composite, argnums=(0, 1)))


_grad_loss = jax.jit(jax.grad(_loss_of_composite, argnums=(0, 1)))


@pytest.mark.parametrize("value", EXTREME_SIGMAS)
def test_composite_finite_at_extreme_densities(value):
  """Outputs and d/d(sigma, rgb) stay finite for sigma in {0, 1e-8, 1, 1e3, 1e6, 1e10}, also
  with a zero-length interval (repeated s) and a mix of all the extremes along one ray."""
  rng = np.random.default_rng(3)
  n = len(EXTREME_SIGMAS)
  s = np.sort(rng.uniform(1.0, 2.0, (3, n)), axis=-1).astype(np.float32)
  s[:, 3] = s[:, 2]  # a zero-length interval
  far = (s[:, -1] + 0.1).astype(np.float32)
  sigma = np.full((3, n), value, np.float32)
  sigma[2] = rng.permutation(np.asarray(EXTREME_SIGMAS, np.float32))  # every extreme on one ray
  rgb = rng.uniform(0, 1, (3, n, 3)).astype(np.float32)
  bg = np.array([0.2, 0.4, 0.6], np.float32)
  coeffs = rng.normal(size=(3, 3)).astype(np.float32)
  args = (sigma, rgb, s, far, bg, coeffs)

  out = composite(*args[:5])
  for leaf in jax.tree_util.tree_leaves(out):
    assert np.all(np.isfinite(leaf))
  assert np.all(np.asarray(out.opacity) <= 1.0 + 1e-6)

  g_sigma, g_rgb = _grad_scalar(*args)
  assert np.all(np.isfinite(g_sigma))
  assert np.all(np.isfinite(g_rgb))

  g_sigma, g_rgb = _grad_loss(*args[:5], np.full((3, 3), 0.5, np.float32))
  assert np.all(np.isfinite(g_sigma))
  assert np.all(np.isfinite(g_rgb))


def test_opacity_gradient_matches_analytic():
  """d opacity / d sigma_i = delta_i exp(-sum_j sigma_j delta_j), since opacity = 1 - T_{N+1}."""
  rng = np.random.default_rng(4)
  sigma, _, s, far, _ = _random_ray_inputs(rng, (5,), 6)
  sigma = np.minimum(sigma, 3.0).astype(np.float32)  # keep exp(-sum) away from 0
  opacity = lambda sg: jnp.sum(
    volume_lib.composite(sg, jnp.zeros((5, 6, 3)), s, far, jnp.zeros(3)).opacity
  )  # noqa: E731
  g = jax.jit(jax.grad(opacity))(sigma)
  s64, far64, sig64 = (np.asarray(a, np.float64) for a in (s, far, sigma))
  delta = np.concatenate([s64[:, 1:], far64[:, None]], -1) - s64
  ref = delta * np.exp(-np.sum(sig64 * delta, -1, keepdims=True))
  np.testing.assert_allclose(g, ref, atol=ATOL, rtol=1e-4)


# ----------------------------------------------------------------------------- photometric loss


@pytest.mark.parametrize("batch", [(9,), (4, 5)])
def test_photometric_loss_is_mean_squared_error(batch):
  """Without a mask: the mean over rays and channels of (pred - target)^2."""
  rng = np.random.default_rng(5)
  pred, target = rng.uniform(0, 1, batch + (3,)), rng.uniform(0, 1, batch + (3,))
  total, count = 0.0, 0
  for idx in np.ndindex(*pred.shape):
    total += (pred[idx] - target[idx]) ** 2
    count += 1
  loss = photometric_loss(jnp.asarray(pred, jnp.float32), jnp.asarray(target, jnp.float32))
  np.testing.assert_allclose(loss, total / count, rtol=1e-5)


@pytest.mark.parametrize("as_float", [False, True])
def test_photometric_loss_mask_counts_only_masked_rays(as_float):
  """With a mask (bool or 0/1 float): the MSE over masked rays only; unmasked rays don't matter;
  an all-false mask gives 0, not NaN."""
  rng = np.random.default_rng(6)
  pred, target = rng.uniform(0, 1, (12, 3)), rng.uniform(0, 1, (12, 3))
  mask = rng.uniform(size=12) < 0.5
  mask[:2] = [True, False]
  ref = np.mean([np.mean((pred[i] - target[i]) ** 2) for i in range(12) if mask[i]])
  m = jnp.asarray(mask, jnp.float32) if as_float else jnp.asarray(mask)
  loss = photometric_loss(jnp.asarray(pred, jnp.float32), jnp.asarray(target, jnp.float32), m)
  np.testing.assert_allclose(loss, ref, rtol=1e-5)

  target2 = target.copy()
  target2[~mask] = 100.0  # changing unmasked rays changes nothing
  loss2 = photometric_loss(jnp.asarray(pred, jnp.float32), jnp.asarray(target2, jnp.float32), m)
  np.testing.assert_allclose(loss2, loss, rtol=1e-6)

  empty = photometric_loss(
    jnp.asarray(pred, jnp.float32), jnp.asarray(target, jnp.float32), jnp.zeros(12, bool)
  )
  assert float(empty) == 0.0
  g = jax.jit(jax.grad(volume_lib.photometric_loss))(
    jnp.asarray(pred, jnp.float32), jnp.asarray(target, jnp.float32), m
  )
  assert np.all(np.isfinite(g))
  np.testing.assert_array_equal(np.asarray(g)[~mask], 0.0)


# ----------------------------------------------------------------------------- interlevel loss
# mip-NeRF 360 (Barron et al., CVPR 2022): bound(t_hat, w_hat, T) = sum of w_hat_j over the
# proposal intervals that overlap T (eq. 12); L_prop = sum_i max(0, w_i - bound_i)^2 / w_i (13).


def _ref_bound(t, t_hat, w_hat):
  """Eq. (12), interval by interval: [a, b) and [c, d) overlap when c < b and d > a."""
  out = np.zeros(len(t) - 1)
  for i in range(len(t) - 1):
    for j in range(len(t_hat) - 1):
      if t_hat[j] < t[i + 1] and t_hat[j + 1] > t[i]:
        out[i] += w_hat[j]
  return out


def _ref_interlevel(t, w, t_hat, w_hat, eps=1.2e-7):
  b = _ref_bound(t, t_hat, w_hat)
  return sum(max(0.0, w[i] - b[i]) ** 2 / (w[i] + eps) for i in range(len(w)))


def _random_histograms(rng, rays, n, m):
  t = np.sort(rng.uniform(1.0, 3.0, (rays, n + 1)), -1)
  t_hat = np.sort(rng.uniform(0.8, 3.2, (rays, m + 1)), -1)
  w = rng.dirichlet(np.ones(n), rays) * rng.uniform(0.2, 1.0, (rays, 1))
  w_hat = rng.dirichlet(np.ones(m) * 0.3, rays)
  return [a.astype(np.float32) for a in (t, w, t_hat, w_hat)]


@pytest.mark.parametrize("n,m", [(7, 5), (16, 16), (3, 24)])
def test_interval_bound_and_interlevel_loss_match_numpy_loops(n, m):
  rng = np.random.default_rng(n * 100 + m)
  t, w, t_hat, w_hat = _random_histograms(rng, 6, n, m)
  bound = np.asarray(jax.jit(volume_lib.interval_bound)(t, t_hat, w_hat))
  want = np.stack([_ref_bound(*a) for a in zip(t, t_hat, w_hat)])
  np.testing.assert_allclose(bound, want, atol=1e-6)
  loss = np.asarray(jax.jit(volume_lib.interlevel_loss)(t, w, t_hat, w_hat))
  assert loss.shape == (6,)
  np.testing.assert_allclose(
    loss, [_ref_interlevel(*a) for a in zip(t, w, t_hat, w_hat)], rtol=1e-4
  )


def test_interlevel_loss_is_zero_when_the_proposal_bounds_the_field_and_positive_otherwise():
  """A proposal histogram on a subset of the field's edges holding the sum of the field's
  weights inside each of its intervals (or more) bounds every interval: loss 0. Shrink one
  proposal weight to a tenth and the largest of the four field weights under it (at least a
  quarter of their sum) is no longer bounded: the loss is positive, and its gradient raises
  that weight only (the field's side is held fixed)."""
  rng = np.random.default_rng(3)
  n, rays = 24, 4
  t = np.sort(rng.uniform(1.0, 3.0, (rays, n + 1)), -1).astype(np.float32)
  w = (rng.dirichlet(np.ones(n), rays) * 0.9).astype(np.float32)
  keep = np.arange(0, n + 1, 4)  # every 4th edge: 6 proposal intervals of 4 field intervals
  t_hat = t[:, keep]
  w_hat = w.reshape(rays, 6, 4).sum(-1)
  for extra in (0.0, 0.05):
    loss = np.asarray(volume_lib.interlevel_loss(t, w, t_hat, w_hat + extra))
    np.testing.assert_allclose(loss, 0.0, atol=1e-9)
  short = w_hat.copy()
  short[:, 2] *= 0.1
  loss = np.asarray(volume_lib.interlevel_loss(t, w, t_hat, short))
  assert np.all(loss > 1e-4)
  np.testing.assert_allclose(
    loss, [_ref_interlevel(*a) for a in zip(t, w, t_hat, short)], rtol=1e-4
  )
  g_t, g_w, g_th, g_wh = jax.grad(
    lambda *a: jnp.sum(volume_lib.interlevel_loss(*a)), argnums=(0, 1, 2, 3)
  )(*(jnp.asarray(a) for a in (t, w, t_hat, short)))
  for g in (g_t, g_w, g_th):
    np.testing.assert_array_equal(g, 0.0)
  g_wh = np.asarray(g_wh)
  assert np.all(g_wh[:, 2] < 0) and np.all(g_wh[:, [0, 1, 3, 4, 5]] == 0)
