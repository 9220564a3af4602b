"""`kpnerf eval-mpc`: image-goal MPC in closed loop (paper Section III-C, Figs. 6-7).

One trial, unbatched and pure (`make_trial`): a random start and a goal from `sample_goal`; the
goal image from the fixed camera (the goal configuration with the hand at home, or where the
push ends: `MPCConfig.goal_hand`) and its
representation z_g; then `steps` times: render the fixed camera (the JAX raycaster, quantised
to uint8 like the datasets), encode, plan with CEM against the cost of eq. (9)
||z_g - zhat||^2 (summed over the horizon or at its end) under the learned dynamics, apply the
first action in MJX, and shift the plan (warm start). All trials run under one `vmap` of that
function inside one `jit`; trial i uses the key fold_in(seed, i), so a batch gives the trials'
results one by one would.

Methods: `kpnerf`, `nerf` (a train-render run and its train-dyn model), `vae` (a train-vae run
and its train-dyn model), `oracle` (CEM with the MJX simulator itself as the model and the
ground-truth cost error^2 + w * |hand - object|^2: an upper bound that shows the planner works),
`oracle_keypoints` (CEM on MJX with the cost of eq. (9) on perfect keypoints: z is the true
positions of the env's `tracked` geoms, z_g the same in the goal image's state; what the image-goal
protocol gives a keypoint representation that binds to every moving body and a perfect model;
`MPCConfig.oracle_bodies="objects"` drops the hand, as keypoints that lost it)
and `random` (uniform random actions: a lower bound).
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from kpnerf_jax._util import provenance
from kpnerf_jax.config import MPCConfig, RenderConfig, from_dict
from kpnerf_jax.control.cem import cem, warm_start
from kpnerf_jax.data import store
from kpnerf_jax.data.rollout import fixed_camera
from kpnerf_jax.envs import GeomPoses, make_env, raycaster
from kpnerf_jax.envs.base import Env
from kpnerf_jax.envs.raycast import to_uint8
from kpnerf_jax.errors import KpnerfError
from kpnerf_jax.models.dynamics import rollout

LEARNED = ("kpnerf", "nerf", "vae")
ORACLES = ("oracle", "oracle_keypoints")  # CEM with MJX as the model, on their own sample budget
SIMULATED = ORACLES + ("random",)  # no learned parts: nothing to load


@dataclasses.dataclass(frozen=True)
class Method:
  """What a trial needs of a method; `encode`/`predict` are pure functions of `params`."""

  name: str
  params: Any = None
  encode: Callable | None = None  # (params, image (S, S, 3) in [0, 1]) -> z (D,)
  predict: Callable | None = None  # (params, z (D,), actions (H, A)) -> (H, D)
  encoder: Any = None  # the train.dynamics.Encoder (for pictures)
  dim: int = 0
  dyn_step: int | None = None  # the train-dyn step whose parameters plan (load_dyn's choice)


def load_method(name: str, run: str | None, dyn: str | None, ds: store.Dataset) -> Method:
  """A method by name; the learned ones need `run` (render or VAE run) and `dyn`."""
  if name in SIMULATED:
    return Method(name)
  if name not in LEARNED:
    raise KpnerfError(f"unknown method {name!r}; choose one of {', '.join(LEARNED + SIMULATED)}")
  if not run or not dyn:
    raise KpnerfError(f"method {name} needs --run and --dyn")
  from kpnerf_jax.train.dynamics import check_dyn_matches, load_dyn, load_encoder

  enc = load_encoder(run, ds)
  kind_ok = (
    enc.kind == name
    or (name == "kpnerf" and enc.kind == "kpnerf_nolocal")
    or (name == "nerf" and enc.kind == "nerf_lowdim")
  )
  if not kind_ok:
    raise KpnerfError(f"method {name} but --run {run} is a {enc.kind} run")
  _, dmodel, dparams, norm, saved = load_dyn(dyn)
  check_dyn_matches(saved, enc, run, ds.meta["config"]["env"])
  params = {"enc": enc.params, "dyn": dparams, "norm": norm}
  return Method(
    name,
    params=params,
    encode=lambda p, im: enc.encode(p["enc"], im),
    predict=lambda p, z, a: rollout(dmodel, p["dyn"], p["norm"], z, a),
    encoder=enc,
    dim=int(saved["dim"]),
    dyn_step=int(saved["selected_step"]),
  )


def make_observe(env: Env, size: int, render_cfg: RenderConfig) -> Callable:
  """state -> the fixed-camera image (S, S, 3) in [0, 1], quantised like the datasets'."""
  rc = raycaster(env, render_cfg)
  cam = fixed_camera(env)

  def observe(state):
    rgb = rc.render(GeomPoses.of(state.data), cam, size, size).rgb
    return to_uint8(rgb).astype(jnp.float32) / 255.0

  return observe


def _horizon_cost(per_step: jax.Array, how: str) -> jax.Array:
  return jnp.sum(per_step) if how == "sum" else per_step[-1]


def _check_oracle_bodies(method_name: str, cfg: MPCConfig) -> None:
  if method_name != "oracle_keypoints" and cfg.oracle_bodies != "all":
    raise KpnerfError(f"--oracle-bodies acts on oracle_keypoints only, not {method_name}")


def make_trial(env: Env, method: Method, cfg: MPCConfig, observe: Callable) -> Callable:
  """trial(params, key) -> a dict of the trial's outcome and per-step trajectory (pure)."""
  c = cfg.cem
  H = c.horizon

  # oracle_keypoints' z: the world positions of the tracked geoms it keeps, flattened.
  keep = np.array(
    [i for i, n in enumerate(env.tracked) if cfg.oracle_bodies == "all" or n != "hand"], np.int32
  )

  def true_keypoints(state):
    return env.tracked_positions(state.data)[keep].reshape(-1)

  def oracle_step_cost(s, goal, z_goal):
    if method.name == "oracle_keypoints":  # eq. (9) on true keypoints
      return jnp.sum((true_keypoints(s) - z_goal) ** 2)
    err = env.success(s, goal)["error"]  # the true cost, with the hand drawn to the object
    reach = jnp.sum((s.truth["hand_pos"] - env.reach_point(s)) ** 2)
    return err**2 + cfg.oracle_reach_weight * reach

  def oracle_cost(state, goal, z_goal, actions):  # the plan rolled out in MJX itself
    def body(s, a):
      s = env.step(s, a)
      return s, oracle_step_cost(s, goal, z_goal)

    _, per_step = jax.lax.scan(body, state, actions)
    return _horizon_cost(per_step, c.cost)

  def represent(
    params, state, image=None
  ):  # z of `state` (its fixed-camera image `image`, if given)
    if method.encode:
      return method.encode(params, observe(state) if image is None else image)
    return true_keypoints(state) if method.name == "oracle_keypoints" else jnp.zeros((1,))

  if method.name == "oracle_keypoints" and not len(keep):
    raise KpnerfError(
      f"oracle_keypoints needs tracked geoms ({cfg.oracle_bodies}) of the {env.name} task; "
      f"its Env lists {list(env.tracked) or 'none'}"
    )
  _check_oracle_bodies(method.name, cfg)

  def trial(params, key):
    k_reset, k_goal, k_loop = jax.random.split(key, 3)
    state0 = env.reset(k_reset)
    goal = env.sample_goal(k_goal, state0)
    goal_hand = (
      env.push_end_hand(state0, goal) if cfg.goal_hand == "push_end" else jnp.asarray(env.cfg.home)
    )
    goal_state = env.goal_state(state0, goal, goal_hand)
    goal_image = observe(goal_state)
    z_goal = represent(params, goal_state, goal_image)

    def body(carry, k):
      state, mean = carry
      z = represent(params, state)
      if method.name == "random":
        action, plan_cost, mean_next = (
          jax.random.uniform(k, (3,), minval=c.low, maxval=c.high),
          jnp.zeros(()),
          mean,
        )
      elif method.name in ORACLES:
        plan = cem(
          lambda a: oracle_cost(state, goal, z_goal, a),
          k,
          mean,
          c,
          cfg.oracle_population,
          cfg.oracle_iterations,
        )
        action, plan_cost, mean_next = plan.mean[0], plan.mean_cost, warm_start(plan.mean)
      else:

        def cost(a):
          pred = method.predict(params, z, a)
          return _horizon_cost(jnp.sum((pred - z_goal) ** 2, axis=-1), c.cost)  # eq. (9)

        plan = cem(cost, k, mean, c)
        action, plan_cost, mean_next = plan.mean[0], plan.mean_cost, warm_start(plan.mean)
      action = jnp.clip(action, c.low, c.high)
      state = env.step(state, action)
      s = env.success(state, goal)
      rec = {
        "action": action,
        "error": s["error"],
        "success": s["success"],
        "plan_cost": plan_cost,
        "qpos": state.data.qpos,
        "z": z,
        "latent_error": jnp.sum((z - z_goal) ** 2),
      }
      return (state, mean_next), rec

    (state, _), traj = jax.lax.scan(
      body, (state0, jnp.zeros((H, 3))), jax.random.split(k_loop, cfg.steps)
    )
    final = env.success(state, goal)
    start = env.success(state0, goal)
    return {
      "goal": goal,
      "initial_error": start["error"],
      "initial_success": start["success"],
      "final": final,
      "traj": traj,
      "qpos0": state0.data.qpos,
      "z_goal": z_goal,
      "goal_image": goal_image,
      "goal_hand": goal_hand,
    }

  return trial


def trial_keys(seed: int, trials: int) -> jax.Array:
  base = jax.random.PRNGKey(seed)
  return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(trials))


def run_trials(
  env: Env,
  method: Method,
  cfg: MPCConfig,
  size: int,
  render_cfg: RenderConfig,
  keys: jax.Array | None = None,
) -> tuple[dict[str, Any], dict[str, float]]:
  """All trials of `cfg` (or those of `keys`) under one jit(vmap); (outcomes on host, timing)."""
  keys = trial_keys(cfg.seed, cfg.trials) if keys is None else keys
  fn = jax.jit(
    jax.vmap(make_trial(env, method, cfg, make_observe(env, size, render_cfg)), in_axes=(None, 0))
  )
  t0 = time.perf_counter()
  compiled = fn.lower(method.params, keys).compile()
  t1 = time.perf_counter()
  out = jax.block_until_ready(compiled(method.params, keys))
  t2 = time.perf_counter()
  return jax.device_get(out), {
    "compile_s": t1 - t0,
    "run_s": t2 - t1,
    "s_per_control_step": (t2 - t1) / cfg.steps,
  }


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
  """The 95% Wilson score interval of a success rate k / n."""
  if n == 0:
    return 0.0, 0.0
  p = k / n
  den = 1 + z * z / n
  mid = (p + z * z / (2 * n)) / den
  half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
  return float(max(0.0, mid - half)), float(min(1.0, mid + half))


def _diagnostics(env: Env, out: dict[str, Any]) -> dict[str, Any]:
  """Where a failure comes from: did the planner lower its representation cost (eq. 9 at the
  observed state, relative to the start), where did the hand go (its path length, and its
  distance to the pose it has in the goal image and to the object it must move)?"""
  traj = out["traj"]
  qpos = np.concatenate(
    [np.asarray(out["qpos0"])[:, None], np.asarray(traj["qpos"])], axis=1
  )  # (N, T+1, nq)
  hand = qpos[..., env.hand_qadr]
  lat = np.asarray(traj["latent_error"])  # (N, T)
  first = np.maximum(lat[:, :1], 1e-12)
  pose = np.asarray(out["goal_hand"])[:, None]  # (N, 1, 3): the hand in each goal image
  d = {
    "hand_path_m_mean": float(np.linalg.norm(np.diff(hand, axis=1), axis=-1).sum(1).mean()),
    "hand_to_goal_image_pose_m": [float(x) for x in np.linalg.norm(hand - pose, axis=-1).mean(0)],
    "action_abs_mean": float(np.abs(np.asarray(traj["action"])).mean()),
  }
  if np.any(
    lat
  ):  # methods with a representation (learned, oracle_keypoints): eq. (9) at the states reached
    d["representation_cost_relative"] = [float(x) for x in (lat / first).mean(0)]
  return d


def evaluate_mpc(
  env_name: str,
  method_name: str,
  cfg: MPCConfig,
  data_dir: str | pathlib.Path,
  run: str | None = None,
  dyn: str | None = None,
  gif: str | pathlib.Path | None = None,
) -> dict[str, Any]:
  """Success rates and errors of `cfg.trials` closed-loop trials of one method on one task.

  `data_dir` is a dataset of the task (any views): it fixes the image size and the renderer
  settings the encoder was trained on."""
  _check_oracle_bodies(method_name, cfg)  # before anything is loaded
  ds = store.load(data_dir, verify=False)
  if ds.meta["config"]["env"] != env_name:
    raise KpnerfError(f"--env {env_name} but {data_dir} holds the {ds.meta['config']['env']} task")
  env = make_env(env_name)
  method = load_method(method_name, run, dyn, ds)
  size = int(ds.meta["image_size"])
  render_cfg = from_dict(RenderConfig, ds.meta["config"]["render"])
  out, timing = run_trials(env, method, cfg, size, render_cfg)
  final = out["final"]
  succ = np.asarray(final["success"], bool)
  n = len(succ)
  res: dict[str, Any] = {
    "provenance": provenance(),
    "task": env_name,
    "method": method_name,
    "run": run,
    "dyn": dyn,
    "dyn_step": method.dyn_step,
    "trials": n,
    "steps": cfg.steps,
    "success_rate": float(succ.mean()),
    "success_ci95": wilson_interval(int(succ.sum()), n),
    "initial_success_rate": float(np.asarray(out["initial_success"]).mean()),
    "success_any_step_rate": float(np.asarray(out["traj"]["success"]).any(axis=1).mean()),
    "final_error_mean": float(np.mean(final["error"])),
    "final_error_median": float(np.median(final["error"])),
    "initial_error_mean": float(np.mean(out["initial_error"])),
    "error_per_step": [float(x) for x in np.mean(out["traj"]["error"], axis=0)],
    "per_trial": {
      "success": succ.tolist(),
      "final_error": [float(x) for x in final["error"]],
      "initial_error": [float(x) for x in out["initial_error"]],
    },
    "diagnostics": _diagnostics(env, out),
    **timing,
  }
  if "success_strict" in final:
    s2 = np.asarray(final["success_strict"], bool)
    res["success_rate_strict"] = float(s2.mean())
    res["success_strict_ci95"] = wilson_interval(int(s2.sum()), n)
  res["error_unit"] = (
    "m (target block to goal)" if env_name == "block" else "rad (door angle to goal)"
  )
  if gif:
    from kpnerf_jax.eval.figures import mpc_rollout_gif

    mpc_rollout_gif(
      env,
      method,
      out,
      size,
      render_cfg,
      ds,
      gif,
      title=f"{env_name} {method_name}: trial 0, {'success' if succ[0] else 'failure'}",
    )
    res["gif"] = str(gif)
  return res
