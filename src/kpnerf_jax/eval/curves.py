"""`kpnerf plot RUN`: a PNG of a training run's curves, drawn from its metrics.jsonl (no
TensorBoard needed).

One panel per quantity: the train and validation values of one quantity share a panel (`loss`:
train/loss and val/loss; `recon_mse`: train/recon_mse and val/recon_mse), other quantities have
one each (psnr, grad_norm, kl, ...), the step rate last. Losses, errors and gradient norms are
drawn on a log axis when their values are positive and span a decade or more. Works for
train-render, train-dyn and train-vae runs alike: the panels are whatever keys the rows hold.
"""

from __future__ import annotations

import math
import os
import pathlib
from typing import Any

from kpnerf_jax.errors import KpnerfError
from kpnerf_jax.train import checkpoint as ckpt

CURVES = "curves.png"  # RUN/curves.png, the default picture
_LOG_WORDS = ("loss", "mse", "error", "kl", "grad_norm", "interlevel")
_PERF = "perf"


def series_of(rows: list[dict[str, Any]]) -> dict[str, tuple[list[int], list[float]]]:
  """{key: (steps, values)} of every numeric key of the metric rows, in step order; non-finite
  values (and bools, strings) left out. Pure."""
  out: dict[str, tuple[list[int], list[float]]] = {}
  for r in sorted(rows, key=lambda r: r["step"]):
    for k, v in r.items():
      if k in ("step", "partial") or isinstance(v, bool) or not isinstance(v, (int, float)):
        continue
      if not math.isfinite(v):
        continue
      steps, values = out.setdefault(k, ([], []))
      steps.append(int(r["step"]))
      values.append(float(v))
  return out


def panels_of(keys: list[str]) -> dict[str, list[str]]:
  """{panel title: keys drawn in it}, in drawing order. A key `<split>/<name>` (train/, val/, or
  any other prefix but perf/) goes to the panel `<name>`; the loss panel first, PSNR next, the
  others by name, and perf/ last, each perf/ key in a panel of its own except perf/steps_per_s
  where a derived rate (perf/rays_per_s = steps/s x rays per step) tells the same. Pure."""
  panels: dict[str, list[str]] = {}
  perf = sorted(k for k in keys if k.startswith(f"{_PERF}/"))
  if len(perf) > 1 and f"{_PERF}/steps_per_s" in perf:
    perf.remove(f"{_PERF}/steps_per_s")
  for k in sorted(k for k in keys if not k.startswith(f"{_PERF}/")):
    panels.setdefault(k.split("/", 1)[-1], []).append(k)
  first = [p for p in ("loss", "psnr") if p in panels]
  order = first + sorted(p for p in panels if p not in first)
  out = {p: sorted(panels[p], key=_split_order) for p in order}
  out.update({k: [k] for k in perf})
  return out


def _split_order(key: str) -> tuple[int, str]:
  split = key.split("/", 1)[0] if "/" in key else ""
  return ({"train": 0, "val": 1}.get(split, 2), key)


def log_scale(panel: str, values: list[float]) -> bool:
  """Whether a panel is drawn on a log axis: losses, errors and gradient norms whose values are
  all positive and span a factor of 10 or more (over less, a log axis shows next to nothing
  that a linear one does not). Pure."""
  if not any(w in panel for w in _LOG_WORDS) or not values or min(values) <= 0:
    return False
  return max(values) >= 10 * min(values)


def _title(run: pathlib.Path) -> str:
  """'<folder> (<kind> <model>)' from the run's config.json, the folder's name where it has
  none."""
  try:
    saved = ckpt.read_json(run / ckpt.CONFIG, "run folder")
  except KpnerfError:
    return run.name
  if not isinstance(saved, dict):
    return run.name
  cfg = saved.get("config") if isinstance(saved.get("config"), dict) else {}
  field = cfg.get("field") if isinstance(cfg.get("field"), dict) else {}
  model = field.get("model") or saved.get("model") or ""
  kind = saved.get("kind") or ""
  about = " ".join(str(x) for x in (kind, model) if x)
  return f"{run.name} ({about})" if about else run.name


def plot_run(run: str | os.PathLike, out: str | os.PathLike | None = None) -> pathlib.Path:
  """Draws a run folder's metrics.jsonl, one panel per quantity (module docstring), to the PNG
  `out` (default RUN/curves.png), written through a temporary file and a rename. Returns the
  path. A folder that is not there, holds no metrics.jsonl or has no row in it yet, or an `out`
  that is a folder or not a .png, is a KpnerfError."""
  run = pathlib.Path(run)
  if not run.is_dir():
    raise KpnerfError(f"{run} is not a folder")
  if not (run / ckpt.METRICS).is_file():
    raise KpnerfError(
      f"{run} holds no {ckpt.METRICS}: not a training run (train-render, train-dyn and "
      "train-vae write one)"
    )
  rows = ckpt.read_metrics(run)
  series = series_of(rows)
  if not series:
    raise KpnerfError(f"{run / ckpt.METRICS} has no metrics row yet: nothing to plot")
  out = run / CURVES if out is None else pathlib.Path(out)
  if out.is_dir():
    raise KpnerfError(f"{out} is a folder, not a file")
  if out.suffix.lower() != ".png":
    raise KpnerfError(f"{out}: the picture is a PNG, so its name must end in .png")

  from kpnerf_jax.eval.figures import plt, save_figure

  panels = panels_of(list(series))
  cols = min(4, len(panels))
  nrows = -(-len(panels) // cols)
  # Fixed margins, not tight_layout: laying out the tick labels is most of the drawing time.
  fig, axes = plt.subplots(nrows, cols, figsize=(3.4 * cols, 2.4 * nrows + 0.5), squeeze=False)
  fig.subplots_adjust(
    left=0.35 / cols,
    right=1 - 0.1 / cols,
    bottom=0.45 / (2.4 * nrows + 0.5),
    top=1 - 0.5 / (2.4 * nrows + 0.5),
    wspace=0.3,
    hspace=0.45,
  )
  for ax, (title, keys) in zip(axes.flat, panels.items()):
    for k in keys:
      steps, values = series[k]
      label = k.split("/", 1)[0] if len(keys) > 1 else None
      ax.plot(steps, values, marker="." if len(steps) < 30 else None, label=label)
    if log_scale(title, [v for k in keys for v in series[k][1]]):
      ax.set_yscale("log")
    ax.set_title(title if len(keys) > 1 or "/" not in keys[0] else keys[0], fontsize=9)
    ax.tick_params(which="both", labelsize=7)
    ax.grid(alpha=0.3)
    if len(keys) > 1:
      ax.legend(fontsize=7)
  for i, ax in enumerate(axes.flat):
    if i >= len(panels):
      ax.axis("off")
    elif i + cols >= len(panels):  # the lowest panel of its column
      ax.set_xlabel("step", fontsize=8)
  last = max(r["step"] for r in rows)
  fig.suptitle(f"{_title(run)}: {len(rows)} rows to step {last}", fontsize=10)
  return save_figure(fig, out, tight=False)
