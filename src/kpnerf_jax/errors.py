"""The one exception type that the CLI turns into a one-line message and exit status 2."""

from __future__ import annotations

import sys
from typing import Any, Callable


class KpnerfError(ValueError):
  """Bad input or a broken artefact (dataset, checkpoint), described in one line."""


def exit_status(prog: str, fn: Callable[..., int | None], *args: Any) -> int:
  """fn(*args)'s status (None: 0); a KpnerfError becomes '<prog>: error: <message>' on stderr
  and status 2. The CLI's verbs and the experiments/ scripts report bad input this way."""
  try:
    return fn(*args) or 0
  except KpnerfError as e:
    print(f"{prog}: error: {e}", file=sys.stderr)
    return 2
