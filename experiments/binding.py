"""Do the keypoints follow the objects? KP-NeRF (the paper's) beside the robot-aware variant and
its binding levers, trained on both tasks with several seeds, scored by the binding measure.

Every variant trains on the same multi-view dataset of a task for the same steps and seed, and
is evaluated on the test split: PSNR, object-pixel PSNR, and, per moving body, the best learned
keypoint's displacement correlation and a linear probe's R^2 from the learned keypoints to that
body's position (`eval.render_eval.binding_scores`). A body counts as followed when its best
correlation is >= 0.8 and its probe R^2 >= 0.9 (the binding bar, REPORT.md). One JSON (every run, resumable:
finished runs are kept and skipped; a finished run scored before the occlusion hold or the
tracker existed is scored again from its run folder) and one markdown table beside it.

  kpnerf data --env block --preset tiny --episodes 24 --steps 20 --size 64 --out data/bind_block64
  kpnerf data --env door --preset tiny --episodes 24 --steps 20 --size 64 --out data/bind_door64
  python experiments/binding.py --data block=data/bind_block64 door=data/bind_door64 \\
      --seeds 0 1 --steps 6000 --out runs/binding/binding.json

`--variants` picks rows of VARIANTS (bound-block and bound-door: the recipes of kpnerf_jax.recipes);
`--set NAME=MODEL:FIELD=VALUE,...` adds one for a trial.
`--binding-only` scores the binding of runs as they stand (no training, no images evaluated: their
PSNR columns are blank), for runs that a GPU call's time limit stopped short of their steps.

`--binding-data TASK=FOLDER` scores the binding on every frame of another dataset of the task
(the same command with `--seed 1`): a test split of 2 episodes may hold no push of a block at
all, and then no keypoint can show that it moves with it. The probe is still fitted on the
training data's train frames; PSNR stays on the training data's test split.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time
from typing import Any

from kpnerf_jax import config, recipes
from kpnerf_jax._util import (
  command_line,
  enable_compilation_cache,
  provenance,
  repo_relative,
  write_json,
  write_text,
)
from kpnerf_jax.errors import KpnerfError, end_process, exit_status

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import levers  # noqa: E402


def parse_overrides(text: str) -> dict[str, Any]:
  """'a=1,b=x' -> render_config overrides typed by their config fields (levers.parse_setting,
  which also takes the fields that levers.py fixes for every setting)."""
  over = {}
  for part in text.split(","):
    name = part.partition("=")[0]
    reserved = levers.RESERVED.pop(name, None)
    try:
      over.update(levers.parse_setting(part)[1])
    finally:
      if reserved is not None:
        levers.RESERVED[name] = reserved
  return over


# The Table I training options (REPORT.md, Table I; NOTES.md, the CPU runs that found them).
LEVERS = {"change_ray_fraction": 0.5, "change_reference": "dataset", "keypoint_concentration": 0.1}
# Foreground coverage with the robot masked, and rest slowness over 4-frame windows.
COVER = {"field_mask_robot": True, "foreground_coverage": 1.0, "keypoint_concentration": 0.1}
REST = {"window": 4, "rest_slowness": 100.0}
# robot+chan+cover+rest@half+reach, which the later variants build on.
REACH = {**COVER, "field_mask_channel": True, **REST, "rest_start": 0.5, "rest_reach": 2}
# name: (model, render_config overrides, what it is). "paper" is the faithful row.
VARIANTS: dict[str, tuple[str, dict[str, Any], str]] = {
  "paper": ("kpnerf", {}, "KP-NeRF as in the paper (eq. 6), k = 6"),
  "robot": ("kpnerf_robot", {}, "KP-NeRF with the robot's 3 known points in the local encoding"),
  "robot+locality": (
    "kpnerf_robot",
    {"field_locality_radius": 0.1},
    "robot, each keypoint's encoding faded by a 10 cm Gaussian",
  ),
  "robot+temporal": (
    "kpnerf_robot",
    {"window": 4, "temporal_separation": 0.01},
    "robot, temporal separation over 4-frame windows (weight 0.01, sigma 2 cm)",
  ),
  "robot+multiview": (
    "kpnerf_robot",
    {"multiview_consistency": 0.1},
    "robot, moving-camera keypoints pulled onto the fixed camera's (weight 0.1)",
  ),
  "robot+levers": (
    "kpnerf_robot",
    LEVERS,
    "robot, with the earlier CPU levers: half the fixed rays where the frame differs from the "
    "dataset median, heatmap concentration 0.1",
  ),
  "robot+levers+sep": (
    "kpnerf_robot",
    {**LEVERS, "change_exclude_robot": True, "window": 4, "temporal_separation": 0.01},
    "robot+levers, change rays off the robot's pixels, and temporal separation over 4-frame "
    "windows with the robot's points among the trajectories (weight 0.01, sigma 2 cm)",
  ),
  "robot+levers+sep+slow": (
    "kpnerf_robot",
    {
      **LEVERS,
      "change_exclude_robot": True,
      "window": 4,
      "temporal_separation": 0.01,
      "temporal_slowness": 10.0,
    },
    "robot+levers+sep, and slowness: 10 x the learned keypoints' mean squared step (m^2)",
  ),
  "robot+mask": (
    "kpnerf_robot",
    {"field_mask_robot": True},
    "robot, the encoder seeing the fixed image with the robot's pixels from the robot-free plate",
  ),
  "robot+mask+levers": (
    "kpnerf_robot",
    {**LEVERS, "field_mask_robot": True},
    "robot+levers, the encoder seeing the fixed image with the robot's pixels from the plate",
  ),
  "robot+mask+levers+slow": (
    "kpnerf_robot",
    {**LEVERS, "field_mask_robot": True, "window": 4, "temporal_slowness": 1.0},
    "robot+mask+levers, and slowness: 1 x the learned keypoints' mean squared step (m^2) over "
    "4-frame windows",
  ),
  "robot+mask+cover": (
    "kpnerf_robot",
    COVER,
    "robot+mask, foreground coverage 1 (the nearest keypoint pulled onto each pixel off the "
    "plate) and heatmap concentration 0.1",
  ),
  "robot+mask+cover+slow": (
    "kpnerf_robot",
    {**COVER, "window": 4, "temporal_slowness": 10.0},
    "robot+mask+cover, and slowness: 10 x the learned keypoints' mean squared step (m^2) over "
    "4-frame windows (against the keypoints' jitter while nothing moves)",
  ),
  "robot+mask+cover+rest": (
    "kpnerf_robot",
    {**COVER, **REST},
    "robot+mask+cover, and rest slowness: 100 x the mean squared step (m^2) of the keypoints "
    "near which the image does not change (within 0.15 image widths, robot left out), over "
    "4-frame windows",
  ),
  "robot+mask+cover+rest@half": (
    "kpnerf_robot",
    {**COVER, **REST, "rest_start": 0.5},
    "robot+mask+cover+rest, the rest slowness acting from half way (the keypoints first find "
    "the blocks)",
  ),
  "robot+chan+cover+rest@half": (
    "kpnerf_robot",
    {**COVER, "field_mask_channel": True, **REST, "rest_start": 0.5},
    "robot+mask+cover+rest@half, and the robot mask as the encoder's fourth channel (a block "
    "under the hand is under its outline)",
  ),
  "robot+chan+cover+rest1000@half": (
    "kpnerf_robot",
    {**COVER, "field_mask_channel": True, **REST, "rest_slowness": 1000.0, "rest_start": 0.5},
    "robot+chan+cover+rest@half with rest slowness 1000",
  ),
  "robot+chan+cover+rest@half+reach": (
    "kpnerf_robot",
    REACH,
    "robot+chan+cover+rest@half, pixels within 2 px of the robot's not counted as changed (the "
    "steps where the hand covers a block rest too)",
  ),
  "robot+chan+cover+rest@half+reach+plane": (
    "kpnerf_robot",
    {**REACH, "field_keypoint_plane": True},
    "robot+chan+cover+rest@half+reach with planar keypoints: no depth head, each keypoint where "
    "its pixel's ray meets a horizontal plane at a learned height of its own",
  ),
  "robot+chan+cover+rest@half+reach+plane+k10": (
    "kpnerf_robot",
    {**REACH, "field_keypoint_plane": True, "field_num_keypoints": 10},
    "robot+chan+cover+rest@half+reach+plane with k = 10 learned keypoints (at k = 6 a keypoint "
    "or two park off the table, where no block ever is)",
  ),
  "robot+chan+cover+rest@half+reach+plane+k10+presence": (
    "kpnerf_robot",
    {
      **REACH,
      "field_keypoint_plane": True,
      "field_num_keypoints": 10,
      "foreground_presence": 1.0,
    },
    "robot+chan+cover+rest@half+reach+plane+k10 with foreground presence 1 (each keypoint pulled "
    "onto its nearest foreground pixel: none parks off the table)",
  ),
  "robot+chan+cover+rest@half+reach+plane+k10+conc1": (
    "kpnerf_robot",
    {
      **REACH,
      "field_keypoint_plane": True,
      "field_num_keypoints": 10,
      "keypoint_concentration": 1.0,
    },
    "robot+chan+cover+rest@half+reach+plane+k10 with heatmap concentration 1 (not 0.1): the "
    "heatmaps that spread where the hand covers a block made the jumps",
  ),
  "robot+chan+cover+rest@half+reach+plane+k8": (
    "kpnerf_robot",
    {**REACH, "field_keypoint_plane": True, "field_num_keypoints": 8},
    "robot+chan+cover+rest@half+reach+plane with k = 8 learned keypoints",
  ),
  "robot+chan+cover+rest@half+reach+plane+k12": (
    "kpnerf_robot",
    {**REACH, "field_keypoint_plane": True, "field_num_keypoints": 12},
    "robot+chan+cover+rest@half+reach+plane with k = 12 learned keypoints",
  ),
  "robot+plane+k10": (
    "kpnerf_robot",
    {"field_keypoint_plane": True, "field_num_keypoints": 10},
    "robot+plane with k = 10 learned keypoints",
  ),
  "robot+plane+conc": (
    "kpnerf_robot",
    {"field_keypoint_plane": True, "keypoint_concentration": 0.1},
    "robot+plane with heatmap concentration 0.1 (each keypoint's mass pulled to one place)",
  ),
  "robot+chan+rest@half+plane": (
    "kpnerf_robot",
    {
      "field_mask_robot": True,
      "keypoint_concentration": 0.1,
      "field_mask_channel": True,
      **REST,
      "rest_start": 0.5,
      "rest_reach": 2,
      "field_keypoint_plane": True,
    },
    "robot+chan+rest@half with planar keypoints and the rest reach of 2 px (no foreground "
    "coverage: on the door the plate's foreground holds the table where the panel stands)",
  ),
  "robot+plane": (
    "kpnerf_robot",
    {"field_keypoint_plane": True},
    "robot with planar keypoints (no other lever)",
  ),
  "robot+chan+cover+rest@half+reach+surface": (
    "kpnerf_robot",
    {
      **REACH,
      "keypoint_surface": 1.0,
    },
    "robot+chan+cover+rest@half+reach, each keypoint's depth pulled onto the field's rendered "
    "surface at its pixel (weight 1, m^2)",
  ),
  "robot+chan+cover+rest@half+reach+coords": (
    "kpnerf_robot",
    {
      **REACH,
      "field_depth_coords": True,
    },
    "robot+chan+cover+rest@half+reach, the depth head seeing each pixel's image coordinates "
    "(without them a block has one depth wherever it stands)",
  ),
  "robot+chan+cover+rest@half+reach+coords+surface": (
    "kpnerf_robot",
    {
      **REACH,
      "field_depth_coords": True,
      "keypoint_surface": 1.0,
    },
    "robot+chan+cover+rest@half+reach+coords, each keypoint's depth pulled onto the field's "
    "rendered surface at its pixel (weight 1, m^2): the rendering alone does not ask for depth",
  ),
  "robot+chan+cover+rest@half+reach+coords+surface10": (
    "kpnerf_robot",
    {
      **REACH,
      "field_depth_coords": True,
      "keypoint_surface": 10.0,
    },
    "robot+chan+cover+rest@half+reach+coords+surface with the surface weight 10",
  ),
  "robot+chan+rest@half": (
    "kpnerf_robot",
    {
      "field_mask_robot": True,
      "keypoint_concentration": 0.1,
      "field_mask_channel": True,
      **REST,
      "rest_start": 0.5,
    },
    "robot+chan+cover+rest@half without foreground coverage (on the door its foreground holds "
    "the table where the panel stands in the plate)",
  ),
  "robot+mask+levers+cover": (
    "kpnerf_robot",
    {**LEVERS, "field_mask_robot": True, "foreground_coverage": 1.0},
    "robot+mask+levers, and foreground coverage 1",
  ),
  "robot+all": (
    "kpnerf_robot",
    {
      **LEVERS,
      "field_locality_radius": 0.1,
      "window": 4,
      "temporal_separation": 0.01,
      "multiview_consistency": 0.1,
    },
    "robot, every lever above together",
  ),
}
# The named recipes (kpnerf_jax.recipes) as rows too, under their names but for "paper" (a row
# above), with their settings at every preset (the steps come from --steps).
VARIANTS.update(
  {
    n: (r.model, dict(r.overrides), r.description)
    for n, r in recipes.RECIPES.items()
    if n != "paper"
  }
)
FOLLOW_CORR, FOLLOW_R2 = 0.8, 0.9
# what binding_on gives (the binding on another dataset's frames)
BINDING_KEYS = (
  "keypoint_binding",
  "heatmap_spread",
  "linear_probe_r2",
  "held_binding",
  "tracked_binding",
  "sure_binding",
  "sure_tracked_binding",
  "cover_tracked_binding",
)
# what evaluate_render gives of the images (None in a --binding-only row)
IMAGE_KEYS = ("psnr", "object_psnr", "ssim", "static_floor_psnr")
OBJECTS = {"block": ("block_target", "block_other"), "door": ("door_panel", "door_handle")}
# the read-outs beside per frame that the bar is also read in: a row's KEY (binding_scores'
# KEY_binding) and objects_KEY, and the markdown's label
READ_OUTS = (
  ("tracked", "tracked"),
  ("sure", "sure"),
  ("sure_tracked", "sure+tracked"),
  ("cover_tracked", "cover+sure+tracked"),
)


def score(res: dict, task: str) -> dict[str, Any]:
  """The table's figures of an evaluate_render result."""
  corr = res["keypoint_binding"]["best_corr_per_body"]
  r2 = res["linear_probe_r2"]
  followed = {b: bool(corr[b] >= FOLLOW_CORR and r2[b] >= FOLLOW_R2) for b in corr}

  def meets(entry: dict) -> bool:  # every object of the task over the bar in this read-out
    return bool(entry) and all(
      entry["best_corr_per_body"][b] >= FOLLOW_CORR and entry["linear_probe_r2"][b] >= FOLLOW_R2
      for b in OBJECTS[task]
      if b in entry["best_corr_per_body"]
    )

  return {
    "psnr": res["psnr"],
    "object_psnr": res["object_psnr"],
    "ssim": res["ssim"],
    "static_floor_psnr": res["static_floor_psnr"],
    "best_corr_per_body": corr,
    "linear_probe_r2": r2,
    "followed": followed,
    "objects_followed": all(followed[b] for b in OBJECTS[task] if b in followed),
    **{f"objects_{k}": meets(res.get(f"{k}_binding")) for k, _ in READ_OUTS},
    "keypoints": res["keypoint_binding"]["keypoints"],
    "while_moving": res["keypoint_binding"].get("while_moving"),
    "unoccluded_rest": res["keypoint_binding"].get("unoccluded_rest"),
    "held": res.get("held_binding"),
    **{k: res.get(f"{k}_binding") for k, _ in READ_OUTS},
    "heatmap_spread": res["heatmap_spread"]["mean"],
  }


def binding_on(run: str | pathlib.Path, train_data: str, data: str) -> dict[str, Any]:
  """`binding_scores` of a run on every frame of dataset `data` (the probe fitted on `train_data`'s
  train frames): only the encoder runs, so hundreds of frames are cheap."""
  import numpy as np

  from kpnerf_jax.envs.base import make_env
  from kpnerf_jax.eval.render_eval import binding_scores, encode_run_frames

  r = encode_run_frames(run, train_data, data)
  idx = np.arange(len(r.ds["episode"]))
  env = make_env(r.ds.meta["config"]["env"])
  res = binding_scores(
    env, r.model, r.params, r.ds, idx, r.enc, r.K, r.c2w, plate=r.plate, probe_ds=r.train_ds
  )
  return {**res, "frames": int(len(idx)), "run_step": r.step}


def header(args, data: dict, variants: dict) -> dict[str, Any]:
  """The results JSON's fields beside `results` and `calls`."""
  return {
    "what": __doc__.split("\n")[0],
    "bar": {"corr": FOLLOW_CORR, "probe_r2": FOLLOW_R2},
    "data": {t: repo_relative(d) for t, d in data.items()},
    "steps": args.steps,
    "preset": args.preset,
    "bf16": args.bf16,
    "variants": {
      k: {"model": m, "overrides": o, "describe": d} for k, (m, o, d) in variants.items()
    },
  }


def same_config(saved: dict | None, cfg) -> bool:
  """Whether a saved config (fields added since it ran take their defaults) is `cfg`."""
  if not saved:
    return False
  saved = config.fill_defaults(config.RenderTrainConfig, saved)
  return saved == json.loads(json.dumps(config.to_dict(cfg)))


def with_binding(images: dict, b: dict) -> dict:
  """An evaluation's image figures with `binding_on`'s binding (BINDING_KEYS) and frame count."""
  return {**images, **{k: b[k] for k in BINDING_KEYS}, "binding_frames": b["frames"]}


def row(task, name, seed, run, cfg, variants, res, binding_data, **extra) -> dict[str, Any]:
  """One results row: what ran (`extra` after the run folder: train_s, or --binding-only's
  run_step, flag and last training PSNR), its config, and `score` of its evaluation `res`."""
  return {
    "task": task,
    "binding_data": binding_data,
    "binding_frames": res.get("binding_frames", res.get("frames")),
    "variant": name,
    "seed": seed,
    "run": str(run),
    **extra,
    "config": config.to_dict(cfg),
    "describe": variants[name][2],
    **score(res, task),
  }


def _db(x: float | None) -> str:
  return "-" if x is None else f"{x:.2f}"  # None: a --binding-only row, no images evaluated


def last_train_psnr(run: pathlib.Path) -> float | None:
  """The last train/psnr a run's metrics.jsonl logged (None without one)."""
  path = run / "metrics.jsonl"
  if not path.exists():
    return None
  rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
  psnr = [r["train/psnr"] for r in rows if "train/psnr" in r]
  return float(psnr[-1]) if psnr else None


def markdown(results: dict, variants: dict) -> str:
  lines = [
    "| task | variant | seed | PSNR | object PSNR | best corr (R^2; corr while it moves; corr "
    "without the resting steps the robot may hide it; corr of the keypoints held where the robot "
    "covers their pixel; corr/R^2 of the keypoints moved only where the image changes near them; "
    "corr/R^2 of the keypoints held where their heatmap is spread, without and with the tracker) "
    "per body | objects followed | " + " | ".join(label for _, label in READ_OUTS) + " |",
    "|---|---|---|---|---|---|---|" + "---|" * len(READ_OUTS),
  ]
  for key, r in sorted(
    results.items(),
    key=lambda kv: (
      kv[1]["task"],
      list(variants).index(kv[1]["variant"]) if kv[1]["variant"] in variants else 99,
      kv[1]["seed"],
    ),
  ):
    moving = r.get("while_moving") or {}  # absent from tables scored before it existed
    seen = r.get("unoccluded_rest") or {}
    held = (r.get("held") or {}).get("best_corr_per_body", {})
    outs = [(r.get(k) or {}, k, label) for k, label in READ_OUTS]  # absent from older tables
    bodies = ", ".join(
      f"{b} {r['best_corr_per_body'][b]:.2f} ({r['linear_probe_r2'][b]:.2f}"
      + (f"; {moving[b]['best_corr']:.2f} moving" if b in moving else "")
      + (f"; {seen[b]['best_corr']:.2f} unoccluded" if b in seen else "")
      + (f"; {held[b]:.2f} held" if b in held else "")
      + "".join(
        f"; {o['best_corr_per_body'][b]:.2f}/{o['linear_probe_r2'][b]:.2f} {label}"
        for o, _, label in outs
        if b in o.get("best_corr_per_body", {})
      )
      + ")"
      for b in r["best_corr_per_body"]
    )
    name = r["variant"] + (" (paper)" if r["variant"] == "paper" else "")
    flags = " | ".join(
      "-" if not o else "yes" if r.get(f"objects_{k}") else "no" for o, k, _ in outs
    )
    lines.append(
      f"| {r['task']} | {name} | {r['seed']} | {_db(r['psnr'])} | {_db(r['object_psnr'])} | "
      f"{bodies} | {'yes' if r['objects_followed'] else 'no'} | {flags} |"
    )
  return "\n".join(lines) + "\n"


def _main(argv=None) -> None:
  from kpnerf_jax.eval.render_eval import evaluate_render
  from kpnerf_jax.train.render import train_render

  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--data", nargs="+", required=True, help="TASK=DATASET multi-view folders")
  p.add_argument("--variants", nargs="+", default=list(VARIANTS), help="rows of VARIANTS")
  p.add_argument(
    "--set",
    dest="extra",
    action="append",
    default=[],
    help="NAME=MODEL:FIELD=VALUE[,FIELD=VALUE...]: one more variant",
  )
  p.add_argument(
    "--binding-data",
    nargs="+",
    default=[],
    help="TASK=DATASET: score the binding on every frame of this dataset (module docstring)",
  )
  p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
  p.add_argument("--steps", type=int, default=6000)
  p.add_argument("--max-frames", type=int, default=40, help="test frames evaluated per run")
  p.add_argument("--preset", default="tiny")
  p.add_argument(
    "--bf16",
    action="store_true",
    help="bfloat16 matmuls in every variant's field and encoder (kpnerf train-render --bf16)",
  )
  p.add_argument(
    "--binding-only",
    action="store_true",
    help="score the binding (--binding-data) of the runs under --runs as they stand: no training "
    "and no image evaluation (runs a GPU call's time limit stopped short)",
  )
  p.add_argument("--runs", default="runs/binding", help="folder for the run folders")
  p.add_argument("--out", required=True, help="results JSON (a .md table is written beside it)")
  args = p.parse_args(argv)
  data = {}
  for item in args.data:
    task, sep, path = item.partition("=")
    if not sep or task not in config.TASKS:
      raise KpnerfError(
        f"--data wants TASK=FOLDER with TASK in {', '.join(config.TASKS)}, got {item!r}"
      )
    data[task] = path
  binding_data = {}
  for item in args.binding_data:
    task, sep, path = item.partition("=")
    if not sep or task not in data:
      raise KpnerfError(f"--binding-data wants TASK=FOLDER with TASK of --data, got {item!r}")
    binding_data[task] = path
  variants = {k: VARIANTS[k] for k in args.variants if k in VARIANTS}
  unknown = [k for k in args.variants if k not in VARIANTS]
  if unknown:
    raise KpnerfError(f"unknown --variants {', '.join(unknown)}; choose from {', '.join(VARIANTS)}")
  for text in args.extra:
    name, sep, rest = text.partition("=")
    model, sep2, fields = rest.partition(":")
    if not sep or not sep2 or model not in config.MODELS:
      raise KpnerfError(f"--set wants NAME=MODEL:FIELD=VALUE,..., got {text!r}")
    over = parse_overrides(fields) if fields else {}
    variants[name] = (model, over, f"{model} {fields}")
  bf16 = {"field_bf16": True, "field_encoder_bf16": True} if args.bf16 else {}
  cfgs = {
    (task, seed, name): config.render_config(
      model, args.preset, steps=args.steps, seed=seed, **{**over, **bf16}
    )
    for task in data
    for seed in args.seeds
    for name, (model, over, _) in variants.items()
  }  # every config validated before any training
  out = pathlib.Path(args.out)
  doc = {}
  if out.exists():
    doc = json.loads(out.read_text())
  results = doc.get("results", {})
  if args.binding_only:
    missing = [t for t in data if t not in binding_data]
    if missing:
      raise KpnerfError(
        f"--binding-only scores --binding-data: none given for {', '.join(missing)}"
      )
    for task, seed, name in cfgs:
      run = pathlib.Path(args.runs) / task / f"{name}_seed{seed}"
      if not (run / "config.json").exists():
        raise KpnerfError(f"--binding-only: {run} is not a run folder (no config.json)")
  for (task, seed, name), cfg in cfgs.items():
    key = f"{task}/{name}/seed{seed}"
    done = results.get(key, {})
    if args.binding_only:
      if done and not done.get("binding_only"):
        print(f"{key}: finished and evaluated, kept", flush=True)
        continue
      run = pathlib.Path(args.runs) / task / f"{name}_seed{seed}"
      if not same_config(json.loads((run / "config.json").read_text())["config"], cfg):
        raise KpnerfError(f"--binding-only: {run} was trained with another configuration")
      b = binding_on(run, data[task], binding_data[task])
      res = with_binding(dict.fromkeys(IMAGE_KEYS), b)
      results[key] = row(
        task,
        name,
        seed,
        run,
        cfg,
        variants,
        res,
        binding_data[task],
        run_step=b["run_step"],
        binding_only=True,
        train_psnr=last_train_psnr(run),
      )
      print(f"{key}: binding of step {b['run_step']} scored", flush=True)
      head = header(args, data, variants)
      head["variants"] = {**doc.get("variants", {}), **head["variants"]}
      doc.update({**head, "results": results})
      write_json(out, doc)
      continue
    same = same_config(done.get("config"), cfg) and done.get("binding_data") == binding_data.get(
      task
    )
    folder = pathlib.Path(done.get("run", ""))
    if same and done.get("held") and not done.get("sure_tracked") and folder.is_dir():
      if task in binding_data:  # scored before the tracker or the sure gate: scored again
        b = binding_on(folder, data[task], binding_data[task])
        images = {k: done[k] for k in IMAGE_KEYS}
        results[key] = {**done, **score(with_binding(images, b), task)}
        print(f"{key}: scored again with the tracker and the sure gate", flush=True)
        doc["results"] = results
        write_json(out, doc)
        continue
    elif same and done.get("held") and not done.get("binding_only"):
      continue  # finished (a --binding-only row is not: it trains on and is evaluated)
    run = pathlib.Path(args.runs) / task / f"{name}_seed{seed}"
    if same and folder.is_dir():
      run = folder  # scored before the hold or the tracker existed: scored again, not trained
    t0 = time.time()
    train_render(cfg, data[task], run, resume=(run / "config.json").exists(), progress=False)
    train_s = done["train_s"] if same and "train_s" in done else time.time() - t0
    res = evaluate_render(
      run,
      data[task],
      "test",
      max_frames=args.max_frames,
      progress=False,
      grid=run / "eval_test.png",
    )
    if task in binding_data:  # the binding on the other dataset's frames, the images as before
      res = with_binding(res, binding_on(run, data[task], binding_data[task]))
    results[key] = row(
      task, name, seed, run, cfg, variants, res, binding_data.get(task), train_s=round(train_s, 1)
    )
    r = results[key]
    print(
      f"{key}: PSNR {r['psnr']:.2f} object {r['object_psnr']:.2f}; "
      + ", ".join(
        f"{b} {r['best_corr_per_body'][b]:.2f}/{r['linear_probe_r2'][b]:.2f}"
        for b in r["best_corr_per_body"]
      )
      + f"; objects followed: {r['objects_followed']} ({train_s:.0f} s)",
      flush=True,
    )
    calls = doc.get("calls", [])
    doc = {
      **header(args, data, variants),
      "max_frames": args.max_frames,
      "calls": calls,
      "results": results,
    }
    write_json(out, doc)
  doc.setdefault("calls", []).append(
    {
      "command": command_line("experiments/binding.py", list(argv or sys.argv[1:])),
      "provenance": provenance(),
    }
  )
  write_json(out, doc)
  write_text(out.with_suffix(".md"), markdown(results, {**VARIANTS, **variants}))


def main(argv=None) -> int:
  enable_compilation_cache()
  return exit_status("binding", _main, argv)


if __name__ == "__main__":
  end_process(main())
