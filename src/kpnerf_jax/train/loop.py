"""The host loop every trainer shares: run folders, logging, the NaN guard, checkpoints.

The jitted step is the trainer's; this loop calls it, pulls its stats to the host every
`log_every` steps (one transfer for the lot), stops on a non-finite loss or gradient with the
last good checkpoint intact, appends a metrics row with the step rate (and the rates derived
from it), shows a progress bar, and saves an orbax checkpoint every `ckpt_every` steps and at
the end. SIGTERM or SIGINT (`StopSignals`) stops it after the step under way: checkpoint, a
metrics row, then `Interrupted`; `--resume` continues as if nothing had happened. Each metrics row
also goes to the run's TensorBoard events in RUN/tb/ (`tb.TrainEvents`).
"""

from __future__ import annotations

import os
import pathlib
import signal
import sys
import threading
import time
from typing import Any, Callable

import jax
import numpy as np
from tqdm.auto import tqdm

from kpnerf_jax.config import differences, fill_defaults
from kpnerf_jax.errors import Interrupted, KpnerfError
from kpnerf_jax.train import checkpoint as ckpt
from kpnerf_jax.train import tb


class StopSignals:
  """While active, SIGTERM and SIGINT only ask the holder to stop: `requested` turns true, and the
  holder finishes its piece of work, saves it and raises `interrupted()`. A second signal acts as
  the handler before would have (SIGINT: KeyboardInterrupt; SIGTERM: the process ends). Signals
  that were ignored stay ignored; the previous handlers come back on exit. Off the main thread,
  or in a multi-host JAX run (where hosts would stop at different steps), it installs nothing.

      with StopSignals() as stop:
        for item in work:
          ...
          if stop.requested:
            save(...)
            raise stop.interrupted("after item 3; pass --resume to continue")
  """

  SIGNALS = (signal.SIGTERM, signal.SIGINT)

  def __init__(self, enabled: bool = True):
    self.enabled = enabled
    self.signum: int | None = None
    self._previous: dict[int, Any] = {}

  def __enter__(self) -> "StopSignals":
    self.signum = None
    if not self.enabled or threading.current_thread() is not threading.main_thread():
      return self
    if jax.process_count() > 1:
      return self
    for s in self.SIGNALS:
      previous = signal.getsignal(s)
      if previous is signal.SIG_IGN:
        continue
      self._previous[s] = previous
      signal.signal(s, self._handle)
    return self

  def _handle(self, signum: int, frame: Any) -> None:
    if self.signum is None:
      self.signum = signum
      return
    previous = self._previous.get(signum, signal.SIG_DFL)
    self._restore()
    if callable(previous):
      previous(signum, frame)
    else:  # SIG_DFL, or None (a handler not installed from Python): the default action
      signal.signal(signum, signal.SIG_DFL)
      os.kill(os.getpid(), signum)

  def _restore(self) -> None:
    for s, h in self._previous.items():
      signal.signal(s, h if h is not None else signal.SIG_DFL)
    self._previous = {}

  def __exit__(self, *exc: Any) -> None:
    self._restore()

  @property
  def requested(self) -> bool:
    return self.signum is not None

  @property
  def name(self) -> str:
    return signal.Signals(self.signum).name if self.signum is not None else ""

  def interrupted(self, what: str, hint: str = "") -> Interrupted:
    """The exception to raise once the work is saved: 'stopped by SIGTERM <what>; <hint>'."""
    return Interrupted(f"stopped by {self.name} {what}", int(self.signum or 0), hint)


def check_run_folder(
  out: pathlib.Path,
  resume: bool,
  resolved: dict[str, Any] | None = None,
  config_cls: type | None = None,
) -> None:
  """A fresh run needs an empty folder; a resumed one a folder holding a run (of this very config,
  when `resolved` is given; with `config_cls`, fields the saved config lacks take their defaults)."""
  has_run = (out / ckpt.CONFIG).exists()
  if resume:
    if not has_run:
      raise KpnerfError(f"--resume: {out} holds no run to resume")
    if resolved is None:
      return
    saved = ckpt.read_json(out / ckpt.CONFIG, "run folder")
    if config_cls is not None and isinstance(saved.get("config"), dict):
      saved = {**saved, "config": fill_defaults(config_cls, saved["config"])}
    if saved != resolved:
      changed = differences(saved, resolved)
      shown = ", ".join(changed[:4]) + (f" and {len(changed) - 4} more" if len(changed) > 4 else "")
      raise KpnerfError(f"--resume: the config differs from the run's ({shown})")
  elif out.exists() and any(out.iterdir()):
    raise KpnerfError(
      f"run folder {out} exists; pass --resume to continue it or choose another --out"
    )


def run_steps(
  step_fn: Callable,
  state: Any,
  data: Any,
  *,
  out: pathlib.Path,
  mgr: Any,
  start: int,
  end: int,
  total: int,
  log_every: int,
  ckpt_every: int,
  desc: str,
  progress: bool = True,
  per_step: dict[str, float] | None = None,
  postfix: Callable[[dict], dict] | None = None,
  extra: Callable[[Any], dict] | None = None,
  on_log: Callable[[int, Any, dict], None] | None = None,
  steps_per_call: int = 1,
) -> dict[str, Any]:
  """Runs steps start+1..end of `state, stats = step_fn(state, data)`; returns the last row.

  `steps_per_call` N > 1: each call runs N steps and returns each statistic of every one of
  them stacked, (N,) in step order (`train.render.make_train_step`); the rows, the NaN guard,
  the checkpoints and a stop by signal are then those of N calls of one step, at the end of a
  call. start, end, log_every and ckpt_every must be multiples of N (a KpnerfError otherwise).

  `per_step` {name: count}: logs `perf/<name>_per_s` = steps/s x count. `extra(state)` adds
  host values at logging steps (a validation loss, say); `on_log(step, state, row)` runs after
  each metrics row (keeping the best parameters, say); `postfix(row)` the bar's fields. Closes
  `mgr` at the end. Every full metrics row is also a TensorBoard event in RUN/tb/, flushed with
  it; the event file of a run resumed at `start` purges the earlier files' steps after `start`.

  SIGTERM or SIGINT stops the loop once the step under way is done: the steps since the last
  metrics row go into a row marked `partial` (their count; means of the step statistics only, no
  `extra` and no `on_log`, which belong to logging steps), a checkpoint is saved, and
  `Interrupted` is raised. A run resumed from that checkpoint folds the partial row into its
  next row and drops it, so its metrics and parameters equal the uninterrupted run's.
  """
  n = steps_per_call
  named = {"start": start, "end": end, "log_every": log_every, "ckpt_every": ckpt_every}
  for name, v in named.items():
    if v % n:
      mgr.close()  # as at the end of the loop: the caller handed it over
      raise KpnerfError(f"steps_per_call {n} must divide {name} ({v})")
  bar = tqdm(
    total=total,
    initial=start,
    desc=desc,
    unit="step",
    disable=not progress,
    file=sys.stderr,
    dynamic_ncols=True,
  )
  last_good, row, pending, step = start, {}, [], start
  t_last, s_last = time.perf_counter(), start
  n_prev, prev = _partial_window(out, start, log_every)
  writer = jax.process_index() == 0  # one writer when several hosts train together
  events = tb.TrainEvents(out, start, enabled=writer)
  try:
    with StopSignals() as stop:
      while step < end:
        state, stats = step_fn(state, data)
        step += n
        pending.append(stats)
        stopping = stop.requested
        log_now = step % log_every == 0 or step == end
        if not (log_now or stopping):
          continue
        host = jax.device_get(pending)
        pending = []
        if n > 1:  # each call's stacked statistics, one dict a step
          host = [{k: v[i] for k, v in s.items()} for s in host for i in range(n)]
        # The loss is computed before each update, the gradient norm from the same step: both
        # finite means the update that followed was finite too.
        finite = np.array(
          [np.isfinite(s["train/loss"]) and np.isfinite(s["train/grad_norm"]) for s in host]
        )
        if not np.all(finite):
          bad = step - len(host) + int(np.argmin(finite))
          raise KpnerfError(
            f"non-finite loss or gradient at step {bad + 1}; training stopped, the last "
            f"good checkpoint (step {last_good}) is intact in {out / 'checkpoints'}"
          )
        means = {k: _mean([s[k] for s in host], n_prev, prev.get(k)) for k in host[-1]}
        if log_now:
          now = time.perf_counter()
          rate = (step - s_last) / max(now - t_last, 1e-9)
          t_last, s_last = now, step
          row = means
          if extra is not None:
            row.update({k: float(v) for k, v in jax.device_get(extra(state)).items()})
          row.update(
            {
              "step": step,
              "perf/steps_per_s": rate,
              **{f"perf/{k}_per_s": rate * n for k, n in (per_step or {}).items()},
            }
          )
          if writer:
            if n_prev:  # the stopped run's partial row is in this one now
              ckpt.truncate_metrics(out, step - 1, partial=False)
            ckpt.append_metrics(out, row)
            events.row(row)
          n_prev, prev = 0, {}
          if on_log is not None:
            on_log(step, state, row)
          if postfix is not None:
            bar.set_postfix(**postfix(row))
          bar.update(step - bar.n)
        elif writer:  # stopping between logging steps
          ckpt.append_metrics(out, {**means, "step": step, "partial": n_prev + len(host)})
        if step % ckpt_every == 0 or step == end or stopping:
          ckpt.save(mgr, step, state)
          last_good = step
        if stopping:
          raise stop.interrupted(
            f"after step {step} of {total}; its checkpoint is in {out / 'checkpoints'}",
            "the same command with --resume continues",
          )
  finally:
    bar.close()
    events.close()
    mgr.close()
  return row


def _mean(values: list, n_prev: int, prev: float | None) -> float:
  """The mean of a logging window's values; with `n_prev` earlier steps of mean `prev` (the
  partial row of a stopped run), the mean over all of them."""
  if not n_prev or prev is None:
    return float(np.mean(values))
  return float((n_prev * prev + np.sum(np.asarray(values, np.float64))) / (n_prev + len(values)))


def _partial_window(out: pathlib.Path, start: int, log_every: int) -> tuple[int, dict]:
  """(steps, means) of the partial metrics row that a run stopped at `start` between logging
  steps wrote; (0, {}) for a start on a logging step."""
  if start % log_every == 0:
    return 0, {}
  for r in reversed(ckpt.read_metrics(out)):
    if r["step"] == start and "partial" in r:
      return int(r["partial"]), {k: v for k, v in r.items() if k not in ("step", "partial")}
  return 0, {}
