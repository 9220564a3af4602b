"""train-dyn (train/dynamics.py): a known linear system, encodings, windows, resume, validation
selection, NaN guard, one trace, representation shapes and the CLI's bad input."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpnerf_jax import KpnerfError
from kpnerf_jax.cli import main
from kpnerf_jax.config import dyn_config
from kpnerf_jax.data.store import load
from kpnerf_jax.models.dynamics import Normaliser, predict, rollout
from kpnerf_jax.models.scene import SceneModel
from kpnerf_jax.train import checkpoint as ckpt
from kpnerf_jax.train import dynamics as dyn_lib
from kpnerf_jax.train import render as render_lib

from _helpers import A, D, small

MODELS = ("kpnerf", "kpnerf_nolocal", "nerf", "nerf_lowdim")


# --------------------------------------------------------------------------- a known system


def linear_system(seed=0):
  """A stable z_{t+1} = A z_t + B a_t: a rotation (Cayley transform of a skew matrix) times 0.95."""
  rng = np.random.default_rng(seed)
  S = rng.normal(size=(D, D)) * 0.3
  S = S - S.T
  Amat = 0.95 * np.linalg.solve(np.eye(D) - S, np.eye(D) + S)
  Bmat = rng.normal(size=(D, A)) * 0.3
  assert np.max(np.abs(np.linalg.eigvals(Amat))) < 0.96
  return Amat, Bmat


def encoding_of(z, action, order=None, splits=None):
  """An encoding dict as `encode_dataset` writes it, of z (E, T, D) and actions (E, T, A);
  `order` gives the episode id of each stored block (default 0..E-1)."""
  E, T = z.shape[:2]
  ids = np.arange(E) if order is None else np.asarray(order)
  if splits is None:
    n_test = n_val = max(1, E // 10)
    splits = {
      "train": sorted(ids[: E - n_val - n_test].tolist()),
      "val": sorted(ids[E - n_val - n_test : E - n_test].tolist()),
      "test": sorted(ids[E - n_test :].tolist()),
    }
  return {
    "z": z.reshape(E * T, -1).astype(np.float32),
    "action": action.reshape(E * T, -1).astype(np.float32),
    "episode": np.repeat(ids, T).astype(np.int32),
    "step": np.tile(np.arange(T), E).astype(np.int32),
    "moved": np.ones(E * T, bool),
    "meta": {
      "splits": splits,
      "episode_steps": T,
      "model": "kpnerf",
      "run": "synthetic-run",
      "data": "synthetic-data",
      "env": "block",
      "dim": z.shape[-1],
      "run_step": 0,
      "data_sha": {"z": "0" * 64},
    },
  }


def linear_encoding(episodes=200, T=20, seed=0):
  Amat, Bmat = linear_system(seed)
  rng = np.random.default_rng(seed + 1)
  a = rng.uniform(-1, 1, (episodes, T, A))
  z = np.zeros((episodes, T, D))
  z[:, 0] = rng.normal(size=(episodes, D))
  for t in range(T - 1):
    z[:, t + 1] = z[:, t] @ Amat.T + a[:, t] @ Bmat.T
  return encoding_of(z, a)


@pytest.fixture(scope="module")
def linear_npz(tmp_path_factory):
  enc = linear_encoding()
  path = tmp_path_factory.mktemp("enc") / "linear.npz"
  dyn_lib.save_encoding(path, enc)
  return path, enc


def test_encoding_round_trips(linear_npz, tmp_path):
  path, enc = linear_npz
  back = dyn_lib.load_encoding(path)
  assert back["meta"] == enc["meta"]
  for k in ("z", "action", "episode", "step", "moved"):
    np.testing.assert_array_equal(back[k], enc[k])
  (tmp_path / "junk.npz").write_bytes(b"not a zip")
  for bad, msg in (
    (tmp_path / "none.npz", "is not an encoding file"),
    (tmp_path / "junk.npz", "not a readable .npz"),
  ):
    with pytest.raises(KpnerfError, match=msg):
      dyn_lib.load_encoding(bad)


def test_learns_a_known_linear_system(linear_npz, tmp_path):
  path, enc = linear_npz
  cfg = dyn_config("tiny", steps=4000, width=64, depth=2, lr=3e-3, log_every=500, ckpt_every=4000)
  out = tmp_path / "lin"
  # With encoding= the run and data come from the encoding's meta.
  row = dyn_lib.train_dyn(cfg, None, None, out, progress=False, encoding=path)
  assert row["step"] == 4000
  rows = ckpt.read_metrics(out)
  assert [r["step"] for r in rows] == list(range(500, 4001, 500))
  assert rows[-1]["val/loss"] < 0.05 * rows[0]["val/loss"]
  saved = json.loads((out / "config.json").read_text())
  assert saved["run"] == "synthetic-run" and saved["data"] == "synthetic-data" and saved["dim"] == D
  np.testing.assert_array_equal(dyn_lib.load_encoding(out / dyn_lib.ENCODING)["z"], enc["z"])

  _, model, params, norm, _ = dyn_lib.load_dyn(out)
  # The normaliser in the checkpoint is the train split's.
  ref = Normaliser.fit(*dyn_lib.transitions(enc, "train"))
  for k in ("z_mean", "z_std", "a_mean", "a_std", "dz_mean", "dz_std"):
    np.testing.assert_allclose(np.asarray(getattr(norm, k)), np.asarray(getattr(ref, k)), rtol=1e-6)

  H = cfg.horizon
  held = enc["meta"]["splits"]["test"]
  starts = dyn_lib.window_starts(enc, "test", H)
  assert len(starts) == len(held) * (20 - H) and not set(held) & set(enc["meta"]["splits"]["train"])
  z0, actions, targets = (
    np.asarray(x)
    for x in dyn_lib.gather_windows(
      jnp.asarray(enc["z"]), jnp.asarray(enc["action"]), jnp.asarray(starts), H
    )
  )
  pred = np.asarray(jax.vmap(lambda z, a: rollout(model, params, norm, z, a))(z0, actions))
  err = np.linalg.norm(pred - targets, axis=-1).mean(0)  # (H,)
  naive = np.linalg.norm(targets - z0[:, None], axis=-1).mean(0)  # no change predicted
  assert np.all(naive > 1.0), naive
  ratio = err / naive
  assert ratio[0] < 0.05 and ratio[-1] < 0.05, ratio
  # One step from every held-out state (not only window starts).
  t = dyn_lib.window_starts(enc, "test", 1)
  one = np.asarray(
    jax.vmap(lambda z, a: predict(model, params, norm, z, a))(enc["z"][t], enc["action"][t])
  )
  e1 = np.linalg.norm(one - enc["z"][t + 1], axis=-1).mean()
  n1 = np.linalg.norm(enc["z"][t] - enc["z"][t + 1], axis=-1).mean()
  assert e1 < 0.05 * n1, (e1, n1)


# --------------------------------------------------------------------------- windows


def test_window_starts_stay_inside_one_episode_of_the_split():
  E, T = 7, 6
  rng = np.random.default_rng(0)
  order = [4, 0, 6, 2, 5, 1, 3]  # episodes stored in blocks, not in id order
  splits = {"train": [0, 2, 4, 6], "val": [1, 5], "test": [3]}
  enc = encoding_of(
    rng.normal(size=(E, T, 2)), rng.normal(size=(E, T, A)), order=order, splits=splits
  )
  ep, st = enc["episode"], enc["step"]
  for split, episodes in splits.items():
    for H in range(1, T):
      t = dyn_lib.window_starts(enc, split, H)
      assert t.dtype == np.int32 and len(t) == len(episodes) * (T - H), (split, H)
      assert np.all(np.diff(t) > 0)
      assert set(ep[t]) == set(episodes)
      for h in range(1, H + 1):  # every frame of the window: same episode, consecutive steps
        assert np.all(ep[t + h] == ep[t]) and np.all(st[t + h] == st[t] + h), (split, H, h)
      # and every start that qualifies is there
      want = [i for i in range(E * T) if ep[i] in episodes and st[i] + H <= T - 1]
      assert t.tolist() == want
  z0, acts, tg = dyn_lib.transitions(enc, "val")
  t = dyn_lib.window_starts(enc, "val", 1)
  np.testing.assert_array_equal(tg, enc["z"][t + 1] - enc["z"][t])
  np.testing.assert_array_equal(acts, enc["action"][t])
  H = 3
  t = dyn_lib.window_starts(enc, "train", H)
  g0, ga, gt = (
    np.asarray(x)
    for x in dyn_lib.gather_windows(
      jnp.asarray(enc["z"]), jnp.asarray(enc["action"]), jnp.asarray(t), H
    )
  )
  assert g0.shape == (len(t), 2) and ga.shape == (len(t), H, A) and gt.shape == (len(t), H, 2)
  for i, s in enumerate(t):
    np.testing.assert_array_equal(ga[i], enc["action"][s : s + H])
    np.testing.assert_array_equal(gt[i], enc["z"][s + 1 : s + H + 1])
  with pytest.raises(KpnerfError, match="horizon 6 needs episodes of at least 7 frames"):
    dyn_lib.window_starts(enc, "train", T)
  with pytest.raises(KpnerfError, match="unknown split 'dev'"):
    dyn_lib.window_starts(enc, "dev", 1)


# --------------------------------------------------------------------------- training mechanics


def quick(**over):
  return dyn_config(
    "tiny", **{**dict(steps=40, width=32, depth=2, batch=16, log_every=10, ckpt_every=20), **over}
  )


@pytest.mark.slow
def test_resume_reproduces_the_uninterrupted_run(linear_npz, tmp_path):
  path, _ = linear_npz
  cfg = quick()
  dyn_lib.train_dyn(cfg, None, None, tmp_path / "straight", progress=False, encoding=path)
  dyn_lib.train_dyn(
    cfg, None, None, tmp_path / "killed", progress=False, encoding=path, stop_after=20
  )
  assert [r["step"] for r in ckpt.read_metrics(tmp_path / "killed")] == [10, 20]
  # A kill after step 20's checkpoint: a row of lost work and a torn line.
  ckpt.append_metrics(tmp_path / "killed", {"step": 30, "train/loss": 123.0})
  with open(tmp_path / "killed" / "metrics.jsonl", "a") as f:
    f.write('{"step": 31, "train/lo')
  # Resumed without --encoding: the run's own encoded.npz is used.
  dyn_lib.train_dyn(cfg, None, None, tmp_path / "killed", resume=True, progress=False)
  a, b = ckpt.read_metrics(tmp_path / "straight"), ckpt.read_metrics(tmp_path / "killed")
  assert [r["step"] for r in a] == [r["step"] for r in b] == [10, 20, 30, 40]
  for key in (
    "train/loss",
    "val/loss",
    "train/grad_norm",
    "val/first_step_error",
    "val/last_step_error",
  ):
    np.testing.assert_allclose([r[key] for r in b], [r[key] for r in a], rtol=1e-6, err_msg=key)
  la, lb = dyn_lib.load_dyn(tmp_path / "straight"), dyn_lib.load_dyn(tmp_path / "killed")
  assert la[4]["selected_step"] == lb[4]["selected_step"]  # the same best-validation step
  jax.tree_util.tree_map(
    lambda x, y: np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6), la[2], lb[2]
  )
  with pytest.raises(KpnerfError, match=r"config differs from the run's \(config.lr\)"):
    dyn_lib.train_dyn(quick(lr=1e-2), None, None, tmp_path / "killed", resume=True, progress=False)
  with pytest.raises(KpnerfError, match="exists; pass --resume"):
    dyn_lib.train_dyn(cfg, None, None, tmp_path / "killed", progress=False, encoding=path)
  with pytest.raises(KpnerfError, match="holds no run to resume"):
    dyn_lib.train_dyn(
      cfg, None, None, tmp_path / "nothing", resume=True, progress=False, encoding=path
    )


def test_selects_the_parameters_of_the_lowest_validation_loss(tmp_path):
  """Unpredictable increments and few training episodes: the model can only memorise, so the
  validation loss rises after its first rows. load_dyn must give the parameters of the lowest
  row (their validation loss recomputed equals that row's), and select='last' the last step."""
  rng = np.random.default_rng(3)
  E, T = 10, 20
  z = np.cumsum(rng.normal(size=(E, T, D)), axis=1)
  enc = encoding_of(
    z,
    rng.uniform(-1, 1, (E, T, A)),
    splits={"train": [0, 1, 2], "val": [3, 4, 5, 6], "test": [7, 8, 9]},
  )
  path = tmp_path / "noise.npz"
  dyn_lib.save_encoding(path, enc)
  cfg = quick(steps=300, width=128, lr=3e-3, warmup=1, log_every=20, ckpt_every=100)
  dyn_lib.train_dyn(cfg, None, None, tmp_path / "best", progress=False, encoding=path)
  rows = ckpt.read_metrics(tmp_path / "best")
  best = min(rows, key=lambda r: r["val/loss"])
  assert best["step"] < 300 and rows[-1]["val/loss"] > 1.2 * best["val/loss"], [
    r["val/loss"] for r in rows
  ]
  _, model, params, norm, saved = dyn_lib.load_dyn(tmp_path / "best")
  assert saved["selected_step"] == best["step"] and saved["selected_by"] == "lowest validation loss"
  val = dyn_lib._dyn_data(enc, cfg).val
  np.testing.assert_allclose(
    float(dyn_lib.batch_loss(model, params, norm, *val)[0]), best["val/loss"], rtol=1e-5
  )
  # The last step on request, and for a run trained with select="last" (which keeps no best).
  assert dyn_lib.load_dyn(tmp_path / "best", step=300)[4]["selected_step"] == 300
  dyn_lib.train_dyn(
    quick(steps=300, width=128, lr=3e-3, warmup=1, log_every=20, ckpt_every=100, select="last"),
    None,
    None,
    tmp_path / "last",
    progress=False,
    encoding=path,
  )
  assert not (tmp_path / "last" / dyn_lib.BEST).exists()
  _, _, p_last, _, s_last = dyn_lib.load_dyn(tmp_path / "last")
  assert s_last["selected_step"] == 300 and s_last["selected_by"] == "last step"
  np.testing.assert_allclose(
    float(dyn_lib.batch_loss(model, p_last, norm, *val)[0]), rows[-1]["val/loss"], rtol=1e-5
  )
  with pytest.raises(KpnerfError, match="unknown --select 'first'"):
    dyn_config("tiny", select="first")


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(
  linear_npz, tmp_path, monkeypatch
):
  path, _ = linear_npz
  cfg = quick(ckpt_every=10)
  run = tmp_path / "nan"
  dyn_lib.train_dyn(cfg, None, None, run, progress=False, encoding=path, stop_after=10)
  real = dyn_lib.multistep_loss

  def poisoned(*a):
    loss, per_step = real(*a)
    return loss * jnp.nan, per_step

  monkeypatch.setattr(dyn_lib, "multistep_loss", poisoned)
  with pytest.raises(
    KpnerfError, match=r"non-finite loss or gradient at step 11.*last good checkpoint \(step 10\)"
  ):
    dyn_lib.train_dyn(cfg, None, None, run, resume=True, progress=False)
  mgr = ckpt.manager(run)
  assert mgr.all_steps() == [10]
  mgr.close()
  assert [r["step"] for r in ckpt.read_metrics(run)] == [10]


def test_train_step_traces_once(linear_npz, tmp_path, monkeypatch):
  path, _ = linear_npz
  traced = []
  real = dyn_lib.gather_windows

  def counting(z, action, starts, horizon):
    if isinstance(starts, jax.core.Tracer):  # inside the jitted step; _dyn_data's call is eager
      traced.append(starts.shape)
    return real(z, action, starts, horizon)

  monkeypatch.setattr(dyn_lib, "gather_windows", counting)
  row = dyn_lib.train_dyn(
    quick(steps=35), None, None, tmp_path / "once", progress=False, encoding=path
  )
  assert row["step"] == 35
  assert traced == [(16,)]


# --------------------------------------------------------------------------- representations


@pytest.mark.parametrize("kind", MODELS + ("kpnerf_robot",))
def test_representation_and_condition_shapes(kind, tiny_dataset):
  path, _ = tiny_dataset
  ds = load(path)
  cfg = small(kind)
  model = render_lib.build_model(cfg, ds.meta)
  K, c2w = (jnp.asarray(a) for a in ds.camera_matrices("fixed"))
  params = render_lib.initial_state(
    model, cfg, render_lib.make_optimizer(cfg), ds.meta["image_size"], K, c2w
  ).params
  images = jnp.asarray(ds["fixed_rgb"][:3], jnp.float32) / 255.0
  robot = jnp.asarray(ds["hand_pos"][:3], jnp.float32)
  enc = jax.vmap(lambda im, r: model.apply(params, im, K, c2w, r, method=SceneModel.encode))(
    images, robot
  )
  expect = {
    "kpnerf": 18,
    "kpnerf_robot": 18 + dyn_lib.ROBOT_DIMS,
    "kpnerf_nolocal": 18,
    "nerf": cfg.field.embed_dim,
    "nerf_lowdim": cfg.field.lowdim_embed,
  }
  assert expect["nerf"] == 128 and expect["nerf_lowdim"] == 18  # FieldConfig defaults
  z = dyn_lib.representation(kind, enc, robot)
  assert z.shape == (3, expect[kind])
  np.testing.assert_allclose(
    np.asarray(dyn_lib.make_encode_fn(model)(params, images, K, c2w, robot)),
    np.asarray(z),
    rtol=1e-5,
    atol=1e-6,
  )
  for i in range(3):
    cond = dyn_lib.condition(model, z[i])
    assert cond.shape == enc["cond"][i].shape
    np.testing.assert_allclose(np.asarray(cond), np.asarray(enc["cond"][i]), rtol=1e-5, atol=1e-6)
    if kind in ("kpnerf", "kpnerf_nolocal"):
      assert cond.shape == (6, 3)
      np.testing.assert_allclose(
        np.asarray(cond), np.asarray(model.normalise(enc["keypoints"][i])), rtol=1e-5, atol=1e-6
      )
      np.testing.assert_allclose(np.asarray(z[i]).reshape(6, 3), np.asarray(enc["keypoints"][i]))
    elif kind == "kpnerf_robot":  # the learned keypoints, then the robot's known points
      pts = jnp.concatenate([enc["keypoints"][i], enc["robot_points"][i]])
      assert cond.shape == (6 + len(cfg.field.robot_offsets), 3)
      np.testing.assert_allclose(
        np.asarray(cond), np.asarray(model.normalise(pts)), rtol=1e-5, atol=1e-6
      )
      np.testing.assert_allclose(
        np.asarray(z[i][:18]).reshape(6, 3), np.asarray(enc["keypoints"][i])
      )
      np.testing.assert_allclose(np.asarray(z[i][18:]), np.asarray(robot[i]))
    else:
      np.testing.assert_array_equal(np.asarray(cond), np.asarray(enc["embedding"][i]))


@pytest.mark.slow
def test_dynamics_cli_bad_input(render_run, dyn_run, tiny_dataset, tmp_path, capsys):
  path, _ = tiny_dataset
  (tmp_path / "not_data").mkdir()
  (tmp_path / "not_data" / "x.txt").write_text("hello")
  exists = tmp_path / "exists.npz"
  exists.write_bytes(b"")
  common = ["--run", str(render_run), "--data", str(path)]
  cases = [
    (
      [
        "eval-video",
        *common,
        "--dyn",
        str(dyn_run),
        "--horizon",
        "6",
        "--out",
        str(tmp_path / "v.json"),
      ],
      "--horizon must be in [1, 5] for episodes of 6 frames",
    ),
    (
      [
        "eval-video",
        *common,
        "--dyn",
        str(dyn_run),
        "--horizon",
        "0",
        "--out",
        str(tmp_path / "v.json"),
      ],
      "--horizon must be in [1, 5]",
    ),
    (
      [
        "eval-video",
        *common,
        "--dyn",
        str(render_run),
        "--horizon",
        "2",
        "--out",
        str(tmp_path / "v.json"),
      ],
      "is not a train-dyn run",
    ),
    (["train-dyn", *common, "--out", str(dyn_run)], "exists; pass --resume"),
    (["train-dyn", *common, "--out", str(dyn_run), "--resume", "--steps", "40"], "config differs"),
    (["train-dyn", *common, "--out", str(tmp_path / "none"), "--resume"], "holds no run to resume"),
    (
      ["train-dyn", *common, "--out", str(tmp_path / "long"), "--horizon", "6"],
      "horizon 6 needs episodes",
    ),
    (
      ["train-dyn", *common, "--out", str(tmp_path / "zero"), "--steps", "0"],
      "--steps must be positive",
    ),
    (
      ["train-dyn", *common, "--out", str(tmp_path / "neg"), "--seed", "-1"],
      "--seed must be non-negative",
    ),
    (
      [
        "encode",
        "--run",
        str(render_run),
        "--data",
        str(tmp_path / "not_data"),
        "--out",
        str(tmp_path / "e.npz"),
      ],
      "is not a kpnerf dataset",
    ),
    (
      [
        "encode",
        "--run",
        str(render_run),
        "--data",
        str(tmp_path / "missing"),
        "--out",
        str(tmp_path / "e.npz"),
      ],
      "is not a folder",
    ),
    (["encode", *common, "--out", str(exists)], "exists; pass --overwrite"),
    (
      ["encode", *common, "--out", str(tmp_path / "e.npz"), "--batch", "0"],
      "--batch must be positive",
    ),
  ]
  for args, message in cases:
    assert main([*args, "--quiet"]) == 2, args
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err and "Traceback" not in err, (args, err)
    assert err.startswith(f"kpnerf {args[0]}: error: "), err
  for name in ("v.json", "v.png", "none", "long", "zero", "e.npz"):
    assert not (tmp_path / name).exists(), name
  assert exists.read_bytes() == b""
  # The refused calls left the existing run as it was.
  assert [r["step"] for r in ckpt.read_metrics(dyn_run)] == [30]
