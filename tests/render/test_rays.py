"""The ray math (render/rays.py) against numpy: stratified samples, positional encoding, rays
through the scene box, pixel directions, sample_pdf, sort_samples. The references re-derive the
equations with explicit Python loops in float64 and never call the module under test."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpnerf_jax.render import rays as rays_lib

from _helpers import ATOL, RTOL

# Jitted once per shape: eager op-by-op dispatch would compile every primitive separately and
# make this file ~10x slower.
box_bounds = jax.jit(rays_lib.box_bounds)


make_rays = jax.jit(rays_lib.make_rays)


pixel_directions = jax.jit(rays_lib.pixel_directions)


positional_encoding = jax.jit(rays_lib.positional_encoding, static_argnums=(1, 2))


sample_pdf = jax.jit(rays_lib.sample_pdf, static_argnums=3)


stratified_samples = jax.jit(rays_lib.stratified_samples, static_argnums=3)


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
