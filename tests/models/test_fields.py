"""The fields (models/fields.py): local-encoding invariance, trunks, gradients, locality,
PartsDense, one direction per ray."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpnerf_jax.models.fields import Field


def _field_and_params(kind, use_position=True, cond_dim=None):
  field = Field(
    kind=kind, width=32, depth=4, pos_freqs=3, kp_freqs=2, view_freqs=1, use_position=use_position
  )
  x = jax.random.uniform(jax.random.PRNGKey(0), (50, 3), minval=-1, maxval=1)
  d = jax.random.normal(jax.random.PRNGKey(1), (50, 3))
  d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
  cond = (
    jax.random.uniform(jax.random.PRNGKey(2), (6, 3), minval=-1, maxval=1)
    if cond_dim is None
    else jax.random.normal(jax.random.PRNGKey(2), (cond_dim,))
  )
  return field, field.init(jax.random.PRNGKey(3), x, d, cond), x, d, cond


def test_local_encoding_is_invariant_to_a_common_shift():
  """Moving every keypoint and every sample point by one offset leaves kpnerf's output
  unchanged when only the local encoding {x - kp_i} (eq. 6) carries position."""
  field, params, x, d, kp = _field_and_params("kpnerf", use_position=False)
  shift = jnp.array([0.3, -0.2, 0.1])
  s0, c0 = field.apply(params, x, d, kp)
  s1, c1 = field.apply(params, x + shift, d, kp + shift)
  np.testing.assert_allclose(np.asarray(s0), np.asarray(s1), rtol=1e-4, atol=1e-5)
  np.testing.assert_allclose(np.asarray(c0), np.asarray(c1), rtol=1e-4, atol=1e-5)
  # With x as an input too (eq. 6 as written), the same shift does change the output,
  field_x, params_x, *_ = _field_and_params("kpnerf")
  a, _ = field_x.apply(params_x, x, d, kp)
  b, _ = field_x.apply(params_x, x + shift, d, kp + shift)
  assert np.abs(np.asarray(a - b)).max() > 1e-4
  # and moving the keypoints alone changes kpnerf's output.
  s3, _ = field.apply(params, x, d, kp + shift)
  assert np.abs(np.asarray(s3 - s0)).max() > 1e-4


@pytest.mark.parametrize(
  "kind,cond_dim", [("kpnerf", None), ("kpnerf_nolocal", None), ("nerf", 128), ("nerf_lowdim", 18)]
)
def test_fields_have_the_same_trunk_and_finite_gradients(kind, cond_dim):
  field, params, x, d, cond = _field_and_params(kind, cond_dim=cond_dim)
  sigma, rgb = field.apply(params, x, d, cond)
  assert sigma.shape == (50,) and rgb.shape == (50, 3)
  assert np.all(np.asarray(sigma) >= 0) and np.all((np.asarray(rgb) >= 0) & (np.asarray(rgb) <= 1))
  widths = [params["params"][f"trunk_{i}"]["kernel"].shape[1] for i in range(4)]
  assert widths == [32] * 4
  grads = jax.grad(
    lambda p, c: jnp.sum(field.apply(p, x, d, c)[0]) + jnp.sum(field.apply(p, x, d, c)[1]),
    argnums=(0, 1),
  )(params, cond)
  assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree.leaves(grads))
  assert np.abs(np.asarray(grads[1])).max() > 0  # the condition reaches the output


@pytest.mark.parametrize("radius", [0.0, 0.1, 0.4])
def test_locality_scales_each_keypoints_local_encoding_by_a_gaussian(radius):
  """field_inputs with locality r: keypoint i's positionally encoded offset times
  exp(-|x - kp_i|^2 / (2 r^2)) (a numpy re-derivation); r = 0 is the paper's eq. (6) input."""
  from kpnerf_jax.models.fields import field_inputs

  rng = np.random.default_rng(0)
  x = rng.uniform(-1, 1, (5, 3)).astype(np.float32)
  kp = rng.uniform(-1, 1, (4, 3)).astype(np.float32)
  got = np.asarray(field_inputs("kpnerf", jnp.asarray(x), jnp.asarray(kp), 2, 3, True, radius))
  local = 0.5 * (x[:, None] - kp[None])  # (P, k, 3), halved as in field_inputs
  freqs = 2.0 ** np.arange(3) * np.pi
  # positional_encoding's layout: [x, sin(every frequency x dim), cos(every frequency x dim)]
  sin = np.concatenate([np.sin(local * f) for f in freqs], -1)
  cos = np.concatenate([np.cos(local * f) for f in freqs], -1)
  enc = np.concatenate([local, sin, cos], -1)  # (P, k, 21)
  if radius:
    w = np.exp(-np.sum((x[:, None] - kp[None]) ** 2, -1) / (2 * radius**2))
    enc = enc * w[..., None]
  xs = np.concatenate(
    [x]
    + [np.sin(x * f) for f in 2.0 ** np.arange(2) * np.pi]
    + [np.cos(x * f) for f in 2.0 ** np.arange(2) * np.pi],
    -1,
  )
  np.testing.assert_allclose(got[:, : xs.shape[1]], xs, atol=1e-5)
  np.testing.assert_allclose(got[:, xs.shape[1] :], enc.reshape(5, -1), atol=1e-5)


def test_parts_dense_is_dense_of_the_concatenation():
  """PartsDense over parts that broadcast (per point, per ray, per scene): nn.Dense's parameters
  (same names, shapes and initial values) and, to rounding, nn.Dense of the broadcast
  concatenation (a float64 numpy product); bfloat16 within its rounding."""
  import flax.linen as nn

  from kpnerf_jax.models.fields import PartsDense

  rng = np.random.default_rng(0)
  a = rng.normal(size=(4, 6, 5)).astype(np.float32)  # per point
  b = rng.normal(size=(4, 6, 3)).astype(np.float32)  # per point
  c = rng.normal(size=(4, 1, 2)).astype(np.float32)  # per ray
  e = rng.normal(size=(7,)).astype(np.float32)  # per scene
  parts = [jnp.asarray(p) for p in (a, b, c, e)]
  cat = np.concatenate([np.broadcast_to(p, (4, 6, p.shape[-1])) for p in (a, b, c, e)], -1)
  layer = PartsDense(8)
  params = layer.init(jax.random.PRNGKey(1), *parts)
  dense_params = nn.Dense(8).init(jax.random.PRNGKey(1), jnp.asarray(cat))
  jax.tree.map(np.testing.assert_array_equal, params, dense_params)
  params = jax.tree.map(lambda p: p + 0.1, params)  # a non-zero bias too
  kernel, bias = (np.asarray(params["params"][k], np.float64) for k in ("kernel", "bias"))
  want = cat.astype(np.float64) @ kernel + bias
  got = layer.apply(params, *parts)
  assert got.shape == (4, 6, 8)
  np.testing.assert_allclose(np.asarray(got), want, atol=1e-5)
  got16 = PartsDense(8, dtype=jnp.bfloat16).apply(params, *parts)
  assert got16.dtype == jnp.bfloat16
  np.testing.assert_allclose(np.asarray(got16, np.float64), want, atol=0.05 * np.abs(want).max())


@pytest.mark.parametrize(
  "kind,cond_dim", [("kpnerf", None), ("nerf", 128), ("kpnerf_nolocal", None)]
)
def test_field_takes_one_direction_per_ray(kind, cond_dim):
  """x (R, N, 3) with d (R, 1, 3) gives what the field gives per point with d repeated: the
  view encoding (and the scene's part of the input) multiplied once gives the same numbers."""
  field, params, *_, cond = _field_and_params(kind, cond_dim=cond_dim)
  x = jax.random.uniform(jax.random.PRNGKey(5), (5, 7, 3), minval=-1, maxval=1)
  d = jax.random.normal(jax.random.PRNGKey(6), (5, 1, 3))
  d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
  sigma, rgb = field.apply(params, x, d, cond)
  assert sigma.shape == (5, 7) and rgb.shape == (5, 7, 3)
  flat_s, flat_c = field.apply(
    params, x.reshape(-1, 3), jnp.broadcast_to(d, x.shape).reshape(-1, 3), cond
  )
  np.testing.assert_allclose(np.asarray(sigma).ravel(), np.asarray(flat_s), rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(np.asarray(rgb).reshape(-1, 3), np.asarray(flat_c), atol=1e-6)


@pytest.mark.slow  # compiles train steps of its own (10-20 s on 2 cores)
@pytest.mark.parametrize("remat", ["trunk", "trunk_dots"])
def test_remat_of_the_trunk_changes_neither_values_gradients_nor_parameters(remat):
  """`FieldConfig.remat` (Field.remat): the trunk under jax.checkpoint has the same parameter tree
  (names, shapes, initial values: a checkpoint of either loads in the other), the same outputs
  and the same gradients (to float rounding) as without, in float32 and bfloat16; the jaxpr of
  its gradient holds the checkpoint, so the option does act."""
  from kpnerf_jax.config import FieldConfig
  from kpnerf_jax.models.fields import REMAT_POLICIES

  assert tuple(REMAT_POLICIES) == FieldConfig.REMATS and remat in REMAT_POLICIES
  x = jax.random.uniform(jax.random.PRNGKey(0), (6, 5, 3), minval=-1, maxval=1)
  d = jax.random.normal(jax.random.PRNGKey(1), (6, 1, 3))
  d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
  kp = jax.random.uniform(jax.random.PRNGKey(2), (6, 3), minval=-1, maxval=1)
  for dtype in (jnp.float32, jnp.bfloat16):
    kw = dict(kind="kpnerf", width=32, depth=4, pos_freqs=3, kp_freqs=2, view_freqs=1, dtype=dtype)
    plain, rematted = Field(**kw), Field(**kw, remat=remat)
    p0 = plain.init(jax.random.PRNGKey(3), x, d, kp)
    p1 = rematted.init(jax.random.PRNGKey(3), x, d, kp)
    assert jax.tree_util.tree_structure(p0) == jax.tree_util.tree_structure(p1)
    jax.tree.map(np.testing.assert_array_equal, p0, p1)

    def loss(field, params, kp):
      sigma, rgb = field.apply(params, x, d, kp)
      return jnp.mean(sigma**2) + jnp.mean((rgb - 0.3) ** 2)

    l0, g0 = jax.value_and_grad(lambda p, k: loss(plain, p, k), argnums=(0, 1))(p0, kp)
    l1, g1 = jax.value_and_grad(lambda p, k: loss(rematted, p, k), argnums=(0, 1))(p0, kp)
    np.testing.assert_allclose(float(l1), float(l0), rtol=1e-6)
    tol = 1e-5 if dtype == jnp.float32 else 1e-2
    for a, b in zip(jax.tree.leaves(g0), jax.tree.leaves(g1)):
      np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=tol, atol=tol * 1e-2)
    jaxpr = str(jax.make_jaxpr(jax.grad(lambda p: loss(rematted, p, kp)))(p0))
    assert "checkpoint" in jaxpr or "remat" in jaxpr
    assert "checkpoint" not in str(jax.make_jaxpr(jax.grad(lambda p: loss(plain, p, kp)))(p0))
  with pytest.raises(ValueError, match="unknown remat 'all'"):
    Field(width=8, depth=2, remat="all").init(jax.random.PRNGKey(0), x, d, kp)
