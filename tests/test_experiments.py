"""The experiments/ scripts' argument handling (their runs are CPU- or GPU-minutes, not tested)."""

import pathlib
import sys

import numpy as np
import pytest

_EXPERIMENTS = pathlib.Path(__file__).resolve().parents[1] / "experiments"
sys.path[:0] = [str(_EXPERIMENTS), str(_EXPERIMENTS / "diagnostics")]
import levers  # noqa: E402

from kpnerf_jax import KpnerfError  # noqa: E402


def test_levers_settings_take_their_config_field_types():
  assert levers.parse_setting("baseline=") == ("baseline", {})
  assert levers.parse_setting("encoder_lr=3e-3") == ("encoder_lr=3e-3", {"encoder_lr": 3e-3})
  label, over = levers.parse_setting("field_num_keypoints=8")
  assert label == "field_num_keypoints=8" and over == {"field_num_keypoints": 8}
  assert type(over["field_num_keypoints"]) is int
  assert levers.parse_setting("field_bf16=true")[1] == {"field_bf16": True}
  assert levers.parse_setting("field_encoder_strides=1:2:1:1:1")[1] == {
    "field_encoder_strides": (1, 2, 1, 1, 1)
  }
  assert levers.parse_setting("field_num_keypoints=12,change_reference=dataset") == (
    "change_reference=dataset,field_num_keypoints=12",
    {"change_reference": "dataset", "field_num_keypoints": 12},
  )
  for text, message in [
    ("baseline=1", "takes no value"),
    ("steps=10", "the same for every setting"),
    ("field_num_keypoints=1.5", "is not a int"),
    ("nope=1", "has no field 'nope'"),
    ("encoder_lr", "wants NAME=VALUE"),
    ("field_bf16=maybe", "is not a bool"),
    ("field_encoder_features=32:x", "is not a tuple"),
    ("lr=1,lr=2", "names a field twice"),
    ("baseline=,lr=1", "combines with nothing"),
    ("lr=1,", "wants NAME=VALUE"),
    ("lr=1,steps=5", "the same for every setting"),
  ]:
    with pytest.raises(KpnerfError, match=message):
      levers.parse_setting(text)


def test_levers_bad_settings_stop_before_any_training(tmp_path, capsys):
  out = tmp_path / "levers.json"
  code = levers.main(
    [
      "--data",
      str(tmp_path),
      "--runs",
      str(tmp_path / "runs"),
      "--out",
      str(out),
      "--set",
      "baseline=",
      "--set",
      "baseline=",
    ]
  )
  err = capsys.readouterr().err.strip()
  assert code == 2 and len(err.splitlines()) == 1 and "repeats a setting: baseline" in err
  assert not out.exists() and not (tmp_path / "runs").exists()


def test_table1_include_of_a_missing_or_broken_file_is_one_line(tmp_path, capsys):
  import table1  # noqa: E402

  bad = tmp_path / "bad.json"
  bad.write_text("{x")
  for f, message in [(tmp_path / "missing.json", "no such file"), (bad, "is not valid JSON")]:
    assert (
      table1.main(
        ["--include", str(f), "--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out")]
      )
      == 2
    )
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("table1: error: ") and message in err, err
  assert not (tmp_path / "out").exists()


def test_table1_include_keeps_other_models_of_a_task_and_refuses_other_settings(tmp_path, capsys):
  import json

  import table1  # noqa: E402

  over = {"steps": 3000, "field_bf16": True}
  a, b = tmp_path / "a.json", tmp_path / "b.json"
  a.write_text(
    json.dumps(
      {
        "preset": "paper",
        "overrides": over,
        "results": {"block": {"nerf": {"psnr": 21.0}}},
        "runs": {"block": {"data_s": 5.0, "models": {"nerf": {"train_s": 1.0}}}},
      }
    )
  )
  b.write_text(
    json.dumps(
      {
        "preset": "paper",
        "overrides": over,
        "results": {
          "block": {"kpnerf": {"psnr": 22.0}, "nerf": {"psnr": 21.5}},
          "door": {"nerf": {"psnr": 20.0}},
        },
      }
    )
  )
  rows, meta = table1.load_includes([str(a), str(b)], "paper", over)
  assert rows == {
    "block": {"nerf": {"psnr": 21.5}, "kpnerf": {"psnr": 22.0}},
    "door": {"nerf": {"psnr": 20.0}},
  }
  assert (
    meta["block"]["models"] == {} and meta["door"]["models"] == {}
  )  # b replaced a's row, without a record
  rows, meta = table1.load_includes([str(b), str(a)], "paper", over)
  assert rows["block"] == {"nerf": {"psnr": 21.0}, "kpnerf": {"psnr": 22.0}}
  assert meta["block"] == {
    "data_s": 5.0,
    "models": {"nerf": {"train_s": 1.0}},
  }  # the task's own record kept
  argv = [
    "--preset",
    "paper",
    "--steps",
    "2000",
    "--bf16",
    "--include",
    str(a),
    "--runs",
    str(tmp_path / "runs"),
    "--out",
    str(tmp_path / "out"),
  ]
  assert table1.main(argv) == 2
  err = capsys.readouterr().err.strip()
  assert (
    len(err.splitlines()) == 1 and "was made with other settings" in err and "'steps': 3000" in err
  ), err
  assert not (tmp_path / "out").exists() and not (tmp_path / "runs").exists()


def test_table1_checks_every_config_before_any_data(tmp_path, monkeypatch, capsys):
  import table1  # noqa: E402

  monkeypatch.chdir(tmp_path)
  for args, message in [
    (["--keypoint-concentration", "-1"], "--keypoint-concentration must be non-negative"),
    (["--change-ray-fraction", "2"], "--change-ray-fraction must be in [0, 1]"),
    (["--seed", "-1"], "--seed must be non-negative"),
    (["--warmup", "-1"], "--warmup must be non-negative"),
  ]:
    assert table1.main([*args, "--tasks", "block", "--runs", "runs", "--out", "out"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("table1: error: ") and message in err, err
  assert not any(tmp_path.iterdir())  # no data, run or result was started


@pytest.mark.slow
def test_train_length_trains_in_chunks_evaluates_and_resumes(
  tiny_dataset, tmp_path, monkeypatch, capsys
):
  import json

  import train_length  # noqa: E402
  from _helpers import SMALL

  from kpnerf_jax import config
  from kpnerf_jax.train import checkpoint as ckpt

  real = config.render_config
  monkeypatch.setattr(config, "render_config", lambda m, p, **o: real(m, p, **{**SMALL, **o}))
  path, _ = tiny_dataset
  runs, out = tmp_path / "runs", tmp_path / "tl.json"

  def cli(models=("kpnerf",), steps="20", eval_at=("10", "20")):
    return [
      "--env",
      "block",
      "--preset",
      "tiny",
      "--data",
      str(path),
      "--models",
      *models,
      "--steps",
      steps,
      "--eval-at",
      *eval_at,
      "--chunk",
      "5",
      "--max-frames",
      "2",
      "--runs",
      str(runs),
      "--out",
      str(out),
      "--quiet",
    ]

  args = cli()
  assert train_length.main(args + ["--budget-s", "0"]) == 0  # stops before any work, says so
  assert "budget of 0 s spent" in capsys.readouterr().out
  assert json.loads(out.read_text())["points"] == {"kpnerf": {}} and not runs.exists()

  assert train_length.main(cli(eval_at=("10",))) == 0  # the rerun below adds the point at 20
  assert list(json.loads(out.read_text())["points"]["kpnerf"]) == ["10"]
  assert train_length.main(args) == 0
  res = json.loads(out.read_text())
  assert res["settings"]["eval_at"] == [10, 20]
  pts = res["points"]["kpnerf"]
  assert sorted(pts, key=int) == ["10", "20"] and pts["10"]["train_s"] <= pts["20"]["train_s"]
  assert all(
    np.isfinite(p["psnr"]) and set(p["linear_probe_r2"]) == {"hand", "block_target", "block_other"}
    for p in pts.values()
  )
  run = runs / "block_tiny" / "kpnerf"
  assert [r["step"] for r in ckpt.read_metrics(run)] == [5, 10, 15, 20]  # one row per chunk end
  assert out.with_suffix(".png").exists() and (tmp_path / "tl_kpnerf_20.png").exists()

  assert train_length.main(args) == 0  # all done: nothing retrained
  again = json.loads(out.read_text())
  assert (
    again["points"] == res["points"]
    and again["train_s"] == res["train_s"]
    and len(again["calls"]) == 4
  )
  assert (
    train_length.main(cli(models=("kpnerf", "nerf_lowdim")) + ["--budget-s", "0"]) == 0
  )  # a model joins
  joined = json.loads(out.read_text())
  assert joined["points"] == {**res["points"], "nerf_lowdim": {}} and set(
    joined["settings"]["configs"]
  ) == {"kpnerf", "nerf_lowdim"}
  capsys.readouterr()
  assert train_length.main(cli(steps="30")) == 2  # --steps 30 over the same run folders
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and "holds a run with other settings (steps" in err
  assert train_length.main(cli(eval_at=("15", "20"))) == 2  # before the last evaluated point
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and "a new evaluation point must come later (got 15)" in err
  assert (
    train_length.main(args + ["--seed", "1"]) == 2
  )  # another seed is another run: it reaches the config
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and "holds a run with other settings (kpnerf config)" in err


def test_train_length_continues_a_results_file_saved_before_a_config_field():
  """Configs of an older results file lack newer fields: they take their defaults and match."""
  import copy
  import json

  import train_length  # noqa: E402

  from kpnerf_jax import config

  cfg = json.loads(json.dumps(config.to_dict(config.render_config("kpnerf", "tiny", steps=20))))
  settings = {
    "env": "block",
    "preset": "tiny",
    "data": "d",
    "steps": 20,
    "eval_at": [10],
    "max_frames": 2,
    "configs": {"kpnerf": cfg},
  }
  old_cfg = copy.deepcopy(cfg)
  del old_cfg["keypoint_concentration"], old_cfg["field"]["bf16"]
  old = {
    "settings": {**settings, "configs": {"kpnerf": old_cfg}},
    "points": {"kpnerf": {"10": {"psnr": 20.0}}},
  }
  merged = train_length.merge_settings(
    copy.deepcopy(old), {**settings, "eval_at": [20]}, pathlib.Path("x.json")
  )
  assert (
    merged["settings"]["eval_at"] == [10, 20] and merged["settings"]["configs"]["kpnerf"] == cfg
  )
  assert merged["points"]["kpnerf"] == {"10": {"psnr": 20.0}} and merged["train_s"] == {
    "kpnerf": 0.0
  }
  changed = copy.deepcopy(settings)
  changed["configs"]["kpnerf"]["lr"] = 0.5
  with pytest.raises(KpnerfError, match=r"other settings \(kpnerf config\)"):
    train_length.merge_settings(copy.deepcopy(old), changed, pathlib.Path("x.json"))


@pytest.mark.parametrize("script", ["depth_lift", "jumps"])
def test_run_diagnostic_of_a_missing_run_is_one_line_and_writes_nothing(tmp_path, capsys, script):
  """depth_lift.py and jumps.py, which load a run and a dataset the same way."""
  import importlib

  out = tmp_path / "out.json"
  code = importlib.import_module(script).main(
    ["--run", str(tmp_path / "none"), "--train-data", str(tmp_path), "--data", str(tmp_path)]
    + ["--out", str(out)]
  )
  err = capsys.readouterr().err.strip()
  assert code != 0 and len(err.splitlines()) == 1 and err.startswith(script)
  assert not out.exists()


def test_jumps_hold_unsure_keeps_the_last_sure_position_within_an_episode():
  import jumps

  rng = np.random.default_rng(0)
  N, k = 6, 2
  kp, uv = rng.normal(size=(N, k, 3)), rng.uniform(0, 32, size=(N, k, 2))
  spread = np.full((N, k), 0.02)
  spread[2:4, 0] = 0.2  # keypoint 0 unsure on frames 2-3: held at frame 1's position
  spread[4, 1] = 0.2  # keypoint 1 unsure on frame 4, the first of episode 1: nothing to hold
  episode = np.array([0, 0, 0, 0, 1, 1])
  held_kp, held_uv = jumps.hold_unsure(kp, uv, spread, episode, 3.0)
  for t in (2, 3):
    np.testing.assert_array_equal(held_kp[t, 0], kp[1, 0])
    np.testing.assert_array_equal(held_uv[t, 0], uv[1, 0])
  np.testing.assert_array_equal(np.delete(held_kp, [2, 3], axis=0), np.delete(kp, [2, 3], axis=0))
  np.testing.assert_array_equal(held_kp[:, 1], kp[:, 1])


def test_binding_only_wants_binding_data_and_finished_folders(tmp_path, capsys):
  import binding

  out = tmp_path / "b.json"
  base = ["--data", f"door={tmp_path}", "--seeds", "0", "--variants", "paper", "--binding-only"]
  base += ["--runs", str(tmp_path / "runs"), "--out", str(out)]
  assert binding.main(base) == 2
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and "none given for door" in err
  assert binding.main(base + ["--binding-data", f"door={tmp_path}"]) == 2
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and "is not a run folder" in err
  assert not out.exists()


def test_binding_score_reads_each_read_out_against_the_bar():
  """A task's objects count as followed in a read-out (per frame, tracked, sure, sure+tracked,
  cover+sure+tracked) only when each object's best correlation >= 0.8 and probe R^2 >= 0.9 there (the hand is not
  asked), and the markdown row says so per read-out."""
  import binding

  def entry(panel, handle, r2=0.95):
    return {
      "best_corr_per_body": {"door_panel": panel, "door_handle": handle, "hand": 0.1},
      "linear_probe_r2": {"door_panel": r2, "door_handle": r2, "hand": -1.0},
      "while_moving": {},
    }

  base = entry(0.79, 0.9)
  res = {
    "psnr": 22.0,
    "object_psnr": 18.0,
    "ssim": 0.8,
    "static_floor_psnr": 25.0,
    "keypoint_binding": {"best_corr_per_body": base["best_corr_per_body"], "keypoints": []},
    "linear_probe_r2": base["linear_probe_r2"],
    "heatmap_spread": {"mean": 0.05},
    "tracked_binding": entry(0.85, 0.8, r2=0.89),  # the probe under its bar
    "sure_binding": entry(0.8, 0.81),
    "sure_tracked_binding": entry(0.9, 0.7),
    "cover_tracked_binding": entry(0.82, 0.81),
  }
  s = binding.score(res, "door")
  assert (s["objects_followed"], s["objects_tracked"]) == (False, False)
  assert (s["objects_sure"], s["objects_sure_tracked"]) == (True, False)
  assert s["objects_cover_tracked"] is True
  row = {"task": "door", "variant": "paper", "seed": 0, **s}
  line = binding.markdown({"door/paper/seed0": row}, binding.VARIANTS).splitlines()[-1]
  assert line.endswith("| no | no | yes | no | yes |") and "0.80/0.95 sure;" in line
  old = {k: v for k, v in row.items() if k != "cover_tracked"}  # a row scored before the gate
  line = binding.markdown({"door/paper/seed0": old}, binding.VARIANTS).splitlines()[-1]
  assert line.endswith("| no | no | yes | no | - |")
  assert binding.score({**res, "sure_binding": None}, "door")["objects_sure"] is False


def test_table1_long_deadline_stops_a_trainer_loop_and_only_notes_a_signal_outside_it():
  """The deadline's SIGTERM reaches a trainer's stop handler inside its loop; one that lands
  outside any trainer is noted, and the process lives on."""
  import threading
  import time

  import table1_long  # noqa: E402

  from kpnerf_jax.train.loop import StopSignals

  if threading.current_thread() is not threading.main_thread():
    pytest.skip("signal handlers need the main thread")
  with table1_long.Deadline(time.time() + 0.2) as d, StopSignals() as stop:
    t0 = time.time()
    while not stop.requested and time.time() - t0 < 5:
      time.sleep(0.01)
  assert stop.requested and stop.name == "SIGTERM" and not d.hit
  with table1_long.Deadline(time.time()) as d:
    time.sleep(1.2)
  assert d.hit
  assert table1_long.Deadline(None).left() == float("inf")


@pytest.mark.slow
def test_table1_long_in_calls_packed_and_unpacked_equals_one_call(
  tiny_dataset, tmp_path, monkeypatch
):
  """A field trained over two calls (a step cap per call), its folder packed, wiped and unpacked
  between them as on a fresh host, has the metrics and evaluations of one uninterrupted call;
  the milestones' tables and curves are written, the status says where it stands, and a dataset
  that differs from the recorded one is refused."""
  import json
  import shutil

  import table1_long  # noqa: E402
  from _helpers import SMALL

  from kpnerf_jax import config
  from kpnerf_jax.train import checkpoint as ckpt

  path, meta = tiny_dataset
  real = config.render_config
  monkeypatch.setattr(config, "render_config", lambda m, p, **o: real(m, p, **{**SMALL, **o}))
  monkeypatch.setattr(
    config, "data_config", lambda task, preset: config.from_dict(config.DataConfig, meta["config"])
  )

  def call(root, *extra):
    if not (root / "data" / "block").exists():  # a fresh host makes its data (here: a copy)
      shutil.copytree(path, root / "data" / "block")
    argv = ["--root", str(root), "--preset", "tiny", "--tasks", "block", "--models", "kpnerf"]
    return table1_long.main(argv + ["--target", "30", "--evals", "10", "--max-frames", "2", *extra])

  one, two = tmp_path / "one", tmp_path / "two"
  assert call(one) == 0
  assert call(two, "--steps-per-call", "15") == 0
  assert ckpt.latest_step(two / "runs" / "block_kpnerf_hierarchical") == 15
  assert (two / "results" / "block_kpnerf_hierarchical_10.json").exists()
  assert not (two / "results" / "block_kpnerf_hierarchical_30.json").exists()
  assert call(two, "--status", "--pack", str(tmp_path / "carry" / "t1")) == 0  # trains nothing
  shutil.rmtree(two)
  assert call(two, "--unpack", str(tmp_path / "carry" / "t1")) == 0
  run_a, run_b = (r / "runs" / "block_kpnerf_hierarchical" for r in (one, two))
  rows_a, rows_b = ckpt.read_metrics(run_a), ckpt.read_metrics(run_b)
  # The two-call run logs a row where its first call stopped (15); the rows whose windows are the
  # same in both (10, 30) agree.
  assert [r["step"] for r in rows_a] == [10, 20, 30]
  assert [r["step"] for r in rows_b] == [10, 15, 20, 30]
  for a, b in ((rows_a[0], rows_b[0]), (rows_a[-1], rows_b[-1])):
    for k in (k for k in a if k.startswith(("train/", "val/"))):
      np.testing.assert_allclose(b[k], a[k], rtol=1e-5, err_msg=k)
  for m in (10, 30):
    ea, eb = (
      json.loads((r / "results" / f"block_kpnerf_hierarchical_{m}.json").read_text())
      for r in (one, two)
    )
    assert ea["step"] == eb["step"] == m
    np.testing.assert_allclose(eb["psnr"], ea["psnr"], rtol=1e-5)
    assert (two / "results" / f"table_{m}_hierarchical.md").exists()
  assert (two / "results" / "curves_block_hierarchical.png").exists()
  status = json.loads((two / "status.json").read_text())
  assert len(status["calls"]) == 2 and status["data_sha"]["block"]
  # Another dataset under the same root is refused in one line.
  status["data_sha"]["block"] = {**status["data_sha"]["block"], "qpos": "0" * 64}
  (two / "status.json").write_text(json.dumps(status))
  assert call(two) == 2


def test_figure7_collect_reads_rows_named_by_their_files_and_writes_no_absolute_path(tmp_path):
  """figure7_protocols.py --collect: one row per NAME_PROTOCOL_PRESET.json, its protocol, budget
  and success from the eval-mpc JSON, the machine's path prefix rewritten in row and result."""
  import json

  import figure7_protocols as f7

  res = {
    "task": "block",
    "method": "kpnerf",
    "run": "/tmp/x/runs/bound",
    "trials": 4,
    "steps": 40,
    "config": {
      "oracle_population": 16,
      "oracle_iterations": 2,
      "seed": 9001,
      "cem": {"population": 32, "iterations": 2, "horizon": 10},
    },
    "protocol": {
      "name": "best",
      "planner": "icem",
      "goal_image": "scripted",
      "cost": "eq9-objects+reach-behind-sum",
      "track": "sure",
      "paper": False,
    },
    "success_rate": 0.75,
    "success_ci95": [0.3, 0.95],
    "final_error_mean": 0.05,
    "initial_error_mean": 0.15,
    "error_unit": "m (target block to goal)",
    "s_per_control_step": 0.1,
    "per_trial": {"success": [True] * 3 + [False]},
  }
  rows = tmp_path / "rows"
  rows.mkdir()
  (rows / "bound_big_best_tiny.json").write_text(json.dumps(res))
  table = f7.collect({"rows": {}}, [f"block={rows}"], "a CPU", {"/tmp/x/": "runs/x/"})
  row = table["closed_loop"]["rows"]["block/bound_big/best/tiny"]
  assert row["budget"] == "32 x 2, horizon 10" and row["track"] == "sure"
  assert row["success_rate"] == 0.75 and row["machine"] == "a CPU"
  result = table["closed_loop"]["results"]["block/bound_big/best/tiny"]
  assert result["run"] == "runs/x/runs/bound" and "per_trial" not in result
  assert '"/tmp' not in json.dumps(table)
  assert "| KP-NeRF, the bound recipe; the table's dynamics | best | 0.75 |" in "\n".join(
    f7.closed_loop_markdown(table["closed_loop"])
  )
  with pytest.raises(KpnerfError, match="not of the door task"):
    f7.collect({"rows": {}}, [f"door={rows}"], "a CPU")
