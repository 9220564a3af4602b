"""Frozen configuration dataclasses, each with two presets.

`tiny` runs on a laptop CPU in minutes (the demo and the tests use it); `paper` is the paper's
scale (Section III-A: 200 episodes x 50 steps = 10,000 multi-view pairs; Section III-B: 50,000
single-view frames), meant for a GPU. `resolve(cls, preset, **overrides)` builds one, refusing
unknown presets and fields with a one-line `KpnerfError`.

A field that the command line sets declares its flag here, once (`opt(default, help, ...)`, see
_options.py): `kpnerf`'s verbs derive their options from these fields.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, TypeVar

from kpnerf_jax._options import opt
from kpnerf_jax.errors import KpnerfError

PRESETS = ("tiny", "paper")
TASKS = ("block", "door")
# The scene models (models/fields.py builds their inputs): the paper's four of Table I, and
# `kpnerf_robot`, KP-NeRF whose local encoding also takes the robot's known points (not in the
# paper); those with keypoints; those given the robot's state (its fingertip, `hand_pos`).
PAPER_MODELS = ("kpnerf", "kpnerf_nolocal", "nerf", "nerf_lowdim")
MODELS = PAPER_MODELS + ("kpnerf_robot",)
KEYPOINT_MODELS = ("kpnerf", "kpnerf_nolocal", "kpnerf_robot")
ROBOT_MODELS = ("kpnerf_robot",)
# The robot's geoms in the scenes (envs/scenes/common.xml): a gantry finger, hand and arm.
ROBOT_GEOMS = ("finger", "hand", "arm")
FLOOR_GEOMS = ("table", "floor")  # where shadows fall


@dataclasses.dataclass(frozen=True)
class EnvConfig:
  """A simulated task. The physics is the same at both presets."""

  task: str = "block"
  frame_skip: int = 10  # physics steps (5 ms each) per control step: 20 Hz control
  max_delta: float = 0.02  # metres of fingertip set-point motion per axis per control step
  # Fingertip workspace (x, y, z), metres; the set point is clipped to it.
  hand_low: tuple[float, float, float] = (-0.25, -0.25, 0.015)
  hand_high: tuple[float, float, float] = (0.25, 0.25, 0.25)
  # Initial fingertip position range.
  hand_init_low: tuple[float, float, float] = (-0.2, -0.2, 0.08)
  hand_init_high: tuple[float, float, float] = (0.2, 0.2, 0.2)
  # The hand's pose in goal images of goal_image='home'.
  home: tuple[float, float, float] = (0.0, -0.2, 0.2)
  # block: initial block centres in this square (x, y), at least `block_gap` apart.
  block_range: float = 0.15
  block_gap: float = 0.09
  # block: goals are the target block moved by this distance range, kept on the table.
  goal_dist: tuple[float, float] = (0.12, 0.20)  # beyond the 0.10 m success radius
  goal_range: float = 0.2
  success_radius: float = 0.10  # paper: within 0.1 m
  success_radius_strict: float = 0.05  # Meta-World's push threshold
  # door: initial hinge angle range (radians, 0 = closed) and success tolerance.
  door_init: tuple[float, float] = (0.6, 1.3)
  door_tolerance: float = 0.1  # paper: within 0.1 rad
  door_goal_margin: float = 0.15  # goals are at least this much more closed than the start
  # ...and at least this open: a hand kept in front of the frame presses the door to 0.13 rad at
  # best, so a pressing push cannot reach a goal nearer 0 than 0.03 rad (only a strike that lets
  # the door coast shut can); 0 gives the first Figure 7's goals.
  door_goal_min: float = 0.05


@dataclasses.dataclass(frozen=True)
class CameraConfig:
  """The moving camera: a random pose on a spherical cap looking at the workspace centre."""

  center: tuple[float, float, float] = (0.0, 0.0, 0.06)
  radius: tuple[float, float] = (0.6, 0.85)
  elevation_deg: tuple[float, float] = (20.0, 70.0)
  azimuth_deg: tuple[float, float] = (-180.0, 180.0)
  fovy_deg: float = 45.0


@dataclasses.dataclass(frozen=True)
class RenderConfig:
  """The mjx.ray camera renderer."""

  shadows: bool = True
  background: tuple[float, float, float] = (0.78, 0.84, 0.92)
  chunk: int = 16  # frames rendered per jitted call when writing datasets
  # Geoms drawn as absent (no pixels, no shadows) while their bodies still act: an ablation of
  # what the cameras see, e.g. ("arm", "hand", "finger") for blocks that seem to move by themselves.
  hidden: tuple[str, ...] = opt(
    (),
    "geoms drawn as absent while their bodies still act (an ablation; e.g. arm hand finger)",
    name="--hide",
    nargs="+",
    metavar="GEOM",
  )


@dataclasses.dataclass(frozen=True)
class ExploreConfig:
  """The exploration policy: random segments, and directed pushes at the objects."""

  directed_prob: float = 0.6  # chance that a new segment is a directed push
  segment: tuple[int, int] = (4, 10)  # segment length range in control steps
  noise: float = 0.25  # action noise added to directed pushes
  gain: float = 1.5  # proportional gain towards the aim, in units of max_delta


@dataclasses.dataclass(frozen=True)
class DataConfig:
  """`kpnerf data`: batched MJX rollouts rendered to a dataset on disk."""

  env: str = opt("block", "task: block or door (default block)", keep_default=True)
  # multi: fixed + moving camera per frame; single: fixed only
  views: str = opt("multi", "multi (fixed + moving camera) or single", keep_default=True)
  episodes: int = opt(6, "number of episodes (default: the preset's)")
  steps: int = opt(12, "control steps per episode (default: the preset's)")
  size: int = opt(32, "image side in pixels, a multiple of 8 in [16, 512]")
  seed: int = opt(0, "random seed (default 0 multi-view, 1 single-view); same seed, same bytes")
  val_fraction: float = 0.1
  test_fraction: float = 0.1
  camera: CameraConfig = CameraConfig()
  render: RenderConfig = RenderConfig()
  explore: ExploreConfig = ExploreConfig()


DATA_PRESETS: dict[str, dict[str, Any]] = {
  "tiny": dict(episodes=6, steps=12, size=32),
  # 200 x 50 = 10,000 multi-view pairs (Sec. III-A); single-view: 1,000 x 50 = 50,000 frames.
  "paper": dict(episodes=200, steps=50, size=128, render=RenderConfig(chunk=256)),
}
PAPER_SINGLE_VIEW_EPISODES = 1000

MIN_SIZE, MAX_SIZE = 16, 512


T = TypeVar("T")


def _check_preset(preset: str) -> None:
  if preset not in PRESETS:
    raise KpnerfError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")


def check_task(task: str) -> None:
  if task not in TASKS:
    raise KpnerfError(f"unknown task {task!r}; choose one of {', '.join(TASKS)}")


def _check_seed(seed: int) -> None:
  if seed < 0:
    raise KpnerfError(f"--seed must be non-negative, got {seed}")


def _check_training(cfg: Any, positive: tuple[str, ...]) -> None:
  """The named fields and the logging/checkpoint periods positive; checkpoints on logged steps; the
  warm-up and the seed non-negative."""
  for name in positive + ("log_every", "ckpt_every"):
    if getattr(cfg, name) <= 0:
      raise KpnerfError(f"--{name.replace('_', '-')} must be positive, got {getattr(cfg, name)}")
  if cfg.warmup < 0:  # every trained config has one
    raise KpnerfError(f"--warmup must be non-negative, got {cfg.warmup}")
  if cfg.ckpt_every % cfg.log_every:
    raise KpnerfError(
      f"ckpt_every ({cfg.ckpt_every}) must be a multiple of log_every ({cfg.log_every})"
    )
  _check_seed(cfg.seed)


CHANGE_REFERENCES = ("episode", "dataset")  # RenderTrainConfig.change_reference
SAMPLERS = ("hierarchical", "proposal")  # FieldConfig.sampler
SELECTS = ("best_val", "last")  # DynConfig.select, VAEConfig.select


def _check_select(select: str) -> None:
  if select not in SELECTS:
    raise KpnerfError(f"unknown --select {select!r}; choose {' or '.join(SELECTS)}")


def replace(cfg: T, **overrides: Any) -> T:
  """`dataclasses.replace` that skips `None` values and names unknown fields in one line."""
  fields = {f.name for f in dataclasses.fields(cfg)}  # type: ignore[arg-type]
  unknown = sorted(set(overrides) - fields)
  if unknown:
    raise KpnerfError(f"unknown {type(cfg).__name__} field(s): {', '.join(unknown)}")
  return dataclasses.replace(cfg, **{k: v for k, v in overrides.items() if v is not None})  # type: ignore[type-var]


def env_config(task: str, preset: str = "tiny", **overrides: Any) -> EnvConfig:
  check_task(task)
  _check_preset(preset)
  cfg = EnvConfig(task=task)
  if task == "door":
    # The hand stays in front of the door frame (y = 0.16) and above the door's bottom edge.
    cfg = dataclasses.replace(
      cfg,
      hand_high=(0.25, 0.1, 0.25),
      hand_low=(-0.25, -0.25, 0.03),
      hand_init_high=(0.2, 0.1, 0.2),
    )
  return replace(cfg, **overrides)


def data_config(
  env: str, preset: str = "tiny", views: str = "multi", **overrides: Any
) -> DataConfig:
  """The dataset config of `preset`, with overrides; validated."""
  check_task(env)
  _check_preset(preset)
  if views not in ("multi", "single"):
    raise KpnerfError(f"unknown views {views!r}; choose multi or single")
  base = dict(DATA_PRESETS[preset])
  if preset == "paper" and views == "single":
    base["episodes"] = PAPER_SINGLE_VIEW_EPISODES
  if views == "single":
    base["seed"] = 1  # other episodes than the multi-view set's (whose test split eval-video uses)
  hide = overrides.pop("hide", None)  # the older name of render_hidden
  if hide is not None:
    overrides["render_hidden"] = tuple(hide)
  nested = {  # camera_*, render_*, explore_* reach the nested configs (render_hidden: --hide)
    name: {
      k[len(name) + 1 :]: overrides.pop(k) for k in list(overrides) if k.startswith(name + "_")
    }
    for name in ("camera", "render", "explore")
  }
  cfg = replace(DataConfig(env=env, views=views, **base), **overrides)
  cfg = dataclasses.replace(
    cfg, **{name: replace(getattr(cfg, name), **over) for name, over in nested.items()}
  )
  for name in ("episodes", "steps"):
    if getattr(cfg, name) <= 0:
      raise KpnerfError(f"--{name} must be positive, got {getattr(cfg, name)}")
  if not (MIN_SIZE <= cfg.size <= MAX_SIZE) or cfg.size % 8:
    raise KpnerfError(
      f"unsupported image size {cfg.size}; use a multiple of 8 from {MIN_SIZE} to {MAX_SIZE}"
    )
  _check_seed(cfg.seed)
  if cfg.render.chunk <= 0:
    raise KpnerfError(f"render chunk must be positive, got {cfg.render.chunk}")
  return cfg


def to_dict(cfg: Any) -> dict[str, Any]:
  """A JSON-ready dict of a (nested) config dataclass."""
  return dataclasses.asdict(cfg)


def differences(a: Any, b: Any, prefix: str = "") -> list[str]:
  """The dotted paths (`field.bf16`) at which two nested dicts, such as saved configs, differ."""
  if isinstance(a, dict) and isinstance(b, dict):
    return [
      d for k in sorted(set(a) | set(b)) for d in differences(a.get(k), b.get(k), f"{prefix}{k}.")
    ]
  return [] if a == b else [prefix[:-1]]


def fill_defaults(cls: type, saved: dict[str, Any]) -> dict[str, Any]:
  """A saved `to_dict` output (as read back from JSON) with the fields it lacks, nested configs
  included, at `cls`'s defaults: a config saved before those fields existed. Keys `cls` no longer
  has are kept, so they still differ from a fresh config."""

  def fill(s: Any, d: Any) -> Any:
    if isinstance(s, dict) and isinstance(d, dict):
      return {**d, **{k: fill(v, d.get(k)) for k, v in s.items()}}
    return s

  return fill(saved, json.loads(json.dumps(to_dict(cls()))))


@dataclasses.dataclass(frozen=True)
class FieldConfig:
  """A scene model: an encoder of the fixed image and a conditioned radiance field."""

  model: str = opt(  # MODELS
    "kpnerf",
    "kpnerf | kpnerf_nolocal | nerf | nerf_lowdim (the paper's) | kpnerf_robot (KP-NeRF with the "
    "robot's known points in its local encoding); default kpnerf, or the recipe's",
  )
  num_keypoints: int = opt(
    6,
    "keypoints k of the keypoint models (the paper's: 6); nerf_lowdim gets a 3k-d embedding",
  )
  embed_dim: int = 128  # nerf; nerf_lowdim uses lowdim_embed
  lowdim_embed: int = 18
  width: int = 128
  depth: int = 4
  pos_freqs: int = 6
  kp_freqs: int = 4
  view_freqs: int = 2
  use_position: bool = True  # kpnerf: x is an input beside the local encoding (eq. 6)
  encoder_features: tuple[int, ...] = (32, 32, 64, 64)
  encoder_strides: tuple[int, ...] = (1, 2, 1, 1)
  softmax_temperature: float = 1.0
  depth_scale: float = 0.2
  # Depth from where (keypoint models; not in the paper): the depth head also sees each map
  # pixel's normalised image coordinates (CoordConv, Liu et al. 2018) through a hidden 1x1 layer
  # of 32. Without them the head is translation-equivariant, so a block has one depth wherever it
  # stands on the table and the keypoints' motion along the view axis is lost.
  depth_coords: bool = opt(
    False,
    "the keypoint depth head also sees each pixel's image coordinates (CoordConv; keypoint "
    "models; not in the paper)",
  )
  # Planar keypoints (keypoint models; not in the paper): no depth head; each learned keypoint
  # lies where its pixel's ray meets a horizontal plane, z = plane_height (world metres, the
  # table's top at 0) plus a learned offset of its own, the same in every frame. A scene prior for
  # objects that slide or turn on the table (pushed blocks, a door on a vertical hinge): a point
  # of such an object keeps its height, so its image position alone gives its 3-D motion, and a
  # heatmap's shift over a block's top and sides no longer becomes centimetres of depth.
  keypoint_plane: bool = opt(
    False,
    "no depth head: each keypoint lies where its pixel's ray meets a horizontal plane at a "
    "learned height (objects that slide or turn on the table; keypoint models; not in the paper)",
  )
  plane_height: float = opt(
    0.0,
    "metres above the table of --keypoint-plane's planes before their learned offsets (default 0)",
  )
  # How the points along a ray are chosen (SAMPLERS). "hierarchical" (the paper's, NeRF's): the
  # field at n_samples stratified points (the coarse pass), then at those and n_fine more drawn
  # from the coarse weights (the fine pass; n_fine 0: the coarse pass alone). "proposal"
  # (mip-NeRF 360, Barron et al. 2022, not in the paper): a small proposal MLP, of
  # proposal_width x proposal_depth, gives densities at the n_samples stratified points, and the
  # field is evaluated at the n_fine points drawn from the proposal's weights alone; the proposal
  # is trained only by the interlevel loss, to bound the field's weights.
  sampler: str = opt(
    "hierarchical",
    "hierarchical (the paper's, default) or proposal (mip-NeRF 360's proposal MLP; the field then "
    "evaluates only the --n-fine resampled points)",
    choices=SAMPLERS,
  )
  n_samples: int = 32
  # Resampled points (0: none; the proposal sampler needs some).
  n_fine: int = opt(0, "resampled points per ray (default: preset's)")
  proposal_width: int = 64
  proposal_depth: int = 2
  # bfloat16 matmuls in the field (and the proposal MLP); --bf16 sets encoder_bf16 too.
  bf16: bool = opt(
    False, "bfloat16 matmuls in the fields and convolutions in the encoder", also=("encoder_bf16",)
  )
  encoder_bf16: bool = False  # bfloat16 convolutions in the encoder (`--bf16` sets both)
  # Scene box (world metres) that bounds the rays and maps to [-1, 1]^3.
  box_lo: tuple[float, float, float] = (-0.5, -0.5, -0.02)
  box_hi: tuple[float, float, float] = (0.5, 0.5, 1.0)
  # kpnerf_robot: the robot's known points beside the k learned keypoints, as offsets (metres)
  # from its fingertip (`hand_pos`, the slide joints' position): the fingertip, the hand's centre
  # and a point on the arm (envs/scenes/common.xml).
  robot_offsets: tuple[tuple[float, float, float], ...] = (
    (0.0, 0.0, 0.0),
    (0.0, 0.0, 0.09),
    (0.0, 0.0, 0.35),
  )
  # Locality (kpnerf, kpnerf_robot; not in the paper): each keypoint's part of the local encoding
  # is scaled by a Gaussian of its distance to the point, of this radius in metres (0: off).
  locality_radius: float = opt(
    0.0,
    "metres: each keypoint speaks for points within about this radius (kpnerf, kpnerf_robot; "
    "default 0: off, the paper's)",
  )
  # Robot masking (keypoint models; not in the paper; "robot-aware" inputs as in Hu et al. 2022,
  # "Know Thyself"): the encoder sees the fixed image with the robot's pixels (its geoms,
  # ROBOT_GEOMS, from the frame's segmentation) and its shadow taken from a robot-free plate of
  # the training frames (`train.render.robot_plate`), so its keypoints can only come from what the
  # robot is not; the field still renders the whole frame.
  mask_robot: bool = opt(
    False,
    "the keypoint encoder sees the fixed image with the robot's pixels taken from the scene "
    "without it (keypoint models; default: off, the paper's)",
  )
  # With mask_robot, the encoder also sees the robot mask as a fourth input channel: where the
  # robot hides something, not only the plate painted there (a block under the hand is then a
  # block somewhere under the hand's outline, not a stretch of table). Not in the paper.
  mask_channel: bool = opt(
    False, "with --mask-robot, the encoder also sees the robot mask as a fourth channel"
  )
  # Rematerialisation of the field's trunk (a speed setting; not in the paper): what the backward
  # pass keeps of the trunk's forward pass, the rest computed again (`jax.checkpoint`; policies in
  # models.fields.REMAT_POLICIES). "none" (default): no checkpoint; "trunk": only the trunk's
  # inputs; "trunk_dots": those and its matmuls' outputs. The same values, gradients and
  # parameters (checkpoints load either way); only the memory traffic and the work differ.
  remat: str = "none"
  REMATS = ("none", "trunk", "trunk_dots")  # the choices (a class constant, not a field)

  def __post_init__(self):
    if self.remat not in self.REMATS:
      raise KpnerfError(f"unknown remat {self.remat!r}; choose one of {', '.join(self.REMATS)}")


@dataclasses.dataclass(frozen=True)
class RenderTrainConfig:
  """`kpnerf train-render`: the scene model and its optimisation."""

  field: FieldConfig = FieldConfig()
  # The named recipe (kpnerf_jax.recipes) the config was built from, recorded in the run folder;
  # None: the preset and flags alone.
  recipe: str | None = opt(
    None,
    "a named configuration on top of the preset, below the flags typed here (`kpnerf recipes` "
    "lists them): paper, bound-block, bound-door",
  )
  steps: int = opt(1500, "training steps (default: the preset's)")
  frames_per_step: int = opt(8, "frames per step", name="--frames")
  rays_per_frame: int = opt(64, "rays per frame", name="--rays")
  # Rays drawn from the fixed camera too (every model alike).
  fixed_ray_fraction: float = opt(0.5, "share of rays from the fixed camera")
  # Of the fixed-camera rays, this share is drawn from pixels that differ from a median image
  # (where things move), the rest uniformly. The median is the frame's episode's ("episode") or
  # the whole training split's ("dataset", which also marks blocks away from their usual place).
  change_ray_fraction: float = opt(
    0.0, "share of fixed-camera rays drawn where the frame changes (default: the preset's)"
  )
  change_threshold: float = 0.05
  change_reference: str = opt(
    "episode",
    "the median image that change rays are drawn against (default episode)",
    choices=CHANGE_REFERENCES,
  )
  # Change rays skip the robot's own pixels (its geoms, ROBOT_GEOMS, in the fixed view): the robot
  # knows where it is, so what is left to chase is what it moved (not in the paper).
  change_exclude_robot: bool = opt(
    False, "change rays skip the robot's own pixels (its geoms in the fixed view)"
  )
  lr: float = 1e-3
  encoder_lr: float = 1e-3
  warmup: int = opt(100, "learning-rate warm-up steps (default: the preset's)")
  final_lr_fraction: float = 0.1
  grad_clip: float = 1.0
  # Weight of an auxiliary loss keeping keypoints apart.
  keypoint_separation: float = opt(0.0, "weight of the keypoint-separation loss")
  # Weight of an auxiliary loss on the squared heatmap spread (encoder.heatmap_spread): it pulls
  # each heatmap's mass to one place, so a keypoint cannot sit between two objects it splits over.
  keypoint_concentration: float = opt(
    0.0, "weight of the squared-heatmap-spread loss, keypoint models only (default 0: off)"
  )
  # Temporal separation (Minderer et al. 2019; not in the paper): weight of a loss on pairs of
  # learned keypoints whose mean-centred trajectories over a window of `window` consecutive
  # frames of one episode coincide, exp(-d^2 / (2 temporal_sigma^2)) with d in metres. Batches
  # then hold frames_per_step / window such windows.
  temporal_separation: float = opt(
    0.0,
    "weight of the temporal separation loss on keypoint trajectories (Minderer et al. 2019), "
    "needs --window >= 2 (default 0: off)",
  )
  temporal_sigma: float = opt(0.02, "its length scale in metres (default 0.02)")
  # Slowness (not in the paper): weight of the mean squared step (metres^2) of each learned
  # keypoint between consecutive frames of a window; it takes away the separation loss's cheap
  # way out (keypoints that jitter move unlike any other) and suits objects that mostly rest.
  temporal_slowness: float = opt(
    0.0,
    "weight of the keypoints' mean squared step between consecutive frames (metres^2), needs "
    "--window >= 2 (default 0: off)",
  )
  window: int = opt(
    1, "frames of one episode drawn together, consecutive (keypoint models; default 1)"
  )
  # Multi-view consistency (Chen, Abbeel, Pathak 2021; not in the paper): weight of the squared
  # distance (scene units) between the keypoints encoded from the moving camera's image and those
  # from the fixed camera's.
  multiview_consistency: float = opt(
    0.0,
    "weight of the loss pulling the moving camera's keypoints onto the fixed camera's (Chen et "
    "al. 2021; default 0: off)",
  )
  # Foreground coverage (not in the paper; needs field.mask_robot, whose plate it uses): weight of
  # the mean, over the fixed image's foreground pixels (some channel off the robot-free plate by
  # more than foreground_threshold, the robot's pixels and shadow left out), of the squared image
  # distance (in image widths) from the pixel to the nearest learned keypoint: whatever the robot
  # moved carries a keypoint in every frame, so the keypoint moves with it.
  foreground_coverage: float = opt(
    0.0,
    "weight of the loss pulling the nearest keypoint onto each foreground pixel (off the "
    "robot-free plate), needs --mask-robot (default 0: off)",
  )
  # Foreground presence (not in the paper; needs field.mask_robot): weight of the mean, over the
  # learned keypoints of the frames with foreground, of the squared image distance (in image
  # widths) from the keypoint to the nearest foreground pixel: coverage's other direction. It
  # pulls every keypoint onto what moved, so none parks off the table where nothing ever moves
  # (coverage alone moves only the keypoint nearest each pixel).
  foreground_presence: float = opt(
    0.0,
    "weight of the loss pulling each keypoint onto its nearest foreground pixel, needs "
    "--mask-robot (default 0: off)",
  )
  foreground_threshold: float = opt(
    0.15, "a pixel is foreground where a channel is off the plate by more than this (default 0.15)"
  )
  # Rest slowness (not in the paper; needs field.mask_robot and window >= 2): weight of the mean
  # squared step (metres^2) of the learned keypoints between consecutive frames of a window, over
  # only the (keypoint, step) pairs where the keypoint rests: no pixel within rest_radius (image
  # widths) of its image position in either frame changed by more than foreground_threshold, the
  # robot's pixels and shadow left out. The step is measured at a fixed depth scale, so moving a
  # keypoint towards the camera earns nothing. Against jitter while the object rests, where plain
  # slowness also holds keypoints back while it moves.
  rest_slowness: float = opt(
    0.0,
    "weight of the keypoints' mean squared step (metres^2) where the image near them does not "
    "change, needs --mask-robot and --window >= 2 (default 0: off)",
  )
  rest_radius: float = opt(
    0.15, "how near (image widths) a change must be to count as the keypoint's (default 0.15)"
  )
  # Pixels within rest_reach pixels of the robot's (either frame) do not count as changed either:
  # the rim of a hand that covers a block (anti-aliased edges, the block's last visible pixels)
  # otherwise makes every occluding step a moving one, and the keypoint free to jump there.
  rest_reach: int = opt(
    0, "pixels this near the robot's do not count as changed for rest slowness (default 0)"
  )
  # The share of the steps before rest slowness acts: the keypoints first find what moves (a
  # keypoint held still from the start stays where it began).
  rest_start: float = opt(
    0.0, "share of the steps before rest slowness acts (default 0: from the start)"
  )
  # Keypoint surface (not in the paper): weight of the mean squared gap (metres^2) between each
  # learned keypoint's depth and the depth of the field's own surface on the fixed camera's ray
  # through the keypoint's pixel (rendered with the field and its condition held fixed, weighted
  # by the ray's opacity; keypoints on robot pixels left out where the robot mask is known). The
  # depth head is otherwise set only through the field's conditioning, and a keypoint whose depth
  # stays put while its object moves towards the camera loses that part of the motion.
  keypoint_surface: float = opt(
    0.0,
    "weight pulling each keypoint's depth onto the field's rendered surface at its pixel "
    "(default 0)",
  )
  seed: int = opt(0, "training seed of every model (default: the preset's)")
  log_every: int = 50
  ckpt_every: int = 500
  eval_chunk: int = 4096  # rays per jitted call when rendering full images
  # Train steps per jitted call (a speed setting; not in the paper): the call runs them under
  # `lax.scan`, so the host dispatches once per steps_per_call steps; the steps, their random keys
  # and their statistics are the same as one a call. Training needs steps, log_every and
  # ckpt_every to be multiples of it (`train.render.check_steps_per_call`). steps_unroll: the
  # scan unrolled, the steps inlined one after another in one program instead of a while loop's
  # body (XLA:CPU runs the encoder's convolution gradients in a loop body far slower); its
  # compile grows about steps_per_call times.
  steps_per_call: int = 1
  steps_unroll: bool = False

  def __post_init__(self):
    n = self.steps_per_call
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
      raise KpnerfError(f"steps_per_call must be a positive integer, got {n!r}")


RENDER_PRESETS: dict[str, dict[str, Any]] = {
  "tiny": dict(),
  "paper": dict(
    steps=100_000,
    frames_per_step=32,
    rays_per_frame=128,
    lr=5e-4,
    encoder_lr=5e-4,
    warmup=2000,
    log_every=500,
    ckpt_every=5000,
    eval_chunk=16384,
    field=FieldConfig(
      width=256, depth=8, pos_freqs=10, kp_freqs=6, view_freqs=4, n_samples=64, n_fine=64
    ),
  ),
}


# Auxiliary losses on keypoints: they act on the keypoint models only.
KEYPOINT_LOSSES = (
  "keypoint_separation",
  "keypoint_concentration",
  "temporal_separation",
  "temporal_slowness",
  "multiview_consistency",
  "foreground_coverage",
  "foreground_presence",
  "rest_slowness",
  "keypoint_surface",
)
# Overrides that only a model with keypoints has a use for: its losses and the keypoint count k.
KEYPOINT_SETTINGS = KEYPOINT_LOSSES + (
  "field_num_keypoints",
  "field_locality_radius",
  "field_mask_robot",
  "field_mask_channel",
  "field_keypoint_plane",
  "field_plane_height",
  "window",
  "temporal_sigma",
  "foreground_threshold",
  "rest_radius",
  "rest_reach",
  "rest_start",
)


def _is_keypoint_count(k: Any) -> bool:
  """Whether `k` is a valid --num-keypoints: a positive integer (not a bool)."""
  return isinstance(k, int) and not isinstance(k, bool) and k >= 1


def model_overrides(model: str, overrides: dict[str, Any]) -> dict[str, Any]:
  """`overrides` meant for several models, less the keypoint settings (losses, k) where `model`
  has no keypoints, so a NeRF run's config is the same with or without them. One exception keeps
  the baselines comparable: `nerf_lowdim`'s embedding is as many numbers as the keypoints (3k;
  18 for the paper's k = 6), so a k given to every model sets it to 3k unless it is set itself."""
  out = {
    k: v for k, v in overrides.items() if model in KEYPOINT_MODELS or k not in KEYPOINT_SETTINGS
  }
  k = overrides.get("field_num_keypoints")
  if model == "nerf_lowdim" and _is_keypoint_count(k):
    out.setdefault("field_lowdim_embed", 3 * k)
  return out


def shared_render_config(model: str, preset: str, overrides: dict[str, Any]) -> RenderTrainConfig:
  """`render_config` of `model` under `overrides` given to several models at once (reproduce,
  table1.py, train_length.py): the keypoint settings reach the keypoint models only, and are
  checked even where they are dropped."""
  if model not in KEYPOINT_MODELS and any(overrides.get(k) is not None for k in KEYPOINT_SETTINGS):
    render_config(KEYPOINT_MODELS[0], preset, **overrides)
  return render_config(model, preset, **model_overrides(model, overrides))


def render_config(model: str, preset: str = "tiny", **overrides: Any) -> RenderTrainConfig:
  """The train-render config of `preset` for field `model`, with overrides; validated."""
  _check_preset(preset)
  if model not in MODELS:
    raise KpnerfError(f"unknown model {model!r}; choose one of {', '.join(MODELS)}")
  base = RenderTrainConfig(**RENDER_PRESETS[preset])
  field_over = {
    k[len("field_") :]: overrides.pop(k) for k in list(overrides) if k.startswith("field_")
  }
  k = field_over.get("num_keypoints")
  if k is not None:
    if model not in KEYPOINT_MODELS:
      raise KpnerfError(
        f"--num-keypoints counts keypoints; model {model} has none "
        f"(keypoint models: {', '.join(KEYPOINT_MODELS)})"
      )
    if not _is_keypoint_count(k):
      raise KpnerfError(f"--num-keypoints must be a positive integer, got {k!r}")
  cfg = replace(base, **overrides)
  cfg = dataclasses.replace(cfg, field=replace(cfg.field, model=model, **field_over))
  _check_training(cfg, ("steps", "frames_per_step", "rays_per_frame", "eval_chunk"))
  for name in ("fixed_ray_fraction", "change_ray_fraction"):
    if not 0.0 <= getattr(cfg, name) <= 1.0:
      raise KpnerfError(f"--{name.replace('_', '-')} must be in [0, 1], got {getattr(cfg, name)}")
  f = cfg.field
  if len(f.encoder_features) != len(f.encoder_strides) or not f.encoder_features:
    raise KpnerfError(
      f"the encoder needs one stride per conv layer: features {f.encoder_features}, "
      f"strides {f.encoder_strides}"
    )
  for name in KEYPOINT_LOSSES:
    if not getattr(cfg, name) >= 0.0:
      raise KpnerfError(
        f"--{name.replace('_', '-')} must be non-negative, got {getattr(cfg, name)}"
      )
    if getattr(cfg, name) and model not in KEYPOINT_MODELS:
      raise KpnerfError(
        f"--{name.replace('_', '-')} acts on keypoints; model {model} has none "
        f"(keypoint models: {', '.join(KEYPOINT_MODELS)})"
      )
  if cfg.change_reference not in CHANGE_REFERENCES:
    raise KpnerfError(
      f"unknown --change-reference {cfg.change_reference!r}; "
      f"choose {' or '.join(CHANGE_REFERENCES)}"
    )
  if not f.locality_radius >= 0.0:
    raise KpnerfError(f"--locality-radius must be non-negative, got {f.locality_radius}")
  if f.locality_radius and model not in ("kpnerf", "kpnerf_robot"):
    raise KpnerfError(
      f"--locality-radius acts on the local encoding; model {model} has none "
      "(local-encoding models: kpnerf, kpnerf_robot)"
    )
  if f.sampler not in SAMPLERS:
    raise KpnerfError(f"unknown --sampler {f.sampler!r}; choose {' or '.join(SAMPLERS)}")
  if f.n_samples <= 0 or f.n_fine < 0:
    raise KpnerfError(f"need n_samples > 0 and n_fine >= 0, got {f.n_samples} and {f.n_fine}")
  sized = [
    n for n in ("proposal_width", "proposal_depth") if getattr(f, n) != getattr(FieldConfig, n)
  ]
  if sized and f.sampler != "proposal":
    raise KpnerfError(
      f"--{sized[0].replace('_', '-')} sizes the proposal MLP, which the {f.sampler} sampler "
      "does not have (use --sampler proposal)"
    )
  if f.sampler == "proposal":
    if not f.n_fine:
      raise KpnerfError(
        "--sampler proposal evaluates the field only at the n_fine points it resamples; "
        "this config has n_fine 0 (pass --n-fine)"
      )
    if f.proposal_width <= 0 or f.proposal_depth <= 0:
      raise KpnerfError(
        f"the proposal MLP needs a positive width and depth, got {f.proposal_width} x "
        f"{f.proposal_depth}"
      )
  if f.mask_robot and model not in KEYPOINT_MODELS:
    raise KpnerfError(f"--mask-robot hides the robot from a keypoint encoder; {model} has none")
  if f.mask_robot and cfg.multiview_consistency:
    raise KpnerfError(
      "--mask-robot paints the robot from the fixed view's plate, which the moving camera's "
      "images of --multiview-consistency have none of"
    )
  if f.keypoint_plane and model not in KEYPOINT_MODELS:
    raise KpnerfError(f"--keypoint-plane places a keypoint encoder's points; {model} has none")
  if f.keypoint_plane and f.depth_coords:
    raise KpnerfError("--keypoint-plane has no depth head for --depth-coords to feed; pass one")
  if f.keypoint_plane and cfg.keypoint_surface:
    raise KpnerfError(
      "--keypoint-surface pulls the depth head onto the field's surface; --keypoint-plane has "
      "no depth head (pass one of them)"
    )
  if f.mask_channel and not f.mask_robot:
    raise KpnerfError("--mask-channel shows the encoder the mask of --mask-robot; pass it too")
  for name in ("foreground_coverage", "foreground_presence"):
    if getattr(cfg, name) and not f.mask_robot:
      flag = "--" + name.replace("_", "-")
      raise KpnerfError(
        f"{flag} finds the foreground against the robot-free plate of --mask-robot; pass "
        "--mask-robot too"
      )
  if not 0 < cfg.foreground_threshold < 1:
    raise KpnerfError(f"--foreground-threshold must be in (0, 1), got {cfg.foreground_threshold}")
  if model in ROBOT_MODELS and not f.robot_offsets:
    raise KpnerfError(f"model {model} needs at least one robot point (robot_offsets)")
  if cfg.window < 1 or cfg.frames_per_step % cfg.window:
    raise KpnerfError(
      f"--window must be a positive divisor of the {cfg.frames_per_step} frames per step, "
      f"got {cfg.window}"
    )
  if cfg.rest_slowness and not f.mask_robot:
    raise KpnerfError(
      "--rest-slowness leaves the robot's pixels out of the image change it looks at, which "
      "--mask-robot provides; pass --mask-robot too"
    )
  if not 0 <= cfg.rest_start < 1:
    raise KpnerfError(f"--rest-start must be a share of the steps in [0, 1), got {cfg.rest_start}")
  if not 0 < cfg.rest_radius <= 1:
    raise KpnerfError(f"--rest-radius must be in (0, 1] image widths, got {cfg.rest_radius}")
  if cfg.rest_reach < 0:
    raise KpnerfError(f"--rest-reach must be a number of pixels >= 0, got {cfg.rest_reach}")
  for name in ("temporal_separation", "temporal_slowness", "rest_slowness"):
    if getattr(cfg, name) and cfg.window < 2:
      raise KpnerfError(
        f"--{name.replace('_', '-')} needs --window of at least 2 consecutive frames"
      )
  if not cfg.temporal_sigma > 0:
    raise KpnerfError(f"--temporal-sigma must be positive, got {cfg.temporal_sigma}")
  return cfg


def _tuples(v: Any) -> Any:
  """JSON lists back to the (nested) tuples of a config field."""
  return tuple(_tuples(x) for x in v) if isinstance(v, list) else v


def from_dict(cls: type[T], d: dict[str, Any]) -> T:
  """Rebuilds a (nested) config dataclass from `to_dict` output (lists back to tuples)."""
  kwargs = {}
  for f in dataclasses.fields(cls):  # type: ignore[arg-type]
    if f.name not in d:
      continue
    v = d[f.name]
    if dataclasses.is_dataclass(f.default):
      v = from_dict(type(f.default), v)
    elif isinstance(v, list):
      v = _tuples(v)
    kwargs[f.name] = v
  return cls(**kwargs)


DYN_EPISODES = ("all", "moved")  # DynConfig.episodes


@dataclasses.dataclass(frozen=True)
class DynConfig:
  """`kpnerf train-dyn`: the forward model F_dyn(z_t, a_t) -> z_{t+1} of Section II-C.

  z is the representation of a train-render run: the k keypoints (metres, flattened) for
  `kpnerf`/`kpnerf_nolocal`, the embedding for `nerf`/`nerf_lowdim`. The MLP predicts the change
  of z in units normalised by the training set, and is trained with the multi-step loss of
  eq. (8): rolled `horizon` steps from each start with the recorded actions.
  """

  width: int = opt(128, "hidden width")
  depth: int = opt(2, "hidden layers")
  # H of eq. (8); fits the tiny episodes (12 frames).
  horizon: int = opt(5, "H of eq. (8) (default: the preset's)")
  # Windows (start, H actions, H targets) per step.
  batch: int = opt(64, "windows per step")
  steps: int = opt(1500, "training steps (default: the preset's)")
  lr: float = opt(1e-3, "peak learning rate")
  warmup: int = 50
  final_lr_fraction: float = 0.05
  grad_clip: float = 1.0
  seed: int = opt(0, "random seed")
  log_every: int = 50
  ckpt_every: int = 500
  encode_batch: int = 64  # frames per jitted encoder call
  # Not in the paper (key_dynam's, Manuelli et al. 2020): train on the windows of the episodes in
  # which an object moved ("moved"; the validation windows stay those of every episode), and
  # Gaussian noise of this std (z's units: metres for keypoints) on each window's start.
  episodes: str = opt(
    "all",
    "train on windows of every episode (default, the paper's) or only of the episodes in which "
    "an object moved (moved)",
    choices=DYN_EPISODES,
  )
  start_noise: float = opt(
    0.0, "std of Gaussian noise on each training window's start z (default 0: none)"
  )
  # Not in the paper (key_dynam's SE(2) augmentation, its translation part): each training window
  # shifted across the table by (dx, dy) uniform in [-shift, shift] metres, every keypoint and the
  # fingertip alike (pushing does not depend on where on the table it happens). Keypoint z only.
  relative: bool = opt(
    False,
    "the MLP also sees each keypoint less the fingertip (keypoints with the robot's known state: "
    "kpnerf_robot runs, --truth; not in the paper)",
  )
  shift: float = opt(
    0.0,
    "shift each training window's keypoints and fingertip across the table by up to this many "
    "metres in x and y (keypoint representations; default 0: none)",
  )
  # Which parameters a trained model is used with: "best_val", those of the lowest validation
  # loss (kept in DYN/best; early stopping: the 4x512 MLP overfits its windows within a few
  # thousand steps), or "last", the final step.
  select: str = opt(
    "best_val",
    "parameters that eval-video and eval-mpc use: lowest validation loss (default) or last",
    choices=SELECTS,
  )


DYN_PRESETS: dict[str, dict[str, Any]] = {
  "tiny": dict(),
  # The paper's MLP (4 hidden layers of 512). H = 10: the planning horizon of the MPC preset, so
  # the model is trained on rollouts as long as the ones the planner asks of it.
  "paper": dict(
    width=512,
    depth=4,
    horizon=10,
    batch=512,
    steps=20_000,
    lr=1e-3,
    warmup=500,
    log_every=500,
    ckpt_every=5000,
    encode_batch=512,
  ),
}


def dyn_config(preset: str = "tiny", **overrides: Any) -> DynConfig:
  """The train-dyn config of `preset` with overrides; validated."""
  _check_preset(preset)
  cfg = replace(DynConfig(**DYN_PRESETS[preset]), **overrides)
  _check_training(cfg, ("width", "depth", "horizon", "batch", "steps", "encode_batch"))
  _check_select(cfg.select)
  if cfg.episodes not in DYN_EPISODES:
    raise KpnerfError(f"episodes is one of {', '.join(DYN_EPISODES)}, got {cfg.episodes!r}")
  if not cfg.start_noise >= 0:
    raise KpnerfError(f"start_noise must be >= 0, got {cfg.start_noise}")
  if not cfg.shift >= 0:
    raise KpnerfError(f"shift must be >= 0, got {cfg.shift}")
  return cfg


@dataclasses.dataclass(frozen=True)
class VAEConfig:
  """`kpnerf train-vae`: the 2-D VAE baseline on fixed-camera images (Section III-C)."""

  latent: int = opt(18, "latent size (default 18, as many numbers as 6 keypoints)")
  beta: float = 1.0
  sigma: float = 0.1  # the decoder's pixel noise: weight 1 / (2 sigma^2) on the squared error
  batch: int = opt(16, "images per step")
  steps: int = opt(600, "training steps (default: the preset's)")
  lr: float = 1e-3
  warmup: int = 50
  final_lr_fraction: float = 0.1
  grad_clip: float = 1.0
  seed: int = opt(0, "random seed")
  log_every: int = 50
  ckpt_every: int = 300
  # Which parameters load_vae gives: lowest validation loss, or "last".
  select: str = opt(
    "best_val",
    "parameters used from here on: the lowest validation loss (default) or the last step",
    choices=SELECTS,
  )


VAE_PRESETS: dict[str, dict[str, Any]] = {
  "tiny": dict(),
  "paper": dict(batch=64, steps=10_000, lr=5e-4, warmup=500, log_every=500, ckpt_every=5000),
}


def vae_config(preset: str = "tiny", **overrides: Any) -> VAEConfig:
  _check_preset(preset)
  cfg = replace(VAEConfig(**VAE_PRESETS[preset]), **overrides)
  _check_training(cfg, ("latent", "batch", "steps"))
  _check_select(cfg.select)
  return cfg


ORACLE_BODIES = ("all", "objects")  # MPCConfig.oracle_bodies


@dataclasses.dataclass(frozen=True)
class CEMConfig:
  """The cross-entropy method over action sequences (horizon, 3) in [low, high]."""

  population: int = opt(32, "CEM population (for the oracles: their own, default 16/64)")
  elites: int = 4
  iterations: int = opt(2, "CEM iterations (for the oracles: their own)")
  horizon: int = opt(4, "CEM planning horizon")
  init_std: float = 0.7
  min_std: float = 0.05
  smoothing: float = 0.1  # mean/std <- smoothing * old + (1 - smoothing) * elites'
  cost: str = opt("sum", "eq. (9) summed over the horizon (sum) or at its end (final)")
  low: float = -1.0
  high: float = 1.0
  # iCEM only (MPCConfig.planner = "icem"; Pinneri et al. 2020's defaults): the exponent of the
  # coloured noise along the horizon (0 white, 2 red), the fraction of elites kept into the next
  # iteration and (shifted) the next control step, the factor the population shrinks by per
  # iteration.
  noise_beta: float = opt(2.0, "icem: exponent of the coloured noise (default 2)", name="--beta")
  keep_elites: float = opt(0.3, "icem: fraction of elites carried over (default 0.3)")
  population_decay: float = opt(1.25, "icem: population shrink factor per iteration (1.25)")


@dataclasses.dataclass(frozen=True)
class MPCConfig:
  """`kpnerf eval-mpc`: image-goal MPC trials, batched under one vmap (in chunks of trials).

  The protocol is four choices, each recorded in the results JSON; `MPC_PROTOCOLS["paper"]` names
  the paper's (CEM; a goal image of the goal configuration with the hand out of the way; eq. (9)
  on every keypoint, summed over the horizon; no reach term)."""

  cem: CEMConfig = CEMConfig()
  trials: int = opt(4, "trials (default: the preset's)")
  steps: int = opt(10, "control steps per trial")
  seed: int = opt(0, "random seed; same seed, same result")
  # cem (the paper's) or icem (control.cem.PLANNERS, PLANNER_NAMES; checked by mpc_config).
  planner: str = opt("cem", "cem (the paper's, default) or icem")
  # The goal image: "scripted", the last frame of the scripted expert's push from the trial's
  # start to its goal (hand, objects and all: where the push leaves them); "home", the goal
  # configuration with the hand at EnvConfig.home (out of the way); "push_end", the goal
  # configuration with the hand where a push would end (behind the goal block; in front of the
  # panel at the goal angle), everything else as sampled.
  goal_image: str = opt(
    "scripted",
    "the goal image: scripted (default: the last frame of the scripted push to the goal), home "
    "(the goal configuration, hand out of the way: the paper protocol's) or push_end (the goal "
    "configuration, the hand where a push ends)",
    aliases=("--goal-hand",),
  )
  goal_push_steps: int = 40  # the scripted push's control steps (goal_image="scripted")
  # The representation cost of eq. (9) on "all" keypoints (the paper's), or on the "objects"
  # alone: keypoints whose linear probe to the fingertip position reaches R^2 > robot_r2 on the
  # dataset's training frames follow the robot and are dropped (keypoint methods only).
  keypoints: str = opt(
    "all",
    "eq. (9) on all keypoints (the paper's, default) or on the objects' alone (keypoints whose "
    "linear probe to the fingertip reaches R^2 > --robot-r2 on the data's training frames are "
    "dropped)",
    name="--cost-keypoints",
  )
  robot_r2: float = opt(0.9, "the probe R^2 above which a keypoint follows the robot (0.9)")
  # Adds reach_weight x (fingertip to the nearest object keypoint)^2 at each predicted step; the
  # fingertip is the robot's known one (its commanded position along the plan, or the model's
  # robot dimensions where the representation has them). 0: off (the paper's).
  reach_weight: float = opt(
    0.0,
    "adds this x (the robot's fingertip to the nearest object keypoint)^2 to each step of eq. (9) "
    "(default 0: off)",
  )
  # ...the reach term's point: the "nearest" object keypoint, or a point "behind" the object
  # keypoint furthest from its goal, on the far side from that goal (where a push towards it
  # starts).
  reach_to: str = opt(
    "nearest",
    "the reach term's point: the nearest object keypoint (default) or behind the object keypoint "
    "furthest from its goal (where a push towards it starts)",
  )
  # The oracles (oracle, oracle_keypoints) plan with the MJX simulator itself: fewer samples keep
  # them affordable.
  oracle_population: int = 16
  oracle_iterations: int = 2
  # The oracle's cost adds oracle_reach_weight x (hand to where it must go)^2, that place being
  # the "approach": the scripted push's next point while the hand is not in position to push
  # (round the panel, over and behind the block: Env.push_plan; 0 once in position), or the
  # "object" itself (Env.reach_point; the first Figure 7's).
  oracle_reach: str = opt(
    "approach",
    "oracle: its shaping term draws the hand along the scripted approach (default) or straight to "
    "the object",
  )
  oracle_reach_weight: float = 1.0
  # oracle_keypoints only: the bodies its perfect keypoints sit on, "all" of the task's tracked
  # geoms (the hand and every object) or the "objects" alone (keypoints that lost the hand).
  oracle_bodies: str = opt(
    "all",
    "oracle_keypoints: its perfect keypoints on all tracked bodies (default: the hand and every "
    "object) or on the objects alone (keypoints that lost the hand)",
    choices=ORACLE_BODIES,
  )
  # The read-out of a keypoint model's learned keypoints in the loop (not in the paper): "none",
  # each frame's own (the paper's); "change", the change-gated tracker of `kpnerf encode --track`
  # (a keypoint moves only where the image changed near it); "sure", that tracker with its sure
  # gate (`encode --track sure`: also held where its heatmap spreads), which is what a robot-aware
  # model's dynamics are trained on. The goal image is read after the trial's first frame, the
  # same way. Methods without learned keypoints have nothing to hold and ignore it.
  track: str = opt(
    "none",
    "a keypoint model's keypoints in the loop: each frame's own (none, the paper's), through the "
    "change-gated tracker of `encode --track` (change), or with its sure gate too (sure: what the "
    "dynamics of `encode --track sure` saw), or also held where the robot covers its pixel "
    "(cover); the goal image read after the first frame",
  )


MPC_PRESETS: dict[str, dict[str, Any]] = {
  "tiny": dict(),
  # Fig. 7: 100 trials x 40 control steps.
  "paper": dict(
    trials=100,
    steps=40,
    oracle_population=64,
    oracle_iterations=3,
    cem=CEMConfig(population=256, elites=25, iterations=4, horizon=10),
  ),
}
# Named protocols: the MPCConfig (and CEMConfig, cem_*) settings each one fixes.
MPC_PROTOCOLS: dict[str, dict[str, Any]] = {
  "paper": dict(
    planner="cem",
    goal_image="home",
    keypoints="all",
    reach_weight=0.0,
    cem_cost="sum",
    track="none",
  ),
  # The best measured (REPORT, MPC protocols): iCEM, the scripted push's last frame as the goal
  # image, eq. (9) on the object keypoints plus a reach term to the point behind the object,
  # summed over the horizon; learned keypoints read with memory, as their dynamics were trained.
  "best": dict(
    planner="icem",
    goal_image="scripted",
    keypoints="objects",
    reach_weight=1.0,
    reach_to="behind",
    cem_cost="sum",
    track="sure",
  ),
}
# `kpnerf encode --track`'s read-outs (eval.render_eval): the tracker alone, with the sure gate, or
# with the sure gate and the cover gate; the loop's (MPCConfig.track) add "none", each frame's own.
TRACK_GATES = ("change", "sure", "cover")
MPC_TRACKS = ("none", *TRACK_GATES)
MPC_METHODS = (
  "kpnerf",
  "nerf",
  "vae",
  "oracle",
  "random",
  "oracle_keypoints",
  "expert",
  "oracle_keypoints_dyn",  # perfect keypoints, learned dynamics (a diagnostic)
  "kpnerf_sim",  # learned keypoints, MJX as the model (a diagnostic)
)
# Figure 7: the paper's methods and our two bounds (not the oracle_keypoints diagnostic).
FIGURE7_METHODS = ("kpnerf", "nerf", "vae", "oracle", "random")
PLANNER_NAMES = ("cem", "icem")  # control.cem.PLANNERS
GOAL_IMAGES = ("scripted", "home", "push_end")
COST_KEYPOINTS = ("all", "objects")  # MPCConfig.keypoints
REACH_TO = ("nearest", "behind")  # MPCConfig.reach_to
ORACLE_REACHES = ("approach", "object")  # MPCConfig.oracle_reach


def protocol_of(cfg: MPCConfig) -> str | None:
  """The name of the MPC_PROTOCOLS entry whose settings `cfg` has, or None."""
  for name, settings in MPC_PROTOCOLS.items():
    if all(
      (getattr(cfg.cem, k[4:]) if k.startswith("cem_") else getattr(cfg, k)) == v
      for k, v in settings.items()
    ):
      return name
  return None


def cost_name(cfg: MPCConfig) -> str:
  """A short name of the representation cost: eq9-{all|objects}[+reach[-behind]]-{sum|final}."""
  reach = ("+reach" + ("-behind" if cfg.reach_to == "behind" else "")) if cfg.reach_weight else ""
  return f"eq9-{cfg.keypoints}{reach}-{cfg.cem.cost}"


def mpc_config(preset: str = "tiny", protocol: str | None = None, **overrides: Any) -> MPCConfig:
  """The eval-mpc config of `preset`, the settings of the named `protocol` (MPC_PROTOCOLS) on
  top, then `overrides` (None values skipped; cem_* reach CEMConfig); validated."""
  _check_preset(preset)
  base = MPCConfig(**MPC_PRESETS[preset])
  if protocol is not None:
    if protocol not in MPC_PROTOCOLS:
      raise KpnerfError(f"unknown --protocol {protocol!r}; choose {' or '.join(MPC_PROTOCOLS)}")
    overrides = {**MPC_PROTOCOLS[protocol], **{k: v for k, v in overrides.items() if v is not None}}
  cem_over = {k[len("cem_") :]: overrides.pop(k) for k in list(overrides) if k.startswith("cem_")}
  cfg = replace(base, **overrides)
  cfg = dataclasses.replace(cfg, cem=replace(cfg.cem, **cem_over))
  c = cfg.cem
  for name, v in (
    ("trials", cfg.trials),
    ("steps", cfg.steps),
    ("population", c.population),
    ("elites", c.elites),
    ("iterations", c.iterations),
    ("horizon", c.horizon),
    ("oracle-population", cfg.oracle_population),
    ("oracle-iterations", cfg.oracle_iterations),
    ("goal-push-steps", cfg.goal_push_steps),
  ):
    if v <= 0:
      raise KpnerfError(f"--{name} must be positive, got {v}")
  if c.elites > c.population or c.elites > cfg.oracle_population:
    raise KpnerfError(
      f"the CEM's {c.elites} elites must not exceed the population ({c.population}; "
      f"oracle {cfg.oracle_population})"
    )
  if c.cost not in ("sum", "final"):
    raise KpnerfError(f"unknown CEM cost {c.cost!r}; choose sum or final")
  for flag, value, choices in (
    ("--planner", cfg.planner, PLANNER_NAMES),
    ("--goal-image", cfg.goal_image, GOAL_IMAGES),
    ("--cost-keypoints", cfg.keypoints, COST_KEYPOINTS),
    ("--reach-to", cfg.reach_to, REACH_TO),
    ("--oracle-bodies", cfg.oracle_bodies, ORACLE_BODIES),
    ("--oracle-reach", cfg.oracle_reach, ORACLE_REACHES),
    ("--track", cfg.track, MPC_TRACKS),
  ):
    if value not in choices:
      raise KpnerfError(f"unknown {flag} {value!r}; choose {', '.join(choices)}")
  for flag, value in (
    ("--reach-weight", cfg.reach_weight),
    ("--oracle-reach-weight", cfg.oracle_reach_weight),
    ("--beta", c.noise_beta),
  ):
    if not value >= 0.0:
      raise KpnerfError(f"{flag} must be non-negative, got {value}")
  if not 0.0 <= c.keep_elites <= 1.0:
    raise KpnerfError(f"--keep-elites must be in [0, 1], got {c.keep_elites}")
  if not c.population_decay >= 1.0:
    raise KpnerfError(f"--population-decay must be at least 1, got {c.population_decay}")
  if not 0.0 < cfg.robot_r2 < 1.0:
    raise KpnerfError(f"--robot-r2 must be in (0, 1), got {cfg.robot_r2}")
  if not c.low < c.high:
    raise KpnerfError(f"action bounds must satisfy low < high, got [{c.low}, {c.high}]")
  _check_seed(cfg.seed)
  return cfg
