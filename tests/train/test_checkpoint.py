"""Damaged checkpoints (train/checkpoint.py): `--resume` falls back to the newest intact step and
moves a damaged best step aside; a failed restore leaves nothing printed behind it."""

import os
import subprocess
import sys

import pytest

from kpnerf_jax.config import dyn_config
from kpnerf_jax.train import checkpoint as ckpt
from kpnerf_jax.train import dynamics as dyn_lib

from _helpers import (
  DYN,
  ROOT,
  assert_events_match_metrics,
  assert_same_curve,
  assert_same_events,
  assert_same_tree,
  biggest_data_file,
  broken_run,
  files_of,
  truncate,
)


@pytest.mark.slow
def test_resume_falls_back_to_the_newest_intact_step(world, tmp_path, capfd):
  run = broken_run(world.dyn, tmp_path / "dyn", lambda r: None)
  damaged = run / "checkpoints" / "30"
  bad_file = biggest_data_file(damaged)
  truncate(bad_file)
  kept = files_of(damaged)
  capfd.readouterr()
  dyn_lib.train_dyn(dyn_config("tiny", **DYN), None, None, run, resume=True, progress=False)
  err = capfd.readouterr().err.strip().splitlines()
  assert len(err) == 1, err
  assert (
    err[0].startswith("warning: damaged checkpoint step in ") and "resuming from step 20" in err[0]
  )
  assert f"step 30: {bad_file.relative_to(damaged).as_posix()} has " in err[0]
  # Nothing deleted: the damaged step is kept, byte for byte, beside the run's checkpoints.
  assert files_of(run / ckpt.DAMAGED / "checkpoints-30") == kept
  assert ckpt.steps_of(run / "checkpoints") == [20, 30]
  assert_same_curve(world.dyn, run)
  # The copied events still hold the lost step 30; the resumed run's file purges it: one curve.
  assert len(list((run / "tb").glob("events.out.tfevents.*"))) == 2
  assert_same_events(world.dyn, run)
  assert_events_match_metrics(run)
  a, b = dyn_lib.load_dyn(world.dyn), dyn_lib.load_dyn(run)
  assert a[4]["selected_step"] == b[4]["selected_step"]
  assert_same_tree(a[2], b[2])
  assert_same_tree(dyn_lib.load_dyn(world.dyn, step=30)[2], dyn_lib.load_dyn(run, step=30)[2])


@pytest.mark.slow
def test_a_damaged_best_step_is_moved_aside_on_resume(world, tmp_path, capfd):
  best = ckpt.latest_step(world.dyn, "best")
  run = broken_run(
    world.dyn, tmp_path / "dyn", lambda r: truncate(biggest_data_file(r / "best" / str(best)))
  )
  with pytest.raises(Exception, match=f"step {best} in .*best is damaged"):
    dyn_lib.load_dyn(run)
  capfd.readouterr()
  dyn_lib.train_dyn(dyn_config("tiny", **DYN), None, None, run, resume=True, progress=False)
  err = capfd.readouterr().err.strip().splitlines()
  assert len(err) == 1 and f"the kept best step {best} in " in err[0], err
  assert (run / ckpt.DAMAGED / f"best-{best}").is_dir()
  # Nothing was left to train (the run was at its last step): the last step is used.
  assert dyn_lib.load_dyn(run)[4]["selected_by"] == "last step"


STRAGGLERS = """
import gc, sys, time
from kpnerf_jax.errors import KpnerfError
from kpnerf_jax.train import render
for _ in range(3):  # the stragglers' timing varies from one restore to the next
  try:
    render.load_run(sys.argv[1])
  except KpnerfError as e:
    print(e)
  time.sleep(0.5)
gc.collect()
time.sleep(1.0)
"""


@pytest.mark.slow
def test_a_failed_restore_leaves_no_reports_behind(world):
  """A step saved before checksums were recorded, with a truncated data file: orbax's restore
  fails on one array while its other reads of the step go on and fail later in the background.
  In a process of its own (pytest's hooks would catch what it prints), three failed restores and
  the seconds after them print nothing: no 'Exception ignored in <coroutine ...>', 'Task
  exception was never retrieved', 'Event loop is closed' or 'coroutine was never awaited'."""
  res = subprocess.run(
    [sys.executable, "-c", STRAGGLERS, str(world.r_legacy)],
    capture_output=True,
    text=True,
    timeout=300,
    env={**os.environ, "PYTHONPATH": str(ROOT / "src")},
  )
  assert res.returncode == 0, res.stderr[-3000:]
  lines = res.stdout.strip().splitlines()
  assert len(lines) == 3 and all("checkpoint step 30 in " in x for x in lines), res.stdout
  assert res.stderr == "", res.stderr[:3000]
