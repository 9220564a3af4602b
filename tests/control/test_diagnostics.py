"""The two diagnostic methods of eval-mpc that say where a learned method's gap is lost (issue 47):
`oracle_keypoints_dyn` (perfect keypoints, dynamics learned on them by `train-dyn --truth`) and
`kpnerf_sim` (learned keypoints read from the frames MJX renders along each plan). The truth
encoding is checked against MuJoCo C kinematics of the same joint positions, the simulator
method's plan cost against the frames rendered and encoded one by one."""

import json

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from kpnerf_jax import KpnerfError
from kpnerf_jax.cli import main
from kpnerf_jax.config import RenderConfig, dyn_config, mpc_config
from kpnerf_jax.control import mpc as mpc_lib
from kpnerf_jax.control.mpc import Method, load_method, make_observe, run_trials
from kpnerf_jax.data.store import load
from kpnerf_jax.envs import make_env
from kpnerf_jax.train import dynamics as dyn_lib


def mujoco_positions(env, qpos: np.ndarray, names) -> np.ndarray:
  """(N, len(names), 3) world positions of geoms `names` at each qpos, by MuJoCo C."""
  m = env.mj_model
  d = mujoco.MjData(m)
  ids = [m.geom(n).id for n in names]
  out = np.empty((len(qpos), len(ids), 3))
  for i, q in enumerate(qpos):
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    out[i] = d.geom_xpos[ids]
  return out


def test_truth_encoding_is_the_objects_true_positions_then_the_fingertip(tiny_dataset):
  path, _ = tiny_dataset
  enc = dyn_lib.truth_encoding(path)
  ds = load(path, verify=False)
  env = make_env("block")
  assert enc["meta"]["model"] == dyn_lib.TRUTH and enc["meta"]["run"] is None
  assert enc["meta"]["bodies"] == ["block_target", "block_other"]
  assert enc["meta"]["dim"] == 9 and enc["meta"]["robot_dims"] == 3
  want = mujoco_positions(env, np.asarray(ds["qpos"], np.float64), enc["meta"]["bodies"])
  np.testing.assert_allclose(enc["z"][:, :6], want.reshape(len(want), 6), atol=1e-5)
  np.testing.assert_allclose(enc["z"][:, 6:], ds["hand_pos"], atol=1e-6)
  for k in ("action", "episode", "step", "moved"):
    np.testing.assert_array_equal(enc[k], ds[k])
  # episodes="moved" keeps the training windows of the episodes in which an object moved (here:
  # marked so in the first training episode alone; the tiny data's pushes may miss the blocks)
  all_starts = dyn_lib.window_starts(enc, "train", 2)
  first = enc["episode"][all_starts[0]]
  enc["moved"] = (enc["episode"] == first) & (enc["step"] == 3)
  np.testing.assert_array_equal(dyn_lib.moved_episodes(enc), [first])
  starts = np.asarray(
    dyn_lib._dyn_data(enc, dyn_config("tiny", horizon=2, episodes="moved")).train_starts
  )
  np.testing.assert_array_equal(starts, all_starts[enc["episode"][all_starts] == first])
  enc["moved"][:] = False
  with pytest.raises(KpnerfError, match="where an object moved"):
    dyn_lib._dyn_data(enc, dyn_config("tiny", horizon=2, episodes="moved"))


def test_train_dyn_truth_refuses_a_run_and_needs_data(tiny_dataset, tmp_path, capsys):
  path, _ = tiny_dataset
  out = tmp_path / "dyn"
  assert (
    main(["train-dyn", "--truth", "--run", str(tmp_path), "--data", str(path), "--out", str(out)])
    == 2
  )
  assert "--truth" in capsys.readouterr().err
  assert main(["train-dyn", "--truth", "--out", str(out)]) == 2
  assert "--truth needs --data" in capsys.readouterr().err
  with pytest.raises(SystemExit):  # argparse's own one-line error for a choice not offered
    main(["train-dyn", "--truth", "--data", str(path), "--out", str(out), "--episodes", "some"])
  assert "invalid choice" in capsys.readouterr().err
  assert not out.exists()


@pytest.mark.slow
def test_oracle_keypoints_dyn_plans_on_the_true_positions_with_learned_dynamics(
  tiny_dataset, tmp_path
):
  """train-dyn --truth, then eval-mpc's oracle_keypoints_dyn: z at each observed state is the
  blocks' true positions (MuJoCo C) and the fingertip; eq. (9) leaves the fingertip out; it refuses
  a --run and a dynamics model of another representation."""
  path, _ = tiny_dataset
  dyn = tmp_path / "dyn"
  args = ["--steps", "10", "--horizon", "2", "--batch", "4", "--width", "16", "--quiet"]
  assert main(["train-dyn", "--truth", "--data", str(path), "--out", str(dyn), *args]) == 0
  saved = json.loads((dyn / "config.json").read_text())
  assert saved["model"] == "truth" and saved["dim"] == 9 and saved["run"] is None
  # its drift in metres per step, beside holding the first frame's keypoints (by hand here)
  err = dyn_lib.rollout_error(dyn, split="train", horizon=2)
  enc = dyn_lib.load_encoding(dyn / dyn_lib.ENCODING)
  starts = dyn_lib.window_starts(enc, "train", 2)
  kp = enc["z"][:, :6].reshape(-1, 2, 3)
  hold = [np.linalg.norm(kp[starts] - kp[starts + h], axis=-1).mean() for h in (1, 2)]
  np.testing.assert_allclose(err["hold_per_step_m"], hold, rtol=1e-5)
  assert err["windows"] == len(starts) and len(err["per_step_m"]) == 2
  assert np.all(np.isfinite(err["per_step_m"])) and err["keypoints"] == [0, 1]
  ds = load(path, verify=False)
  with pytest.raises(KpnerfError, match="no --run"):
    load_method("oracle_keypoints_dyn", str(dyn), str(dyn), ds)
  method = load_method("oracle_keypoints_dyn", None, str(dyn), ds)
  assert method.robot_dims == 3 and method.object_keypoints == (0, 1)
  env = make_env("block")
  cfg = mpc_config(
    "tiny",
    trials=2,
    steps=2,
    cem_population=8,
    cem_elites=2,
    cem_iterations=1,
    cem_horizon=2,
    keypoints="objects",
    reach_weight=1.0,
    reach_to="behind",
  )
  out, _ = run_trials(env, method, cfg, int(ds.meta["image_size"]), RenderConfig())
  traj = out["traj"]
  observed = np.concatenate([out["qpos0"][:, None], traj["qpos"][:, :-1]], axis=1)
  q = observed.reshape(-1, observed.shape[-1]).astype(np.float64)
  blocks = mujoco_positions(env, q, ("block_target", "block_other")).reshape(2, 2, 6)
  np.testing.assert_allclose(traj["z"][..., :6], blocks, atol=1e-5)
  np.testing.assert_allclose(traj["z"][..., 6:], observed[..., env.hand_qadr], atol=1e-5)
  np.testing.assert_allclose(
    traj["latent_error"],
    ((traj["z"][..., :6] - out["z_goal"][:, None, :6]) ** 2).sum(-1),
    rtol=1e-5,
  )
  assert np.isfinite(traj["plan_cost"]).all()
  # a learned method's dynamics are not the truth's
  with pytest.raises(KpnerfError, match="train-dyn --truth"):
    enc = dyn_lib.truth_encoding(path)
    enc["meta"]["model"] = "kpnerf"
    other = tmp_path / "other"
    dyn_lib.train_dyn(
      dyn_config("tiny", steps=2, horizon=2, batch=4, width=16),
      None,
      None,
      other,
      encoded=enc,
      progress=False,
    )
    load_method("oracle_keypoints_dyn", None, str(other), ds)


@pytest.mark.slow
def test_kpnerf_sim_costs_a_plan_on_the_frames_mjx_renders_along_it():
  """kpnerf_sim's plan cost: the plan stepped in MJX, each state's fixed-camera frame rendered
  and encoded, eq. (9) plus the reach term on those z, against the same frames rendered and
  encoded step by step outside the controller."""
  env = make_env("block")
  size = 16
  observe = make_observe(env, size, RenderConfig())

  def encode(params, image, hand):  # a stand-in encoder that reads the picture: 2 "keypoints"
    del params
    colour = image.mean(axis=(0, 1))
    return jnp.concatenate([colour, image[: size // 2].mean(axis=(0, 1)), hand])

  m = Method(
    "kpnerf_sim",
    params={},
    encode=encode,
    dim=9,
    robot_dims=3,
    keypoints=True,
    object_keypoints=(0, 1),
  )
  cfg = mpc_config("tiny", keypoints="objects", reach_weight=0.5, reach_to="nearest")
  ctl = mpc_lib.METHODS["kpnerf_sim"].controller(env, m, cfg, observe)
  assert ctl.population == cfg.oracle_population and ctl.iterations == cfg.oracle_iterations
  rep_cost = mpc_lib.representation_cost(m, cfg, m.dim)
  actions = jnp.array([[1.0, 0.0, -0.5], [0.0, -1.0, 0.5]])

  @jax.jit
  def both(key):
    state = env.reset(key)
    z = ctl.represent({}, state)
    z_goal = z + 0.1
    got = ctl.cost({}, state, z, None, z_goal, ())(actions)
    zs, hands, s = [], [], state
    for a in actions:  # the same plan, frame by frame
      s = env.step(s, a)
      zs.append(encode({}, observe(s), s.truth["hand_pos"]))
      hands.append(s.truth["hand_pos"])
    return got, rep_cost(jnp.stack(zs), jnp.stack(hands), z_goal), jnp.stack(zs), z

  got, want, zs, z0 = both(jax.random.PRNGKey(3))
  np.testing.assert_allclose(got, want, rtol=1e-5)
  assert np.abs(np.asarray(zs[-1, 6:]) - np.asarray(z0[6:])).max() > 1e-3  # the hand moved


def test_shift_moves_every_point_of_a_window_alike_across_the_table():
  """--shift: each window's points (keypoints and fingertip) move by one (dx, dy, 0) of at most
  `shift` metres, its start and targets together; a representation without points is refused."""
  rng = np.random.default_rng(0)
  z0 = jnp.asarray(rng.normal(size=(5, 9)), jnp.float32)
  targets = jnp.asarray(rng.normal(size=(5, 4, 9)), jnp.float32)
  a, b = dyn_lib.shift_windows(jax.random.PRNGKey(0), z0, targets, 0.05)
  d = np.asarray(a - z0).reshape(5, 3, 3)
  np.testing.assert_allclose(d, np.broadcast_to(d[:, :1], d.shape), atol=1e-6)  # every point alike
  assert np.all(d[..., 2] == 0) and np.abs(d).max() <= 0.05 and np.abs(d[..., :2]).min() > 0
  np.testing.assert_allclose(
    np.asarray(b - targets), np.broadcast_to(np.asarray(a - z0)[:, None], b.shape), atol=1e-6
  )
  cfg = dyn_config("tiny", shift=0.05)
  model = dyn_lib.build_dynamics(cfg, 9)
  with pytest.raises(KpnerfError, match="has none"):
    dyn_lib.make_train_step(model, cfg, dyn_lib.make_optimizer(cfg), points=False)


def test_relative_inputs_are_the_keypoints_less_the_fingertip_and_need_both():
  """--relative: the MLP's extra inputs are each keypoint less the fingertip (in REL_SCALE units),
  from the raw z; a shift of the whole scene leaves them as they are; a z without the robot's
  state is refused."""
  from kpnerf_jax.models.dynamics import REL_SCALE, hand_relative

  z = jnp.asarray([0.1, 0.2, 0.0, -0.1, 0.05, 0.02, 0.3, 0.1, 0.1])  # 2 keypoints, the fingertip
  want = (np.asarray(z[:6]).reshape(2, 3) - np.asarray(z[6:])) / REL_SCALE
  np.testing.assert_allclose(hand_relative(z, 2), want.reshape(-1), atol=1e-6)
  moved = z + jnp.tile(jnp.asarray([0.03, -0.02, 0.0]), 3)
  np.testing.assert_allclose(hand_relative(moved, 2), hand_relative(z, 2), atol=1e-6)
  cfg = dyn_config("tiny", relative=True, width=8)
  model = dyn_lib.build_dynamics(cfg, 9, robot_dims=3)
  assert model.relative == 2
  params = model.init(jax.random.PRNGKey(0), jnp.zeros(9), jnp.zeros(3), z)
  assert params["params"]["hidden_0"]["kernel"].shape == (9 + 3 + 6, 8)
  with pytest.raises(KpnerfError, match="--relative"):
    dyn_lib.build_dynamics(cfg, 18, robot_dims=0)
