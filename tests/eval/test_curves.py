"""`kpnerf plot RUN` (eval/curves.py): a PNG of a run's metrics.jsonl, one panel per quantity,
for render, dynamics and VAE runs; one-line errors for a folder it cannot draw. The runs are
metrics files written here with each trainer's keys (no training)."""

import json

import numpy as np
import pytest

from kpnerf_jax.errors import KpnerfError
from kpnerf_jax.eval import curves
from kpnerf_jax.train import checkpoint as ckpt

# The keys each trainer logs (train/render.py and losses.py, train/dynamics.py, train/vae.py).
KEYS = {
  "train-render": [
    "train/loss",
    "train/mse",
    "train/mse_coarse",
    "train/psnr",
    "train/grad_norm",
    "train/kp_spread_cm",
    "perf/steps_per_s",
    "perf/rays_per_s",
  ],
  "train-dyn": [
    "train/loss",
    "train/grad_norm",
    "val/loss",
    "val/first_step_error",
    "val/last_step_error",
    "perf/steps_per_s",
    "perf/windows_per_s",
  ],
  "train-vae": [
    "train/loss",
    "train/grad_norm",
    "train/recon_mse",
    "train/kl",
    "val/loss",
    "val/recon_mse",
    "perf/steps_per_s",
    "perf/images_per_s",
  ],
}
# The panels' titles: a quantity's name where train and val share the panel, else the key.
TITLES = {
  "train-render": [
    "train/loss",
    "train/psnr",
    "train/grad_norm",
    "train/kp_spread_cm",
    "train/mse",
    "train/mse_coarse",
    "perf/rays_per_s",  # perf/steps_per_s x rays per step: the same curve
  ],
  "train-dyn": [
    "loss",
    "val/first_step_error",
    "train/grad_norm",
    "val/last_step_error",
    "perf/windows_per_s",
  ],
  "train-vae": ["loss", "train/grad_norm", "train/kl", "recon_mse", "perf/images_per_s"],
}


def fake_run(folder, kind, steps=(10, 50, 200), partial=None):
  folder.mkdir()
  (folder / ckpt.CONFIG).write_text(json.dumps({"kind": kind, "config": {}}))
  for s in steps:
    ckpt.append_metrics(folder, {"step": s, **{k: 1.0 / s + i for i, k in enumerate(KEYS[kind])}})
  if partial:
    ckpt.append_metrics(folder, {"step": partial, "partial": 2, "train/loss": 0.01})
  return folder


@pytest.mark.parametrize("kind", sorted(KEYS))
def test_plot_run_draws_one_panel_per_quantity(kind, tmp_path, monkeypatch):
  from kpnerf_jax.eval import figures

  drawn = {}

  def save(fig, out, **kw):  # what was drawn, not the picture (the next test writes one)
    axes = [ax for ax in fig.axes if ax.axison]
    drawn["titles"] = [ax.get_title() for ax in axes]
    drawn["log"] = {ax.get_title(): ax.get_yscale() == "log" for ax in axes}
    drawn["lines"] = {ax.get_title(): len(ax.get_lines()) for ax in axes}
    figures.plt.close(fig)
    return out

  monkeypatch.setattr(figures, "save_figure", save)
  run = fake_run(tmp_path / "run", kind, partial=203)
  assert curves.plot_run(run) == run / "curves.png"
  assert drawn["titles"] == TITLES[kind]
  loss = TITLES[kind][0]
  assert drawn["log"][loss] and not drawn["log"].get("train/psnr", False)
  assert drawn["lines"][loss] == (1 if kind == "train-render" else 2)  # train (and val)


def test_plot_run_out_and_bad_input(tmp_path):
  run = fake_run(tmp_path / "run", "train-vae")
  out = curves.plot_run(run, tmp_path / "pictures" / "vae.png")
  assert out.read_bytes()[:4] == b"\x89PNG" and not (run / "curves.png").exists()
  assert [p.name for p in out.parent.iterdir()] == ["vae.png"]  # no temporary file left
  cases = [
    (tmp_path / "nowhere", None, "is not a folder"),
    (tmp_path, None, "holds no metrics.jsonl: not a training run"),
    (run, tmp_path, "is a folder, not a file"),
    (run, tmp_path / "curves.jpg", "must end in .png"),
  ]
  empty = tmp_path / "empty"
  empty.mkdir()
  (empty / ckpt.METRICS).write_text('{"step": 1, "train/lo')  # a line torn by a kill
  cases.append((empty, None, "has no metrics row yet"))
  for folder, where, message in cases:
    with pytest.raises(KpnerfError, match=message) as e:
      curves.plot_run(folder, where)
    assert "\n" not in str(e.value)


def test_panels_and_series_are_pure():
  keys = ["val/loss", "train/loss", "perf/steps_per_s", "train/psnr", "train/grad_norm"]
  assert curves.panels_of(keys) == {
    "loss": ["train/loss", "val/loss"],
    "psnr": ["train/psnr"],
    "grad_norm": ["train/grad_norm"],
    "perf/steps_per_s": ["perf/steps_per_s"],
  }
  rows = [{"step": 20, "a": 2.0, "b": float("nan")}, {"step": 10, "a": 1.0, "b": True}]
  assert curves.series_of(rows) == {"a": ([10, 20], [1.0, 2.0])}
  assert curves.log_scale("loss", [1.0, 0.1]) and not curves.log_scale("loss", [1.0, -0.1])
  assert not curves.log_scale("train/mse", [1.0, 0.5])  # less than a decade: linear
  assert not curves.log_scale("psnr", list(np.linspace(10, 30, 3)))
