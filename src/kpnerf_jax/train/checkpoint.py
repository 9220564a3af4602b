"""Run folders: the resolved config as JSON beside orbax checkpoints and a metrics JSONL.

A run folder is rebuilt from itself: `config.json` rebuilds the networks, `checkpoints/` holds
the orbax `CheckpointManager` steps, `metrics.jsonl` one line per logged step.

An orbax step (`StandardSave` of one pytree) is a folder `checkpoints/<step>/` holding
`_CHECKPOINT_METADATA` and `commit_success.txt`, and the item folder `default/`: `_METADATA`
(the tree), `_sharding`, `manifest.ocdbt`, `array_metadatas/` and the array data in `d/` and
`ocdbt.process_<i>/`. Orbax writes a step into `<step>.orbax-checkpoint-tmp*` and renames it
when it is complete, so a save cut off half-way is never listed as a step. What a kill, a full
disk or a copy can still break, the files of a listed step, is checked against `checksums.json`
in the same folder: the size and sha256 of every file of every step, recorded after each save.
A step is *intact* when every file recorded for it is there with its size and sha256 (steps
saved before the record existed: when its item folder, `_METADATA` and `manifest.ocdbt` are there
and readable and no data file is empty), and it restores. A damaged step is reported in one line
that names the step and the file; `--resume` falls back to the newest intact step (see
`open_run`), and nothing is deleted.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import pathlib
import re
import sys
import warnings
from typing import Any

import numpy as np
import orbax.checkpoint as ocp

from kpnerf_jax._util import write_json, write_text
from kpnerf_jax.errors import KpnerfError, one_line

CONFIG = "config.json"
METRICS = "metrics.jsonl"
CHECKSUMS = "checksums.json"  # in each checkpoint folder: {step: {file: [size, sha256]}}
DAMAGED = "damaged"  # RUN/damaged/<folder>-<step>: damaged steps moved aside by a resume
ITEM = "default"  # the item folder of a StandardSave step


def read_json(path: pathlib.Path, what: str) -> Any:
  if not path.exists():
    raise KpnerfError(f"{path.parent} is not a {what}: no {path.name}")
  try:
    return json.loads(path.read_text())
  except (json.JSONDecodeError, UnicodeDecodeError) as e:
    raise KpnerfError(f"{path} is not valid JSON ({e})") from None
  except OSError as e:
    raise KpnerfError(f"{path} cannot be read ({e.strerror})") from None


def manager(
  run: pathlib.Path, max_to_keep: int = 2, folder: str = "checkpoints", read_only: bool = False
) -> ocp.CheckpointManager:
  """The orbax manager of RUN/`folder`; `read_only` for the loaders: it creates no folder (one
  that is not there stays absent) and is never asked to save or delete."""
  opts = ocp.CheckpointManagerOptions(
    max_to_keep=None if read_only else max_to_keep, create=not read_only
  )
  with quiet_orbax():  # it reads every step's metadata, and logs the broken ones
    return ocp.CheckpointManager((pathlib.Path(run) / folder).absolute(), options=opts)


# --------------------------------------------------------------------------- integrity


def _sha256(path: pathlib.Path) -> str:
  h = hashlib.sha256()
  with open(path, "rb") as f:
    for block in iter(lambda: f.read(1 << 22), b""):
      h.update(block)
  return h.hexdigest()


def _step_files(step_dir: pathlib.Path) -> dict[str, list]:
  """{path relative to the step folder: [size, sha256]} of every file of a step."""
  return {
    p.relative_to(step_dir).as_posix(): [p.stat().st_size, _sha256(p)]
    for p in sorted(step_dir.rglob("*"))
    if p.is_file()
  }


def _read_checksums(folder: pathlib.Path) -> dict[str, Any]:
  try:
    record = json.loads((folder / CHECKSUMS).read_text())
  except (OSError, ValueError):
    return {}
  return record if isinstance(record, dict) else {}


def _record_checksums(folder: pathlib.Path, step: int, steps: list[int]) -> None:
  """Adds `step`'s files to FOLDER/checksums.json and drops steps no longer in `steps`."""
  record = {k: v for k, v in _read_checksums(folder).items() if k.isdigit() and int(k) in steps}
  record[str(step)] = _step_files(folder / str(step))
  write_json(folder / CHECKSUMS, record)


def check_step(folder: pathlib.Path, step: int) -> str | None:
  """What is wrong with step `step` of the checkpoint folder `folder`, naming the file (None if
  it looks intact). Reads the files, writes nothing; `restore` then tries the arrays."""
  folder = pathlib.Path(folder)
  step_dir = folder / str(step)
  if not step_dir.is_dir():
    return f"{step_dir.name}/ is missing"
  item = step_dir / ITEM
  if not item.is_dir():
    return f"its item folder {ITEM}/ is missing"
  recorded = _read_checksums(folder).get(str(step))
  if isinstance(recorded, dict) and recorded:
    for name, entry in sorted(recorded.items()):
      path = step_dir / name
      if not path.is_file():
        return f"{name} is missing"
      try:
        size, sha = int(entry[0]), str(entry[1])
      except (TypeError, ValueError, IndexError):
        continue  # a record torn by hand: fall through to the next file
      if path.stat().st_size != size:
        return f"{name} has {path.stat().st_size} bytes, {size} when saved"
      if _sha256(path) != sha:
        return f"{name} differs from what was saved (checksum mismatch)"
    return None
  # A step saved before checksums were recorded: what orbax needs to find the arrays.
  for name in ("_CHECKPOINT_METADATA", f"{ITEM}/_METADATA"):
    path = step_dir / name
    if not path.exists():
      if name == "_CHECKPOINT_METADATA":
        continue  # orbax restores without it
      return f"{name} is missing"
    try:
      if not isinstance(json.loads(path.read_text()), dict):
        raise ValueError
    except (OSError, ValueError):
      return f"{name} is not valid JSON (truncated?)"
  manifest = item / "manifest.ocdbt"
  ocdbt = json.loads((item / "_METADATA").read_text()).get("use_ocdbt", True)
  if ocdbt and (not manifest.is_file() or manifest.stat().st_size == 0):
    return f"{ITEM}/manifest.ocdbt is {'empty' if manifest.is_file() else 'missing'}"
  for path in sorted(item.rglob("*")):
    if path.is_file() and path.stat().st_size == 0 and "/d/" in path.as_posix():
      return f"{path.relative_to(step_dir).as_posix()} is empty"
  return None


def steps_of(folder: pathlib.Path) -> list[int]:
  """The steps orbax lists in a checkpoint folder (folders named by a number), oldest first.
  Reads only."""
  folder = pathlib.Path(folder)
  if not folder.is_dir():
    return []
  return sorted(int(p.name) for p in folder.iterdir() if p.is_dir() and p.name.isdigit())


@contextlib.contextmanager
def quiet_orbax():
  """Keeps orbax's failure chatter (absl log lines, 'Exception ignored in coroutine' reports of
  its reader tasks) off stderr while a restore runs, and its stragglers' reports after it (see
  `_mute_orbax_stragglers`); the caller reports a failure in one line."""
  _mute_orbax_stragglers()
  log = logging.getLogger("absl")
  level, hook = log.level, sys.unraisablehook
  log.setLevel(logging.CRITICAL)
  sys.unraisablehook = lambda *_: None
  try:
    yield
  finally:
    log.setLevel(level)
    sys.unraisablehook = hook


def _is_orbax_straggler(report: Any) -> bool:
  """Whether an unraisable-exception report (or an asyncio log record) is about one of orbax's
  array reads left running by a failed restore."""
  if isinstance(report, logging.LogRecord):
    text = report.getMessage().lower()  # the future's repr, with its exception's message
    return "never retrieved" in text and any(m in text for m in ("orbax", "tensorstore", "ocdbt"))
  code = getattr(report.object, "cr_code", None)
  if code is not None:
    return "orbax" in code.co_filename
  # tensorstore's callback of a finished read, on the event loop orbax has closed meanwhile
  return report.object is None and str(report.exc_value) == "Event loop is closed"


class _StragglerFilter(logging.Filter):
  def filter(self, record: logging.LogRecord) -> bool:
    return not _is_orbax_straggler(record)


def _mute_orbax_stragglers() -> None:
  """After a failed restore, orbax's other array reads of the step go on in the background and
  fail one by one over the next seconds, each reported as an 'Exception ignored in: <coroutine
  _read_array_index_and_device_put>', an asyncio 'Task exception was never retrieved' with a
  TensorStore spec hundreds of lines long, tensorstore's 'Event loop is closed' or a 'coroutine
  was never awaited' warning. The caller has already said in one line what is wrong, so once a
  restore has begun this process drops those reports (and only those). Idempotent."""
  log = logging.getLogger("asyncio")
  if not any(isinstance(f, _StragglerFilter) for f in log.filters):
    log.addFilter(_StragglerFilter())
    warnings.filterwarnings(
      "ignore", "coroutine '_read_array_index_and_device_put' was never awaited", RuntimeWarning
    )
  hook = sys.unraisablehook
  if getattr(hook, "_drops_orbax_stragglers", False):
    return

  def drop_stragglers(report: Any) -> None:
    if not _is_orbax_straggler(report):
      hook(report)

  drop_stragglers._drops_orbax_stragglers = True  # type: ignore[attr-defined]
  sys.unraisablehook = drop_stragglers


def _failure(e: BaseException, step_dir: pathlib.Path) -> str:
  """One line about a failed restore: the file orbax could not read, or the array, where its
  message names one."""
  text = str(e)
  base = str(step_dir.absolute())
  for f in reversed(re.findall(r'local file "([^"]+)"', text)):  # the innermost file named
    if f.startswith(base):
      return f"{f[len(base) :].strip('/') or ITEM + '/'} could not be read"
  arrays = re.findall(r"'path': '([^'/][^']*)/'", text)  # the array's key in the OCDBT store
  if arrays:
    return f"array {arrays[-1]} in {ITEM}/ could not be read"
  first = one_line(text.split("See full")[0])
  return f"{ITEM}/ could not be read ({type(e).__name__}: {first[:160]})"


def _try_restore(
  mgr: ocp.CheckpointManager, abstract_state: Any, step: int
) -> tuple[Any, str | None]:
  """(state, None) of an intact step, or (None, what is wrong with it)."""
  folder = pathlib.Path(mgr.directory)
  problem = check_step(folder, step)
  if problem is not None:
    return None, problem
  try:
    with quiet_orbax():
      return mgr.restore(step, args=ocp.args.StandardRestore(abstract_state)), None
  except Exception as e:  # orbax and tensorstore raise bare Exceptions
    return None, _failure(e, folder / str(step))


def restore(
  mgr: ocp.CheckpointManager, abstract_state: Any, step: int | None = None
) -> tuple[Any, int]:
  """The state at `step` (default the latest) of `mgr`'s folder, after `check_step`; a damaged
  step is a one-line KpnerfError naming the step and the file."""
  folder = pathlib.Path(mgr.directory)
  step = mgr.latest_step() if step is None else step
  if step is None:
    raise KpnerfError(f"{folder} holds no checkpoint")
  state, problem = _try_restore(mgr, abstract_state, step)
  if problem is not None:
    raise KpnerfError(f"checkpoint step {step} in {folder} is damaged: {problem}")
  return state, int(step)


def save(mgr: ocp.CheckpointManager, step: int, state: Any) -> None:
  """Saves `state` as `step`, waits for it, and records the checksums of its files."""
  import jax

  mgr.save(step, args=ocp.args.StandardSave(state))
  mgr.wait_until_finished()
  folder = pathlib.Path(mgr.directory)
  if jax.process_index() == 0 and (folder / str(step)).is_dir():
    _record_checksums(folder, step, [int(s) for s in mgr.all_steps()])


def _move_aside(run: pathlib.Path, folder: pathlib.Path, step: int) -> pathlib.Path:
  """Moves a damaged step out of the folder orbax lists (so the step can be saved again);
  returns where it went. Nothing is deleted."""
  dest_dir = run / DAMAGED
  dest_dir.mkdir(exist_ok=True)
  dest = dest_dir / f"{folder.name}-{step}"
  n = 1
  while dest.exists():
    dest, n = dest_dir / f"{folder.name}-{step}.{n}", n + 1
  (folder / str(step)).rename(dest)
  return dest


def restore_intact(
  run: pathlib.Path, mgr: ocp.CheckpointManager, abstract_state: Any
) -> tuple[Any, int, str | None]:
  """(state, step, note) of the newest intact step of `mgr`'s folder, for a resume. Newer damaged
  steps are moved to RUN/damaged/ (orbax would not save those steps again over them) and `note`
  says so in one line; with no intact step the run starts again from step 0 (state unchanged)."""
  import jax

  folder = pathlib.Path(mgr.directory)
  damaged, state, got = [], abstract_state, 0
  for step in reversed(steps_of(folder)):
    restored, problem = _try_restore(mgr, abstract_state, step)
    if problem is None:
      state, got = restored, step
      break
    damaged.append((step, problem))
  if not damaged:
    return state, got, None
  if jax.process_index() == 0:
    for step, _ in damaged:
      _move_aside(run, folder, step)
  with quiet_orbax():
    mgr.reload()
  what = "; ".join(f"step {s}: {p}" for s, p in damaged)
  steps = "step" if len(damaged) == 1 else "steps"
  return (
    state,
    got,
    f"damaged checkpoint {steps} in {folder} ({what}) moved to {run / DAMAGED}; "
    + (f"resuming from step {got}" if got else "no intact step left: starting again from step 0"),
  )


# --------------------------------------------------------------------------- run folders


def read_run_config(run: pathlib.Path, kind: str) -> dict[str, Any]:
  """config.json of a run folder that must be of `kind` (train-render, train-dyn, train-vae)."""
  run = pathlib.Path(run)
  if not run.is_dir():
    raise KpnerfError(f"{run} is not a folder")
  saved = read_json(run / CONFIG, f"{kind} run")
  if not isinstance(saved, dict) or saved.get("kind") != kind:
    raise KpnerfError(f"{run} is not a {kind} run")
  if not isinstance(saved.get("config"), dict):
    raise KpnerfError(f"{run / CONFIG} has no config: not a complete {kind} run")
  return saved


def rebuild_config(cls: type, saved: dict[str, Any], run: pathlib.Path) -> Any:
  """`from_dict(cls, saved['config'])`, a config.json whose fields do not fit `cls` refused in one
  line."""
  from kpnerf_jax.config import from_dict

  try:
    return from_dict(cls, saved["config"])
  except (TypeError, ValueError, KeyError, AttributeError) as e:
    raise KpnerfError(f"{pathlib.Path(run) / CONFIG} does not hold a valid config ({e})") from None


def restore_run(run: pathlib.Path, abstract_state: Any, step: int | None = None) -> tuple[Any, int]:
  """The state at `step` (default the latest) of a run folder's checkpoints."""
  run = pathlib.Path(run)
  if not steps_of(run / "checkpoints"):
    raise KpnerfError(f"{run} holds no checkpoint (no step in {run / 'checkpoints'})")
  mgr = manager(run, read_only=True)
  try:
    return restore(mgr, abstract_state, step)
  finally:
    mgr.close()


def check_run(run: str | os.PathLike, kinds: tuple[str, ...], flag: str) -> dict[str, Any]:
  """The saved config of a run folder given as `flag` (--run, --dyn) that must be of one of
  `kinds` and hold an intact newest checkpoint (the one the loaders restore; train-dyn and
  train-vae runs that select the best validation step: that one). Reads only; no JAX."""
  run = pathlib.Path(run)
  if not run.is_dir():
    raise KpnerfError(f"{flag} {run} is not a folder")
  if not (run / CONFIG).exists():
    raise KpnerfError(f"{flag} {run} is not a {' or '.join(kinds)} run: no {CONFIG}")
  saved = read_json(run / CONFIG, " or ".join(kinds) + " run")
  if not isinstance(saved, dict) or saved.get("kind") not in kinds:
    raise KpnerfError(f"{flag} {run} is not a {' or '.join(kinds)} run")
  if not isinstance(saved.get("config"), dict):
    raise KpnerfError(f"{flag}: {run / CONFIG} has no config: not a complete {saved['kind']} run")
  folder = "checkpoints"
  if saved["config"].get("select") == "best_val" and steps_of(run / "best"):
    folder = "best"
  steps = steps_of(run / folder)
  if not steps:
    raise KpnerfError(f"{flag} {run} holds no checkpoint (no step in {run / folder})")
  problem = check_step(run / folder, steps[-1])
  if problem is not None:
    raise KpnerfError(
      f"{flag}: checkpoint step {steps[-1]} in {run / folder} is damaged: {problem}"
    )
  return saved


def open_run(out: pathlib.Path, resolved: dict[str, Any], state: Any, resume: bool):
  """(manager, state, start step) of a run folder about to train: its resolved config written,
  the newest intact checkpoint restored when resuming (damaged newer steps moved aside, said on
  stderr in one line), metric lines past that checkpoint dropped."""
  out.mkdir(parents=True, exist_ok=True)
  write_json(out / CONFIG, resolved)
  mgr = manager(out)
  start = 0
  if resume and steps_of(out / "checkpoints"):
    state, start, note = restore_intact(out, mgr, state)
    if note:
      print(f"warning: {note}", file=sys.stderr, flush=True)
  truncate_metrics(out, start)
  return mgr, state, start


def truncate_metrics(run: pathlib.Path, last_step: int, partial: bool = True) -> None:
  """Drops metric lines logged after `last_step` (work lost to a kill), so a resumed run's
  curve continues from the checkpoint; without `partial`, also the rows of a stopped run's last
  partial window (once a resumed run has folded them into its next row)."""
  path = run / METRICS
  if not path.exists():
    return
  keep = [
    json.dumps(r, sort_keys=True)
    for r in _rows(path)
    if r["step"] <= last_step and (partial or "partial" not in r)
  ]
  write_text(path, "".join(l + "\n" for l in keep))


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
  """The metric rows of a run, oldest first. A run stopped by a signal between logging steps
  ends in a row with `partial`: the number of steps its means cover (folded into the next row
  when the run resumes)."""
  path = pathlib.Path(run) / METRICS
  return _rows(path) if path.exists() else []


class BestKeeper:
  """Keeps the pytree `pick(state)` of the lowest `metric` so far in RUN/`folder` (one orbax
  step), as train-dyn's and train-vae's `on_log` callback (select="best_val").

  On resume, best steps past the checkpoint resumed from are dropped (the run recomputes them)
  and the best value so far is read from the metric rows that remain, so a resumed run keeps what
  the uninterrupted one would. A damaged best step is moved aside (stderr says so) and the next
  logged row is kept as the best."""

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
    kept = steps_of(out / folder)
    problem = check_step(out / folder, kept[-1]) if kept else None
    if problem is not None:
      dest = _move_aside(out, out / folder, kept[-1])
      with quiet_orbax():
        self.mgr.reload()
      self.best = float("inf")
      print(
        f"warning: the kept best step {kept[-1]} in {out / folder} is damaged ({problem}); "
        f"moved to {dest}, the next logged step becomes the best",
        file=sys.stderr,
        flush=True,
      )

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
  steps = steps_of(pathlib.Path(run) / folder)
  return steps[-1] if steps else None


def restore_best(
  run: str | os.PathLike, abstract: Any, folder: str = "best"
) -> tuple[Any, int] | None:
  """(tree, step) of RUN/`folder`, or None if the run kept none."""
  run = pathlib.Path(run)
  if not steps_of(run / folder):
    return None
  mgr = manager(run, folder=folder, read_only=True)
  try:
    return restore(mgr, abstract)
  finally:
    mgr.close()
