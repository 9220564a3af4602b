"""The read-out with memory inside the closed loop (control/readout.py, MPCConfig.track): the
keypoints the planner sees are what `kpnerf encode --track sure` computes on the same frames, re-derived
in numpy by the dataset tracker itself (`metrics.track_changed` with `metrics.unsure_where`)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpnerf_jax import make_env
from kpnerf_jax.cli import main
from kpnerf_jax.config import from_dict, mpc_config, RenderConfig
from kpnerf_jax.control import mpc as mpc_lib
from kpnerf_jax.control import readout
from kpnerf_jax.data.store import load
from kpnerf_jax.envs.camera import project
from kpnerf_jax.eval import metrics
from kpnerf_jax.eval.render_eval import SURE, TRACK
from kpnerf_jax.train.render import geom_ids
from kpnerf_jax.config import ROBOT_GEOMS

STEPS = 10


def test_near_change_is_dilate_then_pixel_of():
  rng = np.random.default_rng(0)
  changed = rng.random((9, 11)) > 0.93
  uv = rng.uniform(-1.0, 12.0, (40, 2))  # some outside the image: clipped to the border
  for radius in (0, 1, 2):
    u, v = metrics.pixel_of(uv, 9, 11)
    want = metrics.dilate(changed, radius)[v, u]
    got = np.asarray(readout.near_change(jnp.asarray(changed), jnp.asarray(uv), radius))
    np.testing.assert_array_equal(got, want)


def test_covered_is_metrics_covered_where():
  rng = np.random.default_rng(1)
  robot = rng.random((9, 11)) > 0.7
  uv = rng.uniform(-1.0, 12.0, (40, 2))
  want = metrics.covered_where(uv[None], robot[None])[0]
  np.testing.assert_array_equal(
    np.asarray(readout.covered(jnp.asarray(robot), jnp.asarray(uv))), want
  )
  assert want.any() and not want.all()


@pytest.fixture(scope="module")
def loop(trained, tiny_dataset, tmp_path_factory):
  """A tiny kpnerf run and its train-dyn run through eval-mpc's loader, with a sure-gate reference
  a third of the run's own (the gate then holds a keypoint whose spread exceeds its median, so it
  acts in a run this short), and the frames, per-frame z, spreads and read-out of a scripted push
  driven through the controller's tracker, the scene jumping to another start half way (so that
  the image changes near some keypoints)."""
  path, _ = tiny_dataset
  dyn = tmp_path_factory.mktemp("readout") / "dyn"
  args = ["--steps", "10", "--horizon", "2", "--batch", "4", "--width", "16", "--quiet"]
  assert (
    main(["train-dyn", "--run", str(trained), "--data", str(path), "--out", str(dyn), *args]) == 0
  )
  ds = load(path, verify=False)
  env = make_env("block")
  method = mpc_lib.load_method("kpnerf", str(trained), str(dyn), ds)
  ref = mpc_lib.sure_reference(method, path)
  method = dataclasses.replace(method, spread_ref=ref / SURE)
  cfg = mpc_config("tiny", track="sure")
  size = int(ds.meta["image_size"])
  observe = mpc_lib.make_observe(env, size, from_dict(RenderConfig, ds.meta["config"]["render"]))
  ctl = mpc_lib.METHODS["kpnerf"].controller(env, method, cfg, observe)
  cover = mpc_lib.METHODS["kpnerf"].controller(
    env, method, mpc_config("tiny", track="cover"), observe
  )
  k = (method.dim - method.robot_dims) // 3

  @jax.jit
  def drive(params, key):
    state = env.reset(key)
    goal = env.sample_goal(jax.random.fold_in(key, 1), state)

    other = env.reset(jax.random.fold_in(key, 2))  # half way, the scene jumps to another start

    def body(carry, t):
      state, memory, memory_c = carry
      z, memory, took, z_frame = ctl.track(params, state, memory)
      z_c, memory_c, took_c, _ = cover.track(params, state, memory_c)  # --track cover's read-out
      image, seg = observe(state, seg=True)
      spread = method.read(params, image, state.truth["hand_pos"], seg)[1]
      nxt = env.step(state, mpc_lib.expert_action(env, state, goal))
      nxt = jax.tree.map(lambda a, b: jnp.where(t == STEPS // 2 - 1, a, b), other, nxt)
      return (nxt, memory, memory_c), ((z, took, z_frame, image, seg, spread), (z_c, took_c))

    memory = readout.track_init(k, size)
    return jax.lax.scan(body, (state, memory, memory), jnp.arange(STEPS))[1]

  out, cover_out = jax.tree.map(np.asarray, drive(method.params, jax.random.PRNGKey(3)))
  return dict(method=method, ds=ds, env=env, k=k, out=out, cover=cover_out, ref=ref)


def numpy_track(method, geoms, k, z_frame, images, segs, spreads, gate="sure"):
  """`encode --track sure`'s (or cover's) read-out of these frames (one episode), in numpy."""
  kp = z_frame[:, : 3 * k].reshape(len(z_frame), k, 3)
  K, c2w = (np.asarray(a, np.float64) for a in method.camera)
  uv = project(kp.astype(np.float64), K, c2w, xp=np)[0]
  robot = np.isin(segs, geom_ids(geoms, ROBOT_GEOMS))
  hold = metrics.unsure_where(spreads, method.spread_ref, SURE)
  if gate == "cover":
    hold = hold | metrics.covered_where(uv, robot)
  episode = np.zeros(len(kp), int)
  return metrics.track_changed(kp, uv, images, robot, episode, *TRACK, hold=hold)


@pytest.mark.slow
def test_the_loop_reads_keypoints_as_encode_track_sure(loop):
  """Frame by frame in the jitted loop, against the dataset tracker on the recorded frames: the
  same keypoints and the same steps taken; held keypoints keep their last value, and the robot's
  state at z's end (none for kpnerf) is the frame's own."""
  method, k, o = loop["method"], loop["k"], loop["out"]
  z, took, z_frame, images, segs, spreads = o
  geoms = list(loop["ds"].meta["geoms"])
  images8 = np.round(images * 255.0).astype(np.uint8)  # the observation is quantised like the data
  np.testing.assert_allclose(images8.astype(np.float32) / 255.0, images, atol=1e-6)
  want, want_took = numpy_track(method, geoms, k, z_frame, images8, segs, spreads)
  np.testing.assert_array_equal(took, want_took)
  np.testing.assert_allclose(z[:, : 3 * k].reshape(STEPS, k, 3), want, atol=1e-6)
  np.testing.assert_array_equal(z[:, 3 * k :], z_frame[:, 3 * k :])
  # The jump changed the image near some keypoints and the gate held some: both paths ran.
  assert took[0].all() and 0 < took[1:].mean() < 1, took
  assert metrics.unsure_where(spreads, method.spread_ref, SURE)[1:].any()


@pytest.mark.slow
def test_the_loop_reads_keypoints_as_encode_track_cover(loop):
  """--track cover in the loop: the same frames through the numpy tracker with the sure gate and
  the cover gate (held where the robot covers a keypoint's own pixel)."""
  method, k = loop["method"], loop["k"]
  _, _, z_frame, images, segs, spreads = loop["out"]
  z_c, took_c = loop["cover"]
  geoms = list(loop["ds"].meta["geoms"])
  images8 = np.round(images * 255.0).astype(np.uint8)
  want, want_took = numpy_track(method, geoms, k, z_frame, images8, segs, spreads, gate="cover")
  np.testing.assert_array_equal(took_c, want_took)
  np.testing.assert_allclose(z_c[:, : 3 * k].reshape(STEPS, k, 3), want, atol=1e-6)


@pytest.mark.slow
def test_an_episode_plans_on_the_read_out_and_reads_its_goal_after_the_first_frame(loop):
  """make_episode with --track sure: the trajectory's z is the read-out of its frames (the frame's
  own where a keypoint took it, the step before's elsewhere; every keypoint at the first step), and
  z_goal is the tracker's read of the goal image after the trial's first frame."""
  method, env, ds, k = loop["method"], loop["env"], loop["ds"], loop["k"]
  cfg = mpc_config("tiny", protocol="best", steps=3, cem_population=8, cem_iterations=1)
  cfg = dataclasses.replace(cfg, keypoints="all", reach_weight=0.0)  # no robot probe needed
  size = int(ds.meta["image_size"])
  observe = mpc_lib.make_observe(env, size, from_dict(RenderConfig, ds.meta["config"]["render"]))
  setup = mpc_lib.make_setup(env, cfg, observe)
  episode = mpc_lib.make_episode(env, method, cfg, observe)
  key = jax.random.PRNGKey(7)
  scene = jax.jit(setup)(key)
  out = jax.tree.map(np.asarray, jax.jit(episode)(method.params, key, scene))
  z, zf, took = out["traj"]["z"], out["traj"]["z_frame"], out["traj"]["took"]
  kp, kpf = z[:, : 3 * k].reshape(-1, k, 3), zf[:, : 3 * k].reshape(-1, k, 3)
  np.testing.assert_array_equal(took[0], True)
  np.testing.assert_allclose(kp[0], kpf[0], atol=1e-6)
  for t in range(1, len(kp)):
    np.testing.assert_allclose(kp[t], np.where(took[t][:, None], kpf[t], kp[t - 1]), atol=1e-6)
  # The goal: two frames (the start, the goal image) through the numpy tracker.
  frames = [observe(scene.state0, seg=True), observe(scene.goal_state, seg=True)]
  images = np.stack([np.asarray(f[0]) for f in frames])
  segs = np.stack([np.asarray(f[1]) for f in frames])
  hands = [scene.state0.truth["hand_pos"], scene.goal_state.truth["hand_pos"]]
  reads = [
    method.read(method.params, jnp.asarray(im), h, s) for im, h, s in zip(images, hands, segs)
  ]
  z2 = np.stack([np.asarray(r[0]) for r in reads])
  spreads = np.stack([np.asarray(r[1]) for r in reads])
  images8 = np.round(images * 255.0).astype(np.uint8)
  want, _ = numpy_track(method, list(ds.meta["geoms"]), k, z2, images8, segs, spreads)
  np.testing.assert_allclose(out["z_goal"][: 3 * k].reshape(k, 3), want[1], atol=1e-5)
  assert mpc_lib.protocol_record("kpnerf", cfg)["track"] == "sure"
