"""The read-out with memory inside the closed loop: the change-gated tracker and its sure gate, one
frame at a time, as pure JAX (not in the paper).

`kpnerf encode --track` passes a dataset's per-frame keypoints through `metrics.track_changed` (a
keypoint takes its frame's position only where the image changed within `radius` pixels of the
pixel it was last taken at, robot pixels of either frame left out) and, with `--track sure`, holds
it too where its heatmap's spread exceeds SURE times its median over the training frames
(`metrics.unsure_where`). The dynamics of a robot-aware model are trained on those keypoints; an
MPC episode that plans on them has to read its frames the same way. `track_step` is that tracker
for one new frame, its memory (`TrackState`) carried through the episode's `lax.scan`, so that the
keypoints the planner sees at step t are the ones `encode --track sure` gives on the same frames
(tests/control/test_readout.py checks it against the numpy tracker on a recorded episode).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class TrackState:
  """The tracker's memory: the held keypoints (k, 3), the pixels uv (k, 2) they were last taken at,
  and the frame before (its image (S, S, 3) in [0, 1] and robot pixels (S, S)); `started` False
  until the episode's first frame is read (which every keypoint takes)."""

  kp: jax.Array
  uv: jax.Array
  image: jax.Array
  robot: jax.Array
  started: jax.Array


def track_init(k: int, size: int) -> TrackState:
  """The memory before an episode's first frame."""
  return TrackState(
    kp=jnp.zeros((k, 3)),
    uv=jnp.zeros((k, 2)),
    image=jnp.zeros((size, size, 3)),
    robot=jnp.zeros((size, size), bool),
    started=jnp.zeros((), bool),
  )


def pixel_of(uv: jax.Array, H: int, W: int) -> tuple[jax.Array, jax.Array]:
  """Columns u and rows v (int32) of the pixels holding uv (k, 2), clipped to an H x W image
  (`metrics.pixel_of`)."""
  u = jnp.clip(jnp.floor(uv[:, 0]).astype(jnp.int32), 0, W - 1)
  return u, jnp.clip(jnp.floor(uv[:, 1]).astype(jnp.int32), 0, H - 1)


def near_change(changed: jax.Array, uv: jax.Array, radius: int) -> jax.Array:
  """(k,) bool: whether `changed` (H, W) holds a True pixel within `radius` pixels (a square,
  clipped at the border) of the pixel holding each of uv (k, 2): `metrics.dilate` then
  `metrics.pixel_of`, at the k pixels only."""
  u, v = pixel_of(uv, *changed.shape)
  padded = jnp.pad(changed, radius)  # False beyond the border: no wrapping
  side = 2 * radius + 1
  window = lambda uu, vv: jax.lax.dynamic_slice(padded, (vv, uu), (side, side))
  return jax.vmap(lambda uu, vv: jnp.any(window(uu, vv)))(u, v)


def covered(robot: jax.Array, uv: jax.Array) -> jax.Array:
  """(k,) bool: whether the robot's pixels robot (H, W) cover the pixel of each of uv (k, 2)
  (`metrics.covered_where` for one frame)."""
  u, v = pixel_of(uv, *robot.shape)
  return robot[v, u]


def track_step(
  ts: TrackState,
  kp: jax.Array,
  uv: jax.Array,
  image: jax.Array,
  robot: jax.Array,
  unsure: jax.Array,
  radius: int,
  threshold: float,
) -> tuple[TrackState, jax.Array, jax.Array]:
  """One frame through the tracker: its per-frame keypoints kp (k, 3) and their pixels uv (k, 2),
  its image (S, S, 3) in [0, 1], robot pixels (S, S) bool and `unsure` (k,) bool (the sure gate;
  all False for the tracker alone). Returns (the new memory, the keypoints read (k, 3), where each
  took its frame's position (k,) bool: every keypoint in the first frame)."""
  changed = jnp.abs(image - ts.image).max(axis=-1) > threshold
  changed &= ~(robot | ts.robot)
  took = jnp.where(ts.started, near_change(changed, ts.uv, radius) & ~unsure, True)
  out = jnp.where(took[:, None], kp, ts.kp)
  last = jnp.where(took[:, None], uv, ts.uv)
  return TrackState(out, last, image, robot, jnp.ones((), bool)), out, took
