"""kpnerf reproduce at toy scale: every stage end to end, the budget stop, resume, settings guard."""

import json

import pytest

from kpnerf_jax.cli import main

ARGS = [
  "--preset",
  "tiny",
  "--tasks",
  "block",
  "--models",
  "kpnerf",
  "nerf",
  "--methods",
  "random",
  "kpnerf",
  "--episodes",
  "4",
  "--single-episodes",
  "4",
  "--render-steps",
  "20",
  "--dyn-steps",
  "20",
  "--max-eval-frames",
  "4",
  "--video-episodes",
  "1",
  "--trials",
  "2",
  "--mpc-steps",
  "2",
  "--quiet",
]


@pytest.fixture(scope="module")
def repro(tmp_path_factory):
  out = tmp_path_factory.mktemp("repro") / "r"
  # A zero budget stops before the first piece of work and leaves a resumable folder.
  assert main(["reproduce", "--out", str(out), "--budget-s", "0", *ARGS]) == 0
  assert not (out / "data").exists()
  assert main(["reproduce", "--out", str(out), *ARGS]) == 0
  return out


@pytest.mark.slow
def test_every_stage_writes_its_results(repro):
  res = repro / "results"
  stages = json.loads((res / "stages.json").read_text())
  assert all(stages[s]["done"] for s in ("data", "table1", "figure4", "figure7"))
  assert stages["data"]["calls"] == 2  # the budget-stopped call and the full one
  t1 = json.loads((res / "table1.json").read_text())
  assert set(t1["results"]["block"]) == {"kpnerf", "nerf"}
  assert "| KP-NeRF (ours) |" in (res / "table1.md").read_text()
  f4 = json.loads((res / "figure4.json").read_text())["results"]["block"]
  assert set(f4) == {"kpnerf", "nerf"}
  assert f4["kpnerf"]["horizon"] == 11  # tiny episodes have 12 frames: the horizon fits them
  assert len(f4["kpnerf"]["per_step"]["pred_psnr"]) == 12
  f7 = json.loads((res / "figure7.json").read_text())["results"]["block"]
  assert set(f7) == {"random", "kpnerf"} and f7["kpnerf"]["trials"] == 2
  assert f7["kpnerf"]["provenance"]["git_commit"]
  assert f7["kpnerf"]["protocol"]["name"] == "paper" and f7["kpnerf"]["protocol"]["paper"]
  for name in (
    "figure4.png",
    "figure7.png",
    "figure5_block_kpnerf.png",
    "figure6_block_kpnerf.gif",
    "table1_block_nerf.png",
  ):
    assert (res / name).stat().st_size > 0, name


@pytest.mark.slow
def test_a_repeat_skips_finished_work_and_other_settings_are_refused(repro, capsys):
  before = json.loads((repro / "results" / "figure7.json").read_text())
  assert main(["reproduce", "--out", str(repro), *ARGS]) == 0
  after = json.loads((repro / "results" / "figure7.json").read_text())
  assert after["results"] == before["results"]  # nothing re-run
  capsys.readouterr()
  changed = [a if a != "20" else "30" for a in ARGS]  # other step counts
  assert main(["reproduce", "--out", str(repro), *changed]) == 2
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and "other settings" in err and "Traceback" not in err


@pytest.mark.slow
def test_fewer_models_limit_the_later_stages(repro, tmp_path, capsys):
  """With --models kpnerf, figure4 predicts with kpnerf only and figure7 skips nerf (no render
  run) with a line saying so, instead of stopping on the missing run."""
  import shutil

  out = tmp_path / "r"
  shutil.copytree(repro, out)
  for name in ("figure4.json", "figure7.json"):
    (out / "results" / name).unlink()
  for dyn in (
    "block_kpnerf_dyn",
    "block_nerf_dyn",
  ):  # they name the original runs: retrain on the copies
    shutil.rmtree(out / "runs" / dyn)
  args = [a for a in ARGS]
  i = args.index("--models")
  args[i + 1 : i + 3] = ["kpnerf"]
  j = args.index("--methods")
  args[j + 1 : j + 3] = ["random", "nerf", "kpnerf"]
  assert main(["reproduce", "--out", str(out), "--stages", "figure4", "figure7", *args]) == 0
  assert "figure7 block nerf skipped (nerf is not among --models" in capsys.readouterr().err
  res = out / "results"
  assert set(json.loads((res / "figure4.json").read_text())["results"]["block"]) == {"kpnerf"}
  assert set(json.loads((res / "figure7.json").read_text())["results"]["block"]) == {
    "random",
    "kpnerf",
  }


def test_offline_make_runs_the_package_from_src(tmp_path):
  """`make reproduce WHEELS=DIR` (an offline GPU host) installs DIR's wheels without an index and
  runs `python -m kpnerf_jax`, which is the `kpnerf` command."""
  import pathlib
  import subprocess
  import sys

  root = pathlib.Path(__file__).resolve().parents[1]
  (tmp_path / "mujoco-0-py3-none-any.whl").write_bytes(b"")
  plan = subprocess.run(
    ["make", "-n", "-C", str(root), "reproduce", f"WHEELS={tmp_path}", f"PY={sys.executable}"],
    capture_output=True,
    text=True,
    check=True,
  ).stdout
  assert "--no-index --no-deps" in plan and f"{tmp_path}/*.whl" in plan
  assert f"{root}/src {sys.executable} -m kpnerf_jax reproduce --preset paper" in plan
  assert "-m venv" not in plan and "install -q -e" not in plan  # no venv, no index
  env = {**__import__("os").environ, "PYTHONPATH": str(root / "src")}
  out = subprocess.run(
    [sys.executable, "-m", "kpnerf_jax", "reproduce", "--help"],
    capture_output=True,
    text=True,
    env=env,
  )
  assert out.returncode == 0 and "--budget-s" in out.stdout


def test_figure4_curves_draw_each_representations_lines():
  from kpnerf_jax.reproduce import figure4_curves

  step = lambda a: {
    "pred_psnr": [a, a - 1],
    "encoded_psnr": [a + 1, a + 1],
    "hold_psnr": [a, a - 3],
  }
  curves = figure4_curves(
    {"block": {"kpnerf": {"per_step": step(20.0)}, "nerf": {"per_step": step(21.0)}}}
  )
  assert sorted(curves["block"]) == [
    "kpnerf (encoded)",
    "kpnerf (hold)",
    "kpnerf (predicted)",
    "nerf (encoded)",
    "nerf (hold)",
    "nerf (predicted)",
  ]
  assert curves["block"]["nerf (predicted)"] == [21.0, 20.0]
  assert curves["block"]["kpnerf (hold)"] == [20.0, 17.0] and curves["block"]["nerf (hold)"] == [
    21.0,
    18.0,
  ]


def test_bad_late_stage_settings_fail_before_any_work(tmp_path, capsys):
  out = tmp_path / "r"
  assert main(["reproduce", "--preset", "tiny", "--out", str(out), "--goal-image", "side"]) == 2
  err = capsys.readouterr().err.strip()
  assert (
    len(err.splitlines()) == 1 and "unknown --goal-image 'side'" in err and "Traceback" not in err
  )
  assert not (out / "data").exists() and not (out / "results").exists()


@pytest.mark.slow
def test_a_finished_run_saved_before_a_config_field_existed_still_counts(repro, tmp_path):
  import shutil

  from kpnerf_jax import config
  from kpnerf_jax.reproduce import _finished

  run = tmp_path / "run"
  shutil.copytree(repro / "runs" / "block_kpnerf", run)
  cfg = config.render_config("kpnerf", "tiny", steps=20)
  assert _finished(run, cfg, 20)
  saved = json.loads((run / "config.json").read_text())
  del saved["config"]["keypoint_concentration"]
  (run / "config.json").write_text(json.dumps(saved))
  assert _finished(run, cfg, 20)  # the missing field takes its default
  assert not _finished(
    run, config.render_config("kpnerf", "tiny", steps=20, keypoint_concentration=0.1), 20
  )


def test_keypoint_loss_reaches_the_keypoint_models_only(tmp_path):
  from kpnerf_jax.reproduce import Reproduction

  # One --keypoint-concentration for every model: accepted, and kept out of the NeRF configs.
  rep = Reproduction(
    tmp_path / "r",
    "tiny",
    tasks=["block"],
    render_over={"keypoint_concentration": 0.01},
    models=["kpnerf", "nerf"],
    methods=["random"],
    progress=False,
  )
  assert rep.render_config("kpnerf").keypoint_concentration == 0.01
  assert rep.render_config("nerf").keypoint_concentration == 0.0


def test_wheelhouse_pins_match_the_package():
  """`make wheelhouse` downloads with --no-deps, so its pins must be the package's own: an unpinned
  mujoco-mjx once fetched a release that needs a newer mujoco-core than the one beside it."""
  import pathlib
  import re
  import tomllib

  root = pathlib.Path(__file__).resolve().parents[1]
  deps = tomllib.loads((root / "pyproject.toml").read_text())["project"]["dependencies"]
  package = {re.match(r"[A-Za-z0-9_.-]+", d).group(0).lower(): d for d in deps}
  recipe = (root / "Makefile").read_text().split("\nwheelhouse:", 1)[1].split("\n\n", 1)[0]
  wheels = re.findall(r'"([A-Za-z0-9_.-]+)([^"]*)"', recipe)
  assert wheels, "no quoted requirements in the Makefile's wheelhouse recipe"
  for name, spec in wheels:
    if name.lower() in package:
      assert package[name.lower()] == name + spec, (
        f"Makefile wheelhouse {name + spec} != pyproject {package[name.lower()]}"
      )
  mujoco = package["mujoco"][len("mujoco") :]
  assert ("mujoco-core", mujoco) in wheels, "mujoco-core must be pinned like mujoco"
  assert package["mujoco-mjx"].endswith(mujoco.split(",")[-1]), (
    "mujoco-mjx needs the same upper bound as mujoco"
  )
