"""The host loop every trainer shares: run folders, logging, the NaN guard, checkpoints.

The jitted step is the trainer's; this loop calls it, pulls its stats to the host every
`log_every` steps (one transfer for the lot), stops on a non-finite loss or gradient with the
last good checkpoint intact, appends a metrics row with the step rate (and the rates derived
from it), shows a progress bar, and saves an orbax checkpoint every `ckpt_every` steps and at
the end.
"""

from __future__ import annotations

import pathlib
import sys
import time
from typing import Any, Callable

import jax
import numpy as np
from tqdm.auto import tqdm

from kpnerf_jax.config import differences, fill_defaults
from kpnerf_jax.errors import KpnerfError
from kpnerf_jax.train import checkpoint as ckpt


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
) -> dict[str, Any]:
  """Runs steps start+1..end of `state, stats = step_fn(state, data)`; returns the last row.

  `per_step` {name: count}: logs `perf/<name>_per_s` = steps/s x count. `extra(state)` adds
  host values at logging steps (a validation loss, say); `on_log(step, state, row)` runs after
  each metrics row (keeping the best parameters, say); `postfix(row)` the bar's fields. Closes
  `mgr` at the end.
  """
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
  try:
    while step < end:
      state, stats = step_fn(state, data)
      step += 1
      pending.append(stats)
      if step % log_every == 0 or step == end:
        host = jax.device_get(pending)
        pending = []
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
        now = time.perf_counter()
        rate = (step - s_last) / max(now - t_last, 1e-9)
        t_last, s_last = now, step
        row = {k: float(np.mean([s[k] for s in host])) for k in host[-1]}
        if extra is not None:
          row.update({k: float(v) for k, v in jax.device_get(extra(state)).items()})
        row.update(
          {
            "step": step,
            "perf/steps_per_s": rate,
            **{f"perf/{k}_per_s": rate * n for k, n in (per_step or {}).items()},
          }
        )
        if jax.process_index() == 0:  # one writer when several hosts train together
          ckpt.append_metrics(out, row)
        if on_log is not None:
          on_log(step, state, row)
        if postfix is not None:
          bar.set_postfix(**postfix(row))
        bar.update(step - bar.n)
        if step % ckpt_every == 0 or step == end:
          ckpt.save(mgr, step, state)
          last_good = step
  finally:
    bar.close()
    mgr.close()
  return row
