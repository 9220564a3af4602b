"""Closed-loop image-goal MPC (Section III-C, eq. 9; control/mpc.py) and the eval-mpc verb: Wilson
intervals, trial keys, observations, the oracle against random actions on easy trials of both
tasks, the train-vae -> train-dyn -> eval-mpc CLI chain on the tiny dataset (batch == one by one,
same seed same result, bad input), oracle keypoints, costs, probes, protocols, the expert,
scripted goal images, chunks, SIGTERM and resume.

Compiles are shared: the learned-method tests all use one MPC program (3 trials x 2 steps, the
tiny CEM), so the persistent compilation cache serves every call after the first. A program's
lowered text depends on what the process traced before (private function numbering), so each
MPC program is lowered after `jax.clear_caches()` (`fresh`): the same program, the same cache key."""

import json
import os
import signal

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpnerf_jax import KpnerfError
from kpnerf_jax.cli import main
from kpnerf_jax.config import (
  RenderConfig,
  cost_name,
  env_config,
  from_dict,
  mpc_config,
  protocol_of,
  render_config,
)
from kpnerf_jax.control import mpc as mpc_lib
from kpnerf_jax.control.mpc import (
  Method,
  cost_weights,
  load_method,
  make_observe,
  representation_cost,
  robot_probe,
  run_trials,
  trial_keys,
  wilson_interval,
)
from kpnerf_jax.data.store import load
from kpnerf_jax.envs import make_env
from kpnerf_jax.train import checkpoint as ckpt
from kpnerf_jax.train import render as render_lib
from kpnerf_jax.train import vae as vae_lib

from _helpers import vae_quick

# Two thirds of its pytest process's time: its tests go to whichever xdist worker is free,
# grouped only by the module fixtures they share (conftest.pytest_collection_modifyitems).
XDIST_SPREAD = True

TIMING = ("compile_s", "run_s", "s_per_control_step")


def fresh():
  """Before lowering an MPC program: clear JAX's tracing caches, so its text (hence its persistent
  cache key) does not depend on what this process traced before."""
  jax.clear_caches()


# --------------------------------------------------------------------------- Wilson intervals


def wilson_roots(k, n, z=1.96):
  """The Wilson interval as the roots p of (p - k/n)^2 = z^2 p (1 - p) / n."""
  ph, c = k / n, z * z / n
  roots = np.sort(np.roots([1 + c, -(2 * ph + c), ph * ph]).real)
  return float(np.clip(roots[0], 0, 1)), float(np.clip(roots[1], 0, 1))


def test_wilson_interval():
  lo, hi = wilson_interval(50, 100)
  assert lo == pytest.approx(0.4038, abs=5e-4) and hi == pytest.approx(0.5962, abs=5e-4)
  assert (lo + hi) / 2 == pytest.approx(0.5)  # symmetric at p = 1/2
  # Published values: 8/10 -> (0.490, 0.943); 0/10 -> (0, 0.278); 10/10 -> (0.722, 1).
  np.testing.assert_allclose(wilson_interval(8, 10), (0.4902, 0.9433), atol=5e-4)
  assert wilson_interval(0, 10)[0] == 0.0
  assert wilson_interval(0, 10)[1] == pytest.approx(0.3842 / 1.3842, abs=1e-4)
  assert wilson_interval(10, 10)[1] == 1.0
  assert wilson_interval(10, 10)[0] == pytest.approx(1 - 0.3842 / 1.3842, abs=1e-4)
  assert wilson_interval(0, 0) == (0.0, 0.0)
  for k, n in ((1, 4), (3, 7), (17, 40), (99, 100), (1, 1)):
    np.testing.assert_allclose(wilson_interval(k, n), wilson_roots(k, n), atol=1e-9)
    lo, hi = wilson_interval(k, n)
    assert 0 <= lo < k / n <= hi <= 1 or (k == n and hi == 1.0)
  # A smaller z gives a narrower interval; more trials at the same rate too.
  assert np.diff(wilson_interval(5, 10, z=1.0)) < np.diff(wilson_interval(5, 10))
  assert np.diff(wilson_interval(50, 100)) < np.diff(wilson_interval(5, 10))
  assert all(type(x) is float for x in wilson_interval(3, 7))


def test_trial_keys_fold_in_the_trial_index():
  keys = trial_keys(3, 5)
  base = jax.random.PRNGKey(3)
  for i in range(5):
    np.testing.assert_array_equal(np.asarray(keys[i]), np.asarray(jax.random.fold_in(base, i)))
  np.testing.assert_array_equal(
    np.asarray(trial_keys(3, 2)), np.asarray(keys[:2])
  )  # more trials: a prefix
  assert not np.array_equal(np.asarray(trial_keys(4, 2)), np.asarray(keys[:2]))


# --------------------------------------------------------------------------- observations


@pytest.mark.slow
def test_observation_is_the_datasets_fixed_image(tiny_dataset):
  """The MPC's rendered observation of a recorded configuration is the dataset's fixed-camera
  frame: the encoder sees in closed loop what it was trained on. Exactly at episode starts (both
  from mjx.forward); elsewhere the recorded poses lag qpos by one physics substep (mjx.step
  computes positions before it integrates), so a few edge pixels may differ."""
  path, meta = tiny_dataset
  ds = load(path)
  env = make_env("block")
  size = int(meta["image_size"])
  observe = make_observe(env, size, from_dict(RenderConfig, meta["config"]["render"]))
  fn = jax.jit(
    jax.vmap(lambda q: observe(env.set_configuration(env.reset(jax.random.PRNGKey(0)), q)))
  )
  imgs = np.asarray(fn(jnp.asarray(ds["qpos"])))
  assert imgs.shape == (len(ds), size, size, 3) and imgs.dtype == np.float32
  assert imgs.min() >= 0 and imgs.max() <= 1
  u8 = np.round(imgs * 255).astype(int)
  np.testing.assert_allclose(imgs * 255, u8, atol=1e-3)  # quantised like the datasets
  start = ds["step"] == 0
  assert start.sum() == meta["counts"]["episodes"]
  np.testing.assert_array_equal(u8[start], ds["fixed_rgb"][start])
  assert np.mean(u8 != ds["fixed_rgb"]) < 0.05
  # ...while another frame of the dataset is clearly another picture.
  other = np.roll(np.arange(len(ds)), 6)
  assert np.mean(u8 != ds["fixed_rgb"][other]) > 0.1


# --------------------------------------------------------------------------- the oracle on easy trials

N_EASY = 4


ORACLE = mpc_config("tiny", steps=12, oracle_population=16, oracle_iterations=2, goal_image="home")


RANDOM_PUSH_END = mpc_config("tiny", steps=12, goal_image="push_end")


def easiness(env, key):
  """(distance of the hand from where it must be to act, initial error) of the trial of `key`,
  mirroring make_trial's key use: block, the pre-push point behind the target block; door, the
  reach point on the panel's front face (inf when the hand starts behind the panel)."""
  k_reset, k_goal, _ = jax.random.split(key, 3)
  s0 = env.reset(k_reset)
  goal = env.sample_goal(k_goal, s0)
  hand, err = s0.truth["hand_pos"], env.success(s0, goal)["error"]
  if env.name == "block":
    block = s0.truth["block_pos"][0]
    u = (goal - block) / jnp.linalg.norm(goal - block)
    pre = block - 0.05 * u
    return jnp.linalg.norm(hand[:2] - pre[:2]) + jnp.abs(hand[2] - 0.03), err
  normal = s0.data.xmat[env.door_body] @ jnp.array([0.0, -1.0, 0.0])  # out of the front face
  off = hand - env.reach_point(s0)
  return jnp.where(off @ normal > 0.0, jnp.linalg.norm(off), jnp.inf), err


@pytest.fixture(scope="module", params=["block", "door"])
def closed_loop(request):
  """Oracle and random on the same easiest N_EASY of 100 trials of a task (16 px, default renderer).
  Random runs with push-end goal images: it ignores its goal image, so its trials test
  goal_image='push_end' against the oracle's home-hand goals without a third compile."""
  env = make_env(request.param)
  keys = trial_keys(0, 100)
  d, e = (np.asarray(x) for x in jax.jit(jax.vmap(lambda k: easiness(env, k)))(keys))
  pick = np.argsort(d + e)[:N_EASY]
  assert np.all(np.isfinite(d[pick]))
  keys = keys[pick]
  out = {}
  for m, cfg in (("oracle", ORACLE), ("random", RANDOM_PUSH_END)):
    fresh()
    out[m] = run_trials(env, Method(m), cfg, 16, RenderConfig(), keys=keys)
  return env, keys, out


@pytest.mark.slow
def test_push_end_goal_images_move_only_the_hand(closed_loop):
  """goal_image='push_end' through the jitted, vmapped trial: each goal image shows the hand at
  env.push_end_hand of that trial's start and goal, the rest of the scene as with the hand at
  home, and the diagnostics measure the hand against that pose."""
  env, keys, out = closed_loop
  (res, _), (home, _) = out["random"], out["oracle"]

  def want(k):
    k_reset, k_goal, _ = jax.random.split(k, 3)
    s0 = env.reset(k_reset)
    return env.push_end_hand(s0, env.sample_goal(k_goal, s0))

  np.testing.assert_allclose(res["goal_hand"], np.asarray(jax.jit(jax.vmap(want))(keys)), atol=1e-6)
  np.testing.assert_allclose(
    home["goal_hand"], np.broadcast_to(env.cfg.home, home["goal_hand"].shape)
  )
  np.testing.assert_array_equal(res["goal"], home["goal"])
  np.testing.assert_array_equal(res["initial_error"], home["initial_error"])
  for i in range(len(keys)):
    assert not np.array_equal(res["goal_image"][i], home["goal_image"][i])  # the hand moved
  hand = res["traj"]["qpos"][:, :, env.hand_qadr]
  d = mpc_lib._diagnostics(env, res)["hand_to_goal_image_pose_m"]
  np.testing.assert_allclose(
    d[1:], np.linalg.norm(hand - res["goal_hand"][:, None], axis=-1).mean(0), rtol=1e-5
  )


@pytest.mark.slow
def test_oracle_beats_random_on_easy_trials(closed_loop):
  env, keys, out = closed_loop
  (orc, timing), (rnd, _) = out["oracle"], out["random"]
  unit = 0.03 if env.name == "block" else 0.05  # metres / radians
  for res in (orc, rnd):
    assert res["final"]["error"].shape == (N_EASY,)
    assert res["traj"]["action"].shape == (N_EASY, ORACLE.steps, 3)
    assert np.abs(res["traj"]["action"]).max() <= 1.0
    assert not res["initial_success"].any()  # goals are sampled beyond the success tolerance
    np.testing.assert_array_equal(res["initial_error"], orc["initial_error"])  # the same trials
    np.testing.assert_array_equal(res["traj"]["error"][:, -1], res["final"]["error"])
    np.testing.assert_array_equal(
      res["final"]["success"],
      res["final"]["error"]
      < (env.cfg.success_radius if env.name == "block" else env.cfg.door_tolerance),
    )
  n_orc, n_rnd = int(orc["final"]["success"].sum()), int(rnd["final"]["success"].sum())
  assert n_orc >= (2 if env.name == "block" else 3), orc["final"]["error"]
  assert n_rnd < n_orc
  assert orc["final"]["error"].mean() < rnd["final"]["error"].mean() - unit, (
    orc["final"]["error"],
    rnd["final"]["error"],
  )
  # The oracle closes most of its gap in most trials; its plans have finite costs.
  assert np.median(orc["initial_error"] - orc["final"]["error"]) > unit
  assert np.all(np.isfinite(orc["traj"]["plan_cost"]))
  assert timing["compile_s"] > 0 and timing["run_s"] > 0


# --------------------------------------------------------------------------- train-vae -> train-dyn -> eval-mpc

MPC_ARGS = ["--trials", "3", "--steps", "2"]  # the tiny CEM (32 x 2 iterations, horizon 4)


@pytest.fixture(scope="module")
def vae_dyn(vae_run, tiny_dataset, tmp_path_factory):
  path, _ = tiny_dataset
  out = tmp_path_factory.mktemp("vae_dyn") / "dyn"
  assert (
    main(
      [
        "train-dyn",
        "--run",
        str(vae_run),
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
    == 0
  )
  return out


def eval_mpc(*args):
  fresh()
  return main(["eval-mpc", *args])


@pytest.fixture(scope="module")
def vae_mpc(vae_run, vae_dyn, tiny_dataset, tmp_path_factory):
  """eval-mpc --method vae, 3 trials x 2 steps, seed 11, with the GIF: (JSON path, JSON, the raw
  batched outcomes of its run_trials call)."""
  path, _ = tiny_dataset
  out = tmp_path_factory.mktemp("mpc") / "vae.json"
  seen = []
  real = mpc_lib.run_trials
  with pytest.MonkeyPatch.context() as mp:
    mp.setattr(mpc_lib, "run_trials", lambda *a, **k: seen.append(real(*a, **k)) or seen[-1])
    assert (
      eval_mpc(
        "--method",
        "vae",
        "--run",
        str(vae_run),
        "--dyn",
        str(vae_dyn),
        "--data",
        str(path),
        *MPC_ARGS,
        "--seed",
        "11",
        "--out",
        str(out),
      )
      == 0
    )
  assert len(seen) == 1
  return out, json.loads(out.read_text()), seen[0][0]


def tiny_keypoint_config(model, **over):
  """A 10-step render config of a keypoint model, small enough to train in seconds."""
  return render_config(
    model,
    "tiny",
    **over,
    steps=10,
    frames_per_step=2,
    rays_per_frame=16,
    log_every=10,
    ckpt_every=10,
    warmup=5,
    field_width=16,
    field_depth=1,
    field_pos_freqs=2,
    field_kp_freqs=1,
    field_view_freqs=1,
    field_encoder_features=(8, 8),
    field_encoder_strides=(1, 2),
    field_n_samples=8,
  )


@pytest.fixture(scope="module")
def kp_run(tiny_dataset, tmp_path_factory):
  """A tiny kpnerf train-render run (for representation mismatches)."""
  path, _ = tiny_dataset
  run = tmp_path_factory.mktemp("kp") / "kp"
  cfg = tiny_keypoint_config("kpnerf")
  render_lib.train_render(cfg, path, run, progress=False)
  return run


@pytest.mark.slow
def test_kpnerf_robot_masked_train_dyn_and_eval_mpc(tiny_dataset, tmp_path):
  """A kpnerf_robot run that hides the robot from its encoder (--mask-robot) plans through
  eval-mpc --method kpnerf: z is the learned keypoints then the fingertip (3 known numbers that
  eq. (9) leaves out), the encoder reads each frame's segmentation (from the dataset in train-dyn
  and the probe, from the raycaster in the trials) and its run's plate, and pixels of the robot
  do not change z."""
  path, _ = tiny_dataset
  run, dyn, out = tmp_path / "robot", tmp_path / "dyn", tmp_path / "mpc.json"
  cfg = tiny_keypoint_config("kpnerf_robot", field_mask_robot=True)
  render_lib.train_render(cfg, path, run, progress=False)
  assert np.load(run / render_lib.PLATE).shape == (*cfg_size(path), 3)
  dyn_args = ["--steps", "10", "--horizon", "2", "--batch", "4", "--width", "16", "--quiet"]
  assert (
    main(["train-dyn", "--run", str(run), "--data", str(path), "--out", str(dyn), *dyn_args]) == 0
  )
  saved = json.loads((dyn / "config.json").read_text())
  k = cfg.field.num_keypoints
  assert saved["model"] == "kpnerf_robot" and saved["dim"] == 3 * k + 3
  # a robot-aware run's dynamics learn the keypoints read with memory (train-dyn --track auto)
  from kpnerf_jax.train.dynamics import ENCODING, load_encoding

  assert load_encoding(dyn / ENCODING)["meta"]["tracked"]["gate"] == "sure"
  ds = load(path, verify=False)
  method = load_method("kpnerf", str(run), str(dyn), ds)
  assert method.keypoints and method.robot_dims == 3 and method.dim == 3 * k + 3
  assert method.encoder.needs_seg
  i = int(np.argmax(render_lib.robot_pixels(ds, np.arange(len(ds["fixed_seg"]))).sum((1, 2))))
  image = jnp.asarray(ds["fixed_rgb"][i], jnp.float32) / 255.0
  seg = jnp.asarray(ds["fixed_seg"][i])
  hand = jnp.asarray(ds["hand_pos"][i], jnp.float32)
  z = np.asarray(method.encode(method.params, image, hand, seg))
  np.testing.assert_allclose(z[-3:], np.asarray(hand), atol=1e-6)  # the known state, as given
  robot = render_lib.robot_pixels(ds, np.array([i]))[0]
  assert robot.sum() > 0
  repainted = jnp.where(jnp.asarray(robot)[..., None], jnp.array([1.0, 0.0, 1.0]), image)
  np.testing.assert_allclose(
    np.asarray(method.encode(method.params, repainted, hand, seg)), z, atol=1e-6
  )  # the robot's pixels do not reach the keypoints
  with pytest.raises(KpnerfError, match="mask-robot"):
    method.encode(method.params, image, hand)
  w = mpc_lib.cost_weights(method, method.dim)
  assert w[-3:].sum() == 0 and w[:-3].sum() == 3 * k
  args = ["--method", "kpnerf", "--run", str(run), "--dyn", str(dyn), "--data", str(path)]
  extra = ["--cost-keypoints", "objects", "--reach-weight", "1", "--robot-r2", "0.9999"]
  extra += ["--track", "sure"]  # the read-out in the loop, the encoder reading the raycast's seg
  assert eval_mpc(*args, *MPC_ARGS, *extra, "--no-gif", "--out", str(out)) == 0
  res = json.loads(out.read_text())
  assert res["method"] == "kpnerf" and res["trials"] == 3
  assert res["protocol"]["track"] == "sure" and len(res["track_reference_spread"]) == k
  probe = res["robot_probe"]  # on the k learned keypoints; none of a 10-step run follows it
  assert len(probe["r2_to_hand"]) == k and probe["object_keypoints"] == list(range(k))


def cfg_size(path):
  """(S, S) of a dataset's images."""
  S = load(path, verify=False).meta["image_size"]
  return S, S


@pytest.mark.slow
def test_train_vae_train_dyn_eval_mpc(vae_run, vae_dyn, vae_mpc, tiny_dataset):
  path, meta = tiny_dataset
  saved = json.loads((vae_run / "config.json").read_text())
  assert (
    saved["kind"] == "train-vae"
    and saved["config"]["steps"] == 60
    and saved["config"]["latent"] == 18
  )
  assert [r["step"] for r in ckpt.read_metrics(vae_run)][-1] == 60
  dyn_saved = json.loads((vae_dyn / "config.json").read_text())
  assert dyn_saved["model"] == "vae" and dyn_saved["dim"] == 18
  out, res, raw = vae_mpc
  assert (
    res["task"] == "block" and res["method"] == "vae" and res["trials"] == 3 and res["steps"] == 2
  )
  assert res["run"] == str(vae_run) and res["dyn"] == str(vae_dyn)
  assert (
    res["config"]["trials"] == 3
    and res["config"]["seed"] == 11
    and res["config"]["cem"]["population"] == 32
  )
  # The summary is of the batch's outcomes.
  succ = res["per_trial"]["success"]
  np.testing.assert_allclose(res["per_trial"]["final_error"], raw["final"]["error"], rtol=1e-6)
  np.testing.assert_allclose(res["per_trial"]["initial_error"], raw["initial_error"], rtol=1e-6)
  assert succ == raw["final"]["success"].tolist() and len(succ) == 3
  assert len(res["error_per_step"]) == 2
  np.testing.assert_allclose(res["error_per_step"], raw["traj"]["error"].mean(0), rtol=1e-5)
  assert res["success_rate"] == pytest.approx(np.mean(succ))
  assert tuple(res["success_ci95"]) == pytest.approx(wilson_interval(sum(succ), 3))
  assert res["final_error_mean"] == pytest.approx(
    np.mean(res["per_trial"]["final_error"]), rel=1e-6
  )
  assert res["final_error_median"] == pytest.approx(
    np.median(res["per_trial"]["final_error"]), rel=1e-6
  )
  assert res["initial_error_mean"] == pytest.approx(
    np.mean(res["per_trial"]["initial_error"]), rel=1e-6
  )
  assert res["success_any_step_rate"] == pytest.approx(raw["traj"]["success"].any(axis=1).mean())
  assert res["initial_success_rate"] == 0.0
  assert min(res["per_trial"]["initial_error"]) >= 0.1  # block goals beyond the success radius
  # Two 2 cm steps cannot move a block more than a few cm.
  assert np.all(
    np.abs(np.subtract(res["per_trial"]["final_error"], res["per_trial"]["initial_error"])) < 0.06
  )
  assert "success_rate_strict" in res and res["error_unit"].startswith("m")
  assert all(res[k] > 0 for k in TIMING)
  # The representation is the VAE's 18-number mean latent, of the observation before each step.
  assert raw["traj"]["z"].shape == (3, 2, 18) and raw["z_goal"].shape == (3, 18)
  assert raw["goal_image"].shape == (3, 16, 16, 3)
  np.testing.assert_allclose(
    raw["traj"]["latent_error"],
    ((raw["traj"]["z"] - raw["z_goal"][:, None]) ** 2).sum(-1),
    rtol=1e-4,
  )
  ds = load(path, verify=False)
  enc = load_method("vae", str(vae_run), str(vae_dyn), ds)
  np.testing.assert_allclose(
    np.asarray(
      jax.vmap(lambda im: enc.encode(enc.params, im, None))(jnp.asarray(raw["goal_image"]))
    ),
    raw["z_goal"],
    rtol=1e-4,
    atol=1e-5,
  )
  assert (
    np.all(np.isfinite(raw["traj"]["plan_cost"])) and np.abs(raw["traj"]["action"]).max() <= 1.0
  )
  # Diagnostics, re-derived from the raw trajectory: the hand's path and its distance to the
  # goal image's pose, the representation cost relative to the first step.
  diag = res["diagnostics"]
  model = make_env("block").mj_model
  qadr = [model.joint(n).qposadr[0] for n in ("hand_x", "hand_y", "hand_z")]
  hand = np.concatenate([raw["qpos0"][:, None], raw["traj"]["qpos"]], 1)[..., qadr]
  np.testing.assert_allclose(
    diag["hand_path_m_mean"],
    np.linalg.norm(np.diff(hand, axis=1), axis=-1).sum(1).mean(),
    rtol=1e-5,
  )
  # The goal image is the last frame of the scripted push (the default), so its hand is where
  # that push left it, not at home.
  pose = raw["goal_hand"][:, None]
  assert (
    np.linalg.norm(raw["goal_hand"] - np.asarray(env_config("block").home), axis=-1).min() > 0.05
  )
  np.testing.assert_allclose(
    diag["hand_to_goal_image_pose_m"], np.linalg.norm(hand - pose, axis=-1).mean(0), rtol=1e-5
  )
  assert res["protocol"] == {
    "name": None,
    "paper": False,
    "planner": "cem",
    "goal_image": "scripted",
    "cost": "eq9-all-sum",
    "track": None,  # a VAE has no keypoints to read with memory
  }
  assert diag["goal_image_error_max"] < 0.05  # the scripted push brought the block to its goal
  lat = raw["traj"]["latent_error"]
  np.testing.assert_allclose(
    diag["representation_cost_relative"], (lat / lat[:, :1]).mean(0), rtol=1e-5
  )
  assert diag["representation_cost_relative"][0] == pytest.approx(1.0)
  gif = out.with_suffix(".gif")
  assert res["gif"] == str(gif) and gif.read_bytes()[:6] in (b"GIF89a", b"GIF87a")
  assert res["gif_trial"] == 0  # the default: trial 0
  import imageio.v2 as imageio

  frames = imageio.mimread(gif)
  assert len(frames) >= 3  # the start, 2 steps (and the goal)


@pytest.mark.slow
def test_batch_equals_trials_one_by_one(vae_run, vae_dyn, vae_mpc, tiny_dataset):
  """eval-mpc's 3 trials under one vmap give what run_trials gives for the same keys in another
  order (render -> VAE encoder -> CEM on the learned dynamics -> MJX, every step): a trial is a
  pure function of its key, and no trial sees another. Programs of another width (a trial alone)
  round differently, and 40 control steps through contacts (the default goal image's scripted
  push among them) can amplify that: one trial's plan cost came out 0.22 in the batch and 0.35
  alone. So widths are not compared."""
  path, meta = tiny_dataset
  _, _, batch = vae_mpc
  ds = load(path, verify=False)
  env = make_env("block")
  method = load_method("vae", str(vae_run), str(vae_dyn), ds)
  cfg = mpc_config("tiny", trials=3, steps=2, seed=11)
  rc = from_dict(RenderConfig, meta["config"]["render"])
  keys = trial_keys(11, 3)
  perm = np.array([2, 0, 1])
  fresh()
  other = run_trials(env, method, cfg, 16, rc, keys=keys[perm])[0]
  for j, i in enumerate(perm):
    for name, a, b in (
      ("final error", batch["final"]["error"][i], other["final"]["error"][j]),
      ("initial error", batch["initial_error"][i], other["initial_error"][j]),
      ("goal", batch["goal"][i], other["goal"][j]),
      ("actions", batch["traj"]["action"][i], other["traj"]["action"][j]),
      ("plan costs", batch["traj"]["plan_cost"][i], other["traj"]["plan_cost"][j]),
      ("errors", batch["traj"]["error"][i], other["traj"]["error"][j]),
      ("z", batch["traj"]["z"][i], other["traj"]["z"][j]),
      ("z_goal", batch["z_goal"][i], other["z_goal"][j]),
      ("qpos", batch["traj"]["qpos"][i], other["traj"]["qpos"][j]),
    ):
      np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5, err_msg=f"trial {i}: {name}")
    np.testing.assert_array_equal(batch["traj"]["success"][i], other["traj"]["success"][j])
    assert batch["final"]["success"][i] == other["final"]["success"][j]
  # The trials differ from each other, and CEM moved the hand.
  assert len(set(np.round(batch["initial_error"], 6))) == 3
  assert np.abs(batch["traj"]["action"]).max() > 0.05


@pytest.mark.slow
def test_eval_mpc_same_seed_same_result(vae_run, vae_dyn, vae_mpc, tiny_dataset, tmp_path):
  path, _ = tiny_dataset
  _, first, _ = vae_mpc
  base = [
    "--method",
    "vae",
    "--run",
    str(vae_run),
    "--dyn",
    str(vae_dyn),
    "--data",
    str(path),
    *MPC_ARGS,
    "--no-gif",
  ]
  assert eval_mpc(*base, "--seed", "11", "--out", str(tmp_path / "again.json")) == 0
  assert eval_mpc(*base, "--seed", "12", "--out", str(tmp_path / "other.json")) == 0
  assert not (tmp_path / "again.gif").exists() and not (tmp_path / "other.gif").exists()
  again, other = (json.loads((tmp_path / n).read_text()) for n in ("again.json", "other.json"))
  strip = lambda r: {
    k: v for k, v in r.items() if k not in TIMING + ("gif", "gif_trial", "provenance")
  }
  assert "gif" not in again and "gif" in first
  assert strip(again) == strip(first)
  assert other["config"]["seed"] == 12
  assert other["per_trial"]["initial_error"] != first["per_trial"]["initial_error"]
  assert other["per_trial"]["final_error"] != first["per_trial"]["final_error"]


@pytest.mark.slow
def test_eval_mpc_bad_input(vae_run, vae_dyn, kp_run, tiny_dataset, tmp_path, capsys):
  path, _ = tiny_dataset
  out = tmp_path / "bad.json"
  data = ["--data", str(path), "--out", str(out), *MPC_ARGS]
  cases = [
    (["--method", "bogus"], "unknown method 'bogus'"),
    (["--method", "kpnerf"], "method kpnerf needs --run and --dyn"),
    (["--method", "vae", "--run", str(vae_run)], "method vae needs --run and --dyn"),
    (["--method", "nerf", "--dyn", str(vae_dyn)], "method nerf needs --run and --dyn"),
    (["--method", "oracle", "--env", "door"], "--env door but"),
    (["--method", "random", "--env", "door"], "holds the block task"),
    (
      ["--method", "kpnerf", "--run", str(kp_run), "--dyn", str(vae_dyn)],
      "was trained on vae representations, not kpnerf",
    ),
    (["--method", "vae", "--run", str(kp_run), "--dyn", str(vae_dyn)], "is a kpnerf run"),
    (["--method", "kpnerf", "--run", str(vae_run), "--dyn", str(vae_dyn)], "is a vae run"),
    (["--method", "vae", "--run", str(vae_run), "--dyn", str(vae_run)], "is not a train-dyn run"),
    (["--method", "random", "--population", "0"], "--population must be positive"),
    (["--method", "random", "--cost", "mean"], "unknown CEM cost 'mean'"),
    (["--method", "random", "--goal-hand", "side"], "unknown --goal-image 'side'"),
    (["--method", "random", "--planner", "mppi"], "unknown --planner 'mppi'; choose cem, icem"),
    (["--method", "random", "--protocol", "gap"], "unknown --protocol 'gap'; choose paper or best"),
    (["--method", "random", "--cost-keypoints", "hand"], "unknown --cost-keypoints 'hand'"),
    (["--method", "random", "--reach-weight", "-1"], "--reach-weight must be non-negative"),
    (["--method", "random", "--keep-elites", "1.5"], "--keep-elites must be in [0, 1]"),
    (["--method", "random", "--population-decay", "0.5"], "--population-decay must be at least 1"),
    (["--method", "random", "--chunk", "0"], "--chunk must be positive"),
    (["--method", "random", "--gif-trial", "99"], "--gif-trial 99 is not one of the"),
    (["--method", "random", "--gif-trial", "best"], "--gif-trial is a trial index or success"),
    (["--method", "random", "--track", "memory"], "unknown --track 'memory'"),
    (["--method", "random", "--resume"], "does not exist; nothing to resume"),
    (
      ["--method", "random", "--cost-keypoints", "objects"],
      "--cost-keypoints objects acts on methods planning on eq. (9) with keypoints, not random",
    ),
    (
      ["--method", "oracle", "--reach-weight", "1"],
      "--reach-weight acts on methods planning on eq. (9) with keypoints, not oracle",
    ),
    (
      ["--method", "vae", "--run", str(vae_run), "--dyn", str(vae_dyn), "--reach-weight", "1"],
      "--reach-weight needs keypoints; method vae's z has none",
    ),
    (["--method", "random", "--trials", "0"], "--trials must be positive"),
    (["--method", "random", "--population", "2"], "must not exceed the population (2"),
    (["--method", "random", "--seed", "-1"], "--seed must be non-negative"),
    (
      ["--method", "random", "--oracle-bodies", "objects"],
      "--oracle-bodies acts on oracle_keypoints only",
    ),
  ]
  for args, message in cases:
    assert main(["eval-mpc", *data, *args]) == 2, args
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err and "Traceback" not in err, (args, err)
    assert err.startswith("kpnerf eval-mpc: error: "), err
    assert not out.exists() and not out.with_suffix(".gif").exists(), args
  assert (
    main(["eval-mpc", "--method", "random", "--data", str(tmp_path / "missing"), "--out", str(out)])
    == 2
  )
  err = capsys.readouterr().err.strip()
  assert (
    len(err.splitlines()) == 1
    and err.startswith("kpnerf eval-mpc: error: ")
    and "Traceback" not in err
  )
  assert not out.exists()
  with pytest.raises(KpnerfError, match="unknown --oracle-bodies 'hand'; choose all, objects"):
    mpc_config(
      "tiny", oracle_bodies="hand"
    )  # the CLI's choices stop it before; the library checks too


@pytest.fixture(scope="module")
def other_vae_runs(tiny_dataset, tmp_path_factory):
  """Two more VAE runs on the same data: latent 18 (another seed) and latent 8."""
  path, _ = tiny_dataset
  root = tmp_path_factory.mktemp("other_vae")
  for name, latent in (("same_dim", 18), ("latent8", 8)):
    vae_lib.train_vae(vae_quick(steps=10, latent=latent, seed=1), path, root / name, progress=False)
  return root / "same_dim", root / "latent8"


@pytest.mark.slow
def test_eval_mpc_refuses_a_dyn_of_another_latent_size(
  vae_dyn, other_vae_runs, tiny_dataset, tmp_path, capsys
):
  path, _ = tiny_dataset
  _, latent8 = other_vae_runs
  out = tmp_path / "dim.json"
  assert (
    main(
      [
        "eval-mpc",
        "--method",
        "vae",
        "--run",
        str(latent8),
        "--dyn",
        str(vae_dyn),
        "--data",
        str(path),
        "--trials",
        "1",
        "--steps",
        "1",
        "--no-gif",
        "--out",
        str(out),
      ]
    )
    == 2
  )
  err = capsys.readouterr().err.strip()
  assert (
    len(err.splitlines()) == 1
    and err.startswith("kpnerf eval-mpc: error: ")
    and "18" in err
    and "8" in err
  )
  assert not out.exists()


@pytest.mark.slow
def test_load_method_refuses_a_dyn_of_another_run(vae_dyn, other_vae_runs, tiny_dataset):
  path, _ = tiny_dataset
  same_dim, _ = other_vae_runs
  assert json.loads((vae_dyn / "config.json").read_text())["run"] != str(same_dim.resolve())
  with pytest.raises(KpnerfError, match="trained on"):
    load_method("vae", str(same_dim), str(vae_dyn), load(path, verify=False))


@pytest.mark.slow
def test_oracle_keypoints_plans_eq9_on_the_true_positions_of_the_tracked_geoms():
  """oracle_keypoints' z is the world positions of env.tracked at each observed state (against
  MuJoCo C kinematics of the same qpos); z_g is the goal image's state (the target block on the
  goal, the other block where it was, the hand moved rigidly to home), and the cost it records
  is eq. (9) between them."""
  from kpnerf_jax.eval.render_eval import geom_poses_from_qpos

  env = make_env("block")
  cfg = mpc_config(
    "tiny",
    trials=2,
    steps=2,
    oracle_population=4,
    oracle_iterations=1,
    cem_horizon=2,
    cem_elites=2,
    goal_image="home",
  )
  out, _ = run_trials(
    env, load_method("oracle_keypoints", None, None, None), cfg, 16, RenderConfig()
  )
  traj = out["traj"]
  observed = np.concatenate(
    [out["qpos0"][:, None], traj["qpos"][:, :-1]], axis=1
  )  # before each action
  xpos, _ = geom_poses_from_qpos(env, observed.reshape(-1, observed.shape[-1]))
  z = xpos[:, env.tracked_geoms].reshape(2, 2, 9)
  np.testing.assert_allclose(traj["z"], z, atol=1e-5)
  assert np.abs(np.diff(traj["z"], axis=1)).max() > 1e-4  # the hand moved: the states differ
  goal, z0 = out["z_goal"].reshape(2, 3, 3), z[:, 0].reshape(2, 3, 3)
  np.testing.assert_allclose(goal[:, 1, :2], out["goal"][:, :2], atol=1e-5)
  np.testing.assert_allclose(goal[:, 2], z0[:, 2], atol=1e-5)
  np.testing.assert_allclose(
    goal[:, 0] - z0[:, 0], np.asarray(env.cfg.home) - out["qpos0"][:, env.hand_qadr], atol=1e-5
  )
  np.testing.assert_allclose(
    traj["latent_error"], ((traj["z"] - out["z_goal"][:, None]) ** 2).sum(-1), rtol=1e-5
  )
  assert np.isfinite(traj["plan_cost"]).all() and (traj["plan_cost"] > 0).all()


@pytest.mark.slow
def test_oracle_keypoints_on_the_objects_alone_leave_the_hand_out():
  """oracle_bodies='objects': z and z_g are the door panel's and handle's positions only (the
  tracked geoms after the hand), against MuJoCo C kinematics; eq. (9) is taken between them."""
  from kpnerf_jax.eval.render_eval import geom_poses_from_qpos

  env = make_env("door")
  assert env.tracked[0] == "hand"
  cfg = mpc_config(
    "tiny",
    trials=2,
    steps=2,
    oracle_population=4,
    oracle_iterations=1,
    cem_horizon=2,
    cem_elites=2,
    oracle_bodies="objects",
  )
  out, _ = run_trials(
    env, load_method("oracle_keypoints", None, None, None), cfg, 16, RenderConfig()
  )
  traj = out["traj"]
  observed = np.concatenate([out["qpos0"][:, None], traj["qpos"][:, :-1]], axis=1)
  xpos, _ = geom_poses_from_qpos(env, observed.reshape(-1, observed.shape[-1]))
  np.testing.assert_allclose(traj["z"], xpos[:, env.tracked_geoms[1:]].reshape(2, 2, 6), atol=1e-5)
  assert out["z_goal"].shape == (2, 6)
  np.testing.assert_allclose(
    traj["latent_error"], ((traj["z"] - out["z_goal"][:, None]) ** 2).sum(-1), rtol=1e-5
  )
  assert np.isfinite(traj["plan_cost"]).all()


# --------------------------------------------------------------------------- costs


def test_cost_weights_and_representation_cost_by_hand():
  """eq. (9) leaves out the robot's own numbers and the dropped keypoints; the reach term is the
  squared distance from the fingertip to the nearest kept keypoint; sum or final over H."""
  m = Method("kpnerf", keypoints=True, robot_dims=3, object_keypoints=(1, 2))
  w = cost_weights(m, 3 * 3 + 3, objects_only=True)
  np.testing.assert_array_equal(w, [0, 0, 0, 1, 1, 1, 1, 1, 1, 0, 0, 0])
  np.testing.assert_array_equal(cost_weights(m, 12), [1] * 9 + [0] * 3)  # every keypoint
  np.testing.assert_array_equal(cost_weights(Method("vae"), 4), np.ones(4))
  rng = np.random.default_rng(0)
  z, zg, hand = rng.normal(size=(2, 12)), rng.normal(size=12), rng.normal(size=(2, 3))
  for how in ("sum", "final"):
    for reach_w in (0.0, 0.5):
      cfg = mpc_config("tiny", keypoints="objects", reach_weight=reach_w, cem_cost=how)
      got = float(
        representation_cost(m, cfg, 12)(jnp.asarray(z), jnp.asarray(hand), jnp.asarray(zg))
      )
      per = ((z - zg) ** 2 * w).sum(-1)
      kp = z[:, :9].reshape(2, 3, 3)[:, [1, 2]]
      per = per + reach_w * ((kp - hand[:, None]) ** 2).sum(-1).min(-1)
      want = per.sum() if how == "sum" else per[-1]
      assert got == pytest.approx(want, rel=1e-5), (how, reach_w)


def test_robot_probe():
  """R^2 of a keypoint that is the fingertip plus a small offset and noise is near 1, of one that
  moves on its own near 0, of a linear map of the fingertip 1, against a numpy least squares."""
  rng = np.random.default_rng(1)
  hand = rng.uniform(-0.2, 0.2, (300, 3))
  rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
  x = np.stack(
    [
      hand + 0.05 + 0.002 * rng.normal(size=hand.shape),
      rng.uniform(-0.2, 0.2, (300, 3)),
      hand @ rot,
    ],
    axis=1,
  )
  r2 = robot_probe(x, hand)
  assert r2[0] > 0.99 and abs(r2[1]) < 0.05 and r2[2] == pytest.approx(1.0, abs=1e-9)
  a = np.concatenate([x[:, 1], np.ones((300, 1))], 1)
  res = hand - a @ np.linalg.lstsq(a, hand, rcond=None)[0]
  assert r2[1] == pytest.approx(1 - (res**2).sum() / ((hand - hand.mean(0)) ** 2).sum(), rel=1e-9)


def test_probe_drops_the_hand_of_oracle_keypoints(tiny_dataset):
  """On the dataset's training frames, oracle_keypoints' hand keypoint follows the fingertip
  (R^2 = 1) and is dropped; the blocks are kept."""
  path, _ = tiny_dataset
  env = make_env("block")
  cfg = mpc_config("tiny", keypoints="objects")
  m, record = mpc_lib.probe_keypoints(
    env, load_method("oracle_keypoints", None, None, None), cfg, load(path, verify=False)
  )
  assert record["r2_to_hand"][0] > 0.999 and max(record["r2_to_hand"][1:]) < 0.9, record
  assert m.object_keypoints == (1, 2) == tuple(record["object_keypoints"])


# --------------------------------------------------------------------------- protocols


def test_named_protocols():
  paper = mpc_config("tiny", protocol="paper")
  assert (paper.planner, paper.goal_image, paper.keypoints, paper.reach_weight, paper.cem.cost) == (
    "cem",
    "home",
    "all",
    0.0,
    "sum",
  )
  assert protocol_of(paper) == "paper" and cost_name(paper) == "eq9-all-sum"
  assert protocol_of(mpc_config("tiny")) is None  # the default goal image is the scripted push's
  assert protocol_of(mpc_config("tiny", goal_image="home")) == "paper"
  other = mpc_config("tiny", protocol="paper", planner="icem", reach_weight=0.5)
  assert protocol_of(other) is None and cost_name(other) == "eq9-all+reach-sum"
  assert mpc_lib.protocol_record("kpnerf", paper)["paper"]
  assert not mpc_lib.protocol_record("oracle", paper)["paper"]
  assert mpc_lib.protocol_record("oracle", paper)["cost"] == "true"
  assert mpc_lib.protocol_record("expert", paper)["planner"] is None


# --------------------------------------------------------------------------- the expert, goals


def expert_trials(task, n, steps=40):
  env = make_env(task)
  cfg = mpc_config("tiny", trials=n, steps=steps, goal_image="home")
  fresh()
  return env, run_trials(env, Method("expert"), cfg, 16, RenderConfig())[0]


@pytest.mark.slow
@pytest.mark.parametrize("task", ["block", "door"])
def test_expert_solves_the_sampled_goals(task):
  """The scripted expert (the exploration policy's directed push, run to the goal) solves at
  least 15 of 16 sampled trials within 40 steps; it is the first method of the table."""
  env, out = expert_trials(task, 16)
  succ = np.asarray(out["final"]["success"])
  assert succ.sum() >= 15, out["final"]["error"]
  assert not np.asarray(out["initial_success"]).any()
  assert np.abs(out["traj"]["action"]).max() <= 1.0
  assert np.median(out["final"]["error"]) < (0.03 if task == "block" else 0.03)


@pytest.mark.slow
def test_scripted_goal_images_show_the_end_of_the_experts_push():
  """goal_image='scripted': the goal image is of the state the expert's push leaves (the block
  near its goal, the hand against it), not the sampled configuration."""
  env = make_env("block")
  cfg = mpc_config("tiny", trials=2, steps=1, goal_image="scripted", goal_push_steps=40)
  fresh()
  out, _ = run_trials(env, Method("random"), cfg, 16, RenderConfig())
  keys = trial_keys(0, 2)

  def want(k):
    k_reset, k_goal, _ = jax.random.split(k, 3)
    s0 = env.reset(k_reset)
    goal = env.sample_goal(k_goal, s0)
    return mpc_lib.scripted_push(env, s0, goal, 40).truth["hand_pos"]

  hands = np.asarray(jax.jit(jax.vmap(want))(keys))
  np.testing.assert_allclose(out["goal_hand"], hands, atol=1e-5)
  assert np.all(out["goal_image_error"] < 0.03)  # the block within 3 cm of its goal
  assert np.all(out["initial_error"] > 0.1)
  assert np.all(hands[:, 2] < 0.05)  # the hand ends low, at the push's height


@pytest.mark.slow
def test_a_robot_aware_method_plans_on_its_learned_keypoints():
  """The interface of the robot-aware KP-NeRF (issue 30), with an oracle-style stand-in: z =
  (true object positions, the fingertip hand_pos given to `encode`), the last 3 numbers marked
  `robot_dims`. The encoder is handed each observed state's hand_pos; eq. (9) (the recorded
  latent error) leaves the robot dims out; the reach term takes the fingertip from them."""
  env = make_env("block")

  def encode(params, image, hand):
    del image
    return jnp.concatenate([params["objects"], hand])

  def predict(params, z, actions):  # objects stay, the fingertip follows the commands
    hand = z[-3:] + jnp.cumsum(env.cfg.max_delta * jnp.clip(actions, -1, 1), axis=0)
    return jnp.concatenate([jnp.broadcast_to(z[:-3], (len(actions), len(z) - 3)), hand], -1)

  objects = jnp.array([0.0, 0.0, 0.2, 0.0, 0.0, 0.2])  # two "keypoints" above the table
  m = Method(
    "kpnerf",
    params={"objects": objects},
    encode=encode,
    predict=predict,
    dim=9,
    robot_dims=3,
    keypoints=True,
  )
  cfg = mpc_config("tiny", trials=2, steps=3, goal_image="home", reach_weight=1.0)
  fresh()
  out, _ = run_trials(env, m, cfg, 16, RenderConfig())
  traj = out["traj"]
  observed = np.concatenate([out["qpos0"][:, None], traj["qpos"][:, :-1]], axis=1)
  np.testing.assert_allclose(traj["z"][..., -3:], observed[..., env.hand_qadr], atol=1e-6)
  np.testing.assert_allclose(
    out["z_goal"][:, -3:], np.broadcast_to(env.cfg.home, (2, 3)), atol=1e-5
  )
  np.testing.assert_allclose(traj["latent_error"], 0.0, atol=1e-9)  # the objects never differ
  # With the object terms equal, the plan is the reach term alone: the hand heads for the
  # nearest object keypoint, and gets closer every step.
  dist = np.linalg.norm(traj["z"][..., -3:] - np.array([0.0, 0.0, 0.2]), axis=-1)
  assert np.all(np.diff(dist, axis=1) < 0), dist


# --------------------------------------------------------------------------- chunks, signals, resume


@pytest.mark.slow
def test_eval_mpc_stops_on_sigterm_and_resumes_to_the_same_json(tiny_dataset, tmp_path, capsys):
  """--chunk 1: a SIGTERM (a real one, to this process) while the second chunk runs ends eval-mpc
  after that chunk with a one-line message and status 143, the JSON marked interrupted with the
  two trials done; --resume runs the third, and its JSON is the uninterrupted run's (timing and
  provenance aside). A chunked run gives the trials an unchunked one gives."""
  path, _ = tiny_dataset
  args = ["eval-mpc", "--method", "random", "--data", str(path), "--trials", "3", "--steps", "2"]
  args += ["--goal-image", "home", "--no-gif", "--chunk", "1"]
  fresh()
  assert main([*args, "--out", str(tmp_path / "straight.json")]) == 0
  capsys.readouterr()
  real = mpc_lib.trial_chunks

  def signalled(start, n, chunk):
    for i, c in enumerate(real(start, n, chunk)):
      if i == 1:
        os.kill(os.getpid(), signal.SIGTERM)  # handled while chunk 1 is in flight
      yield c

  out = tmp_path / "cut.json"
  handler = signal.getsignal(signal.SIGTERM)
  with pytest.MonkeyPatch.context() as mp:
    mp.setattr(mpc_lib, "trial_chunks", signalled)
    fresh()
    assert main([*args, "--out", str(out)]) == 128 + signal.SIGTERM
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and "stopped by SIGTERM after 2 of 3 trials" in err, err
  assert "--resume" in err and "Traceback" not in err
  part = json.loads(out.read_text())
  assert part["interrupted"] and part["trials_done"] == 2 and part["trials"] == 2
  assert (tmp_path / "cut.json.partial.npz").exists()
  assert signal.getsignal(signal.SIGTERM) is handler  # the previous handler is back
  fresh()
  assert main([*args, "--out", str(out), "--resume"]) == 0
  assert not (tmp_path / "cut.json.partial.npz").exists()
  strip = lambda r: {
    k: v for k, v in r.items() if k not in TIMING + ("chunks", "gif", "gif_trial", "provenance")
  }
  straight = json.loads((tmp_path / "straight.json").read_text())
  resumed = json.loads(out.read_text())
  assert strip(resumed) == strip(straight)
  assert straight["trials"] == 3 and straight["chunks"] == resumed["chunks"] == 3
  # A finished run is not resumed again.
  assert main([*args, "--out", str(out), "--resume"]) == 2
  assert "holds a finished run" in capsys.readouterr().err

  # A signal while the last chunk runs: every trial is done and written, and the run still ends
  # with the signal's status (a stop request is never swallowed).
  def last(start, n, chunk):
    for i, c in enumerate(real(start, n, chunk)):
      if i == 2:
        os.kill(os.getpid(), signal.SIGTERM)
      yield c

  late = tmp_path / "late.json"
  with pytest.MonkeyPatch.context() as mp:
    mp.setattr(mpc_lib, "trial_chunks", last)
    fresh()
    assert main([*args, "--out", str(late)]) == 128 + signal.SIGTERM
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and "stopped by SIGTERM after all 3 trials" in err, err
  assert strip(json.loads(late.read_text())) == strip(straight)
  assert signal.getsignal(signal.SIGTERM) is handler
  # One chunk of all three trials: the same outcomes.
  fresh()
  assert main([*args[:-2], "--out", str(tmp_path / "whole.json")]) == 0
  whole = json.loads((tmp_path / "whole.json").read_text())
  np.testing.assert_allclose(
    whole["per_trial"]["final_error"], straight["per_trial"]["final_error"], rtol=1e-5
  )
  np.testing.assert_allclose(
    whole["per_trial"]["initial_error"], straight["per_trial"]["initial_error"], rtol=1e-6
  )


def test_trial_chunks_pad_to_one_shape_from_any_start():
  got = [(f, c, i.tolist()) for f, c, i in mpc_lib.trial_chunks(2, 7, 3)]
  assert got == [(2, 3, [2, 3, 4]), (5, 2, [5, 6, 6])]
  assert [c for _, c, _ in mpc_lib.trial_chunks(0, 4, 4)] == [4]
  assert list(mpc_lib.trial_chunks(4, 4, 2)) == []
