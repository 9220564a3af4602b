"""Door closing: push the door to a goal hinge angle (paper Section III-C)."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from kpnerf_jax.envs.base import Env, State, register

WIDTH = 0.3  # door width from the hinge, metres
FRONT = 0.012  # half thickness of the panel
HAND_GAP = 0.03  # a push-end hand stands this far in front of the panel's face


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
    """A hinge angle between closed (0) and `door_goal_margin` more closed than now."""
    hi = jnp.maximum(state.truth["door_angle"] - self.cfg.door_goal_margin, 0.0)
    return jax.random.uniform(key, (), minval=0.0, maxval=1.0) * hi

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

  def moved(self, before, after) -> jax.Array:
    return jnp.abs(after["door_angle"] - before["door_angle"]) > 5e-3
