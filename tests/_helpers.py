"""Helpers several test files share: scripted pushes, small configs, tolerances, the CLI
tests' broken-run makers and run comparisons. Imported as `from _helpers import ...` (pytest's
`pythonpath` puts tests/ on sys.path)."""

from __future__ import annotations

import functools
import json
import pathlib
import shutil

import jax
import jax.numpy as jnp
import numpy as np

from kpnerf_jax.config import render_config, vae_config
from kpnerf_jax.envs.camera import Camera, camera_matrices, look_at
from kpnerf_jax.train import checkpoint as ckpt

# Scripted pushes used by several tests: (initial qpos entries, waypoints).
BLOCK_PUSH = (
  [
    (slice(0, 3), [-0.12, 0.0, 0.1]),
    (slice(3, 10), [0, 0, 0.025, 1, 0, 0, 0]),
    (slice(10, 17), [-0.15, 0.15, 0.025, 1, 0, 0, 0]),
  ],
  [((-0.07, 0.0, 0.1), 5), ((-0.07, 0.0, 0.015), 6), ((0.12, 0.0, 0.015), 15)],
)
DOOR_PUSH = ([(slice(0, 3), [-0.09, -0.09, 0.12]), (3, 1.0)], [((0.09, 0.1, 0.12), 20)])


ROOT = pathlib.Path(__file__).resolve().parents[1]  # the repository


# --------------------------------------------------------------------------- the CLI's world of runs

# A field small enough for a CPU test (as SMALL below); 30 steps, rows every 10.
RENDER = dict(
  steps=30,
  frames_per_step=2,
  rays_per_frame=32,
  log_every=10,
  ckpt_every=10,
  warmup=10,
  field_width=32,
  field_depth=2,
  field_pos_freqs=3,
  field_kp_freqs=2,
  field_view_freqs=1,
  field_encoder_features=(8, 8),
  field_encoder_strides=(1, 2),
  field_n_samples=12,
)
DYN = dict(steps=30, horizon=3, batch=8, width=32, depth=2, warmup=5, log_every=10, ckpt_every=10)
VAE = dict(steps=40, batch=8, warmup=5, log_every=10, ckpt_every=20)


def render_cfg():
  return render_config("kpnerf", "tiny", **RENDER)


def biggest_data_file(step_dir: pathlib.Path) -> pathlib.Path:
  return max((step_dir / "default").rglob("d/*"), key=lambda p: p.stat().st_size)


def truncate(path: pathlib.Path) -> None:
  path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def flip_a_byte(path: pathlib.Path) -> None:
  data = bytearray(path.read_bytes())
  data[len(data) // 2] ^= 0xFF
  path.write_bytes(bytes(data))


def broken_dataset(src: pathlib.Path, dst: pathlib.Path, edit) -> pathlib.Path:
  """A copy of the dataset `src` whose meta.json dict `edit` changes in place."""
  shutil.copytree(src, dst)
  meta = json.loads((dst / "meta.json").read_text())
  edit(meta)
  (dst / "meta.json").write_text(json.dumps(meta))
  return dst


def broken_run(src: pathlib.Path, dst: pathlib.Path, damage) -> pathlib.Path:
  shutil.copytree(src, dst)
  damage(dst)
  return dst


@functools.lru_cache(maxsize=None)
def _taker(index):
  """The jitted tree[index] of an index (an int or a (start, stop, step) slice triple): built
  once per index, so that a test taking the same slice of many states compiles it once."""
  index = slice(*index) if isinstance(index, tuple) else index
  return jax.jit(lambda t: jax.tree.map(lambda a: a[index], t))


def take(tree, index):
  """tree[index], leaf by leaf, under one jit: eagerly each leaf's slice is a compile of its own,
  and an MJX state has a hundred leaves."""
  if isinstance(index, slice):
    index = (index.start, index.stop, index.step)
  return _taker(index)(tree)


# --------------------------------------------------------------------------- comparing runs


def curve(run):
  """The metric rows of a run without the timings (which differ run to run)."""
  return [{k: v for k, v in r.items() if not k.startswith("perf/")} for r in ckpt.read_metrics(run)]


def assert_same_curve(a, b):
  ra, rb = curve(a), curve(b)
  assert [r["step"] for r in ra] == [r["step"] for r in rb]
  assert [sorted(r) for r in ra] == [sorted(r) for r in rb]
  for x, y in zip(ra, rb):
    for k in x:
      np.testing.assert_allclose(y[k], x[k], rtol=1e-6, err_msg=f"step {x['step']} {k}")


def assert_same_tree(a, b):
  la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
  assert len(la) == len(lb)
  for x, y in zip(la, lb):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def events_of(run, folder: bool = False) -> dict[str, list[tuple[int, float]]]:
  """The scalars TensorBoard shows of a run's events (RUN/tb/; with `folder`, of the event
  folder `run` itself): {tag: [(step, value)]}, read by tensorboard's own reader, which applies a
  resumed run's purge. Its note about a purge (a logging WARNING) is kept off stderr, which some
  tests count the lines of."""
  import logging

  from tensorboard.backend.event_processing import event_accumulator as ea

  log = logging.getLogger("tensorboard")
  level = log.level
  log.setLevel(logging.ERROR)
  try:
    path = pathlib.Path(run) if folder else pathlib.Path(run) / "tb"
    acc = ea.EventAccumulator(str(path), size_guidance={ea.SCALARS: 0})
    acc.Reload()
  finally:
    log.setLevel(level)
  return {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}


def assert_events_match_metrics(run):
  """A run's TensorBoard scalars are its metrics rows (the partial row of a stopped run left
  out), tag for key, at float32 precision."""
  events = {t: v for t, v in events_of(run).items() if t.split("/")[0] in ("train", "val", "perf")}
  rows = [r for r in ckpt.read_metrics(run) if "partial" not in r]
  keys = {k for r in rows for k in r if k != "step"}
  assert set(events) == keys
  for k in keys:
    want = [(r["step"], r[k]) for r in rows if k in r]
    assert [s for s, _ in events[k]] == [s for s, _ in want], k
    np.testing.assert_allclose([v for _, v in events[k]], [v for _, v in want], rtol=1e-6)


def assert_same_events(a, b, splits=("train", "val")):
  """Two runs' TensorBoard scalars of `splits` (timings aside) are the same curves."""
  ea_, eb = ({t: v for t, v in events_of(r).items() if t.split("/")[0] in splits} for r in (a, b))
  assert sorted(ea_) == sorted(eb) and ea_
  for t in ea_:
    assert [s for s, _ in ea_[t]] == [s for s, _ in eb[t]], t
    np.testing.assert_allclose([v for _, v in eb[t]], [v for _, v in ea_[t]], rtol=1e-6, err_msg=t)


def files_of(folder):
  return {
    p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*") if p.is_file()
  }


# --------------------------------------------------------------------------- small configs and shapes


def vae_quick(**over):
  return vae_config(
    "tiny", **{**dict(steps=40, batch=8, warmup=5, log_every=10, ckpt_every=20), **over}
  )


def _files(folder: pathlib.Path) -> dict[str, bytes]:
  return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


D, A = 6, 3  # the dynamics tests' latent and action sizes


def _camera(size=32):
  pos = jnp.array([0.0, -0.55, 0.5])
  cam = Camera(pos=pos, xmat=look_at(pos, jnp.array([0.0, 0.0, 0.05])), fovy=jnp.asarray(45.0))
  return camera_matrices(cam, size, size)


# The ray and volume-rendering math's tolerances.
ATOL = 1e-5
RTOL = 1e-5


# A field small enough for a CPU test; same code path as the presets.
SMALL = dict(
  frames_per_step=2,
  rays_per_frame=32,
  log_every=10,
  ckpt_every=10,
  warmup=10,
  field_width=32,
  field_depth=2,
  field_pos_freqs=3,
  field_kp_freqs=2,
  field_view_freqs=1,
  field_encoder_features=(8, 8),
  field_encoder_strides=(1, 2),
  field_n_samples=12,
)


def small(model="kpnerf", **over):
  return render_config(model, "tiny", **{**SMALL, **over})


PROPOSAL = dict(field_sampler="proposal", field_n_fine=12, field_proposal_width=16)
