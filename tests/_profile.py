"""Where the suite's time goes: wall time and XLA compilations per test and per fixture.

A pytest plugin (conftest.py registers it) that listens to JAX's monitoring events while each
fixture is set up and each test runs, and books what it hears to that fixture or test:

  compiles   XLA backend compilations (`/jax/core/compile/backend_compile_duration`; persistent
             cache hits are counted apart, as `cache_hits`)
  compile_s  their seconds, plus the seconds spent tracing to a jaxpr and lowering to MLIR

With KPNERF_TEST_PROFILE=DIR set, every pytest process writes DIR/profile-<pid>.json at its end
(`make test-profile` sets it), and

  python tests/_profile.py DIR [--top 30]

prints the most expensive items over all of them, and their sums. Compiles inside subprocesses
(the CLI's `python -m kpnerf_jax` tests) are not heard: their time shows as wall time only.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import pathlib
import sys
import time

import pytest

BACKEND = "/jax/core/compile/backend_compile_duration"
TRACE = (
  "/jax/core/compile/jaxpr_trace_duration",
  "/jax/core/compile/jaxpr_to_mlir_module_duration",
)
CACHE_HIT = "/jax/compilation_cache/cache_hits"


class Profile:
  """Per item {wall_s, compiles, compile_s, cache_hits}; the open items are a stack, since a
  fixture's setup can run inside another's or inside a test's."""

  def __init__(self):
    self.items: dict[str, dict] = {}
    self._open: list[str] = []
    self._hits = 0  # cache hits since the last backend compile event

  # --- the JAX side
  def install(self):
    from jax import monitoring

    monitoring.register_event_duration_secs_listener(self._on_duration)
    monitoring.register_event_listener(self._on_event)

  def _on_event(self, event, **_):
    if event == CACHE_HIT:
      self._hits += 1

  def _on_duration(self, event, duration, **_):
    if not self._open:
      return
    row = self.items[self._open[-1]]
    if event == BACKEND:
      if self._hits:  # this "compile" was a read from the persistent cache
        row["cache_hits"] += 1
        self._hits = 0
      else:
        row["compiles"] += 1
      row["compile_s"] += duration
    elif event in TRACE:
      row["compile_s"] += duration

  # --- the pytest side
  def begin(self, name: str, kind: str):
    self.items.setdefault(
      name, dict(kind=kind, wall_s=0.0, compiles=0, compile_s=0.0, cache_hits=0)
    )
    self._open.append(name)
    return time.perf_counter()

  @contextlib.contextmanager
  def timed(self, name: str, kind: str):
    start = self.begin(name, kind)
    try:
      yield
    finally:
      self.end(name, start)

  def end(self, name: str, start: float):
    """Closes `name`; its time is not also the time of the items open around it."""
    elapsed = time.perf_counter() - start
    self.items[name]["wall_s"] += elapsed
    self._open.remove(name)
    for outer in self._open:
      self.items[outer]["wall_s"] -= elapsed


PROFILE = Profile()


def pytest_configure(config):
  PROFILE.install()


@pytest.hookimpl(hookwrapper=True)
def pytest_fixture_setup(fixturedef, request):
  with PROFILE.timed(
    f"fixture {fixturedef.argname} ({fixturedef.baseid or 'conftest'})", "fixture"
  ):
    yield


# A test's setup, call and teardown are all its time.
@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_setup(item):
  with PROFILE.timed(item.nodeid, "test"):
    yield


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_call(item):
  with PROFILE.timed(item.nodeid, "test"):
    yield


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_teardown(item, nextitem):
  with PROFILE.timed(item.nodeid, "test"):
    yield


def pytest_sessionfinish(session, exitstatus):
  folder = os.environ.get("KPNERF_TEST_PROFILE")
  if not folder:
    return
  out = pathlib.Path(folder)
  out.mkdir(parents=True, exist_ok=True)
  tmp = out / f".profile-{os.getpid()}.json.tmp"
  maps = (
    len(pathlib.Path("/proc/self/maps").read_text().splitlines())
    if sys.platform == "linux"
    else None
  )
  record = {
    "args": sys.argv[1:],
    "worker": os.environ.get("PYTEST_XDIST_WORKER", ""),
    "memory_mappings": maps,  # against vm.max_map_count (Makefile)
    "items": PROFILE.items,
  }
  tmp.write_text(json.dumps(record, indent=1))
  tmp.rename(out / f"profile-{os.getpid()}.json")


# --------------------------------------------------------------------------- the summary


def load(folder: pathlib.Path) -> tuple[dict[str, dict], list[dict]]:
  """Every item of a profiled run, summed over its processes (a session fixture builds once per
  process), and each process's record less its items."""
  files = sorted(folder.glob("profile-*.json"))
  if not files:
    raise SystemExit(
      f"no profile-*.json in {folder}: run the suite with KPNERF_TEST_PROFILE={folder}"
    )
  items: dict[str, dict] = {}
  processes = []
  for f in files:
    record = json.loads(f.read_text())
    processes.append({k: v for k, v in record.items() if k != "items"})
    for name, row in record["items"].items():
      if name in items:
        items[name] = {k: (v + row[k] if k != "kind" else v) for k, v in items[name].items()}
      else:
        items[name] = dict(row)
  return items, processes


def summary(folder: pathlib.Path, top: int) -> dict:
  items, processes = load(folder)
  rows = sorted(items.items(), key=lambda kv: -kv[1]["wall_s"])
  return {
    "tests": sum(r["kind"] == "test" for _, r in rows),
    "fixture_setups": sum(r["kind"] == "fixture" for _, r in rows),
    "processes": len(processes),
    "wall_s": round(sum(r["wall_s"] for _, r in rows), 1),
    "compiles": sum(r["compiles"] for _, r in rows),
    "compile_s": round(sum(r["compile_s"] for _, r in rows), 1),
    "cache_reads": sum(r["cache_hits"] for _, r in rows),
    "most_memory_mappings": max(p.get("memory_mappings") or 0 for p in processes),
    "top": [
      {"item": n, **{k: round(v, 1) if isinstance(v, float) else v for k, v in r.items()}}
      for n, r in rows[:top]
    ],
  }


def render(s: dict) -> str:
  lines = [
    f"{s['tests']} tests, {s['fixture_setups']} fixture setups in {s['processes']} processes",
    f"wall {s['wall_s']:.0f} s (summed over processes); {s['compiles']} XLA compiles, "
    f"{s['compile_s']:.0f} s compiling and lowering; {s['cache_reads']} cache reads",
    f"most memory mappings in one process: {s['most_memory_mappings']}",
    "",
    f"{'wall s':>7} {'compiles':>8} {'compile s':>9}  item",
  ]
  for r in s["top"]:
    lines.append(f"{r['wall_s']:7.1f} {r['compiles']:8d} {r['compile_s']:9.1f}  {r['item']}")
  return "\n".join(lines)


def main(argv=None):
  p = argparse.ArgumentParser(description="the most expensive tests and fixtures of a profiled run")
  p.add_argument("folder", type=pathlib.Path)
  p.add_argument("--top", type=int, default=30)
  p.add_argument("--json", type=pathlib.Path, help="also write the summary here")
  a = p.parse_args(argv)
  s = summary(a.folder, a.top)
  print(render(s))
  if a.json:
    a.json.write_text(json.dumps(s, indent=1) + "\n")


if __name__ == "__main__":
  main()
