"""Shared fixtures, built once per session: compiled env functions, a tiny dataset, and the tiny
trained runs that test files of several modules use (the CLI's world of runs and broken copies,
a train-render run, a kpnerf run with its train-dyn run, a train-vae run).

One run of the suite (`make test`: one pytest process and its xdist workers) shares one folder,
KPNERF_TEST_RUN, that the run makes and removes: JAX's persistent compilation cache in it (also
for the CLI's subprocesses, through KPNERF_JAX_CACHE), so a program compiled by one worker is read
by the others, while every run starts cold, as a new user's does; and the tiny datasets, generated
once per run (`dataset_once`). A pytest started by hand makes its own folder. XLA compiles for
speed of compiling (below; the REPORT's test-suite section has the measurements).
"""

from __future__ import annotations

import contextlib
import functools
import fcntl
import json
import os
import pathlib
import shutil
import tempfile
from types import SimpleNamespace

os.environ.setdefault("MUJOCO_GL", "egl")
# XLA:CPU compiles dominate the suite, and its programs run a few steps each: compile them fast.
# The fusion emitters off and LLVM at -O0 compile MJX's reset and step 2-3x faster (the step then
# runs 2x slower); a flag already in XLA_FLAGS wins.
for _flag in ("--xla_cpu_use_fusion_emitters=false", "--xla_backend_optimization_level=0"):
  if _flag.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_flag}".strip()
# The controller (or a plain pytest) makes the run's folder; xdist workers and subprocesses inherit
# it through the environment.
_OWN_RUN_FOLDER = "KPNERF_TEST_RUN" not in os.environ
if _OWN_RUN_FOLDER:
  os.environ["KPNERF_TEST_RUN"] = tempfile.mkdtemp(prefix="kpnerf-test-")
RUN_FOLDER = pathlib.Path(os.environ["KPNERF_TEST_RUN"])
os.environ["KPNERF_JAX_CACHE"] = str(RUN_FOLDER / "jax-cache")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["KPNERF_JAX_CACHE"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

from _helpers import (  # noqa: E402
  DYN,
  VAE,
  biggest_data_file,
  broken_dataset,
  broken_run,
  flip_a_byte,
  render_cfg,
  small,
  take,
  truncate,
)
from kpnerf_jax import data_config, generate, make_env  # noqa: E402
from kpnerf_jax.cli import main  # noqa: E402
from kpnerf_jax.config import dyn_config, vae_config  # noqa: E402
from kpnerf_jax.train import checkpoint as ckpt  # noqa: E402
from kpnerf_jax.train import dynamics as dyn_lib  # noqa: E402
from kpnerf_jax.train import render as render_lib  # noqa: E402
from kpnerf_jax.train import render as train_lib  # noqa: E402
from kpnerf_jax.train import vae as vae_lib  # noqa: E402


def pytest_configure(config):
  if os.environ.get("KPNERF_TEST_PROFILE"):  # where the time goes (tests/_profile.py)
    import _profile

    config.pluginmanager.register(_profile, "kpnerf-profile")


def pytest_collection_modifyitems(config, items):
  """xdist's groups (make test runs `--dist loadgroup`): a module's tests go to one worker, so that
  its module fixtures build once. A module that sets XDIST_GROUP = "name" joins the other modules
  of that name on one worker, so that what they compile through a session fixture (the MJX
  programs of `sims` and of the tiny datasets) compiles once, not once per worker. In a module
  that sets XDIST_SPREAD = True (one that alone outweighs the rest of its pytest process) a test goes
  wherever a worker is free, together only with the tests it shares a module fixture (and its
  parameter) with, directly or through another test."""
  parent: dict[str, str] = {}  # union-find over tests and the module fixtures they use

  def root(x):
    while parent.setdefault(x, x) != x:
      x = parent[x]
    return x

  for item in items:
    if getattr(item.module, "XDIST_SPREAD", False):
      defs = item._fixtureinfo.name2fixturedefs
      params = getattr(item, "callspec", None)
      for n in item.fixturenames:
        if n in defs and defs[n][-1].scope == "module":
          key = f"{n}={params.params[n]}" if params and n in params.params else n
          parent[root(item.nodeid)] = root(f"{item.nodeid.split('::')[0]}:{key}")
  groups = {}
  for item in items:
    spread = getattr(item.module, "XDIST_SPREAD", False)
    groups[item.nodeid] = (
      root(item.nodeid) if spread else getattr(item.module, "XDIST_GROUP", item.module.__name__)
    )
    item.add_marker(pytest.mark.xdist_group(groups[item.nodeid]))
  # xdist hands the groups out in collection order: a named group (several modules) first, so that
  # the largest unit of work is not left to run alone at the end; inside it the tests that need a
  # tiny dataset first, so that its worker generates the datasets and the tests that generate again
  # find its programs compiled.
  # After it, the groups that need no dataset, so that the other worker has work of its own while
  # the named group's worker generates the datasets.
  named = {getattr(item.module, "XDIST_GROUP", None) for item in items} - {None}
  order = {item.nodeid: i for i, item in enumerate(items)}
  data = lambda item: bool({"tiny_dataset", "single_door_dataset"} & set(item.fixturenames))
  needs_data = {groups[item.nodeid] for item in items if data(item)}
  items.sort(
    key=lambda item: (
      groups[item.nodeid] not in named,
      groups[item.nodeid] in named and not data(item),
      groups[item.nodeid] in needs_data,
      order[item.nodeid],
    )
  )


def pytest_unconfigure(config):
  if _OWN_RUN_FOLDER and not os.environ.get("PYTEST_XDIST_WORKER"):
    shutil.rmtree(RUN_FOLDER, ignore_errors=True)


# The batch sizes of the env tests' reset and step: one compiled program per task for each, driven
# batched by the tests of batching and one state at a time (copied into the batch) by the others.
RESET_BATCH, STEP_BATCH = 64, 4


class Sim:
  """An env with its jitted reset, step, set_configuration and goal_state (eager MJX runs op by op:
  a minute where a compile takes seconds). `reset_batch` (64 keys) and `step_batch` (4 states) are
  the programs; `reset` and `step` run one state through them, so that a task compiles its reset
  and step once, not once batched and once unbatched (5 s of compiling each on two cores)."""

  def __init__(self, name: str):
    self.env = make_env(name)
    self.reset_batch = jax.jit(jax.vmap(self.env.reset))
    self.step_batch = jax.jit(jax.vmap(self.env.step))
    self.set_configuration = jax.jit(self.env.set_configuration)
    self.goal_state = jax.jit(self.env.goal_state)
    self.sample_goals = jax.jit(jax.vmap(self.env.sample_goal))  # (keys, states) batched
    self.push_end_hands = jax.jit(jax.vmap(self.env.push_end_hand))

  def reset(self, key):
    return take(self.reset_batch(np.broadcast_to(np.asarray(key), (RESET_BATCH, 2))), 0)

  def step(self, state, action):
    return take(self.step_batch(*_copies((state, jnp.asarray(action)), STEP_BATCH)), 0)

  def configured(self, qpos_overrides, seed: int = 0):
    """A state with qpos entries set [(index or slice, value)] (the rest qpos0), at rest."""
    state = self.reset(jax.random.PRNGKey(seed))
    q = np.array(self.env.mj_model.qpos0, np.float32)
    for idx, value in qpos_overrides:
      q[idx] = value
    return self.set_configuration(state, jnp.asarray(q))

  def drive(self, state, plan):
    """Follows waypoints [(fingertip xyz, control steps)], proportional control; all states."""
    states = [state]
    for waypoint, n in plan:
      for _ in range(n):
        action = jnp.clip(
          (jnp.asarray(waypoint) - state.truth["hand_pos"]) / self.env.cfg.max_delta, -1, 1
        )
        state = self.step(state, action)
        states.append(state)
    return states


@functools.partial(jax.jit, static_argnums=1)
def _copies(tree, n: int):
  """`n` copies of every leaf, stacked (weak types kept, so a state whose leaves differ in them
  still compiles the step again, as it would unbatched)."""
  return jax.tree.map(lambda a: jnp.broadcast_to(a, (n,) + jnp.shape(a)), tree)


@pytest.fixture(scope="session")
def sims():
  return {name: Sim(name) for name in ("block", "door")}


@pytest.fixture(scope="session")
def tiny_data_cfg():
  return data_config("block", "tiny", episodes=4, steps=6, size=16)


@contextlib.contextmanager
def _locked(path: pathlib.Path):
  with open(path, "w") as f:
    fcntl.flock(f, fcntl.LOCK_EX)
    yield


def dataset_once(name: str, cfg) -> tuple[pathlib.Path, dict]:
  """The dataset of `cfg`, generated once per run of the suite by whichever process asks first
  (the others wait for it, then read it): (path, meta). Datasets are read-only to the tests."""
  root = RUN_FOLDER / "datasets"
  root.mkdir(exist_ok=True)
  out = root / name
  with _locked(root / f"{name}.lock"):
    if not (out / "meta.json").exists():  # generate writes the folder atomically
      generate(cfg, out, progress=False)
  return out, json.loads((out / "meta.json").read_text())


@pytest.fixture(scope="session")
def tiny_dataset(tiny_data_cfg):
  return dataset_once("block", tiny_data_cfg)


@pytest.fixture(scope="session")
def single_door_dataset():
  """A tiny single-view door dataset (fixed camera only): (path, meta)."""
  return dataset_once(
    "door_single", data_config("door", "tiny", views="single", episodes=4, steps=24, size=16)
  )


@pytest.fixture(scope="session")
def world(tiny_dataset, tmp_path_factory):
  data, _ = tiny_dataset
  root = tmp_path_factory.mktemp("cli")
  w = SimpleNamespace(root=root, data=data, base=tmp_path_factory.getbasetemp())
  w.render = root / "render"
  render_lib.train_render(render_cfg(), data, w.render, progress=False)
  w.dyn = root / "dyn"
  dyn_lib.train_dyn(dyn_config("tiny", **DYN), w.render, data, w.dyn, progress=False)
  w.vae = root / "vae"
  vae_lib.train_vae(vae_config("tiny", **VAE), data, w.vae, progress=False)

  b = root / "broken"
  b.mkdir()
  w.file = b / "a_file"
  w.file.write_text("not a folder")
  w.folder = b / "a_folder"
  w.folder.mkdir()
  (w.folder / "notes.txt").write_text("hello")
  w.gif_dir = b / "mpc.gif"  # a folder where eval-mpc's GIF would go
  w.gif_dir.mkdir()
  w.readonly = b / "read_only"
  w.readonly.mkdir()
  w.readonly.chmod(0o555)
  w.cwd = b / "cwd"  # where the tests run, so a default output path would show in the snapshot
  w.cwd.mkdir()

  # Datasets: meta.json broken in one way each, and arrays broken.
  w.ds_badjson = b / "ds_badjson"
  shutil.copytree(data, w.ds_badjson)
  (w.ds_badjson / "meta.json").write_text('{"format": "kpnerf-dataset", ')
  w.ds_list = b / "ds_list"
  w.ds_list.mkdir()
  (w.ds_list / "meta.json").write_text("[]")
  w.ds_nosplits = broken_dataset(data, b / "ds_nosplits", lambda m: m.pop("splits"))
  w.ds_noenv = broken_dataset(data, b / "ds_noenv", lambda m: m["config"].pop("env"))
  w.ds_nosha = broken_dataset(
    data, b / "ds_nosha", lambda m: m["arrays"]["fixed_rgb"].pop("sha256")
  )
  w.ds_nomoving = broken_dataset(data, b / "ds_nomoving", lambda m: m["cameras"].pop("moving"))
  w.ds_frames = broken_dataset(data, b / "ds_frames", lambda m: m["counts"].update(frames=7))
  w.ds_size = broken_dataset(data, b / "ds_size", lambda m: m.update(image_size="16"))
  w.ds_split = broken_dataset(data, b / "ds_split", lambda m: m["splits"].update(test=[99]))
  w.ds_noarray = broken_dataset(data, b / "ds_noarray", lambda m: None)
  (w.ds_noarray / "fixed_rgb.npy").unlink()
  w.ds_trunc = broken_dataset(data, b / "ds_trunc", lambda m: None)
  truncate(w.ds_trunc / "qpos.npy")

  # Run folders.
  w.run_empty = b / "run_empty"
  w.run_empty.mkdir()
  w.run_badjson = b / "run_badjson"
  w.run_badjson.mkdir()
  (w.run_badjson / "config.json").write_text('{"kind": "train-render", "con')
  w.run_kind = b / "run_kind"
  w.run_kind.mkdir()
  (w.run_kind / "config.json").write_text('{"kind": "train-gan", "config": {}}')
  w.run_noconf = b / "run_noconf"
  w.run_noconf.mkdir()
  (w.run_noconf / "config.json").write_text('{"kind": "train-dyn"}')
  # Checkpoints: none, a save cut off before orbax's rename, a missing item folder, a truncated
  # and a modified data file, a damaged best step, and a run saved before checksums existed.
  w.r_nockpt = broken_run(w.render, b / "r_nockpt", lambda r: shutil.rmtree(r / "checkpoints"))

  def only_tmp(r):
    ck = r / "checkpoints"
    for s in ckpt.steps_of(ck):
      (ck / str(s)).rename(ck / f"{s}.orbax-checkpoint-tmp-1767225600")

  w.r_tmp = broken_run(w.render, b / "r_tmp", only_tmp)
  w.r_item = broken_run(
    w.render, b / "r_item", lambda r: shutil.rmtree(r / "checkpoints" / "30" / "default")
  )
  w.r_trunc = broken_run(
    w.render, b / "r_trunc", lambda r: truncate(biggest_data_file(r / "checkpoints" / "30"))
  )
  w.r_flip = broken_run(
    w.render, b / "r_flip", lambda r: flip_a_byte(biggest_data_file(r / "checkpoints" / "30"))
  )

  def unrecorded_and_truncated(r):
    (r / "checkpoints" / ckpt.CHECKSUMS).unlink()
    truncate(biggest_data_file(r / "checkpoints" / "30"))

  w.r_legacy = broken_run(w.render, b / "r_legacy", unrecorded_and_truncated)
  best = ckpt.latest_step(w.dyn, "best")
  w.d_best = broken_run(
    w.dyn, b / "d_best", lambda r: truncate(biggest_data_file(r / "best" / str(best)))
  )
  w.v_item = broken_run(
    w.vae, b / "v_item", lambda r: shutil.rmtree(r / "checkpoints" / "40" / "default")
  )
  shutil.rmtree(w.v_item / "best")  # so the last checkpoint is what a loader would use

  # Encodings.
  w.e_junk = b / "junk.npz"
  w.e_junk.write_bytes(b"PK not a zip")
  w.e_noz = b / "noz.npz"
  enc = dyn_lib.load_encoding(w.dyn / dyn_lib.ENCODING)
  np.savez(w.e_noz, action=enc["action"], meta=np.asarray("{}"))
  w.e_len = b / "len.npz"
  dyn_lib.save_encoding(w.e_len, {**enc, "step": enc["step"][:-1]})
  return w


@pytest.fixture(scope="session")
def vae_run(tiny_dataset, tmp_path_factory):
  path, _ = tiny_dataset
  out = tmp_path_factory.mktemp("vae") / "vae_run"
  assert (
    main(
      [
        "train-vae",
        "--data",
        str(path),
        "--out",
        str(out),
        "--steps",
        "60",
        "--batch",
        "8",
        "--quiet",
      ]
    )
    == 0
  )
  return out


# --------------------------------------------------------------------------- end to end on the tiny dataset


@pytest.fixture(scope="session")
def render_run(tiny_dataset, tmp_path_factory):
  path, _ = tiny_dataset
  run = tmp_path_factory.mktemp("runs") / "kp"
  render_lib.train_render(small(steps=20), path, run, progress=False)
  return run


@pytest.fixture(scope="session")
def dyn_run(render_run, tiny_dataset, tmp_path_factory):
  path, _ = tiny_dataset
  out = tmp_path_factory.mktemp("dyn") / "kp_dyn"
  rc = main(
    [
      "train-dyn",
      "--run",
      str(render_run),
      "--data",
      str(path),
      "--out",
      str(out),
      "--steps",
      "30",
      "--horizon",
      "3",
      "--batch",
      "8",
      "--width",
      "32",
      "--quiet",
    ]
  )
  assert rc == 0
  return out


@pytest.fixture(scope="session")
def trained(tiny_dataset, tmp_path_factory):
  path, _ = tiny_dataset
  run = tmp_path_factory.mktemp("runs") / "kp"
  train_lib.train_render(small(steps=150), path, run, progress=False)
  return run
