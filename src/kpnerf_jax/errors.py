"""The exceptions that the CLI turns into one line: bad input (exit status 2) and a run stopped by
a signal after saving its work (exit status 128 + the signal's number)."""

from __future__ import annotations

import logging
import os
import sys
from typing import Any, Callable, NoReturn


class KpnerfError(ValueError):
  """Bad input or a broken artefact (dataset, checkpoint), described in one line."""


class Interrupted(Exception):
  """A run that a signal (SIGTERM, SIGINT) stopped at a step boundary after writing its
  checkpoint: `detail` what was saved, `hint` how to go on; `status` is the shell's code for that
  signal (143 for SIGTERM, 130 for SIGINT)."""

  def __init__(self, detail: str, signum: int, hint: str = ""):
    super().__init__(f"{detail}; {hint}" if hint else detail)
    self.detail, self.signum, self.hint = detail, signum, hint

  @property
  def status(self) -> int:
    return 128 + int(self.signum)


def one_line(message: Any) -> str:
  """`message` with its line breaks and runs of spaces folded into single spaces."""
  return " ".join(str(message).split())


def exit_status(prog: str, fn: Callable[..., int | None], *args: Any) -> int:
  """fn(*args)'s status (None: 0); a KpnerfError becomes '<prog>: error: <message>' on stderr
  and status 2, an Interrupted '<prog>: <message>' and 128 + its signal. The CLI's verbs and the
  experiments/ scripts report bad input this way."""
  try:
    return fn(*args) or 0
  except KpnerfError as e:
    print(f"{prog}: error: {one_line(e)}", file=sys.stderr)
    return 2
  except Interrupted as e:
    print(f"{prog}: {one_line(e)}", file=sys.stderr)
    return e.status


def end_process(status: int) -> NoReturn:
  """Ends a command-line process (`kpnerf`, an experiments/ script) with `status`. After bad input
  (status 2) the process ends at once, once logging, stdout and stderr are flushed, so the
  one-line message is the last thing it prints: a damaged checkpoint leaves orbax's unfinished
  reads on tensorstore's threads, whose tracebacks ('Event loop is closed', 'Task exception was
  never retrieved') would otherwise fill stderr during interpreter shutdown. Nothing of ours is
  pending by then: the verb's context managers have closed, and outputs are written to a
  temporary path and renamed, so none is left half-written."""
  if status != 2:
    sys.exit(status)
  logging.shutdown()
  for stream in (sys.stdout, sys.stderr):
    try:
      stream.flush()
    except (OSError, ValueError):  # a closed pipe, a closed stream
      pass
  os._exit(status)
