"""The CLI's guarantees: every verb refuses bad input (datasets, run folders, checkpoints,
encodings, outputs, numbers, flags) in one line with exit status 2 before any work and without
writing a byte; damaged checkpoints are named (step and file) and `--resume` falls back to the
newest intact step; SIGTERM/SIGINT stop each trainer after a step with a checkpoint, and the
resumed run equals the uninterrupted one.

One tiny trained run of each kind (train-render, train-dyn on it, train-vae) and the broken
copies of runs and datasets are built once for the module."""

import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time
from types import SimpleNamespace

import jax
import numpy as np
import pytest

from kpnerf_jax.cli import main
from kpnerf_jax.config import dyn_config, render_config, vae_config
from kpnerf_jax.errors import Interrupted
from kpnerf_jax.train import checkpoint as ckpt
from kpnerf_jax.train import dynamics as dyn_lib
from kpnerf_jax.train import render as render_lib
from kpnerf_jax.train import vae as vae_lib

ROOT = pathlib.Path(__file__).resolve().parents[1]

# A field small enough for a CPU test (as in test_train_render.py); 30 steps, rows every 10.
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


@pytest.fixture(scope="module")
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


def snapshot(root: pathlib.Path) -> dict[str, tuple]:
  """Every path under `root` with its kind, size and modification time (folders too: a file
  made and removed again changes its folder's)."""
  out = {}
  for p in [root, *root.rglob("*")]:
    st = p.lstat()
    out[str(p)] = (p.is_dir(), st.st_size if p.is_file() else 0, st.st_mtime_ns)
  return out


def run_cli(argv, capfd):
  try:
    rc = main([str(a) for a in argv])
  except SystemExit as e:  # argparse's own errors
    rc = e.code
  out, err = capfd.readouterr()
  return rc, out, err


# (id, class, argv(world), part of the message). Every one must end before any work.
CASES = [
  # ---- datasets: missing, not one, meta.json broken or incomplete, arrays broken
  ("show-data-badjson", "dataset", lambda w: ["show-data", w.ds_badjson], "is not valid JSON"),
  (
    "train-render-nosplits",
    "dataset",
    lambda w: ["train-render", "--data", w.ds_nosplits, "--out", w.root / "n1"],
    "meta.json lacks splits",
  ),
  (
    "eval-render-noenv",
    "dataset",
    lambda w: ["eval-render", "--run", w.render, "--data", w.ds_noenv, "--out", w.root / "e.json"],
    "meta.json lacks config.env",
  ),
  (
    "encode-nosha",
    "dataset",
    lambda w: ["encode", "--run", w.render, "--data", w.ds_nosha, "--out", w.root / "e.npz"],
    "arrays.fixed_rgb lacks one of file, shape, dtype, sha256",
  ),
  (
    "train-dyn-noarray",
    "dataset",
    lambda w: ["train-dyn", "--run", w.render, "--data", w.ds_noarray, "--out", w.root / "n2"],
    "array file fixed_rgb.npy is missing",
  ),
  (
    "train-vae-truncated",
    "dataset",
    lambda w: ["train-vae", "--data", w.ds_trunc, "--out", w.root / "n3"],
    "qpos.npy is truncated or unreadable",
  ),
  (
    "eval-video-nomoving",
    "dataset",
    lambda w: ["eval-video", "--run", w.render, "--dyn", w.dyn, "--data", w.ds_nomoving],
    "lacks cameras.moving, which a multi-view dataset has",
  ),
  (
    "eval-mpc-frames",
    "dataset",
    lambda w: ["eval-mpc", "--method", "random", "--data", w.ds_frames, "--out", w.root / "m.json"],
    "counts.frames says 7",
  ),
  (
    "train-vae-size",
    "dataset",
    lambda w: ["train-vae", "--data", w.ds_size, "--out", w.root / "n4"],
    "image_size is '16', not an integer",
  ),
  (
    "train-render-split",
    "dataset",
    lambda w: ["train-render", "--data", w.ds_split, "--out", w.root / "n5"],
    "splits.test is not a list of episodes",
  ),
  (
    "train-vae-list",
    "dataset",
    lambda w: ["train-vae", "--data", w.ds_list, "--out", w.root / "n6"],
    "is not a kpnerf dataset",
  ),
  (
    "encode-missing",
    "dataset",
    lambda w: [
      "encode",
      "--run",
      w.render,
      "--data",
      w.root / "nowhere",
      "--out",
      w.root / "e.npz",
    ],
    "is not a folder",
  ),
  (
    "train-render-plainfolder",
    "dataset",
    lambda w: ["train-render", "--data", w.folder, "--out", w.root / "n7"],
    "is not a kpnerf dataset: no meta.json",
  ),
  # ---- run folders: missing, not a run, broken config.json, of another kind
  (
    "eval-render-norun",
    "run",
    lambda w: ["eval-render", "--run", w.run_empty, "--data", w.data, "--out", w.root / "e.json"],
    "is not a train-render run: no config.json",
  ),
  (
    "eval-render-badjson",
    "run",
    lambda w: ["eval-render", "--run", w.run_badjson, "--data", w.data, "--out", w.root / "e.json"],
    "config.json is not valid JSON",
  ),
  (
    "encode-kind",
    "run",
    lambda w: ["encode", "--run", w.run_kind, "--data", w.data, "--out", w.root / "e.npz"],
    "is not a train-render or train-vae run",
  ),
  (
    "eval-video-dyn-as-run",
    "run",
    lambda w: ["eval-video", "--run", w.dyn, "--dyn", w.dyn, "--data", w.data],
    "is not a train-render run",
  ),
  (
    "eval-video-noconfig",
    "run",
    lambda w: ["eval-video", "--run", w.render, "--dyn", w.run_noconf, "--data", w.data],
    "has no config: not a complete train-dyn run",
  ),
  (
    "train-dyn-missing-run",
    "run",
    lambda w: ["train-dyn", "--run", w.root / "nowhere", "--data", w.data, "--out", w.root / "n8"],
    "is not a folder",
  ),
  (
    "eval-mpc-render-as-dyn",
    "run",
    lambda w: [
      "eval-mpc",
      "--method",
      "vae",
      "--run",
      w.vae,
      "--dyn",
      w.render,
      "--data",
      w.data,
      "--out",
      w.root / "m.json",
    ],
    "is not a train-dyn run",
  ),
  (
    "eval-render-file-as-run",
    "run",
    lambda w: ["eval-render", "--run", w.file, "--data", w.data, "--out", w.root / "e.json"],
    "is not a folder",
  ),
  # ---- checkpoints: none, cut off, missing item folder, truncated, modified, best damaged
  (
    "eval-render-nockpt",
    "checkpoint",
    lambda w: ["eval-render", "--run", w.r_nockpt, "--data", w.data, "--out", w.root / "e.json"],
    "holds no checkpoint",
  ),
  (
    "eval-render-cutoff-save",
    "checkpoint",
    lambda w: ["eval-render", "--run", w.r_tmp, "--data", w.data, "--out", w.root / "e.json"],
    "holds no checkpoint",
  ),
  (
    "eval-render-noitem",
    "checkpoint",
    lambda w: ["eval-render", "--run", w.r_item, "--data", w.data, "--out", w.root / "e.json"],
    "is damaged: its item folder default/ is missing",
  ),
  (
    "encode-truncated",
    "checkpoint",
    lambda w: ["encode", "--run", w.r_trunc, "--data", w.data, "--out", w.root / "e.npz"],
    "when saved",
  ),
  (
    "train-dyn-modified",
    "checkpoint",
    lambda w: ["train-dyn", "--run", w.r_flip, "--data", w.data, "--out", w.root / "n9"],
    "differs from what was saved (checksum mismatch)",
  ),
  (
    "eval-video-best-damaged",
    "checkpoint",
    lambda w: ["eval-video", "--run", w.render, "--dyn", w.d_best, "--data", w.data],
    "/best is damaged: default/",
  ),
  (
    "eval-mpc-vae-noitem",
    "checkpoint",
    lambda w: [
      "eval-mpc",
      "--method",
      "vae",
      "--run",
      w.v_item,
      "--dyn",
      w.dyn,
      "--data",
      w.data,
      "--out",
      w.root / "m.json",
    ],
    "step 40 in ",
  ),
  (
    "eval-render-unrecorded-truncated",
    "checkpoint",
    lambda w: ["eval-render", "--run", w.r_legacy, "--data", w.data, "--out", w.root / "e.json"],
    "could not be read",
  ),
  # ---- encodings
  (
    "train-dyn-no-encoding",
    "encoding",
    lambda w: ["train-dyn", "--encoding", w.root / "none.npz", "--out", w.root / "n10"],
    "is not an encoding file",
  ),
  (
    "train-dyn-junk-encoding",
    "encoding",
    lambda w: ["train-dyn", "--encoding", w.e_junk, "--out", w.root / "n10"],
    "is not a readable .npz",
  ),
  (
    "train-dyn-encoding-noz",
    "encoding",
    lambda w: ["train-dyn", "--encoding", w.e_noz, "--out", w.root / "n10"],
    "no episode, step, z",
  ),
  (
    "train-dyn-encoding-lengths",
    "encoding",
    lambda w: ["train-dyn", "--encoding", w.e_len, "--out", w.root / "n10"],
    "do not match",
  ),
  # ---- outputs: under a file, a folder where a file goes, a file where a folder goes, a file
  # the grid would replace, inside a dataset
  (
    "eval-render-out-under-file",
    "output",
    lambda w: ["eval-render", "--run", w.render, "--data", w.data, "--out", w.file / "e.json"],
    "is a file, not a folder",
  ),
  (
    "eval-render-out-folder",
    "output",
    lambda w: ["eval-render", "--run", w.render, "--data", w.data, "--out", w.folder],
    "is a folder, not a file",
  ),
  (
    "eval-render-out-png",
    "output",
    lambda w: ["eval-render", "--run", w.render, "--data", w.data, "--out", w.root / "e.png"],
    "the .png file written beside it would replace it",
  ),
  (
    "eval-video-out-in-dataset",
    "output",
    lambda w: [
      "eval-video",
      "--run",
      w.render,
      "--dyn",
      w.dyn,
      "--data",
      w.data,
      "--out",
      w.data / "v.json",
    ],
    "is inside the dataset",
  ),
  (
    "encode-out-folder",
    "output",
    lambda w: ["encode", "--run", w.render, "--data", w.data, "--out", w.folder],
    "is a folder, not a file",
  ),
  (
    "eval-mpc-out-under-file",
    "output",
    lambda w: ["eval-mpc", "--method", "random", "--data", w.data, "--out", w.file / "s/m.json"],
    "is a file, not a folder",
  ),
  (
    "eval-mpc-gif-folder",
    "output",
    lambda w: [
      "eval-mpc",
      "--method",
      "random",
      "--data",
      w.data,
      "--out",
      w.gif_dir.with_suffix(".json"),
    ],
    "is a folder, not a file",
  ),
  (
    "eval-mpc-out-in-dataset",
    "output",
    lambda w: ["eval-mpc", "--method", "random", "--data", w.data, "--out", w.data / "m.json"],
    "is inside the dataset",
  ),
  (
    "train-render-out-file",
    "output",
    lambda w: ["train-render", "--data", w.data, "--out", w.file],
    "is a file, not a folder",
  ),
  (
    "train-dyn-out-in-dataset",
    "output",
    lambda w: ["train-dyn", "--run", w.render, "--data", w.data, "--out", w.data / "dyn"],
    "is inside the dataset",
  ),
  (
    "train-vae-out-under-file",
    "output",
    lambda w: ["train-vae", "--data", w.data, "--out", w.file / "vae"],
    "cannot be created",
  ),
  (
    "data-out-in-dataset",
    "output",
    lambda w: ["data", "--episodes", "2", "--steps", "2", "--size", "16", "--out", w.data / "sub"],
    "is inside the dataset",
  ),
  (
    "data-out-file",
    "output",
    lambda w: ["data", "--episodes", "2", "--steps", "2", "--size", "16", "--out", w.file],
    "is a file, not a folder",
  ),
  (
    "reproduce-out-file",
    "output",
    lambda w: ["reproduce", "--preset", "tiny", "--out", w.file],
    "is a file, not a folder",
  ),
  (
    "bench-out-folder",
    "output",
    lambda w: ["bench", "sim", "--out", w.folder],
    "is a folder, not a file",
  ),
  (
    "show-data-out-under-file",
    "output",
    lambda w: ["show-data", w.data, "--out", w.file / "sheet.png"],
    "cannot be created",
  ),
  (
    "eval-render-out-read-only",
    "output",
    lambda w: ["eval-render", "--run", w.render, "--data", w.data, "--out", w.readonly / "e.json"],
    "is not writable",
  ),
  # ---- numbers, named as typed
  (
    "train-render-rays",
    "number",
    lambda w: ["train-render", "--data", w.data, "--rays", "0", "--out", w.root / "n11"],
    "--rays must be positive, got 0",
  ),
  (
    "train-render-frames",
    "number",
    lambda w: ["train-render", "--data", w.data, "--frames", "-2", "--out", w.root / "n11"],
    "--frames must be positive, got -2",
  ),
  (
    "eval-render-max-frames",
    "number",
    lambda w: ["eval-render", "--run", w.render, "--data", w.data, "--max-frames", "0"],
    "--max-frames must be positive",
  ),
  (
    "eval-render-split",
    "number",
    lambda w: ["eval-render", "--run", w.render, "--data", w.data, "--split", "holdout"],
    "unknown --split 'holdout'",
  ),
  (
    "eval-video-max-episodes",
    "number",
    lambda w: (
      ["eval-video", "--run", w.render, "--dyn", w.dyn, "--data", w.data] + ["--max-episodes", "0"]
    ),
    "--max-episodes must be positive",
  ),
  (
    "eval-video-horizon",
    "number",
    lambda w: ["eval-video", "--run", w.render, "--dyn", w.dyn, "--data", w.data, "--horizon", "0"],
    "--horizon must be in [1, 5]",
  ),
  (
    "train-dyn-lr",
    "number",
    lambda w: [
      "train-dyn",
      "--run",
      w.render,
      "--data",
      w.data,
      "--lr",
      "0",
      "--out",
      w.root / "n12",
    ],
    "--lr must be positive, got 0.0",
  ),
  (
    "train-vae-batch",
    "number",
    lambda w: ["train-vae", "--data", w.data, "--batch", "0", "--out", w.root / "n13"],
    "--batch must be positive",
  ),
  (
    "eval-mpc-oracle-population",
    "number",
    lambda w: (
      ["eval-mpc", "--method", "oracle", "--data", w.data, "--population", "0"]
      + ["--out", w.root / "m.json"]
    ),
    "error: --population must be positive",
  ),
  (
    "reproduce-render-steps",
    "number",
    lambda w: ["reproduce", "--preset", "tiny", "--render-steps", "0", "--out", w.root / "rep"],
    "--render-steps must be positive",
  ),
  (
    "reproduce-dyn-steps",
    "number",
    lambda w: ["reproduce", "--preset", "tiny", "--dyn-steps", "-1", "--out", w.root / "rep"],
    "--dyn-steps must be positive",
  ),
  (
    "reproduce-budget",
    "number",
    lambda w: ["reproduce", "--preset", "tiny", "--budget-s", "-5", "--out", w.root / "rep"],
    "--budget-s must be non-negative",
  ),
  (
    "show-data-columns",
    "number",
    lambda w: ["show-data", w.data, "--columns", "0", "--out", w.root / "sheet.png"],
    "--columns must be positive",
  ),
  ("bench-steps", "number", lambda w: ["bench", "sim", "--steps", "0"], "--steps must be positive"),
  # ---- flags: no abbreviations, so what is named is what was typed
  (
    "train-render-abbreviated",
    "flag",
    lambda w: ["train-render", "--data", w.data, "--ray", "0", "--out", w.root / "n14"],
    "unrecognized arguments: --ray 0",
  ),
  (
    "eval-mpc-abbreviated",
    "flag",
    lambda w: ["eval-mpc", "--meth", "random", "--data", w.data, "--out", w.root / "m.json"],
    "unrecognized arguments: --meth random",
  ),
]


def test_the_cases_cover_every_verb_and_class():
  from kpnerf_jax.cli import build_parser

  verbs = set(build_parser()._subparsers._group_actions[0].choices)
  names = [c[0] for c in CASES]
  assert len(CASES) >= 40 and len(set(names)) == len(names)
  classes = {"dataset", "run", "checkpoint", "encoding", "output", "number", "flag"}
  assert {c[1] for c in CASES} == classes
  assert {v for v in verbs if any(n.startswith(v + "-") for n in names)} == verbs


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(case, world, capfd, monkeypatch):
  name, _, argv, message = case
  if name.endswith("read-only") and os.access(world.readonly, os.W_OK):
    pytest.skip("running as root: a read-only folder is writable")
  monkeypatch.chdir(world.cwd)
  argv = argv(world)
  before = snapshot(world.base)
  t0 = time.perf_counter()
  rc, out, err = run_cli(argv, capfd)
  seconds = time.perf_counter() - t0
  lines = err.strip().splitlines()
  assert rc == 2, (argv, rc, err)
  assert len(lines) == 1 and message in lines[0] and "Traceback" not in err, (argv, err)
  assert lines[0].startswith(f"kpnerf {argv[0]}: error: ") or lines[0].startswith("kpnerf: error: ")
  assert out == ""
  assert snapshot(world.base) == before, argv
  assert seconds < 30, (argv, seconds)  # refused before the work, not after it


# --------------------------------------------------------------------------- damaged checkpoints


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


def files_of(folder):
  return {
    p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*") if p.is_file()
  }


def test_resume_falls_back_to_the_newest_intact_step(world, tmp_path, capfd):
  run = broken_run(world.dyn, tmp_path / "dyn", lambda r: None)
  damaged = run / "checkpoints" / "30"
  bad_file = biggest_data_file(damaged)
  truncate(bad_file)
  kept = files_of(damaged)
  capfd.readouterr()
  dyn_lib.train_dyn(dyn_config("tiny", **DYN), None, None, run, resume=True, progress=False)
  err = capfd.readouterr().err.strip().splitlines()
  assert len(err) == 1, err
  assert (
    err[0].startswith("warning: damaged checkpoint step in ") and "resuming from step 20" in err[0]
  )
  assert f"step 30: {bad_file.relative_to(damaged).as_posix()} has " in err[0]
  # Nothing deleted: the damaged step is kept, byte for byte, beside the run's checkpoints.
  assert files_of(run / ckpt.DAMAGED / "checkpoints-30") == kept
  assert ckpt.steps_of(run / "checkpoints") == [20, 30]
  assert_same_curve(world.dyn, run)
  a, b = dyn_lib.load_dyn(world.dyn), dyn_lib.load_dyn(run)
  assert a[4]["selected_step"] == b[4]["selected_step"]
  assert_same_tree(a[2], b[2])
  assert_same_tree(dyn_lib.load_dyn(world.dyn, step=30)[2], dyn_lib.load_dyn(run, step=30)[2])


def test_a_damaged_best_step_is_moved_aside_on_resume(world, tmp_path, capfd):
  best = ckpt.latest_step(world.dyn, "best")
  run = broken_run(
    world.dyn, tmp_path / "dyn", lambda r: truncate(biggest_data_file(r / "best" / str(best)))
  )
  with pytest.raises(Exception, match=f"step {best} in .*best is damaged"):
    dyn_lib.load_dyn(run)
  capfd.readouterr()
  dyn_lib.train_dyn(dyn_config("tiny", **DYN), None, None, run, resume=True, progress=False)
  err = capfd.readouterr().err.strip().splitlines()
  assert len(err) == 1 and f"the kept best step {best} in " in err[0], err
  assert (run / ckpt.DAMAGED / f"best-{best}").is_dir()
  # Nothing was left to train (the run was at its last step): the last step is used.
  assert dyn_lib.load_dyn(run)[4]["selected_by"] == "last step"


def test_a_damaged_checkpoint_is_one_line_in_a_real_process(world):
  res = subprocess.run(
    [sys.executable, "-m", "kpnerf_jax", "encode", "--run", world.r_legacy, "--data", world.data]
    + ["--out", world.root / "never.npz", "--quiet"],
    capture_output=True,
    text=True,
    timeout=300,
    cwd=world.cwd,
    env={**os.environ, "PYTHONPATH": str(ROOT / "src")},
  )
  assert res.returncode == 2, res.stderr[-3000:]
  assert res.stderr.startswith("kpnerf encode: error: checkpoint step 30 in "), res.stderr
  assert len(res.stderr.strip().splitlines()) == 1 and "could not be read" in res.stderr
  assert not (world.root / "never.npz").exists() and res.stdout == ""


# --------------------------------------------------------------------------- SIGTERM, SIGINT


def signal_during_step(monkeypatch, module, at: int, signum: int) -> None:
  """The trainer's next jitted step function sends `signum` to this process during its call
  number `at` (once): a real signal, handled by the loop's StopSignals."""
  real = module.make_train_step
  sent = []

  def make(*args, **kwargs):
    fn = real(*args, **kwargs)
    calls = [0]

    def step(state, data):
      calls[0] += 1
      if calls[0] == at and not sent:
        sent.append(at)
        os.kill(os.getpid(), signum)
      return fn(state, data)

    return step

  monkeypatch.setattr(module, "make_train_step", make)


TRAINERS = {
  "train-render": (
    render_lib,
    lambda w, out, **kw: render_lib.train_render(render_cfg(), w.data, out, progress=False, **kw),
    lambda run: render_lib.load_run(run)[2],
    "render",
  ),
  "train-dyn": (
    dyn_lib,
    lambda w, out, **kw: dyn_lib.train_dyn(
      dyn_config("tiny", **DYN),
      None,
      None,
      out,
      progress=False,
      encoding=None if kw.get("resume") else w.dyn / dyn_lib.ENCODING,
      **kw,
    ),
    lambda run: dyn_lib.load_dyn(run)[2],
    "dyn",
  ),
  "train-vae": (
    vae_lib,
    lambda w, out, **kw: vae_lib.train_vae(
      vae_config("tiny", **VAE), w.data, out, progress=False, **kw
    ),
    lambda run: vae_lib.load_vae(run)[2],
    "vae",
  ),
}


@pytest.mark.parametrize(
  "verb,signum,at",
  [
    ("train-render", signal.SIGTERM, 13),
    ("train-dyn", signal.SIGTERM, 17),
    ("train-vae", signal.SIGINT, 23),
  ],
)
def test_a_signal_stops_after_the_step_and_resume_equals_the_uninterrupted_run(
  verb, signum, at, world, tmp_path, monkeypatch
):
  module, train, params, baseline = TRAINERS[verb]
  straight = getattr(world, baseline)  # the same config, trained without interruption
  out = tmp_path / "run"
  handlers = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
  signal_during_step(monkeypatch, module, at, signum)
  with pytest.raises(Interrupted) as exc:
    train(world, out)
  e = exc.value
  assert e.status == 128 + signum == (143 if signum == signal.SIGTERM else 130)
  assert str(e).startswith(f"stopped by {signal.Signals(signum).name} after step {at} of ")
  assert "\n" not in str(e) and "--resume" in str(e)
  assert {s: signal.getsignal(s) for s in handlers} == handlers  # the previous handlers are back
  # The step under way was finished and saved; its metrics row covers the steps since the last.
  assert ckpt.latest_step(out) == at
  rows = ckpt.read_metrics(out)
  assert [r["step"] for r in rows] == list(range(10, at, 10)) + [at]
  assert rows[-1]["partial"] == at % 10 and "partial" not in rows[0]
  train(world, out, resume=True)
  assert not any("partial" in r for r in ckpt.read_metrics(out))
  assert_same_curve(straight, out)
  assert_same_tree(params(straight), params(out))


def test_sigterm_ends_a_real_process_with_143_and_a_resumable_run(world, tmp_path):
  out = tmp_path / "dyn"
  argv = [
    sys.executable,
    "-m",
    "kpnerf_jax",
    "train-dyn",
    "--encoding",
    world.dyn / dyn_lib.ENCODING,
  ]
  argv += ["--steps", "1000000", "--horizon", "3", "--batch", "8", "--width", "32", "--depth", "2"]
  argv += ["--out", out, "--quiet"]
  proc = subprocess.Popen(
    [str(a) for a in argv],
    stdout=subprocess.PIPE,
    stderr=subprocess.PIPE,
    text=True,
    env={**os.environ, "PYTHONPATH": str(ROOT / "src")},
  )
  try:
    deadline = time.time() + 300
    while not ckpt.read_metrics(out) and time.time() < deadline and proc.poll() is None:
      time.sleep(0.2)
    assert ckpt.read_metrics(out), proc.poll()
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=120)
  finally:
    proc.kill()
  assert proc.returncode == 143, stderr[-3000:]
  lines = stderr.strip().splitlines()
  assert len(lines) == 1 and lines[0].startswith("kpnerf train-dyn: stopped by SIGTERM after step ")
  assert stdout == ""
  step = ckpt.latest_step(out)
  assert ckpt.read_metrics(out)[-1]["step"] == step and f"after step {step} of 1000000;" in lines[0]
  # The same command with --resume goes on from there (here to the next logging step).
  cfg = dyn_config("tiny", steps=1000000, horizon=3, batch=8, width=32, depth=2)
  to_next = cfg.log_every - step % cfg.log_every
  dyn_lib.train_dyn(cfg, None, None, out, resume=True, progress=False, stop_after=to_next)
  rows = ckpt.read_metrics(out)
  assert [r["step"] for r in rows] == list(range(cfg.log_every, step + to_next + 1, cfg.log_every))
  assert not any("partial" in r for r in rows)


def test_a_second_sigint_interrupts_at_once_and_ignored_signals_stay_ignored():
  from kpnerf_jax.train.loop import StopSignals

  before = signal.getsignal(signal.SIGINT)
  with StopSignals() as stop:
    os.kill(os.getpid(), signal.SIGINT)
    assert stop.requested and stop.name == "SIGINT"
    with pytest.raises(KeyboardInterrupt):
      os.kill(os.getpid(), signal.SIGINT)
      time.sleep(1)  # the handler runs at the next bytecode; never reached
  assert signal.getsignal(signal.SIGINT) is before
  old = signal.signal(signal.SIGTERM, signal.SIG_IGN)
  try:
    with StopSignals() as stop:
      assert signal.getsignal(signal.SIGTERM) is signal.SIG_IGN
      os.kill(os.getpid(), signal.SIGTERM)
      time.sleep(0.05)
      assert not stop.requested
  finally:
    signal.signal(signal.SIGTERM, old)


def test_reproduce_stopped_by_a_signal_says_to_run_it_again(tmp_path, capfd, monkeypatch):
  from kpnerf_jax import reproduce

  def stopped(self, stages):
    raise Interrupted("stopped by SIGTERM after step 7 of 40; its checkpoint is in X", 15, "x")

  monkeypatch.setattr(reproduce.Reproduction, "run", stopped)
  rc, out, err = run_cli(["reproduce", "--preset", "tiny", "--out", tmp_path / "rep"], capfd)
  assert rc == 143 and out == ""
  assert err.strip() == (
    "kpnerf reproduce: stopped by SIGTERM after step 7 of 40; its checkpoint is in X; "
    "run the same command to go on"
  )
