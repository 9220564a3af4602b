"""The block-pushing task (envs/block.py): the scripted push, success, goals and starts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from _helpers import BLOCK_PUSH, take

# One worker for the modules of MJX programs (`sims`, the tiny datasets): they compile once.
XDIST_GROUP = "mjx"


def test_scripted_push_moves_target_block(sims):
  sim = sims["block"]
  states = sim.drive(sim.configured(BLOCK_PUSH[0]), BLOCK_PUSH[1])
  start, end = states[0].truth["block_pos"], states[-1].truth["block_pos"]
  assert end[0, 0] - start[0, 0] > 0.1  # pushed 10+ cm along +x
  assert abs(float(end[0, 2]) - 0.025) < 2e-3  # slid on the table, not tipped or lifted
  np.testing.assert_allclose(end[1], start[1], atol=1e-3)  # the other block stayed


def test_block_success_criteria(sims):
  env = sims["block"].env
  state = sims["block"].configured(BLOCK_PUSH[0])
  pos = np.asarray(state.truth["block_pos"][0])
  for offset, ok, strict in [
    (0.0, True, True),
    (0.04, True, True),
    (0.07, True, False),
    (0.12, False, False),
  ]:
    res = env.success(state, jnp.asarray(pos + np.array([offset, 0.0, 0.0])))
    assert bool(res["success"]) == ok and bool(res["success_strict"]) == strict
    assert float(res["error"]) == pytest.approx(offset, abs=1e-5)


def test_block_goals_are_reachable_and_goal_state_succeeds(sims):
  sim = sims["block"]
  env = sim.env
  states = sim.reset_batch(jax.random.split(jax.random.PRNGKey(1), 64))
  goals = np.asarray(sim.sample_goals(jax.random.split(jax.random.PRNGKey(2), 64), states))
  assert np.all(np.abs(goals[:, :2]) <= env.cfg.goal_range + 1e-6)
  np.testing.assert_allclose(goals[:, 2], 0.025)
  dist = np.linalg.norm(goals[:, :2] - np.asarray(states.truth["block_pos"][:, 0, :2]), axis=-1)
  assert np.all(dist <= env.cfg.goal_dist[1] + 1e-6) and np.median(dist) > env.cfg.goal_dist[0]
  other = np.linalg.norm(goals[:, :2] - np.asarray(states.truth["block_pos"][:, 1, :2]), axis=-1)
  assert np.mean(other >= env.cfg.block_gap) > 0.9
  one = take(states, 0)
  g = sim.goal_state(one, jnp.asarray(goals[0]))
  np.testing.assert_allclose(np.asarray(g.truth["block_pos"][0]), goals[0], atol=1e-5)
  np.testing.assert_allclose(np.asarray(g.truth["hand_pos"]), env.cfg.home, atol=1e-5)
  assert bool(env.success(g, jnp.asarray(goals[0]))["success_strict"])
  assert not bool(env.success(one, jnp.asarray(goals[0]))["success_strict"]) or dist[0] < 0.05


def test_block_starts_are_apart(sims):
  sim = sims["block"]
  states = sim.reset_batch(jax.random.split(jax.random.PRNGKey(3), 64))
  pos = np.asarray(states.truth["block_pos"])
  assert np.all(
    np.linalg.norm(pos[:, 0, :2] - pos[:, 1, :2], axis=-1) >= sim.env.cfg.block_gap - 1e-6
  )
