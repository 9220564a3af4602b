"""A scene model: encoder of the fixed image + conditioned field + volume rendering.

`SceneModel.encode(image, K, c2w, robot)` gives the condition (keypoints in normalised scene
coordinates, or an embedding) and what to report (world keypoints, their pixels and depths);
`kpnerf_robot` adds the robot's known points, from its fingertip position `robot` (3,), to the
learned keypoints of the condition;
`SceneModel.render(cond, rays, key)` renders rays with stratified samples, then hierarchical
ones (NeRF's coarse-to-fine, the paper's) or those of a proposal MLP (mip-NeRF 360's online
distillation; `FieldConfig.sampler`). Params are explicit: `model.apply(params, ..., method=...)`.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from kpnerf_jax.config import KEYPOINT_MODELS, ROBOT_MODELS, FieldConfig
from kpnerf_jax.models.encoder import GlobalEncoder, KeypointEncoder
from kpnerf_jax.models.fields import Field, ProposalField
from kpnerf_jax.render.rays import Rays, sample_pdf, sort_samples, stratified_samples
from kpnerf_jax.render.volume import (
  Composite,
  alpha_and_transmittance,
  composite,
  interlevel_loss,
)


def robot_points(hand_pos: jax.Array, offsets: Any) -> jax.Array:
  """The robot's known points (..., m, 3) in world metres: its fingertip `hand_pos` (..., 3) plus
  each offset (m, 3) (the robot is a gantry: every point moves with the fingertip)."""
  return hand_pos[..., None, :] + jnp.asarray(offsets, jnp.float32)


def condition_points(cfg: FieldConfig) -> int:
  """How many points a keypoint model's condition holds: k learned, plus the robot's for
  kpnerf_robot (0 for the embedding models)."""
  if cfg.model not in KEYPOINT_MODELS:
    return 0
  return cfg.num_keypoints + (len(cfg.robot_offsets) if cfg.model in ROBOT_MODELS else 0)


def points_per_ray(cfg: FieldConfig) -> dict[str, int]:
  """How many points of a ray each network evaluates in training: {'field': ..., 'proposal':
  ...}. Hierarchical: the n_samples coarse points and the n_fine resampled ones (the fine pass
  reuses the coarse pass's values at the coarse points); proposal: the proposal MLP at the
  n_samples stratified points, the field at the n_fine resampled ones."""
  if cfg.sampler == "proposal":
    return {"field": cfg.n_fine, "proposal": cfg.n_samples}
  return {"field": cfg.n_samples + cfg.n_fine, "proposal": 0}


class SceneModel(nn.Module):
  cfg: FieldConfig
  background: tuple[float, float, float] = (0.78, 0.84, 0.92)
  depth_center: float = 0.7

  def setup(self):
    c = self.cfg
    if c.model in KEYPOINT_MODELS:
      self.encoder = KeypointEncoder(
        num_keypoints=c.num_keypoints,
        features=c.encoder_features,
        strides=c.encoder_strides,
        temperature=c.softmax_temperature,
        depth_center=self.depth_center,
        depth_scale=c.depth_scale,
        depth_coords=c.depth_coords,
        keypoint_plane=c.keypoint_plane,
        plane_height=c.plane_height,
        dtype=jnp.bfloat16 if c.encoder_bf16 else jnp.float32,
      )
    else:
      dim = c.embed_dim if c.model == "nerf" else c.lowdim_embed
      self.encoder = GlobalEncoder(
        dim=dim,
        features=c.encoder_features,
        strides=c.encoder_strides,
        dtype=jnp.bfloat16 if c.encoder_bf16 else jnp.float32,
      )
    inputs = dict(
      kind=c.model,
      pos_freqs=c.pos_freqs,
      kp_freqs=c.kp_freqs,
      use_position=c.use_position,
      # metres -> scene units (the box is nearly a cube: its mean half-extent)
      locality=c.locality_radius
      / float(np.mean((np.asarray(c.box_hi) - np.asarray(c.box_lo)) / 2)),
      dtype=jnp.bfloat16 if c.bf16 else jnp.float32,
    )
    self.field = Field(
      width=c.width, depth=c.depth, view_freqs=c.view_freqs, remat=c.remat, **inputs
    )
    if c.sampler == "proposal":
      self.proposal = ProposalField(width=c.proposal_width, depth=c.proposal_depth, **inputs)

  def normalise(self, x: jax.Array) -> jax.Array:
    """World points -> the scene box mapped to [-1, 1]^3."""
    lo, hi = jnp.asarray(self.cfg.box_lo), jnp.asarray(self.cfg.box_hi)
    return (x - (lo + hi) / 2) / ((hi - lo) / 2)

  def encode(
    self,
    image: jax.Array,
    K: jax.Array,
    c2w: jax.Array,
    robot: jax.Array | None = None,
    robot_mask: jax.Array | None = None,
    plate: jax.Array | None = None,
  ) -> dict[str, jax.Array]:
    """image (H, W, 3) in [0, 1] -> {'cond', and 'keypoints', 'uv', 'depth' or 'embedding'};
    kpnerf_robot also takes the fingertip position `robot` (3,) and adds 'robot_points' (m, 3),
    which follow the learned keypoints in 'cond'. Other models ignore `robot`. With
    `cfg.mask_robot` the encoder sees the image with the robot's pixels `robot_mask` (H, W) bool
    taken from `plate` (H, W, 3) in [0, 1], the scene without the robot (the training frames'
    median, `train.render.robot_plate`), so neither the robot nor its outline is left to follow;
    other models ignore both."""
    if self.cfg.mask_robot:
      if robot_mask is None or plate is None:
        raise ValueError("a mask_robot model encodes an image with `robot_mask` and `plate`")
      image = jnp.where(robot_mask[..., None], plate.astype(image.dtype), image)
      if self.cfg.mask_channel:  # where the robot hides something, as a fourth channel
        image = jnp.concatenate([image, robot_mask[..., None].astype(image.dtype)], axis=-1)
    out = self.encoder(image, K, c2w)
    if self.cfg.model in ROBOT_MODELS:
      if robot is None:
        raise ValueError(f"{self.cfg.model} encodes an image with the robot's state: pass `robot`")
      out["robot_points"] = robot_points(robot, self.cfg.robot_offsets)
      out["cond"] = self.normalise(jnp.concatenate([out["keypoints"], out["robot_points"]], -2))
    elif self.cfg.model in KEYPOINT_MODELS:
      out["cond"] = self.normalise(out["keypoints"])
    else:
      out["cond"] = out["embedding"]
    return out

  def _points(self, rays: Rays, s: jax.Array) -> jax.Array:
    """Normalised points (R, N, 3) at distances s (R, N) along rays (R,)."""
    return self.normalise(rays.origins[:, None, :] + s[..., None] * rays.directions[:, None, :])

  def _field(self, cond: jax.Array, rays: Rays, s: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The field at distances s (R, N): sigma (R, N), 0 on rays that miss the box, and rgb
    (R, N, 3); each ray's view direction is encoded once for its N points."""
    sigma, rgb = self.field(self._points(rays, s), rays.directions[:, None, :], cond)
    return jnp.where(rays.hit[:, None], sigma, 0.0), rgb

  def _composite(self, sigma: jax.Array, rgb: jax.Array, s: jax.Array, rays: Rays) -> Composite:
    return composite(sigma, rgb, s, rays.far, jnp.asarray(self.background))

  def render(self, cond: jax.Array, rays: Rays, key: jax.Array | None) -> dict[str, Any]:
    """Rays (R,) of one scene -> composites {'coarse'[, 'fine']} (hierarchical sampler) or
    {'fine': composite, 'interlevel': (R,) the proposal's loss, `volume.interlevel_loss`}
    (proposal sampler). key None: deterministic."""
    k1, k2 = jax.random.split(key) if key is not None else (None, None)
    s = stratified_samples(k1, rays.near, rays.far, self.cfg.n_samples)
    if self.cfg.sampler == "proposal":
      return self._render_proposal(cond, rays, s, k2)
    sigma, rgb = self._field(cond, rays, s)
    out = {"coarse": self._composite(sigma, rgb, s, rays)}
    if self.cfg.n_fine:
      mids = 0.5 * (s[:, 1:] + s[:, :-1])
      bins = jnp.concatenate([rays.near[:, None], mids, rays.far[:, None]], axis=-1)
      s_fine = sample_pdf(k2, bins, out["coarse"].weights, self.cfg.n_fine)
      # The fine pass composites the coarse points and the new ones. One field serves both
      # passes, so at the coarse points it takes the coarse pass's values: only the n_fine new
      # points are evaluated (the same numbers as evaluating all n_samples + n_fine again).
      sigma_f, rgb_f = self._field(cond, rays, s_fine)
      s_all, sigma_all, rgb_all = sort_samples(
        jnp.concatenate([s, s_fine], axis=-1),
        jnp.concatenate([sigma, sigma_f], axis=-1),
        jnp.concatenate([rgb, rgb_f], axis=-2),
      )
      out["fine"] = self._composite(sigma_all, rgb_all, s_all, rays)
    return out

  def _render_proposal(
    self, cond: jax.Array, rays: Rays, s: jax.Array, key: jax.Array | None
  ) -> dict[str, Any]:
    """mip-NeRF 360's sampler: the proposal MLP's densities at the stratified distances s (R, M)
    give a histogram (edges s and far, weights T_j alpha_j of eqs. 3-4); the field is evaluated
    at n_fine distances drawn from it alone. The proposal sees the condition under a stop
    gradient, so its loss trains it and nothing else."""
    with jax.named_scope("proposal"):
      sigma_p = self.proposal(self._points(rays, s), jax.lax.stop_gradient(cond))
      sigma_p = jnp.where(rays.hit[:, None], sigma_p, 0.0)
      alpha, T = alpha_and_transmittance(sigma_p, s, rays.far)
      edges_p = jnp.concatenate([s, rays.far[:, None]], axis=-1)  # (R, M + 1)
      w_p = T * alpha
      s_f = sample_pdf(key, edges_p, w_p, self.cfg.n_fine)
      with jax.named_scope("sort_samples"):
        s_f = jnp.sort(s_f, axis=-1)
    sigma, rgb = self._field(cond, rays, s_f)
    fine = self._composite(sigma, rgb, s_f, rays)
    edges = jnp.concatenate([s_f, rays.far[:, None]], axis=-1)
    return {"fine": fine, "interlevel": interlevel_loss(edges, fine.weights, edges_p, w_p)}

  def __call__(
    self,
    image,
    K,
    c2w,
    rays: Rays,
    key: jax.Array | None,
    robot: jax.Array | None = None,
    robot_mask: jax.Array | None = None,
    plate: jax.Array | None = None,
  ) -> dict[str, Any]:
    enc = self.encode(image, K, c2w, robot, robot_mask, plate)
    return self.render(enc["cond"], rays, key)


def final(out: dict[str, Composite]) -> Composite:
  """The finest composite of a render."""
  return out["fine"] if "fine" in out else out["coarse"]
