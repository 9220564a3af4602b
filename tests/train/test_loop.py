"""The training loop's signals (train/loop.py): SIGTERM/SIGINT stop each trainer after a step with a
checkpoint and the resumed run equals the uninterrupted one, also in a real process."""

import os
import re
import signal
import subprocess
import sys
import time

import pytest

from kpnerf_jax.config import dyn_config, vae_config
from kpnerf_jax.errors import Interrupted
from kpnerf_jax.train import checkpoint as ckpt
from kpnerf_jax.train import dynamics as dyn_lib
from kpnerf_jax.train import render as render_lib
from kpnerf_jax.train import vae as vae_lib

from _helpers import (
  DYN,
  ROOT,
  VAE,
  assert_events_match_metrics,
  assert_same_curve,
  assert_same_events,
  assert_same_tree,
  render_cfg,
)

# --------------------------------------------------------------------------- SIGTERM, SIGINT


@pytest.fixture(autouse=True)
def python_sigint_handler():
  """Each test starts from Python's own SIGINT handler: a shell's background job inherits SIGINT
  ignored, and StopSignals rightly leaves an ignored signal ignored (the second test's case)."""
  before = signal.signal(signal.SIGINT, signal.default_int_handler)
  yield
  signal.signal(signal.SIGINT, before)


def signal_during_step(monkeypatch, module, at: int, signum: int) -> None:
  """The trainer's next jitted step function sends `signum` to this process during its call
  number `at` (once): a real signal, handled by the loop's StopSignals."""
  real = module.make_train_step
  sent = []

  def make(*args, **kwargs):
    fn = real(*args, **kwargs)
    calls = [0]

    def step(state, data):
      calls[0] += 1
      if calls[0] == at and not sent:
        sent.append(at)
        os.kill(os.getpid(), signum)
      return fn(state, data)

    return step

  monkeypatch.setattr(module, "make_train_step", make)


TRAINERS = {
  "train-render": (
    render_lib,
    lambda w, out, **kw: render_lib.train_render(render_cfg(), w.data, out, progress=False, **kw),
    lambda run: render_lib.load_run(run)[2],
    "render",
  ),
  "train-dyn": (
    dyn_lib,
    lambda w, out, **kw: dyn_lib.train_dyn(
      dyn_config("tiny", **DYN),
      None,
      None,
      out,
      progress=False,
      encoding=None if kw.get("resume") else w.dyn / dyn_lib.ENCODING,
      **kw,
    ),
    lambda run: dyn_lib.load_dyn(run)[2],
    "dyn",
  ),
  "train-vae": (
    vae_lib,
    lambda w, out, **kw: vae_lib.train_vae(
      vae_config("tiny", **VAE), w.data, out, progress=False, **kw
    ),
    lambda run: vae_lib.load_vae(run)[2],
    "vae",
  ),
}


@pytest.mark.slow
@pytest.mark.parametrize(
  "verb,signum,at",
  [
    ("train-render", signal.SIGTERM, 13),
    ("train-dyn", signal.SIGTERM, 17),
    ("train-vae", signal.SIGINT, 23),
  ],
)
def test_a_signal_stops_after_the_step_and_resume_equals_the_uninterrupted_run(
  verb, signum, at, world, tmp_path, monkeypatch
):
  module, train, params, baseline = TRAINERS[verb]
  straight = getattr(world, baseline)  # the same config, trained without interruption
  out = tmp_path / "run"
  handlers = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
  signal_during_step(monkeypatch, module, at, signum)
  with pytest.raises(Interrupted) as exc:
    train(world, out)
  e = exc.value
  assert e.status == 128 + signum == (143 if signum == signal.SIGTERM else 130)
  assert str(e).startswith(f"stopped by {signal.Signals(signum).name} after step {at} of ")
  assert "\n" not in str(e) and "--resume" in str(e)
  assert {s: signal.getsignal(s) for s in handlers} == handlers  # the previous handlers are back
  # The step under way was finished and saved; its metrics row covers the steps since the last.
  assert ckpt.latest_step(out) == at
  rows = ckpt.read_metrics(out)
  assert [r["step"] for r in rows] == list(range(10, at, 10)) + [at]
  assert rows[-1]["partial"] == at % 10 and "partial" not in rows[0]
  train(world, out, resume=True)
  assert not any("partial" in r for r in ckpt.read_metrics(out))
  assert_same_curve(straight, out)
  assert_same_tree(params(straight), params(out))
  # TensorBoard shows the same curves (the stopped run's partial window is in no event).
  assert_same_events(straight, out)
  assert_events_match_metrics(out)


@pytest.mark.slow
def test_sigterm_ends_a_real_process_with_143_and_a_resumable_run(world, tmp_path):
  out = tmp_path / "dyn"
  argv = [
    sys.executable,
    "-m",
    "kpnerf_jax",
    "train-dyn",
    "--encoding",
    world.dyn / dyn_lib.ENCODING,
  ]
  argv += ["--steps", "1000000", "--horizon", "3", "--batch", "8", "--width", "32", "--depth", "2"]
  argv += ["--out", out, "--quiet"]
  proc = subprocess.Popen(
    [str(a) for a in argv],
    stdout=subprocess.PIPE,
    stderr=subprocess.PIPE,
    text=True,
    env={**os.environ, "PYTHONPATH": str(ROOT / "src")},
  )
  try:
    deadline = time.time() + 300
    while not ckpt.read_metrics(out) and time.time() < deadline and proc.poll() is None:
      time.sleep(0.2)
    assert ckpt.read_metrics(out), proc.poll()
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=120)
  finally:
    proc.kill()
  assert proc.returncode == 143, stderr[-3000:]
  lines = stderr.strip().splitlines()
  assert len(lines) == 1 and lines[0].startswith("kpnerf train-dyn: stopped by SIGTERM after step ")
  assert stdout == ""
  step = ckpt.latest_step(out)
  assert ckpt.read_metrics(out)[-1]["step"] == step and f"after step {step} of 1000000;" in lines[0]
  # The same command with --resume goes on from there (here to the next logging step).
  cfg = dyn_config("tiny", steps=1000000, horizon=3, batch=8, width=32, depth=2)
  to_next = cfg.log_every - step % cfg.log_every
  dyn_lib.train_dyn(cfg, None, None, out, resume=True, progress=False, stop_after=to_next)
  rows = ckpt.read_metrics(out)
  assert [r["step"] for r in rows] == list(range(cfg.log_every, step + to_next + 1, cfg.log_every))
  assert not any("partial" in r for r in rows)


def test_a_second_sigint_interrupts_at_once_and_ignored_signals_stay_ignored():
  from kpnerf_jax.train.loop import StopSignals

  before = signal.getsignal(signal.SIGINT)
  with StopSignals() as stop:
    os.kill(os.getpid(), signal.SIGINT)
    assert stop.requested and stop.name == "SIGINT"
    with pytest.raises(KeyboardInterrupt):
      os.kill(os.getpid(), signal.SIGINT)
      time.sleep(1)  # the handler runs at the next bytecode; never reached
  assert signal.getsignal(signal.SIGINT) is before
  old = signal.signal(signal.SIGTERM, signal.SIG_IGN)
  try:
    with StopSignals() as stop:
      assert signal.getsignal(signal.SIGTERM) is signal.SIG_IGN
      os.kill(os.getpid(), signal.SIGTERM)
      time.sleep(0.05)
      assert not stop.requested
  finally:
    signal.signal(signal.SIGTERM, old)


# --------------------------------------------------------------------------- steps per call


class _FakeManager:
  """What run_steps asks of an orbax CheckpointManager, recording the steps saved."""

  def __init__(self, folder):
    self.directory, self.saved, self.closed = folder, [], False

  def save(self, step, args):
    self.saved.append(step)

  def wait_until_finished(self):
    pass

  def all_steps(self):
    return list(self.saved)

  def close(self):
    self.closed = True


def _fake_step(n: int, stop_at_call: int | None = None):
  """A host-side step function of n steps a call: state is the step count; stats of step s
  (1-based) loss s / 10 and grad_norm 1, stacked (n,) when n > 1. SIGTERM during call
  `stop_at_call`."""
  import numpy as np

  calls = [0]

  def step_fn(state, data):
    calls[0] += 1
    if calls[0] == stop_at_call:
      os.kill(os.getpid(), signal.SIGTERM)
    s = np.arange(state + 1, state + n + 1, dtype=np.float32)
    stats = {"train/loss": s / 10, "train/grad_norm": np.ones_like(s)}
    return state + n, stats if n > 1 else {k: v[0] for k, v in stats.items()}

  return step_fn


def test_run_steps_in_calls_of_several_steps_logs_and_stops_as_one_a_call(tmp_path):
  """run_steps(steps_per_call=4) of a step function that returns each step's statistics stacked:
  the same metrics rows (means over each logging window), checkpoints and returned row as one
  step a call; a SIGTERM stops at the end of the call under way with the partial row of its
  steps, as one a call stopped at the same step; log_every, ckpt_every, start or end that are not
  multiples of it are refused in one line (and the manager closed)."""
  from kpnerf_jax.errors import KpnerfError
  from kpnerf_jax.train.loop import run_steps

  def run(n, out, stop_at_call=None, **kw):
    out.mkdir(exist_ok=True)
    mgr = _FakeManager(out / "checkpoints")
    args = dict(start=0, end=12, total=12, log_every=4, ckpt_every=8, desc="t", progress=False)
    row = run_steps(
      _fake_step(n, stop_at_call), 0, None, out=out, mgr=mgr, steps_per_call=n, **{**args, **kw}
    )
    return row, mgr

  strip = lambda rows: [{k: v for k, v in r.items() if not k.startswith("perf/")} for r in rows]  # noqa: E731
  row1, mgr1 = run(1, tmp_path / "one")
  row4, mgr4 = run(4, tmp_path / "four")
  rows1, rows4 = ckpt.read_metrics(tmp_path / "one"), ckpt.read_metrics(tmp_path / "four")
  assert [r["step"] for r in rows4] == [4, 8, 12] and strip(rows4) == strip(rows1)
  assert rows4[0]["train/loss"] == pytest.approx(0.25)  # steps 1-4: 0.1 ... 0.4
  assert mgr4.saved == mgr1.saved == [8, 12] and mgr4.closed
  assert strip([row4]) == strip([row1])
  with pytest.raises(Interrupted, match="after step 4 of 12"):
    run(4, tmp_path / "stop4", stop_at_call=1, log_every=8)
  with pytest.raises(Interrupted, match="after step 4 of 12"):
    run(1, tmp_path / "stop1", stop_at_call=4, log_every=8)
  assert ckpt.read_metrics(tmp_path / "stop4") == ckpt.read_metrics(tmp_path / "stop1")
  assert ckpt.read_metrics(tmp_path / "stop4")[-1]["partial"] == 4
  for kw, what in [
    (dict(log_every=6, ckpt_every=12), "log_every (6)"),
    (dict(ckpt_every=6), "ckpt_every (6)"),
    (dict(start=2), "start (2)"),
    (dict(end=10), "end (10)"),
  ]:
    with pytest.raises(KpnerfError, match=rf"^steps_per_call 4 must divide {re.escape(what)}$"):
      run(4, tmp_path / "bad", **kw)
