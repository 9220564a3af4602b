"""Exploration rollouts as a `lax.scan` that emits frames, batched over episodes by `vmap`.

The exploration policy alternates segments of a few control steps. A segment is either a random
constant action, or a directed push: the fingertip goes to a point just before an object, then
pushes through it (a block along a random direction, the door's front face towards closed), with
action noise. Frames carry the geom poses, so images are rendered afterwards in bounded chunks
(`render_frames`), from the fixed camera and from a moving camera posed per frame.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from kpnerf_jax.config import CameraConfig, ExploreConfig
from kpnerf_jax.envs.base import Env, State
from kpnerf_jax._mjx import mujoco
from kpnerf_jax.envs.camera import Camera, named_camera, sample_moving_pose
from kpnerf_jax.envs.raycast import GeomPoses, Raycaster, to_uint8


@struct.dataclass
class PolicyState:
  directed: jax.Array  # () bool: this segment is a directed push
  phase: jax.Array  # () int32: 0 approach the pre-push point, 1 push through
  pre: jax.Array  # (3,) pre-push point
  aim: jax.Array  # (3,) push-through point
  action: jax.Array  # (3,) the constant action of a random segment
  left: jax.Array  # () int32 steps left in this segment


@struct.dataclass
class Frame:
  """One recorded control step: the scene before the action, and the action taken."""

  poses: GeomPoses
  qpos: jax.Array
  truth: dict[str, jax.Array]
  action: jax.Array  # (3,)
  moved: jax.Array  # () bool: an object moved during this step


def _new_segment(env: Env, cfg: ExploreConfig, key: jax.Array, state: State) -> PolicyState:
  k_mode, k_aim, k_act, k_len = jax.random.split(key, 4)
  pre, aim = env.exploration_aims(k_aim, state)
  action = jax.random.uniform(k_act, (3,), minval=-1.0, maxval=1.0)
  length = jax.random.randint(k_len, (), cfg.segment[0], cfg.segment[1] + 1)
  directed = jax.random.bernoulli(k_mode, cfg.directed_prob)
  # A directed push needs time to approach, so it lasts twice as long.
  return PolicyState(
    directed=directed,
    phase=jnp.zeros((), jnp.int32),
    pre=pre,
    aim=aim,
    action=action,
    left=jnp.where(directed, 2 * length, length),
  )


def explore_action(
  env: Env, cfg: ExploreConfig, key: jax.Array, ps: PolicyState, state: State
) -> tuple[jax.Array, PolicyState]:
  """The exploration policy: an action in [-1, 1]^3 and the next policy state."""
  k_seg, k_noise = jax.random.split(key)
  ps = jax.tree.map(
    lambda new, old: jnp.where(ps.left <= 0, new, old), _new_segment(env, cfg, k_seg, state), ps
  )
  hand = state.truth["hand_pos"]
  reached = jnp.linalg.norm(hand - ps.pre) < 0.02
  phase = jnp.where(ps.directed & reached, 1, ps.phase)
  target = jnp.where(phase == 1, ps.aim, ps.pre)
  directed = cfg.gain * (target - hand) / env.cfg.max_delta
  directed = directed + cfg.noise * jax.random.normal(k_noise, (3,))
  action = jnp.clip(jnp.where(ps.directed, directed, ps.action), -1.0, 1.0)
  return action, ps.replace(phase=phase, left=ps.left - 1)


def rollout(env: Env, cfg: ExploreConfig, key: jax.Array, steps: int) -> Frame:
  """One episode of `steps` frames from a random start (unbatched; vmap over keys)."""
  k_reset, k_seg, k_steps = jax.random.split(key, 3)
  state = env.reset(k_reset)
  ps = _new_segment(env, cfg, k_seg, state)

  def body(carry, k):
    state, ps = carry
    action, ps = explore_action(env, cfg, k, ps, state)
    nxt = env.step(state, action)
    frame = Frame(
      poses=GeomPoses.of(state.data),
      qpos=state.data.qpos,
      truth=state.truth,
      action=action,
      moved=env.moved(state.truth, nxt.truth),
    )
    return (nxt, ps), frame

  _, frames = jax.lax.scan(body, (state, ps), jax.random.split(k_steps, steps))
  return frames


def batched_rollout(
  env: Env, cfg: ExploreConfig, key: jax.Array, episodes: int, steps: int
) -> Frame:
  """Frames (episodes, steps, ...) of `episodes` independent rollouts, one jitted call."""
  return _batched_rollout_fn(env, cfg, steps)(jax.random.split(key, episodes))


@functools.lru_cache(maxsize=16)
def _batched_rollout_fn(env: Env, cfg: ExploreConfig, steps: int):
  return jax.jit(jax.vmap(lambda k: rollout(env, cfg, k, steps)))


def fixed_camera(env: Env) -> Camera:
  """The model's `fixed` camera (a world camera: its pose does not depend on the state)."""
  mj_data = mujoco.MjData(env.mj_model)
  mujoco.mj_forward(env.mj_model, mj_data)
  cam = named_camera(env.mj_model, mj_data, "fixed")
  return jax.tree.map(jnp.asarray, cam)


def moving_cameras(cfg: CameraConfig, key: jax.Array, n: int) -> Camera:
  """`n` moving-camera poses (batched leaves)."""
  return jax.vmap(lambda k: sample_moving_pose(k, cfg))(jax.random.split(key, n))


@functools.lru_cache(maxsize=16)
def make_frame_renderer(raycaster: Raycaster, size: int) -> Any:
  """A jitted fn(poses[B], cameras[B]) -> (rgb uint8 [B,S,S,3], seg int16 [B,S,S])."""

  def one(poses, cam):
    img = raycaster.render(poses, cam, size, size)
    return to_uint8(img.rgb), img.seg.astype(jnp.int16)

  return jax.jit(jax.vmap(one))
