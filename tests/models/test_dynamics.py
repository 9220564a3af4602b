"""F_dyn (eq. 8, models/dynamics.py): the loss and rollout against hand-written loops, the
normaliser."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpnerf_jax.models.dynamics import Dynamics, Normaliser, multistep_loss, predict, rollout
from kpnerf_jax.train import dynamics as dyn_lib

from _helpers import A, D

# --------------------------------------------------------------------------- eq. (8) and rollout


def random_model(seed=0, dim=D, width=16, depth=2):
  """A Dynamics with every parameter random (the zero-initialised last layer too), a random
  normaliser, and a random window."""
  model = Dynamics(dim=dim, width=width, depth=depth)
  params = model.init(jax.random.PRNGKey(seed), jnp.zeros(dim), jnp.zeros(A))
  leaves, tree = jax.tree_util.tree_flatten(params)
  keys = jax.random.split(jax.random.PRNGKey(seed + 1), len(leaves))
  params = jax.tree_util.tree_unflatten(
    tree, [0.4 * jax.random.normal(k, l.shape) for k, l in zip(keys, leaves)]
  )
  rng = np.random.default_rng(seed)
  f = lambda *s: jnp.asarray(rng.normal(size=s), jnp.float32)
  u = lambda *s: jnp.asarray(rng.uniform(0.2, 3.0, size=s), jnp.float32)
  norm = Normaliser(
    z_mean=f(dim), z_std=u(dim), a_mean=f(A), a_std=u(A), dz_mean=0.1 * f(dim), dz_std=u(dim)
  )
  return model, params, norm


def numpy_predict(params, norm, z, a, depth):
  """predict re-derived in numpy (float64): whiten, ReLU MLP, unwhiten the change."""
  p = {
    k: {n: np.asarray(v, np.float64) for n, v in layer.items()}
    for k, layer in params["params"].items()
  }
  n = {
    k: np.asarray(getattr(norm, k), np.float64)
    for k in ("z_mean", "z_std", "a_mean", "a_std", "dz_mean", "dz_std")
  }
  h = np.concatenate([(z - n["z_mean"]) / n["z_std"], (a - n["a_mean"]) / n["a_std"]])
  for i in range(depth):
    h = np.maximum(h @ p[f"hidden_{i}"]["kernel"] + p[f"hidden_{i}"]["bias"], 0.0)
  out = h @ p["out"]["kernel"] + p["out"]["bias"]
  return z + out * n["dz_std"] + n["dz_mean"]


def test_multistep_loss_is_the_sum_of_whitened_squared_errors():
  H, depth = 4, 2
  model, params, norm = random_model(depth=depth)
  rng = np.random.default_rng(5)
  z0, actions, targets = rng.normal(size=D), rng.normal(size=(H, A)), rng.normal(size=(H, D))
  loss, per_step = multistep_loss(
    model,
    params,
    norm,
    jnp.asarray(z0, jnp.float32),
    jnp.asarray(actions, jnp.float32),
    jnp.asarray(targets, jnp.float32),
  )
  z, ref, ref_jax = z0, [], []
  zj = jnp.asarray(z0, jnp.float32)
  for h in range(H):
    z = numpy_predict(params, norm, z, actions[h], depth)
    zj = predict(model, params, norm, zj, jnp.asarray(actions[h], jnp.float32))
    np.testing.assert_allclose(np.asarray(zj), z, rtol=1e-4, atol=1e-4)  # predict itself
    ref.append(np.sum(((z - targets[h]) / np.asarray(norm.z_std, np.float64)) ** 2))
    ref_jax.append(float(jnp.sum(jnp.square((zj - targets[h]) / norm.z_std))))
  assert per_step.shape == (H,) and min(ref) > 0.1  # a non-trivial window
  np.testing.assert_allclose(np.asarray(per_step), ref, rtol=1e-4)
  np.testing.assert_allclose(np.asarray(per_step), ref_jax, rtol=1e-5)
  np.testing.assert_allclose(float(loss), sum(ref), rtol=1e-4)
  # Perturbing one target changes its step's term only.
  bumped = targets.copy()
  bumped[2, 1] += 1.0
  _, per_bumped = multistep_loss(
    model,
    params,
    norm,
    jnp.asarray(z0, jnp.float32),
    jnp.asarray(actions, jnp.float32),
    jnp.asarray(bumped, jnp.float32),
  )
  np.testing.assert_allclose(
    np.delete(np.asarray(per_bumped), 2), np.delete(np.asarray(per_step), 2), rtol=1e-6
  )
  assert not np.isclose(float(per_bumped[2]), float(per_step[2]))


def test_batch_loss_is_the_mean_over_windows():
  model, params, norm = random_model(seed=3)
  rng = np.random.default_rng(1)
  z0, acts, tg = (
    jnp.asarray(rng.normal(size=s), jnp.float32) for s in ((5, D), (5, 3, A), (5, 3, D))
  )
  loss, per_step = dyn_lib.batch_loss(model, params, norm, z0, acts, tg)
  each = [multistep_loss(model, params, norm, z0[i], acts[i], tg[i]) for i in range(5)]
  np.testing.assert_allclose(float(loss), np.mean([float(l) for l, _ in each]), rtol=1e-5)
  np.testing.assert_allclose(
    np.asarray(per_step), np.mean([np.asarray(p) for _, p in each], 0), rtol=1e-5
  )


@pytest.mark.parametrize("H", [1, 7])
def test_rollout_matches_a_loop_of_predict(H):
  model, params, norm = random_model(seed=H)
  rng = np.random.default_rng(H)
  z0, actions = (
    jnp.asarray(rng.normal(size=D), jnp.float32),
    jnp.asarray(rng.normal(size=(H, A)), jnp.float32),
  )
  z, loop = z0, []
  for h in range(H):
    z = predict(model, params, norm, z, actions[h])
    loop.append(np.asarray(z))
  for fn in (rollout, jax.jit(rollout, static_argnums=0)):
    out = np.asarray(fn(model, params, norm, z0, actions))
    assert out.shape == (H, D)
    np.testing.assert_allclose(out, np.stack(loop), rtol=1e-5, atol=1e-5)
  assert not np.allclose(loop[0], np.asarray(z0), atol=1e-3)  # the model moves z


def test_a_fresh_model_predicts_the_mean_change():
  model = Dynamics(dim=D, width=8, depth=2)
  params = model.init(jax.random.PRNGKey(0), jnp.zeros(D), jnp.zeros(A))
  _, _, norm = random_model()
  z = jnp.arange(D, dtype=jnp.float32)
  np.testing.assert_allclose(
    np.asarray(predict(model, params, norm, z, jnp.ones(A))),
    np.asarray(z + norm.dz_mean),
    rtol=1e-6,
  )


def test_normaliser_fit():
  rng = np.random.default_rng(0)
  z, a, dz = rng.normal(3.0, 2.0, (500, D)), rng.normal(size=(500, A)), rng.normal(0, 0.1, (500, D))
  a[:, 1] = 0.5  # a constant action coordinate: std floored at 1% of the mean spread, not 0
  n = Normaliser.fit(z, a, dz)
  np.testing.assert_allclose(np.asarray(n.z_mean), z.mean(0), rtol=1e-5)
  np.testing.assert_allclose(np.asarray(n.dz_std), dz.std(0), rtol=1e-5)
  assert float(n.a_std[1]) == pytest.approx(1e-2 * a.std(0).mean(), rel=1e-5)
  assert float(n.a_mean[1]) == pytest.approx(0.5)
  still = Normaliser.fit(
    np.stack([z[:, 0], 1e-7 * z[:, 1]], -1), a, dz[:, :2]
  )  # a keypoint that barely moves
  assert float(still.z_std[1]) == pytest.approx(
    1e-2 * np.mean([z[:, 0].std(), 1e-7 * z[:, 1].std()]), rel=1e-4
  )
  assert all(getattr(n, k).dtype == jnp.float32 for k in ("z_mean", "z_std", "a_std"))
