"""Planners over action sequences (paper Section II-C): the cross-entropy method and iCEM.

CEM (the paper's):

    for i in 1..iterations:
      A_j ~ clip(N(mean, diag(std^2)), low, high),  j = 1..population    (H, 3) each
      c_j = cost(A_j)                                (one vmap over the population)
      elites = the `elites` lowest c_j
      mean, std <- smoothing * (mean, std) + (1 - smoothing) * (mean, std of the elites)

iCEM (Pinneri et al. 2020, "Sample-efficient cross-entropy method for real-time planning"), the
same loop with four changes: the noise is coloured along the horizon (power spectrum ~ 1/f^beta,
`colored_noise`); iteration i draws population * decay^-i samples (at least 2 x elites); a
fraction `keep_elites` of the elites joins the next iteration's samples and, shifted one step,
the first iteration of the next control step; the mean joins the last iteration, and the plan
executed is the best sample seen, not the mean.

Pure and unbatched. CEM's iterations are a `lax.scan`. iCEM's shrinking population is a static
schedule unrolled in Python: each iteration has its own (smaller) sample count, so the cost is
evaluated on exactly the samples drawn (fixed maximum shapes with masks would run the cost on
the full population every iteration under vmap, saving nothing); the price is one trace of the
cost per iteration, so the program (and its compile time) grows with `iterations`.

`PLANNERS` maps a planner's name to its `Planner`: `init(horizon, action_dim)` gives the state
carried from one control step to the next, `plan(cost, key, carry, cfg, population,
iterations)` gives (Plan, next carry). `Plan.action` is what MPC executes.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from kpnerf_jax.config import CEMConfig


@struct.dataclass
class Plan:
  mean: jax.Array  # (H, A) the final sampling mean
  best: jax.Array  # (H, A) the lowest-cost sample seen
  best_cost: jax.Array  # ()
  costs: jax.Array  # (iterations,) the best cost of each iteration
  mean_cost: jax.Array  # () the cost of the final mean
  action: jax.Array  # (H, A) the plan MPC executes: the mean (CEM) or the best sample (iCEM)
  action_cost: jax.Array  # () its cost


def cem(
  cost: Callable[[jax.Array], jax.Array],
  key: jax.Array,
  mean: jax.Array,
  cfg: CEMConfig,
  population: int | None = None,
  iterations: int | None = None,
) -> Plan:
  """Minimises `cost(actions (H, A)) -> ()` from the sampling mean `mean` (H, A)."""
  P = population or cfg.population
  n_iter = iterations or cfg.iterations
  std0 = jnp.full(mean.shape, cfg.init_std)

  def body(carry, k):
    mean, std, best, best_cost = carry
    eps = jax.random.normal(k, (P,) + mean.shape)
    samples = jnp.clip(mean + std * eps, cfg.low, cfg.high)
    samples = samples.at[0].set(jnp.clip(mean, cfg.low, cfg.high))  # the mean itself competes
    c = _finite(jax.vmap(cost)(samples))
    _, idx = jax.lax.top_k(-c, cfg.elites)
    el = samples[idx]
    mean = cfg.smoothing * mean + (1 - cfg.smoothing) * el.mean(0)
    std = jnp.maximum(cfg.smoothing * std + (1 - cfg.smoothing) * el.std(0), cfg.min_std)
    better = c[idx[0]] < best_cost
    best = jnp.where(better, samples[idx[0]], best)
    best_cost = jnp.where(better, c[idx[0]], best_cost)
    return (mean, std, best, best_cost), c[idx[0]]

  init = (mean, std0, jnp.clip(mean, cfg.low, cfg.high), jnp.asarray(jnp.inf, mean.dtype))
  (mean, _, best, best_cost), costs = jax.lax.scan(body, init, jax.random.split(key, n_iter))
  mean = jnp.clip(mean, cfg.low, cfg.high)
  mean_cost = cost(mean)
  return Plan(mean, best, best_cost, costs, mean_cost, action=mean, action_cost=mean_cost)


def warm_start(plan: jax.Array) -> jax.Array:
  """The plan shifted one step earlier, with a zero (no-motion) action appended."""
  return jnp.concatenate([plan[1:], jnp.zeros_like(plan[:1])], axis=0)


def _finite(c: jax.Array) -> jax.Array:
  return jnp.where(jnp.isfinite(c), c, jnp.inf)


# ------------------------------------------------------------------------------------------ iCEM


def colored_noise(key: jax.Array, beta: float, shape: tuple[int, ...]) -> jax.Array:
  """Gaussian noise of unit variance whose power spectrum along axis 1 (time, length T) falls as
  1/f^beta: white for beta = 0, pink for 1, red (Brownian-like) for 2. Random Fourier
  coefficients scaled by f^(-beta/2) (the lowest frequency 1/T standing in for f = 0), back
  through an inverse real FFT (the construction of Timmer & Koenig 1995, as in the
  `colorednoise` package iCEM uses), divided by the standard deviation that the scaling gives,
  the f = 0 term included (`colorednoise` leaves it out, so its red noise has a variance above 1)."""
  T = shape[1]
  f = np.fft.rfftfreq(T)
  f[0] = 1.0 / T
  scale = f ** (-beta / 2.0)
  even = T % 2 == 0
  # Each x_t sums 2 |X_0|^2 / T^2 (f = 0, real, doubled), 4 |X_k|^2 / T^2 per other frequency,
  # and 2 |X_{T/2}|^2 / T^2 for the real Nyquist term of an even T: the variance to divide by.
  s2 = scale**2
  total = 2 * s2[0] + 4 * (s2[1:-1].sum() if even else s2[1:].sum()) + (2 * s2[-1] if even else 0)
  sigma = np.sqrt(total) / T
  fshape = (shape[0], len(f)) + tuple(shape[2:])
  bshape = (1, len(f)) + (1,) * (len(shape) - 2)
  k_re, k_im = jax.random.split(key)
  s = jnp.asarray(scale.reshape(bshape), jnp.float32)
  re = jax.random.normal(k_re, fshape) * s
  im = jax.random.normal(k_im, fshape) * s
  # f = 0 (and an even T's Nyquist frequency) carry real coefficients only, with twice the power.
  real_only = np.zeros(len(f), bool)
  real_only[0] = True
  real_only[-1] |= even
  ro = jnp.asarray(real_only.reshape(bshape))
  re = jnp.where(ro, re * np.sqrt(2.0), re)
  im = jnp.where(ro, 0.0, im)
  return jnp.fft.irfft(re + 1j * im, n=T, axis=1) / sigma


def icem_schedule(cfg: CEMConfig, population: int, iterations: int) -> tuple[int, ...]:
  """iCEM's sample counts per iteration: population * decay^-i, at least twice the elites."""
  return tuple(
    max(int(population * cfg.population_decay ** (-i)), 2 * cfg.elites) for i in range(iterations)
  )


def kept_elites(cfg: CEMConfig) -> int:
  """How many elites iCEM carries into the next iteration and the next control step."""
  return int(round(cfg.keep_elites * cfg.elites))


@struct.dataclass
class ICEMCarry:
  mean: jax.Array  # (H, A) the next control step's initial mean (the last one, shifted)
  elites: jax.Array  # (kept, H, A) the last iteration's best elites, shifted one step


def icem(
  cost: Callable[[jax.Array], jax.Array],
  key: jax.Array,
  carry: ICEMCarry,
  cfg: CEMConfig,
  population: int | None = None,
  iterations: int | None = None,
) -> tuple[Plan, jax.Array]:
  """iCEM from the carried mean and elites (see the module docstring): (the plan, whose `action`
  is the best sample seen; the last iteration's kept elites, unshifted)."""
  P = population or cfg.population
  n_iter = iterations or cfg.iterations
  mean = carry.mean
  std = jnp.full(mean.shape, cfg.init_std)
  keep = kept_elites(cfg)
  extra = carry.elites[:keep]  # the previous control step's elites, shifted
  best, best_cost = jnp.clip(mean, cfg.low, cfg.high), jnp.asarray(jnp.inf, mean.dtype)
  costs = []
  for i, (n, k) in enumerate(zip(icem_schedule(cfg, P, n_iter), jax.random.split(key, n_iter))):
    eps = colored_noise(k, cfg.noise_beta, (n,) + mean.shape)
    samples = jnp.clip(mean + std * eps, cfg.low, cfg.high)
    parts = [samples, jnp.clip(extra, cfg.low, cfg.high)]
    if i == n_iter - 1:  # the mean competes in the last iteration
      parts.append(jnp.clip(mean, cfg.low, cfg.high)[None])
    samples = jnp.concatenate(parts, axis=0)
    c = _finite(jax.vmap(cost)(samples))
    _, idx = jax.lax.top_k(-c, cfg.elites)
    el = samples[idx]
    extra = el[:keep]
    mean = cfg.smoothing * mean + (1 - cfg.smoothing) * el.mean(0)
    std = jnp.maximum(cfg.smoothing * std + (1 - cfg.smoothing) * el.std(0), cfg.min_std)
    better = c[idx[0]] < best_cost
    best = jnp.where(better, samples[idx[0]], best)
    best_cost = jnp.where(better, c[idx[0]], best_cost)
    costs.append(c[idx[0]])
  mean = jnp.clip(mean, cfg.low, cfg.high)
  plan = Plan(
    mean, best, best_cost, jnp.stack(costs), cost(mean), action=best, action_cost=best_cost
  )
  return plan, extra


# ------------------------------------------------------------------------------------------ table


@dataclasses.dataclass(frozen=True)
class Planner:
  """A planner by name: `init(H, A)` is the state carried between control steps; `plan(cost, key,
  carry, cfg, population, iterations)` gives (Plan, the carry for the next control step)."""

  name: str
  init: Callable[[CEMConfig, int, int], Any]
  plan: Callable[..., tuple[Plan, Any]]


def _cem_plan(cost, key, mean, cfg, population=None, iterations=None):
  plan = cem(cost, key, mean, cfg, population, iterations)
  return plan, warm_start(plan.mean)


def _icem_plan(cost, key, carry, cfg, population=None, iterations=None):
  plan, elites = icem(cost, key, carry, cfg, population, iterations)
  shifted = jax.vmap(warm_start)(elites)
  return plan, ICEMCarry(mean=warm_start(plan.mean), elites=shifted)


PLANNERS: dict[str, Planner] = {
  "cem": Planner("cem", lambda cfg, H, A: jnp.zeros((H, A)), _cem_plan),
  "icem": Planner(
    "icem",
    lambda cfg, H, A: ICEMCarry(jnp.zeros((H, A)), jnp.zeros((kept_elites(cfg), H, A))),
    _icem_plan,
  ),
}
