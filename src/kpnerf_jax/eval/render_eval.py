"""`kpnerf eval-render`: novel-view synthesis on held-out episodes, and keypoint binding.

For every frame of the split: encode the fixed-camera image, render the moving camera's full
image (a host loop over one jitted chunk function, so memory is bounded at any resolution), and
compare with the truth: PSNR, MSE and SSIM over the image, and MSE/PSNR over the pixels of the
moving bodies (hand, arm, blocks, door). Beside them, the floor that a render of the static
scene alone (everything that moves removed) already reaches. For keypoint models, how well each
keypoint follows the nearest moving body, and a linear probe from keypoints to body positions.
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from kpnerf_jax._mjx import mujoco
from kpnerf_jax._util import map_in_chunks, padded_chunks, provenance
from kpnerf_jax.config import TRACK_GATES, RenderConfig, from_dict
from kpnerf_jax.data import store
from kpnerf_jax.envs.base import make_env
from kpnerf_jax.envs.camera import Camera, project
from kpnerf_jax.data.rollout import make_frame_renderer
from kpnerf_jax.envs.raycast import GeomPoses, raycaster
from kpnerf_jax.eval import metrics
from kpnerf_jax.config import KEYPOINT_MODELS
from kpnerf_jax.models.scene import SceneModel, final
from kpnerf_jax.render.rays import make_rays, pixel_centres
from kpnerf_jax.errors import KpnerfError
from kpnerf_jax.train.dynamics import check_compatible
from kpnerf_jax.train.render import load_plate, load_run, robot_pixels


# The change-gated tracker's (metrics.track_changed) reach in pixels and change threshold, as
# eval-render scores it (tracked_binding) and `kpnerf encode --track` applies it.
TRACK = (2, 0.1)
# The sure gate (`metrics.unsure_where`, not in the paper): a keypoint whose heatmap spread exceeds
# SURE times its median over the run's training frames is unsure in that frame and held. Declared
# from `experiments/diagnostics/jumps.py` on three KP-NeRF runs (every jump of a block's keypoint came with
# its heatmap spread 5-6 fold), before any run it is scored on in `sure_binding` and
# `sure_tracked_binding`.
SURE = 3.0
# `kpnerf encode --track`'s gates are config.TRACK_GATES: the tracker alone, with SURE, or with
# SURE and the cover gate (a keypoint is also held in a frame where the robot covers the pixel its
# frame puts it at: where the hand hides a block, a per-frame encoder's guess lands on the hand;
# not in the paper).
SURE_GATES = ("sure", "cover")  # the gates that hold an unsure keypoint (SURE x its reference)


def geom_poses_from_qpos(env, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """World geom positions (N, G, 3) and rotations (N, G, 3, 3) by MuJoCo C kinematics."""
  m = env.mj_model
  d = mujoco.MjData(m)
  xpos, xmat = [], []
  for q in qpos:
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    xpos.append(d.geom_xpos.copy())
    xmat.append(d.geom_xmat.reshape(-1, 3, 3).copy())
  return np.asarray(xpos, np.float32), np.asarray(xmat, np.float32)


def encode_frames(
  model: SceneModel,
  params,
  images: np.ndarray,
  K,
  c2w,
  robot: np.ndarray,
  batch: int = 64,
  robot_mask: np.ndarray | None = None,
  plate: np.ndarray | None = None,
  heatmaps: bool = False,
) -> dict[str, np.ndarray]:
  """`SceneModel.encode` of uint8 images (N, S, S, 3) with the robot's fingertip positions
  (N, 3) of those frames (read by kpnerf_robot only) in fixed-size batches (the last one padded),
  all its outputs but the heatmaps (those too with `heatmaps`). A mask_robot model also takes the
  frames' robot pixels `robot_mask` (N, S, S) and its run's `plate` (`train.render.load_plate`)."""
  masked = model.cfg.mask_robot
  if masked and (robot_mask is None or plate is None):
    raise KpnerfError("a --mask-robot model encodes frames with their robot pixels and its plate")
  plate = jnp.asarray(plate, jnp.float32) if masked else None
  fn = jax.jit(
    jax.vmap(
      lambda p, im, r, m: model.apply(p, im, K, c2w, r, m, plate, method=SceneModel.encode),
      in_axes=(None, 0, 0, 0 if masked else None),
    )
  )

  def chunk(x):
    m = jnp.asarray(x[2]) if masked else None
    out = fn(params, jnp.asarray(x[0], jnp.float32) / 255.0, jnp.asarray(x[1]), m)
    return {k: v for k, v in out.items() if heatmaps or k != "heatmaps"}

  arrays = (images, np.asarray(robot, np.float32))
  if masked:
    arrays += (np.asarray(robot_mask, bool),)
  return map_in_chunks(chunk, len(images), batch, arrays)


def robot_inputs(model: SceneModel, plate, ds: store.Dataset, idx: np.ndarray) -> dict[str, Any]:
  """`encode_frames`'s robot_mask and plate for frames `idx` of `ds` (none unless mask_robot)."""
  if not model.cfg.mask_robot:
    return {}
  return {"robot_mask": robot_pixels(ds, idx, plate=plate), "plate": plate}


def encode_dataset_frames(
  model: SceneModel, params, ds: store.Dataset, idx: np.ndarray, K, c2w, plate=None, heatmaps=False
) -> dict[str, np.ndarray]:
  """`encode_frames` of the fixed-camera frames `idx` of `ds`, with their fingertip positions
  (and, for a mask_robot model with its run's `plate`, their robot pixels)."""
  return encode_frames(
    model,
    params,
    ds["fixed_rgb"][idx],
    K,
    c2w,
    ds["hand_pos"][idx],
    **robot_inputs(model, plate, ds, idx),
    heatmaps=heatmaps,
  )


@dataclasses.dataclass(frozen=True)
class RunFrames:
  """A trained run and every fixed-camera frame of a dataset encoded by it (`encode_run_frames`)."""

  ds: store.Dataset  # the frames' dataset
  train_ds: store.Dataset  # the run's training data
  cfg: RenderConfig
  model: SceneModel
  params: Any
  step: int
  plate: np.ndarray | None  # a mask_robot run's plate
  K: jax.Array
  c2w: jax.Array
  enc: dict[str, np.ndarray]  # `encode_dataset_frames` of every frame of ds


def encode_run_frames(run: Any, train_data: Any, data: Any, heatmaps: bool = False) -> RunFrames:
  """Run `run` (rebuilt against its training data `train_data`) encoding every fixed-camera frame
  of dataset `data` (another dataset of the task: same task, image size and fixed camera)."""
  ds, tds = store.load(data), store.load(train_data)
  check_compatible(run, ds)
  cfg, model, params, step = load_run(run, tds)
  plate = load_plate(run) if cfg.field.mask_robot else None
  K, c2w = (jnp.asarray(a) for a in ds.camera_matrices("fixed"))
  idx = np.arange(len(ds["episode"]))
  enc = encode_dataset_frames(model, params, ds, idx, K, c2w, plate, heatmaps=heatmaps)
  return RunFrames(ds, tds, cfg, model, params, int(step), plate, K, c2w, enc)


def run_spreads(run: Any, data: Any) -> tuple[np.ndarray, np.ndarray]:
  """The sure gate's inputs: the heatmap spread (N, k) of each keypoint of `run` on every fixed
  frame of dataset `data` (the run rebuilt against it), and its reference (k,), the median over
  the dataset's train frames."""
  ds = store.load(data)
  spread = encode_run_frames(run, data, data).enc["spread"]
  return spread, np.median(spread[ds.split("train")], axis=0)


def track_encoding(
  enc: dict[str, Any], data_dir: Any, gate: str = "change", factor: float = SURE
) -> dict[str, Any]:
  """`kpnerf encode --track`: an encoding (`train.dynamics.encode_dataset`) of a keypoint model
  with its learned keypoints passed through the change-gated tracker (`metrics.track_changed`,
  not in the paper) over each episode's frames of `data_dir` (the encoded dataset), the robot's
  known state at z's end left as it is; train-dyn then fits the keypoints a robot with memory of
  the last frames would see. `gate="sure"` adds the sure gate of `sure_tracked_binding`: a
  keypoint is also held where its heatmap's spread exceeds `factor` (SURE) times its median over
  the dataset's train frames (the run encodes the frames once more for the spreads). Adds `took`
  (N, k) (where a keypoint took its frame's position) and meta["tracked"]."""
  if gate not in TRACK_GATES:
    raise KpnerfError(f"--track is one of {', '.join(TRACK_GATES)}, got {gate!r}")
  model = enc["meta"]["model"]
  if model not in KEYPOINT_MODELS:
    raise KpnerfError(f"--track holds a keypoint model's keypoints; {model} has none")
  ds = store.load(data_dir)
  episode, step = np.asarray(enc["episode"]), np.asarray(enc["step"])
  same = episode[1:] == episode[:-1]
  if np.any(same & (step[1:] != step[:-1] + 1)):
    raise KpnerfError(f"{data_dir}: --track needs each episode's frames in step order")
  z, r = np.asarray(enc["z"]), int(enc["meta"]["robot_dims"])
  n = len(z)
  learned = z[:, : z.shape[1] - r].reshape(n, -1, 3)
  K, c2w = ds.camera_matrices("fixed")
  uv = project(learned, np.asarray(K), np.asarray(c2w), xp=np)[0]
  robot = robot_pixels(ds, np.arange(n))
  radius, threshold = TRACK
  about: dict[str, Any] = {"gate": gate}
  hold = None
  if gate in SURE_GATES:
    spread, reference = run_spreads(enc["meta"]["run"], data_dir)
    hold = metrics.unsure_where(spread, reference, factor)
    about.update(factor=factor, unsure=float(hold.mean()))
  if gate == "cover":
    covered = metrics.covered_where(uv, robot)
    hold = hold | covered
    about.update(covered=float(covered.mean()))
  tracked, took = metrics.track_changed(
    learned, uv, ds["fixed_rgb"][:], robot, episode, radius, threshold, hold=hold
  )
  z = z.copy()
  z[:, : z.shape[1] - r] = tracked.reshape(n, -1)
  held = float(1 - took.mean())
  about.update(radius=radius, threshold=threshold, held=held)
  meta = {**enc["meta"], "tracked": about}
  return {**enc, "z": z.astype(np.float32), "took": took, "meta": meta}


def make_chunk_renderer(model: SceneModel):
  lo, hi = jnp.asarray(model.cfg.box_lo), jnp.asarray(model.cfg.box_hi)

  @jax.jit
  def render_chunk(params, cond, uv, K, c2w):
    rays = make_rays(uv, K, c2w, lo, hi)
    return final(model.apply(params, cond, rays, None, method=SceneModel.render)).rgb

  return render_chunk


def render_image(render_chunk, params, cond, K, c2w, size: int, chunk: int) -> np.ndarray:
  """A full (size, size, 3) image by a host loop over fixed-size ray chunks."""
  uv = pixel_centres(size, size, np).astype(np.float32)
  out = np.empty((len(uv), 3), np.float32)
  for start, count, idx in padded_chunks(len(uv), chunk):
    rgb = render_chunk(params, cond, jnp.asarray(uv[idx]), K, c2w)
    out[start : start + count] = np.asarray(rgb)[:count]
  return out.reshape(size, size, 3)


def binding_summary(result: dict) -> dict:
  """The keypoint-binding figures of an `evaluate_render` result, flat, for results tables
  (experiments/levers.py, train_length.py); empty for a field without keypoints."""
  kb = result.get("keypoint_binding")
  if kb is None:
    return {}
  return {
    "bodies_followed": kb.get("bodies_followed"),
    "collapsed": kb.get("collapsed"),
    "best_corr_per_body": kb.get("best_corr_per_body"),
    "linear_probe_r2": result.get("linear_probe_r2"),
    "heatmap_spread": result.get("heatmap_spread"),
  }


def render_views(
  render_chunk, params, conds: np.ndarray, K, c2ws: np.ndarray, size: int, chunk: int
) -> np.ndarray:
  """Full images (N, size, size, 3) of N scenes' conditions `conds`, each seen by its camera
  `c2ws[i]` with intrinsics K (a host loop over `render_image`)."""
  return np.stack(
    [
      render_image(render_chunk, params, jnp.asarray(c), K, jnp.asarray(c2w), size, chunk)
      for c, c2w in zip(conds, c2ws)
    ]
  )


def static_floor(env, ds: store.Dataset, idx: np.ndarray) -> np.ndarray:
  """The moving-camera views (N, S, S, 3) in [0, 1] of frames `idx` with every moving body
  removed: the dataset writer's renderer with every moving geom hidden too, what a field that
  models only the static scene reaches."""
  S = ds.meta["image_size"]
  dynamic = np.nonzero(env.mj_model.geom_bodyid != 0)[0]
  geom_xpos, xmat = geom_poses_from_qpos(env, ds["qpos"][idx])
  render_cfg = from_dict(RenderConfig, ds.meta["config"]["render"])
  hidden = tuple(
    dict.fromkeys(render_cfg.hidden + tuple(env.mj_model.geom(int(g)).name for g in dynamic))
  )
  draw = make_frame_renderer(raycaster(env, dataclasses.replace(render_cfg, hidden=hidden)), S)
  c2w_m = np.asarray(ds["moving_c2w"][idx])
  fovy = np.float32(ds.meta["cameras"]["moving"]["fovy"])
  static = np.empty((len(idx), S, S, 3), np.float32)
  for start, count, sel in padded_chunks(len(idx), render_cfg.chunk):
    cams = Camera(
      pos=jnp.asarray(c2w_m[sel, :3, 3]),
      xmat=jnp.asarray(c2w_m[sel, :3, :3]),
      fovy=jnp.full((len(sel),), fovy),
    )
    rgb, _ = draw(GeomPoses(xpos=jnp.asarray(geom_xpos[sel]), xmat=jnp.asarray(xmat[sel])), cams)
    static[start : start + count] = np.asarray(rgb)[:count] / 255.0
  return static


def image_scores(
  preds: np.ndarray, truth: np.ndarray, static: np.ndarray, obj_mask: np.ndarray
) -> dict[str, float]:
  """PSNR, MSE, SSIM of predictions against the truth (N, S, S, 3), the same on the pixels of
  moving bodies `obj_mask` (N, S, S), and the static floor's. Object-pixel errors pool the squared
  error over every masked pixel of the split, so frames that show no moving body do not count as
  perfect."""
  err = np.asarray(metrics.mse(jnp.asarray(preds), jnp.asarray(truth)))
  floor = np.asarray(metrics.mse(jnp.asarray(static), jnp.asarray(truth)))
  n_obj = max(int(obj_mask.sum()), 1)
  obj_err = float(np.sum(np.mean((preds - truth) ** 2, -1) * obj_mask) / n_obj)
  floor_obj = float(np.sum(np.mean((static - truth) ** 2, -1) * obj_mask) / n_obj)
  return {
    "psnr": float(np.mean(metrics.psnr(err))),
    "mse": float(np.mean(err)),
    "ssim": float(np.mean(np.asarray(metrics.ssim(jnp.asarray(preds), jnp.asarray(truth))))),
    "object_mse": obj_err,
    "object_psnr": float(metrics.psnr(obj_err)),
    "object_pixel_fraction": float(obj_mask.mean()),
    "frames_with_objects": int(obj_mask.any(axis=(1, 2)).sum()),
    "static_floor_psnr": float(np.mean(metrics.psnr(floor))),
    "static_floor_mse": float(np.mean(floor)),
    "static_floor_object_mse": floor_obj,
    "static_floor_object_psnr": float(metrics.psnr(floor_obj)),
  }


def binding_scores(
  env,
  model: SceneModel,
  params,
  ds: store.Dataset,
  idx: np.ndarray,
  enc: dict,
  K,
  c2w,
  max_train: int = 2000,
  plate: np.ndarray | None = None,
  probe_ds: store.Dataset | None = None,
) -> dict[str, Any]:
  """How the learned keypoints `enc['keypoints']` of frames `idx` follow the task's moving bodies
  (`metrics.keypoint_binding`: per keypoint, the body whose displacements it follows best), each
  heatmap's spread, and a ridge probe's R^2 from the learned keypoints to each body's position,
  fitted on up to `max_train` train frames; `held_binding`: the binding of the keypoints held
  where the robot covers their pixel (`metrics.hold_covered`; for the objects: a keypoint on the
  robot is held wherever it sits); `tracked_binding`: the binding, and the probe's R^2 on them
  (the probe fitted as before), of the keypoints moved only where the image changes near them
  (`metrics.track_changed`); `sure_binding` and `sure_tracked_binding`: the same of the keypoints
  held where their heatmap's spread exceeds SURE times its median over the train frames, without
  and with the tracker. A robot model's known points are not among them: what the
  learned keypoints hold is measured. `plate`: a mask_robot run's. `probe_ds`: the dataset whose
  train frames fit the probe (default `ds`; the run's training data when `idx` are frames of
  another dataset, so the probe is tested on frames it was not fitted on)."""
  names, gid = list(env.tracked), env.tracked_geoms
  bodies = geom_poses_from_qpos(env, ds["qpos"][idx])[0][:, gid]
  spread = enc["spread"].mean(axis=0)  # 0 for a delta, 0.408 uniform: mass split over places
  pds = ds if probe_ds is None else probe_ds
  train_idx = pds.split("train")
  train_idx = train_idx[
    np.linspace(0, len(train_idx) - 1, min(max_train, len(train_idx))).round().astype(int)
  ]
  enc_train = encode_dataset_frames(model, params, pds, train_idx, K, c2w, plate)
  geo_train = geom_poses_from_qpos(env, pds["qpos"][train_idx])[0]
  flat = lambda a: a.reshape(len(a), -1)
  robot = robot_pixels(ds, idx)
  # runs of consecutive frames of one episode, for the hold (a subsample breaks them)
  runs = np.cumsum(np.r_[True, (np.diff(idx) != 1) | (np.diff(ds["episode"][idx]) != 0)])
  held, covered = metrics.hold_covered(enc["keypoints"], enc["uv"], robot, runs)
  images = np.asarray(ds["fixed_rgb"][idx])
  tracked, took = metrics.track_changed(enc["keypoints"], enc["uv"], images, robot, runs, *TRACK)
  reference = np.median(np.asarray(enc_train["spread"]), axis=0)  # (k,) over the train frames
  unsure = metrics.unsure_where(enc["spread"], reference, SURE)
  sure = metrics.hold_where(enc["keypoints"], unsure, runs)
  sure_tracked, sure_took = metrics.track_changed(
    enc["keypoints"], enc["uv"], images, robot, runs, *TRACK, hold=unsure
  )
  covered_now = metrics.covered_where(enc["uv"], robot)
  cover_tracked, cover_took = metrics.track_changed(
    enc["keypoints"], enc["uv"], images, robot, runs, *TRACK, hold=unsure | covered_now
  )

  def probe(kp):  # R^2 per body of the probe fitted on the train frames' keypoints, on kp
    return {
      n: metrics.linear_probe_r2(
        flat(enc_train["keypoints"]), geo_train[:, g], flat(kp), bodies[:, b]
      )
      for b, (n, g) in enumerate(zip(names, gid))
    }

  def summary(kp):  # best correlation per body over all steps and while it moves
    b = metrics.keypoint_binding(kp, bodies, runs, names)
    moving = {n: w["best_corr"] for n, w in b["while_moving"].items()}
    return {"best_corr_per_body": b["best_corr_per_body"], "while_moving": moving}

  return {
    "keypoint_binding": metrics.keypoint_binding(
      enc["keypoints"],
      bodies,
      ds["episode"][idx],
      names,
      occluded=metrics.robot_borders(np.asarray(ds["fixed_seg"][idx]), np.asarray(gid), robot),
    ),
    # the same keypoints held where the robot covers their pixel (metrics.hold_covered)
    "held_binding": {**summary(held), "covered_fraction": float(covered.mean())},
    # the keypoints moved only where the image changed near them (metrics.track_changed)
    "tracked_binding": {
      **summary(tracked),
      "held_fraction": float(1.0 - took.mean()),
      "linear_probe_r2": probe(tracked),
    },
    # the keypoints held where their heatmap is spread (metrics.unsure_where at SURE), and that
    # gate inside the tracker: a keypoint moves where the image changed near it and it is sure
    "sure_binding": {
      **summary(sure),
      "unsure_fraction": float(unsure.mean()),
      "factor": SURE,
      "linear_probe_r2": probe(sure),
    },
    "sure_tracked_binding": {
      **summary(sure_tracked),
      "held_fraction": float(1.0 - sure_took.mean()),
      "factor": SURE,
      "linear_probe_r2": probe(sure_tracked),
    },
    # ...and the cover gate too: also held where the robot covers the keypoint's frame pixel
    "cover_tracked_binding": {
      **summary(cover_tracked),
      "held_fraction": float(1.0 - cover_took.mean()),
      "covered_fraction": float(covered_now.mean()),
      "factor": SURE,
      "linear_probe_r2": probe(cover_tracked),
    },
    "heatmap_spread": {"per_keypoint": [float(x) for x in spread], "mean": float(spread.mean())},
    "linear_probe_r2": probe(enc["keypoints"]),
  }


def evaluate_render(
  run: str | pathlib.Path,
  data_dir: str | pathlib.Path,
  split: str = "test",
  max_frames: int | None = None,
  grid: str | pathlib.Path | None = None,
  progress: bool = True,
  events: bool = True,
) -> dict[str, Any]:
  """Novel-view synthesis of a train-render run on a split of a multi-view dataset: the image
  scores of `image_scores`, and for keypoint models `binding_scores`; `grid` draws six frames
  (fixed input, truth, render, keypoints). With `events`, the scores (`eval_<split>/psnr`, ...)
  and the grid go to the run's TensorBoard events at its checkpoint step (`write_events`)."""
  ds = store.load(data_dir)
  if "moving_rgb" not in ds.arrays:
    raise KpnerfError(f"{ds.path} is a single-view dataset; eval-render needs --views multi")
  if max_frames is not None and max_frames < 1:
    raise KpnerfError(f"--max-frames must be positive, got {max_frames}")
  cfg, model, params, step = load_run(run, ds)
  idx = ds.split(split)
  if max_frames:
    idx = idx[np.linspace(0, len(idx) - 1, min(max_frames, len(idx))).round().astype(int)]
  if idx.size == 0:
    raise KpnerfError(f"split {split!r} of {ds.path} is empty")
  task = ds.meta["config"]["env"]
  env = make_env(task)
  S = ds.meta["image_size"]
  K_f, c2w_f = (jnp.asarray(a) for a in ds.camera_matrices("fixed"))
  K_m = jnp.asarray(np.asarray(ds.meta["cameras"]["moving"]["K"], np.float32))
  c2w_m = np.asarray(ds["moving_c2w"][idx])

  plate = load_plate(run) if cfg.field.mask_robot else None
  enc = encode_dataset_frames(model, params, ds, idx, K_f, c2w_f, plate)
  t0 = time.perf_counter()
  preds = render_views(
    make_chunk_renderer(model), params, enc["cond"], K_m, c2w_m, S, cfg.eval_chunk
  )
  render_s = time.perf_counter() - t0
  truth = ds["moving_rgb"][idx].astype(np.float32) / 255.0
  obj_mask = np.isin(ds["moving_seg"][idx], np.nonzero(env.mj_model.geom_bodyid != 0)[0])
  result: dict[str, Any] = {
    "provenance": provenance(),
    "run": str(run),
    "data": str(data_dir),
    "split": split,
    "step": step,
    "model": cfg.field.model,
    "task": task,
    "frames": int(idx.size),
    "image_size": S,
    **image_scores(preds, truth, static_floor(env, ds, idx), obj_mask),
    "render_seconds": render_s,
    "rays_per_s": idx.size * S * S / max(render_s, 1e-9),
  }
  if cfg.field.model in KEYPOINT_MODELS:
    result.update(binding_scores(env, model, params, ds, idx, enc, K_f, c2w_f, plate=plate))
  if grid:
    from kpnerf_jax.eval.figures import render_grid

    pick = np.linspace(0, len(idx) - 1, min(6, len(idx))).round().astype(int)
    kp_uv_moving = None
    kp_uv_fixed = enc.get("uv")
    if "keypoints" in enc:
      kp_uv_moving = np.stack(
        [
          np.asarray(project(jnp.asarray(enc["keypoints"][i]), K_m, jnp.asarray(c2w_m[i]))[0])
          for i in range(len(idx))
        ]
      )
    render_grid(
      ds["fixed_rgb"][idx][pick],
      truth[pick],
      preds[pick],
      None if kp_uv_fixed is None else kp_uv_fixed[pick],
      None if kp_uv_moving is None else kp_uv_moving[pick],
      title=f"{task} {cfg.field.model} step {step}: PSNR {result['psnr']:.2f} dB "
      f"(static floor {result['static_floor_psnr']:.2f})",
      out=grid,
    )
    result["grid"] = str(grid)
  if events:
    write_events(run, result)
  return result


# An eval-render result's bookkeeping, left out of its TensorBoard scalars.
_NOT_SCORES = ("step", "frames", "image_size", "render_seconds", "rays_per_s")


def write_events(run: str | pathlib.Path, result: dict[str, Any]) -> pathlib.Path | None:
  """An `evaluate_render` result as TensorBoard events of the run (RUN/tb/), at the step it
  evaluated: its image scores (`eval_<split>/psnr`, `/ssim`, `/object_psnr`, ...), for keypoint
  models the figures of `binding_summary` (`eval_<split>/binding/collapsed`,
  `/binding/best_corr_per_body/<body>`, `/binding/linear_probe_r2/<body>`, ...: the figures of
  the results tables, not every count of the JSON), and its grid picture as the image
  `eval_<split>/grid`. Returns the event file (None where events are off: `tb.open_events`)."""
  from kpnerf_jax.train import tb

  prefix = f"eval_{result['split']}/"
  top = {k: v for k, v in result.items() if k not in _NOT_SCORES and not isinstance(v, dict)}
  scalars = {
    **tb.numbers_of(top, prefix),
    **tb.numbers_of(binding_summary(result), prefix + "binding/"),
  }
  images = {f"{prefix}grid": result["grid"]} if result.get("grid") else {}
  return tb.write_summary(run, int(result["step"]), scalars, images)
