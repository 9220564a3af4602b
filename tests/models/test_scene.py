"""The scene model (models/scene.py): rendering, gradients, the robot model's condition, the fine
pass and the proposal sampler."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpnerf_jax.config import FieldConfig
from kpnerf_jax.models.fields import MODELS
from kpnerf_jax.models.scene import SceneModel
from kpnerf_jax.render.rays import make_rays

from _helpers import _camera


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


def test_mask_robot_encoder_sees_the_plate_where_the_robot_is():
  """With mask_robot the keypoints do not depend on the masked pixels (whatever they show, the
  encoder sees the plate there) and do on the others; without the mask it refuses."""
  cfg = FieldConfig(
    model="kpnerf", width=16, depth=2, encoder_features=(8,), encoder_strides=(2,), mask_robot=True
  )
  sm = SceneModel(cfg)
  K, c2w = _camera(16)
  k1, k2, k3, k4 = jax.random.split(jax.random.PRNGKey(0), 4)
  image = jax.random.uniform(k1, (16, 16, 3))
  plate = jax.random.uniform(k2, (16, 16, 3))
  mask = jnp.zeros((16, 16), bool).at[4:9, 2:7].set(True)
  params = sm.init(k3, image, K, c2w, None, mask, plate, method=SceneModel.encode)
  kp = lambda im: np.asarray(
    sm.apply(params, im, K, c2w, None, mask, plate, method=SceneModel.encode)["keypoints"]
  )
  other = jax.random.uniform(k4, (16, 16, 3))
  np.testing.assert_array_equal(kp(jnp.where(mask[..., None], other, image)), kp(image))
  np.testing.assert_array_equal(
    kp(jnp.where(mask[..., None], plate, other)), kp(jnp.where(mask[..., None], 0.0, other))
  )
  assert np.abs(kp(jnp.where(mask[..., None], image, other)) - kp(image)).max() > 1e-4
  with pytest.raises(ValueError, match="robot_mask"):
    sm.apply(params, image, K, c2w, method=SceneModel.encode)
