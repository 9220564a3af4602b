"""Image metrics (MSE, PSNR, SSIM) and the keypoint-binding measure."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def mse(a: jax.Array, b: jax.Array, mask: jax.Array | None = None) -> jax.Array:
  """Mean squared error over (..., H, W, C), optionally over masked pixels (..., H, W) only."""
  err = jnp.mean((a - b) ** 2, axis=-1)
  if mask is None:
    return jnp.mean(err, axis=(-1, -2))
  return jnp.sum(err * mask, axis=(-1, -2)) / jnp.maximum(jnp.sum(mask, axis=(-1, -2)), 1)


def psnr(err: jax.Array) -> jax.Array:
  """PSNR in dB of images in [0, 1] from their mean squared error."""
  return -10.0 * jnp.log10(jnp.maximum(err, 1e-10))


def ssim(
  a: jax.Array,
  b: jax.Array,
  size: int = 11,
  sigma: float = 1.5,
  k1: float = 0.01,
  k2: float = 0.03,
) -> jax.Array:
  """Structural similarity (Wang et al. 2004) of (..., H, W, C) images in [0, 1], averaged over
  the valid pixels and channels: dm-pix's, with its Gaussian window (11 pixels, sigma 1.5) cut to
  the image where the image is smaller."""
  import dm_pix

  size = min(size, a.shape[-3], a.shape[-2])
  return dm_pix.ssim(a, b, max_val=1.0, filter_size=size, filter_sigma=sigma, k1=k1, k2=k2)


MOVING_STEP = 1e-3  # metres: a body whose frame-to-frame step is longer moves (keypoint_binding)


def _corr(dk: np.ndarray, db: np.ndarray) -> np.ndarray:
  """Displacement correlations (k,) of keypoint steps dk (M, k, 3) with one body's db (M, 3)."""
  num = np.einsum("mkc,mc->k", dk, db)
  den = np.sqrt(np.einsum("mkc,mkc->k", dk, dk) * np.einsum("mc,mc->", db, db))
  return np.where(den > 1e-12, num / np.maximum(den, 1e-12), 0.0)


def pixel_of(uv: np.ndarray, H: int, W: int) -> tuple[np.ndarray, np.ndarray]:
  """Columns u and rows v (int) of the pixels holding image positions uv (..., 2), clipped to
  an H x W image (pixel (0, 0)'s centre at (0.5, 0.5))."""
  u = np.clip(np.floor(uv[..., 0]).astype(int), 0, W - 1)
  return u, np.clip(np.floor(uv[..., 1]).astype(int), 0, H - 1)


def dilate(mask: np.ndarray, reach: int) -> np.ndarray:
  """Masks (..., H, W) bool grown by `reach` pixels (a square), without wrapping at the border."""
  out = mask.copy()
  H, W = mask.shape[-2:]
  for dy in range(-reach, reach + 1):
    for dx in range(-reach, reach + 1):
      sy, sx = slice(max(dy, 0), H + min(dy, 0)), slice(max(dx, 0), W + min(dx, 0))
      ty, tx = slice(max(-dy, 0), H + min(-dy, 0)), slice(max(-dx, 0), W + min(-dx, 0))
      out[..., ty, tx] |= mask[..., sy, sx]
  return out


def robot_borders(seg: np.ndarray, body_ids: np.ndarray, robot: np.ndarray, reach: int = 2):
  """(N, B) bool: in which frames of segmentations seg (N, H, W) the robot's pixels robot (N, H,
  W) bool (`train.render.robot_pixels`) lie within `reach` pixels (a square) of each body's pixels
  (geom id body_ids[b]), or the body shows no pixel at all: where the robot may hide part of the
  body from the camera."""
  near = dilate(robot, reach)
  out = np.zeros((seg.shape[0], len(body_ids)), bool)
  for b, g in enumerate(body_ids):
    body = seg == g
    out[:, b] = (body & near).any(axis=(1, 2)) | ~body.any(axis=(1, 2))
  return out


def hold_covered(
  kp: np.ndarray, uv: np.ndarray, robot: np.ndarray, episode: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
  """Object permanence for a per-frame encoder (a diagnostic, not in the paper): keypoints (N, k,
  3) of consecutive frames, their pixels uv (N, k, 2) and the frames' robot pixels robot (N, H, W)
  bool. A keypoint whose pixel the robot covers in a frame keeps its position of the frame before
  (held positions carry on), within runs of equal `episode` (N,): where the robot hides what a
  keypoint marks, no single frame shows where that is. Returns the held keypoints and which were
  covered (N, k)."""
  kp = np.asarray(kp)
  N, H, W = robot.shape
  covered = covered_where(uv, robot)  # (N, k)
  return hold_where(kp, covered, episode), covered


def covered_where(uv: np.ndarray, robot: np.ndarray) -> np.ndarray:
  """(N, k) bool: where the robot's pixels robot (N, H, W) cover the pixel of each keypoint's
  image position uv (N, k, 2) in its own frame (the cover gate of `kpnerf encode --track cover`)."""
  N, H, W = robot.shape
  u, v = pixel_of(np.asarray(uv), H, W)
  return np.asarray(robot)[np.arange(N)[:, None], v, u]


def hold_where(x: np.ndarray, hold: np.ndarray, episode: np.ndarray) -> np.ndarray:
  """Values x (N, k, ...) of consecutive frames, each (frame, k) where `hold` (N, k) is True
  replaced by its value of the frame before (held values carry on), within runs of equal
  `episode` (N,); an episode's first frame keeps its own."""
  out = np.array(x, copy=True)
  mask = np.asarray(hold).reshape(hold.shape + (1,) * (out.ndim - 2))
  for t in range(1, len(out)):
    if episode[t] == episode[t - 1]:
      out[t] = np.where(mask[t], out[t - 1], out[t])
  return out


def unsure_where(spread: np.ndarray, reference: np.ndarray, factor: float) -> np.ndarray:
  """(N, k) bool: where a keypoint's heatmap spread (N, k) (`encoder.heatmap_spread`) exceeds
  `factor` times its reference spread (k,) (its median over the training frames): its mass split
  over places, as where the hand covers the block it marks, so its frame's position is a guess."""
  return np.asarray(spread) > factor * np.asarray(reference)[None, :]


def track_changed(
  kp: np.ndarray,
  uv: np.ndarray,
  images: np.ndarray,
  robot: np.ndarray,
  episode: np.ndarray,
  radius: int = 2,
  threshold: float = 0.1,
  hold: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
  """A change-gated tracker over a per-frame encoder's keypoints (not in the paper): keypoints
  (N, k, 3) of consecutive frames, their pixels uv (N, k, 2), the frames' images (N, H, W, C)
  (uint8, or floats in [0, 1]) and robot pixels robot (N, H, W) bool. A keypoint takes its frame's
  position only where the image changed (some channel by more than `threshold`) within `radius`
  pixels of the pixel it was last taken at, robot pixels of either frame left out; elsewhere it
  keeps its position of the frame before, within runs of equal `episode` (N,). Where nothing near
  a keypoint changed, its block has not moved, so the encoder's jitter there and its jumps where
  the robot hides the block are both held; the images and the robot's pixels decide
  (`binding_scores` passes its geometry's, `train.render.robot_pixels` without a plate, so its
  shadow counts as a change). `hold` (N, k) bool: where True a keypoint keeps its position of the
  frame before whatever changed near it (`unsure_where`: its heatmap is spread). Returns the
  tracked keypoints and where they took the frame's position (N, k) bool (True in an episode's
  first frame)."""
  kp, uv = np.asarray(kp), np.asarray(uv)
  N, H, W = robot.shape
  img = np.asarray(images, np.float32)
  if np.asarray(images).dtype == np.uint8:
    img = img / 255.0
  changed = np.zeros((N, H, W), bool)
  changed[1:] = np.abs(img[1:] - img[:-1]).max(axis=-1) > threshold
  changed[1:] &= ~(robot[1:] | robot[:-1])
  near = dilate(changed, radius)
  out, last = kp.copy(), uv.copy()
  took = np.ones(kp.shape[:2], bool)
  for t in range(1, N):
    if episode[t] != episode[t - 1]:
      continue
    u, v = pixel_of(last[t - 1], H, W)
    took[t] = near[t, v, u] if hold is None else near[t, v, u] & ~hold[t]
    out[t] = np.where(took[t][:, None], kp[t], out[t - 1])
    last[t] = np.where(took[t][:, None], uv[t], last[t - 1])
  return out, took


def keypoint_binding(
  kp: np.ndarray,
  bodies: np.ndarray,
  episode: np.ndarray,
  names: list[str],
  occluded: np.ndarray | None = None,
) -> dict:
  """How well each keypoint follows a moving body.

  kp (N, k, 3) and bodies (N, B, 3) world positions over frames, `episode` (N,) ids. For each
  keypoint and body: mean distance, and the correlation of their frame-to-frame displacements
  within episodes (sum dkp . dbody / sqrt(sum |dkp|^2 sum |dbody|^2), 1 = moves with it). The
  keypoint's spread is its std over frames. Each keypoint is assigned the body it follows best.

  `while_moving` splits each body's steps at MOVING_STEP: per body, the best keypoint's
  correlation over the steps where the body moves, and that keypoint's mean step (cm) on those
  steps and on the steps where the body rests. A keypoint that moves with a block but jitters
  while it rests scores high there and low in `best_corr_per_body`, whose sums the many resting
  steps dominate.

  `occluded` (N, B) bool (`robot_borders`: the robot may hide part of the body in that frame)
  adds `unoccluded_rest`, a diagnostic: per body, the best correlation with the resting steps
  that touch an occluded frame left out (every moving step kept), and how many were left out.
  A keypoint that jumps when the robot hides its block, and is still otherwise, scores high there.
  """
  same = episode[1:] == episode[:-1]
  dk = (kp[1:] - kp[:-1])[same]  # (M, k, 3)
  db = (bodies[1:] - bodies[:-1])[same]  # (M, B, 3)
  corr = np.stack([_corr(dk, db[:, i]) for i in range(db.shape[1])], axis=1)  # (k, B)
  dist = np.linalg.norm(kp[:, :, None, :] - bodies[:, None, :, :], axis=-1).mean(0)  # (k, B)
  spread = np.linalg.norm(kp.std(axis=0), axis=-1)  # (k,)
  rows = []
  for j in range(kp.shape[1]):
    b = int(np.argmax(corr[j]))
    rows.append(
      {
        "keypoint": j,
        "spread_cm": float(100 * spread[j]),
        "follows": names[b],
        "displacement_corr": float(corr[j, b]),
        "distance_cm": float(100 * dist[j, b]),
        "corr": {n: float(corr[j, i]) for i, n in enumerate(names)},
        "distance_cm_to": {n: float(100 * dist[j, i]) for i, n in enumerate(names)},
      }
    )
  best = {n: float(corr[:, i].max()) for i, n in enumerate(names)}
  step_kp = np.linalg.norm(dk, axis=-1)  # (M, k)
  while_moving = {}
  for i, n in enumerate(names):
    moving = np.linalg.norm(db[:, i], axis=-1) > MOVING_STEP
    c = _corr(dk[moving], db[moving, i])  # 0 for every keypoint where the body never moves
    j = int(np.argmax(c))
    while_moving[n] = {
      "best_corr": float(c[j]),
      "keypoint": j,
      "moving_steps": int(moving.sum()),
      "resting_steps": int((~moving).sum()),
      "keypoint_step_cm_moving": float(100 * step_kp[moving, j].mean()) if moving.any() else 0.0,
      "keypoint_step_cm_resting": float(100 * step_kp[~moving, j].mean())
      if (~moving).any()
      else 0.0,
    }
  out = {}
  if occluded is not None:
    occ = (occluded[1:] | occluded[:-1])[same]  # (M, B)
    out["unoccluded_rest"] = {}
    for i, n in enumerate(names):
      keep = (np.linalg.norm(db[:, i], axis=-1) > MOVING_STEP) | ~occ[:, i]
      c = _corr(dk[keep], db[keep, i])
      j = int(np.argmax(c))
      out["unoccluded_rest"][n] = {
        "best_corr": float(c[j]),
        "keypoint": j,
        "steps_left_out": int((~keep).sum()),
      }
  return {
    **out,
    "keypoints": rows,
    "best_corr_per_body": best,
    "while_moving": while_moving,
    "bodies_followed": sorted({r["follows"] for r in rows if r["displacement_corr"] > 0.5}),
    "collapsed": int(np.sum(spread < 0.01)),
  }


def linear_probe_r2(
  x_train: np.ndarray,
  y_train: np.ndarray,
  x_test: np.ndarray,
  y_test: np.ndarray,
  ridge: float = 1e-3,
) -> float:
  """R^2 on test frames of a ridge regression from representations x (N, D) to targets y (N, T)."""
  mu_x, mu_y = x_train.mean(0), y_train.mean(0)
  sd = x_train.std(0) + 1e-8
  a = (x_train - mu_x) / sd
  w = np.linalg.solve(a.T @ a + ridge * len(a) * np.eye(a.shape[1]), a.T @ (y_train - mu_y))
  pred = ((x_test - mu_x) / sd) @ w + mu_y
  ss_res = np.sum((y_test - pred) ** 2)
  ss_tot = np.sum((y_test - y_test.mean(0)) ** 2)
  return float(1.0 - ss_res / max(ss_tot, 1e-12))
