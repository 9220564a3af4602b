"""TensorBoard event files of a run folder, in RUN/tb/ beside metrics.jsonl.

`tensorboard --logdir runs/` draws them (each run shows as `<run>/tb`). What goes in:
  - every metrics row that `loop.run_steps` appends (the row's keys as tags: `train/loss`,
    `val/loss`, `perf/steps_per_s`, ...), written and flushed together with the row, so the
    events hold what metrics.jsonl holds even after a kill;
  - eval-render's scores and image grid at the run's checkpoint step (`eval_<split>/...`);
  - eval-video's means and strip at the train-dyn run's selected step (`video_<split>/...`), and
    its PSNR per prediction step in RUN/tb/video_<split>/ (a run of its own, whose x axis is the
    prediction step, not the training step).

A resumed run starts a new event file that opens with a SessionLog START at the step after the
checkpoint it resumed from (tensorboardX's `purge_step`): TensorBoard drops the earlier files'
events at that step or later (the rows `ckpt.truncate_metrics` drops from metrics.jsonl), so a
run stopped and resumed shows one curve, the same as the uninterrupted run's. (TensorBoard's fast
data server ignores the START record but drops, per tag, a series' points at or past a step that
comes again, which the resumed run's next row does.) The partial row of a run stopped between
logging steps is not written: the resumed run folds it into its next row, which is.

Events are written host-side, synchronously (tensorboardX's `EventsWriter`, not its
`SummaryWriter`, whose queue and thread could still hold rows that metrics.jsonl already has
when the process is killed): one event per row, a few microseconds. tensorboardX is a dependency
(and in `make wheelhouse`), but a host without it (a GPU image running from src/) still trains:
one warning line, no events. Reading them back needs `tensorboard` (the test extra; `pip install
tensorboard`); `kpnerf plot RUN` draws metrics.jsonl without it (eval/curves.py).
"""

from __future__ import annotations

import itertools
import numbers
import os
import pathlib
import struct
import sys
import time
from typing import Any, Mapping

TB = "tb"  # RUN/tb/: the run's event files

_warned: set[str] = set()  # what this process has already warned about, once each
_serial = itertools.count()  # event file names unique within a process


def _warn_once(key: str, message: str) -> None:
  if key not in _warned:
    _warned.add(key)
    print(f"warning: {message}", file=sys.stderr, flush=True)


def numbers_of(row: Mapping[str, Any], prefix: str = "") -> dict[str, float]:
  """The scalars of a metrics row or result dict: every int or float value (bools, strings and
  lists left out), nested dicts flattened to `a/b` tags, `step` and `partial` (a row's
  bookkeeping) dropped at the top level. Pure."""
  out: dict[str, float] = {}
  for k, v in row.items():
    if not prefix and k in ("step", "partial"):
      continue
    if isinstance(v, Mapping):
      out.update(numbers_of(v, f"{prefix}{k}/"))
    elif isinstance(v, numbers.Real) and not isinstance(v, bool):
      out[f"{prefix}{k}"] = float(v)
  return out


def png_size(data: bytes) -> tuple[int, int, int]:
  """(height, width, channels) from a PNG's IHDR chunk; ValueError for data that is not a PNG.
  Pure."""
  if data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
    raise ValueError("not a PNG file")
  width, height = struct.unpack(">II", data[16:24])
  channels = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}.get(data[25], 3)
  return int(height), int(width), channels


class EventFile:
  """One new event file in `folder`, written synchronously; with `purge_step`, it opens with a
  SessionLog START at that step (see the module docstring). Use `open_events`, which gives None
  where tensorboardX is missing or the folder is not writable."""

  def __init__(self, folder: str | os.PathLike, kind: str, purge_step: int | None = None):
    from tensorboardX.event_file_writer import EventsWriter
    from tensorboardX.proto.event_pb2 import Event, SessionLog
    from tensorboardX.proto.summary_pb2 import Summary

    self._Event, self._Summary = Event, Summary
    self.folder = pathlib.Path(folder)
    self.folder.mkdir(parents=True, exist_ok=True)
    # tensorboardX names a file events.out.tfevents.<seconds>.<host><suffix>: the suffix keeps
    # two files of one second apart and in the order they were opened (readers go by name).
    suffix = f".{time.time_ns()}.{os.getpid()}.{next(_serial)}.{kind}"
    self._w = EventsWriter(str(self.folder / "events"), suffix)
    self.path = pathlib.Path(getattr(self._w, "_file_name", self.folder))
    if purge_step is not None:
      self._write(Event(step=int(purge_step), session_log=SessionLog(status=SessionLog.START)))

  def _write(self, event: Any) -> None:
    event.wall_time = time.time()
    self._w.write_event(event)

  def scalars(self, step: int, values: Mapping[str, float]) -> None:
    """One event at `step` holding every value of `values` as a scalar of its tag."""
    if not values:
      return
    summary = self._Summary(
      value=[self._Summary.Value(tag=k, simple_value=float(v)) for k, v in values.items()]
    )
    self._write(self._Event(step=int(step), summary=summary))

  def image(self, step: int, tag: str, png: bytes) -> None:
    """A PNG file's bytes as the image of `tag` at `step` (not decoded or encoded again)."""
    height, width, channels = png_size(png)
    image = self._Summary.Image(
      height=height, width=width, colorspace=channels, encoded_image_string=png
    )
    self._write(
      self._Event(
        step=int(step), summary=self._Summary(value=[self._Summary.Value(tag=tag, image=image)])
      )
    )

  def flush(self) -> None:
    self._w.flush()

  def close(self) -> None:
    self._w.close()


def open_events(
  folder: str | os.PathLike, kind: str, purge_step: int | None = None
) -> EventFile | None:
  """A new `EventFile` in `folder`, or None with one warning line on stderr (once per process
  and cause) where tensorboardX cannot be imported or the file cannot be created: TensorBoard's
  events are an extra, never a reason for training or an evaluation to fail."""
  try:
    return EventFile(folder, kind, purge_step)
  except ImportError as e:
    _warn_once(
      "import",
      f"no TensorBoard events: tensorboardX cannot be imported ({e}); metrics.jsonl has every "
      "row (pip install tensorboardX for the events, or `kpnerf plot RUN` for a picture)",
    )
  except OSError as e:
    _warn_once(f"os:{folder}", f"no TensorBoard events in {folder}: {e.strerror or e}")
  return None


class TrainEvents:
  """The event file of a training run (RUN/tb/), as `run_steps` writes it: `row(row)` after each
  metrics row, `close()` at the end or on an interrupt. `start`: the step the run (re)starts
  from; the file, opened at the first row (a run with nothing left to train adds none), purges
  later steps of earlier files. Every call is a no-op when events are off (tensorboardX missing,
  `enabled` false: a host that writes no metrics), and a failed write turns them off with one
  warning line rather than stopping the run."""

  def __init__(self, run: str | os.PathLike, start: int, enabled: bool = True):
    self.run, self.start, self.enabled = pathlib.Path(run), int(start), enabled
    self._f: EventFile | None = None

  def row(self, row: Mapping[str, Any]) -> None:
    if self._f is None and self.enabled:
      self.enabled = False  # one try
      self._f = open_events(self.run / TB, "train", purge_step=self.start + 1)
    if self._f is None:
      return
    try:
      self._f.scalars(int(row["step"]), numbers_of(row))
      self._f.flush()
    except OSError as e:
      _warn_once(f"os:{self.run}", f"TensorBoard events in {self.run / TB} stopped: {e}")
      self._close()

  def _close(self) -> None:
    f, self._f = self._f, None
    if f is not None:
      try:
        f.close()
      except OSError:
        pass

  def close(self) -> None:
    self._close()


def write_summary(
  run: str | os.PathLike,
  step: int,
  scalars: Mapping[str, float],
  images: Mapping[str, str | os.PathLike] | None = None,
  kind: str = "eval",
) -> pathlib.Path | None:
  """An evaluation's figures as one event file in RUN/tb/: `scalars` {tag: value} and `images`
  {tag: PNG path} at `step` (the checkpoint step that was evaluated). Returns the file, or None
  where events are off (`open_events`); a missing picture is left out."""
  f = open_events(pathlib.Path(run) / TB, kind)
  if f is None:
    return None
  try:
    f.scalars(step, scalars)
    for tag, path in (images or {}).items():
      try:
        png = pathlib.Path(path).read_bytes()
        f.image(step, tag, png)
      except (OSError, ValueError):
        continue
  finally:
    f.close()
  return f.path


def write_curves(
  folder: str | os.PathLike, curves: Mapping[str, list[float]], kind: str = "curve"
) -> pathlib.Path | None:
  """Curves over an index that is not the training step (eval-video's PSNR per prediction step)
  as a run of their own in `folder`: value i of each curve at step i. The file opens with a
  SessionLog START at step 0, so an evaluation run again replaces the last one's curves."""
  f = open_events(folder, kind, purge_step=0)
  if f is None:
    return None
  try:
    n = max((len(c) for c in curves.values()), default=0)
    for i in range(n):
      f.scalars(i, {k: float(c[i]) for k, c in curves.items() if i < len(c)})
  finally:
    f.close()
  return f.path
