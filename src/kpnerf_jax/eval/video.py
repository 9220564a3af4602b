"""`kpnerf eval-video`: action-conditioned video prediction (paper Section III-B, Figs. 4-5).

From the first frame of each held-out episode: encode it, roll F_dyn forward with the recorded
actions for `horizon` steps (one jitted vmap over episodes of a `lax.scan`), render every
predicted z from the fixed camera and from that step's moving camera, and compare with the true
frames. Two references are rendered beside the prediction, so a curve can be read:
  - `encoded`: each true frame encoded and rendered (the render model's own error, the ceiling
    a perfect dynamics model reaches);
  - `hold`: the first frame's z held for every step (what predicting no motion scores).
"""

from __future__ import annotations

import pathlib
import sys
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from kpnerf_jax._util import provenance
from kpnerf_jax.data import store
from kpnerf_jax.errors import KpnerfError
from kpnerf_jax.eval import metrics
from kpnerf_jax.eval.render_eval import make_chunk_renderer, render_image
from kpnerf_jax.models.dynamics import rollout
from kpnerf_jax.config import KEYPOINT_MODELS
from kpnerf_jax.train.dynamics import (
  check_dyn_matches,
  condition,
  encode_dataset_images,
  load_dyn,
  load_encoder,
)


def predict(enc, dmodel, dparams, norm, ds: store.Dataset, frames: np.ndarray):
  """(z_true, z_pred), each (E, H + 1, D): every frame of the windows `frames` (E, H + 1) encoded,
  and F_dyn rolled from each window's first z with the recorded actions (one jitted vmap of a
  `lax.scan`), the first step being the encoded one."""
  E, H1 = frames.shape
  flat = frames.reshape(-1)
  z_true = encode_dataset_images(enc, ds, flat).reshape(E, H1, -1)
  actions = jnp.asarray(ds["action"][frames[:, :-1]])
  roll = jax.jit(jax.vmap(lambda z0, a: rollout(dmodel, dparams, norm, z0, a)))
  z_pred = np.concatenate(
    [z_true[:, :1], np.asarray(roll(jnp.asarray(z_true[:, 0]), actions))], axis=1
  )
  return z_true, z_pred


KINDS = ("pred", "encoded", "hold")  # the prediction and its two references (module docstring)


def frame_errors(enc, ds: store.Dataset, frames: np.ndarray, z_true, z_pred, progress: bool):
  """The mean squared error of every rendered frame against the truth, per kind (KINDS) and view
  ("fixed", "moving"): {(kind, view): (E, H + 1)}; and the first episode's (truth, prediction)
  images per (view, step), for the strip. A host loop over full renders (`render_image`)."""
  model, params, cfg = enc.scene, enc.params, enc.cfg
  E, H1 = frames.shape
  S = ds.meta["image_size"]
  K_f, c2w_f = (jnp.asarray(a) for a in ds.camera_matrices("fixed"))
  K_m = jnp.asarray(np.asarray(ds.meta["cameras"]["moving"]["K"], np.float32))
  render_chunk = make_chunk_renderer(model)
  cond = jax.jit(lambda z: condition(model, z))
  draw = lambda z, K, c2w: render_image(
    render_chunk, params, cond(jnp.asarray(z)), K, c2w, S, cfg.eval_chunk
  )
  views = {
    "fixed": lambda e, h: c2w_f,
    "moving": lambda e, h: jnp.asarray(ds["moving_c2w"][frames[e, h]]),
  }
  Ks = {"fixed": K_f, "moving": K_m}
  truth_key = {"fixed": "fixed_rgb", "moving": "moving_rgb"}
  err = {(kind, v): np.zeros((E, H1)) for kind in KINDS for v in views}
  keep = {}
  bar = tqdm(
    total=E * H1 * 2,
    desc=f"eval-video {cfg.field.model}",
    unit="step",
    disable=not progress,
    file=sys.stderr,
    dynamic_ncols=True,
  )
  for e in range(E):
    held = {}
    for h in range(H1):
      for v in views:
        truth = ds[truth_key[v]][frames[e, h]].astype(np.float32) / 255.0
        c2w = views[v](e, h)
        pred = draw(z_pred[e, h], Ks[v], c2w)
        encoded = pred if h == 0 else draw(z_true[e, h], Ks[v], c2w)
        if v == "fixed":
          hold = held.setdefault(v, pred) if h == 0 else held[v]
        else:  # the held z seen from this step's moving camera
          hold = pred if h == 0 else draw(z_true[e, 0], Ks[v], c2w)
        for kind, img in (("pred", pred), ("encoded", encoded), ("hold", hold)):
          err[(kind, v)][e, h] = float(np.mean((img - truth) ** 2))
        if e == 0:
          keep[(v, h)] = (truth, pred)
        bar.update(1)
  bar.close()
  return err, keep


def psnr_curves(err: dict) -> dict[str, list[float]]:
  """Per-step PSNR of the episode-mean error: per kind and view, and per kind with both views
  pooled (`{kind}_psnr`)."""
  psnr = lambda e: [float(x) for x in np.asarray(metrics.psnr(jnp.asarray(e)))]
  views = sorted({v for _, v in err})
  per_step = {f"{kind}_{v}_psnr": psnr(err[(kind, v)].mean(0)) for kind in KINDS for v in views}
  for kind in KINDS:
    per_step[f"{kind}_psnr"] = psnr(sum(err[(kind, v)] for v in views).mean(0) / len(views))
  return per_step


def evaluate_video(
  run: str | pathlib.Path,
  dyn: str | pathlib.Path,
  data_dir: str | pathlib.Path,
  horizon: int = 20,
  split: str = "test",
  max_episodes: int | None = None,
  strip: str | pathlib.Path | None = None,
  progress: bool = True,
  events: bool = True,
) -> dict[str, Any]:
  """Video prediction of a train-render run and its train-dyn model from the first frame of
  each episode of `split`: per-step PSNR of the prediction and its references (`psnr_curves`),
  the representation's error, and `strip`, a picture of the first episode. With `events`, the
  means, the strip and the per-step curves go to the train-dyn run's TensorBoard events
  (`write_events`)."""
  ds = store.load(data_dir)
  if "moving_rgb" not in ds.arrays:
    raise KpnerfError(f"{ds.path} is a single-view dataset; eval-video needs --views multi")
  T = int(ds.meta["config"]["steps"])
  if not 1 <= horizon <= T - 1:
    raise KpnerfError(
      f"--horizon must be in [1, {T - 1}] for episodes of {T} frames, got {horizon}"
    )
  if max_episodes is not None and max_episodes < 1:
    raise KpnerfError(f"--max-episodes must be positive, got {max_episodes}")
  enc = load_encoder(run, ds)
  if enc.scene is None:
    raise KpnerfError(
      f"{run} is a {enc.kind} run; eval-video renders, so it needs a train-render run"
    )
  dcfg, dmodel, dparams, norm, saved = load_dyn(dyn)
  check_dyn_matches(saved, enc, run, ds.meta["config"]["env"])
  episodes = np.asarray(ds.meta["splits"].get(split, []))
  if episodes.size == 0:
    raise KpnerfError(f"split {split!r} of {ds.path} has no episodes")
  if max_episodes:
    episodes = episodes[:max_episodes]
  first = np.array([np.nonzero((ds["episode"] == e) & (ds["step"] == 0))[0][0] for e in episodes])
  frames = first[:, None] + np.arange(horizon + 1)  # (E, H+1) frame indices

  z_true, z_pred = predict(enc, dmodel, dparams, norm, ds, frames)
  err, keep = frame_errors(enc, ds, frames, z_true, z_pred, progress)
  per_step = psnr_curves(err)
  zerr = np.linalg.norm(z_pred - z_true, axis=-1).mean(0)  # (H+1,)
  result: dict[str, Any] = {
    "provenance": provenance(),
    "run": str(run),
    "dyn": str(dyn),
    "dyn_step": int(saved["selected_step"]),
    "dyn_selected_by": saved["selected_by"],
    "data": str(data_dir),
    "split": split,
    "model": enc.kind,
    "task": ds.meta["config"]["env"],
    "render_step": enc.step,
    "horizon": horizon,
    "episodes": int(len(episodes)),
    "image_size": ds.meta["image_size"],
    "per_step": per_step,
    "representation_error": [float(x) for x in zerr],
    "mean_pred_psnr": float(np.mean(per_step["pred_psnr"][1:])),
    "mean_hold_psnr": float(np.mean(per_step["hold_psnr"][1:])),
    "mean_encoded_psnr": float(np.mean(per_step["encoded_psnr"][1:])),
  }
  if enc.kind in KEYPOINT_MODELS:  # the learned keypoints (not a robot model's known state)
    D = z_true.shape[-1] - enc.robot_dims
    gap = (z_pred - z_true)[..., :D].reshape(*z_pred.shape[:2], -1, 3)
    result["keypoint_error_cm"] = [
      100 * float(x) for x in np.linalg.norm(gap, axis=-1).mean((0, 2))
    ]
  if strip:
    from kpnerf_jax.eval.figures import video_strip

    cols = sorted(set(np.linspace(0, horizon, min(6, horizon + 1)).round().astype(int).tolist()))
    video_strip(
      keep,
      cols,
      title=f"{result['task']} {enc.kind}: truth above, prediction below "
      f"(episode {int(episodes[0])})",
      out=strip,
    )
    result["strip"] = str(strip)
  if events:
    write_events(dyn, result)
  return result


def write_events(dyn: str | pathlib.Path, result: dict[str, Any]) -> None:
  """An `evaluate_video` result as TensorBoard events of the train-dyn run: its mean PSNRs
  (`video_<split>/mean_pred_psnr`, ...) and strip (`video_<split>/strip`) in DYN/tb/ at the
  dyn step it evaluated, and its curves over the prediction step (`per_step`, the
  representation and keypoint errors) in DYN/tb/video_<split>/, a run whose x axis is the
  prediction step. Nothing where events are off (`tb.open_events`)."""
  from kpnerf_jax.train import tb

  prefix = f"video_{result['split']}/"
  means = {f"{prefix}{k}": v for k, v in result.items() if k.startswith("mean_")}
  images = {f"{prefix}strip": result["strip"]} if result.get("strip") else {}
  tb.write_summary(dyn, int(result["dyn_step"]), means, images)
  curves = {f"{prefix}{k}": v for k, v in result["per_step"].items()}
  for k in ("representation_error", "keypoint_error_cm"):
    if k in result:
      curves[f"{prefix}{k}"] = result[k]
  tb.write_curves(pathlib.Path(dyn) / tb.TB / f"video_{result['split']}", curves)
