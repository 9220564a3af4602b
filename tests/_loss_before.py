"""The train-render loss before issue 48's table of terms: `make_loss` and the auxiliary terms'
math of src/kpnerf_jax/train/render.py at commit f3a8128, copied verbatim and frozen as the
reference that tests/train/test_losses.py holds the table-driven loss (`train.losses`) to: the
same value, stats (the renamed keys mapped) and gradients on one batch of every recipe. Not to be
edited; the scene model, the renderer and eq. (5)'s `photometric_loss` are today's."""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from kpnerf_jax.config import KEYPOINT_MODELS, RenderTrainConfig
from kpnerf_jax.models.scene import SceneModel, final
from kpnerf_jax.render.rays import make_rays, pixel_centres
from kpnerf_jax.render.volume import photometric_loss
from kpnerf_jax.train.render import Batch, RenderData


def keypoint_separation(kp: jax.Array, scale: float = 0.1) -> jax.Array:
  """Mean Gaussian affinity of keypoint pairs (..., k, 3) in normalised units: small when apart."""
  d2 = jnp.sum((kp[..., :, None, :] - kp[..., None, :, :]) ** 2, axis=-1)
  k = kp.shape[-2]
  off = 1.0 - jnp.eye(k)
  return jnp.sum(jnp.exp(-d2 / (2 * scale**2)) * off, axis=(-1, -2)).mean() / (k * (k - 1))


def temporal_separation(
  kp: jax.Array, window: int, sigma: float, known: jax.Array | None = None
) -> jax.Array:
  """Minderer et al. (2019)'s separation loss: keypoints (F, k, 3) in F / window runs of `window`
  consecutive frames; per run, each keypoint's trajectory minus its mean over the run, and for
  every pair i != j the mean squared distance d2_ij of their centred trajectories; the loss is the
  mean over runs and pairs of exp(-d2_ij / (2 sigma^2)): 1 for keypoints that move together, 0
  for keypoints whose motions differ by much more than sigma. `known` (F, m, 3), the robot's
  points of a robot model, join as trajectories the learned keypoints must not repeat: the pairs
  of a learned keypoint with a known point count too (known pairs among themselves do not)."""
  k = kp.shape[1]
  pts = kp if known is None else jnp.concatenate([kp, known], axis=1)
  F, n = pts.shape[0], pts.shape[1]
  traj = pts.reshape(F // window, window, n, 3)
  centred = traj - traj.mean(axis=1, keepdims=True)
  d2 = jnp.mean(jnp.sum((centred[:, :, :, None] - centred[:, :, None]) ** 2, axis=-1), axis=1)
  learned = jnp.arange(n) < k
  pairs = (1.0 - jnp.eye(n)) * (learned[:, None] | learned[None, :])
  return jnp.sum(jnp.exp(-d2 / (2 * sigma**2)) * pairs, axis=(-1, -2)).mean() / jnp.sum(pairs)


def temporal_slowness(kp: jax.Array, window: int) -> jax.Array:
  """The mean squared step of keypoints (F, k, 3) between consecutive frames of each of the
  F / window runs of `window` frames (metres^2)."""
  F, k = kp.shape[0], kp.shape[1]
  traj = kp.reshape(F // window, window, k, 3)
  return jnp.mean(jnp.sum((traj[:, 1:] - traj[:, :-1]) ** 2, axis=-1))


def _foreground_distances(
  uv: jax.Array, images: jax.Array, robot_mask: jax.Array, plate: jax.Array, threshold: float
) -> tuple[jax.Array, jax.Array]:
  """Foreground pixels (F, H*W) float (some channel off the plate by more than `threshold`, not
  the robot's) and the squared distances (F, H*W, k), in image widths, from each pixel's centre to
  each keypoint's image position uv (F, k, 2)."""
  F, H, W = images.shape[:3]
  fg = jnp.any(jnp.abs(images - plate) > threshold, axis=-1) & ~robot_mask
  pix = pixel_centres(H, W)
  d2 = jnp.sum((pix[None, :, None, :] - uv[:, None, :, :]) ** 2, axis=-1) / W**2  # (F, HW, k)
  return fg.reshape(F, H * W).astype(jnp.float32), d2


def foreground_coverage(
  uv: jax.Array, images: jax.Array, robot_mask: jax.Array, plate: jax.Array, threshold: float
) -> jax.Array:
  """The foreground coverage loss: keypoints' image positions uv (F, k, 2) in pixels (u right, v
  down, pixel (0, 0)'s centre at (0.5, 0.5)), images (F, H, W, 3) in [0, 1], the robot's pixels
  and shadow robot_mask (F, H, W) and the robot-free plate (H, W, 3). A pixel is foreground where
  some channel differs from the plate's by more than `threshold` and it is not the robot's; the
  loss is the mean over foreground pixels of the squared distance, in image widths, to the
  nearest keypoint (0 for a frame without foreground)."""
  weight, d2 = _foreground_distances(uv, images, robot_mask, plate, threshold)
  return jnp.sum(weight * jnp.min(d2, axis=-1)) / jnp.maximum(jnp.sum(weight), 1.0)


def foreground_presence(
  uv: jax.Array, images: jax.Array, robot_mask: jax.Array, plate: jax.Array, threshold: float
) -> jax.Array:
  """Coverage's other direction (arguments as `foreground_coverage`'s): the mean, over the
  keypoints of the frames that hold foreground, of the squared distance in image widths from the
  keypoint to its nearest foreground pixel (0 where no frame holds any)."""
  weight, d2 = _foreground_distances(uv, images, robot_mask, plate, threshold)
  far = jnp.min(jnp.where(weight[..., None] > 0, d2, 2.0), axis=1)  # (F, k); 2: the diagonal's
  has = (jnp.sum(weight, axis=1) > 0).astype(jnp.float32)  # (F,)
  return jnp.sum(has[:, None] * far) / jnp.maximum(jnp.sum(has) * uv.shape[1], 1.0)


def rest_slowness(
  uv: jax.Array,
  depth: jax.Array,
  images: jax.Array,
  robot_mask: jax.Array,
  K: jax.Array,
  window: int,
  radius: float,
  threshold: float,
  reach: int = 0,
) -> tuple[jax.Array, jax.Array]:
  """Slowness where nothing moves: keypoints' image positions uv (F, k, 2) in pixels and
  viewing-axis depths (F, k) in metres, in F / window runs of `window` consecutive frames
  (images (F, H, W, 3) in [0, 1], the robot's pixels and shadow robot_mask (F, H, W), the
  camera's intrinsics K). Between consecutive frames a pixel changed where some channel differs
  by more than `threshold` and neither frame's robot mask, grown by `reach` pixels (a square),
  covers it; a keypoint rests on a step
  where no changed pixel lies within radius * W pixels of its position in either frame. Its step
  is measured at the pair's mean depth zbar, held fixed: (zbar du / fx)^2 + (zbar dv / fy)^2 +
  dz^2 (metres^2; the 3-D step less the cross term, so a keypoint gains nothing by coming closer
  to the camera). Returns (the mean squared step over resting pairs, 0 where none rests; the
  share of pairs that rest)."""
  F, H, W = images.shape[:3]
  k = uv.shape[1]
  runs = F // window
  im = images.reshape(runs, window, H * W, 3)
  if reach > 0:
    size = (1, 2 * reach + 1, 2 * reach + 1)
    robot_mask = jax.lax.reduce_window(
      robot_mask, False, jax.lax.bitwise_or, size, (1, 1, 1), "SAME"
    )
  rm = robot_mask.reshape(runs, window, H * W)
  changed = jnp.any(jnp.abs(im[:, 1:] - im[:, :-1]) > threshold, axis=-1) & ~(
    rm[:, 1:] | rm[:, :-1]
  )
  u = uv.reshape(runs, window, k, 2)
  z = depth.reshape(runs, window, k)
  pix = pixel_centres(H, W)  # (HW, 2)

  still = jax.lax.stop_gradient(u)
  d2 = jnp.sum((pix[:, None, :] - still[:, :, None, :, :]) ** 2, axis=-1)  # (runs, window, HW, k)
  near = d2 < (radius * W) ** 2  # each frame's pixels within reach of each keypoint
  rest = ~jnp.any(changed[..., None] & (near[:, :-1] | near[:, 1:]), axis=2)
  zbar = jax.lax.stop_gradient(0.5 * (z[:, 1:] + z[:, :-1]))
  duv = (u[:, 1:] - u[:, :-1]) / jnp.stack([K[0, 0], K[1, 1]])
  step2 = zbar**2 * jnp.sum(duv**2, axis=-1) + (z[:, 1:] - z[:, :-1]) ** 2
  g = rest.astype(jnp.float32)
  return jnp.sum(g * step2) / jnp.maximum(jnp.sum(g), 1.0), jnp.mean(g)


def keypoint_surface_gap(
  depth: jax.Array,
  distance: jax.Array,
  opacity: jax.Array,
  directions: jax.Array,
  c2w: jax.Array,
  on_robot: jax.Array | None = None,
) -> jax.Array:
  """Keypoints' viewing-axis depths (F, k) against the field's surface on the rays through their
  pixels: the rays' rendered expected distance `distance` (F, k) (sum_i w_i s_i along unit
  `directions` (F, k, 3) of the camera c2w) and `opacity` (F, k). The surface's viewing-axis depth
  is distance / opacity times the direction's component along the camera's view axis (-z). The
  mean squared gap (metres^2), weighted by the opacity (a ray that hits nothing sets no depth),
  keypoints on robot pixels `on_robot` (F, k) bool left out. The surface is held fixed."""
  forward = -c2w[:3, 2]
  cos = jnp.einsum("fkc,c->fk", directions, forward, precision="highest")
  surface = jax.lax.stop_gradient(distance / jnp.maximum(opacity, 1e-6) * cos)
  g = jax.lax.stop_gradient(opacity)
  if on_robot is not None:
    g = jnp.where(on_robot, 0.0, g)
  return jnp.sum(g * (depth - surface) ** 2) / jnp.maximum(jnp.sum(g), 1e-6)


def make_loss(model: SceneModel, cfg: RenderTrainConfig) -> Callable:
  def encode(params, images, robot, K, c2w, mask=None, plate=None):  # c2w (4, 4) or (F, 4, 4)
    c2w_axis = 0 if c2w.ndim == 3 else None
    return jax.vmap(
      lambda im, r, c, m: model.apply(params, im, K, c, r, m, plate, method=SceneModel.encode),
      in_axes=(0, 0, c2w_axis, None if mask is None else 0),
    )(images, robot, c2w, mask)

  def loss_fn(params, batch: Batch, key, data: RenderData, step: jax.Array | int = 0):
    enc = encode(
      params, batch.images, batch.robot, data.K_fixed, data.c2w_fixed, batch.robot_mask, data.plate
    )
    keys = jax.random.split(key, batch.images.shape[0])
    outs = jax.vmap(lambda c, r, k: model.apply(params, c, r, k, method=SceneModel.render))(
      enc["cond"], batch.rays, keys
    )
    pred = final(outs).rgb
    targets = batch.targets
    mse = photometric_loss(pred, targets)
    loss = mse
    stats = {"train/mse": mse, "train/psnr": -10.0 * jnp.log10(jnp.maximum(mse, 1e-10))}
    if "coarse" in outs and "fine" in outs:
      coarse = photometric_loss(outs["coarse"].rgb, targets)
      loss = loss + coarse
      stats["train/mse_coarse"] = coarse
    if "interlevel" in outs:  # trains the proposal MLP alone (stop gradients inside)
      interlevel = jnp.mean(outs["interlevel"])
      loss = loss + interlevel
      stats["train/interlevel"] = interlevel
    if cfg.field.model in KEYPOINT_MODELS:
      kp = enc["keypoints"]
      stats["train/kp_spread_cm"] = 100.0 * jnp.mean(jnp.std(kp, axis=0))
      if cfg.keypoint_separation > 0 and kp.shape[-2] > 1:
        sep = keypoint_separation(model.normalise(kp))  # the learned keypoints
        loss = loss + cfg.keypoint_separation * sep
        stats["train/kp_separation"] = sep
      stats["train/heat_spread"] = jnp.mean(enc["spread"])
      if cfg.keypoint_concentration > 0:
        loss = loss + cfg.keypoint_concentration * jnp.mean(enc["spread"] ** 2)
      if cfg.temporal_separation > 0 and kp.shape[-2] + ("robot_points" in enc) > 1:
        tsep = temporal_separation(kp, cfg.window, cfg.temporal_sigma, enc.get("robot_points"))
        loss = loss + cfg.temporal_separation * tsep
        stats["train/temporal_separation"] = tsep
      if cfg.temporal_slowness > 0:
        slow = temporal_slowness(kp, cfg.window)
        loss = loss + cfg.temporal_slowness * slow
        stats["train/temporal_slowness"] = slow
      if cfg.foreground_coverage > 0:
        cover = foreground_coverage(
          enc["uv"], batch.images, batch.robot_mask, data.plate, cfg.foreground_threshold
        )
        loss = loss + cfg.foreground_coverage * cover
        stats["train/foreground_coverage"] = cover
      if cfg.foreground_presence > 0:
        present = foreground_presence(
          enc["uv"], batch.images, batch.robot_mask, data.plate, cfg.foreground_threshold
        )
        loss = loss + cfg.foreground_presence * present
        stats["train/foreground_presence"] = present
      if cfg.rest_slowness > 0:
        rest, share = rest_slowness(
          enc["uv"],
          enc["depth"],
          batch.images,
          batch.robot_mask,
          data.K_fixed,
          cfg.window,
          cfg.rest_radius,
          cfg.foreground_threshold,
          cfg.rest_reach,
        )
        on = jnp.asarray(step) >= int(round(cfg.rest_start * cfg.steps))  # after rest_start
        loss = loss + jnp.where(on, cfg.rest_slowness, 0.0) * rest
        stats["train/rest_slowness"] = rest
        stats["train/rest_share"] = share
      if cfg.keypoint_surface > 0:  # the field's depth on each keypoint's ray, the field held fixed
        lo, hi = jnp.asarray(cfg.field.box_lo), jnp.asarray(cfg.field.box_hi)
        uv_k = jax.lax.stop_gradient(enc["uv"])  # (F, k, 2)
        rays_k = make_rays(uv_k, data.K_fixed, data.c2w_fixed, lo, hi)
        held, cond = jax.lax.stop_gradient((params, enc["cond"]))
        render = lambda c, r: model.apply(held, c, r, None, method=SceneModel.render)
        surf = final(jax.vmap(render)(cond, rays_k))
        on_robot = None
        if batch.robot_mask is not None:
          H, W = batch.robot_mask.shape[1:]
          px = jnp.clip(jnp.floor(uv_k).astype(jnp.int32), 0, jnp.array([W - 1, H - 1]))
          on_robot = jax.vmap(lambda m, p: m[p[:, 1], p[:, 0]])(batch.robot_mask, px)
        gap = keypoint_surface_gap(
          enc["depth"], surf.depth, surf.opacity, rays_k.directions, data.c2w_fixed, on_robot
        )
        loss = loss + cfg.keypoint_surface * gap
        stats["train/surface_gap_cm"] = 100.0 * jnp.sqrt(gap)
      if cfg.multiview_consistency > 0:
        moving = encode(params, batch.moving_images, batch.robot, data.K_moving, batch.moving_c2w)
        gap = jnp.mean(
          jnp.sum((model.normalise(moving["keypoints"]) - model.normalise(kp)) ** 2, axis=-1)
        )
        loss = loss + cfg.multiview_consistency * gap
        stats["train/multiview_gap"] = gap
    stats["train/loss"] = loss
    return loss, stats

  return loss_fn
