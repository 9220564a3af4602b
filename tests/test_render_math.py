"""The ray and volume-rendering math (render/rays.py, render/volume.py) against numpy.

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

from kpnerf_jax.render import rays as rays_lib
from kpnerf_jax.render import volume as volume_lib

# Jitted once per shape: eager op-by-op dispatch would compile every primitive separately and
# make this file ~10x slower.
box_bounds = jax.jit(rays_lib.box_bounds)
make_rays = jax.jit(rays_lib.make_rays)
pixel_directions = jax.jit(rays_lib.pixel_directions)
positional_encoding = jax.jit(rays_lib.positional_encoding, static_argnums=(1, 2))
sample_pdf = jax.jit(rays_lib.sample_pdf, static_argnums=3)
stratified_samples = jax.jit(rays_lib.stratified_samples, static_argnums=3)
alpha_and_transmittance = jax.jit(volume_lib.alpha_and_transmittance)
composite = jax.jit(volume_lib.composite)
photometric_loss = jax.jit(volume_lib.photometric_loss)

ATOL = 1e-5
RTOL = 1e-5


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


def _look_at_c2w(pos, target, up=(0.0, 0.0, 1.0)):
  """A 4x4 camera-to-world matrix in OpenGL axes (camera looks along -z), built with numpy."""
  pos, target, up = (np.asarray(a, np.float64) for a in (pos, target, up))
  z = (pos - target) / np.linalg.norm(pos - target)
  x = np.cross(up, z)
  x /= np.linalg.norm(x)
  y = np.cross(z, x)
  c2w = np.eye(4)
  c2w[:3, :3] = np.stack([x, y, z], axis=1)
  c2w[:3, 3] = pos
  return c2w.astype(np.float32)


def _intrinsics(f, width, height):
  return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]], np.float32)


BOX_LO = np.array([-0.3, -0.2, 0.0], np.float32)
BOX_HI = np.array([0.3, 0.2, 0.4], np.float32)
BOX_CENTRE = 0.5 * (BOX_LO + BOX_HI)


def _on_box_surface(p, lo, hi, tol=ATOL):
  """True where a point (..., 3) is inside the closed box and on one of its faces, within tol."""
  inside = np.all((p >= lo - tol) & (p <= hi + tol), axis=-1)
  on_face = np.any((np.abs(p - lo) <= tol) | (np.abs(p - hi) <= tol), axis=-1)
  return inside & on_face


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


# ----------------------------------------------------------------------------- stratified samples


@pytest.mark.parametrize("batch,n", [((), 8), ((6,), 1), ((2, 3), 33)])
def test_stratified_samples(batch, n):
  """key=None: the bin centres near + (i + 1/2)/n (far - near). With a key: sample i lies in its
  own bin [near + i/n (far-near), near + (i+1)/n (far-near)], so the samples are sorted and in
  [near, far]; different keys give different samples."""
  rng = np.random.default_rng(7)
  near = rng.uniform(0.1, 1.0, batch).astype(np.float32)
  far = (near + rng.uniform(0.5, 3.0, batch)).astype(np.float32)
  jn, jf = jnp.asarray(near), jnp.asarray(far)
  length = (far - near)[..., None].astype(np.float64)
  i = np.arange(n)

  centres = stratified_samples(None, jn, jf, n)
  assert centres.shape == batch + (n,)
  np.testing.assert_allclose(
    centres, near[..., None] + (i + 0.5) / n * length, atol=ATOL, rtol=RTOL
  )

  for seed in range(3):
    t = np.asarray(stratified_samples(jax.random.PRNGKey(seed), jn, jf, n), np.float64)
    assert t.shape == batch + (n,)
    lo, hi = near[..., None] + i / n * length, near[..., None] + (i + 1) / n * length
    assert np.all(t >= lo - 1e-6) and np.all(t <= hi + 1e-6)
    assert np.all(np.diff(t, axis=-1) >= 0.0)
    assert np.all(t >= near[..., None] - 1e-6) and np.all(t <= far[..., None] + 1e-6)
  t0 = stratified_samples(jax.random.PRNGKey(0), jn, jf, n)
  t1 = stratified_samples(jax.random.PRNGKey(1), jn, jf, n)
  assert not np.allclose(t0, t1)


# ----------------------------------------------------------------------------- positional encoding


def _ref_encoding(x, num_freqs, include_input=True):
  """gamma(x) in the layout the implementation uses (documented here):

    [ x_0 .. x_{D-1},
      sin(2^0 pi x_0) .. sin(2^0 pi x_{D-1}),  sin(2^1 pi x_0) ..  ...  sin(2^{L-1} pi x_{D-1}),
      cos(2^0 pi x_0) .. cos(2^0 pi x_{D-1}),  cos(2^1 pi x_0) ..  ...  cos(2^{L-1} pi x_{D-1}) ]

  i.e. the input, then ALL sines (frequency-major, coordinate-minor), then ALL cosines in the same
  order -- not the per-frequency interleaving [sin_l, cos_l]_l of the NeRF paper's formula (the
  same set of features, permuted; any fixed permutation is equivalent for an MLP).
  """
  x = np.asarray(x, np.float64)
  out = np.zeros(x.shape[:-1] + (x.shape[-1] * (2 * num_freqs + int(include_input)),))
  for idx in np.ndindex(*x.shape[:-1]):
    feats = list(x[idx]) if include_input else []
    for fn in (math.sin, math.cos):
      for l in range(num_freqs):
        for d in range(x.shape[-1]):
          feats.append(fn(2.0**l * math.pi * x[idx][d]))
    out[idx] = feats
  return out


@pytest.mark.parametrize(
  "batch,dim,num_freqs,include_input",
  [
    ((), 3, 4, True),
    ((5,), 3, 6, True),
    ((2, 4), 2, 1, True),
    ((6,), 1, 4, True),
    ((5,), 3, 6, False),
    ((2, 4), 2, 1, False),
  ],
)
def test_positional_encoding_matches_numpy_loop(batch, dim, num_freqs, include_input):
  """Shape (..., D(2L+1)) (D 2L without the input) and values as in _ref_encoding's layout."""
  rng = np.random.default_rng(8)
  x = rng.uniform(-1.0, 1.0, batch + (dim,)).astype(np.float32)
  enc = positional_encoding(jnp.asarray(x), num_freqs, include_input)
  assert enc.shape == batch + (dim * (2 * num_freqs + int(include_input)),)
  # float32 arguments 2^l pi x reach ~100 at l = 5: allow a few ulps of that.
  np.testing.assert_allclose(enc, _ref_encoding(x, num_freqs, include_input), atol=2e-5)


def test_positional_encoding_zero_freqs_is_identity():
  """num_freqs=0 returns x unchanged."""
  x = jnp.asarray(np.random.default_rng(9).uniform(-1, 1, (4, 3)), jnp.float32)
  np.testing.assert_array_equal(positional_encoding(x, 0), x)


def test_positional_encoding_zero_freqs_without_input_is_empty():
  """num_freqs=0, include_input=False: no features at all, shape (..., 0)."""
  x = jnp.ones((4, 3), jnp.float32)
  assert positional_encoding(x, 0, False).shape == (4, 0)


# ----------------------------------------------------------------------------- rays


def _cameras_around_box(num=6, seed=10):
  """Camera positions outside the box, on a sphere of radius 2 about its centre."""
  rng = np.random.default_rng(seed)
  dirs = rng.normal(size=(num, 3))
  dirs[:, 2] = np.abs(dirs[:, 2]) + 0.2  # above the horizon, so look_at's up is well defined
  dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
  return BOX_CENTRE + 2.0 * dirs


@pytest.mark.parametrize("cam_index", range(6))
def test_make_rays_enter_and_leave_box_on_its_surface(cam_index):
  """Rays from a camera outside the box towards its centre: hit, near < far, o + near d and
  o + far d on the box surface (1e-5), and the segment's midpoint inside the box."""
  pos = _cameras_around_box()[cam_index]
  c2w = _look_at_c2w(pos, BOX_CENTRE)
  width = height = 32
  K = _intrinsics(40.0, width, height)
  # The principal point (straight at the centre) and pixels close to it (still through the box).
  uv = np.array(
    [
      [K[0, 2], K[1, 2]],
      [K[0, 2] + 2.5, K[1, 2]],
      [K[0, 2], K[1, 2] - 3.0],
      [K[0, 2] - 1.5, K[1, 2] + 1.5],
    ],
    np.float32,
  )
  rays = make_rays(
    jnp.asarray(uv), jnp.asarray(K), jnp.asarray(c2w), jnp.asarray(BOX_LO), jnp.asarray(BOX_HI)
  )
  o, d = np.asarray(rays.origins, np.float64), np.asarray(rays.directions, np.float64)
  near, far = np.asarray(rays.near, np.float64), np.asarray(rays.far, np.float64)
  np.testing.assert_allclose(o, np.broadcast_to(pos, o.shape), atol=1e-6)
  assert rays.hit[0], "the ray through the principal point must hit the box"
  hit = np.asarray(rays.hit)
  assert hit.sum() >= 1
  assert np.all(near[hit] < far[hit])
  entry, exit_ = o + near[:, None] * d, o + far[:, None] * d
  assert np.all(_on_box_surface(entry[hit], BOX_LO, BOX_HI))
  assert np.all(_on_box_surface(exit_[hit], BOX_LO, BOX_HI))
  mid = o + 0.5 * (near + far)[:, None] * d
  assert np.all((mid[hit] > BOX_LO) & (mid[hit] < BOX_HI))
  # The central ray passes through the centre, between near and far.
  t_centre = np.dot(BOX_CENTRE - pos, d[0])
  np.testing.assert_allclose(o[0] + t_centre * d[0], BOX_CENTRE, atol=1e-5)
  assert near[0] < t_centre < far[0]


@pytest.mark.parametrize(
  "origin,direction,near,far",
  [
    ((-2.0, 0.0, 0.2), (1.0, 0.0, 0.0), 1.7, 2.3),  # axis-aligned: two components exactly 0
    ((0.0, 0.0, 1.4), (0.0, 0.0, -1.0), 1.0, 1.4),
    ((0.0, 0.0, 0.2), (0.0, 1.0, 0.0), 1e-3, 0.2),  # origin inside: near clamps to min_near
  ],
)
def test_box_bounds_known_answers(origin, direction, near, far):
  """The slab method on axis-aligned rays, where near and far are known exactly."""
  n, f, hit = box_bounds(
    jnp.asarray(origin), jnp.asarray(direction), jnp.asarray(BOX_LO), jnp.asarray(BOX_HI)
  )
  assert bool(hit)
  np.testing.assert_allclose([n, f], [near, far], atol=1e-5)


@pytest.mark.parametrize(
  "origin,direction",
  [
    ((-2.0, 0.0, 0.2), (-1.0, 0.0, 0.0)),  # pointing straight away from the box
    ((-2.0, 0.0, 0.2), (-0.6, 0.0, -0.8)),
    ((-2.0, 0.5, 0.2), (1.0, 0.0, 0.0)),  # parallel to a slab it is outside of
    ((0.0, 0.0, 3.0), (0.0, 0.6, 0.8)),
  ],
)
def test_box_bounds_miss(origin, direction):
  """A ray pointing away from (or passing beside) the box has hit False and far > near."""
  d = np.asarray(direction, np.float32)
  d /= np.linalg.norm(d)
  n, f, hit = box_bounds(
    jnp.asarray(origin), jnp.asarray(d), jnp.asarray(BOX_LO), jnp.asarray(BOX_HI)
  )
  assert not bool(hit)
  assert np.isfinite(n) and np.isfinite(f) and float(f) > float(n)


@pytest.mark.parametrize("direction", [(1.0, 0.0, 0.0), (1.0, -1e-12, 0.0), (1.0, 1e-12, 0.0)])
def test_box_bounds_miss_placeholder_interval_is_non_empty(direction):
  """A ray parallel to the y slab but outside it (o_y = -0.5 < lo_y) misses; box_bounds means to
  return the small placeholder interval far = near + 1e-3 for misses, so far > near must hold.

  Exposes a bug: for a miss, near is kept as the slab maximum, which here is huge (the 1e-9 guard
  on |d| makes the y slab t in [0.3e9, 0.7e9]; with d_y = 1e-12 it is 3e11), and in float32
  3e8 + 1e-3 == 3e8: far == near, an empty interval ~3e8 away from the camera.
  """
  n, f, hit = box_bounds(
    jnp.asarray([-2.0, -0.5, 0.2]),
    jnp.asarray(direction, jnp.float32),
    jnp.asarray(BOX_LO),
    jnp.asarray(BOX_HI),
  )
  assert not bool(hit)
  assert np.isfinite(n) and np.isfinite(f)
  assert float(f) > float(n), f"missed ray got near={float(n)}, far={float(f)}"


def test_make_rays_from_camera_pointing_away_miss():
  """A camera outside the box looking away from it gets hit False on every ray."""
  pos = np.array([2.0, 0.0, 0.2], np.float32)
  c2w = _look_at_c2w(pos, pos + np.array([1.0, 0.0, 0.0]))
  K = _intrinsics(20.0, 16, 16)
  uv = np.stack(np.meshgrid(np.arange(16) + 0.5, np.arange(16) + 0.5), -1).astype(np.float32)
  rays = make_rays(
    jnp.asarray(uv), jnp.asarray(K), jnp.asarray(c2w), jnp.asarray(BOX_LO), jnp.asarray(BOX_HI)
  )
  assert rays.hit.shape == (16, 16)
  assert not np.any(rays.hit)


def _random_rotation(rng):
  q, r = np.linalg.qr(rng.normal(size=(3, 3)))
  q = q * np.sign(np.diag(r))
  if np.linalg.det(q) < 0:
    q[:, 0] = -q[:, 0]
  return q


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pixel_directions(seed):
  """Unit length; the principal point looks along -c2w[:3, 2]; u grows along the camera's +x and
  v along its -y (v down); and each direction re-projects (numpy pinhole) onto its own pixel."""
  rng = np.random.default_rng(seed)
  c2w = np.eye(4, dtype=np.float32)
  c2w[:3, :3] = _random_rotation(rng)
  c2w[:3, 3] = rng.normal(size=3)
  K = np.array([[35.0, 0.0, 20.0], [0.0, 30.0, 14.0], [0.0, 0.0, 1.0]], np.float32)  # fx != fy
  uv = rng.uniform(0.0, 40.0, (50, 2)).astype(np.float32)
  d = np.asarray(pixel_directions(jnp.asarray(uv), jnp.asarray(K), jnp.asarray(c2w)), np.float64)
  assert d.shape == (50, 3)
  np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-6)

  centre = np.asarray(pixel_directions(jnp.asarray(K[:2, 2]), jnp.asarray(K), jnp.asarray(c2w)))
  np.testing.assert_allclose(centre, -c2w[:3, 2], atol=1e-6)

  R = c2w[:3, :3].astype(np.float64)
  local = d @ R  # world -> camera axes (x right, y up, z backwards)
  assert np.all(local[:, 2] < 0)  # in front of the camera
  assert np.all(np.sign(local[:, 0]) == np.sign(uv[:, 0] - K[0, 2]))
  assert np.all(np.sign(local[:, 1]) == -np.sign(uv[:, 1] - K[1, 2]))
  for k in range(len(uv)):
    x, y, z = local[k]
    u = K[0, 0] * x / -z + K[0, 2]
    v = -K[1, 1] * y / -z + K[1, 2]
    np.testing.assert_allclose([u, v], uv[k], atol=1e-3)


# ----------------------------------------------------------------------------- sample_pdf


def _random_bins_and_weights(rng, batch, num_bins):
  bins = np.sort(rng.uniform(0.5, 3.0, batch + (num_bins + 1,)), axis=-1).astype(np.float32)
  weights = rng.uniform(0.0, 1.0, batch + (num_bins,))
  weights[rng.uniform(size=weights.shape) < 0.3] = 0.0
  return bins, weights.astype(np.float32)


@pytest.mark.parametrize("batch", [(), (2, 3)])
@pytest.mark.parametrize("use_key", [False, True])
def test_sample_pdf_inside_bins(batch, use_key):
  """Shape (..., n), finite, inside [bins[0], bins[-1]] (also with all-zero weights)."""
  rng = np.random.default_rng(11)
  bins, weights = _random_bins_and_weights(rng, batch, 12)
  key = jax.random.PRNGKey(0) if use_key else None
  for w in (weights, np.zeros_like(weights)):
    t = np.asarray(sample_pdf(key, jnp.asarray(bins), jnp.asarray(w), 40))
    assert t.shape == batch + (40,)
    assert np.all(np.isfinite(t))
    assert np.all(t >= bins[..., :1] - 1e-6) and np.all(t <= bins[..., -1:] + 1e-6)


@pytest.mark.parametrize("k", [0, 5, 15])
def test_sample_pdf_single_interval(k):
  """All weight in interval k: every sample falls in [bins[k], bins[k+1]] (key=None: exactly;
  with a key: all but a tiny fraction, because each empty interval keeps the 1e-5 weight floor
  that sample_pdf adds against NaNs, i.e. probability 1e-5 / (1 + 16e-5))."""
  rng = np.random.default_rng(12)
  bins, _ = _random_bins_and_weights(rng, (4,), 16)
  weights = np.zeros((4, 16), np.float32)
  weights[:, k] = rng.uniform(0.5, 2.0, 4)
  lo, hi = bins[:, k : k + 1] - 1e-6, bins[:, k + 1 : k + 2] + 1e-6

  t = np.asarray(sample_pdf(None, jnp.asarray(bins), jnp.asarray(weights), 64))
  assert np.all((t >= lo) & (t <= hi))

  t = np.asarray(sample_pdf(jax.random.PRNGKey(1), jnp.asarray(bins), jnp.asarray(weights), 500))
  inside = (t >= lo) & (t <= hi)
  assert np.mean(inside) > 1.0 - 2e-3
  # With weights large against the floor, the leak vanishes.
  t = np.asarray(
    sample_pdf(jax.random.PRNGKey(1), jnp.asarray(bins), jnp.asarray(1e4 * weights), 500)
  )
  assert np.all((t >= lo) & (t <= hi))


def test_sample_pdf_deterministic_without_key():
  """key=None: the same samples every call, sorted (inverse cdf at sorted, evenly spaced u)."""
  rng = np.random.default_rng(13)
  bins, weights = _random_bins_and_weights(rng, (4,), 16)
  a = np.asarray(sample_pdf(None, jnp.asarray(bins), jnp.asarray(weights), 64))
  b = np.asarray(sample_pdf(None, jnp.asarray(bins), jnp.asarray(weights), 64))
  np.testing.assert_array_equal(a, b)
  assert np.all(np.diff(a, axis=-1) >= 0.0)
  c = np.asarray(sample_pdf(jax.random.PRNGKey(0), jnp.asarray(bins), jnp.asarray(weights), 64))
  assert not np.allclose(a, c)


def test_sample_pdf_histogram_matches_weights():
  """Many random samples: the fraction in each interval equals the normalised (floored) weight
  within 0.5%, and the empirical cdf at arbitrary points equals the piecewise-linear cdf (so the
  samples are uniform within each interval)."""
  rng = np.random.default_rng(14)
  num_bins, rays, n = 8, 64, 4096
  bins = np.sort(rng.uniform(0.0, 4.0, num_bins + 1)).astype(np.float32)
  weights = np.array([0.1, 0.0, 2.0, 0.5, 0.0, 1.2, 0.3, 0.9], np.float32)
  t = np.asarray(
    sample_pdf(
      jax.random.PRNGKey(2),
      jnp.asarray(np.tile(bins, (rays, 1))),
      jnp.asarray(np.tile(weights, (rays, 1))),
      n,
    ),
    np.float64,
  ).ravel()

  w = weights.astype(np.float64) + 1e-5
  pdf = w / w.sum()
  counts, _ = np.histogram(t, bins=bins.astype(np.float64))
  np.testing.assert_allclose(counts / len(t), pdf, atol=5e-3)

  cdf = np.concatenate([[0.0], np.cumsum(pdf)])
  points = rng.uniform(bins[0], bins[-1], 20)
  empirical = np.array([np.mean(t <= p) for p in points])
  np.testing.assert_allclose(empirical, np.interp(points, bins, cdf), atol=5e-3)


@pytest.mark.parametrize("use_key", [False, True])
def test_sample_pdf_has_no_gradient(use_key):
  """The samples are stop_gradient'ed: d(sum of samples)/d(weights) (and d/d(bins)) is zero."""
  rng = np.random.default_rng(15)
  bins, weights = _random_bins_and_weights(rng, (4,), 10)
  key = jax.random.PRNGKey(3) if use_key else None
  f = lambda b, w: jnp.sum(rays_lib.sample_pdf(key, b, w, 16) ** 2)  # noqa: E731
  g_bins, g_w = jax.jit(jax.grad(f, argnums=(0, 1)))(jnp.asarray(bins), jnp.asarray(weights))
  np.testing.assert_array_equal(g_w, 0.0)
  np.testing.assert_array_equal(g_bins, 0.0)


def _ref_sample_pdf(u, bins, weights):
  """NeRF's inverse-cdf sampling at given u, one ray at a time in float64 (np.searchsorted)."""
  w = weights.astype(np.float64) + 1e-5
  cdf = np.concatenate([[0.0], np.minimum(1.0, np.cumsum(w / w.sum()))])
  out = []
  for v in u:
    i = np.searchsorted(cdf, v, side="right")
    lo, hi = max(i - 1, 0), min(i, len(cdf) - 1)
    t = (v - cdf[lo]) / (cdf[hi] - cdf[lo]) if cdf[hi] - cdf[lo] > 1e-9 else 0.0
    out.append(bins[lo] + np.clip(t, 0.0, 1.0) * (bins[hi] - bins[lo]))
  return np.array(out)


def test_sample_pdf_matches_a_numpy_inverse_cdf():
  """The counting search (entries of the cdf <= u) lands in np.searchsorted's interval: the same
  samples as a float64 inverse cdf, with the evenly spaced u of key=None."""
  rng = np.random.default_rng(16)
  bins, weights = _random_bins_and_weights(rng, (5,), 20)
  got = np.asarray(sample_pdf(None, jnp.asarray(bins), jnp.asarray(weights), 33))
  u = np.linspace(0.0, 1.0, 35)[1:-1]
  want = np.stack([_ref_sample_pdf(u, b, w) for b, w in zip(bins, weights)])
  np.testing.assert_allclose(got, want, atol=2e-5)


def test_sort_samples_permutes_values_with_their_distances():
  rng = np.random.default_rng(17)
  s = rng.uniform(0, 1, (3, 4, 9)).astype(np.float32)
  sigma = rng.uniform(0, 5, (3, 4, 9)).astype(np.float32)
  rgb = rng.uniform(0, 1, (3, 4, 9, 3)).astype(np.float32)
  got_s, got_sigma, got_rgb = jax.jit(rays_lib.sort_samples)(s, sigma, rgb)
  order = np.argsort(s, axis=-1)
  np.testing.assert_array_equal(got_s, np.take_along_axis(s, order, -1))
  np.testing.assert_array_equal(got_sigma, np.take_along_axis(sigma, order, -1))
  np.testing.assert_array_equal(got_rgb, np.take_along_axis(rgb, order[..., None], -2))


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
