"""The train-render loss as a table: eq. (5)'s photometric loss, and the optional terms, each a
small pure function registered under the name of its weight in RenderTrainConfig.

The loss is `photometric` plus the sum over `TERMS` of weight * value, for the terms whose weight
is positive (decided when the loss is traced: a term at weight 0 is not in the program at all).
Each term's value is logged as `train/<its weight's name>`, with any diagnostics of its own
beside it. Every term acts on keypoints (config.KEYPOINT_LOSSES names the same weights), so only
a keypoint model's loss has any. The math of each term is a function of arrays below; its entry in
the table reads those arrays from the one `LossContext` that `train.render.make_loss` builds per
step.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from kpnerf_jax.config import RenderTrainConfig
from kpnerf_jax.models.scene import SceneModel, final
from kpnerf_jax.render.rays import make_rays, pixel_centres
from kpnerf_jax.render.volume import photometric_loss

Stats = dict[str, jax.Array]


# --------------------------------------------------------------------------- eq. (5)


def photometric(outs: dict[str, Any], targets: jax.Array) -> tuple[jax.Array, Stats]:
  """Eq. (5), sum_r ||C(r) - C_hat(r)||^2 (as the mean over rays, `photometric_loss`), of the
  finest colours a render `outs` (SceneModel.render, vmapped over frames) gives against the
  pixels' `targets` (F, R, 3); a hierarchical sampler's coarse colours add their own (NeRF's
  coarse + fine loss), and the proposal sampler its interlevel loss, which trains the proposal MLP
  alone (stop gradients inside). Returns (loss, stats: the MSE and PSNR of the finest colours and
  the two extra parts where there)."""
  mse = photometric_loss(final(outs).rgb, targets)
  loss = mse
  stats = {"train/mse": mse, "train/psnr": -10.0 * jnp.log10(jnp.maximum(mse, 1e-10))}
  if "coarse" in outs and "fine" in outs:
    coarse = photometric_loss(outs["coarse"].rgb, targets)
    loss = loss + coarse
    stats["train/mse_coarse"] = coarse
  if "interlevel" in outs:
    interlevel = jnp.mean(outs["interlevel"])
    loss = loss + interlevel
    stats["train/interlevel"] = interlevel
  return loss, stats


def encode_frames(
  model: SceneModel,
  params: Any,
  images: jax.Array,
  robot: jax.Array,
  K: jax.Array,
  c2w: jax.Array,
  mask: jax.Array | None = None,
  plate: jax.Array | None = None,
) -> dict[str, jax.Array]:
  """SceneModel.encode of F images (F, S, S, 3) with their robot states (F, 3), seen by one camera
  (c2w (4, 4)) or one each (c2w (F, 4, 4)); a mask_robot model's masks (F, S, S) and plate."""
  c2w_axis = 0 if c2w.ndim == 3 else None
  return jax.vmap(
    lambda im, r, c, m: model.apply(params, im, K, c, r, m, plate, method=SceneModel.encode),
    in_axes=(0, 0, c2w_axis, None if mask is None else 0),
  )(images, robot, c2w, mask)


# --------------------------------------------------------------------------- the terms' math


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


# --------------------------------------------------------------------------- the table


class LossContext(NamedTuple):
  """What the terms read, built once per loss evaluation: the config and the model, the parameters
  being differentiated, the encoder's output on the batch's fixed-camera images (`enc`: keypoints
  (F, k, 3), their heatmaps' spread (F, k), image positions uv (F, k, 2) and depths (F, k), the
  field's condition `cond`, a robot model's known `robot_points`), the batch, the data on the
  device, and the step (for a term that starts late)."""

  cfg: RenderTrainConfig
  model: SceneModel
  params: Any
  enc: dict[str, jax.Array]
  batch: Any  # train.render.Batch (render imports this module, not the other way round)
  data: Any  # train.render.RenderData
  step: jax.Array | int


@dataclasses.dataclass(frozen=True)
class Term:
  """One optional loss term: `fn(ctx) -> (value, extra stats)`, pure; the config field `name` is
  its weight. `applies(ctx)` (at trace time) says whether the model has what the term needs (a
  term at a positive weight that does not apply adds nothing); `schedule(ctx)`, where given, is
  the weight at ctx.step (for a term that starts late), else the weight is the config's."""

  name: str
  fn: Callable[[LossContext], tuple[jax.Array, Stats]]
  applies: Callable[[LossContext], bool] | None = None
  schedule: Callable[[LossContext], Any] | None = None

  def weight(self, ctx: LossContext) -> Any:
    """The term's weight at ctx.step."""
    return getattr(ctx.cfg, self.name) if self.schedule is None else self.schedule(ctx)


TERMS: dict[str, Term] = {}  # weight name -> term, in the order the loss adds them


def term(name: str, **kw: Any) -> Callable:
  """Registers the decorated function as the term weighted by config field `name`."""

  def register(fn: Callable[[LossContext], tuple[jax.Array, Stats]]) -> Callable:
    TERMS[name] = Term(name, fn, **kw)
    return fn

  return register


def _k(ctx: LossContext) -> int:
  return ctx.enc["keypoints"].shape[-2]


@term("keypoint_separation", applies=lambda ctx: _k(ctx) > 1)
def keypoint_separation_term(ctx: LossContext) -> tuple[jax.Array, Stats]:
  """Keeps the learned keypoints apart (not in the paper): their mean pairwise Gaussian affinity
  in the normalised scene box."""
  return keypoint_separation(ctx.model.normalise(ctx.enc["keypoints"])), {}


@term("keypoint_concentration")
def keypoint_concentration_term(ctx: LossContext) -> tuple[jax.Array, Stats]:
  """The mean squared heatmap spread (not in the paper): each heatmap's mass in one place."""
  return jnp.mean(ctx.enc["spread"] ** 2), {}


@term("temporal_separation", applies=lambda ctx: _k(ctx) + ("robot_points" in ctx.enc) > 1)
def temporal_separation_term(ctx: LossContext) -> tuple[jax.Array, Stats]:
  """Minderer et al. (2019)'s separation of the keypoints' trajectories over each window, a robot
  model's known points among them."""
  enc, cfg = ctx.enc, ctx.cfg
  sep = temporal_separation(
    enc["keypoints"], cfg.window, cfg.temporal_sigma, enc.get("robot_points")
  )
  return sep, {}


@term("temporal_slowness")
def temporal_slowness_term(ctx: LossContext) -> tuple[jax.Array, Stats]:
  """The keypoints' mean squared step between consecutive frames of a window (metres^2)."""
  return temporal_slowness(ctx.enc["keypoints"], ctx.cfg.window), {}


def _foreground_args(ctx: LossContext) -> tuple:
  b = ctx.batch
  return ctx.enc["uv"], b.images, b.robot_mask, ctx.data.plate, ctx.cfg.foreground_threshold


@term("foreground_coverage")
def foreground_coverage_term(ctx: LossContext) -> tuple[jax.Array, Stats]:
  """Each foreground pixel's squared image distance to its nearest keypoint (mask_robot models)."""
  return foreground_coverage(*_foreground_args(ctx)), {}


@term("foreground_presence")
def foreground_presence_term(ctx: LossContext) -> tuple[jax.Array, Stats]:
  """Each keypoint's squared image distance to its nearest foreground pixel (mask_robot models)."""
  return foreground_presence(*_foreground_args(ctx)), {}


def _rest_weight(ctx: LossContext) -> jax.Array:
  """rest_slowness from step round(rest_start * steps) on, 0 before."""
  cfg = ctx.cfg
  on = jnp.asarray(ctx.step) >= int(round(cfg.rest_start * cfg.steps))
  return jnp.where(on, cfg.rest_slowness, 0.0)


@term("rest_slowness", schedule=_rest_weight)
def rest_slowness_term(ctx: LossContext) -> tuple[jax.Array, Stats]:
  """Slowness of the keypoints near which the image does not change (mask_robot models, windows);
  logs the share of (keypoint, step) pairs that rest as `rest_share`."""
  cfg, b = ctx.cfg, ctx.batch
  rest, share = rest_slowness(
    ctx.enc["uv"],
    ctx.enc["depth"],
    b.images,
    b.robot_mask,
    ctx.data.K_fixed,
    cfg.window,
    cfg.rest_radius,
    cfg.foreground_threshold,
    cfg.rest_reach,
  )
  return rest, {"rest_share": share}


@term("keypoint_surface")
def keypoint_surface_term(ctx: LossContext) -> tuple[jax.Array, Stats]:
  """The squared gap (metres^2) between each keypoint's depth and the field's surface on the
  fixed camera's ray through its pixel, rendered with the parameters and the condition held fixed
  (so only the encoder learns from it); keypoints on the robot's pixels left out where the mask is
  known. Logs the root of the gap in centimetres as `surface_gap_cm`."""
  cfg, data, batch, enc = ctx.cfg, ctx.data, ctx.batch, ctx.enc
  lo, hi = jnp.asarray(cfg.field.box_lo), jnp.asarray(cfg.field.box_hi)
  uv_k = jax.lax.stop_gradient(enc["uv"])  # (F, k, 2)
  rays_k = make_rays(uv_k, data.K_fixed, data.c2w_fixed, lo, hi)
  held, cond = jax.lax.stop_gradient((ctx.params, enc["cond"]))
  render = lambda c, r: ctx.model.apply(held, c, r, None, method=SceneModel.render)
  surf = final(jax.vmap(render)(cond, rays_k))
  on_robot = None
  if batch.robot_mask is not None:
    H, W = batch.robot_mask.shape[1:]
    px = jnp.clip(jnp.floor(uv_k).astype(jnp.int32), 0, jnp.array([W - 1, H - 1]))
    on_robot = jax.vmap(lambda m, p: m[p[:, 1], p[:, 0]])(batch.robot_mask, px)
  gap = keypoint_surface_gap(
    enc["depth"], surf.depth, surf.opacity, rays_k.directions, data.c2w_fixed, on_robot
  )
  return gap, {"surface_gap_cm": 100.0 * jnp.sqrt(gap)}


@term("multiview_consistency")
def multiview_consistency_term(ctx: LossContext) -> tuple[jax.Array, Stats]:
  """Chen, Abbeel and Pathak (2021)'s multi-view consistency: the mean squared distance, in the
  normalised scene box, between the keypoints encoded from the moving camera's images and those
  from the fixed camera's."""
  b, model = ctx.batch, ctx.model
  moving = encode_frames(
    model, ctx.params, b.moving_images, b.robot, ctx.data.K_moving, b.moving_c2w
  )
  diff = model.normalise(moving["keypoints"]) - model.normalise(ctx.enc["keypoints"])
  return jnp.mean(jnp.sum(diff**2, axis=-1)), {}


def add_terms(loss: jax.Array, ctx: LossContext) -> tuple[jax.Array, Stats]:
  """`loss` plus weight * value of each term of `TERMS` whose weight is positive and which applies
  to ctx's model, in the table's order; the stats: each such term's value as `train/<name>` and
  its own extra stats as `train/<key>`."""
  stats: Stats = {}
  for name, t in TERMS.items():
    if getattr(ctx.cfg, name) > 0 and (t.applies is None or t.applies(ctx)):
      value, extra = t.fn(ctx)
      loss = loss + t.weight(ctx) * value
      stats[f"train/{name}"] = value
      stats.update({f"train/{k}": v for k, v in extra.items()})
  return loss, stats
