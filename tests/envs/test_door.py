"""The door-closing task (envs/door.py): the scripted push, success and goals."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from _helpers import DOOR_PUSH, take

# One worker for the modules of MJX programs (`sims`, the tiny datasets): they compile once.
XDIST_GROUP = "mjx"


def test_scripted_push_closes_door(sims):
  sim = sims["door"]
  states = sim.drive(sim.configured(DOOR_PUSH[0]), DOOR_PUSH[1])
  assert float(states[0].truth["door_angle"]) == pytest.approx(1.0, abs=1e-5)
  assert float(states[-1].truth["door_angle"]) < 0.3


def test_door_success_criteria(sims):
  env = sims["door"].env
  state = sims["door"].configured([(3, 0.5)])
  for goal, ok in [(0.5, True), (0.45, True), (0.35, False), (0.0, False)]:
    assert bool(env.success(state, jnp.asarray(goal))["success"]) == ok


def test_door_goals_are_more_closed_and_goal_state_succeeds(sims):
  sim = sims["door"]
  env = sim.env
  states = sim.reset_batch(jax.random.split(jax.random.PRNGKey(1), 64))
  goals = np.asarray(sim.sample_goals(jax.random.split(jax.random.PRNGKey(2), 64), states))
  angle = np.asarray(states.truth["door_angle"])
  assert np.all(goals >= env.cfg.door_goal_min - 1e-6)
  assert np.all(goals <= angle - env.cfg.door_goal_margin + 1e-6)
  assert env.cfg.door_goal_min == 0.05 and goals.min() < 0.2  # goals reach down near the floor
  lo, hi = env.cfg.door_init
  assert np.all((angle >= lo) & (angle <= hi))
  one = take(states, 0)
  g = sim.goal_state(one, jnp.asarray(goals[0]))
  assert float(g.truth["door_angle"]) == pytest.approx(goals[0], abs=1e-5)
  assert bool(env.success(g, jnp.asarray(goals[0]))["success"])
