"""Encoders and fields: spatial softmax, unprojection, local-encoding invariance, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpnerf_jax.config import FieldConfig
from kpnerf_jax.envs.camera import Camera, camera_matrices, look_at, project
from kpnerf_jax.models.encoder import KeypointEncoder, heatmap_spread, spatial_softmax
from kpnerf_jax.models.fields import MODELS, Field
from kpnerf_jax.models.scene import SceneModel
from kpnerf_jax.render.rays import make_rays


def _camera(size=32):
  pos = jnp.array([0.0, -0.55, 0.5])
  cam = Camera(pos=pos, xmat=look_at(pos, jnp.array([0.0, 0.0, 0.05])), fovy=jnp.asarray(45.0))
  return camera_matrices(cam, size, size)


@pytest.mark.parametrize("row,col", [(0, 0), (5, 11), (15, 3), (7, 7)])
def test_spatial_softmax_of_a_delta_returns_its_location(row, col):
  logits = jnp.full((16, 16, 2), -1e4).at[row, col, 0].set(0.0).at[3, 9, 1].set(0.0)
  heat, uv = spatial_softmax(logits)
  np.testing.assert_allclose(np.asarray(uv[0]), [col + 0.5, row + 0.5], atol=1e-4)
  np.testing.assert_allclose(np.asarray(uv[1]), [9.5, 3.5], atol=1e-4)
  np.testing.assert_allclose(np.asarray(heat.sum(axis=(0, 1))), 1.0, atol=1e-5)


def test_heatmap_spread_against_numpy_and_known_maps():
  """sqrt(Var u + Var v) in map units: a numpy re-derivation on random heatmaps; a delta gives 0,
  a uniform 16 x 16 map sqrt((1 - 1/256) / 6), two equal peaks half a map apart 0.25; the
  gradient is finite at a delta."""
  logits = jax.random.normal(jax.random.PRNGKey(0), (3, 12, 16, 4)) * 3
  heat, _ = spatial_softmax(logits)
  h = np.asarray(heat, np.float64)
  u = (np.arange(16) + 0.5) / 16
  v = (np.arange(12) + 0.5) / 12
  U, V = np.meshgrid(u, v)  # (12, 16)
  mu = np.einsum("nhwk,hw->nk", h, U)
  mv = np.einsum("nhwk,hw->nk", h, V)
  ref = np.sqrt(
    np.einsum(
      "nhwk,nkhw->nk",
      h,
      (U[None, None] - mu[..., None, None]) ** 2 + (V[None, None] - mv[..., None, None]) ** 2,
    )
  )
  np.testing.assert_allclose(np.asarray(heatmap_spread(heat)), ref, rtol=1e-4)
  known = np.zeros((16, 16, 3), np.float32)
  known[5, 9, 0] = 1.0
  known[:, :, 1] = 1.0 / 256
  known[8, 2, 2] = known[8, 10, 2] = 0.5
  np.testing.assert_allclose(
    np.asarray(heatmap_spread(jnp.asarray(known))),
    [0.0, np.sqrt((1 - 1 / 256) / 6), 0.25],
    atol=2e-5,
  )
  delta = jnp.full((16, 16, 1), -1e4).at[4, 4, 0].set(0.0)
  g = jax.grad(lambda l: jnp.sum(heatmap_spread(spatial_softmax(l)[0]) ** 2))(delta)
  assert np.all(np.isfinite(np.asarray(g)))


def test_keypoints_project_back_to_their_pixels_and_depths():
  K, c2w = _camera()
  enc = KeypointEncoder(num_keypoints=6, features=(8, 8), strides=(1, 2))
  image = jax.random.uniform(jax.random.PRNGKey(0), (32, 32, 3))
  params = enc.init(jax.random.PRNGKey(1), image, K, c2w)
  out = enc.apply(params, image, K, c2w)
  assert (
    out["keypoints"].shape == (6, 3) and out["uv"].shape == (6, 2) and out["spread"].shape == (6,)
  )
  uv, depth = project(out["keypoints"], K, c2w)
  np.testing.assert_allclose(np.asarray(uv), np.asarray(out["uv"]), atol=1e-3)
  np.testing.assert_allclose(np.asarray(depth), np.asarray(out["depth"]), atol=1e-5)
  assert np.all((np.asarray(out["uv"]) >= 0) & (np.asarray(out["uv"]) <= 32))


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


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("n_fine", [0, 8])
def test_scene_model_renders_and_has_finite_gradients(model, n_fine):
  cfg = FieldConfig(
    model=model,
    width=32,
    depth=2,
    pos_freqs=2,
    kp_freqs=2,
    view_freqs=1,
    encoder_features=(8, 8),
    encoder_strides=(1, 2),
    n_samples=8,
    n_fine=n_fine,
  )
  sm = SceneModel(cfg)
  K, c2w = _camera(16)
  image = jax.random.uniform(jax.random.PRNGKey(0), (16, 16, 3))
  uv = jax.random.uniform(jax.random.PRNGKey(1), (20, 2), minval=0, maxval=16)
  rays = make_rays(uv, K, c2w, jnp.asarray(cfg.box_lo), jnp.asarray(cfg.box_hi))
  robot = jnp.array([0.05, -0.02, 0.1])  # the fingertip: read by kpnerf_robot, ignored by others
  params = sm.init(jax.random.PRNGKey(2), image, K, c2w, rays, None, robot)

  def loss(p):
    out = sm.apply(p, image, K, c2w, rays, jax.random.PRNGKey(3), robot)
    return sum(jnp.mean(o.rgb) for o in out.values())

  val, grads = jax.value_and_grad(loss)(params)
  assert np.isfinite(float(val))
  assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree.leaves(grads))
  enc_grads = grads["params"]["encoder"]
  assert max(float(jnp.abs(g).max()) for g in jax.tree.leaves(enc_grads)) > 0  # the encoder learns
  out = sm.apply(params, image, K, c2w, rays, None, robot)
  assert set(out) == ({"coarse", "fine"} if n_fine else {"coarse"})
  assert out["coarse"].rgb.shape == (20, 3)


def test_robot_model_conditions_on_learned_keypoints_and_the_robot_points():
  """kpnerf_robot's condition: the k learned keypoints, then the fingertip plus each robot offset,
  all normalised to the scene box; the dynamics' flat z (learned keypoints, then the fingertip)
  gives the same condition back (`train.dynamics.condition`)."""
  from kpnerf_jax.models.scene import robot_points
  from kpnerf_jax.train import dynamics as dyn_lib

  cfg = FieldConfig(
    model="kpnerf_robot", width=16, depth=2, encoder_features=(8,), encoder_strides=(2,)
  )
  sm = SceneModel(cfg)
  K, c2w = _camera(16)
  image = jax.random.uniform(jax.random.PRNGKey(0), (16, 16, 3))
  hand = jnp.array([0.1, -0.05, 0.12])
  params = sm.init(jax.random.PRNGKey(1), image, K, c2w, method=SceneModel.encode, robot=hand)
  out = sm.apply(params, image, K, c2w, hand, method=SceneModel.encode)
  want_robot = np.asarray(hand)[None] + np.asarray(cfg.robot_offsets)
  np.testing.assert_allclose(np.asarray(out["robot_points"]), want_robot, atol=1e-6)
  np.testing.assert_allclose(
    np.asarray(robot_points(hand, cfg.robot_offsets)), want_robot, atol=1e-6
  )
  lo, hi = np.asarray(cfg.box_lo), np.asarray(cfg.box_hi)
  pts = np.concatenate([np.asarray(out["keypoints"]), want_robot])
  np.testing.assert_allclose(
    np.asarray(out["cond"]), (pts - (lo + hi) / 2) / ((hi - lo) / 2), atol=1e-5
  )
  assert out["keypoints"].shape == (cfg.num_keypoints, 3)
  z = dyn_lib.encode_fn(sm)(params, image, K, c2w, hand)
  assert z.shape == (3 * cfg.num_keypoints + 3,)
  np.testing.assert_allclose(np.asarray(z[-3:]), np.asarray(hand))
  np.testing.assert_allclose(
    np.asarray(dyn_lib.condition(sm, z)), np.asarray(out["cond"]), atol=1e-5
  )
  with pytest.raises(ValueError, match="robot"):
    sm.apply(params, image, K, c2w, method=SceneModel.encode)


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


def _small_scene(sampler="hierarchical", model="kpnerf", **over):
  cfg = FieldConfig(
    model=model,
    width=32,
    depth=2,
    pos_freqs=2,
    kp_freqs=2,
    view_freqs=1,
    encoder_features=(8, 8),
    encoder_strides=(1, 2),
    n_samples=8,
    n_fine=12,
    sampler=sampler,
    proposal_width=16,
    proposal_depth=2,
    **over,
  )
  sm = SceneModel(cfg)
  K, c2w = _camera(16)
  image = jax.random.uniform(jax.random.PRNGKey(0), (16, 16, 3))
  uv = jax.random.uniform(jax.random.PRNGKey(1), (20, 2), minval=0, maxval=16)
  rays = make_rays(uv, K, c2w, jnp.asarray(cfg.box_lo), jnp.asarray(cfg.box_hi))
  robot = jnp.array([0.05, -0.02, 0.1])
  params = sm.init(jax.random.PRNGKey(2), image, K, c2w, rays, None, robot)
  return cfg, sm, params, (image, K, c2w, rays, robot)


@pytest.mark.parametrize("model", ["kpnerf", "nerf"])
def test_fine_pass_reuses_the_coarse_points_values(model):
  """Hierarchical sampling re-derived the long way: the field evaluated again at every point of
  the fine pass (the stratified ones and the resampled ones, sorted), composited. The render,
  which evaluates the field only at the resampled points and takes the coarse pass's values at
  the others, gives the same composites and the same gradients."""
  from kpnerf_jax.render.rays import sample_pdf, stratified_samples
  from kpnerf_jax.render.volume import composite

  cfg, sm, params, (image, K, c2w, rays, robot) = _small_scene(model=model)
  key = jax.random.PRNGKey(3)
  field = sm.bind(params).field  # the same module, parameters bound

  def long_way(p):
    cond = sm.apply(p, image, K, c2w, robot, method=SceneModel.encode)["cond"]
    bg = jnp.asarray(sm.background)

    def shade(s):
      x = rays.origins[:, None] + s[..., None] * rays.directions[:, None]
      x = sm.apply(p, x, method=SceneModel.normalise)
      d = jnp.broadcast_to(rays.directions[:, None], x.shape)
      sigma, rgb = field.clone(parent=None).apply(
        {"params": p["params"]["field"]}, x.reshape(-1, 3), d.reshape(-1, 3), cond
      )
      sigma = jnp.where(rays.hit[:, None], sigma.reshape(s.shape), 0.0)
      return composite(sigma, rgb.reshape(s.shape + (3,)), s, rays.far, bg)

    k1, k2 = jax.random.split(key)
    s = stratified_samples(k1, rays.near, rays.far, cfg.n_samples)
    coarse = shade(s)
    mids = 0.5 * (s[:, 1:] + s[:, :-1])
    bins = jnp.concatenate([rays.near[:, None], mids, rays.far[:, None]], -1)
    s_fine = sample_pdf(k2, bins, coarse.weights, cfg.n_fine)
    return {"coarse": coarse, "fine": shade(jnp.sort(jnp.concatenate([s, s_fine], -1), -1))}

  def short_way(p):
    return sm.apply(p, image, K, c2w, rays, key, robot)

  got, want = jax.jit(short_way)(params), jax.jit(long_way)(params)
  for name in ("coarse", "fine"):
    for f in ("rgb", "weights", "depth"):
      np.testing.assert_allclose(
        np.asarray(getattr(got[name], f)), np.asarray(getattr(want[name], f)), atol=2e-6
      )
  assert float(jnp.max(got["fine"].weights)) > 1e-3  # not a vacuous comparison
  scalar = lambda fn: lambda p: sum(jnp.sum(o.rgb**2) + jnp.sum(o.depth) for o in fn(p).values())
  g_got, g_want = (
    jax.jit(jax.grad(scalar(short_way)))(params),
    jax.jit(jax.grad(scalar(long_way)))(params),
  )
  flat_got, flat_want = jax.tree.leaves(g_got), jax.tree.leaves(g_want)
  for a, b in zip(flat_got, flat_want):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)


def _rows_into(jaxpr, rhs_shape) -> int:
  """Rows (points) multiplied by a (K, N) = rhs_shape matrix in a jaxpr, nested ones included."""
  total = 0
  for eqn in jaxpr.eqns:
    if eqn.primitive.name == "dot_general" and tuple(eqn.invars[1].aval.shape) == rhs_shape:
      total += int(np.prod(eqn.invars[0].aval.shape[:-1]))
    for v in eqn.params.values():
      for sub in v if isinstance(v, (list, tuple)) else [v]:
        inner = getattr(sub, "jaxpr", sub)
        if hasattr(inner, "eqns"):
          total += _rows_into(inner, rhs_shape)
  return total


@pytest.mark.parametrize("sampler", ["hierarchical", "proposal"])
def test_the_field_and_the_proposal_evaluate_the_configured_points(sampler):
  """Counted in the traced program, by the rows that meet the density heads (field: 32 -> 1,
  proposal: 16 -> 1): hierarchical, the field at n_samples + n_fine = 20 points a ray and no
  proposal; proposal, the field at n_fine = 12 points a ray and the proposal MLP at the
  n_samples = 8 stratified ones (`points_per_ray`)."""
  from kpnerf_jax.models.scene import points_per_ray

  cfg, sm, params, (image, K, c2w, rays, robot) = _small_scene(sampler)
  jaxpr = jax.make_jaxpr(lambda p: sm.apply(p, image, K, c2w, rays, jax.random.PRNGKey(3), robot))(
    params
  ).jaxpr
  want = {"hierarchical": (20, 0), "proposal": (12, 8)}[sampler]
  assert (_rows_into(jaxpr, (32, 1)) // 20, _rows_into(jaxpr, (16, 1)) // 20) == want
  assert (_rows_into(jaxpr, (32, 1)), _rows_into(jaxpr, (16, 1))) == (20 * want[0], 20 * want[1])
  assert points_per_ray(cfg) == {"field": want[0], "proposal": want[1]}


@pytest.mark.parametrize("model", ["kpnerf", "nerf", "kpnerf_robot"])
def test_proposal_sampler_gradients_stay_apart(model):
  """The proposal sampler: finite composites and gradients; the photometric loss (eq. 5) of the
  fine composite trains the encoder and the field and never the proposal MLP (its samples are
  stop-gradient'ed); the interlevel loss trains the proposal MLP alone (the field's weights and
  the condition are held fixed)."""
  cfg, sm, params, (image, K, c2w, rays, robot) = _small_scene("proposal", model=model)
  assert set(params["params"]) == {"encoder", "field", "proposal"}
  out = sm.apply(params, image, K, c2w, rays, jax.random.PRNGKey(3), robot)
  assert set(out) == {"fine", "interlevel"} and out["interlevel"].shape == (20,)
  assert out["fine"].rgb.shape == (20, 3) and np.all(np.isfinite(np.asarray(out["fine"].rgb)))
  assert np.all(np.asarray(out["interlevel"]) >= 0)

  def parts(p):
    o = sm.apply(p, image, K, c2w, rays, jax.random.PRNGKey(3), robot)
    return jnp.mean(o["fine"].rgb ** 2), jnp.mean(o["interlevel"])

  g_photo = jax.grad(lambda p: parts(p)[0])(params)["params"]
  g_inter = jax.grad(lambda p: parts(p)[1])(params)["params"]
  biggest = lambda t: max(float(jnp.abs(g).max()) for g in jax.tree.leaves(t))
  for g in (g_photo, g_inter):
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(g))
  assert biggest(g_photo["field"]) > 0 and biggest(g_photo["encoder"]) > 0
  assert biggest(g_photo["proposal"]) == 0
  assert biggest(g_inter["proposal"]) > 0
  assert biggest(g_inter["field"]) == 0 and biggest(g_inter["encoder"]) == 0
  # Deterministic without a key, and the evaluation render is the fine composite.
  a = sm.apply(params, image, K, c2w, rays, None, robot)["fine"].rgb
  b = sm.apply(params, image, K, c2w, rays, None, robot)["fine"].rgb
  np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_bf16_encoder_keypoints_within_a_pixel_of_float32():
  """`encoder_bf16` (set by --bf16): the backbone's convolutions in bfloat16, the heads and the
  spatial softmax in float32. Same parameters, same image: keypoints within 0.05 px and 1 mm of
  depth of the float32 encoder's (the stated tolerance), and different (the flag acts)."""
  K, c2w = _camera(32)
  image = jax.random.uniform(jax.random.PRNGKey(0), (32, 32, 3))
  enc32 = KeypointEncoder(num_keypoints=6, features=(16, 16, 32), strides=(1, 2, 1))
  enc16 = enc32.clone(dtype=jnp.bfloat16)
  params = enc32.init(jax.random.PRNGKey(1), image, K, c2w)
  # A depth head that is not zero (its initial value), so depth differences can show.
  params = jax.tree_util.tree_map_with_path(
    lambda path, p: p + 0.05 if "depth" in jax.tree_util.keystr(path) else p, params
  )
  a, b = enc32.apply(params, image, K, c2w), enc16.apply(params, image, K, c2w)
  du = np.abs(np.asarray(a["uv"]) - np.asarray(b["uv"])).max()
  dz = np.abs(np.asarray(a["depth"]) - np.asarray(b["depth"])).max()
  assert 0 < du < 0.05 and dz < 1e-3, (du, dz)
  assert b["keypoints"].dtype == jnp.float32
