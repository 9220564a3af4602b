"""eval-video (eval/video.py) at the end of the encode -> train-dyn -> eval-video CLI chain on
the tiny dataset."""

import json

import numpy as np
import pytest

from kpnerf_jax.cli import main
from kpnerf_jax.train import checkpoint as ckpt
from kpnerf_jax.train import dynamics as dyn_lib

from _helpers import events_of


@pytest.mark.slow
def test_encode_train_dyn_eval_video(render_run, dyn_run, tiny_dataset, tmp_path, capsys):
  path, meta = tiny_dataset
  saved = json.loads((dyn_run / "config.json").read_text())
  assert saved["kind"] == "train-dyn" and saved["model"] == "kpnerf" and saved["dim"] == 18
  assert saved["config"]["horizon"] == 3 and saved["config"]["steps"] == 30
  assert [r["step"] for r in ckpt.read_metrics(dyn_run)] == [30]
  enc = dyn_lib.load_encoding(dyn_run / dyn_lib.ENCODING)
  N = meta["counts"]["frames"]
  assert enc["z"].shape == (N, 18) and np.all(np.isfinite(enc["z"]))
  # `kpnerf encode` writes the same z as train-dyn computed.
  npz = tmp_path / "enc.npz"
  assert (
    main(["encode", "--run", str(render_run), "--data", str(path), "--out", str(npz), "--quiet"])
    == 0
  )
  assert "dim 18" in capsys.readouterr().out
  standalone = dyn_lib.load_encoding(npz)
  np.testing.assert_allclose(standalone["z"], enc["z"], rtol=1e-5, atol=1e-6)
  assert standalone["meta"]["splits"] == meta["splits"] and standalone["meta"]["episode_steps"] == 6

  out = tmp_path / "video.json"
  H = 3
  assert (
    main(
      [
        "eval-video",
        "--run",
        str(render_run),
        "--dyn",
        str(dyn_run),
        "--data",
        str(path),
        "--horizon",
        str(H),
        "--out",
        str(out),
        "--quiet",
      ]
    )
    == 0
  )
  assert "predicted PSNR" in capsys.readouterr().out
  res = json.loads(out.read_text())
  assert (
    res["horizon"] == H
    and res["episodes"] == len(meta["splits"]["test"])
    and res["model"] == "kpnerf"
  )
  ps = res["per_step"]
  assert set(ps) == {
    f"{k}{v}_psnr" for k in ("pred", "encoded", "hold") for v in ("", "_fixed", "_moving")
  }
  for key, curve in ps.items():
    assert len(curve) == H + 1 and np.all(np.isfinite(curve)) and min(curve) > 5, (key, curve)
  # Step 0 is the encoded first frame for all three.
  assert (
    ps["pred_psnr"][0] == pytest.approx(ps["encoded_psnr"][0]) == pytest.approx(ps["hold_psnr"][0])
  )
  assert ps["pred_fixed_psnr"][0] == pytest.approx(ps["hold_fixed_psnr"][0])
  assert len(res["representation_error"]) == H + 1 and res["representation_error"][0] == 0
  assert len(res["keypoint_error_cm"]) == H + 1 and res["keypoint_error_cm"][0] == 0
  for key in ("mean_pred_psnr", "mean_hold_psnr", "mean_encoded_psnr"):
    assert np.isfinite(res[key])
  assert out.with_suffix(".png").read_bytes()[:4] == b"\x89PNG" and res["strip"] == str(
    out.with_suffix(".png")
  )
  # TensorBoard: the means at the dyn step evaluated, the curves over the prediction step.
  events = events_of(dyn_run)
  assert events["video_test/mean_pred_psnr"][-1] == (
    res["dyn_step"],
    pytest.approx(res["mean_pred_psnr"], rel=1e-6),
  )
  curves = events_of(dyn_run / "tb" / "video_test", folder=True)
  assert [s for s, _ in curves["video_test/pred_psnr"]] == list(range(H + 1))
  np.testing.assert_allclose(
    [v for _, v in curves["video_test/pred_psnr"]], ps["pred_psnr"], rtol=1e-6
  )
  assert len(curves["video_test/keypoint_error_cm"]) == H + 1
