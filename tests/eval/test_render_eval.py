"""eval-render (eval/render_eval.py) on a tiny trained run."""

import json

import numpy as np
import pytest

from kpnerf_jax.cli import main


@pytest.mark.slow
def test_eval_render_reports_psnr_binding_and_a_grid(trained, tiny_dataset, tmp_path, capsys):
  path, _ = tiny_dataset
  out = tmp_path / "eval.json"
  assert (
    main(["eval-render", "--run", str(trained), "--data", str(path), "--out", str(out), "--quiet"])
    == 0
  )
  res = json.loads(out.read_text())
  for key in ("psnr", "mse", "ssim", "object_psnr", "static_floor_psnr"):
    assert np.isfinite(res[key]), key
  assert 10 < res["psnr"] < 60 and 0 < res["mse"] < 0.1 and -1 <= res["ssim"] <= 1
  kb = res["keypoint_binding"]
  assert len(kb["keypoints"]) == 6 and set(kb["best_corr_per_body"]) == {
    "hand",
    "block_target",
    "block_other",
  }
  assert set(res["linear_probe_r2"]) == {"hand", "block_target", "block_other"}
  held = res["held_binding"]  # the occlusion hold: the same bodies, a fraction of keypoints held
  assert (
    set(held["best_corr_per_body"]) == set(held["while_moving"]) == set(kb["best_corr_per_body"])
  )
  assert 0.0 <= held["covered_fraction"] <= 1.0
  tracked = res["tracked_binding"]  # the change-gated tracker: the same bodies, and a probe
  assert (
    set(tracked["best_corr_per_body"])
    == set(tracked["linear_probe_r2"])
    == set(held["while_moving"])
  )
  assert 0.0 <= tracked["held_fraction"] < 1.0
  spread = res["heatmap_spread"]
  assert len(spread["per_keypoint"]) == 6 and 0.0 < spread["mean"] < 0.41
  assert out.with_suffix(".png").read_bytes()[:4] == b"\x89PNG"
  assert "PSNR" in capsys.readouterr().out


@pytest.mark.slow
def test_eval_render_bad_input(trained, tiny_dataset, tmp_path, capsys):
  path, _ = tiny_dataset
  assert (
    main(
      [
        "eval-render",
        "--run",
        str(trained),
        "--data",
        str(path),
        "--max-frames",
        "-1",
        "--out",
        str(tmp_path / "e.json"),
      ]
    )
    == 2
  )
  assert "--max-frames must be positive" in capsys.readouterr().err
  assert (
    main(
      [
        "eval-render",
        "--run",
        str(tmp_path),
        "--data",
        str(path),
        "--out",
        str(tmp_path / "e.json"),
      ]
    )
    == 2
  )
  assert "is not a train-render run" in capsys.readouterr().err
  assert not (tmp_path / "e.json").exists()
