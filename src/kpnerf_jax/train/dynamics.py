"""`kpnerf encode` and `kpnerf train-dyn`: the representation of every frame, and F_dyn on it.

`encode_dataset` runs a train-render run's encoder over every fixed-camera frame of a dataset
(single- or multi-view) in fixed-size jitted batches and keeps z, the flat representation the
dynamics and the planner work in: the keypoints in metres for `kpnerf`/`kpnerf_nolocal`, the
embedding for `nerf`/`nerf_lowdim` (`representation`). `condition` turns a z back into what the
field is conditioned on, so predicted z render like encoded ones.

`train_dyn` fits `models.dynamics.Dynamics` with the multi-step loss of eq. (8) on windows
(z_t, a_t..a_{t+H-1}, z_{t+1}..z_{t+H}) that stay inside one episode of the train split. One
jitted step samples the windows on the device (keys from (seed, step), so a resumed run repeats
the uninterrupted one) and takes an Adam step; the validation loss on fixed val windows is
logged with the training metrics. The run folder holds config.json, orbax checkpoints (the
training-set normaliser inside them), metrics.jsonl and the encoding it was trained on.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import sys
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from tqdm.auto import tqdm

from kpnerf_jax import config as config_lib
from kpnerf_jax._util import atomic_path, map_in_chunks, tree_norm
from kpnerf_jax.config import DynConfig
from kpnerf_jax.data import store
from kpnerf_jax.errors import KpnerfError
from kpnerf_jax.models.dynamics import Dynamics, Normaliser, multistep_loss, rollout
from kpnerf_jax.config import KEYPOINT_MODELS
from kpnerf_jax.config import ROBOT_MODELS
from kpnerf_jax.models.scene import SceneModel, robot_points
from kpnerf_jax.train import checkpoint as ckpt
from kpnerf_jax.train.loop import check_run_folder, run_steps

ENCODING = "encoded.npz"
BEST = "best"  # orbax step of the lowest validation loss so far: {params, norm} (select="best_val")
TRUTH_KEYS = ("hand_pos", "block_pos", "block_quat", "door_angle")
# The representation of `train-dyn --truth` (`truth_encoding`): true object positions + fingertip.
TRUTH = "truth"
POINT_MODELS = KEYPOINT_MODELS + (TRUTH,)  # representations whose z is 3-D points throughout


# --------------------------------------------------------------------------- representation


def representation(kind: str, enc: dict[str, Any], robot: Any = None) -> Any:
  """The flat z (..., D) of an encoder output: keypoints (..., k, 3) flattened, or the embedding;
  for kpnerf_robot, the learned keypoints then the robot's fingertip `robot` (..., 3), the known
  state that the dynamics predict and the planner reads (its last ROBOT_DIMS numbers)."""
  if kind in KEYPOINT_MODELS:
    kp = enc["keypoints"]
    z = kp.reshape(*kp.shape[:-2], -1)
    return jnp.concatenate([z, robot], axis=-1) if kind in ROBOT_MODELS else z
  return enc["embedding"]


ROBOT_DIMS = 3  # kpnerf_robot's z ends with the fingertip position (x, y, z)


def robot_dims(kind: str) -> int:
  """How many trailing numbers of a `kind` representation are the robot's known state (the
  truth's, `train-dyn --truth`, end with the fingertip too)."""
  return ROBOT_DIMS if kind in ROBOT_MODELS or kind == TRUTH else 0


def condition(model: SceneModel, z: jax.Array) -> jax.Array:
  """What the field is conditioned on for a flat z (D,): the normalised keypoints (for
  kpnerf_robot, the learned ones and the robot's points from the fingertip at z's end), or z."""
  if model.cfg.model in KEYPOINT_MODELS:
    lo, hi = jnp.asarray(model.cfg.box_lo), jnp.asarray(model.cfg.box_hi)
    pts = z.reshape(-1, 3)
    if model.cfg.model in ROBOT_MODELS:
      learned, hand = z[:-ROBOT_DIMS].reshape(-1, 3), z[-ROBOT_DIMS:]
      pts = jnp.concatenate([learned, robot_points(hand, model.cfg.robot_offsets)], axis=0)
    return (pts - (lo + hi) / 2) / ((hi - lo) / 2)
  return z


def encode_fn(model: SceneModel, spread: bool = False) -> Callable:
  """(params, image (S, S, 3) float, K, c2w, robot (3,) or None) -> z (D,), unbatched; `robot`,
  the fingertip position, is read by kpnerf_robot only. `spread`: (z, each keypoint's heatmap
  spread (k,)) of a keypoint model, what the sure gate reads."""
  kind = model.cfg.model

  def fn(params, image, K, c2w, robot=None, robot_mask=None, plate=None):
    out = model.apply(params, image, K, c2w, robot, robot_mask, plate, method=SceneModel.encode)
    z = representation(kind, out, robot)
    return (z, out["spread"]) if spread else z

  return fn


def make_encode_fn(model: SceneModel) -> Callable:
  """jit(vmap) of image batch (B, S, S, 3) float and robot states (B, 3) -> z (B, D)."""
  return jax.jit(jax.vmap(encode_fn(model), in_axes=(None, 0, None, None, 0)))


def check_compatible(run: str | os.PathLike, ds: store.Dataset) -> None:
  """The dataset must show the task, image size and fixed camera the run was trained on (checked
  against the run's training data when it is still where it was)."""
  saved = ckpt.read_json(pathlib.Path(run) / ckpt.CONFIG, "run")
  src = pathlib.Path(saved.get("data", ""))
  if not (src / store.META).exists():
    return
  trained = store.load(src, verify=False).meta
  for what, a, b in (
    ("task", trained["config"]["env"], ds.meta["config"]["env"]),
    ("image size", trained["image_size"], ds.meta["image_size"]),
  ):
    if a != b:
      raise KpnerfError(f"{ds.path} does not match the run's training data: {what} {b} vs {a}")
  if trained["cameras"]["fixed"] != ds.meta["cameras"]["fixed"]:
    raise KpnerfError(f"{ds.path} does not match the run's training data: the fixed camera differs")


@dataclasses.dataclass(frozen=True)
class Encoder:
  """A run's image -> z map: `encode(params, image (S, S, 3) in [0, 1], robot (3,)) -> z (D,)`,
  pure; `robot` (the fingertip position) is read by kpnerf_robot only and may be None for the
  others. `robot_dims`: the trailing numbers of z that are that known robot state."""

  kind: str  # kpnerf | kpnerf_nolocal | nerf | nerf_lowdim | vae
  encode: Callable
  params: Any
  step: int
  size: int
  scene: SceneModel | None = None  # the render model (None for the VAE)
  vae: Any = None
  cfg: Any = None  # the run's RenderTrainConfig or VAEConfig
  # A --mask-robot run's encoder also takes each image's segmentation (S, S) (`seg`): it hides
  # the robot's pixels (`train.render.robot_mask`) before encoding.
  needs_seg: bool = False
  # A keypoint model's `encode` that also gives each keypoint's heatmap spread (k,): (z, spread).
  read: Callable | None = None

  @property
  def robot_dims(self) -> int:
    return robot_dims(self.kind)

  @property
  def dim(self) -> int:
    """The length D of the z this encoder gives (traced, nothing runs)."""
    return int(
      jax.eval_shape(
        lambda im, robot, seg: self.encode(self.params, im, robot, seg),
        jax.ShapeDtypeStruct((self.size, self.size, 3), jnp.float32),
        jax.ShapeDtypeStruct((3,), jnp.float32),
        jax.ShapeDtypeStruct((self.size, self.size), jnp.int32),
      ).shape[-1]
    )


def load_encoder(run: str | os.PathLike, ds: store.Dataset) -> Encoder:
  """The encoder of a train-render or train-vae run, for images like those of `ds`."""
  saved = ckpt.read_json(pathlib.Path(run) / ckpt.CONFIG, "train-render or train-vae run")
  check_compatible(run, ds)
  size = int(ds.meta["image_size"])
  if saved.get("kind") == "train-vae":
    from kpnerf_jax.train.vae import load_vae

    vcfg, vae, params, step, _ = load_vae(run)
    return Encoder(
      "vae",
      lambda p, im, robot=None, seg=None: vae.apply(p, im, method=type(vae).encode)[0],
      params,
      step,
      size,
      vae=vae,
      cfg=vcfg,
    )
  from kpnerf_jax.train.render import load_plate, load_run, robot_mask

  cfg, model, params, step = load_run(run, ds)
  K, c2w = (jnp.asarray(a) for a in ds.camera_matrices("fixed"))
  plate = jnp.asarray(load_plate(run)) if cfg.field.mask_robot else None
  geoms = list(ds.meta["geoms"])

  def of(one):
    def fn(p, image, robot=None, seg=None):
      if plate is None:
        return one(p, image, K, c2w, robot)
      if seg is None:
        raise KpnerfError(f"{run} hides the robot (--mask-robot): its encoder needs `seg`")
      return one(p, image, K, c2w, robot, robot_mask(image, seg, geoms, plate), plate)

    return fn

  keypoints = cfg.field.model in KEYPOINT_MODELS
  return Encoder(
    cfg.field.model,
    of(encode_fn(model)),
    params,
    step,
    size,
    scene=model,
    cfg=cfg,
    needs_seg=cfg.field.mask_robot,
    read=of(encode_fn(model, spread=True)) if keypoints else None,
  )


def encode_images(
  enc: Encoder,
  images: Any,
  robot: Any,
  batch: int = 64,
  progress: bool = False,
  segs: Any = None,
) -> np.ndarray:
  """z (N, D) of uint8 fixed-camera images (N, S, S, 3) and the robot's fingertip positions
  (N, 3) of those frames under `enc` (and their segmentations `segs` (N, S, S), which an encoder
  that `needs_seg` reads): one jitted, vmapped call per chunk of `batch` images (the last one
  padded, so any N compiles once)."""
  if enc.needs_seg and segs is None:
    raise KpnerfError("this encoder hides the robot (--mask-robot): pass the frames' `segs`")
  arrays = (images, np.asarray(robot, np.float32))
  if enc.needs_seg:
    fn = jax.jit(jax.vmap(enc.encode, in_axes=(None, 0, 0, 0)))
    arrays += (segs,)
  else:
    fn = jax.jit(jax.vmap(enc.encode, in_axes=(None, 0, 0)))
  with tqdm(
    total=len(images),
    desc=f"encode {enc.kind}",
    unit="frame",
    disable=not progress,
    file=sys.stderr,
    dynamic_ncols=True,
  ) as bar:
    return map_in_chunks(
      lambda x: fn(
        enc.params, jnp.asarray(x[0], jnp.float32) / 255.0, *(jnp.asarray(a) for a in x[1:])
      ),
      len(images),
      batch,
      arrays,
      bar,
    ).astype(np.float32)


def encode_dataset_images(
  enc: Encoder, ds: store.Dataset, idx: Any = None, batch: int = 64, progress: bool = False
) -> np.ndarray:
  """`encode_images` of the fixed-camera frames `idx` of `ds` (all of them where None) with their
  fingertip positions, and their segmentations where the encoder `needs_seg`."""
  sel = slice(None) if idx is None else idx
  segs = ds["fixed_seg"][sel] if enc.needs_seg else None
  return encode_images(enc, ds["fixed_rgb"][sel], ds["hand_pos"][sel], batch, progress, segs)


def encode_dataset(
  run: str | os.PathLike, data_dir: str | os.PathLike, batch: int = 64, progress: bool = True
) -> dict[str, Any]:
  """z of every fixed-camera frame of `data_dir` under the encoder of `run` (train-render or
  train-vae). Returns {'z' (N, D), 'action', 'episode', 'step', 'moved', truth arrays..., 'meta'}."""
  ds = store.load(data_dir)
  enc_ = load_encoder(run, ds)
  z = encode_dataset_images(enc_, ds, None, batch, progress)
  return _encoding(
    z,
    ds,
    data_dir,
    run=str(pathlib.Path(run).resolve()),
    run_step=enc_.step,
    model=enc_.kind,
    robot_dims=enc_.robot_dims,
  )


def _encoding(z: np.ndarray, ds: store.Dataset, data_dir, **meta: Any) -> dict[str, Any]:
  """An encoding of every frame of `ds` as z (N, D): the frames' actions, episodes, steps, moved
  flags and truth arrays beside it, and the meta (`meta` first: run, run_step, model, robot_dims)."""
  enc = {
    "z": z,
    "action": np.asarray(ds["action"]),
    "episode": np.asarray(ds["episode"]),
    "step": np.asarray(ds["step"]),
    "moved": np.asarray(ds["moved"]),
  }
  enc.update({k: np.asarray(ds[k]) for k in TRUTH_KEYS if k in ds.arrays})
  enc["meta"] = {
    **meta,
    "data": str(pathlib.Path(data_dir).resolve()),
    "env": ds.meta["config"]["env"],
    "dim": int(z.shape[-1]),
    "splits": ds.meta["splits"],
    "episode_steps": int(ds.meta["config"]["steps"]),
    "data_sha": {k: v["sha256"] for k, v in ds.meta["arrays"].items()},
  }
  return enc


def truth_encoding(data_dir: str | os.PathLike, batch: int = 256) -> dict[str, Any]:
  """The encoding of `train-dyn --truth` (not in the paper): for every frame of `data_dir`, the
  true world positions of the task's tracked object geoms (`Env.object_tracked`: both blocks; the
  door's panel and handle), from the frame's joint positions, flattened, then the fingertip (3,
  the robot's known state, as a kpnerf_robot run's z ends). These are the perfect keypoints that
  eval-mpc's `oracle_keypoints_dyn` plans on with dynamics learned on them: the diagnostic row
  that keeps the learned dynamics and replaces the learned keypoints. Same keys as
  `encode_dataset`, the meta's model "truth" and run None."""
  from kpnerf_jax.envs import make_env

  ds = store.load(data_dir)
  env = make_env(ds.meta["config"]["env"])
  keep = env.object_tracked()
  fn = jax.jit(jax.vmap(lambda q: env.tracked_positions_at(q)[keep].reshape(-1)))
  qpos = np.asarray(ds["qpos"], np.float32)
  objects = map_in_chunks(fn, len(qpos), batch, qpos)
  z = np.concatenate([objects, np.asarray(ds["hand_pos"], np.float32)], axis=-1)
  return _encoding(
    z.astype(np.float32),
    ds,
    data_dir,
    run=None,
    run_step=None,
    model=TRUTH,
    robot_dims=ROBOT_DIMS,
    bodies=[env.tracked[i] for i in keep],
  )


def save_encoding(path: str | os.PathLike, enc: dict[str, Any]) -> None:
  """An .npz through a temporary file and a rename; meta as a JSON string inside."""
  arrays = {k: v for k, v in enc.items() if k != "meta"}
  with atomic_path(path) as tmp, open(tmp, "wb") as f:  # a file object: savez adds no suffix
    np.savez(f, meta=np.asarray(json.dumps(enc["meta"])), **arrays)


def load_encoding(path: str | os.PathLike) -> dict[str, Any]:
  path = pathlib.Path(path)
  if not path.is_file():
    raise KpnerfError(f"{path} is not an encoding file (kpnerf encode --out FILE)")
  try:
    with np.load(path) as f:
      enc = {k: f[k] for k in f.files}
  except (OSError, ValueError) as e:
    raise KpnerfError(f"{path} is not a readable .npz ({e})") from None
  missing = sorted({"meta", "z", "action", "episode", "step"} - set(enc))
  if missing:
    raise KpnerfError(f"{path} is not an encoding file: no {', '.join(missing)}")
  try:
    enc["meta"] = json.loads(str(enc["meta"]))
  except json.JSONDecodeError:
    raise KpnerfError(f"{path} is not an encoding file: its meta is not JSON") from None
  n = len(enc["z"])
  if enc["z"].ndim != 2 or any(np.shape(enc[k])[:1] != (n,) for k in ("action", "episode", "step")):
    raise KpnerfError(f"{path} is not an encoding file: z, action, episode and step do not match")
  need = {"run", "run_step", "model", "data", "env", "dim", "splits", "episode_steps", "data_sha"}
  if not isinstance(enc["meta"], dict) or need - set(enc["meta"]):
    raise KpnerfError(
      f"{path} is not an encoding file: its meta lacks "
      f"{', '.join(sorted(need - set(enc['meta'] if isinstance(enc['meta'], dict) else ())))}"
    )
  return enc


# --------------------------------------------------------------------------- windows


def window_starts(enc: dict[str, Any], split: str, horizon: int) -> np.ndarray:
  """Frame indices t of `split` whose t+1..t+horizon lie in the same episode."""
  splits = enc["meta"]["splits"]
  if split not in splits:
    raise KpnerfError(f"unknown split {split!r}; the encoding has {', '.join(splits)}")
  T = enc["meta"]["episode_steps"]
  if horizon > T - 1:
    raise KpnerfError(
      f"horizon {horizon} needs episodes of at least {horizon + 1} frames; this dataset's have {T}"
    )
  ok = np.isin(enc["episode"], splits[split]) & (enc["step"] <= T - 1 - horizon)
  return np.nonzero(ok)[0].astype(np.int32)


def transitions(enc: dict[str, Any], split: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """(z_t, a_t, z_{t+1} - z_t) of every one-step transition of `split`."""
  t = window_starts(enc, split, 1)
  return enc["z"][t], enc["action"][t], enc["z"][t + 1] - enc["z"][t]


def gather_windows(z: jax.Array, action: jax.Array, starts: jax.Array, horizon: int):
  """(z0 (B, D), actions (B, H, A), targets (B, H, D)) of windows starting at `starts` (B,)."""
  off = jnp.arange(horizon)
  return z[starts], action[starts[:, None] + off], z[starts[:, None] + off + 1]


# --------------------------------------------------------------------------- training


@struct.dataclass
class DynState:
  step: jax.Array
  params: Any
  opt_state: Any
  norm: Normaliser  # the training-set statistics travel in the checkpoint


@struct.dataclass
class DynData:
  z: jax.Array  # (N, D) every frame
  action: jax.Array  # (N, A)
  train_starts: jax.Array  # (M,) window starts of the train split
  val: tuple  # fixed validation windows (z0, actions, targets)


def make_optimizer(cfg: DynConfig) -> optax.GradientTransformation:
  sched = optax.warmup_cosine_decay_schedule(
    0.0,
    cfg.lr,
    max(cfg.warmup, 1),
    max(cfg.steps, cfg.warmup + 1),
    end_value=cfg.lr * cfg.final_lr_fraction,
  )
  tx = optax.adam(sched)
  return optax.chain(optax.clip_by_global_norm(cfg.grad_clip), tx) if cfg.grad_clip > 0 else tx


def build_dynamics(cfg: DynConfig, dim: int, robot_dims: int = 0) -> Dynamics:
  """F_dyn for a z of `dim` numbers whose last `robot_dims` are the fingertip; `cfg.relative`
  needs them (a keypoint z with the robot's state: kpnerf_robot's, the truth's)."""
  rel = 0
  if cfg.relative:
    if robot_dims != ROBOT_DIMS or (dim - robot_dims) % 3:
      raise KpnerfError(
        "--relative inputs each keypoint less the fingertip; this representation has no "
        "keypoints with the robot's known state (a kpnerf_robot run, or train-dyn --truth)"
      )
    rel = (dim - robot_dims) // 3
  return Dynamics(dim=dim, width=cfg.width, depth=cfg.depth, relative=rel)


def initial_state(
  model: Dynamics,
  cfg: DynConfig,
  tx: optax.GradientTransformation,
  norm: Normaliser,
  action_dim: int = 3,
) -> DynState:
  """Step 0 under one jit (an eager `init` compiles op by op)."""

  def init(norm):
    params = model.init(
      jax.random.PRNGKey(cfg.seed), jnp.zeros((model.dim,)), jnp.zeros((action_dim,))
    )
    return DynState(
      step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params), norm=norm
    )

  return jax.jit(init)(norm)


def batch_loss(model: Dynamics, params: Any, norm: Normaliser, z0, actions, targets):
  """Mean over windows of eq. (8); and the mean per-step error (H,)."""
  loss, per_step = jax.vmap(lambda z, a, t: multistep_loss(model, params, norm, z, a, t))(
    z0, actions, targets
  )
  return jnp.mean(loss), jnp.mean(per_step, axis=0)


def shift_windows(key: jax.Array, z0: jax.Array, targets: jax.Array, shift: float):
  """Windows (z0 (B, D), targets (B, H, D)) of 3-D points (D = 3n) each moved by its own (dx, dy,
  0), dx and dy uniform in [-shift, shift]: the same scene elsewhere on the table."""
  B, D = z0.shape
  d = jax.random.uniform(key, (B, 2), minval=-shift, maxval=shift)
  d = jnp.tile(jnp.concatenate([d, jnp.zeros((B, 1))], axis=-1), D // 3)  # (B, D)
  return z0 + d, targets + d[:, None]


def make_train_step(
  model: Dynamics, cfg: DynConfig, tx: optax.GradientTransformation, points: bool = False
) -> Callable:
  """One jitted step; `points`: z is 3-D points throughout (keypoints and fingertip), which
  `cfg.shift` needs."""
  base_key = jax.random.PRNGKey(cfg.seed + 1)
  if cfg.shift and not points:
    raise KpnerfError("--shift moves keypoints across the table; this representation has none")

  def step(state: DynState, data: DynData):
    key = jax.random.fold_in(base_key, state.step)
    pick = jax.random.randint(key, (cfg.batch,), 0, data.train_starts.shape[0])
    z0, actions, targets = gather_windows(data.z, data.action, data.train_starts[pick], cfg.horizon)
    if cfg.shift:
      z0, targets = shift_windows(jax.random.fold_in(key, 2), z0, targets, cfg.shift)
    if cfg.start_noise:  # the start perturbed, the targets kept: the model learns to pull back
      noise = jax.random.normal(jax.random.fold_in(key, 1), z0.shape) * cfg.start_noise
      z0 = z0 + noise
    (loss, per_step), grads = jax.value_and_grad(
      lambda p: batch_loss(model, p, state.norm, z0, actions, targets), has_aux=True
    )(state.params)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    stats = {"train/loss": loss, "train/grad_norm": tree_norm(grads)}
    return state.replace(step=state.step + 1, params=params, opt_state=opt_state), stats

  return jax.jit(step, donate_argnums=0)


def make_val_fn(model: Dynamics) -> Callable:
  """The eq.-(8) loss on the fixed validation windows (run at logging steps only)."""

  def val(state: DynState, data: DynData):
    loss, per_step = batch_loss(model, state.params, state.norm, *data.val)
    return {
      "val/loss": loss,
      "val/first_step_error": per_step[0],
      "val/last_step_error": per_step[-1],
    }

  return jax.jit(val)


def moved_episodes(enc: dict[str, Any]) -> np.ndarray:
  """The episodes of an encoding in which an object moved at some step (the dataset's `moved`)."""
  if "moved" not in enc:
    raise KpnerfError("episodes='moved' needs the frames' moved flags; this encoding has none")
  return np.unique(enc["episode"][np.asarray(enc["moved"], bool)])


def _dyn_data(enc: dict[str, Any], cfg: DynConfig, max_val: int = 512) -> DynData:
  train = window_starts(enc, "train", cfg.horizon)
  if cfg.episodes == "moved":
    train = train[np.isin(enc["episode"][train], moved_episodes(enc))]
  if len(train) == 0:
    raise KpnerfError(
      f"the train split has no windows for this horizon{' in episodes where an object moved' if cfg.episodes == 'moved' else ''}"
    )
  val = window_starts(enc, "val", cfg.horizon)
  if len(val) == 0:
    val = train  # tiny datasets may have no val episode
  val = val[np.linspace(0, len(val) - 1, min(max_val, len(val))).astype(int)]
  z, action = jnp.asarray(enc["z"]), jnp.asarray(enc["action"])
  return DynData(
    z=z,
    action=action,
    train_starts=jnp.asarray(train),
    val=gather_windows(z, action, jnp.asarray(val), cfg.horizon),
  )


def _resolved(cfg: DynConfig, enc: dict[str, Any]) -> dict[str, Any]:
  m = enc["meta"]
  return json.loads(
    json.dumps(
      {
        "kind": "train-dyn",
        "config": config_lib.to_dict(cfg),
        "run": m["run"],
        "run_step": m["run_step"],
        "model": m["model"],
        "env": m["env"],
        "dim": m["dim"],
        "action_dim": int(enc["action"].shape[-1]),
        "data": m["data"],
        "data_sha": m["data_sha"],
      }
    )
  )


def train_dyn(
  cfg: DynConfig,
  run: str | os.PathLike | None,
  data_dir: str | os.PathLike | None,
  out: str | os.PathLike,
  resume: bool = False,
  progress: bool = True,
  stop_after: int | None = None,
  encoding: str | os.PathLike | None = None,
  encoded: dict[str, Any] | None = None,
) -> dict[str, Any]:
  """Trains (or resumes) F_dyn in folder `out` on the representation of train-render `run` over
  `data_dir`; returns the last metrics row. The encoding is computed once and kept in
  `out/encoded.npz`, or read from `encoding` (a `kpnerf encode` file), or given as `encoded` (such
  an encoding in memory: `kpnerf train-dyn --track` passes the tracked one)."""
  out = pathlib.Path(out)
  check_run_folder(out, resume)  # before the encoding, which can take long; the config after it
  if encoded is not None:
    enc = encoded
  elif encoding is not None:
    enc = load_encoding(encoding)
    for what, given, recorded in (
      ("run", run, enc["meta"]["run"]),
      ("data", data_dir, enc["meta"]["data"]),
    ):
      if given is not None and str(pathlib.Path(given).resolve()) != recorded:
        raise KpnerfError(f"--encoding {encoding} was made from {what} {recorded}, not {given}")
  elif resume and (out / ENCODING).exists():
    enc = load_encoding(out / ENCODING)
  elif run is None or data_dir is None:
    raise KpnerfError("train-dyn needs --run and --data (or --encoding)")
  else:
    enc = encode_dataset(run, data_dir, cfg.encode_batch, progress)
  resolved = _resolved(cfg, enc)
  check_run_folder(out, resume, resolved, DynConfig)
  data = _dyn_data(enc, cfg)
  norm = Normaliser.fit(*transitions(enc, "train"))
  model = build_dynamics(cfg, enc["meta"]["dim"], robot_dims(enc["meta"]["model"]))
  tx = make_optimizer(cfg)
  state = initial_state(model, cfg, tx, norm, enc["action"].shape[-1])
  out.mkdir(parents=True, exist_ok=True)
  mgr, state, start = ckpt.open_run(out, resolved, state, resume)  # config first: a kill after it
  if not (out / ENCODING).exists():  # leaves a resumable folder
    save_encoding(out / ENCODING, enc)
  step_fn = make_train_step(model, cfg, tx, enc["meta"]["model"] in POINT_MODELS)
  val_fn = make_val_fn(model)
  end = cfg.steps if stop_after is None else min(cfg.steps, start + stop_after)
  keeper = (
    ckpt.BestKeeper(out, start, lambda st: {"params": st.params, "norm": st.norm}, folder=BEST)
    if cfg.select == "best_val"
    else None
  )
  try:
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
      desc=f"train-dyn {enc['meta']['model']}",
      progress=progress,
      per_step={"windows": cfg.batch},
      extra=lambda st: val_fn(st, data),
      on_log=keeper,
      postfix=lambda r: dict(
        loss=f"{r['train/loss']:.4f}",
        val=f"{r['val/loss']:.4f}",
        steps_s=f"{r['perf/steps_per_s']:,.0f}",
      ),
    )
  finally:
    if keeper is not None:
      keeper.close()


def rollout_error(
  dyn: str | os.PathLike,
  split: str = "val",
  horizon: int = 10,
  keypoints: list[int] | None = None,
  max_windows: int = 2000,
) -> dict[str, Any]:
  """How far a keypoint model's dynamics drift: from each `split` window of the encoding it was
  trained on (DYN/encoded.npz), rolled `horizon` steps with the recorded actions, the mean distance
  (metres) of each predicted keypoint from the encoded one per step, over the keypoints
  `keypoints` (default: every keypoint, the robot's own numbers left out), beside holding the
  first frame's keypoints (the no-motion floor). Also over the windows in which an object moved
  (the pushes, which decide whether a plan moves a block)."""
  dyn = pathlib.Path(dyn)
  _, model, params, norm, saved = load_dyn(dyn)
  enc = load_encoding(dyn / ENCODING)
  k = (int(enc["meta"]["dim"]) - robot_dims(saved["model"])) // 3
  if saved["model"] not in POINT_MODELS:
    raise KpnerfError(f"{dyn} models {saved['model']} representations, which have no keypoints")
  keep = np.arange(k) if keypoints is None else np.asarray(keypoints, int)
  starts = window_starts(enc, split, horizon)
  if len(starts) == 0:
    raise KpnerfError(f"{dyn}: the {split} split has no windows of {horizon} steps")
  starts = starts[np.linspace(0, len(starts) - 1, min(max_windows, len(starts))).astype(int)]
  z0, actions, targets = gather_windows(
    jnp.asarray(enc["z"]), jnp.asarray(enc["action"]), jnp.asarray(starts), horizon
  )
  pred = jax.jit(jax.vmap(lambda z, a: rollout(model, params, norm, z, a)))(z0, actions)
  as_kp = lambda x: np.asarray(x)[..., : 3 * k].reshape(*x.shape[:-1], k, 3)[..., keep, :]
  truth = as_kp(targets)
  dist = np.linalg.norm(as_kp(pred) - truth, axis=-1).mean(-1)  # (W, H)
  hold = np.linalg.norm(as_kp(z0)[:, None] - truth, axis=-1).mean(-1)
  moved = np.asarray(enc["moved"], bool) if "moved" in enc else None
  out = {
    "split": split,
    "horizon": horizon,
    "windows": int(len(starts)),
    "keypoints": [int(j) for j in keep],
    "dyn_step": int(saved["selected_step"]),
    "per_step_m": [float(x) for x in dist.mean(0)],
    "hold_per_step_m": [float(x) for x in hold.mean(0)],
  }
  if moved is not None:
    pushed = np.array([moved[s + 1 : s + 1 + horizon].any() for s in starts])
    if pushed.any():
      out.update(
        pushed_windows=int(pushed.sum()),
        pushed_per_step_m=[float(x) for x in dist[pushed].mean(0)],
        pushed_hold_per_step_m=[float(x) for x in hold[pushed].mean(0)],
      )
  return out


def check_dyn_matches(
  dyn_saved: dict[str, Any], enc: "Encoder", run: str | os.PathLike, env: str
) -> None:
  """A train-dyn model must have been trained on this run's representation: the same kind and
  size, the same task, and (when the run it recorded is still where it was) the same run at the
  same checkpoint step."""
  dim = enc.dim
  if dyn_saved["model"] != enc.kind:
    raise KpnerfError(
      f"the dynamics model was trained on {dyn_saved['model']} representations, not {enc.kind}"
    )
  if dyn_saved["dim"] != dim:
    raise KpnerfError(
      f"the dynamics model predicts {dyn_saved['dim']}-number representations but {run} gives {dim}"
    )
  if dyn_saved.get("env", env) != env:
    raise KpnerfError(f"the dynamics model was trained on the {dyn_saved['env']} task, not {env}")
  trained_on = pathlib.Path(dyn_saved.get("run", ""))
  here = pathlib.Path(run).resolve()
  if (trained_on / ckpt.CONFIG).exists() and trained_on != here:
    raise KpnerfError(
      f"the dynamics model was trained on the representation of {trained_on}, not {here}"
    )
  if dyn_saved.get("run_step", enc.step) != enc.step:
    raise KpnerfError(
      f"the dynamics model was trained on {trained_on.name} at step {dyn_saved['run_step']}, "
      f"but {run} is at step {enc.step}"
    )


def best_step(dyn: str | os.PathLike) -> int | None:
  """The step whose parameters DYN/best holds (what load_dyn gives under select="best_val")."""
  return ckpt.latest_step(dyn, BEST)


def load_dyn(dyn: str | os.PathLike, step: int | None = None):
  """(cfg, model, params, norm, saved config dict) of a train-dyn run folder.

  With no `step`, a run trained with select="best_val" gives the parameters of its lowest
  validation loss (DYN/best), others their last checkpoint. The dict adds `selected_step` and
  `selected_by`, for the results that use the model."""
  dyn = pathlib.Path(dyn)
  saved = ckpt.read_run_config(dyn, "train-dyn")
  cfg = ckpt.rebuild_config(DynConfig, saved, dyn)
  if not isinstance(saved.get("dim"), int) or not isinstance(saved.get("model"), str):
    raise KpnerfError(
      f"{dyn / ckpt.CONFIG} lacks the representation (dim, model) it was trained on"
    )
  model = build_dynamics(cfg, saved["dim"], robot_dims(saved["model"]))
  D, A = saved["dim"], saved.get("action_dim", 3)
  zero = Normaliser(*(jnp.zeros((n,)) for n in (D, D, A, A, D, D)))
  abstract = initial_state(model, cfg, make_optimizer(cfg), zero, A)
  if step is None and cfg.select == "best_val":
    got = ckpt.restore_best(dyn, {"params": abstract.params, "norm": abstract.norm}, BEST)
    if got is not None:
      tree, best = got
      return (
        cfg,
        model,
        tree["params"],
        tree["norm"],
        {**saved, "selected_step": best, "selected_by": "lowest validation loss"},
      )
  state, got = ckpt.restore_run(dyn, abstract, step)
  return (
    cfg,
    model,
    state.params,
    state.norm,
    {
      **saved,
      "selected_step": got,
      "selected_by": "last step" if step is None else "requested step",
    },
  )
