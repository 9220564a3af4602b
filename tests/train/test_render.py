"""train-render (train/render.py) on the tiny dataset: learning, resume, NaN guard, sharding, the
keypoint losses, change rays, windows and the proposal sampler."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpnerf_jax import KpnerfError
from kpnerf_jax.cli import main
from kpnerf_jax.train import checkpoint as ckpt
from kpnerf_jax.train import losses
from kpnerf_jax.train import render as train_lib

from _helpers import PROPOSAL, SMALL, small


@pytest.mark.slow
def test_tiny_training_lowers_the_loss(trained):
  rows = ckpt.read_metrics(trained)
  assert [r["step"] for r in rows] == list(range(10, 151, 10))
  first, last = rows[0]["train/mse"], rows[-1]["train/mse"]
  assert last < 0.6 * first and last < 0.03, (first, last)
  assert rows[-1]["perf/rays_per_s"] > 0
  saved = json.loads((trained / "config.json").read_text())
  assert saved["config"]["steps"] == 150 and saved["config"]["field"]["model"] == "kpnerf"


@pytest.mark.slow
def test_resume_reproduces_the_uninterrupted_run(tiny_dataset, tmp_path):
  path, _ = tiny_dataset
  cfg = small(steps=40)
  train_lib.train_render(cfg, path, tmp_path / "straight", progress=False)
  train_lib.train_render(cfg, path, tmp_path / "killed", progress=False, stop_after=20)
  saved = json.loads((tmp_path / "killed" / "config.json").read_text())
  del saved["config"]["keypoint_concentration"]  # as a run saved before the field existed
  (tmp_path / "killed" / "config.json").write_text(json.dumps(saved))
  # A kill after step 20's checkpoint but before the end: metrics of the lost work are dropped.
  ckpt.append_metrics(tmp_path / "killed", {"step": 25, "train/loss": 123.0})
  with open(tmp_path / "killed" / "metrics.jsonl", "a") as f:
    f.write('{"step": 26, "train/lo')  # a line torn by the kill
  train_lib.train_render(cfg, path, tmp_path / "killed", resume=True, progress=False)
  a, b = ckpt.read_metrics(tmp_path / "straight"), ckpt.read_metrics(tmp_path / "killed")
  assert [r["step"] for r in a] == [r["step"] for r in b] == [10, 20, 30, 40]
  np.testing.assert_allclose([r["train/loss"] for r in b], [r["train/loss"] for r in a], rtol=1e-6)
  with pytest.raises(
    KpnerfError, match=r"config differs from the run's \(config.field.width, config.lr\)"
  ):
    train_lib.train_render(
      small(steps=40, lr=1e-2, field_width=16),
      path,
      tmp_path / "killed",
      resume=True,
      progress=False,
    )


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(
  tiny_dataset, tmp_path, monkeypatch
):
  path, _ = tiny_dataset
  cfg = small(steps=40)
  run = tmp_path / "nan"
  train_lib.train_render(cfg, path, run, progress=False, stop_after=10)
  monkeypatch.setattr(losses, "photometric_loss", lambda pred, target: np.nan * pred.sum())
  with pytest.raises(
    KpnerfError, match=r"non-finite loss or gradient at step 11.*last good checkpoint \(step 10\)"
  ):
    train_lib.train_render(cfg, path, run, resume=True, progress=False)
  mgr = ckpt.manager(run)
  assert mgr.all_steps() == [10]
  mgr.close()
  assert [r["step"] for r in ckpt.read_metrics(run)] == [10]


def test_train_step_traces_once(tiny_dataset, tmp_path, monkeypatch):
  path, _ = tiny_dataset
  calls = []
  real = train_lib.sample_batch
  monkeypatch.setattr(train_lib, "sample_batch", lambda *a: (calls.append(1), real(*a))[1])
  train_lib.train_render(small(steps=20), path, tmp_path / "once", progress=False)
  assert len(calls) == 1


SHARD_SCRIPT = """
import json, sys
import jax
from kpnerf_jax.config import render_config
from kpnerf_jax.train import render as t, checkpoint as c
cfg = render_config("kpnerf", "tiny", **json.loads(sys.argv[3]))
t.train_render(cfg, sys.argv[1], sys.argv[2], progress=False)
print(json.dumps({"devices": jax.device_count(), "loss": [r["train/loss"] for r in c.read_metrics(sys.argv[2])]}))
"""


@pytest.mark.slow
def test_two_and_four_devices_give_the_same_losses_as_one(tiny_dataset, tmp_path):
  path, _ = tiny_dataset
  over = {
    **SMALL,
    "steps": 20,
    "frames_per_step": 4,
    "field_encoder_features": [8, 8],
    "field_encoder_strides": [1, 2],
  }
  env = dict(os.environ)
  out = {}
  for n in (1, 2, 4):
    # The suite's XLA flags (conftest) and n host devices.
    env["XLA_FLAGS"] = f"{os.environ['XLA_FLAGS']} --xla_force_host_platform_device_count={n}"
    res = subprocess.run(
      [sys.executable, "-c", SHARD_SCRIPT, str(path), str(tmp_path / f"d{n}"), json.dumps(over)],
      capture_output=True,
      text=True,
      env=env,
      timeout=600,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    out[n] = json.loads(res.stdout.strip().splitlines()[-1])
  assert [out[n]["devices"] for n in (1, 2, 4)] == [1, 2, 4]
  np.testing.assert_allclose(out[2]["loss"], out[1]["loss"], rtol=1e-4)
  np.testing.assert_allclose(out[4]["loss"], out[1]["loss"], rtol=1e-4)


@pytest.mark.slow
def test_train_render_bad_input(tiny_dataset, trained, tmp_path, capsys):
  path, _ = tiny_dataset
  cases = [
    (["--model", "gan", "--data", str(path)], "unknown model 'gan'"),
    (["--data", str(path), "--out", str(trained)], "exists; pass --resume"),
    (["--data", str(path), "--out", str(tmp_path / "none"), "--resume"], "holds no run to resume"),
    (["--data", str(path), "--env", "door", "--out", str(tmp_path / "x")], "holds the block task"),
    (
      ["--data", str(path), "--steps", "0", "--out", str(tmp_path / "y")],
      "--steps must be positive",
    ),
    (
      ["--data", str(path), "--seed", "-1", "--out", str(tmp_path / "y")],
      "--seed must be non-negative",
    ),
    (
      ["--data", str(path), "--warmup", "-1", "--out", str(tmp_path / "y")],
      "--warmup must be non-negative",
    ),
    (
      ["--data", str(path), "--keypoint-concentration", "-0.1", "--out", str(tmp_path / "y")],
      "--keypoint-concentration must be non-negative",
    ),
    (["--data", str(tmp_path / "missing")], "is not a folder"),
  ]
  for args, message in cases:
    assert main(["train-render", "--quiet"] + args) == 2, args
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, (args, err)
  assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def _one_batch(ds, cfg, data):
  """(model, (params, batch, key, data)): an initial state's loss arguments on one batch of
  `data`, for the tests that a loss adds its weight times its term."""
  model = train_lib.build_model(cfg, ds.meta)
  state = train_lib.initial_state(
    model, cfg, train_lib.make_optimizer(cfg), ds.meta["image_size"], data.K_fixed, data.c2w_fixed
  )
  batch = train_lib.sample_batch(jax.random.PRNGKey(0), data, cfg)
  return model, (state.params, batch, jax.random.PRNGKey(1), data)


def _losses(model, cfgs):
  """f(args, step) -> [(loss, stats) of each config in `cfgs`] on the same loss arguments: under
  one jit, one compile for them all (op by op, a loss is some hundred small compiles)."""
  fns = [train_lib.make_loss(model, cfg) for cfg in cfgs]
  return jax.jit(lambda args, step: [fn(*args, step) for fn in fns])


def test_keypoint_concentration_adds_its_weight_times_the_squared_spread(tiny_dataset):
  """loss(w) = loss(0) + w * mean(spread^2) on one batch, with the spread of the encoder's heatmaps,
  logged as train/keypoint_concentration."""
  from kpnerf_jax.data import store
  from kpnerf_jax.models.scene import SceneModel

  path, _ = tiny_dataset
  ds = store.load(path)
  cfg = small()
  data = train_lib.render_data(ds, "train")
  model, args = _one_batch(ds, cfg, data)
  w = 0.5
  base_fn, term_fn = (train_lib.make_loss(model, c) for c in (cfg, small(keypoint_concentration=w)))
  spread_of = lambda params, images: jax.vmap(
    lambda im: model.apply(params, im, data.K_fixed, data.c2w_fixed, method=SceneModel.encode)[
      "spread"
    ]
  )(images)
  # One compile for the three, not ~100 eager ones.
  (base, stats), (with_term, term_stats), spread = jax.jit(
    lambda *a: (base_fn(*a), term_fn(*a), spread_of(a[0], a[1].images))
  )(*args)
  assert 0.0 < float(stats["train/heat_spread"]) < 0.41
  assert "train/keypoint_concentration" not in stats
  want = float(jnp.mean(spread**2))
  np.testing.assert_allclose(float(term_stats["train/keypoint_concentration"]), want, rtol=1e-5)
  np.testing.assert_allclose(float(with_term - base), w * want, rtol=1e-5)


def test_single_view_data_is_refused(single_door_dataset, tmp_path, capsys):
  single, _ = single_door_dataset
  assert (
    main(
      [
        "train-render",
        "--env",
        "door",
        "--data",
        str(single),
        "--out",
        str(tmp_path / "r"),
        "--quiet",
      ]
    )
    == 2
  )
  assert "single-view dataset" in capsys.readouterr().err
  assert not (tmp_path / "r").exists()


def test_change_masks_find_what_moved():
  images = np.zeros((4, 8, 8, 3), np.uint8)
  images[2, 3, 5] = 200  # something appears in frame 2 of episode 0
  images[3] = 100  # episode 1 has one frame: nothing differs from its median
  masks = train_lib.change_masks(images, np.array([0, 0, 0, 1]), 0.05)
  assert masks[2, 3, 5] and masks.sum() == 1
  # Against the whole set's median (0): episode 1's frame differs everywhere, and a body that
  # stands still through episode 0 (pixel (1, 1)) but is not where it usually is counts too.
  images[:3, 1, 1] = 150
  images = np.concatenate([images, np.zeros((5, 8, 8, 3), np.uint8)])
  episode = np.array([0, 0, 0, 1, 2, 2, 2, 2, 2])
  masks = train_lib.change_masks(images, episode, 0.05, "dataset")
  assert masks[3].all() and masks[:3, 1, 1].all() and masks[2, 3, 5] and masks[4:].sum() == 0
  assert masks[:3].sum() == 4
  assert not train_lib.change_masks(images, episode, 0.05, "episode")[:3, 1, 1].any()
  with pytest.raises(KpnerfError, match="unknown change reference"):
    train_lib.change_masks(images, episode, 0.05, "median")


def test_change_rays_land_on_changed_pixels(tiny_dataset):
  import jax
  import jax.numpy as jnp

  from kpnerf_jax.data.store import load
  from kpnerf_jax.envs.camera import project

  path, _ = tiny_dataset
  cfg = small(
    change_ray_fraction=0.5, fixed_ray_fraction=0.5
  )  # 16 fixed rays, 8 of them on changes
  data = train_lib.render_data(load(path), "train", cfg.change_threshold)
  assert 0 < float(data.fixed_change.mean()) < 0.5  # the real masks mark a small moving part
  only = jnp.zeros_like(data.fixed_change).at[:, 3, 5].set(True)  # one changed pixel: (u 5, v 3)
  rays = train_lib.sample_batch(jax.random.PRNGKey(0), data.replace(fixed_change=only), cfg).rays
  uv, _ = project(rays.origins + rays.directions, data.K_fixed, data.c2w_fixed)
  pix = np.floor(np.asarray(uv)).astype(int)
  assert np.all(pix[:, :8] == [5, 3])  # every change ray
  assert np.mean(np.all(pix[:, 8:16] == [5, 3], axis=-1)) < 0.5  # the other fixed rays: anywhere


def _temporal_separation_numpy(kp, window, sigma):
  """Minderer et al.'s separation loss, one run and pair at a time."""
  F, k, _ = kp.shape
  total, count = 0.0, 0
  for r in range(F // window):
    traj = kp[r * window : (r + 1) * window]
    c = traj - traj.mean(axis=0)
    for i in range(k):
      for j in range(k):
        if i != j:
          d2 = np.mean(np.sum((c[:, i] - c[:, j]) ** 2, axis=-1))
          total += np.exp(-d2 / (2 * sigma**2))
          count += 1
  return total / count


def test_temporal_separation_matches_numpy_and_ignores_where_keypoints_sit():
  rng = np.random.default_rng(0)
  kp = rng.normal(scale=0.03, size=(8, 5, 3)).astype(np.float32)
  got = float(losses.temporal_separation(jnp.asarray(kp), 4, 0.02))
  np.testing.assert_allclose(got, _temporal_separation_numpy(kp, 4, 0.02), rtol=1e-5)
  # Keypoints that move together (one trajectory, different fixed offsets) score 1, whatever
  # their distance; motions far apart score about 0.
  path = rng.normal(scale=0.05, size=(4, 1, 3))
  together = path + rng.uniform(-0.3, 0.3, size=(1, 3, 3))
  assert float(losses.temporal_separation(jnp.asarray(together), 4, 0.02)) == pytest.approx(1.0)
  apart = rng.normal(scale=0.5, size=(4, 3, 3))
  assert float(losses.temporal_separation(jnp.asarray(apart), 4, 0.02)) < 1e-3


def test_windows_draw_consecutive_frames_of_one_episode(tiny_dataset):
  from kpnerf_jax.data import store

  path, _ = tiny_dataset
  ds = store.load(path)
  cfg = small(window=4, frames_per_step=8, temporal_separation=0.1)
  data = train_lib.render_data(ds, "train", window=4)
  idx = ds.split("train")
  ep, st = np.asarray(ds["episode"][idx]), np.asarray(ds["step"][idx])
  starts = np.asarray(data.window_starts)
  assert (
    len(starts) > 0
    and np.all(ep[starts + 3] == ep[starts])
    and np.all(st[starts + 3] == st[starts] + 3)
  )
  batch = train_lib.sample_batch(jax.random.PRNGKey(0), data, cfg)
  # Each run of 4 images is 4 consecutive frames: their robot states are the recorded ones.
  hand = np.asarray(ds["hand_pos"][idx])
  for r in range(2):
    got = np.asarray(batch.robot[4 * r : 4 * r + 4])
    i = int(np.argmin(np.abs(hand[:, None] - got[0]).sum(-1).sum(-1)))
    np.testing.assert_allclose(got, hand[i : i + 4], atol=1e-6)
  with pytest.raises(KpnerfError, match="--window"):
    train_lib.render_data(ds, "train", window=10**4)


def test_temporal_and_multiview_losses_add_their_weight_times_their_value(tiny_dataset):
  """loss(w) = loss(0) + w * term on one batch, for the two keypoint losses of the binding levers."""
  from kpnerf_jax.data import store

  path, _ = tiny_dataset
  ds = store.load(path)
  # A tiny multi-view weight in both configs puts the moving images in the batch.
  base_cfg = small("kpnerf_robot", window=2, multiview_consistency=1e-9)
  data = train_lib.render_data(ds, "train", window=2)
  model, args = _one_batch(ds, base_cfg, data)
  names = ("temporal_separation", "multiview_consistency")
  cfgs = [
    small("kpnerf_robot", **{"window": 2, "multiview_consistency": 1e-9, n: 0.5}) for n in names
  ]
  (base, _), *terms = _losses(model, [base_cfg, *cfgs])(args, 0)
  for name, (loss, stats) in zip(names, terms):
    stat = f"train/{name}"
    assert float(stats[stat]) > 0
    np.testing.assert_allclose(float(loss - base), 0.5 * float(stats[stat]), rtol=1e-4, atol=1e-7)


def test_temporal_separation_counts_pairs_with_the_robots_points_not_among_them():
  """A robot model's known points join the loss: a learned keypoint that moves with the robot
  scores like a pair of learned ones that move together; the known points' own pairs (they move
  together by construction) do not count."""
  rng = np.random.default_rng(1)
  hand = rng.normal(scale=0.05, size=(4, 1, 3))
  known = hand + np.array([[[0, 0, 0], [0, 0, 0.09], [0, 0, 0.35]]])  # (4, 3, 3)
  free = rng.normal(scale=0.5, size=(4, 2, 3))  # learned keypoints moving on their own
  assert float(losses.temporal_separation(jnp.asarray(free), 4, 0.02, jnp.asarray(known))) < 1e-3
  on_hand = np.concatenate([free[:, :1], hand + 0.1], axis=1)  # the second learned one follows it
  got = float(losses.temporal_separation(jnp.asarray(on_hand), 4, 0.02, jnp.asarray(known)))
  # pairs with a learned keypoint: 2 learned x (1 other learned + 3 known) x 2 orders = 14; the one
  # on the hand matches the 3 known points both ways: 6 of 14
  assert got == pytest.approx(6 / 14, abs=1e-3)
  np.testing.assert_allclose(
    got, _temporal_separation_numpy_known(on_hand, known, 4, 0.02), rtol=1e-5
  )


def _temporal_separation_numpy_known(kp, known, window, sigma):
  pts = np.concatenate([kp, known], axis=1)
  k, n = kp.shape[1], pts.shape[1]
  total, count = 0.0, 0
  for r in range(pts.shape[0] // window):
    c = pts[r * window : (r + 1) * window]
    c = c - c.mean(axis=0)
    for i in range(n):
      for j in range(n):
        if i != j and (i < k or j < k):
          total += np.exp(-np.mean(np.sum((c[:, i] - c[:, j]) ** 2, -1)) / (2 * sigma**2))
          count += 1
  return total / count


def test_temporal_slowness_is_the_mean_squared_step_within_windows():
  rng = np.random.default_rng(2)
  kp = rng.normal(scale=0.02, size=(8, 3, 3)).astype(np.float32)
  runs = kp.reshape(2, 4, 3, 3)
  want = np.mean(np.sum((runs[:, 1:] - runs[:, :-1]) ** 2, -1))  # steps across runs do not count
  np.testing.assert_allclose(float(losses.temporal_slowness(jnp.asarray(kp), 4)), want, rtol=1e-5)
  still = np.broadcast_to(kp[:1], kp.shape)
  assert float(losses.temporal_slowness(jnp.asarray(still), 4)) == 0.0


@pytest.mark.slow
def test_proposal_sampler_trains_and_resumes(tiny_dataset, tmp_path):
  """train-render with the proposal sampler on the tiny dataset: the photometric error falls
  (as hierarchical sampling's does in test_tiny_training_lowers_the_loss), the interlevel loss
  is logged and finite, and a run stopped at step 20 and resumed repeats the uninterrupted one."""
  path, _ = tiny_dataset
  cfg = small(steps=100, **PROPOSAL)
  train_lib.train_render(cfg, path, tmp_path / "straight", progress=False)
  rows = ckpt.read_metrics(tmp_path / "straight")
  first, last = rows[0]["train/mse"], rows[-1]["train/mse"]
  assert last < 0.6 * first, (first, last)
  assert all(np.isfinite(r["train/interlevel"]) and r["train/interlevel"] >= 0 for r in rows)
  assert "train/mse_coarse" not in rows[0]  # no coarse composite: the proposal has no colour
  train_lib.train_render(cfg, path, tmp_path / "killed", progress=False, stop_after=20)
  train_lib.train_render(cfg, path, tmp_path / "killed", resume=True, progress=False)
  again = ckpt.read_metrics(tmp_path / "killed")
  assert [r["step"] for r in again] == [r["step"] for r in rows]
  np.testing.assert_allclose(
    [r["train/loss"] for r in again], [r["train/loss"] for r in rows], rtol=1e-6
  )


def test_proposal_gradients_never_scale_the_scene_update():
  """The proposal MLP has its own Adam and its own clipping: with huge proposal gradients the
  encoder's and the field's updates are exactly those of the same gradients without a proposal
  (one global clip would have shrunk them), and the proposal's update is Adam's, about lr."""
  import jax

  rng = np.random.default_rng(0)
  tree = lambda scale, *names: {
    "params": {
      n: {"kernel": jnp.asarray(scale * rng.normal(size=(3, 4)), jnp.float32)} for n in names
    }
  }
  params = tree(1.0, "encoder", "field", "proposal")
  grads = tree(0.3, "encoder", "field")
  grads["params"]["proposal"] = {"kernel": jnp.full((3, 4), 1e3, jnp.float32)}
  plain = {"params": {k: params["params"][k] for k in ("encoder", "field")}}
  tx, tx0 = train_lib.make_optimizer(small(**PROPOSAL)), train_lib.make_optimizer(small())
  grads0 = {"params": {k: grads["params"][k] for k in ("encoder", "field")}}
  state, state0 = tx.init(params), tx0.init(plain)
  for _ in range(3):
    u, state = tx.update(grads, state, params)
    u0, state0 = tx0.update(grads0, state0, plain)
  for k in ("encoder", "field"):
    np.testing.assert_array_equal(u["params"][k]["kernel"], u0["params"][k]["kernel"])
  step = np.abs(np.asarray(u["params"]["proposal"]["kernel"]))
  lr = float(optax_lr(small(**PROPOSAL), 3))
  np.testing.assert_allclose(step, lr, rtol=1e-3)
  assert jax.tree.structure(u) == jax.tree.structure(params)


def optax_lr(cfg, step):
  import optax

  return optax.warmup_cosine_decay_schedule(
    0.0, cfg.lr, max(cfg.warmup, 1), max(cfg.steps, cfg.warmup + 1), cfg.lr * cfg.final_lr_fraction
  )(step - 1)


def test_robot_plate_and_mask_match_numpy(tiny_dataset):
  """The plate is each pixel's median over the training frames where no robot geom covers it
  (over all of them where one always does); the mask is the robot geoms' pixels and the floor
  pixels darker than the plate by SHADOW_RATIO in every channel."""
  from kpnerf_jax.data.store import load

  ds = load(tiny_dataset[0], verify=False)
  names = ds.meta["geoms"]
  robot_ids = [i for i, n in enumerate(names) if n in ("finger", "hand", "arm")]
  idx = ds.split("train")
  rgb = np.asarray(ds["fixed_rgb"][idx]).astype(np.float64) / 255.0
  seg = np.asarray(ds["fixed_seg"][idx])
  robot = np.isin(seg, robot_ids)
  assert robot.any() and len(idx) <= 512  # every training frame goes into the plate
  want = np.empty(rgb.shape[1:])
  for y in range(rgb.shape[1]):
    for x in range(rgb.shape[2]):
      free = ~robot[:, y, x]
      want[y, x] = np.median(rgb[free, y, x] if free.any() else rgb[:, y, x], axis=0)
  plate = train_lib.robot_plate(ds, "train")
  np.testing.assert_allclose(plate, want, atol=1e-6)
  mask = train_lib.robot_pixels(ds, idx, plate=plate)
  shadow = (seg == names.index("table")) & np.all(rgb < train_lib.SHADOW_RATIO * plate, axis=-1)
  np.testing.assert_array_equal(mask, robot | shadow)
  blocks = np.isin(seg, [names.index("block_target"), names.index("block_other")])
  assert not (mask & blocks).any()
  np.testing.assert_array_equal(train_lib.robot_pixels(ds, idx), robot)


def _foreground_coverage_numpy(uv, images, robot, plate, threshold):
  """The foreground coverage loss pixel by pixel (train.render.foreground_coverage)."""
  F, H, W = images.shape[:3]
  total, count = 0.0, 0
  for f in range(F):
    for y in range(H):
      for x in range(W):
        if robot[f, y, x] or not (np.abs(images[f, y, x] - plate[y, x]) > threshold).any():
          continue
        d2 = ((uv[f] - np.array([x + 0.5, y + 0.5])) ** 2).sum(axis=-1) / W**2
        total, count = total + d2.min(), count + 1
  return total / max(count, 1)


def test_foreground_coverage_matches_numpy_and_is_zero_on_covered_blobs():
  rng = np.random.default_rng(2)
  F, H, W, k = 3, 12, 16, 4
  plate = rng.uniform(0.3, 0.6, size=(H, W, 3))
  images = np.repeat(plate[None], F, axis=0)
  images[:, 2:5, 3:7] += 0.3  # a block in every frame, a second one in frame 1
  images[1, 8:10, 10:13, 0] -= 0.25
  images += rng.uniform(-0.1, 0.1, size=images.shape)  # below the threshold
  robot = np.zeros((F, H, W), bool)
  robot[:, 2:4, 3:5] = True  # part of the block hidden by the robot
  robot[2, :, :] = True  # a frame that is all robot: no foreground
  uv = rng.uniform(0, 12, size=(F, k, 2))
  args = [jnp.asarray(a, jnp.float32) for a in (uv, images)] + [jnp.asarray(robot)]
  got = float(losses.foreground_coverage(*args, jnp.asarray(plate, jnp.float32), 0.15))
  want = _foreground_coverage_numpy(uv, images, robot, plate, 0.15)
  assert want > 0
  np.testing.assert_allclose(got, want, rtol=1e-5)
  # Without foreground the loss is 0, not a division by zero; gradients are finite.
  allrobot = jnp.ones((F, H, W), bool)
  plate_j = jnp.asarray(plate, jnp.float32)
  assert float(losses.foreground_coverage(*args[:2], allrobot, plate_j, 0.15)) == 0.0
  grad = jax.grad(lambda u: losses.foreground_coverage(u, args[1], args[2], plate_j, 0.15))(args[0])
  assert np.isfinite(np.asarray(grad)).all() and np.abs(np.asarray(grad)).sum() > 0
  # One pixel-sized foreground blob per keypoint, each keypoint on its blob's centre: 0.
  one = np.repeat(plate[None], 1, axis=0)
  one[0, 6, 9] += 0.4
  one[0, 1, 2] += 0.4
  on = np.array([[[9.5, 6.5], [2.5, 1.5], [0.0, 0.0]]])
  cover = losses.foreground_coverage(
    jnp.asarray(on, jnp.float32),
    jnp.asarray(one, jnp.float32),
    jnp.zeros((1, H, W), bool),
    plate_j,
    0.15,
  )
  assert float(cover) == 0.0


def _foreground_presence_numpy(uv, images, robot, plate, threshold):
  """The foreground presence loss keypoint by keypoint (train.render.foreground_presence)."""
  F, H, W = images.shape[:3]
  total, count = 0.0, 0
  for f in range(F):
    fg = [
      (x + 0.5, y + 0.5)
      for y in range(H)
      for x in range(W)
      if not robot[f, y, x] and (np.abs(images[f, y, x] - plate[y, x]) > threshold).any()
    ]
    if not fg:
      continue
    for j in range(uv.shape[1]):
      total += min(((uv[f, j] - np.array(c)) ** 2).sum() for c in fg) / W**2
      count += 1
  return total / max(count, 1)


def test_foreground_presence_matches_numpy_and_is_zero_with_every_keypoint_on_foreground():
  rng = np.random.default_rng(4)
  F, H, W, k = 3, 12, 16, 4
  plate = rng.uniform(0.3, 0.6, size=(H, W, 3))
  images = np.repeat(plate[None], F, axis=0) + rng.uniform(-0.1, 0.1, size=(F, H, W, 3))
  images[:2, 2:5, 3:7] += 0.3  # a block in frames 0 and 1, a second one in frame 1
  images[1, 8:10, 10:13, 0] -= 0.25
  robot = np.zeros((F, H, W), bool)
  robot[:, 2:4, 3:5] = True  # part of the block hidden by the robot
  uv = rng.uniform(0, 12, size=(F, k, 2))  # frame 2 holds no foreground: left out
  plate_j = jnp.asarray(plate, jnp.float32)
  args = [jnp.asarray(a, jnp.float32) for a in (uv, images)] + [jnp.asarray(robot), plate_j]
  got = float(losses.foreground_presence(*args, 0.15))
  want = _foreground_presence_numpy(uv, images, robot, plate, 0.15)
  assert want > 0
  np.testing.assert_allclose(got, want, rtol=1e-5)
  grad = jax.grad(lambda u: losses.foreground_presence(u, *args[1:], 0.15))(args[0])
  assert np.isfinite(np.asarray(grad)).all() and np.abs(np.asarray(grad[:2])).sum() > 0
  assert float(np.abs(np.asarray(grad[2])).sum()) == 0.0  # no foreground, no pull
  # Without foreground in any frame the loss is 0; every keypoint on a foreground pixel: 0.
  allrobot = jnp.ones((F, H, W), bool)
  assert float(losses.foreground_presence(*args[:2], allrobot, plate_j, 0.15)) == 0.0
  on = np.repeat(np.array([[[5.5, 3.5], [6.5, 4.5], [4.5, 4.5], [3.5, 4.5]]]), F, axis=0)
  on[1, 3] = [11.5, 8.5]  # on the second block
  present = losses.foreground_presence(jnp.asarray(on, jnp.float32), *args[1:], 0.15)
  assert float(present) == 0.0


def _mask_robot_losses(path, **term):
  """(model, loss arguments, base loss, (loss, stats) with `term`): one batch of a --mask-robot
  kpnerf_robot model and its losses without and with the term's weight, for the tests that a
  term adds its weight times its value."""
  from kpnerf_jax.data import store

  ds = store.load(path)
  base_cfg = small("kpnerf_robot", field_mask_robot=True)
  data = train_lib.render_data(ds, "train", mask_robot=True)
  model, args = _one_batch(ds, base_cfg, data)
  cfg = small("kpnerf_robot", field_mask_robot=True, **term)
  (base, _), with_term = _losses(model, [base_cfg, cfg])(args, 0)
  return model, args, base, with_term


@pytest.mark.parametrize("term", ["foreground_coverage", "foreground_presence"])
def test_foreground_term_adds_its_weight_times_its_value(tiny_dataset, term):
  """loss(w) = loss(0) + w * term on one batch of a --mask-robot model; refused without it."""
  _, _, base, (loss, stats) = _mask_robot_losses(tiny_dataset[0], **{term: 0.5})
  assert float(stats[f"train/{term}"]) > 0
  np.testing.assert_allclose(
    float(loss - base), 0.5 * float(stats[f"train/{term}"]), rtol=1e-4, atol=1e-7
  )
  flag = "--" + term.replace("_", "-")
  with pytest.raises(KpnerfError, match=f"{flag} finds the foreground .* pass --mask-robot too"):
    small("kpnerf_robot", **{term: 0.5})
  with pytest.raises(KpnerfError, match="--foreground-threshold must be in"):
    small("kpnerf_robot", field_mask_robot=True, foreground_threshold=1.5)


def _rest_slowness_numpy(uv, depth, images, robot, K, window, radius, threshold, reach=0):
  """train.render.rest_slowness step by step: pairs of consecutive frames of each run."""
  F, H, W = images.shape[:3]
  grown = robot.copy()
  for f, y, x in zip(*np.nonzero(robot)):  # each robot pixel's square of side 2 reach + 1
    grown[f, max(y - reach, 0) : y + reach + 1, max(x - reach, 0) : x + reach + 1] = True
  robot = grown
  ys, xs = np.mgrid[0:H, 0:W]
  pix = np.stack([xs + 0.5, ys + 0.5], axis=-1)
  total, count, pairs = 0.0, 0, 0
  for r in range(F // window):
    for t in range(r * window, (r + 1) * window - 1):
      changed = (np.abs(images[t + 1] - images[t]) > threshold).any(-1)
      changed &= ~robot[t] & ~robot[t + 1]
      for j in range(uv.shape[1]):
        pairs += 1
        near = [((pix - uv[s, j]) ** 2).sum(-1) < (radius * W) ** 2 for s in (t, t + 1)]
        if (changed & (near[0] | near[1])).any():
          continue
        zbar = 0.5 * (depth[t, j] + depth[t + 1, j])
        du = (uv[t + 1, j] - uv[t, j]) / np.array([K[0, 0], K[1, 1]])
        total += zbar**2 * (du**2).sum() + (depth[t + 1, j] - depth[t, j]) ** 2
        count += 1
  return total / max(count, 1), count / pairs


def test_rest_slowness_matches_numpy_and_counts_only_resting_keypoints():
  rng = np.random.default_rng(3)
  F, H, W, k, window = 6, 12, 16, 3, 3
  images = np.repeat(rng.uniform(0.3, 0.6, size=(1, H, W, 3)), F, axis=0)
  images += rng.uniform(-0.05, 0.05, size=images.shape)  # below the threshold
  images[1:3, 2:4, 2:4] += 0.3  # a blob appears at frame 1 and leaves at frame 3, near (3, 3)
  robot = np.zeros((F, H, W), bool)
  robot[4:, 8:, 10:] = True
  images[4:, 8:, 10:] = 0.0  # the robot's pixels change, and do not count
  uv = rng.uniform(0, 12, size=(F, k, 2))
  uv[:, 0] = [3.0, 3.0] + rng.normal(scale=0.5, size=(F, 2))  # keypoint 0 beside the blob
  images[5, 7, 10:] += 0.3  # the robot's rim (row 7) changes at frame 5, near keypoint 1
  uv[3:, 1] = [12.0, 6.5] + rng.normal(scale=0.3, size=(3, 2))
  depth = 0.7 + rng.normal(scale=0.01, size=(F, k))
  K = np.array([[20.0, 0, 8], [0, 22.0, 6], [0, 0, 1]])
  args = [jnp.asarray(a, jnp.float32) for a in (uv, depth, images)]
  args += [jnp.asarray(robot), jnp.asarray(K, jnp.float32)]
  got, share = losses.rest_slowness(*args, window, 0.15, 0.15)
  want, want_share = _rest_slowness_numpy(uv, depth, images, robot, K, window, 0.15, 0.15)
  assert 0 < want_share < 1  # keypoint 0 moves beside the blob on frames 0-3: not resting there
  np.testing.assert_allclose(float(got), want, rtol=1e-5)
  np.testing.assert_allclose(float(share), want_share, rtol=1e-6)
  # Grown by one pixel, the robot's mask covers its rim: keypoint 1 rests on frames 4-5 as well.
  got1, share1 = losses.rest_slowness(*args, window, 0.15, 0.15, reach=1)
  want1, want_share1 = _rest_slowness_numpy(uv, depth, images, robot, K, window, 0.15, 0.15, 1)
  assert want_share1 > want_share
  np.testing.assert_allclose(float(got1), want1, rtol=1e-5)
  np.testing.assert_allclose(float(share1), want_share1, rtol=1e-6)
  # Held depth scale: with depth the same in every frame, the loss has no gradient on depth (a
  # keypoint gains nothing by coming nearer the camera); the image positions get one.
  flat = jnp.full((F, k), 0.7)
  g_uv, g_z = jax.grad(
    lambda u, z: losses.rest_slowness(u, z, *args[2:], window, 0.15, 0.15)[0], (0, 1)
  )(args[0], flat)
  assert np.abs(np.asarray(g_z)).max() == 0.0
  assert np.isfinite(np.asarray(g_uv)).all() and np.abs(np.asarray(g_uv)).sum() > 0
  # Keypoints that do not move: 0; everything changing everywhere: no pair rests, 0 as well.
  still = jnp.broadcast_to(args[0][:1], args[0].shape)
  assert float(losses.rest_slowness(still, flat, *args[2:], window, 0.15, 0.15)[0]) == 0.0
  noisy = jnp.asarray(rng.uniform(0, 1, size=images.shape), jnp.float32)
  loss, share = losses.rest_slowness(args[0], args[1], noisy, args[3], args[4], window, 1.0, 0.01)
  assert float(loss) == 0.0 and float(share) == 0.0


def test_rest_slowness_adds_its_weight_times_its_value(tiny_dataset):
  """loss(w) = loss(0) + w * term on one batch of windows of a --mask-robot model; refused without
  the mask, without a window, and with a radius outside (0, 1]."""
  from kpnerf_jax.data import store

  ds = store.load(tiny_dataset[0])
  base_cfg = small("kpnerf_robot", field_mask_robot=True, window=2)
  data = train_lib.render_data(ds, "train", window=2, mask_robot=True)
  model, args = _one_batch(ds, base_cfg, data)
  cfg = small("kpnerf_robot", field_mask_robot=True, window=2, rest_slowness=1e3)
  late = small("kpnerf_robot", field_mask_robot=True, window=2, rest_slowness=1e3, rest_start=0.5)
  losses_at = _losses(model, [base_cfg, cfg, late])
  (base, _), (loss, stats), (before, _) = losses_at(args, late.steps // 2 - 1)
  after, _ = losses_at(args, late.steps // 2)[2]
  assert 0 < float(stats["train/rest_share"]) <= 1
  np.testing.assert_allclose(
    float(loss - base), 1e3 * float(stats["train/rest_slowness"]), rtol=1e-4, atol=1e-7
  )
  np.testing.assert_allclose(float(before), float(base), rtol=1e-6)
  np.testing.assert_allclose(float(after), float(loss), rtol=1e-6)
  with pytest.raises(KpnerfError, match="pass --mask-robot too"):
    small("kpnerf_robot", window=2, rest_slowness=1.0)
  with pytest.raises(KpnerfError, match="--rest-slowness needs --window"):
    small("kpnerf_robot", field_mask_robot=True, rest_slowness=1.0)
  with pytest.raises(KpnerfError, match="--rest-start must be a share"):
    small("kpnerf_robot", field_mask_robot=True, window=2, rest_slowness=1.0, rest_start=1.0)
  with pytest.raises(KpnerfError, match="--rest-radius must be in"):
    small("kpnerf_robot", field_mask_robot=True, window=2, rest_slowness=1.0, rest_radius=0.0)
  with pytest.raises(KpnerfError, match="--rest-reach must be"):
    small("kpnerf_robot", field_mask_robot=True, window=2, rest_slowness=1.0, rest_reach=-1)


def _surface_gap_numpy(depth, distance, opacity, directions, c2w, on_robot):
  total = weight = 0.0
  for f in range(depth.shape[0]):
    for j in range(depth.shape[1]):
      if on_robot[f, j]:
        continue
      z = distance[f, j] / max(opacity[f, j], 1e-6) * float(directions[f, j] @ -c2w[:3, 2])
      total += opacity[f, j] * (depth[f, j] - z) ** 2
      weight += opacity[f, j]
  return total / max(weight, 1e-6)


def test_keypoint_surface_gap_matches_numpy_and_moves_only_the_depth():
  """The gap between keypoint depths and the surface's viewing-axis depth on their rays, against a
  loop over (frame, keypoint); zero where the depth is the surface's; no gradient to the surface."""
  rng = np.random.default_rng(0)
  F, k = 3, 4
  c2w = np.eye(4)
  c2w[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
  d = rng.normal(size=(F, k, 3)) + 3 * -c2w[:3, 2]
  d /= np.linalg.norm(d, axis=-1, keepdims=True)
  opacity = rng.uniform(0.2, 1.0, (F, k))
  distance = rng.uniform(0.4, 1.0, (F, k)) * opacity
  depth = rng.uniform(0.5, 0.9, (F, k))
  on_robot = rng.uniform(size=(F, k)) < 0.3
  args = [jnp.asarray(a, jnp.float32) for a in (depth, distance, opacity, d, c2w)]
  got = losses.keypoint_surface_gap(*args, jnp.asarray(on_robot))
  np.testing.assert_allclose(
    float(got), _surface_gap_numpy(depth, distance, opacity, d, c2w, on_robot), rtol=1e-5
  )
  surface = distance / opacity * np.einsum("fkc,c->fk", d, -c2w[:3, 2])
  at = losses.keypoint_surface_gap(jnp.asarray(surface, jnp.float32), *args[1:])
  assert float(at) < 1e-10
  g_depth, g_dist = jax.grad(losses.keypoint_surface_gap, (0, 1))(*args)
  assert np.abs(np.asarray(g_depth)).sum() > 0 and np.abs(np.asarray(g_dist)).max() == 0.0


def test_keypoint_surface_adds_its_weight_times_its_value_and_trains_only_the_encoder(tiny_dataset):
  """loss(w) = loss(0) + w * gap on one batch of a --mask-robot model, with the field's own depth
  on the keypoints' rays; the term's gradient reaches the encoder, never the field."""
  model, args, base, (loss, stats) = _mask_robot_losses(tiny_dataset[0], keypoint_surface=10.0)
  cfg = small("kpnerf_robot", field_mask_robot=True, keypoint_surface=10.0)
  gap = float(stats["train/keypoint_surface"])
  assert gap > 0
  np.testing.assert_allclose(float(stats["train/surface_gap_cm"]), 100.0 * gap**0.5, rtol=1e-5)
  np.testing.assert_allclose(float(loss - base), 10.0 * gap, rtol=1e-4, atol=1e-8)
  params, batch, _, data = args

  def term(p):  # the term's own function, on the encoding of the batch with parameters p
    enc = losses.encode_frames(
      model,
      p,
      batch.images,
      batch.robot,
      data.K_fixed,
      data.c2w_fixed,
      batch.robot_mask,
      data.plate,
    )
    ctx = losses.LossContext(cfg, model, p, enc, batch, data, 0)
    return losses.TERMS["keypoint_surface"].fn(ctx)[0]

  grads = jax.jit(jax.grad(term))(params)["params"]  # one compile, not ~450 eager ones
  norms = {name: float(sum(jnp.sum(x**2) for x in jax.tree.leaves(g))) for name, g in grads.items()}
  encoder = [n for n in norms if "encoder" in n.lower()]
  assert encoder and sum(norms[n] for n in encoder) > 0, norms
  assert all(norms[n] < 1e-12 for n in norms if n not in encoder), norms
  with pytest.raises(KpnerfError, match="--keypoint-surface must be non-negative"):
    small("kpnerf_robot", keypoint_surface=-1.0)


# --------------------------------------------------------------------------- issue 49: speed settings


def _step_setup(cfg):
  """A model, optimiser, synthetic frames of side 16 and the step-0 state for `cfg` (one device)."""
  from jax.sharding import Mesh

  from kpnerf_jax.bench import _synthetic_render_data
  from kpnerf_jax.models.scene import SceneModel

  data = _synthetic_render_data(16, n=8)
  model, tx = SceneModel(cfg.field), train_lib.make_optimizer(cfg)
  mesh = Mesh(np.array(jax.devices()[:1]), ("data",))
  init = lambda: train_lib.initial_state(model, cfg, tx, 16, data.K_fixed, data.c2w_fixed)  # noqa: E731
  return model, tx, mesh, data, init


def assert_same_params(got, want, lr: float = 1e-3):
  """Parameters equal to float reordering: to 1e-5, except the encoder's heatmap bias, which
  the spatial softmax ignores (a constant per map), so that its gradient is rounding noise that
  Adam scales to steps of about the learning rate: within a step of the peak rate."""
  flat = jax.tree_util.tree_flatten_with_path(got)[0]
  for (path, a), b in zip(flat, jax.tree.leaves(want)):
    name = jax.tree_util.keystr(path)
    atol = lr if "['heat']['bias']" in name else 1e-7
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), 1e-5, atol, err_msg=name)


@pytest.mark.slow  # compiles train steps of its own (10-20 s on 2 cores)
@pytest.mark.parametrize("unroll", [False, True])
def test_steps_per_call_runs_the_same_steps_under_one_call(unroll):
  """`steps_per_call` N (make_train_step under lax.scan, rolled or unrolled): one call of N = 4
  steps gives the parameters, optimiser state and step count of 4 calls of one step (to float
  reordering), and each statistic of every step, stacked (4,) in step order."""
  cfg1 = small(steps=8)
  cfg4 = small(steps=8, steps_per_call=4, steps_unroll=unroll)
  model, tx, mesh, data, init = _step_setup(cfg1)
  one = train_lib.make_train_step(model, cfg1, tx, mesh)
  four = train_lib.make_train_step(model, cfg4, tx, mesh)
  state, losses_1 = init(), []
  for _ in range(4):
    state, stats = one(state, data)
    losses_1.append({k: float(v) for k, v in stats.items()})
  state4, stats4 = four(init(), data)
  assert int(state4.step) == int(state.step) == 4
  assert set(stats4) == set(losses_1[0]) and all(v.shape == (4,) for v in stats4.values())
  for k in stats4:  # (kp_spread_cm, a spread of near-equal keypoints, is all rounding by step 4)
    np.testing.assert_allclose(np.asarray(stats4[k]), [s[k] for s in losses_1], 1e-4, 1e-6, k)
  assert_same_params(state4.params, state.params)
  assert jax.tree.structure(state4.opt_state) == jax.tree.structure(state.opt_state)


@pytest.mark.slow  # compiles train steps of its own (10-20 s on 2 cores)
def test_remat_gives_the_same_train_step_and_parameter_tree():
  """`field_remat` trunk / trunk_dots: the scene model's parameter tree (names, shapes, initial
  values) of the default, so checkpoints load either way, and one train step's loss, statistics
  and updated parameters equal the default's to float rounding; an unknown name is refused."""
  base = small(steps=8)
  model, tx, mesh, data, init = _step_setup(base)
  ref_state, ref_stats = train_lib.make_train_step(model, base, tx, mesh)(init(), data)
  for remat in ("trunk", "trunk_dots"):
    cfg = small(steps=8, field_remat=remat)
    model_r, tx_r, _, _, init_r = _step_setup(cfg)
    s0, r0 = init(), init_r()
    assert jax.tree.structure(s0.params) == jax.tree.structure(r0.params)
    jax.tree.map(np.testing.assert_array_equal, s0.params, r0.params)
    state, stats = train_lib.make_train_step(model_r, cfg, tx_r, mesh)(r0, data)
    for k in ref_stats:
      np.testing.assert_allclose(float(stats[k]), float(ref_stats[k]), 1e-5, 1e-6, err_msg=k)
    assert_same_params(state.params, ref_state.params)
  with pytest.raises(KpnerfError, match="unknown remat 'everything'; choose one of none, trunk"):
    small(field_remat="everything")


@pytest.mark.parametrize("bad", [0, -2, 1.5, True])
def test_steps_per_call_must_be_a_positive_integer(bad):
  with pytest.raises(KpnerfError, match="steps_per_call must be a positive integer"):
    small(steps_per_call=bad)


@pytest.mark.slow  # compiles train steps of its own (10-20 s on 2 cores)
def test_steps_per_call_trains_logs_checkpoints_and_resumes_as_one_a_call(tiny_dataset, tmp_path):
  """train-render with steps_per_call 4: the metrics rows (steps, losses, the other statistics),
  checkpoints and final parameters of the run in calls of one step (to float reordering); a run
  stopped after 4 steps and resumed repeats it; settings whose rows or checkpoints would fall
  inside a call are refused in one line before anything runs (ckpt_every, a multiple of
  log_every, is then one of steps_per_call too)."""
  path, _ = tiny_dataset
  kw = dict(steps=8, log_every=4, ckpt_every=4)
  train_lib.train_render(small(**kw), path, tmp_path / "one", progress=False)
  cfg = small(**kw, steps_per_call=4)
  train_lib.train_render(cfg, path, tmp_path / "four", progress=False)
  train_lib.train_render(cfg, path, tmp_path / "resumed", progress=False, stop_after=4)
  train_lib.train_render(cfg, path, tmp_path / "resumed", resume=True, progress=False)
  a = ckpt.read_metrics(tmp_path / "one")
  for run in ("four", "resumed"):
    b = ckpt.read_metrics(tmp_path / run)
    assert [r["step"] for r in b] == [r["step"] for r in a] == [4, 8]
    for k in a[0]:
      if not k.startswith("perf/"):
        np.testing.assert_allclose([r[k] for r in b], [r[k] for r in a], 1e-4, 1e-6, err_msg=k)
    mgr = ckpt.manager(tmp_path / run)
    assert mgr.all_steps() == [4, 8]
    mgr.close()
    assert_same_params(
      train_lib.load_run(tmp_path / run)[2], train_lib.load_run(tmp_path / "one")[2]
    )
  for over, what in [
    (dict(log_every=2, ckpt_every=4), r"divide log_every \(2\)"),
    (dict(log_every=4, ckpt_every=4, steps=10), r"divide steps \(10\)"),
  ]:
    with pytest.raises(KpnerfError, match=rf"^steps_per_call 4 must {what}$"):
      train_lib.train_render(
        small(**{**kw, **over}, steps_per_call=4), path, tmp_path / "no", progress=False
      )
  with pytest.raises(KpnerfError, match=r"^steps_per_call 4 must divide stop_after \(2\)$"):
    train_lib.train_render(cfg, path, tmp_path / "no", progress=False, stop_after=2)
  assert not (tmp_path / "no").exists()
