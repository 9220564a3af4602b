"""Door closing: push the door to a goal hinge angle (paper Section III-C)."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from kpnerf_jax.envs.base import Env, PushPlan, State, register

WIDTH = 0.3  # door width from the hinge, metres
FRONT = 0.012  # half thickness of the panel
HAND_GAP = 0.03  # a push-end hand stands this far in front of the panel's face
FINGER_R = 0.012  # the finger capsule's radius
PUSH_U, PUSH_H = (
  0.85 * WIDTH,
  0.2,
)  # the expert pushes the panel here (from the hinge; above the handle)
# The expert turns the panel by PRESS_GAIN x (angle - goal) a step, within [PRESS_MIN, PRESS_STEP]
PRESS_GAIN, PRESS_MIN, PRESS_STEP = 0.5, 0.015, 0.16


@register
class DoorEnv(Env):
  name = "door"
  xml = "door.xml"
  tracked = ("hand", "door_panel", "door_handle")

  def __init__(self, cfg):
    super().__init__(cfg)
    m = self.mj_model
    self.hinge_qadr = int(m.joint("door_hinge").qposadr[0])
    self.door_body = m.body("door").id

  def initial_qpos(self, key: jax.Array) -> jax.Array:
    angle = jax.random.uniform(key, (), minval=self.cfg.door_init[0], maxval=self.cfg.door_init[1])
    return self.qpos0.at[self.hinge_qadr].set(angle)

  def truth(self, data: Any) -> dict[str, jax.Array]:
    return {"hand_pos": self.hand_pos(data), "door_angle": data.qpos[self.hinge_qadr]}

  def sample_goal(self, key: jax.Array, state: State) -> jax.Array:
    """A hinge angle between `door_goal_min` and `door_goal_margin` more closed than now. The
    hand stays in front of the door frame (`hand_high` y = 0.1), so the finger closes the panel
    to 0.13 rad at best: goals nearer closed than `door_goal_min` (0.05) could not be reached
    within the 0.1 rad tolerance (`door_goal_min=0` gives the goals of the first Figure 7)."""
    lo = self.cfg.door_goal_min
    hi = jnp.maximum(state.truth["door_angle"] - self.cfg.door_goal_margin, lo)
    return lo + jax.random.uniform(key, (), minval=0.0, maxval=1.0) * (hi - lo)

  def goal_state(self, state: State, goal: jax.Array, hand: jax.Array | None = None) -> State:
    qpos = state.data.qpos.at[self.hinge_qadr].set(goal)
    qpos = qpos.at[self.hand_qadr].set(jnp.asarray(self.cfg.home) if hand is None else hand)
    return self.set_configuration(state, qpos)

  def push_end_hand(self, state: State, goal: jax.Array) -> jax.Array:
    """In front of the panel at its goal angle: the oracle's push point (`reach_point`), moved
    HAND_GAP out from the front face."""
    s = self.goal_state(state, goal)
    rot = s.data.xmat[self.door_body]
    return self._clip_hand(self.reach_point(s) + rot @ jnp.array([0.0, -HAND_GAP, 0.0]))

  def success(self, state: State, goal: jax.Array) -> dict[str, jax.Array]:
    error = jnp.abs(state.truth["door_angle"] - goal)
    return {"success": error < self.cfg.door_tolerance, "error": error}

  def reach_point(self, state: State) -> jax.Array:
    """The middle of the panel's front face, towards its free edge."""
    rot, origin = state.data.xmat[self.door_body], state.data.xpos[self.door_body]
    return origin + rot @ jnp.array([0.7 * WIDTH, -FRONT, 0.0]) + jnp.array([0.0, 0.0, 0.1])

  def exploration_aims(self, key: jax.Array, state: State) -> tuple[jax.Array, jax.Array]:
    """Points in front of and behind the panel's front face, at a random width and height."""
    k_u, k_z = jax.random.split(key)
    u = jax.random.uniform(k_u, (), minval=0.35, maxval=0.95) * WIDTH
    z = jax.random.uniform(k_z, (), minval=0.05, maxval=0.2)
    rot = state.data.xmat[self.door_body]
    origin = state.data.xpos[self.door_body]
    face = origin + rot @ jnp.array([u, -FRONT, 0.0]) + jnp.array([0.0, 0.0, z])
    normal = rot @ jnp.array([0.0, -1.0, 0.0])  # out of the front face, towards the robot
    return face + 0.07 * normal, face - 0.08 * normal

  def push_plan(self, state: State, goal: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The directed push of `exploration_aims` at the panel, PUSH_U from the hinge and PUSH_H
    high (above the handle): a hand behind the panel slides out past its free edge, then round
    it to the front; a hand in front goes to a point 5 cm before the front face; from there it
    presses the face round the hinge towards where the finger touches it at the goal angle, by at
    most PRESS_STEP a step, slowing as the door nears the goal (the panel is light next to the
    hand, and coasts past the goal when struck fast)."""
    hand = state.truth["hand_pos"]
    angle = state.truth["door_angle"]
    up = jnp.array([0.0, 0.0, PUSH_H])
    touch = FRONT + FINGER_R  # the finger's centre on the front face
    origin = state.data.xpos[self.door_body]

    def contact(a, gap=0.0):  # the finger's centre `gap` off the front face at hinge angle a
      c, s = jnp.cos(a), jnp.sin(a)
      return (
        origin + PUSH_U * jnp.array([c, -s, 0.0]) + (touch + gap) * jnp.array([-s, -c, 0.0]) + up
      )

    c, s = jnp.cos(angle), jnp.sin(angle)
    along_v, normal = jnp.array([c, -s, 0.0]), jnp.array([-s, -c, 0.0])
    rel = hand - origin
    along, side = rel @ along_v, rel @ normal
    in_front = side > 0.0
    ready = in_front & (side < touch + 0.06) & (jnp.abs(along - PUSH_U) < 0.04)
    ready = ready & (jnp.abs(rel[2] - PUSH_H) < 0.03)
    step = jnp.clip(PRESS_GAIN * (angle - goal), PRESS_MIN, PRESS_STEP)
    tip = origin + (WIDTH + 0.05) * along_v + up
    out, past = tip - 0.03 * normal, tip + 0.06 * normal  # behind, then beyond the free edge
    pre = contact(angle, 0.05)
    beyond = along > WIDTH + 0.03
    leg = lambda a, b: jnp.linalg.norm(a - b)
    approach = jnp.where(in_front, pre, jnp.where(beyond, past, out))
    to_go = jnp.where(
      in_front,
      leg(hand, pre),
      jnp.where(beyond, leg(hand, past), leg(hand, out) + leg(out, past)) + leg(past, pre),
    )
    press = contact(jnp.maximum(angle - step, goal))
    return PushPlan(ready, approach, press, jnp.where(ready, 0.0, to_go))

  def moved(self, before, after) -> jax.Array:
    return jnp.abs(after["door_angle"] - before["door_angle"]) > 5e-3
