"""The suite's own profiler (tests/_profile.py): compiles are booked to the item open when JAX
reports them, a nested item's time is not its parent's, and the summary sums processes."""

import json

import time

import jax
import jax.numpy as jnp
import numpy as np

import _profile


def test_compiles_go_to_the_innermost_open_item_and_the_summary_sums_processes(tmp_path):
  prof = _profile.Profile()
  prof.install()
  x, y = np.arange(7.0, dtype=np.float32), np.arange(5.0, dtype=np.float32)
  t0 = time.perf_counter()
  outer = prof.begin("test a", "test")
  inner = prof.begin("fixture f", "fixture")
  jax.jit(lambda x: jnp.sin(x) * 3.0 + 1.0)(x).block_until_ready()
  time.sleep(0.2)
  prof.end("fixture f", inner)
  jax.jit(lambda x: jnp.cos(x) - 2.0)(y).block_until_ready()
  prof.end("test a", outer)
  total = time.perf_counter() - t0
  a, f = prof.items["test a"], prof.items["fixture f"]
  assert f["compiles"] == 1 and a["compiles"] == 1, prof.items
  assert f["compile_s"] > 0 and a["compile_s"] > 0
  assert f["kind"] == "fixture" and a["kind"] == "test"
  assert f["wall_s"] >= 0.2 and 0 < a["wall_s"] and a["wall_s"] + f["wall_s"] <= total + 1e-6

  # Two processes' records: an item in both is summed, the rest kept; ordered by wall time.
  rows = {"test a": {**a, "wall_s": 2.0}, "fixture f": {**f, "wall_s": 5.0}}
  for pid, items in ((1, rows), (2, {"fixture f": {**f, "wall_s": 1.0}})):
    record = {"args": [], "memory_mappings": 100 * pid, "items": items}
    (tmp_path / f"profile-{pid}.json").write_text(json.dumps(record))
  s = _profile.summary(tmp_path, top=5)
  assert (s["tests"], s["fixture_setups"], s["processes"]) == (1, 1, 2)
  assert [r["item"] for r in s["top"]] == ["fixture f", "test a"]
  assert s["top"][0]["wall_s"] == 6.0 and s["top"][0]["compiles"] == 2
  assert s["wall_s"] == 8.0 and s["most_memory_mappings"] == 200
  assert "6.0" in _profile.render(s)
