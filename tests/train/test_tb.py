"""TensorBoard events (train/tb.py): every metrics row of `run_steps` is an event in RUN/tb/, a
resumed run purges what its checkpoint lost (one curve, not a doubled one), a host without
tensorboardX still trains, and evaluations add their figures. The loop is driven by a host-side
fake step (no JAX program is compiled); the trainers' own runs are checked in the slow tests of
test_loop.py and test_checkpoint.py."""

import os
import signal
import sys

import numpy as np
import pytest

from kpnerf_jax.errors import Interrupted
from kpnerf_jax.train import checkpoint as ckpt
from kpnerf_jax.train import tb
from kpnerf_jax.train.loop import run_steps

from _helpers import assert_events_match_metrics, assert_same_events, events_of

pytest.importorskip("tensorboard")


class FakeManager:
  """What `run_steps` and `ckpt.save` ask of an orbax manager, keeping the states in memory."""

  def __init__(self, folder):
    self.directory, self.saved = folder, {}

  def save(self, step, args):
    self.saved[step] = args.item

  def wait_until_finished(self):
    pass

  def all_steps(self):
    return sorted(self.saved)

  def close(self):
    pass


def fake_step(state, data):
  """A deterministic 'training step' of an integer state: the loss a function of the step."""
  n = state + 1
  return n, {"train/loss": 1.0 / n + data, "train/grad_norm": 0.5 + 0.01 * n}


def train(out, mgr, start=0, end=30, data=0.0, signal_at=None):
  """`run_steps` over the fake step from `start` (the state saved there) to `end`, rows every
  10 steps, a checkpoint every 20; SIGTERM to this process during call `signal_at`."""
  calls = [0]

  def step(state, d):
    calls[0] += 1
    if calls[0] == signal_at:
      os.kill(os.getpid(), signal.SIGTERM)
    return fake_step(state, d)

  state = mgr.saved.get(start, 0)
  return run_steps(
    step,
    state,
    data,
    out=out,
    mgr=mgr,
    start=start,
    end=end,
    total=end,
    log_every=10,
    ckpt_every=20,
    desc="fake",
    progress=False,
    per_step={"rays": 4},
    extra=lambda st: {"val/loss": 2.0 / st},
  )


def test_every_metrics_row_is_an_event(tmp_path):
  out = tmp_path / "run"
  out.mkdir()
  train(out, FakeManager(out / "checkpoints"))
  assert [r["step"] for r in ckpt.read_metrics(out)] == [10, 20, 30]
  assert_events_match_metrics(out)
  ev = events_of(out)
  assert set(ev) == {"train/loss", "train/grad_norm", "val/loss", "perf/steps_per_s"} | {
    "perf/rays_per_s"
  }
  assert [s for s, _ in ev["val/loss"]] == [10, 20, 30]
  np.testing.assert_allclose([v for _, v in ev["val/loss"]], [0.2, 0.1, 2 / 30], rtol=1e-6)


def test_a_resumed_run_shows_one_curve(tmp_path):
  """A run killed after its row at step 30 but before that step's work was saved (last
  checkpoint: 20) resumes from 20: metrics.jsonl drops the row at 30, the events purge it, and
  the resumed run's row at 30 is the only one TensorBoard shows."""
  out = tmp_path / "run"
  out.mkdir()
  mgr = FakeManager(out / "checkpoints")
  train(out, mgr, end=40, data=100.0)  # rows 10..40 of another 'run' ...
  mgr.saved = {k: v for k, v in mgr.saved.items() if k <= 20}  # ... whose step 40 was lost
  ckpt.truncate_metrics(out, 20)  # what ckpt.open_run does on --resume
  train(out, mgr, start=20, end=40)
  ev = events_of(out)
  assert [s for s, _ in ev["train/loss"]] == [10, 20, 30, 40]
  window = lambda s, d: np.mean([1 / n + d for n in range(s - 9, s + 1)])  # a row's mean
  want = [window(10, 100), window(20, 100), window(30, 0), window(40, 0)]
  np.testing.assert_allclose([v for _, v in ev["train/loss"]], want, rtol=1e-6)
  assert_events_match_metrics(out)
  assert len(list((out / tb.TB).iterdir())) == 2


@pytest.fixture
def python_sigint_handler():
  before = signal.signal(signal.SIGINT, signal.default_int_handler)
  yield
  signal.signal(signal.SIGINT, before)


def test_stopped_and_resumed_equals_uninterrupted(tmp_path, python_sigint_handler):
  """SIGTERM at step 13: the partial row (steps 11-13) goes to metrics.jsonl, not to the
  events; the resumed run folds it into its row at 20, and the events equal the run's that was
  never stopped."""
  straight = tmp_path / "straight"
  straight.mkdir()
  train(straight, FakeManager(straight / "checkpoints"))
  out = tmp_path / "stopped"
  out.mkdir()
  mgr = FakeManager(out / "checkpoints")
  with pytest.raises(Interrupted):
    train(out, mgr, signal_at=13)
  assert ckpt.read_metrics(out)[-1]["partial"] == 3
  assert [s for s, _ in events_of(out)["train/loss"]] == [10]
  train(out, mgr, start=13)
  assert_same_events(straight, out)
  assert_events_match_metrics(out)


def test_without_tensorboardx_training_runs_and_warns_once(tmp_path, monkeypatch, capsys):
  for name in [m for m in sys.modules if m == "tensorboardX" or m.startswith("tensorboardX.")]:
    monkeypatch.setitem(sys.modules, name, None)
  monkeypatch.setitem(sys.modules, "tensorboardX", None)
  monkeypatch.setattr(tb, "_warned", set())
  out = tmp_path / "run"
  out.mkdir()
  train(out, FakeManager(out / "checkpoints"))
  assert tb.write_summary(out, 30, {"eval_test/psnr": 20.0}) is None
  assert [r["step"] for r in ckpt.read_metrics(out)] == [10, 20, 30]
  assert not (out / tb.TB).exists()
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and err[0].startswith("warning: no TensorBoard events: tensorboardX"), err


def _png(path, h=5, w=7):
  import imageio.v3 as iio

  iio.imwrite(path, np.zeros((h, w, 3), np.uint8))
  return path


def test_evaluations_add_scalars_images_and_curves(tmp_path):
  from tensorboard.backend.event_processing import event_accumulator as ea

  run = tmp_path / "run"
  grid = _png(tmp_path / "grid.png")
  tb.write_summary(run, 30, {"eval_test/psnr": 21.5}, {"eval_test/grid": grid})
  assert events_of(run) == {"eval_test/psnr": [(30, 21.5)]}
  acc = ea.EventAccumulator(str(run / tb.TB), size_guidance={ea.IMAGES: 0})
  acc.Reload()
  (img,) = acc.Images("eval_test/grid")
  assert (img.step, img.height, img.width) == (30, 5, 7)
  assert img.encoded_image_string == grid.read_bytes()
  # Curves over the prediction step: an evaluation run again replaces the last one's.
  curves = run / tb.TB / "video_test"
  tb.write_curves(curves, {"video_test/pred_psnr": [30.0, 20.0, 15.0]})
  tb.write_curves(curves, {"video_test/pred_psnr": [31.0, 22.0]})
  assert events_of(run) == {"eval_test/psnr": [(30, 21.5)]}  # a folder of its own
  acc = ea.EventAccumulator(str(curves))
  acc.Reload()
  assert [(e.step, e.value) for e in acc.Scalars("video_test/pred_psnr")] == [(0, 31.0), (1, 22.0)]


def test_numbers_of_a_row_or_result():
  row = {"step": 10, "partial": 3, "train/loss": 0.5, "flag": True, "name": "x", "n": 2}
  assert tb.numbers_of(row) == {"train/loss": 0.5, "n": 2.0}
  result = {"psnr": 20.0, "kb": {"collapsed": 1, "per_body": {"hand": 0.9}, "keypoints": [1, 2]}}
  assert tb.numbers_of(result, "eval_test/") == {
    "eval_test/psnr": 20.0,
    "eval_test/kb/collapsed": 1.0,
    "eval_test/kb/per_body/hand": 0.9,
  }
  header = b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + bytes([0, 0, 0, 7, 0, 0, 0, 5, 8, 6])
  assert tb.png_size(header) == (5, 7, 4)  # RGBA, 7 wide and 5 high
  with pytest.raises(ValueError):
    tb.png_size(b"GIF89a")
