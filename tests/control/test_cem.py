"""CEM (Section II-C) and iCEM (control/cem.py): a known quadratic, bounds, non-finite costs,
determinism, warm starts, coloured noise, the shrinking population and the kept elites."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpnerf_jax.config import CEMConfig
from kpnerf_jax.control.cem import (
  PLANNERS,
  ICEMCarry,
  cem,
  colored_noise,
  icem,
  icem_schedule,
  kept_elites,
  warm_start,
)

H, A = 5, 3


# --------------------------------------------------------------------------- CEM on a known quadratic


def quadratic(seed=0, lo=-0.6, hi=0.6):
  rng = np.random.default_rng(seed)
  W = jnp.asarray(rng.uniform(0.5, 2.0, (H, A)), jnp.float32)
  a_star = jnp.asarray(rng.uniform(lo, hi, (H, A)), jnp.float32)
  return W, a_star, lambda a: jnp.sum(W * (a - a_star) ** 2)


def cem_cfg(**over):
  return CEMConfig(**{**dict(population=128, elites=10, iterations=15, horizon=H), **over})


def run_cem(cost, cfg, key=0, mean=None, **kw):
  mean = jnp.zeros((H, A)) if mean is None else mean
  return jax.jit(lambda k, m: cem(cost, k, m, cfg, **kw))(jax.random.PRNGKey(key), mean)


def test_cem_finds_the_minimum_of_a_quadratic():
  W, a_star, cost = quadratic()
  cfg = cem_cfg()
  plan = run_cem(cost, cfg)
  assert plan.mean.shape == plan.best.shape == (H, A) and plan.costs.shape == (cfg.iterations,)
  assert float(cost(jnp.zeros((H, A)))) > 1.0  # the start is far from the optimum
  np.testing.assert_allclose(np.asarray(plan.mean), np.asarray(a_star), atol=0.05)
  np.testing.assert_allclose(np.asarray(plan.best), np.asarray(a_star), atol=0.1)
  assert float(plan.best_cost) < 0.02
  # best_cost is the cost of best, and the lowest of the per-iteration bests.
  np.testing.assert_allclose(float(cost(plan.best)), float(plan.best_cost), rtol=1e-5)
  costs = np.asarray(plan.costs)
  assert float(plan.best_cost) == pytest.approx(costs.min(), rel=1e-6)
  assert costs[-1] < 0.01 * costs[0], costs
  # 15 iterations end better than 3, and than a population of 12.
  short = run_cem(cost, cfg, iterations=3)
  assert short.costs.shape == (3,) and float(plan.best_cost) < float(short.best_cost)
  small = run_cem(cost, cfg, population=12, iterations=2)
  assert small.costs.shape == (2,) and float(small.best_cost) > float(plan.best_cost)


def test_cem_keeps_the_best_sample_seen():
  """best/best_cost are the lowest over all iterations (the running minimum, which never
  increases), not the last iteration's: a noisy CEM (high min_std) whose last iteration is worse."""
  _, _, cost = quadratic(seed=0)
  plan = run_cem(cost, cem_cfg(population=16, elites=4, iterations=8, min_std=0.3), key=2)
  costs = np.asarray(plan.costs)
  assert costs[-1] > costs.min() * 1.05, costs  # a non-monotone run
  running = np.minimum.accumulate(costs)
  assert float(plan.best_cost) == pytest.approx(running[-1], rel=1e-6)
  np.testing.assert_allclose(float(cost(plan.best)), float(plan.best_cost), rtol=1e-5)
  assert running[-1] < 0.5 * costs[0]
  # The final mean is not the best sample: the MPC acts on plan.mean, so both are kept.
  assert not np.allclose(np.asarray(plan.mean), np.asarray(plan.best))


def test_cem_respects_the_bounds():
  """a* outside [low, high] on some coordinates: the plan sits at the bound there, at a* elsewhere."""
  W, a_star, _ = quadratic(seed=1)
  lo, hi = -0.5, 0.8
  outside = np.zeros((H, A), bool)
  outside[:, 0] = True
  target = np.asarray(a_star).copy()
  target[:, 0] = np.where(np.arange(H) % 2 == 0, 1.7, -1.4)  # beyond high / beyond low
  target[:, 1] = np.clip(target[:, 1], lo + 0.1, hi - 0.1)
  target[:, 2] = np.clip(target[:, 2], lo + 0.1, hi - 0.1)
  t = jnp.asarray(target)
  cost = lambda a: jnp.sum(W * (a - t) ** 2)
  plan = run_cem(cost, cem_cfg(low=lo, high=hi))
  mean, best = np.asarray(plan.mean), np.asarray(plan.best)
  for arr in (mean, best):
    assert arr.min() >= lo - 1e-6 and arr.max() <= hi + 1e-6
  bound = np.clip(target, lo, hi)
  np.testing.assert_allclose(best[outside], bound[outside], atol=2e-3)
  np.testing.assert_allclose(mean[outside], bound[outside], atol=0.01)
  np.testing.assert_allclose(mean[~outside], target[~outside], atol=0.1)
  # The best cost is close to the constrained optimum's (a* clipped to the box).
  optimum = float(cost(jnp.asarray(bound)))
  assert optimum > 1.0 and optimum <= float(plan.best_cost) < optimum + 0.05, (
    optimum,
    float(plan.best_cost),
  )
  # A mean that starts outside the bounds competes clipped.
  far = run_cem(cost, cem_cfg(low=lo, high=hi, iterations=1), mean=jnp.full((H, A), 5.0))
  assert np.asarray(far.best).max() <= hi + 1e-6


def test_cem_ignores_non_finite_costs():
  _, a_star, cost = quadratic(seed=2)
  # NaN wherever the first action's x exceeds 0.1 (a* has it elsewhere): never chosen.
  masked = lambda a: jnp.where(a[0, 0] > 0.1, jnp.nan, cost(a))
  plan = run_cem(masked, cem_cfg())
  assert np.isfinite(float(plan.best_cost)) and float(plan.best[0, 0]) <= 0.1
  assert np.all(np.isfinite(np.asarray(plan.costs)))


def test_cem_is_deterministic_for_a_key():
  _, _, cost = quadratic(seed=4)
  cfg = cem_cfg(iterations=3)
  a, b, c = run_cem(cost, cfg, key=7), run_cem(cost, cfg, key=7), run_cem(cost, cfg, key=8)
  for x, y in ((a.mean, b.mean), (a.best, b.best), (a.costs, b.costs)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  assert not np.allclose(np.asarray(a.mean), np.asarray(c.mean))


def test_warm_start_shifts_and_appends_zeros():
  plan = jnp.arange(H * A, dtype=jnp.float32).reshape(H, A) + 1.0
  out = np.asarray(warm_start(plan))
  assert out.shape == (H, A)
  np.testing.assert_array_equal(out[:-1], np.asarray(plan)[1:])
  np.testing.assert_array_equal(out[-1], np.zeros(A))
  np.testing.assert_array_equal(np.asarray(warm_start(plan[:1])), np.zeros((1, A)))


# --------------------------------------------------------------------------- iCEM


def test_colored_noise_has_unit_variance_and_its_power_law():
  """Unit variance at every time step; the power spectrum along time falls as 1/f^beta (the
  log-log slope of the mean periodogram, fitted over the middle frequencies), white noise has no
  lag-1 correlation and red noise a strong one."""
  T, n = 128, 2000
  for beta in (0.0, 1.0, 2.0):
    x = np.asarray(colored_noise(jax.random.PRNGKey(int(beta)), beta, (n, T, 2)))
    assert x.shape == (n, T, 2) and np.all(np.isfinite(x))
    assert abs(x.var() - 1.0) < 0.05, (beta, x.var())
    power = (np.abs(np.fft.rfft(x, axis=1)) ** 2).mean(axis=(0, 2))
    f = np.fft.rfftfreq(T)
    band = slice(2, T // 2 - 4)
    slope = np.polyfit(np.log(f[band]), np.log(power[band]), 1)[0]
    assert abs(slope + beta) < 0.15, (beta, slope)
  white = np.asarray(colored_noise(jax.random.PRNGKey(5), 0.0, (n, 10, 3)))
  red = np.asarray(colored_noise(jax.random.PRNGKey(5), 2.0, (n, 10, 3)))
  lag1 = lambda a: np.corrcoef(a[:, :-1].ravel(), a[:, 1:].ravel())[0, 1]
  assert abs(lag1(white)) < 0.03 and lag1(red) > 0.6, (lag1(white), lag1(red))
  odd = np.asarray(colored_noise(jax.random.PRNGKey(6), 2.0, (n, 7, 1)))
  assert abs(odd.var() - 1.0) < 0.1  # odd horizons have no Nyquist term


def test_icem_shrinks_its_population_and_finds_the_minimum():
  """The sample counts per iteration are population x decay^-i (at least 2 elites), plus the
  kept elites, plus the mean in the last iteration: the shapes the cost is vmapped over in the
  traced program. On the quadratic iCEM ends near the optimum, and its plan (the best sample
  seen) has the best cost."""
  W, a_star, cost = quadratic(seed=3)
  cfg = cem_cfg(population=128, elites=10, iterations=4)
  assert icem_schedule(cfg, 128, 4) == (128, 102, 81, 65)
  assert icem_schedule(cfg, 24, 4) == (24, 20, 20, 20)  # floored at twice the elites
  keep = kept_elites(cfg)
  assert keep == 3
  carry = PLANNERS["icem"].init(cfg, H, A)
  jaxpr = str(jax.make_jaxpr(lambda k: icem(cost, k, carry, cfg))(jax.random.PRNGKey(0)))
  for n in (128 + keep, 102 + keep, 81 + keep, 65 + keep + 1):
    assert f"f32[{n},{H},{A}]" in jaxpr, n
  plan, elites = jax.jit(lambda k: icem(cost, k, carry, cfg))(jax.random.PRNGKey(0))
  assert elites.shape == (keep, H, A)
  # Converging (this quadratic's optimum is white in time, red noise explores smooth plans) takes
  # more iterations, and a slower shrink so that they keep enough samples.
  longer = dataclasses.replace(cfg, iterations=15, population_decay=1.1)
  plan, _ = jax.jit(lambda k: icem(cost, k, carry, longer))(jax.random.PRNGKey(0))
  np.testing.assert_allclose(np.asarray(plan.best), np.asarray(a_star), atol=0.1)
  np.testing.assert_array_equal(np.asarray(plan.action), np.asarray(plan.best))
  assert float(plan.action_cost) == pytest.approx(float(cost(plan.best)), rel=1e-5)
  assert float(plan.best_cost) <= float(np.min(plan.costs)) + 1e-7 and float(plan.best_cost) < 0.02


def test_icem_carries_its_elites_into_the_next_control_step():
  """The carry holds the last iteration's kept elites shifted one step, and the mean shifted; a
  next plan starts from them, so on a cost that the shifted elite already solves, one iteration
  of a tiny population does at least as well as that elite."""
  _, a_star, _ = quadratic(seed=4)
  target = jnp.concatenate([a_star[1:], jnp.zeros((1, A))])  # the shifted optimum
  cost = lambda a: jnp.sum((a - target) ** 2)
  cfg = cem_cfg(population=64, elites=10, iterations=10, population_decay=1.1)
  planner = PLANNERS["icem"]
  shifted_cost = lambda a: jnp.sum((a - a_star) ** 2)  # this step's cost
  plan, carry = jax.jit(lambda k: planner.plan(shifted_cost, k, planner.init(cfg, H, A), cfg))(
    jax.random.PRNGKey(1)
  )
  _, elites = jax.jit(lambda k: icem(shifted_cost, k, planner.init(cfg, H, A), cfg))(
    jax.random.PRNGKey(1)
  )
  np.testing.assert_array_equal(np.asarray(carry.elites[:, :-1]), np.asarray(elites[:, 1:]))
  np.testing.assert_array_equal(np.asarray(carry.elites[:, -1]), 0.0)
  np.testing.assert_array_equal(np.asarray(carry.mean), np.asarray(warm_start(plan.mean)))
  small = dataclasses.replace(cfg, population=4, elites=2, keep_elites=1.0)
  carry2 = ICEMCarry(mean=jnp.zeros((H, A)), elites=carry.elites[:2])
  nxt, _ = jax.jit(lambda k: icem(cost, k, carry2, small, iterations=1))(jax.random.PRNGKey(2))
  best_kept = min(float(cost(e)) for e in carry.elites[:2])
  assert float(nxt.best_cost) <= best_kept + 1e-6
  # Without the kept elites, the same tiny search does much worse.
  cold, _ = jax.jit(
    lambda k: icem(cost, k, ICEMCarry(jnp.zeros((H, A)), jnp.zeros((2, H, A))), small, iterations=1)
  )(jax.random.PRNGKey(2))
  assert best_kept < 0.1 and float(cold.best_cost) > best_kept + 0.5, (best_kept, cold.best_cost)


def test_cem_planner_is_the_paper_cem():
  """PLANNERS['cem'] is `cem` executing the final mean, warm-started by `warm_start`."""
  _, _, cost = quadratic(seed=5)
  cfg = cem_cfg(iterations=3)
  mean = jnp.zeros((H, A))
  plan, nxt = jax.jit(lambda k: PLANNERS["cem"].plan(cost, k, mean, cfg))(jax.random.PRNGKey(3))
  ref = run_cem(cost, cfg, key=3)
  np.testing.assert_array_equal(np.asarray(plan.mean), np.asarray(ref.mean))
  np.testing.assert_array_equal(np.asarray(plan.action), np.asarray(ref.mean))
  np.testing.assert_array_equal(np.asarray(nxt), np.asarray(warm_start(ref.mean)))
