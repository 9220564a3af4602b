"""Training length: how PSNR and keypoint binding grow along one long run per field.

Trains each model once for --steps (its learning-rate schedule spans the whole run) and
evaluates its checkpoints at the --eval-at steps on the test split: PSNR, object-pixel PSNR, the
static-scene floor, and for keypoint models which body each keypoint follows (best displacement
correlation per body, linear-probe R^2). The models advance together, at most --chunk steps at a
time, so when --budget-s stops the script every model has reached the same evaluation point.
The same command continues: run folders resume from their last checkpoint, evaluated points are
kept, and a changed setting is refused; a rerun may add models and later evaluation points.
It asks whether KP-NeRF's deficit at 2,000 steps is the training length, at equal steps (and
gives the training seconds for equal time).

  kpnerf data --env block --preset paper --out data/block_paper_multi      # or let the script
  python experiments/train_length.py --env block --preset paper --steps 16000 \\
      --eval-at 2000 4000 8000 16000 --bf16 --change-ray-fraction 0.5 --max-frames 100 \\
      --out experiments/results/levers/train_length_block.json
"""

from __future__ import annotations

import argparse
import json
import pathlib
import shutil
import sys
import time
from typing import Any

from kpnerf_jax import config, ensure_dataset, load_dataset
from kpnerf_jax._util import (
  command_line,
  enable_compilation_cache,
  provenance,
  repo_relative,
  write_json,
)
from kpnerf_jax.cli import add_render_options, render_overrides
from kpnerf_jax.errors import KpnerfError, end_process, exit_status
from kpnerf_jax.train import checkpoint as ckpt

SUMMARY = ("psnr", "object_psnr", "static_floor_psnr", "static_floor_object_psnr", "ssim", "frames")


def summary(res: dict[str, Any]) -> dict[str, Any]:
  from kpnerf_jax.eval.render_eval import binding_summary

  return {k: res[k] for k in SUMMARY} | binding_summary(res)


def check_points(eval_at: list[int], steps: int) -> list[int]:
  if not eval_at:
    raise KpnerfError("--eval-at needs at least one step")
  if any(b <= a for a, b in zip(eval_at, eval_at[1:])) or eval_at[0] < 1:
    raise KpnerfError(f"--eval-at must be positive and increasing, got {eval_at}")
  if eval_at[-1] > steps:
    raise KpnerfError(f"--eval-at {eval_at[-1]} is past --steps {steps}")
  return eval_at


def merge_settings(
  old: dict[str, Any], settings: dict[str, Any], out: pathlib.Path
) -> dict[str, Any]:
  """`old` results continued under `settings`: the same env, preset, data, steps and test frames,
  and the same config for every model already there; a rerun may add models and evaluation
  points (the stored eval_at becomes the union)."""
  have = old.get("settings", {})
  # Fields a results file's configs lack (saved before they existed) take their defaults.
  have["configs"] = {
    m: config.fill_defaults(config.RenderTrainConfig, c) for m, c in have.get("configs", {}).items()
  }
  differ = [k for k in settings if k not in ("eval_at", "configs") and have.get(k) != settings[k]]
  differ += [
    f"{m} config" for m, c in settings["configs"].items() if have["configs"].get(m, c) != c
  ]
  if differ or not isinstance(old.get("points"), dict):
    raise KpnerfError(
      f"{out} holds a run with other settings ({', '.join(differ) or 'no points'}); "
      "give another --out (or delete it)"
    )
  for m, pts in old["points"].items():
    done = max((int(s) for s in pts), default=0)
    early = [
      p for p in settings["eval_at"] if p < done and str(p) not in pts and m in settings["configs"]
    ]
    if early:
      raise KpnerfError(
        f"{out}: {m} is evaluated up to step {done}; a new evaluation point must come later "
        f"(got {', '.join(map(str, early))})"
      )
  have["eval_at"] = sorted(set(have.get("eval_at", [])) | set(settings["eval_at"]))
  have["configs"] |= settings["configs"]
  old["settings"] = have
  old.setdefault("train_s", {})
  old.setdefault("calls", [])
  for m in settings["configs"]:
    old["points"].setdefault(m, {})
    old["train_s"].setdefault(m, 0.0)
  return old


def plot(result: dict[str, Any], out: pathlib.Path) -> pathlib.Path:
  """PSNR and object PSNR against steps for every model; the probe R^2 per body for the
  keypoint models."""
  from kpnerf_jax.eval.figures import plt, save_figure

  points = result["points"]
  kp = [m for m, pts in points.items() if any("linear_probe_r2" in r for r in pts.values())]
  fig, axes = plt.subplots(1, 2 + len(kp), figsize=(5 * (2 + len(kp)), 3.6), squeeze=False)
  floors = {}
  for model, pts in points.items():
    steps = sorted(pts, key=int)
    x = [int(s) for s in steps]
    for ax, key in zip(axes[0, :2], ("psnr", "object_psnr")):
      ax.plot(x, [pts[s][key] for s in steps], "o-", label=model)
    if steps:
      floors = {
        "psnr": pts[steps[-1]]["static_floor_psnr"],
        "object_psnr": pts[steps[-1]]["static_floor_object_psnr"],
      }
  for ax, key, title in zip(
    axes[0, :2], ("psnr", "object_psnr"), ("test PSNR (dB)", "object-pixel PSNR (dB)")
  ):
    if key in floors:
      ax.axhline(floors[key], color="gray", ls=":", label="static floor")
    ax.set(xscale="log", xlabel="training step", title=title)
    ax.legend(fontsize=8)
  for ax, model in zip(axes[0, 2:], kp):
    pts = points[model]
    steps = [s for s in sorted(pts, key=int) if "linear_probe_r2" in pts[s]]
    for body in pts[steps[-1]]["linear_probe_r2"]:
      ax.plot(
        [int(s) for s in steps],
        [max(pts[s]["linear_probe_r2"][body], -0.1) for s in steps],
        "o-",
        label=body,
      )
    ax.set(
      xscale="log",
      xlabel="training step",
      ylim=(-0.12, 1.02),
      title=f"{model}: keypoint probe R^2 per body",
    )
    ax.legend(fontsize=8)
  fig.suptitle(
    f"{result['settings']['env']}: one {result['settings']['steps']:,}-step run per field", y=1.04
  )
  return save_figure(fig, out)


def _main(argv=None) -> None:
  from kpnerf_jax.eval.render_eval import evaluate_render
  from kpnerf_jax.train.render import train_render

  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--env", default="block", help="block or door")
  p.add_argument("--preset", default="tiny", help="data and train-render preset (tiny or paper)")
  p.add_argument(
    "--data", help="multi-view dataset (default data/<env>_<preset>_multi, made if missing)"
  )
  p.add_argument("--models", nargs="+", default=["kpnerf", "nerf"])
  p.add_argument(
    "--steps", type=int, required=True, help="length of each run (its schedule spans it)"
  )
  p.add_argument("--eval-at", type=int, nargs="+", required=True, help="steps at which to evaluate")
  p.add_argument("--chunk", type=int, default=1000, help="most steps between budget checks")
  add_render_options(p)
  p.add_argument("--max-frames", type=int, help="test frames per evaluation (evenly spaced)")
  p.add_argument("--runs", default="runs/train_length", help="folder for the run folders")
  p.add_argument("--out", required=True, help="results JSON (a PNG of the curves goes beside it)")
  p.add_argument(
    "--budget-s", type=float, help="start no new chunk or evaluation after this many seconds"
  )
  p.add_argument("--quiet", action="store_true", help="no progress bars")
  args = p.parse_args(argv)
  t0 = time.time()
  eval_at = check_points(args.eval_at, args.steps)
  if args.chunk < 1:
    raise KpnerfError(f"--chunk must be positive, got {args.chunk}")
  over = render_overrides(args, args.steps)
  cfgs = {
    m: config.shared_render_config(m, args.preset, over) for m in args.models
  }  # validated up front
  data = pathlib.Path(args.data or f"data/{args.env}_{args.preset}_multi")
  if (
    args.data is None or not data.exists()
  ):  # the preset's data; a folder named by --data is taken as it is
    ds = ensure_dataset(config.data_config(args.env, args.preset), data, progress=not args.quiet)
  else:
    ds = load_dataset(data)
  if ds.meta["config"]["env"] != args.env:
    raise KpnerfError(f"{data} holds the {ds.meta['config']['env']} task, not --env {args.env}")
  settings = {
    "env": args.env,
    "preset": args.preset,
    "data": repo_relative(data),
    "steps": args.steps,
    "eval_at": eval_at,
    "max_frames": args.max_frames,
    "configs": {m: config.to_dict(c) for m, c in cfgs.items()},
  }
  settings = json.loads(json.dumps(settings))  # as it reads back
  out = pathlib.Path(args.out)
  result: dict[str, Any] = {
    "what": __doc__.split("\n")[0],
    "settings": settings,
    "points": {m: {} for m in cfgs},
    "train_s": {m: 0.0 for m in cfgs},
    "calls": [],
  }
  if out.exists():
    result = merge_settings(ckpt.read_json(out, "train-length results"), settings, out)
  result["calls"].append(
    {
      "command": command_line("experiments/train_length.py", argv or sys.argv[1:]),
      "provenance": provenance(),
    }
  )
  runs = pathlib.Path(args.runs) / f"{args.env}_{args.preset}"

  def save() -> None:
    write_json(out, result)
    if any(result["points"].values()):
      plot(result, out.with_suffix(".png"))

  def spent(what: str) -> bool:
    if args.budget_s is not None and time.time() - t0 > args.budget_s:
      print(
        f"budget of {args.budget_s:.0f} s spent; stopping before {what} (rerun to continue)",
        flush=True,
      )
      return True
    return False

  for point in eval_at:
    for model, cfg in cfgs.items():
      if str(point) in result["points"][model]:
        continue
      run = runs / model
      while (done := ckpt.latest_step(run) or 0) < point:
        if spent(f"{model} steps {done}-{point}"):
          return save()
        t = time.time()
        train_render(
          cfg,
          data,
          run,
          resume=(run / ckpt.CONFIG).exists(),
          progress=not args.quiet,
          stop_after=min(args.chunk, point - done),
        )
        result["train_s"][model] = round(result["train_s"][model] + time.time() - t, 1)
        save()
      if done > point:
        raise KpnerfError(
          f"{run} is at step {done}, past the evaluation point {point}; delete it to start over"
        )
      if spent(f"evaluating {model} at step {point}"):
        return save()
      t = time.time()
      grid = run / f"eval_{point}.png"
      res = evaluate_render(
        run, data, "test", max_frames=args.max_frames, grid=grid, progress=not args.quiet
      )
      if res["step"] != point:
        raise KpnerfError(f"{run}: evaluated step {res['step']}, expected {point}")
      result["points"][model][str(point)] = summary(res) | {
        "train_s": result["train_s"][model],
        "eval_s": round(time.time() - t, 1),
      }
      shutil.copyfile(grid, out.with_name(f"{out.stem}_{model}_{point}.png"))
      row = result["points"][model][str(point)]
      probe = row.get("linear_probe_r2")
      print(
        f"{model} step {point}: PSNR {row['psnr']:.2f} dB, object {row['object_psnr']:.2f} dB"
        + (f", probe R^2 { {k: round(v, 2) for k, v in probe.items()} }" if probe else ""),
        flush=True,
      )
      save()
  save()


def main(argv=None) -> int:
  enable_compilation_cache()
  return exit_status("train_length", _main, argv)


if __name__ == "__main__":
  end_process(main())
