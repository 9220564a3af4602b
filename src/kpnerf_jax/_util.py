"""Small host-side helpers shared by the writers and evaluators."""

from __future__ import annotations

import contextlib
import functools
import json
import os
import pathlib
from collections.abc import Iterator
from typing import Any

import numpy as np


def enable_compilation_cache() -> None:
  """JAX's persistent compilation cache for an entry point (the CLI, the experiments/ scripts):
  MJX compiles take 10-20 s each on a CPU, and a script that trains in chunks recompiles the
  same step each chunk. KPNERF_JAX_CACHE names the folder (default ~/.cache/kpnerf_jax/jax);
  0 turns it off."""
  import jax

  path = os.environ.get(
    "KPNERF_JAX_CACHE", str(pathlib.Path.home() / ".cache" / "kpnerf_jax" / "jax")
  )
  if path and path != "0":
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


# The precision `full_precision` traces under; None leaves the caller's default (`kpnerf bench
# precision` sets it to show what the guard changes). Read at trace time.
GEOMETRY_PRECISION: str | None = "highest"


def full_precision(fn: Any) -> Any:
  """`fn` traced under full float32 matrix-product precision, whatever the caller's default.

  On recent NVIDIA GPUs JAX computes float32 matmuls at TensorFloat32 precision by default (10
  bits of mantissa): rotations and ray-geometry products then lose about three digits, enough
  to put a hit point inside its own surface (the shadow ray's 1e-4 m offset is smaller than the
  error) and to shift MJX's contacts. Geometry and physics (envs/, the raycaster, camera math)
  are wrapped in this; the learned fields' matmuls keep the default (or bfloat16 where asked).
  The scope is trace time: a jitted caller's other operations are not affected."""
  import jax

  @functools.wraps(fn)
  def wrapped(*args: Any, **kwargs: Any) -> Any:
    if GEOMETRY_PRECISION is None:
      return fn(*args, **kwargs)
    with jax.default_matmul_precision(GEOMETRY_PRECISION):
      return fn(*args, **kwargs)

  return wrapped


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[pathlib.Path]:
  """A temporary path beside `path` (same suffix, so writers that go by it still work) that is
  renamed to `path` when the block ends, and removed if it raises: every file the package writes
  goes through here, so a crash never leaves one half-written."""
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}{path.suffix}")
  try:
    yield tmp
    tmp.replace(path)
  finally:
    tmp.unlink(missing_ok=True)


def write_json(path: str | os.PathLike, obj: Any) -> None:
  """JSON through a temporary file and a rename: never half-written."""
  with atomic_path(path) as tmp:
    tmp.write_text(json.dumps(obj, indent=1, sort_keys=True) + "\n")


def tree_norm(tree: Any) -> Any:
  """The global L2 norm of a pytree (optax.tree.norm where it exists, else optax.global_norm)."""
  import optax

  fn = getattr(getattr(optax, "tree", None), "norm", None) or optax.global_norm
  return fn(tree)


def padded_chunks(n: int, chunk: int) -> Iterator[tuple[int, int, np.ndarray]]:
  """(start, count, indices) over range(n) in chunks of exactly `chunk` indices, the last one
  padded by repeating index n - 1, so one jitted function of a fixed shape serves every chunk.
  Keep the first `count` results of each."""
  chunk = min(chunk, n)
  for start in range(0, n, chunk):
    yield start, min(chunk, n - start), np.minimum(np.arange(start, start + chunk), n - 1)


def map_in_chunks(fn: Any, n: int, chunk: int, inputs: Any, progress: Any = None) -> Any:
  """`fn` over the first axis of the arrays `inputs` (a pytree of host arrays of length n) in
  chunks of exactly `chunk` rows (the last padded, `padded_chunks`), so one jitted `fn` of a fixed
  shape serves any n; the outputs (a pytree) come back as host arrays of length n. `progress`: a
  tqdm-like bar to update by the rows done."""
  import jax

  parts = []
  for _, count, idx in padded_chunks(n, chunk):
    out = fn(jax.tree.map(lambda a: a[idx], inputs))
    parts.append(jax.tree.map(lambda a: np.asarray(a)[:count], out))
    if progress is not None:
      progress.update(count)
  return jax.tree.map(lambda *a: np.concatenate(a), *parts)


def write_text(path: str | os.PathLike, text: str) -> None:
  """A text file through a temporary file and a rename."""
  with atomic_path(path) as tmp:
    tmp.write_text(text)


def provenance() -> dict[str, Any]:
  """Where a result came from: git commit, device, versions and time (for results JSON).

  The commit is $KPNERF_GIT_COMMIT if set (a copy of the tree without its git history), else the
  checkout's HEAD; `git_dirty` says whether tracked files then differed from HEAD (None where
  git could not tell), so a result from uncommitted code is not credited to its parent commit."""
  import datetime
  import platform
  import subprocess

  import jax

  commit, dirty = os.environ.get("KPNERF_GIT_COMMIT"), None
  if not commit:
    here = pathlib.Path(__file__).parent
    try:
      commit = (
        subprocess.run(
          ["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10, cwd=here
        ).stdout.strip()
        or "unknown"
      )
      if commit != "unknown":
        code = subprocess.run(
          ["git", "diff", "--quiet", "HEAD", "--"], capture_output=True, timeout=30, cwd=here
        ).returncode
        dirty = {0: False, 1: True}.get(code)
    except (OSError, subprocess.SubprocessError):
      commit = "unknown"
  dev = jax.devices()[0]
  return {
    "git_commit": commit,
    "git_dirty": dirty,
    "device": getattr(dev, "device_kind", dev.platform),
    "device_count": jax.device_count(),
    "platform": dev.platform,
    "jax": jax.__version__,
    "python": platform.python_version(),
    "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
  }


def repo_relative(path: str | os.PathLike) -> str:
  """`path` relative to the current directory when it lies under it, else as given (a str).

  Results JSON that may be committed (under experiments/results) record their paths this way,
  so they name `runs/reproduce/...` rather than the absolute path of the machine that made them.
  Symbolic links are not resolved; `..` is."""
  text = os.fspath(path)
  here = pathlib.Path.cwd()
  full = pathlib.Path(os.path.normpath(here / text))
  try:
    return full.relative_to(here).as_posix()
  except ValueError:
    return text


def repo_relative_fields(
  result: dict[str, Any], keys=("run", "dyn", "data", "grid", "strip", "gif")
) -> dict[str, Any]:
  """`result` with the path fields `keys` (where present and not None) made `repo_relative`."""
  return result | {k: repo_relative(result[k]) for k in keys if result.get(k) is not None}


def rewrite_prefixes(text: str, rename: dict[str, str]) -> str:
  """`text` (a results JSON's) with each path prefix OLD of `rename` written as its NEW: a run
  folder of the machine that made it (outside the repository) named as a relative one."""
  for old, new in rename.items():
    text = text.replace(old, new)
  return text


def renamed_prefixes(rename: dict[str, str]) -> list[str]:
  """What `rewrite_prefixes` did, said without an absolute path (a results JSON records none):
  "NEW (was OLD without its leading slash)"."""
  return [f"{new} (was {old.lstrip('/')})" for old, new in rename.items()]


def command_line(script: str, argv: list[str]) -> str:
  """The command that ran `script` with `argv`, absolute paths under the current directory
  written relative to it (for the `command` field of a results JSON)."""
  return " ".join(["python", script, *(repo_relative(a) if a.startswith("/") else a for a in argv)])
