"""The CLI's guarantees: every verb refuses bad input (datasets, run folders, checkpoints,
encodings, outputs, numbers, flags) in one line with exit status 2 before any work and without
writing a byte, also in a real process; damaged checkpoints are named (step and file); every
subcommand has help.

The tiny trained runs and broken copies the cases use are built once (`world` in conftest.py)."""

import os
import pathlib
import subprocess
import sys
import time

import pytest

from kpnerf_jax.cli import VERBS, main
from kpnerf_jax.errors import Interrupted

from _helpers import ROOT, _files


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
  # ---- plot: a folder that is no run, a run with nothing logged yet, a folder for the PNG
  ("plot-not-a-run", "run", lambda w: ["plot", w.folder], "is not a run folder: no metrics.jsonl"),
  ("plot-no-curves", "run", lambda w: ["plot", w.run_noconf], "holds no curves yet"),
  (
    "plot-out-folder",
    "output",
    lambda w: ["plot", w.render, "--out", w.folder],
    "is a folder, not a file",
  ),
  (
    "train-render-recipe",
    "flag",
    lambda w: ["train-render", "--data", w.data, "--recipe", "bound-blok", "--out", w.root / "n15"],
    "unknown --recipe 'bound-blok'; did you mean bound-block",
  ),
  ("recipes-preset", "flag", lambda w: ["recipes", "--preset", "huge"], "unknown preset 'huge'"),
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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.parametrize(
  "args,message",
  [
    (["data", "--env", "drawer"], "unknown task 'drawer'"),
    (["data", "--preset", "huge"], "unknown preset 'huge'"),
    (["data", "--views", "stereo"], "unknown views 'stereo'"),
    (["data", "--episodes", "0"], "--episodes must be positive"),
    (["data", "--steps", "-3"], "--steps must be positive"),
    (["data", "--size", "20"], "unsupported image size 20"),
    (["data", "--size", "1024"], "unsupported image size 1024"),
    (["data", "--seed", "-1"], "--seed must be non-negative"),
    (["show-data", "/nonexistent/folder"], "is not a folder"),
    (["bench", "sim", "--batch", "0"], "--batch values must be positive"),
  ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, args, message):
  out = tmp_path / "out"
  argv = args + (["--out", str(out)] if args[0] == "data" else [])
  assert main(argv) == 2
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and message in err, err
  assert not out.exists() and list(tmp_path.iterdir()) == []


def test_existing_output_and_non_dataset_folders_are_refused(tmp_path, capsys, tiny_dataset):
  path, _ = tiny_dataset
  before = _files(path)
  assert main(["data", "--out", str(path), "--episodes", "2", "--steps", "2", "--size", "16"]) == 2
  assert "exists; pass --overwrite" in capsys.readouterr().err
  assert _files(path) == before
  empty = tmp_path / "plain"
  empty.mkdir()
  (empty / "x.txt").write_text("x")
  assert main(["show-data", str(empty)]) == 2
  assert "is not a kpnerf dataset" in capsys.readouterr().err


def test_cli_error_has_no_traceback_in_a_real_process(tmp_path):
  res = subprocess.run(
    [
      sys.executable,
      "-m",
      "kpnerf_jax.cli",
      "data",
      "--env",
      "drawer",
      "--out",
      str(tmp_path / "x"),
    ],
    capture_output=True,
    text=True,
    timeout=120,
  )
  assert res.returncode == 2
  assert (
    res.stderr.strip() == "kpnerf data: error: unknown task 'drawer'; choose one of block, door"
  )
  assert "Traceback" not in res.stderr and res.stdout == ""


@pytest.mark.parametrize("verb", [[]] + [[v] for v in VERBS])
def test_every_subcommand_has_help(verb, capsys):
  with pytest.raises(SystemExit) as exc:
    main(verb + ["--help"])
  assert exc.value.code == 0
  assert "usage: kpnerf" in capsys.readouterr().out


def test_argument_errors_are_one_line_and_exit_2(capsys):
  with pytest.raises(SystemExit) as exc:
    main(["data", "--episodes", "many"])
  assert exc.value.code == 2
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and "invalid int value: 'many'" in err
