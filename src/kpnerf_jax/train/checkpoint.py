"""Run folders: the resolved config as JSON beside orbax checkpoints and a metrics JSONL.

A run folder is rebuilt from itself: `config.json` rebuilds the networks, `checkpoints/` holds
the orbax `CheckpointManager` steps, `metrics.jsonl` one line per logged step.
"""

from __future__ import annotations

import json
import os
import pathlib
from typing import Any

import numpy as np
import orbax.checkpoint as ocp

from kpnerf_jax._util import write_json
from kpnerf_jax.errors import KpnerfError

CONFIG = "config.json"
METRICS = "metrics.jsonl"


def read_json(path: pathlib.Path, what: str) -> Any:
  if not path.exists():
    raise KpnerfError(f"{path.parent} is not a {what}: no {path.name}")
  try:
    return json.loads(path.read_text())
  except json.JSONDecodeError as e:
    raise KpnerfError(f"{path} is not valid JSON ({e})") from None


def manager(
  run: pathlib.Path, max_to_keep: int = 2, folder: str = "checkpoints"
) -> ocp.CheckpointManager:
  opts = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
  return ocp.CheckpointManager((run / folder).absolute(), options=opts)


def save(mgr: ocp.CheckpointManager, step: int, state: Any) -> None:
  mgr.save(step, args=ocp.args.StandardSave(state))
  mgr.wait_until_finished()


def restore(
  mgr: ocp.CheckpointManager, abstract_state: Any, step: int | None = None
) -> tuple[Any, int]:
  step = mgr.latest_step() if step is None else step
  if step is None:
    raise KpnerfError(f"{mgr.directory} holds no checkpoint")
  return mgr.restore(step, args=ocp.args.StandardRestore(abstract_state)), int(step)


def read_run_config(run: pathlib.Path, kind: str) -> dict[str, Any]:
  """config.json of a run folder that must be of `kind` (train-render, train-dyn, train-vae)."""
  saved = read_json(run / CONFIG, f"{kind} run")
  if saved.get("kind") != kind:
    raise KpnerfError(f"{run} is not a {kind} run")
  return saved


def restore_run(run: pathlib.Path, abstract_state: Any, step: int | None = None) -> tuple[Any, int]:
  """The state at `step` (default the latest) of a run folder's checkpoints."""
  mgr = manager(run)
  try:
    return restore(mgr, abstract_state, step)
  finally:
    mgr.close()


def open_run(out: pathlib.Path, resolved: dict[str, Any], state: Any, resume: bool):
  """(manager, state, start step) of a run folder about to train: its resolved config written,
  the latest checkpoint restored when resuming, metric lines past that checkpoint dropped."""
  out.mkdir(parents=True, exist_ok=True)
  write_json(out / CONFIG, resolved)
  mgr = manager(out)
  start = 0
  if resume and mgr.latest_step() is not None:
    state, start = restore(mgr, state)
  truncate_metrics(out, start)
  return mgr, state, start


def truncate_metrics(run: pathlib.Path, last_step: int) -> None:
  """Drops metric lines logged after `last_step` (work lost to a kill), so a resumed run's
  curve continues from the checkpoint."""
  path = run / METRICS
  if not path.exists():
    return
  keep = [json.dumps(r, sort_keys=True) for r in _rows(path) if r["step"] <= last_step]
  tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
  tmp.write_text("".join(l + "\n" for l in keep))
  tmp.replace(path)


def append_metrics(run: pathlib.Path, row: dict[str, Any]) -> None:
  with open(run / METRICS, "a") as f:
    f.write(json.dumps(row, sort_keys=True) + "\n")


def _rows(path: pathlib.Path) -> list[dict[str, Any]]:
  """The metric rows of a JSONL file, skipping a line torn by a kill mid-write."""
  rows = []
  for line in path.read_text().splitlines():
    try:
      row = json.loads(line)
    except json.JSONDecodeError:
      continue
    if isinstance(row, dict) and "step" in row:
      rows.append(row)
  return rows


def read_metrics(run: str | os.PathLike) -> list[dict[str, Any]]:
  path = pathlib.Path(run) / METRICS
  return _rows(path) if path.exists() else []


class BestKeeper:
  """Keeps the pytree `pick(state)` of the lowest `metric` so far in RUN/`folder` (one orbax
  step), as train-dyn's and train-vae's `on_log` callback (select="best_val").

  On resume, best steps past the checkpoint resumed from are dropped (the run recomputes them)
  and the best value so far is read from the metric rows that remain, so a resumed run keeps what
  the uninterrupted one would."""

  def __init__(
    self, out: pathlib.Path, start: int, pick, metric: str = "val/loss", folder: str = "best"
  ):
    self.pick, self.metric = pick, metric
    self.mgr = manager(out, max_to_keep=1, folder=folder)
    for s in self.mgr.all_steps():
      if s > start:
        self.mgr.delete(s)
    rows = [r for r in read_metrics(out) if r["step"] <= start and metric in r]
    self.best = min((r[metric] for r in rows), default=float("inf"))

  def __call__(self, step: int, state: Any, row: dict[str, float]) -> None:
    value = row.get(self.metric, float("nan"))
    if np.isfinite(value) and value < self.best:
      self.best = value
      save(self.mgr, step, self.pick(state))

  def close(self) -> None:
    self.mgr.close()


def latest_step(run: str | os.PathLike, folder: str = "checkpoints") -> int | None:
  """The newest step in RUN/`folder` (the last checkpoint; for "best", the step whose parameters
  it keeps), or None if there is none. Reads only: opens no folder that is not there."""
  run = pathlib.Path(run)
  if not (run / folder).is_dir():
    return None
  mgr = manager(run, folder=folder)
  try:
    return mgr.latest_step()
  finally:
    mgr.close()


def restore_best(
  run: str | os.PathLike, abstract: Any, folder: str = "best"
) -> tuple[Any, int] | None:
  """(tree, step) of RUN/`folder`, or None if the run kept none."""
  run = pathlib.Path(run)
  if not (run / folder).is_dir():
    return None
  mgr = manager(run, max_to_keep=1, folder=folder)
  try:
    return None if mgr.latest_step() is None else restore(mgr, abstract)
  finally:
    mgr.close()
