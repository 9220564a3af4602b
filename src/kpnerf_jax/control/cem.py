"""The cross-entropy method over action sequences (paper Section II-C).

    for i in 1..iterations:
      A_j ~ clip(N(mean, diag(std^2)), low, high),  j = 1..population    (H, 3) each
      c_j = cost(A_j)                                (one vmap over the population)
      elites = the `elites` lowest c_j
      mean, std <- smoothing * (mean, std) + (1 - smoothing) * (mean, std of the elites)

Pure and unbatched; the iterations are a `lax.scan`. `warm_start` shifts the last plan by one
step for the next control step (receding horizon).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
from flax import struct

from kpnerf_jax.config import CEMConfig


@struct.dataclass
class Plan:
  mean: jax.Array  # (H, A) the final sampling mean
  best: jax.Array  # (H, A) the lowest-cost sample seen
  best_cost: jax.Array  # ()
  costs: jax.Array  # (iterations,) the best cost of each iteration
  mean_cost: jax.Array  # () the cost of the final mean (the plan MPC executes)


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
    c = jax.vmap(cost)(samples)
    c = jnp.where(jnp.isfinite(c), c, jnp.inf)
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
  return Plan(mean=mean, best=best, best_cost=best_cost, costs=costs, mean_cost=cost(mean))


def warm_start(plan: jax.Array) -> jax.Array:
  """The plan shifted one step earlier, with a zero (no-motion) action appended."""
  return jnp.concatenate([plan[1:], jnp.zeros_like(plan[:1])], axis=0)
