"""Block pushing: push the target (red) block to a goal position (paper Section III-C)."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from kpnerf_jax.envs.base import Env, PushPlan, State, register

HALF = 0.025  # block half-size, metres
PUSH_BACK, PUSH_Z = 0.07, 0.02  # a push starts this far behind a block's centre, at this height
FINGER_R = 0.012  # the finger capsule's radius
SAFE_Z = 0.09  # the expert moves between push points this high, clear of the 5 cm blocks
BLOCKS = ("block_target", "block_other")


def _spread(key: jax.Array, anchor: jax.Array, lo: float, hi: float, gap: float) -> jax.Array:
  """A point in [lo, hi]^2 at least `gap` from `anchor` (the best of 16 tries)."""
  cand = jax.random.uniform(key, (16, 2), minval=lo, maxval=hi)
  far = jnp.linalg.norm(cand - anchor, axis=-1) >= gap
  best = jnp.where(far.any(), jnp.argmax(far), jnp.argmax(jnp.linalg.norm(cand - anchor, axis=-1)))
  return cand[best]


@register
class BlockEnv(Env):
  name = "block"
  xml = "block.xml"
  tracked = ("hand", "block_target", "block_other")

  def __init__(self, cfg):
    super().__init__(cfg)
    m = self.mj_model
    self.block_body = np.array([m.body(n).id for n in BLOCKS])
    self.block_qadr = np.array([m.joint(n).qposadr[0] for n in BLOCKS])
    self.target_geom = m.geom("block_target").id

  def initial_qpos(self, key: jax.Array) -> jax.Array:
    k_a, k_b, k_yaw = jax.random.split(key, 3)
    r = self.cfg.block_range
    a = jax.random.uniform(k_a, (2,), minval=-r, maxval=r)
    b = _spread(k_b, a, -r, r, self.cfg.block_gap)
    yaw = jax.random.uniform(k_yaw, (2,), minval=-jnp.pi, maxval=jnp.pi)
    qpos = self.qpos0
    for i, xy in enumerate((a, b)):
      adr = int(self.block_qadr[i])
      quat = jnp.stack([jnp.cos(yaw[i] / 2), 0.0, 0.0, jnp.sin(yaw[i] / 2)])
      qpos = qpos.at[adr : adr + 7].set(jnp.concatenate([xy, jnp.array([HALF]), quat]))
    return qpos

  def truth(self, data: Any) -> dict[str, jax.Array]:
    return {
      "hand_pos": self.hand_pos(data),
      "block_pos": data.xpos[self.block_body],
      "block_quat": data.xquat[self.block_body],
    }

  def sample_goal(self, key: jax.Array, state: State) -> jax.Array:
    """A target-block position `goal_dist` from where it is (further than the success radius,
    so no trial starts solved), on the table, clear of the other block."""
    k_ang, k_dist = jax.random.split(key)
    pos = state.truth["block_pos"]
    ang = jax.random.uniform(k_ang, (16,), minval=-jnp.pi, maxval=jnp.pi)
    dist = jax.random.uniform(
      k_dist, (16,), minval=self.cfg.goal_dist[0], maxval=self.cfg.goal_dist[1]
    )
    g = self.cfg.goal_range
    cand = jnp.clip(pos[0, :2] + dist[:, None] * jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1), -g, g)
    clear = jnp.linalg.norm(cand - pos[1, :2], axis=-1) >= self.cfg.block_gap
    far = (
      jnp.linalg.norm(cand - pos[0, :2], axis=-1) >= self.cfg.goal_dist[0] - 1e-6
    )  # not clipped short
    score = 2 * (clear & far) + clear  # clear and far, else clear, else the first
    return jnp.concatenate([cand[jnp.argmax(score)], jnp.array([HALF])])

  def goal_state(self, state: State, goal: jax.Array, hand: jax.Array | None = None) -> State:
    adr = int(self.block_qadr[0])
    qpos = state.data.qpos.at[adr : adr + 3].set(goal)
    qpos = qpos.at[self.hand_qadr].set(jnp.asarray(self.cfg.home) if hand is None else hand)
    return self.set_configuration(state, qpos)

  def push_end_hand(self, state: State, goal: jax.Array) -> jax.Array:
    """Behind the target block at its goal, on the line of the push from where it stands, at the
    height the exploration pushes from (`exploration_aims`)."""
    push = goal[:2] - state.truth["block_pos"][0, :2]
    d = push / jnp.maximum(jnp.linalg.norm(push), 1e-6)
    return self._clip_hand(jnp.concatenate([goal[:2] - PUSH_BACK * d, jnp.array([PUSH_Z])]))

  def success(self, state: State, goal: jax.Array) -> dict[str, jax.Array]:
    error = jnp.linalg.norm(state.truth["block_pos"][0] - goal)
    return {
      "success": error < self.cfg.success_radius,
      "success_strict": error < self.cfg.success_radius_strict,
      "error": error,
    }

  def reach_point(self, state: State) -> jax.Array:
    return state.truth["block_pos"][0]

  def exploration_aims(self, key: jax.Array, state: State) -> tuple[jax.Array, jax.Array]:
    k_block, k_dir = jax.random.split(key)
    pos = state.truth["block_pos"][jax.random.bernoulli(k_block).astype(jnp.int32)]
    ang = jax.random.uniform(k_dir, (), minval=-jnp.pi, maxval=jnp.pi)
    d = jnp.stack([jnp.cos(ang), jnp.sin(ang), 0.0])
    low = jnp.array([1.0, 1.0, 0.0])
    z = jnp.array([0.0, 0.0, PUSH_Z])
    return pos * low - PUSH_BACK * d + z, pos * low + 0.10 * d + z

  def push_plan(self, state: State, goal: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The directed push of `exploration_aims` at the target block, along the line from it to
    `goal`: the hand approaches over the blocks (SAFE_Z) to the pre-push point PUSH_BACK behind
    it, goes down to PUSH_Z, then pushes through, the aim kept on the line through the block's
    centre as it turns, and holds still once the block is within 1 cm of the goal."""
    hand = state.truth["hand_pos"]
    block = state.truth["block_pos"][0, :2]
    to_goal = goal[:2] - block
    dist = jnp.linalg.norm(to_goal)
    d = to_goal / jnp.maximum(dist, 1e-6)
    rel = hand[:2] - block
    back = -(rel @ d)  # how far behind the block's centre, along the push
    side = jnp.abs(rel @ jnp.stack([-d[1], d[0]]))
    arrived = dist < 0.01
    ready = (back > HALF) & (back < PUSH_BACK + 0.02) & (side < 0.02) & (hand[2] < 0.05)
    contact = block - (HALF + FINGER_R) * d  # the finger on the block's back face
    push = jnp.concatenate([contact + jnp.minimum(dist, 0.04) * d, jnp.array([PUSH_Z])])
    pre = block - PUSH_BACK * d
    over = jnp.linalg.norm(hand[:2] - pre) < 0.015
    approach = jnp.concatenate([pre, jnp.where(over, PUSH_Z, SAFE_Z)[None]])
    to_go = jnp.linalg.norm(hand - approach) + jnp.where(over, 0.0, SAFE_Z - PUSH_Z)
    ready = ready | arrived
    return PushPlan(ready, approach, jnp.where(arrived, hand, push), jnp.where(ready, 0.0, to_go))

  def moved(self, before, after) -> jax.Array:
    return jnp.any(jnp.linalg.norm(after["block_pos"] - before["block_pos"], axis=-1) > 1e-3)
