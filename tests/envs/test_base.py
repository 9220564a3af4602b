"""The MJX scenes through the Env interface (envs/base.py): API, bounds, MuJoCo C agreement,
scripted push plans and push-end hands of both tasks, one compile, make_env."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpnerf_jax import KpnerfError, make_env
from kpnerf_jax._mjx import mujoco

from _helpers import BLOCK_PUSH, DOOR_PUSH, take

# One worker for the modules of MJX programs (`sims`, the tiny datasets): they compile once.
XDIST_GROUP = "mjx"

TASKS = ("block", "door")


@pytest.mark.parametrize("name", TASKS)
def test_reset_and_step_batched_are_finite_and_bounded(sims, name):
  sim = sims[name]
  env = sim.env
  # One batch shape (64) for every batched reset in tests/envs: one compile per task.
  states = take(sim.reset_batch(jax.random.split(jax.random.PRNGKey(0), 64)), slice(0, 4))
  assert states.data.qpos.shape == (4, env.mj_model.nq)
  starts = np.asarray(
    sim.reset_batch(jax.random.split(jax.random.PRNGKey(5), 64)).truth["hand_pos"]
  )
  assert np.all(starts >= np.asarray(env.cfg.hand_low) - 1e-6) and np.all(
    starts <= np.asarray(env.cfg.hand_high) + 1e-6
  )
  assert states.truth["hand_pos"].shape == (4, 3)
  step = sim.step_batch
  rng = np.random.default_rng(0)
  for _ in range(15):
    states = step(states, jnp.asarray(rng.uniform(-3, 3, (4, 3)), jnp.float32))
  for leaf in jax.tree.leaves(states):
    if jnp.issubdtype(leaf.dtype, jnp.floating):
      assert np.isfinite(np.asarray(leaf)).all()
  lo, hi = np.asarray(env.cfg.hand_low), np.asarray(env.cfg.hand_high)
  assert np.all(np.asarray(states.setpoint) >= lo - 1e-6) and np.all(
    np.asarray(states.setpoint) <= hi + 1e-6
  )
  # The position controller tracks the set point within 2 cm (it lags while moving).
  assert np.all(np.abs(np.asarray(states.truth["hand_pos"]) - np.asarray(states.setpoint)) < 0.02)
  assert np.all(np.asarray(states.t) == 15)


@pytest.mark.parametrize("name", TASKS)
def test_action_moves_set_point_at_most_max_delta(sims, name):
  sim = sims[name]
  state = sim.configured([(slice(0, 3), [0.0, -0.1, 0.15])])
  nxt = sim.step(state, jnp.array([5.0, -5.0, 0.3]))
  delta = np.asarray(nxt.setpoint - state.setpoint)
  np.testing.assert_allclose(delta, [0.02, -0.02, 0.006], atol=1e-6)


def _c_rollout(env, states):
  """Replays the set points of an MJX trajectory in MuJoCo C; returns qpos per control step."""
  m = env.mj_model
  d = mujoco.MjData(m)
  d.qpos[:] = np.asarray(states[0].data.qpos, np.float64)
  mujoco.mj_forward(m, d)
  out = [d.qpos.copy()]
  for s in states[1:]:
    d.ctrl[:] = np.asarray(s.setpoint, np.float64)
    for _ in range(env.cfg.frame_skip):
      mujoco.mj_step(m, d)
    out.append(d.qpos.copy())
  return np.array(out)


# Tolerances: MJX runs in float32 with its own collision routines; C in float64. Free motion
# agrees to ~1e-5 m; through a push the objects stay within a few millimetres.
@pytest.mark.parametrize(
  "name,push,obj,tol",
  [
    ("block", BLOCK_PUSH, slice(3, 6), 5e-3),  # target block centre, metres
    ("door", DOOR_PUSH, slice(3, 4), 2e-2),  # hinge angle, radians
  ],
)
def test_mjx_matches_mujoco_c(sims, name, push, obj, tol):
  sim = sims[name]
  states = sim.drive(sim.configured(push[0]), push[1])
  c = _c_rollout(sim.env, states)
  mjx_q = np.array([np.asarray(s.data.qpos) for s in states])
  assert len(states) > 20
  hand_err = np.abs(mjx_q[:, :3] - c[:, :3]).max()
  obj_err = np.abs(mjx_q[:, obj] - c[:, obj]).max()
  assert hand_err < 2e-3, hand_err
  assert obj_err < tol, obj_err
  # The objects really moved, so the comparison covered contact.
  assert np.abs(c[-1, obj] - c[0, obj]).max() > 0.05


def test_mjx_matches_mujoco_c_free_motion(sims):
  sim = sims["block"]
  plan = [((0.2, 0.2, 0.2), 10), ((-0.2, 0.1, 0.12), 15), ((0.0, -0.2, 0.2), 15)]
  states = sim.drive(sim.configured([(slice(0, 3), [0.0, 0.0, 0.15])]), plan)
  c = _c_rollout(sim.env, states)
  mjx_q = np.array([np.asarray(s.data.qpos) for s in states])
  assert np.abs(mjx_q - c).max() < 1e-4


@pytest.mark.slow
def test_push_end_goal_hands(sims):
  """goal_hand='push_end': behind the goal block on the line of the push (a numpy re-derivation),
  and in front of the goal-angle door panel at its reach point; the goal stays a success."""
  block = sims["block"]
  states = block.reset_batch(jax.random.split(jax.random.PRNGKey(4), 64))
  env = block.env
  goals = block.sample_goals(jax.random.split(jax.random.PRNGKey(5), 64), states)
  hands = np.asarray(block.push_end_hands(states, goals))
  g, p = np.asarray(goals)[:, :2], np.asarray(states.truth["block_pos"])[:, 0, :2]
  d = (g - p) / np.linalg.norm(g - p, axis=-1, keepdims=True)
  want = np.concatenate([g - 0.07 * d, np.full((64, 1), 0.02)], -1)
  want = np.clip(want, env.cfg.hand_low, env.cfg.hand_high)
  np.testing.assert_allclose(hands, want, atol=1e-5)
  one, goal, hand = take((states, goals, jnp.asarray(hands)), 0)
  s = block.goal_state(one, goal, hand)
  np.testing.assert_allclose(np.asarray(s.truth["hand_pos"]), hands[0], atol=1e-5)
  assert bool(env.success(s, goal)["success_strict"])

  door = sims["door"]
  env = door.env
  states = door.reset_batch(jax.random.split(jax.random.PRNGKey(6), 64))
  goals = door.sample_goals(jax.random.split(jax.random.PRNGKey(7), 64), states)
  one, goal, hand = take((states, goals, door.push_end_hands(states, goals)), 0)
  hand = np.asarray(hand)
  s = door.goal_state(one, goal, jnp.asarray(hand))
  np.testing.assert_allclose(np.asarray(s.truth["hand_pos"]), hand, atol=1e-5)
  assert bool(env.success(s, goal)["success"])
  rot, origin = np.asarray(s.data.xmat[env.door_body]), np.asarray(s.data.xpos[env.door_body])
  local = rot.T @ (hand - origin)  # panel frame: x along the panel from the hinge, -y its front
  assert 0 < local[0] < 0.3 and local[1] < -0.012, local
  assert np.all(hand >= np.asarray(env.cfg.hand_low) - 1e-6) and np.all(
    hand <= np.asarray(env.cfg.hand_high) + 1e-6
  )


def test_push_plans(sims):
  """Env.push_plan, the scripted push as a rule of the state. Door: a hand behind the panel is
  sent past its free edge (not through the panel), with the whole way round still to go; a hand
  5 cm before the front face at the push point is ready, and presses towards the goal angle.
  Block: a hand far and high heads over the blocks (SAFE_Z) to the pre-push point 7 cm behind
  the target block, down there it is ready and pushes along the line to the goal."""
  from kpnerf_jax.envs import block as block_mod
  from kpnerf_jax.envs import door as door_mod

  door = sims["door"]
  env = door.env
  state = door.configured([(slice(0, 3), [0.0, -0.2, 0.2]), (3, 1.0)])
  c, s = np.cos(1.0), np.sin(1.0)
  along, normal = np.array([c, -s, 0.0]), np.array([-s, -c, 0.0])
  origin = np.asarray(state.data.xpos[env.door_body])
  up = np.array([0, 0, door_mod.PUSH_H])
  behind = origin + 0.15 * along - 0.05 * normal + up
  plan = jax.jit(env.push_plan)(
    door.set_configuration(state, state.data.qpos.at[:3].set(behind)), jnp.asarray(0.4)
  )
  tip = origin + (door_mod.WIDTH + 0.05) * along + up
  assert not bool(plan.ready)
  np.testing.assert_allclose(plan.approach, tip - 0.03 * normal, atol=1e-5)
  pre = origin + door_mod.PUSH_U * along + (door_mod.FRONT + door_mod.FINGER_R + 0.05) * normal + up
  way = (
    np.linalg.norm(behind - plan.approach)
    + np.linalg.norm(0.09 * normal)
    + np.linalg.norm(tip + 0.06 * normal - pre)
  )
  assert float(plan.to_go) == pytest.approx(way, rel=1e-4)
  ready = jax.jit(env.push_plan)(
    door.set_configuration(state, state.data.qpos.at[:3].set(pre)), jnp.asarray(0.4)
  )
  assert bool(ready.ready) and float(ready.to_go) == 0.0
  # The press target: the finger against the face at 1 - 0.16 rad (the largest step), round the hinge.
  a = 1.0 - door_mod.PRESS_STEP
  want = (
    origin
    + door_mod.PUSH_U * np.array([np.cos(a), -np.sin(a), 0])
    + (door_mod.FRONT + door_mod.FINGER_R) * np.array([-np.sin(a), -np.cos(a), 0])
    + up
  )
  np.testing.assert_allclose(ready.push, want, atol=1e-5)

  block = sims["block"]
  env = block.env
  state = block.configured(BLOCK_PUSH[0])  # the target block at the origin, the hand at x -0.12
  goal = jnp.asarray([0.15, 0.0, 0.025])
  far = jax.jit(env.push_plan)(
    block.set_configuration(state, state.data.qpos.at[:3].set(jnp.asarray([0.1, 0.1, 0.15]))), goal
  )
  assert not bool(far.ready)
  np.testing.assert_allclose(far.approach, [-block_mod.PUSH_BACK, 0.0, block_mod.SAFE_Z], atol=1e-5)
  assert float(far.to_go) == pytest.approx(
    np.linalg.norm(np.array([0.1, 0.1, 0.15]) - np.asarray(far.approach))
    + block_mod.SAFE_Z
    - block_mod.PUSH_Z,
    rel=1e-5,
  )
  low = jax.jit(env.push_plan)(
    block.set_configuration(state, state.data.qpos.at[:3].set(jnp.asarray([-0.07, 0.0, 0.02]))),
    goal,
  )
  assert bool(low.ready) and float(low.to_go) == 0.0
  np.testing.assert_allclose(
    low.push, [-(block_mod.HALF + block_mod.FINGER_R) + 0.04, 0.0, block_mod.PUSH_Z], atol=1e-5
  )


def test_step_compiles_once(sims):
  """States from reset, step and set_configuration share one compiled step: the suite's own
  jitted step (sims), which every test of the scene drives, holds one program after them."""
  sim = sims["block"]
  states = [sim.reset(jax.random.PRNGKey(0)), sim.configured(BLOCK_PUSH[0])]
  for i, state in enumerate(states):
    for j in range(3):
      state = sim.step(state, jnp.asarray(np.full(3, 0.1 * (i + j), np.float32)))
  assert sim.step_batch._cache_size() == 1


def test_make_env_rejects_unknown_task_and_preset():
  with pytest.raises(KpnerfError, match="unknown task"):
    make_env("drawer")
  with pytest.raises(KpnerfError, match="unknown preset"):
    make_env("block", "huge")
  assert make_env("block") is make_env("block")
