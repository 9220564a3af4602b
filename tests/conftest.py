"""Shared fixtures: compiled env functions and a tiny dataset, built once per session.

JAX's persistent compilation cache lives in .cache/jax-tests at the repository root, so a
second run of the suite skips most of the MJX compiles (10-20 s each on a CPU).
"""

from __future__ import annotations

import os
import pathlib

os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
jax.config.update("jax_compilation_cache_dir", str(ROOT / ".cache" / "jax-tests"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

from kpnerf_jax import data_config, generate, make_env  # noqa: E402


class Sim:
  """An env with its jitted reset, step, set_configuration and goal_state (eager MJX runs op by op:
  a minute where a compile takes seconds)."""

  def __init__(self, name: str):
    self.env = make_env(name)
    self.reset = jax.jit(self.env.reset)
    self.step = jax.jit(self.env.step)
    self.set_configuration = jax.jit(self.env.set_configuration)
    self.goal_state = jax.jit(self.env.goal_state)
    self.sample_goals = jax.jit(jax.vmap(self.env.sample_goal))  # (keys, states) batched
    self.push_end_hands = jax.jit(jax.vmap(self.env.push_end_hand))

  def configured(self, qpos_overrides, seed: int = 0):
    """A state with qpos entries set [(index or slice, value)] (the rest qpos0), at rest."""
    state = self.reset(jax.random.PRNGKey(seed))
    q = np.array(self.env.mj_model.qpos0, np.float32)
    for idx, value in qpos_overrides:
      q[idx] = value
    return self.set_configuration(state, jnp.asarray(q))

  def drive(self, state, plan):
    """Follows waypoints [(fingertip xyz, control steps)], proportional control; all states."""
    states = [state]
    for waypoint, n in plan:
      for _ in range(n):
        action = jnp.clip(
          (jnp.asarray(waypoint) - state.truth["hand_pos"]) / self.env.cfg.max_delta, -1, 1
        )
        state = self.step(state, action)
        states.append(state)
    return states


@pytest.fixture(scope="session")
def sims():
  return {name: Sim(name) for name in ("block", "door")}


# Scripted pushes used by several tests: (initial qpos entries, waypoints).
BLOCK_PUSH = (
  [
    (slice(0, 3), [-0.12, 0.0, 0.1]),
    (slice(3, 10), [0, 0, 0.025, 1, 0, 0, 0]),
    (slice(10, 17), [-0.15, 0.15, 0.025, 1, 0, 0, 0]),
  ],
  [((-0.07, 0.0, 0.1), 5), ((-0.07, 0.0, 0.015), 6), ((0.12, 0.0, 0.015), 15)],
)
DOOR_PUSH = ([(slice(0, 3), [-0.09, -0.09, 0.12]), (3, 1.0)], [((0.09, 0.1, 0.12), 20)])


@pytest.fixture(scope="session")
def tiny_data_cfg():
  return data_config("block", "tiny", episodes=4, steps=6, size=16)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory, tiny_data_cfg):
  out = tmp_path_factory.mktemp("data") / "block"
  meta = generate(tiny_data_cfg, out, progress=False)
  return out, meta


@pytest.fixture(scope="session")
def single_door_dataset(tmp_path_factory):
  """A tiny single-view door dataset (fixed camera only): (path, meta)."""
  out = tmp_path_factory.mktemp("data") / "door_single"
  meta = generate(
    data_config("door", "tiny", views="single", episodes=4, steps=24, size=16), out, progress=False
  )
  return out, meta
