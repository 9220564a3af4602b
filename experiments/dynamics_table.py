"""Which dynamics plan: train-dyn runs side by side, each with the eval-mpc JSON of its closed loop.

Per row: the dynamics' recipe (its config and the episodes it learned on), its lowest validation
loss and where (eq. 8, whitened), its drift in metres over 10 steps from the validation windows
against holding the first frame (`train.dynamics.rollout_error`, every keypoint and the windows in
which an object moved), and the success of its eval-mpc run (95% Wilson interval). One JSON and a
markdown table beside it.

  python experiments/dynamics_table.py --task block \\
      --row e400=runs/dyns/e400,runs/rows/e400.json --row e4k=runs/dyns/e4k,runs/rows/e4k.json \\
      --rename /tmp/cpu47/=runs/cpu47/ --machine "2-core CPU" --out experiments/results/closed_loop/dynamics_block.json
"""

from __future__ import annotations

import argparse
import json
import pathlib
from typing import Any

from kpnerf_jax._util import (
  provenance,
  renamed_prefixes,
  rewrite_prefixes,
  write_json,
  write_text,
)
from kpnerf_jax.errors import KpnerfError, end_process, exit_status

RECIPE_KEYS = ("width", "depth", "horizon", "batch", "steps", "episodes", "shift", "relative")


def table_row(label: str, dyn: str, mpc: str, horizon: int) -> dict[str, Any]:
  from kpnerf_jax.train import checkpoint as ckpt
  from kpnerf_jax.train.dynamics import ENCODING, load_encoding, rollout_error

  saved = json.loads((pathlib.Path(dyn) / ckpt.CONFIG).read_text())
  rows = ckpt.read_metrics(dyn)
  val = [r for r in rows if "val/loss" in r]
  best = min(val, key=lambda r: r["val/loss"])
  enc = load_encoding(pathlib.Path(dyn) / ENCODING)
  splits = enc["meta"]["splits"]
  res = json.loads(pathlib.Path(mpc).read_text())
  err = rollout_error(dyn, horizon=horizon)
  cfg = saved["config"]
  return {
    "label": label,
    "dyn": dyn,
    "mpc": mpc,
    "model": saved["model"],
    "recipe": {k: cfg.get(k) for k in RECIPE_KEYS},
    "train_episodes": len(splits["train"]),
    "tracked": (enc["meta"].get("tracked") or {}).get("gate"),
    "lowest_val_loss": best["val/loss"],
    "lowest_val_step": best["step"],
    "last_train_loss": rows[-1].get("train/loss"),
    "rollout_error": err,
    "method": res["method"],
    "protocol": res["protocol"],
    "trials": res["trials"],
    "steps": res["steps"],
    "success_rate": res["success_rate"],
    "success_ci95": res["success_ci95"],
    "final_error_mean": res["final_error_mean"],
    "initial_error_mean": res["initial_error_mean"],
  }


def markdown(table: dict[str, Any]) -> str:
  h = table["horizon"]
  lines = [
    f"# Dynamics side by side: {table['task']}",
    "",
    f"{table['machine']}; eval-mpc {table['protocol']} protocol; drift: mean distance of the "
    f"predicted keypoints from the encoded ones {h} steps ahead, from the validation windows "
    "(all / where an object moved), beside holding the first frame.",
    "",
    f"| row | recipe | train episodes | lowest val (step) | drift at {h} steps, cm (hold) | "
    "pushed windows, cm (hold) | success | 95% CI |",
    "|---|---|---|---|---|---|---|---|",
  ]
  for r in table["rows"]:
    c = r["recipe"]
    recipe = f"{c['depth']} x {c['width']}, H={c['horizon']}, {c['steps']:,} steps"
    extra = [
      n for n in ("episodes", "shift", "relative") if c.get(n) not in (None, 0, False, "all")
    ]
    recipe += "".join(f", {n}={c[n]}" if n != "relative" else ", relative" for n in extra)
    e = r["rollout_error"]
    pushed = (
      f"{100 * e['pushed_per_step_m'][-1]:.2f} ({100 * e['pushed_hold_per_step_m'][-1]:.2f})"
      if "pushed_per_step_m" in e
      else "-"
    )
    lines.append(
      f"| {r['label']} | {recipe} | {r['train_episodes']:,} | {r['lowest_val_loss']:.2f} "
      f"({r['lowest_val_step']:,}) | {100 * e['per_step_m'][-1]:.2f} "
      f"({100 * e['hold_per_step_m'][-1]:.2f}) | {pushed} | {r['success_rate']:.2f} "
      f"({round(r['success_rate'] * r['trials'])}/{r['trials']}) | "
      f"{r['success_ci95'][0]:.2f}-{r['success_ci95'][1]:.2f} |"
    )
  return "\n".join(lines) + "\n"


def run(args) -> int:
  rows = []
  for item in args.row:
    label, _, paths = item.partition("=")
    dyn, _, mpc = paths.partition(",")
    if not (label and dyn and mpc):
      raise KpnerfError(f"--row wants LABEL=DYN,MPC_JSON, got {item!r}")
    rows.append(table_row(label, dyn, mpc, args.horizon))
  protocols = {r["protocol"]["name"] for r in rows}
  table = {
    "what": __doc__.split("\n")[0],
    "task": args.task,
    "machine": args.machine,
    "horizon": args.horizon,
    "protocol": ", ".join(sorted(str(p) for p in protocols)),
    "rows": rows,
    "provenance": provenance(),
  }
  rename = dict(r.split("=", 1) for r in args.rename)
  table = json.loads(rewrite_prefixes(json.dumps(table), rename))
  if rename:
    table["paths_renamed"] = renamed_prefixes(rename)
  out = pathlib.Path(args.out)
  write_json(out, table)
  write_text(out.with_suffix(".md"), markdown(table))
  print(f"wrote {out} and {out.with_suffix('.md')}")
  return 0


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--task", required=True)
  p.add_argument("--row", action="append", required=True, help="LABEL=DYN_DIR,MPC_JSON")
  p.add_argument("--horizon", type=int, default=10)
  p.add_argument("--machine", default="2-core CPU")
  p.add_argument("--rename", nargs="*", default=[], help="OLD=NEW path prefixes to rewrite")
  p.add_argument("--out", required=True)
  return exit_status("dynamics_table", run, p.parse_args(argv))


if __name__ == "__main__":
  end_process(main())
