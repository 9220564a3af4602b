"""Pictures a person looks at: contact sheets, Figure-3 grids, Figure-4 curves and Figure-5 strips,
Figure-6 rollout GIFs and Figure-7 bars."""

from __future__ import annotations

import os
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from kpnerf_jax.data.store import Dataset  # noqa: E402
from kpnerf_jax.config import MPC_METHODS  # noqa: E402
from kpnerf_jax._util import atomic_path  # noqa: E402
from kpnerf_jax.errors import KpnerfError  # noqa: E402


def save_figure(fig, out: str | os.PathLike, tight: bool = True) -> pathlib.Path:
  """Saves `fig` as PNG through a temporary file, so a crash leaves no half-written picture;
  `tight` crops it to what is drawn (a second layout pass: slower for many tick labels)."""
  out = pathlib.Path(out)
  try:
    with atomic_path(out) as tmp:
      fig.savefig(tmp, dpi=110, bbox_inches="tight" if tight else None, format="png")
  finally:
    plt.close(fig)
  return out


def contact_sheet(
  ds: Dataset, out: str | os.PathLike, episodes: int = 2, columns: int = 8
) -> pathlib.Path:
  """Fixed (and moving) views across the first `episodes` test episodes, one row per view."""
  eps = (list(ds.meta["splits"]["test"]) + list(ds.meta["splits"]["train"]))[:episodes]
  if not eps:
    raise KpnerfError(f"{ds.path} has no episodes to show")
  views = ["fixed"] + (["moving"] if "moving_rgb" in ds.arrays else [])
  steps = ds.meta["counts"]["steps"]
  cols = np.unique(np.linspace(0, steps - 1, min(columns, steps)).round().astype(int))
  rows = [(e, v) for e in eps for v in views]
  fig, axes = plt.subplots(
    len(rows), len(cols), figsize=(1.5 * len(cols), 1.6 * len(rows)), squeeze=False
  )
  episode, step = np.asarray(ds["episode"]), np.asarray(ds["step"])
  moved = np.asarray(ds["moved"])
  for r, (e, view) in enumerate(rows):
    for c, t in enumerate(cols):
      i = int(np.nonzero((episode == e) & (step == t))[0][0])
      ax = axes[r, c]
      ax.imshow(ds[f"{view}_rgb"][i], interpolation="nearest")
      ax.set_xticks([])
      ax.set_yticks([])
      if r == 0 or view == "fixed":
        ax.set_title(f"t={t}" + (" *" if moved[i] else ""), fontsize=7)
      if c == 0:
        ax.set_ylabel(f"ep {e}\n{view}", fontsize=7)
  cfg = ds.meta["config"]
  fig.suptitle(
    f"{cfg['env']}: {ds.meta['counts']['frames']} frames, {cfg['size']}px; "
    f"objects move in {100 * ds.meta['stats']['moving_fraction']:.0f}% of frames "
    "(* = moved this step)",
    fontsize=8,
  )
  return save_figure(fig, out)


KP_COLOURS = plt.cm.tab10(np.arange(10))[:, :3]


def _overlay(ax, uv, size):
  if uv is None:
    return
  for j, (u, v) in enumerate(uv):
    if 0 <= u <= size and 0 <= v <= size:
      ax.scatter(
        [u - 0.5], [v - 0.5], s=18, color=KP_COLOURS[j % 10], edgecolors="white", linewidths=0.6
      )


def render_grid(
  fixed,
  truth,
  pred,
  kp_fixed=None,
  kp_moving=None,
  title: str = "",
  out: str | os.PathLike = "grid.png",
) -> pathlib.Path:
  """Figure-3-style grid: fixed input (with keypoints), moving-view truth, render (with the
  keypoints projected into the moving view); one column per frame."""
  n = len(truth)
  size = truth.shape[1]
  rows = [
    ("fixed input", fixed, kp_fixed),
    ("moving: truth", truth, None),
    ("moving: render", pred, kp_moving),
  ]
  fig, axes = plt.subplots(len(rows), n, figsize=(1.7 * n, 1.8 * len(rows)), squeeze=False)
  for r, (label, imgs, kps) in enumerate(rows):
    for c in range(n):
      ax = axes[r, c]
      ax.imshow(
        np.clip(imgs[c], 0, 1) if imgs.dtype != np.uint8 else imgs[c], interpolation="nearest"
      )
      _overlay(ax, None if kps is None else kps[c], size)
      ax.set_xlim(-0.5, size - 0.5)
      ax.set_ylim(size - 0.5, -0.5)
      ax.set_xticks([])
      ax.set_yticks([])
      if c == 0:
        ax.set_ylabel(label, fontsize=7)
  fig.suptitle(title, fontsize=8)
  return save_figure(fig, out)


def video_strip(
  frames: dict, columns: list[int], title: str = "", out: str | os.PathLike = "strip.png"
) -> pathlib.Path:
  """Figure-5-style strip: {(view, step): (truth, prediction)} -> per view a truth row above a
  prediction row, one column per step in `columns`."""
  views = sorted({v for v, _ in frames}, key=("fixed", "moving").index)
  rows = [(v, i) for v in views for i in (0, 1)]
  fig, axes = plt.subplots(
    len(rows), len(columns), figsize=(1.6 * len(columns), 1.7 * len(rows)), squeeze=False
  )
  for r, (v, i) in enumerate(rows):
    for c, h in enumerate(columns):
      ax = axes[r, c]
      ax.imshow(np.clip(frames[(v, h)][i], 0, 1), interpolation="nearest")
      ax.set_xticks([])
      ax.set_yticks([])
      if r == 0:
        ax.set_title(f"t+{h}", fontsize=7)
      if c == 0:
        ax.set_ylabel(f"{v}: {'truth' if i == 0 else 'predicted'}", fontsize=7)
  fig.suptitle(title, fontsize=8)
  return save_figure(fig, out)


def video_curves(
  curves: dict[str, dict[str, list[float]]],
  out: str | os.PathLike = "figure4.png",
  title: str = "Action-conditioned video prediction",
) -> pathlib.Path:
  """Figure-4-style plot: PSNR against prediction step, one panel per task and one solid line
  per representation (dashed: the same model's `encoded` ceiling; dotted: a `hold` floor).
  `curves[task][label]` is a list of PSNRs; labels ending in ' (encoded)' draw dashed, in
  ' (hold)' dotted."""
  tasks = list(curves)
  fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.2), squeeze=False)
  for ax, task in zip(axes[0], tasks):
    for j, (label, ys) in enumerate(sorted(curves[task].items())):
      dashed = label.endswith("(encoded)") or label.endswith("(hold)")
      base = label.split(" (")[0]
      colour = plt.cm.tab10(sorted({l.split(" (")[0] for l in curves[task]}).index(base) % 10)
      ax.plot(
        np.arange(len(ys)),
        ys,
        ("--" if label.endswith("(encoded)") else ":" if dashed else "-"),
        color=colour,
        label=label,
        lw=1.6,
      )
    ax.set_title(task)
    ax.set_xlabel("prediction step")
    ax.set_ylabel("PSNR (dB)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
  fig.suptitle(title, fontsize=9)
  return save_figure(fig, out)


def _upscale(img: np.ndarray, k: int) -> np.ndarray:
  return np.repeat(np.repeat(img, k, axis=0), k, axis=1)


def _mark(img: np.ndarray, uv: np.ndarray, k: int) -> np.ndarray:
  """Draws keypoints (n, 2) of an image upscaled by k as small coloured squares."""
  out = img.copy()
  S = img.shape[0]
  r = max(1, k)
  for j, (u, v) in enumerate(np.asarray(uv)):
    x, y = int(u * k), int(v * k)
    if 0 <= x < S and 0 <= y < S:
      out[max(0, y - r) : y + r + 1, max(0, x - r) : x + r + 1] = (KP_COLOURS[j % 10] * 255).astype(
        np.uint8
      )
  return out


def rollout_gif(
  observations: np.ndarray,
  views: np.ndarray,
  goal: np.ndarray,
  path: str | os.PathLike,
  view_marks: np.ndarray | None = None,
  goal_marks: np.ndarray | None = None,
  size: int = 128,
) -> pathlib.Path:
  """Figure-6-style rollout GIF from given pictures: at each step t the observation
  `observations[t]` (T, S, S, 3) uint8 beside another view `views[t]` (T, S, S, 3) uint8, with
  `view_marks[t]` (T, n, 2) pixel coordinates drawn on it, and the goal image `goal` (S, S, 3)
  uint8 with `goal_marks` (n, 2); each picture scaled up by whole pixels to about `size`."""
  import imageio.v2 as imageio

  k = max(1, size // observations.shape[1])
  goal = _upscale(goal, k)
  if goal_marks is not None:
    goal = _mark(goal, goal_marks, k)
  frames = []
  for t in range(len(observations)):
    view = _upscale(views[t], k)
    if view_marks is not None:
      view = _mark(view, view_marks[t], k)
    obs = _upscale(observations[t], k)
    gap = np.full((obs.shape[0], 4, 3), 255, np.uint8)
    frames.append(np.concatenate([obs, gap, view, gap, goal], axis=1))
  path = pathlib.Path(path)
  with atomic_path(path) as tmp:
    imageio.mimsave(tmp, frames, duration=0.15, loop=0)
  return path


def success_bars(
  results: dict[str, dict[str, dict]],
  out: str | os.PathLike = "figure7.png",
  paper: dict[str, dict[str, float]] | None = None,
) -> pathlib.Path:
  """Figure-7-style bar chart: success rate per method per task with 95% intervals (and the
  paper's bars, hatched, where it reports the method). `results[task][method]` holds
  success_rate and success_ci95."""
  tasks = list(results)
  methods = sorted(
    {m for t in tasks for m in results[t]},
    key=lambda m: MPC_METHODS.index(m) if m in MPC_METHODS else 99,
  )
  fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.2), squeeze=False)
  for ax, task in zip(axes[0], tasks):
    x = np.arange(len(methods))
    rates = [results[task].get(m, {}).get("success_rate", np.nan) for m in methods]
    ci = np.array([results[task].get(m, {}).get("success_ci95", (np.nan, np.nan)) for m in methods])
    err = np.stack([np.array(rates) - ci[:, 0], ci[:, 1] - np.array(rates)])
    ax.bar(
      x - 0.18 if paper else x,
      rates,
      0.36 if paper else 0.6,
      yerr=err,
      capsize=3,
      label="kpnerf-jax",
      color=[plt.cm.tab10(i) for i in range(len(methods))],
    )
    if paper:
      pr = [paper.get(task, {}).get(m, np.nan) for m in methods]
      ax.bar(x + 0.18, pr, 0.36, color="white", edgecolor="grey", hatch="//", label="paper")
      ax.legend(fontsize=7)
    for i, m in enumerate(methods):  # a method evaluated on another task only: say so, not 0
      if m not in results[task]:
        ax.text(
          x[i], 0.02, "not run", ha="center", va="bottom", fontsize=7, color="grey", rotation=90
        )
      else:
        ax.text(
          x[i],
          rates[i] + 0.02 + (err[1, i] if np.isfinite(err[1, i]) else 0),
          f"{rates[i]:.2f}",
          ha="center",
          va="bottom",
          fontsize=7,
        )
    ax.set_xticks(x, methods, fontsize=8)
    ax.set_xlim(-0.6, len(methods) - 0.4)
    ax.set_ylim(0, 1.08)
    ax.set_ylabel("success rate")
    ax.set_title(task)
    ax.grid(axis="y", alpha=0.3)
  return save_figure(fig, out)
