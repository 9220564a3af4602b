"""eval-render (eval/render_eval.py) on a tiny trained run."""

import json

import numpy as np
import pytest

from kpnerf_jax import KpnerfError
from kpnerf_jax.cli import main

from _helpers import events_of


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
  sure, sure_tracked = res["sure_binding"], res["sure_tracked_binding"]  # the sure gate
  for entry in (sure, sure_tracked):
    assert (
      set(entry["best_corr_per_body"]) == set(entry["linear_probe_r2"]) == set(held["while_moving"])
    )
    assert entry["factor"] == 3.0
  assert 0.0 <= sure["unsure_fraction"] < 0.5  # over the median x 3: a few frames at most
  assert 0.0 <= sure_tracked["held_fraction"] < 1.0
  if sure["unsure_fraction"] == 0.0:  # no frame unsure: the gate changes nothing
    assert sure_tracked["best_corr_per_body"] == tracked["best_corr_per_body"]
  spread = res["heatmap_spread"]
  assert len(spread["per_keypoint"]) == 6 and 0.0 < spread["mean"] < 0.41
  assert out.with_suffix(".png").read_bytes()[:4] == b"\x89PNG"
  assert "PSNR" in capsys.readouterr().out
  # The scores and the grid are TensorBoard events of the run, at the step evaluated.
  events = events_of(trained)
  assert events["eval_test/psnr"][-1] == (res["step"], pytest.approx(res["psnr"], rel=1e-6))
  assert events["eval_test/binding/collapsed"][-1][1] == kb["collapsed"]
  for body, corr in kb["best_corr_per_body"].items():
    assert events[f"eval_test/binding/best_corr_per_body/{body}"][-1][1] == pytest.approx(corr)
  assert "eval_test/step" not in events and not any("held_binding" in t for t in events)
  from tensorboard.backend.event_processing import event_accumulator as ea

  acc = ea.EventAccumulator(str(trained / "tb"), size_guidance={ea.IMAGES: 0})
  acc.Reload()
  grid = acc.Images("eval_test/grid")[-1]
  assert (
    grid.step == res["step"] and grid.encoded_image_string == out.with_suffix(".png").read_bytes()
  )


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


def test_encode_track_holds_each_keypoint_where_nothing_changed_near_it(
  trained, tiny_dataset, tmp_path, capsys
):
  """`kpnerf encode --track`: the tracked z is the plain encoding's where a keypoint took its
  frame's position (and in each episode's first frame), and the frame before's elsewhere; which
  steps take is `metrics.track_changed`'s on the keypoints' own pixels (projected back), the
  robot's pixels from the segmentation. (A model without keypoints gets a one-line error:
  tests/train/test_vae.py's bad input.)"""
  from kpnerf_jax.data import store
  from kpnerf_jax.envs.camera import project
  from kpnerf_jax.eval import metrics
  from kpnerf_jax.train.dynamics import load_encoding
  from kpnerf_jax.train.render import robot_pixels

  path, _ = tiny_dataset
  plain, tracked, sure = (tmp_path / f"{n}.npz" for n in ("plain", "tracked", "sure"))
  for out, extra in ((plain, []), (tracked, ["--track"]), (sure, ["--track", "sure"])):
    args = ["encode", "--run", str(trained), "--data", str(path), "--out", str(out), "--quiet"]
    assert main(args + extra) == 0
  assert "tracked (" in capsys.readouterr().out
  a, b = load_encoding(plain), load_encoding(tracked)
  za, zb, took, ep = a["z"], b["z"], b["took"], a["episode"]
  n, k = took.shape
  assert zb.shape == za.shape and k == za.shape[1] // 3 and "tracked" in b["meta"]
  assert 0 < took.mean() < 1, took.mean()  # some keypoint steps held, some taken
  kb = zb.reshape(n, k, 3)
  first = np.r_[True, ep[1:] != ep[:-1]]
  np.testing.assert_array_equal(kb[first], za.reshape(n, k, 3)[first])
  for t in np.nonzero(~first)[0]:
    np.testing.assert_array_equal(kb[t][took[t]], za.reshape(n, k, 3)[t][took[t]])
    np.testing.assert_array_equal(kb[t][~took[t]], kb[t - 1][~took[t]])
  ds = store.load(path)
  K, c2w = ds.camera_matrices("fixed")
  uv = np.asarray(project(za.reshape(n, k, 3), K, c2w, xp=np)[0])
  ref, ref_took = metrics.track_changed(
    za.reshape(n, k, 3), uv, ds["fixed_rgb"][:], robot_pixels(ds, np.arange(n)), ep
  )
  np.testing.assert_array_equal(took, ref_took)
  np.testing.assert_allclose(kb, ref, atol=1e-6)
  assert b["meta"]["tracked"]["gate"] == "change"
  # --track sure: the same tracker, also holding where a heatmap spreads over 3x its median on the
  # train frames (this tiny run's never do; over 1x their median some do: track_encoding's factor)
  from kpnerf_jax.eval.render_eval import encode_run_frames, track_encoding

  spread = encode_run_frames(trained, path, path).enc["spread"]
  reference = np.median(spread[ds.split("train")], axis=0)
  for factor, c in ((3.0, load_encoding(sure)), (1.0, track_encoding(a, path, "sure", 1.0))):
    unsure = metrics.unsure_where(spread, reference, factor)
    assert c["meta"]["tracked"]["unsure"] == pytest.approx(unsure.mean())
    assert c["meta"]["tracked"]["gate"] == "sure" and (factor == 3.0 or unsure[~first].any())
    ref_s, ref_s_took = metrics.track_changed(
      za.reshape(n, k, 3), uv, ds["fixed_rgb"][:], robot_pixels(ds, np.arange(n)), ep, hold=unsure
    )
    np.testing.assert_array_equal(c["took"], ref_s_took)
    assert not (c["took"] & unsure & ~first[:, None]).any()
    np.testing.assert_allclose(c["z"].reshape(n, k, 3), ref_s, atol=1e-6)


def test_encode_run_frames_matches_kpnerf_encode_and_refuses_another_task(
  trained, tiny_dataset, single_door_dataset, tmp_path
):
  """`render_eval.encode_run_frames` (the experiments' loader) encodes every frame as `kpnerf
  encode` does, and a dataset of another task is one KpnerfError before any encoding."""
  from kpnerf_jax.eval.render_eval import encode_run_frames
  from kpnerf_jax.train.dynamics import load_encoding

  path, _ = tiny_dataset
  out = tmp_path / "z.npz"
  assert (
    main(["encode", "--run", str(trained), "--data", str(path), "--out", str(out), "--quiet"]) == 0
  )
  z = load_encoding(out)["z"]
  r = encode_run_frames(trained, path, path)
  n = len(r.ds["episode"])
  assert r.enc["keypoints"].shape[0] == n == z.shape[0] and r.step > 0
  np.testing.assert_allclose(r.enc["keypoints"].reshape(n, -1), z, atol=1e-5)
  with pytest.raises(KpnerfError, match="does not match the run's training data"):
    encode_run_frames(trained, path, single_door_dataset[0])
