"""Which training levers make KP-NeRF's keypoints follow the blocks? One model per setting.

Trains `kpnerf` once per lever setting on one multi-view dataset (same seed, same steps, the
other settings at the preset's values plus `--change-ray-fraction`), evaluates each on the test
split and reports PSNR, object-pixel PSNR and the keypoint-binding measure (which body each
keypoint follows, the best displacement correlation per body, the linear probe's R^2). NOTES.md,
"The paper's keypoints and the arm", has what each setting gave on the CPU.

  kpnerf data --env block --preset tiny --episodes 24 --steps 20 --out data/levers
  python experiments/levers.py --data data/levers \
      --out experiments/results/cpu/cpu_levers_encoder.json \
      --set baseline= --set field_softmax_temperature=0.25 --set encoder_lr=3e-3

A setting may combine overrides, trained together: `--set change_reference=dataset,field_num_keypoints=12`.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
import time
from typing import Any

from kpnerf_jax import config
from kpnerf_jax._util import (
  command_line,
  enable_compilation_cache,
  provenance,
  repo_relative,
  write_json,
)
from kpnerf_jax.errors import KpnerfError, end_process, exit_status


RESERVED = {
  "steps": "--steps",
  "change_ray_fraction": "--change-ray-fraction",
  "field_model": "kpnerf only",
}


def parse_setting(text: str) -> tuple[str, dict[str, Any]]:
  """'name=value' -> (label, {name: value}) with value of the config field's type (`field_*`
  names a FieldConfig field); 'baseline=' -> ('baseline', {}); 'a=1,b=2' -> one setting with
  both overrides (label 'a=1,b=2', its parts sorted, so 'b=2,a=1' is the same setting); a tuple
  field takes colon-separated values ('field_encoder_strides=1:2:1:1')."""
  if "," in text:
    parts = sorted(parse_setting(part) for part in text.split(","))
    names = [name for _, over in parts for name in over]
    if "baseline" in [label for label, _ in parts]:
      raise KpnerfError(f"--set {text}: baseline= combines with nothing")
    if len(set(names)) < len(names):
      raise KpnerfError(f"--set {text}: names a field twice")
    return ",".join(label for label, _ in parts), {
      k: v for _, over in parts for k, v in over.items()
    }
  name, sep, value = text.partition("=")
  if not sep or not name:
    raise KpnerfError(f"--set wants NAME=VALUE (or baseline=), got {text!r}")
  if name == "baseline":
    if value:
      raise KpnerfError(f"--set baseline= takes no value, got {value!r}")
    return "baseline", {}
  if name in RESERVED:
    raise KpnerfError(f"--set {name}: the same for every setting ({RESERVED[name]})")
  cls, key = (
    (config.FieldConfig, name[len("field_") :])
    if name.startswith("field_")
    else (config.RenderTrainConfig, name)
  )
  fields = {f.name: f for f in dataclasses.fields(cls)}
  if key not in fields:
    raise KpnerfError(f"--set {name}: {cls.__name__} has no field {key!r}")
  kind = type(getattr(cls(), key))
  try:
    if kind is bool:
      if value.lower() not in ("true", "false", "1", "0"):
        raise ValueError
      v: Any = value.lower() in ("true", "1")
    elif kind in (int, float):
      v = kind(value)
    elif kind is str:
      v = value
    elif (
      kind is tuple
    ):  # colon-separated, of the default's element type: field_encoder_features=32:64:64
      elem = type(getattr(cls(), key)[0])
      v = tuple(elem(x) for x in value.split(":"))
    else:
      raise KpnerfError(f"--set {name}: a {kind.__name__} field is not settable here")
  except ValueError:
    raise KpnerfError(f"--set {name}: {value!r} is not a {kind.__name__}") from None
  return f"{name}={value}", {name: v}


def summary(res: dict) -> dict:
  from kpnerf_jax.eval.render_eval import binding_summary

  return {k: res[k] for k in ("psnr", "object_psnr", "static_floor_psnr")} | binding_summary(res)


def _main(argv=None) -> None:
  from kpnerf_jax.eval.render_eval import evaluate_render
  from kpnerf_jax.train.render import train_render

  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--data", required=True, help="multi-view dataset folder")
  p.add_argument("--preset", default="tiny", help="train-render preset")
  p.add_argument("--steps", type=int, default=1500, help="training steps per setting")
  p.add_argument("--change-ray-fraction", type=float, default=0.5, help="for every setting alike")
  p.add_argument(
    "--set",
    dest="settings",
    action="append",
    required=True,
    help="NAME=VALUE[,NAME=VALUE...], render_config overrides (field_* for the field) "
    "trained as one setting, or baseline=",
  )
  p.add_argument("--runs", default="runs/levers", help="folder for the run folders")
  p.add_argument("--out", required=True, help="results JSON")
  args = p.parse_args(argv)
  settings = [parse_setting(s) for s in args.settings]
  labels = [label for label, _ in settings]
  if len(set(labels)) < len(labels):
    raise KpnerfError(
      f"--set repeats a setting: {', '.join(sorted({l for l in labels if labels.count(l) > 1}))}"
    )
  cfgs = {
    label: config.render_config(
      "kpnerf", args.preset, steps=args.steps, change_ray_fraction=args.change_ray_fraction, **over
    )
    for label, over in settings
  }  # all validated before any training
  results = {}
  for label, cfg in cfgs.items():
    run = pathlib.Path(args.runs) / label.replace("=", "_").replace(",", "+")
    t0 = time.time()
    train_render(cfg, args.data, run, resume=(run / "config.json").exists(), progress=False)
    res = evaluate_render(run, args.data, "test", progress=False)
    results[label] = summary(res) | {
      "seconds": round(time.time() - t0, 1),
      "override": dict(settings)[label],
    }
    print(
      f"{label}: PSNR {res['psnr']:.2f} dB, object {res['object_psnr']:.2f} dB, best correlation "
      f"{ {k: round(v, 2) for k, v in results[label]['best_corr_per_body'].items()} }, probe R^2 "
      f"{ {k: round(v, 2) for k, v in results[label]['linear_probe_r2'].items()} }",
      flush=True,
    )
    write_json(
      args.out,
      {
        "what": __doc__.split("\n")[0],
        "data": repo_relative(args.data),
        "preset": args.preset,
        "steps": args.steps,
        "change_ray_fraction": args.change_ray_fraction,
        "command": command_line("experiments/levers.py", argv or sys.argv[1:]),
        "provenance": provenance(),
        "results": results,
      },
    )


def main(argv=None) -> int:
  enable_compilation_cache()
  return exit_status("levers", _main, argv)


if __name__ == "__main__":
  end_process(main())
