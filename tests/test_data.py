"""Datasets: round trip, re-rendering, determinism, splits, the atomic writer and bad input."""

import json
import pathlib
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpnerf_jax import KpnerfError, data_config, ensure_dataset, generate, load_dataset, make_env
from kpnerf_jax._mjx import mujoco
from kpnerf_jax.cli import main
from kpnerf_jax.config import ExploreConfig, RenderConfig, from_dict
from kpnerf_jax.data.rollout import batched_rollout
from kpnerf_jax.data import store
from kpnerf_jax.envs.camera import Camera
from kpnerf_jax.envs.raycast import GeomPoses, raycaster


def _files(folder: pathlib.Path) -> dict[str, bytes]:
  return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_round_trip(tiny_dataset, tiny_data_cfg):
  path, meta = tiny_dataset
  ds = load_dataset(path)
  E, T, S = tiny_data_cfg.episodes, tiny_data_cfg.steps, tiny_data_cfg.size
  N = E * T
  assert len(ds) == N and ds.meta["counts"] == {"episodes": E, "steps": T, "frames": N}
  assert ds["fixed_rgb"].shape == (N, S, S, 3) and ds["fixed_rgb"].dtype == np.uint8
  assert ds["moving_rgb"].shape == (N, S, S, 3) and ds["moving_c2w"].shape == (N, 4, 4)
  assert ds["action"].shape == (N, 3) and np.all(np.abs(ds["action"]) <= 1)
  assert ds["block_pos"].shape == (N, 2, 3) and ds["hand_pos"].shape == (N, 3)
  assert isinstance(ds["fixed_rgb"], np.memmap)
  np.testing.assert_array_equal(ds["episode"], np.repeat(np.arange(E), T))
  np.testing.assert_array_equal(ds["step"], np.tile(np.arange(T), E))
  splits = ds.meta["splits"]
  assert sorted(splits["train"] + splits["val"] + splits["test"]) == list(range(E))
  assert all(len(splits[k]) >= 1 for k in splits)
  assert len(ds.split("train")) == T * len(splits["train"])
  K, c2w = ds.camera_matrices("fixed")
  assert K.shape == (3, 3) and c2w.shape == (4, 4) and K[0, 2] == S / 2
  assert set(meta["packages"]) >= {"jax", "mujoco", "mujoco-mjx", "numpy"}
  assert meta["config"]["episodes"] == E
  with pytest.raises(KpnerfError, match="unknown split"):
    ds.split("holdout")


def test_frames_match_a_rerender_of_their_state(tiny_dataset, sims):
  """The stored images are what the renderer draws from the stored qpos and camera pose."""
  path, _ = tiny_dataset
  ds = load_dataset(path)
  env = make_env("block")
  m = env.mj_model
  d = mujoco.MjData(m)
  S = ds.meta["image_size"]
  rc = raycaster(env, from_dict(RenderConfig, ds.meta["config"]["render"]))
  for i in (0, len(ds) - 1):
    d.qpos[:] = ds["qpos"][i]
    mujoco.mj_kinematics(m, d)
    poses = GeomPoses(
      xpos=jnp.asarray(d.geom_xpos, jnp.float32),
      xmat=jnp.asarray(d.geom_xmat.reshape(-1, 3, 3), jnp.float32),
    )
    c2w = ds["moving_c2w"][i]
    cam = Camera(
      pos=jnp.asarray(c2w[:3, 3]),
      xmat=jnp.asarray(c2w[:3, :3]),
      fovy=jnp.asarray(ds.meta["cameras"]["moving"]["fovy"], jnp.float32),
    )
    img = rc.render(poses, cam, S, S)
    assert np.mean(np.asarray(img.seg) == ds["moving_seg"][i]) > 0.98
    rgb = np.round(np.asarray(img.rgb) * 255)
    # Poses from MuJoCo C in float64 differ from MJX in float32 by ~1e-7 m: shadow and face
    # edges may flip a pixel or two; the rest is the same colour.
    assert np.mean(np.abs(rgb - ds["moving_rgb"][i]) <= 2) > 0.93
  # Truth matches the stored joint positions.
  np.testing.assert_allclose(ds["hand_pos"], ds["qpos"][:, :3], atol=1e-6)


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path, tiny_dataset, tiny_data_cfg):
  path, _ = tiny_dataset
  again = tmp_path / "again"
  generate(tiny_data_cfg, again, progress=False)
  assert _files(again) == _files(path)
  other = tmp_path / "other"
  generate(
    data_config("block", "tiny", episodes=4, steps=6, size=16, seed=1), other, progress=False
  )
  assert np.any(load_dataset(other)["qpos"][:] != load_dataset(path)["qpos"][:])


def test_hidden_geoms_leave_the_images_not_the_physics(tmp_path, tiny_dataset, capsys):
  path, _ = tiny_dataset
  hidden = tmp_path / "hidden"
  assert (
    main(
      [
        "data",
        "--env",
        "block",
        "--episodes",
        "4",
        "--steps",
        "6",
        "--size",
        "16",
        "--hide",
        "arm",
        "hand",
        "finger",
        "--out",
        str(hidden),
        "--quiet",
      ]
    )
    == 0
  )
  a, b = load_dataset(path), load_dataset(hidden)
  assert b.meta["config"]["render"]["hidden"] == ["arm", "hand", "finger"]
  np.testing.assert_array_equal(a["qpos"][:], b["qpos"][:])  # the same rollouts
  ids = [b.meta["geoms"].index(n) for n in ("arm", "hand", "finger")]
  for view in ("fixed_seg", "moving_seg"):
    assert np.isin(a[view][:], ids).any() and not np.isin(b[view][:], ids).any()
  capsys.readouterr()
  assert main(["data", "--hide", "hnd", "--out", str(tmp_path / "bad")]) == 2
  err = capsys.readouterr().err.strip()
  assert (
    len(err.splitlines()) == 1 and "cannot hide unknown geom(s) 'hnd'" in err and "finger" in err
  )
  assert not (tmp_path / "bad").exists()


def test_single_view_door_dataset_moves_the_door(single_door_dataset):
  path, meta = single_door_dataset
  ds = load_dataset(path)
  assert "moving_rgb" not in ds.arrays and "door_angle" in ds.arrays
  assert "moving" not in meta["cameras"]
  assert meta["stats"]["moving_fraction"] > 0.05
  # `moved` says whether the door turned during the step; check it where the next frame is stored.
  angle = ds["door_angle"].reshape(4, 24)
  moved = ds["moved"].reshape(4, 24)
  np.testing.assert_array_equal(moved[:, :-1], np.abs(np.diff(angle, axis=1)) > 5e-3)


@pytest.mark.parametrize("name", ["block", "door"])
def test_exploration_makes_contact(name):
  """Directed pushes reach the objects: they move in well over 10% of the frames."""
  frames = batched_rollout(make_env(name), ExploreConfig(), jax.random.PRNGKey(0), 4, 24)
  moved = np.asarray(frames.moved)
  assert moved.mean() > 0.1, moved.mean()
  assert moved.any(axis=1).sum() >= 3  # in most episodes, not one lucky one


def test_crash_leaves_nothing(tmp_path, tiny_data_cfg, monkeypatch):
  def boom(self, meta):
    raise RuntimeError("disk full")

  monkeypatch.setattr(store.Writer, "finish", boom)
  with pytest.raises(RuntimeError, match="disk full"):
    generate(tiny_data_cfg, tmp_path / "ds", progress=False)
  assert list(tmp_path.iterdir()) == []


def test_overwrite_replaces_and_refuses_foreign_folders(tmp_path, tiny_dataset, tiny_data_cfg):
  path, _ = tiny_dataset
  out = tmp_path / "ds"
  shutil.copytree(path, out)
  (out / "fixed_rgb.npy").write_bytes(b"junk")
  generate(tiny_data_cfg, out, overwrite=True, progress=False)
  assert _files(out) == _files(path)
  assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]
  foreign = tmp_path / "notes"
  foreign.mkdir()
  (foreign / "thesis.tex").write_text("precious")
  with pytest.raises(KpnerfError, match="not a kpnerf dataset folder"):
    generate(tiny_data_cfg, foreign, overwrite=True, progress=False)
  assert (foreign / "thesis.tex").read_text() == "precious"


def test_ensure_reuses_a_matching_dataset_and_refuses_another(tiny_dataset, tiny_data_cfg):
  path, _ = tiny_dataset
  before = (path / store.META).stat().st_mtime_ns
  assert ensure_dataset(tiny_data_cfg, path).meta == load_dataset(path).meta
  assert (path / store.META).stat().st_mtime_ns == before  # loaded, not regenerated
  other = data_config("block", "tiny", episodes=4, steps=6, size=32)
  with pytest.raises(KpnerfError, match=r"other settings than asked for \(differing: size\)"):
    ensure_dataset(other, path)
  with pytest.raises(KpnerfError, match=r"\(differing: env\)"):
    ensure_dataset(data_config("door", "tiny", episodes=4, steps=6, size=16), path)


def test_show_data_writes_a_contact_sheet(tiny_dataset, tmp_path, capsys):
  path, _ = tiny_dataset
  out = tmp_path / "sheet.png"
  assert main(["show-data", str(path), "--out", str(out)]) == 0
  assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
  assert "wrote" in capsys.readouterr().out


def _corrupt_copy(path, tmp_path, how):
  bad = tmp_path / how
  shutil.copytree(path, bad)
  f = bad / "fixed_rgb.npy"
  if how == "checksum":
    data = bytearray(f.read_bytes())
    data[-1] ^= 0xFF
    f.write_bytes(bytes(data))
  elif how == "truncated":
    f.write_bytes(f.read_bytes()[:-100])
  elif how == "missing":
    f.unlink()
  elif how == "schema":
    meta = json.loads((bad / "meta.json").read_text())
    meta["schema_version"] = 99
    (bad / "meta.json").write_text(json.dumps(meta))
  return bad


@pytest.mark.parametrize(
  "how,message",
  [
    ("checksum", "checksum mismatch"),
    ("truncated", "truncated"),
    ("missing", "missing"),
    ("schema", "schema version 99"),
  ],
)
def test_loader_rejects_broken_datasets(tiny_dataset, tmp_path, capsys, how, message):
  path, _ = tiny_dataset
  bad = _corrupt_copy(path, tmp_path, how)
  with pytest.raises(KpnerfError, match=message):
    load_dataset(bad)
  assert main(["show-data", str(bad)]) == 2
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and message in err
  assert not (bad / "contact_sheet.png").exists()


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


@pytest.mark.parametrize(
  "verb", [[], ["data"], ["show-data"], ["train-render"], ["eval-render"], ["bench"]]
)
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
