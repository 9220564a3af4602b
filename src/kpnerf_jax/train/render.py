"""`kpnerf train-render`: fit a scene model to multi-view frames with the loss of eq. (5)
(and the optional terms of `train.losses`).

Each step draws `frames_per_step` frames, encodes their fixed-camera images, draws
`rays_per_frame` pixels from each frame (a `fixed_ray_fraction` of them from the fixed camera,
the rest from the moving camera), renders them and takes an Adam step. The whole step, the
sampling included, is one jitted function of (state, data); the training split lives on the
device, and the frame axis of the batch is sharded over all local devices (`jax.sharding`),
with parameters replicated. Random keys come from (seed, step), so a resumed run repeats the
uninterrupted one.
"""

from __future__ import annotations

import json
import pathlib
import warnings
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from kpnerf_jax import config as config_lib
from kpnerf_jax._util import atomic_path, tree_norm
from kpnerf_jax.config import RenderTrainConfig
from kpnerf_jax.data import store
from kpnerf_jax.errors import KpnerfError
from kpnerf_jax.config import KEYPOINT_MODELS
from kpnerf_jax.models.scene import SceneModel
from kpnerf_jax.render.rays import Rays, make_rays
from kpnerf_jax.train import checkpoint as ckpt
from kpnerf_jax.train import losses
from kpnerf_jax.train.loop import check_run_folder, run_steps


@struct.dataclass
class TrainState:
  step: jax.Array
  params: Any
  opt_state: Any


@struct.dataclass
class RenderData:
  """Frames on the device: uint8 images, moving-camera poses, camera matrices."""

  fixed_rgb: jax.Array  # (N, S, S, 3) uint8
  fixed_change: jax.Array  # (N, S, S) bool: pixel differs from its episode's median image
  moving_rgb: jax.Array  # (N, S, S, 3) uint8
  moving_c2w: jax.Array  # (N, 4, 4)
  K_fixed: jax.Array
  c2w_fixed: jax.Array
  K_moving: jax.Array
  hand_pos: jax.Array  # (N, 3) the robot's fingertip (kpnerf_robot's known state)
  window_starts: jax.Array  # (M,) frames whose next `window - 1` frames are of their episode
  fixed_robot: jax.Array | None = None  # (N, S, S) bool: the robot's pixels (mask_robot models)
  plate: jax.Array | None = None  # (S, S, 3) float: the scene without the robot (`robot_plate`)


@struct.dataclass
class Batch:
  """One training step's draw: F frames' fixed images, R rays each, their target colours, the
  frames' robot state and (for multi-view consistency) their moving-camera images and poses."""

  images: jax.Array  # (F, S, S, 3) float in [0, 1]
  rays: Rays  # (F, R)
  targets: jax.Array  # (F, R, 3)
  robot: jax.Array  # (F, 3)
  robot_mask: jax.Array | None = None  # (F, S, S) bool (mask_robot models)
  moving_images: jax.Array | None = None  # (F, S, S, 3) float
  moving_c2w: jax.Array | None = None  # (F, 4, 4)


def window_starts(episode: np.ndarray, step: np.ndarray, window: int) -> np.ndarray:
  """Positions i (in the given frame order) where frames i..i+window-1 are consecutive steps of
  one episode."""
  n = len(episode) - window + 1
  if n <= 0:
    return np.zeros((0,), np.int32)
  i = np.arange(n)
  ok = (episode[i + window - 1] == episode[i]) & (step[i + window - 1] == step[i] + window - 1)
  return i[ok].astype(np.int32)


def change_masks(
  images: np.ndarray,
  episode: np.ndarray,
  threshold: float,
  reference: str = "episode",
  max_reference_frames: int = 512,
) -> np.ndarray:
  """(N, S, S) bool: where a fixed-camera frame differs by more than `threshold` in some channel
  from a median image: its episode's ("episode": what moved within the episode, mostly the hand)
  or the whole split's, from up to `max_reference_frames` evenly spaced frames ("dataset": every
  body away from its usual place, so also blocks that stand still within an episode)."""
  if reference not in config_lib.CHANGE_REFERENCES:
    raise KpnerfError(
      f"unknown change reference {reference!r}; choose one of "
      f"{', '.join(config_lib.CHANGE_REFERENCES)}"
    )
  out = np.zeros(images.shape[:3], bool)
  if reference == "dataset":
    pick = (
      np.linspace(0, len(images) - 1, min(max_reference_frames, len(images))).round().astype(int)
    )
    median = np.median(images[pick].astype(np.float32) / 255.0, axis=0)
    for start in range(
      0, len(images), 256
    ):  # in chunks: float copies of a 10,000-frame split are large
      frames = images[start : start + 256].astype(np.float32) / 255.0
      out[start : start + 256] = np.abs(frames - median).max(axis=-1) > threshold
    return out
  for e in np.unique(episode):
    sel = episode == e
    frames = images[sel].astype(np.float32) / 255.0
    out[sel] = np.abs(frames - np.median(frames, axis=0)).max(axis=-1) > threshold
  return out


PLATE = "plate.npy"  # a mask_robot run's `robot_plate`, beside its config


SHADOW_RATIO = 0.75  # a floor pixel this much darker than the plate in every channel: shadow


def geom_ids(geoms: list[str], names: tuple[str, ...]) -> np.ndarray:
  """The ids (positions in a dataset's `meta["geoms"]`, the env's geom order) of `names`."""
  return np.asarray([i for i, n in enumerate(geoms) if n in names], np.int32)


def robot_mask(
  image: jax.Array, seg: jax.Array, geoms: list[str], plate: jax.Array | None = None
) -> jax.Array:
  """(..., S, S) bool, pure: the robot's pixels (its geoms, ROBOT_GEOMS) of images (..., S, S, 3)
  in [0, 1] with their segmentations (..., S, S), and with a `plate` (`robot_plate`) also its
  shadow: floor pixels darker than the plate's by SHADOW_RATIO in every channel (the blocks' own
  shadows go with it; the blocks stay)."""
  mask = jnp.isin(seg, geom_ids(geoms, config_lib.ROBOT_GEOMS))
  if plate is not None:
    dark = jnp.all(image < SHADOW_RATIO * plate, axis=-1)
    mask |= jnp.isin(seg, geom_ids(geoms, config_lib.FLOOR_GEOMS)) & dark
  return mask


def robot_pixels(
  ds: store.Dataset, idx: np.ndarray, view: str = "fixed", plate: np.ndarray | None = None
) -> np.ndarray:
  """`robot_mask` of frames `idx` of a view of `ds` (N, S, S) bool, in chunks."""
  out = np.zeros((len(idx), *ds[f"{view}_seg"].shape[1:]), bool)
  fn = jax.jit(
    lambda im, seg: robot_mask(im.astype(jnp.float32) / 255.0, seg, ds.meta["geoms"], plate)
  )
  for start in range(0, len(idx), 1024):
    sel = idx[start : start + 1024]
    out[start : start + len(sel)] = np.asarray(
      fn(jnp.asarray(ds[f"{view}_rgb"][sel]), jnp.asarray(ds[f"{view}_seg"][sel]))
    )
  return out


def robot_plate(ds: store.Dataset, split: str = "train", max_frames: int = 512) -> np.ndarray:
  """(S, S, 3) float32 in [0, 1]: the fixed view without the robot, each pixel the median of up
  to `max_frames` evenly spaced frames of the split where the robot does not cover it (the
  median of all of them where it always does)."""
  idx = ds.split(split)
  if idx.size == 0:
    raise KpnerfError(f"{ds.path} has no frames in split {split!r}")
  idx = idx[np.linspace(0, len(idx) - 1, min(max_frames, len(idx))).round().astype(int)]
  frames = np.asarray(ds["fixed_rgb"][idx]).astype(np.float32) / 255.0
  hidden = np.where(robot_pixels(ds, idx)[..., None], np.nan, frames)
  with warnings.catch_warnings():
    warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN pixels: filled below
    plate = np.nanmedian(hidden, axis=0)
  return np.where(np.isnan(plate), np.median(frames, axis=0), plate).astype(np.float32)


def load_plate(run: str | pathlib.Path) -> np.ndarray:
  """A mask_robot run's plate (written when its training started)."""
  path = pathlib.Path(run) / PLATE
  if not path.exists():
    raise KpnerfError(f"{run} is a mask_robot run without its {PLATE} (damaged run folder?)")
  return np.load(path)


def render_data(
  ds: store.Dataset,
  split: str,
  change_threshold: float = 0.05,
  change_reference: str = "episode",
  window: int = 1,
  exclude_robot: bool = False,
  mask_robot: bool = False,
) -> RenderData:
  if "moving_rgb" not in ds.arrays:
    raise KpnerfError(f"{ds.path} is a single-view dataset; train-render needs --views multi")
  idx = ds.split(split)
  if idx.size == 0:
    raise KpnerfError(f"{ds.path} has no frames in split {split!r}")
  K_f, c2w_f = ds.camera_matrices("fixed")
  fixed = np.asarray(ds["fixed_rgb"][idx])
  starts = window_starts(np.asarray(ds["episode"][idx]), np.asarray(ds["step"][idx]), window)
  change = change_masks(fixed, np.asarray(ds["episode"][idx]), change_threshold, change_reference)
  if exclude_robot:  # the robot's own pixels (its geoms in the fixed view) are not changes to chase
    change &= ~robot_pixels(ds, idx)
  plate = robot_plate(ds, split) if mask_robot else None
  robot = robot_pixels(ds, idx, plate=plate) if mask_robot else None
  if starts.size == 0:
    raise KpnerfError(f"{ds.path} has no {window} consecutive frames of one episode for --window")
  return RenderData(
    fixed_rgb=jnp.asarray(fixed),
    fixed_change=jnp.asarray(change),
    moving_rgb=jnp.asarray(ds["moving_rgb"][idx]),
    moving_c2w=jnp.asarray(ds["moving_c2w"][idx]),
    K_fixed=jnp.asarray(K_f),
    c2w_fixed=jnp.asarray(c2w_f),
    K_moving=jnp.asarray(np.asarray(ds.meta["cameras"]["moving"]["K"], np.float32)),
    hand_pos=jnp.asarray(ds["hand_pos"][idx], jnp.float32),
    window_starts=jnp.asarray(starts),
    fixed_robot=None if robot is None else jnp.asarray(robot),
    plate=None if plate is None else jnp.asarray(plate),
  )


def build_model(cfg: RenderTrainConfig, meta: dict[str, Any]) -> SceneModel:
  """The scene model for a dataset: background colour and fixed-camera distance from its meta."""
  c2w = np.asarray(meta["cameras"]["fixed"]["c2w"])
  center = np.asarray(meta["config"]["camera"]["center"])
  return SceneModel(
    cfg.field,
    background=tuple(meta["config"]["render"]["background"]),
    depth_center=float(np.linalg.norm(c2w[:3, 3] - center)),
  )


def initial_state(
  model: SceneModel,
  cfg: RenderTrainConfig,
  tx: optax.GradientTransformation,
  size: int,
  K_fixed: jax.Array,
  c2w_fixed: jax.Array,
) -> TrainState:
  """Step 0: fresh parameters for fixed images of side `size`, and the optimiser state. One jit
  (one compile), not the op-by-op dispatch of an eager `init`: hundreds of small compiles on a
  CPU, and bit for bit the same parameters."""

  def init(K_fixed, c2w_fixed):
    image = jnp.zeros((size, size, 3))
    rays = Rays(
      origins=jnp.zeros((2, 3)),
      directions=jnp.ones((2, 3)) / jnp.sqrt(3.0),
      near=jnp.full((2,), 0.1),
      far=jnp.ones((2,)),
      hit=jnp.ones((2,), bool),
    )
    mask = jnp.zeros((size, size), bool)  # read by mask_robot models only
    params = model.init(
      jax.random.PRNGKey(cfg.seed),
      image,
      K_fixed,
      c2w_fixed,
      rays,
      None,
      jnp.zeros((3,)),
      mask,
      image,
    )
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params))

  return jax.jit(init)(K_fixed, c2w_fixed)


def make_optimizer(cfg: RenderTrainConfig) -> optax.GradientTransformation:
  """Adam with linear warm-up and cosine decay; the encoder has its own rate."""

  def schedule(peak):
    return optax.warmup_cosine_decay_schedule(
      0.0,
      peak,
      max(cfg.warmup, 1),
      max(cfg.steps, cfg.warmup + 1),
      end_value=peak * cfg.final_lr_fraction,
    )

  labels = lambda params: {
    "params": {k: ("encoder" if k == "encoder" else "field") for k in params["params"]}
  }
  tx = optax.multi_transform(
    {"encoder": optax.adam(schedule(cfg.encoder_lr)), "field": optax.adam(schedule(cfg.lr))}, labels
  )
  clip = lambda t: (
    optax.chain(optax.clip_by_global_norm(cfg.grad_clip), t) if cfg.grad_clip > 0 else t
  )
  if cfg.field.sampler != "proposal":
    return clip(tx)
  # The proposal MLP: its own Adam at the field's rate and its own clipping, so its gradients
  # (of the interlevel loss) never scale the scene model's update, which stays what it is
  # without a proposal.
  parts = lambda params: {
    "params": {k: ("proposal" if k == "proposal" else "scene") for k in params["params"]}
  }
  return optax.multi_transform(
    {"scene": clip(tx), "proposal": clip(optax.adam(schedule(cfg.lr)))}, parts
  )


def sample_batch(key: jax.Array, data: RenderData, cfg: RenderTrainConfig) -> Batch:
  """F = frames_per_step frames (uniformly, or as frames_per_step / window runs of `window`
  consecutive frames of one episode), R = rays_per_frame rays of each."""
  F, R = cfg.frames_per_step, cfg.rays_per_frame
  n_fixed = int(round(R * cfg.fixed_ray_fraction))
  N, S = data.fixed_rgb.shape[0], data.fixed_rgb.shape[1]
  n_change = int(round(n_fixed * cfg.change_ray_fraction))
  k_idx, k_pix, k_change = jax.random.split(key, 3)
  if cfg.window == 1:
    idx = jax.random.randint(k_idx, (F,), 0, N)
  else:
    W = cfg.window
    pick = jax.random.randint(k_idx, (F // W,), 0, data.window_starts.shape[0])
    idx = (data.window_starts[pick][:, None] + jnp.arange(W)).reshape(F)
  pix = jax.random.randint(k_pix, (F, R, 2), 0, S)
  if n_change:  # the first n_change fixed-camera rays land where the frame differs from its episode
    logits = jnp.log(data.fixed_change[idx].reshape(F, S * S).astype(jnp.float32) + 1e-6)
    flat = jax.random.categorical(k_change, logits[:, None, :], axis=-1, shape=(F, n_change))
    pix = pix.at[:, :n_change].set(jnp.stack([flat % S, flat // S], axis=-1))
  uv = pix.astype(jnp.float32) + 0.5
  use_fixed = jnp.arange(R) < n_fixed  # (R,)
  lo, hi = jnp.asarray(cfg.field.box_lo), jnp.asarray(cfg.field.box_hi)

  def one(i, pix_f, uv_f):
    fixed_img, moving_img = data.fixed_rgb[i], data.moving_rgb[i]
    tf = fixed_img[pix_f[:, 1], pix_f[:, 0]]
    tm = moving_img[pix_f[:, 1], pix_f[:, 0]]
    target = jnp.where(use_fixed[:, None], tf, tm).astype(jnp.float32) / 255.0
    rf = make_rays(uv_f, data.K_fixed, data.c2w_fixed, lo, hi)
    rm = make_rays(uv_f, data.K_moving, data.moving_c2w[i], lo, hi)
    rays = jax.tree.map(
      lambda a, b: jnp.where(use_fixed.reshape((R,) + (1,) * (a.ndim - 1)), a, b), rf, rm
    )
    return fixed_img.astype(jnp.float32) / 255.0, rays, target

  images, rays, targets = jax.vmap(one)(idx, pix, uv)
  batch = Batch(images=images, rays=rays, targets=targets, robot=data.hand_pos[idx])
  if data.fixed_robot is not None:
    batch = batch.replace(robot_mask=data.fixed_robot[idx])
  if cfg.multiview_consistency > 0:
    batch = batch.replace(
      moving_images=data.moving_rgb[idx].astype(jnp.float32) / 255.0,
      moving_c2w=data.moving_c2w[idx],
    )
  return batch


def make_loss(model: SceneModel, cfg: RenderTrainConfig) -> Callable:
  """loss_fn(params, batch, key, data, step) -> (loss, stats): eq. (5) on the batch's rays
  (`losses.photometric`) plus, for a keypoint model, the weighted terms of `losses.TERMS` whose
  weights `cfg` sets; stats as `losses.add_terms` names them, the keypoints' spread over the
  frames and their heatmaps' spread, and the total as `train/loss`."""

  def loss_fn(params, batch: Batch, key, data: RenderData, step: jax.Array | int = 0):
    enc = losses.encode_frames(
      model,
      params,
      batch.images,
      batch.robot,
      data.K_fixed,
      data.c2w_fixed,
      batch.robot_mask,
      data.plate,
    )
    keys = jax.random.split(key, batch.images.shape[0])
    outs = jax.vmap(lambda c, r, k: model.apply(params, c, r, k, method=SceneModel.render))(
      enc["cond"], batch.rays, keys
    )
    loss, stats = losses.photometric(outs, batch.targets)
    if cfg.field.model in KEYPOINT_MODELS:
      stats["train/kp_spread_cm"] = 100.0 * jnp.mean(jnp.std(enc["keypoints"], axis=0))
      stats["train/heat_spread"] = jnp.mean(enc["spread"])
      ctx = losses.LossContext(cfg, model, params, enc, batch, data, step)
      loss, term_stats = losses.add_terms(loss, ctx)
      stats.update(term_stats)
    stats["train/loss"] = loss
    return loss, stats

  return loss_fn


def make_train_step(
  model: SceneModel, cfg: RenderTrainConfig, tx: optax.GradientTransformation, mesh: Mesh
) -> Callable[[TrainState, RenderData], tuple[TrainState, dict]]:
  """The jitted train step `(state, data) -> (state, stats)`, donating its state. With
  `cfg.steps_per_call` N > 1 one call runs N steps under `lax.scan` (the same step, keys from each
  step's own count; unrolled with `cfg.steps_unroll`): the state after N steps, and each
  statistic of every step stacked, (N,) per key in step order, for `run_steps(...,
  steps_per_call=N)` to log as it would N calls."""
  loss_fn = make_loss(model, cfg)
  batch_sharding = NamedSharding(mesh, P("data"))
  base_key = jax.random.PRNGKey(cfg.seed + 1)

  def step(state: TrainState, data: RenderData):
    key = jax.random.fold_in(base_key, state.step)
    k_batch, k_render = jax.random.split(key)
    with jax.named_scope("sample_batch"):
      batch = sample_batch(k_batch, data, cfg)
    batch = jax.lax.with_sharding_constraint(batch, batch_sharding)
    (loss, stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(
      state.params, batch, k_render, data, state.step
    )
    with jax.named_scope("optimizer"):
      updates, opt_state = tx.update(grads, state.opt_state, state.params)
      params = optax.apply_updates(state.params, updates)
      stats["train/grad_norm"] = _tree_norm(grads)
    return TrainState(step=state.step + 1, params=params, opt_state=opt_state), stats

  n = cfg.steps_per_call
  if n == 1:
    return jax.jit(step, donate_argnums=0)

  def steps(state: TrainState, data: RenderData):
    body = lambda s, _: step(s, data)  # noqa: E731
    return jax.lax.scan(body, state, None, length=n, unroll=bool(cfg.steps_unroll))

  return jax.jit(steps, donate_argnums=0)


def check_steps_per_call(cfg: RenderTrainConfig, stop_after: int | None = None) -> None:
  """A training run of `cfg` in calls of `cfg.steps_per_call` steps: the steps, log_every,
  ckpt_every (and `stop_after`) multiples of it, so that every metrics row and checkpoint falls
  on the end of a call; a one-line KpnerfError otherwise."""
  n = cfg.steps_per_call
  named = [("steps", cfg.steps), ("log_every", cfg.log_every), ("ckpt_every", cfg.ckpt_every)]
  for name, v in named + ([("stop_after", stop_after)] if stop_after is not None else []):
    if v % n:
      raise KpnerfError(f"steps_per_call {n} must divide {name} ({v})")


_tree_norm = tree_norm


def train_render(
  cfg: RenderTrainConfig,
  data_dir: str | pathlib.Path,
  out: str | pathlib.Path,
  resume: bool = False,
  progress: bool = True,
  stop_after: int | None = None,
) -> dict[str, Any]:
  """Trains (or resumes) a run in folder `out`; returns the last metrics row.

  `stop_after` ends the loop early after that many steps in this call (used to test resume).
  """
  check_steps_per_call(cfg, stop_after)
  out = pathlib.Path(out)
  ds = store.load(data_dir)
  resolved = json.loads(
    json.dumps(
      {  # as it reads back from config.json
        "kind": "train-render",
        "config": config_lib.to_dict(cfg),
        "data": str(pathlib.Path(data_dir).resolve()),
        "data_sha": {k: v["sha256"] for k, v in ds.meta["arrays"].items()},
      }
    )
  )
  check_run_folder(out, resume, resolved, RenderTrainConfig)
  n_dev = jax.device_count()
  if cfg.frames_per_step % n_dev:
    raise KpnerfError(
      f"frames_per_step {cfg.frames_per_step} is not divisible by the {n_dev} devices"
    )
  data = render_data(
    ds,
    "train",
    cfg.change_threshold,
    cfg.change_reference,
    cfg.window,
    cfg.change_exclude_robot,
    cfg.field.mask_robot,
  )
  model = build_model(cfg, ds.meta)
  tx = make_optimizer(cfg)
  state = initial_state(model, cfg, tx, data.fixed_rgb.shape[1], data.K_fixed, data.c2w_fixed)
  mgr, state, start = ckpt.open_run(out, resolved, state, resume)
  if data.plate is not None:  # what the encoder sees where the robot is, kept with the run
    with atomic_path(out / PLATE) as tmp:
      np.save(tmp, np.asarray(data.plate))

  mesh = Mesh(np.array(jax.devices()), ("data",))
  data = jax.device_put(data, NamedSharding(mesh, P()))
  state = jax.device_put(state, NamedSharding(mesh, P()))
  step_fn = make_train_step(model, cfg, tx, mesh)
  rays_per_step = cfg.frames_per_step * cfg.rays_per_frame
  end = cfg.steps if stop_after is None else min(cfg.steps, start + stop_after)
  return run_steps(
    step_fn,
    state,
    data,
    out=out,
    mgr=mgr,
    start=start,
    end=end,
    total=cfg.steps,
    log_every=cfg.log_every,
    ckpt_every=cfg.ckpt_every,
    desc=f"train {cfg.field.model}",
    progress=progress,
    per_step={"rays": rays_per_step},
    steps_per_call=cfg.steps_per_call,
    postfix=lambda r: dict(
      loss=f"{r['train/loss']:.4f}",
      psnr=f"{r['train/psnr']:.1f}",
      rays_s=f"{r['perf/rays_per_s']:,.0f}",
    ),
  )


def load_run(run: str | pathlib.Path, ds: store.Dataset | None = None, step: int | None = None):
  """(cfg, model, params, step) of a train-render run folder (the latest checkpoint by default)."""
  run = pathlib.Path(run)
  saved = ckpt.read_run_config(run, "train-render")
  cfg = ckpt.rebuild_config(RenderTrainConfig, saved, run)
  ds = ds or store.load(saved["data"])
  model = build_model(cfg, ds.meta)
  K_fixed, c2w_fixed = (jnp.asarray(a) for a in ds.camera_matrices("fixed"))
  state = initial_state(model, cfg, make_optimizer(cfg), ds.meta["image_size"], K_fixed, c2w_fixed)
  state, got = ckpt.restore_run(run, state, step)
  return cfg, model, state.params, got
