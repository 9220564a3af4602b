"""`kpnerf eval-mpc`: image-goal MPC in closed loop (paper Section III-C, Figs. 6-7).

A trial is a pure function of a key (`make_trial`): a random start and a goal from
`sample_goal`; the goal image from the fixed camera (`MPCConfig.goal_image`: the last frame of
the scripted expert's push to the goal, or the goal configuration with the hand at home or where
a push ends) and its representation z_g; then `steps` control steps (`lax.scan`): render the
fixed camera (the JAX raycaster, quantised to uint8 like the datasets), encode, plan (CEM or
iCEM, `control.cem.PLANNERS`) against the cost of eq. (9) ||z_g - zhat||^2 under the method's
model, apply the first action in MJX, carry the plan to the next step (warm start). The host
loop (`run_trials`) runs chunks of trials under one `jit(vmap)` (one compile); trial i uses the
key fold_in(seed, i), so its outcome does not depend on the chunk it runs in (up to float
rounding, which programs of another width do differently and a push through contacts can amplify).
`evaluate_mpc` summarises them, writes the JSON, and on SIGTERM/SIGINT ends after the chunk in
flight with the partial results (`--resume` continues them).

Methods (`METHODS`, a table of `MethodSpec`):
- `kpnerf`, `nerf` (a train-render run and its train-dyn model), `vae` (a train-vae run and its
  train-dyn model): the paper's, planning on their learned dynamics.
- `oracle`: CEM with the MJX simulator itself as the model and the ground-truth cost error^2 +
  w * d^2, d the length of the scripted push's approach still to go (round the panel, over and
  behind the block; 0 once the hand is in position: `Env.push_plan`), or the straight distance
  to the object (`MPCConfig.oracle_reach="object"`, the first Figure 7's, which leaves a hand
  behind the door panel without a way round): an upper bound that shows the planner works.
- `oracle_keypoints`: CEM on MJX with the cost of eq. (9) on perfect keypoints (the true positions
  of the env's `tracked` geoms; `MPCConfig.oracle_bodies="objects"` drops the hand): what the
  image-goal protocol gives a keypoint representation that binds to every moving body and a
  perfect model.
- `oracle_keypoints_dyn`: the perfect keypoints of the task's objects (and the robot's known
  fingertip) with dynamics learned on them (`train-dyn --truth`): the first diagnostic row of where
  a learned method's gap is lost, the learned dynamics kept and the learned keypoints replaced.
- `kpnerf_sim`: a KP-NeRF run's learned keypoints with MJX as the model: each plan rolled out in
  the simulator, every predicted frame rendered from the fixed camera and read by the run's
  encoder (through the read-out's memory where `MPCConfig.track` has one, carried along the plan),
  under eq. (9): the second diagnostic row, the learned keypoints kept and the learned dynamics
  replaced. Both simulator-bound methods plan on the oracles' sample budget.
- `expert`: the scripted push (`Env.expert_target`, the exploration policy's directed push aimed
  at the goal) with the true state: a ceiling that needs no planning.
- `random`: uniform random actions, a lower bound.

The representation cost (`MPCConfig.keypoints`, `reach_weight`, `CEMConfig.cost`) is eq. (9) on
every number of z but the robot's own (`Method.robot_dims`), or on the object keypoints alone
(keypoints whose linear probe to the fingertip reaches R^2 > `robot_r2` on the dataset's training
frames are dropped: `robot_probe`), plus an optional reach term from the robot's known fingertip
to the nearest object keypoint, summed over the horizon or taken at its end.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from kpnerf_jax._util import atomic_path, padded_chunks, provenance, write_json
from kpnerf_jax.config import (
  KEYPOINT_MODELS,
  MPCConfig,
  RenderConfig,
  cost_name,
  from_dict,
  protocol_of,
  to_dict,
)
from kpnerf_jax.control import readout
from kpnerf_jax.control.cem import PLANNERS
from kpnerf_jax.data import store
from kpnerf_jax.data.rollout import fixed_camera
from kpnerf_jax.envs import GeomPoses, make_env, raycaster
from kpnerf_jax.envs.base import Env, State
from kpnerf_jax.envs.raycast import to_uint8
from kpnerf_jax.errors import KpnerfError
from kpnerf_jax.models.dynamics import rollout
from kpnerf_jax.train.loop import StopSignals

EXPERT_GAIN = 1.0  # the expert moves its set point this share of the way to its target a step
REACH_BEHIND = 0.06  # metres behind an object keypoint that reach_to="behind" draws the hand to


@dataclasses.dataclass(frozen=True)
class Method:
  """What a trial needs of a method; `encode`/`predict` are pure functions of `params`."""

  name: str
  params: Any = None
  # (params, image (S, S, 3) in [0, 1], hand_pos (3,)) -> z (D,); methods that do not use the
  # robot's known fingertip position ignore it. A method whose `encoder` `needs_seg` (a
  # --mask-robot run's) is also given the image's segmentation (S, S), as a fourth argument.
  encode: Callable | None = None
  predict: Callable | None = None  # (params, z (D,), actions (H, A)) -> (H, D)
  encoder: Any = None  # the train.dynamics.Encoder (for pictures)
  dim: int = 0
  dyn_step: int | None = None  # the train-dyn step whose parameters plan (load_dyn's choice)
  # The last `robot_dims` numbers of z are the robot's known state (kpnerf_robot: hand_pos, 3):
  # eq. (9) leaves them out, and the reach term takes the fingertip from them.
  robot_dims: int = 0
  keypoints: bool = False  # z, less its robot dims, is 3-D keypoints in metres (k x 3)
  # The keypoints (indices into the k) the "objects" cost keeps, from `robot_probe`; None: all.
  object_keypoints: tuple[int, ...] | None = None
  # A learned keypoint model's read-out with memory (MPCConfig.track): `read(params, image, hand,
  # seg) -> (z, heatmap spread (k,))`, the fixed camera (K, c2w) its keypoints project through,
  # and the sure gate's reference spreads (k,) (`sure_reference`, set by evaluate_mpc).
  read: Callable | None = None
  run: str | None = None
  camera: tuple[Any, Any] | None = None
  spread_ref: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class Controller:
  """How a trial's control step treats a method: `represent(params, state, image) -> z`, then
  either `cost(params, state, z, goal, z_goal, memory) -> (actions (H, A) -> ())` for a planner (with its
  own sample budget, or the CEMConfig's where None) or `act(params, key, state, goal) -> action`."""

  represent: Callable
  # With a read-out with memory (MPCConfig.track): `track(params, state, memory) -> (z, memory,
  # took (k,), the frame's own z)`, the tracker's memory (`readout.TrackState`) carried from step
  # to step.
  track: Callable | None = None
  cost: Callable | None = None
  act: Callable | None = None
  population: int | None = None
  iterations: int | None = None


@dataclasses.dataclass(frozen=True)
class MethodSpec:
  """A method of eval-mpc: how it is loaded, how a trial controls with it, what it accepts."""

  load: Callable[[str, str | None, str | None, Any], Method]
  controller: Callable[[Env, Method, MPCConfig, Callable], Controller]
  kinds: tuple[str, ...] = ()  # the run kinds (Encoder.kind) a learned method accepts
  representation_cost: bool = False  # planned on eq. (9): the cost options apply
  needs: tuple[str, ...] = ()  # what it loads: "run" (an encoder), "dyn" (learned dynamics)


# ------------------------------------------------------------------------------------------ methods


def _simulated(name, run, dyn, ds) -> Method:
  keypoints = name == "oracle_keypoints"
  return Method(name, keypoints=keypoints)


def _encoder_method(name, run, ds) -> Method:
  """A method of a learned encoder (`--run`), no dynamics yet: z from the run's fixed camera."""
  from kpnerf_jax.train.dynamics import load_encoder

  enc = load_encoder(run, ds)
  if enc.kind not in METHODS[name].kinds:
    raise KpnerfError(f"method {name} but --run {run} is a {enc.kind} run")
  read = None
  if enc.read is not None:
    read = lambda p, im, hand, seg=None: enc.read(p["enc"], im, hand, seg)
  return Method(
    name,
    params={"enc": enc.params},
    read=read,
    run=str(run),
    camera=tuple(np.asarray(a, np.float32) for a in ds.camera_matrices("fixed")),
    encode=lambda p, im, hand, seg=None: enc.encode(p["enc"], im, hand, seg),
    encoder=enc,
    dim=enc.dim,
    robot_dims=enc.robot_dims,
    keypoints=enc.kind in KEYPOINT_MODELS,
  )


def _learned(name, run, dyn, ds) -> Method:
  if not run or not dyn:
    raise KpnerfError(f"method {name} needs --run and --dyn")
  from kpnerf_jax.train.dynamics import check_dyn_matches, load_dyn

  method = _encoder_method(name, run, ds)
  _, dmodel, dparams, norm, saved = load_dyn(dyn)
  check_dyn_matches(saved, method.encoder, run, ds.meta["config"]["env"])
  return dataclasses.replace(
    method,
    params={**method.params, "dyn": dparams, "norm": norm},
    predict=lambda p, z, a: rollout(dmodel, p["dyn"], p["norm"], z, a),
    dim=int(saved["dim"]),
    dyn_step=int(saved["selected_step"]),
  )


def _sim_keypoints(name, run, dyn, ds) -> Method:
  if not run or dyn:
    raise KpnerfError(f"method {name} needs --run (a KP-NeRF run) and no --dyn: MJX is its model")
  return _encoder_method(name, run, ds)


def _truth_dyn(name, run, dyn, ds) -> Method:
  if run or not dyn:
    raise KpnerfError(f"method {name} needs --dyn (a train-dyn --truth run) and no --run")
  from kpnerf_jax.train.dynamics import ROBOT_DIMS, TRUTH, load_dyn

  _, dmodel, dparams, norm, saved = load_dyn(dyn)
  if saved["model"] != TRUTH:
    raise KpnerfError(
      f"method {name} plans on dynamics of the true positions (train-dyn --truth); {dyn} was "
      f"trained on {saved['model']} representations"
    )
  env = ds.meta["config"]["env"]
  if saved.get("env") != env:
    raise KpnerfError(f"the dynamics model was trained on the {saved.get('env')} task, not {env}")
  k = (int(saved["dim"]) - ROBOT_DIMS) // 3
  return Method(
    name,
    params={"dyn": dparams, "norm": norm},
    predict=lambda p, z, a: rollout(dmodel, p["dyn"], p["norm"], z, a),
    dim=int(saved["dim"]),
    dyn_step=int(saved["selected_step"]),
    robot_dims=ROBOT_DIMS,
    keypoints=True,
    object_keypoints=tuple(range(k)),  # every keypoint is an object's
  )


def load_method(name: str, run: str | None, dyn: str | None, ds: store.Dataset) -> Method:
  """A method by name; the learned ones need `run` (render or VAE run) and `dyn`."""
  if name not in METHODS:
    raise KpnerfError(f"unknown method {name!r}; choose one of {', '.join(METHODS)}")
  return METHODS[name].load(name, run, dyn, ds)


def _horizon_cost(per_step: jax.Array, how: str) -> jax.Array:
  return jnp.sum(per_step) if how == "sum" else per_step[-1]


def cost_weights(method: Method, D: int, objects_only: bool = False) -> np.ndarray:
  """(D,) weights of z in eq. (9): 1 on the numbers it compares, 0 on the robot's own state and,
  if `objects_only`, on keypoints outside `method.object_keypoints`."""
  w = np.ones(D, np.float32)
  if method.robot_dims:
    w[D - method.robot_dims :] = 0.0
  if objects_only and method.object_keypoints is not None:
    k = (D - method.robot_dims) // 3
    keep = np.zeros(k, bool)
    keep[list(method.object_keypoints)] = True
    w[: 3 * k] *= np.repeat(keep, 3).astype(np.float32)
  return w


def representation_cost(method: Method, cfg: MPCConfig, D: int) -> Callable:
  """cost(z (H, D), hand (H, 3), z_goal (D,)) -> (): eq. (9) on the weighted numbers of z at each
  step (`cost_weights`; the object keypoints alone if `cfg.keypoints` is "objects"), plus
  `reach_weight` x the squared distance from the fingertip `hand` to the nearest object keypoint
  (`method.object_keypoints`, all where None; `cfg.reach_to="nearest"`) or to the point
  REACH_BEHIND behind the object keypoint furthest from its goal, on the far side from that goal
  (`"behind"`: where a push towards the goal starts), summed over the horizon or at its end
  (CEMConfig.cost)."""
  w = jnp.asarray(cost_weights(method, D, cfg.keypoints == "objects"))
  k = (D - method.robot_dims) // 3
  objects = np.asarray(
    method.object_keypoints if method.object_keypoints is not None else range(k), np.int32
  )

  def reach(z, hand, z_goal):  # (H,) the squared distance the fingertip has to go, per step
    kp = z[:, : 3 * k].reshape(len(z), k, 3)[:, objects]
    if cfg.reach_to == "nearest":
      return jnp.min(jnp.sum((kp - hand[:, None]) ** 2, axis=-1), axis=-1)
    away = z_goal[: 3 * k].reshape(k, 3)[objects] - kp  # (H, n, 3) each keypoint to its goal
    far = jnp.linalg.norm(away, axis=-1)
    j = jnp.argmax(far, axis=-1)  # the keypoint furthest from its goal, at each step
    pick = lambda a: jnp.take_along_axis(a, j[:, None, None], axis=1)[:, 0]
    unit = pick(away) / jnp.maximum(pick(far[..., None]), 1e-6)
    return jnp.sum((hand - (pick(kp) - REACH_BEHIND * unit)) ** 2, axis=-1)

  def cost(z, hand, z_goal):
    per_step = jnp.sum(w * (z - z_goal) ** 2, axis=-1)  # eq. (9)
    if cfg.reach_weight:
      per_step = per_step + cfg.reach_weight * reach(z, hand, z_goal)
    return _horizon_cost(per_step, cfg.cem.cost)

  return cost


def commanded_path(env: Env, state: State, actions: jax.Array) -> jax.Array:
  """(H, 3) the set points that `actions` command from `state`: the fingertip the robot knows it
  will have (the position controller follows them), without a model."""

  def body(sp, a):
    sp = jnp.clip(sp + env.cfg.max_delta * jnp.clip(a, -1.0, 1.0), env.hand_low, env.hand_high)
    return sp, sp

  return jax.lax.scan(body, state.setpoint, actions)[1]


def _no_z(params, state, image=None):
  return jnp.zeros((1,))


def _model_cost(env: Env, method: Method, cfg: MPCConfig) -> Callable:
  """cost(params, state, z, goal, z_goal, memory) -> (actions -> ()): eq. (9) (and its options) on
  the method's learned dynamics rolled from z; the fingertip from the model's robot dims where z
  has them, else the commanded path."""
  rep_cost = representation_cost(method, cfg, method.dim)

  def cost(params, state, z, goal, z_goal, memory=()):
    def of(actions):
      pred = method.predict(params, z, actions)
      hand = pred[:, -3:] if method.robot_dims >= 3 else commanded_path(env, state, actions)
      return rep_cost(pred, hand, z_goal)

    return of

  return cost


def _encoder_represent(method: Method, observe: Callable) -> Callable:
  """represent(params, state, image=None) -> z: the state's fixed-camera frame (or `image`)
  through the method's encoder, with the fingertip (and the segmentation where it needs one)."""
  needs_seg = getattr(method.encoder, "needs_seg", False)

  def represent(params, state, image=None):
    seg = None
    if needs_seg:  # the frame's segmentation, from the same render
      observed, seg = observe(state, seg=True)
      image = observed if image is None else image
    elif image is None:
      image = observe(state)
    hand = state.truth["hand_pos"]
    return (
      method.encode(params, image, hand) if seg is None else method.encode(params, image, hand, seg)
    )

  return represent


def _read_out(env, method, cfg, observe) -> Callable | None:
  """The tracker of a method that reads learned keypoints (`_tracker`), None where it reads each
  frame's own (cfg.track "none", or a z without keypoints)."""
  return _tracker(env, method, cfg, observe) if cfg.track != "none" and method.keypoints else None


def _learned_controller(env, method, cfg, observe) -> Controller:
  return Controller(
    _encoder_represent(method, observe),
    track=_read_out(env, method, cfg, observe),
    cost=_model_cost(env, method, cfg),
  )


def _truth_dyn_controller(env, method, cfg, observe) -> Controller:
  keep = env.object_tracked()

  def represent(params, state, image=None):  # the objects' true positions, then the fingertip
    objects = env.tracked_positions(state.data)[keep].reshape(-1)
    return jnp.concatenate([objects, state.truth["hand_pos"]])

  return Controller(represent, cost=_model_cost(env, method, cfg))


def _sim_keypoints_controller(env, method, cfg, observe) -> Controller:
  represent = _encoder_represent(method, observe)
  track = _read_out(env, method, cfg, observe)
  rep_cost = representation_cost(method, cfg, method.dim)

  def cost(params, state, z, goal, z_goal, memory=()):
    def of(actions):
      def body(carry, a):  # the plan in MJX, each frame rendered and read on from the memory
        s, mem = carry
        s = env.step(s, a)
        if track is not None:
          zs, mem = track(params, s, mem)[:2]
        else:
          zs = represent(params, s)
        return (s, mem), (zs, s.truth["hand_pos"])

      zs, hand = jax.lax.scan(body, (state, memory), actions)[1]
      return rep_cost(zs, hand, z_goal)

    return of

  return Controller(
    represent,
    track=track,
    cost=cost,
    population=cfg.oracle_population,
    iterations=cfg.oracle_iterations,
  )


def sure_reference(method: Method, data: str | pathlib.Path) -> np.ndarray:
  """(k,) the sure gate's reference: each keypoint's median heatmap spread over the training
  frames of `data`, the run encoding them as `kpnerf encode --track sure` does."""
  from kpnerf_jax.eval.render_eval import run_spreads

  return run_spreads(method.run, data)[1].astype(np.float32)


def _tracker(env: Env, method: Method, cfg: MPCConfig, observe: Callable) -> Callable:
  """track(params, state, memory) -> (z, memory, took, the frame's own z): the frame of `state`
  encoded, its learned keypoints through `readout.track_step` (the reach and threshold of `encode
  --track`; the sure gate at SURE x `method.spread_ref` where cfg.track is "sure" or "cover", and
  the cover gate, `readout.covered`, where it is "cover"), the robot's state left as it is."""
  from kpnerf_jax.envs.camera import project
  from kpnerf_jax.eval.render_eval import SURE, SURE_GATES, TRACK
  from kpnerf_jax.train.render import robot_mask

  if method.read is None:
    raise KpnerfError(f"--track {cfg.track}: method {method.name}'s encoder gives no spreads")
  if cfg.track in SURE_GATES and method.spread_ref is None:
    raise KpnerfError("--track sure needs the keypoints' reference spreads (sure_reference)")
  k = (method.dim - method.robot_dims) // 3
  K, c2w = (jnp.asarray(a) for a in method.camera)
  geoms = [env.mj_model.geom(i).name for i in range(env.mj_model.ngeom)]
  ref = None if cfg.track not in SURE_GATES else jnp.asarray(method.spread_ref)
  radius, threshold = TRACK

  def track(params, state, memory):
    image, seg = observe(state, seg=True)
    z, spread = method.read(params, image, state.truth["hand_pos"], seg)
    kp = z[: 3 * k].reshape(k, 3)
    uv = project(kp, K, c2w)[0]
    unsure = spread > SURE * ref if ref is not None else jnp.zeros(k, bool)
    robot = robot_mask(image, seg, geoms)  # the robot's geoms, as encode --track leaves out
    if cfg.track == "cover":  # also held where the robot covers the frame's own pixel of it
      unsure = unsure | readout.covered(robot, uv)
    memory, held, took = readout.track_step(memory, kp, uv, image, robot, unsure, radius, threshold)
    return z.at[: 3 * k].set(held.reshape(-1)), memory, took, z

  return track


def _keep_tracked(env: Env, cfg: MPCConfig) -> np.ndarray:
  keep = np.array(
    [i for i, n in enumerate(env.tracked) if cfg.oracle_bodies == "all" or n != "hand"], np.int32
  )
  if not len(keep):
    raise KpnerfError(
      f"oracle_keypoints needs tracked geoms ({cfg.oracle_bodies}) of the {env.name} task; "
      f"its Env lists {list(env.tracked) or 'none'}"
    )
  return keep


def _mjx_rollout(env: Env, state: State, actions: jax.Array, record: Callable) -> Any:
  """The plan rolled out in MJX itself: record(state) after each action, stacked."""

  def body(s, a):
    s = env.step(s, a)
    return s, record(s)

  return jax.lax.scan(body, state, actions)[1]


def _oracle_keypoints_controller(env, method, cfg, observe) -> Controller:
  keep = _keep_tracked(env, cfg)

  def true_keypoints(state):  # the world positions of the tracked geoms it keeps, flattened
    return env.tracked_positions(state.data)[keep].reshape(-1)

  rep_cost = representation_cost(method, cfg, 3 * len(keep))

  def cost(params, state, z, goal, z_goal, memory=()):
    def of(actions):
      zs, hand = _mjx_rollout(
        env, state, actions, lambda s: (true_keypoints(s), s.truth["hand_pos"])
      )
      return rep_cost(zs, hand, z_goal)

    return of

  return Controller(
    lambda params, state, image=None: true_keypoints(state),
    cost=cost,
    population=cfg.oracle_population,
    iterations=cfg.oracle_iterations,
  )


def _oracle_controller(env, method, cfg, observe) -> Controller:
  def reach(s, goal):  # the squared distance the hand has to go (MPCConfig.oracle_reach)
    if cfg.oracle_reach == "object":
      return jnp.sum((s.truth["hand_pos"] - env.reach_point(s)) ** 2)
    return env.push_plan(s, goal).to_go ** 2

  def step_cost(s, goal):  # the true cost, with the hand drawn to where it can push
    return env.success(s, goal)["error"] ** 2 + cfg.oracle_reach_weight * reach(s, goal)

  def cost(params, state, z, goal, z_goal, memory=()):
    def of(actions):
      return _horizon_cost(
        _mjx_rollout(env, state, actions, lambda s: step_cost(s, goal)), cfg.cem.cost
      )

    return of

  return Controller(
    _no_z, cost=cost, population=cfg.oracle_population, iterations=cfg.oracle_iterations
  )


def expert_action(env: Env, state: State, goal: jax.Array) -> jax.Array:
  """The scripted expert: the set point moved EXPERT_GAIN of the way to `env.expert_target`."""
  target = env.expert_target(state, goal)
  return jnp.clip(EXPERT_GAIN * (target - state.setpoint) / env.cfg.max_delta, -1.0, 1.0)


def _expert_controller(env, method, cfg, observe) -> Controller:
  return Controller(_no_z, act=lambda params, key, state, goal: expert_action(env, state, goal))


def _random_controller(env, method, cfg, observe) -> Controller:
  c = cfg.cem
  return Controller(
    _no_z,
    act=lambda params, key, state, goal: jax.random.uniform(key, (3,), minval=c.low, maxval=c.high),
  )


METHODS: dict[str, MethodSpec] = {
  "kpnerf": MethodSpec(
    _learned,
    _learned_controller,
    ("kpnerf", "kpnerf_nolocal", "kpnerf_robot"),
    True,
    needs=("run", "dyn"),
  ),
  "nerf": MethodSpec(
    _learned, _learned_controller, ("nerf", "nerf_lowdim"), True, needs=("run", "dyn")
  ),
  "vae": MethodSpec(_learned, _learned_controller, ("vae",), True, needs=("run", "dyn")),
  "oracle": MethodSpec(_simulated, _oracle_controller),
  "oracle_keypoints": MethodSpec(_simulated, _oracle_keypoints_controller, (), True),
  "oracle_keypoints_dyn": MethodSpec(_truth_dyn, _truth_dyn_controller, (), True, needs=("dyn",)),
  "kpnerf_sim": MethodSpec(
    _sim_keypoints,
    _sim_keypoints_controller,
    ("kpnerf", "kpnerf_nolocal", "kpnerf_robot"),
    True,
    needs=("run",),
  ),
  "expert": MethodSpec(_simulated, _expert_controller),
  "random": MethodSpec(_simulated, _random_controller),
}
LEARNED = tuple(n for n, s in METHODS.items() if s.kinds)
# CEM with MJX as the model, on their own sample budget
ORACLES = ("oracle", "oracle_keypoints", "kpnerf_sim")
SIMULATED = tuple(n for n, s in METHODS.items() if not s.needs)  # nothing to load
KEYPOINT_READERS = ("kpnerf", "kpnerf_sim")  # methods that read learned keypoints from frames


def check_method_options(method_name: str, cfg: MPCConfig, keypoints: bool | None = None) -> None:
  """The options `cfg` sets that `method_name` cannot take, as a one-line KpnerfError (before
  anything is loaded; `keypoints` once the representation is known)."""
  if method_name not in METHODS:
    raise KpnerfError(f"unknown method {method_name!r}; choose one of {', '.join(METHODS)}")
  if method_name != "oracle_keypoints" and cfg.oracle_bodies != "all":
    raise KpnerfError(f"--oracle-bodies acts on oracle_keypoints only, not {method_name}")
  spec = METHODS[method_name]
  options = [
    f
    for f, on in (
      ("--cost-keypoints objects", cfg.keypoints != "all"),
      ("--reach-weight", cfg.reach_weight),
    )
    if on
  ]
  if options and not spec.representation_cost:
    raise KpnerfError(
      f"{options[0]} acts on methods planning on eq. (9) with keypoints, not {method_name}"
    )
  if options and keypoints is False:
    raise KpnerfError(f"{options[0]} needs keypoints; method {method_name}'s z has none")


# ------------------------------------------------------------------------------------------ goals


def scripted_push(env: Env, state: State, goal: jax.Array, steps: int) -> State:
  """The state after `steps` control steps of the scripted expert from `state` to `goal`."""

  def body(s, _):
    return env.step(s, expert_action(env, s, goal)), None

  return jax.lax.scan(body, state, None, length=steps)[0]


def _goal_scripted(env, cfg, state, goal):
  end = scripted_push(env, state, goal, cfg.goal_push_steps)
  return env.set_configuration(state, end.data.qpos)  # at rest, where the push left everything


def _goal_home(env, cfg, state, goal):
  return env.goal_state(state, goal, jnp.asarray(env.cfg.home))


def _goal_push_end(env, cfg, state, goal):
  return env.goal_state(state, goal, env.push_end_hand(state, goal))


# MPCConfig.goal_image -> (env, cfg, start state, goal) -> the state the goal image shows.
GOAL_SCENES: dict[str, Callable[[Env, MPCConfig, State, jax.Array], State]] = {
  "scripted": _goal_scripted,
  "home": _goal_home,
  "push_end": _goal_push_end,
}


# ------------------------------------------------------------------------------------------ trials


def make_observe(env: Env, size: int, render_cfg: RenderConfig) -> Callable:
  """observe(state) -> the fixed-camera image (S, S, 3) in [0, 1], quantised like the datasets';
  observe(state, seg=True) -> (that image, its segmentation (S, S))."""
  rc = raycaster(env, render_cfg)
  cam = fixed_camera(env)

  def observe(state, seg: bool = False):
    frame = rc.render(GeomPoses.of(state.data), cam, size, size)
    image = to_uint8(frame.rgb).astype(jnp.float32) / 255.0
    return (image, frame.seg) if seg else image

  return observe


@struct.dataclass
class Scene:
  """A trial's setup (`make_setup`): the start, the goal and the goal image's state and picture."""

  state0: State
  goal: jax.Array
  goal_state: State
  goal_image: jax.Array  # (S, S, 3) in [0, 1]


def make_setup(env: Env, cfg: MPCConfig, observe: Callable) -> Callable:
  """setup(key) -> Scene (pure): a random start and a goal from `sample_goal` (keys 0 and 1 of
  split(key, 3)), the goal image's state (`GOAL_SCENES[cfg.goal_image]`) and its picture. It does
  not depend on the method, so one compiled program serves every method of a task."""
  goal_scene = GOAL_SCENES[cfg.goal_image]

  def setup(key):
    k_reset, k_goal, _ = jax.random.split(key, 3)
    state0 = env.reset(k_reset)
    goal = env.sample_goal(k_goal, state0)
    goal_state = goal_scene(env, cfg, state0, goal)
    return Scene(state0, goal, goal_state, observe(goal_state))

  return setup


def make_episode(env: Env, method: Method, cfg: MPCConfig, observe: Callable) -> Callable:
  """episode(params, key, scene) -> a dict of the trial's outcome and per-step trajectory (pure):
  z_g of the goal image, then `cfg.steps` of `control_step` under `lax.scan` (key 2 of split(key,
  3))."""
  check_method_options(method.name, cfg, method.keypoints)
  ctl = METHODS[method.name].controller(env, method, cfg, observe)
  planner = PLANNERS[cfg.planner]
  c = cfg.cem

  def control_step(params, goal, z_goal, w, carry, key):
    """One closed-loop step: observe and encode (through the read-out's memory where the method
    has one), choose an action, apply it in MJX."""
    state, plan_carry, memory = carry
    if ctl.track is not None:
      z, memory, took, z_frame = ctl.track(params, state, memory)
    else:
      z = ctl.represent(params, state)
    if ctl.act is not None:
      action, plan_cost = ctl.act(params, key, state, goal), jnp.zeros(())
    else:
      plan, plan_carry = planner.plan(
        ctl.cost(params, state, z, goal, z_goal, memory),
        key,
        plan_carry,
        c,
        ctl.population,
        ctl.iterations,
      )
      action, plan_cost = plan.action[0], plan.action_cost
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
      "latent_error": jnp.sum(w * (z - z_goal) ** 2),  # eq. (9) at the observed state
    }
    if ctl.track is not None:  # the frame's own z beside the one read, and which keypoints took it
      rec.update(z_frame=z_frame, took=took)
    return (state, plan_carry, memory), rec

  def episode(params, key, scene):
    k_loop = jax.random.split(key, 3)[2]
    state0, goal, goal_state = scene.state0, scene.goal, scene.goal_state
    memory0 = ()
    if ctl.track is not None:  # the goal image read after the trial's first frame
      size = scene.goal_image.shape[0]
      memory0 = readout.track_init((method.dim - method.robot_dims) // 3, size)
      first = ctl.track(params, state0, memory0)[1]
      z_goal = ctl.track(params, goal_state, first)[0]
    else:
      z_goal = ctl.represent(params, goal_state, scene.goal_image)
    D = z_goal.shape[0]
    w = jnp.asarray(cost_weights(method, D, cfg.keypoints == "objects") if ctl.cost else np.ones(D))
    carry0 = (state0, planner.init(c, c.horizon, 3), memory0)
    (state, _, _), traj = jax.lax.scan(
      lambda carry, k: control_step(params, goal, z_goal, w, carry, k),
      carry0,
      jax.random.split(k_loop, cfg.steps),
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
      "goal_image": scene.goal_image,
      "goal_hand": goal_state.truth["hand_pos"],
      "goal_image_error": env.success(goal_state, goal)["error"],
    }

  return episode


def make_trial(env: Env, method: Method, cfg: MPCConfig, observe: Callable) -> Callable:
  """trial(params, key) -> the trial's outcome (pure): `make_setup`, then `make_episode`."""
  setup, episode = make_setup(env, cfg, observe), make_episode(env, method, cfg, observe)
  return lambda params, key: episode(params, key, setup(key))


@functools.lru_cache(maxsize=8)
def _setup_program(env: Env, goal_image: str, goal_push_steps: int, size: int, render_cfg, keys):
  """The compiled, vmapped `make_setup` of these settings for trial keys of shape `keys`, kept:
  every method of a task reuses it."""
  cfg = MPCConfig(goal_image=goal_image, goal_push_steps=goal_push_steps)
  fn = jax.jit(jax.vmap(make_setup(env, cfg, make_observe(env, size, render_cfg))))
  return fn.lower(jax.ShapeDtypeStruct(keys[0], keys[1])).compile()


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
  chunk: int | None = None,
  start: int = 0,
  stop: Callable[[], bool] | None = None,
) -> tuple[dict[str, Any], dict[str, float]]:
  """Trials `start`.. of `cfg` (or of `keys`), `chunk` at a time under one compiled jit(vmap) (the
  last chunk padded; default: all at once): (the outcomes on the host, stacked over trials;
  timing). After each chunk `stop()` may end the loop early: the outcomes are then those of the
  chunks done."""
  keys = trial_keys(cfg.seed, cfg.trials) if keys is None else keys
  chunk = max(1, min(chunk or len(keys), len(keys)))  # of the whole run: a resumed one compiles
  episode = jax.jit(  # the same programs
    jax.vmap(make_episode(env, method, cfg, make_observe(env, size, render_cfg)), (None, 0, 0))
  )
  t0 = time.perf_counter()
  shape = (keys[:chunk].shape, str(keys.dtype))
  setup_c = _setup_program(env, cfg.goal_image, cfg.goal_push_steps, size, render_cfg, shape)
  scene = setup_c.out_info
  compiled = episode.lower(method.params, keys[:chunk], scene).compile()
  t1 = time.perf_counter()
  parts = []
  for first, count, idx in trial_chunks(start, len(keys), chunk):
    out = compiled(method.params, keys[idx], setup_c(keys[idx]))
    out = jax.device_get(jax.block_until_ready(out))
    parts.append(jax.tree.map(lambda a: np.asarray(a)[:count], out))
    if stop is not None and stop():
      break
  t2 = time.perf_counter()
  return concat_outcomes(parts), {
    "compile_s": t1 - t0,
    "run_s": t2 - t1,
    "chunks": len(parts),  # jitted calls made
    "s_per_control_step": (t2 - t1) / cfg.steps / max(1, len(parts)),  # for a chunk of trials
  }


def trial_chunks(start: int, n: int, chunk: int):
  """(first, count, indices) over trials start..n-1 in chunks of exactly `chunk` indices, the
  last padded by repeating trial n - 1 (keep the first `count` results)."""
  for first in range(start, n, chunk):
    yield first, min(chunk, n - first), np.minimum(np.arange(first, first + chunk), n - 1)


def concat_outcomes(parts: list[dict[str, Any]]) -> dict[str, Any]:
  parts = [p for p in parts if p]
  return jax.tree.map(lambda *a: np.concatenate(a), *parts) if parts else {}


# ------------------------------------------------------------------------------------------ probe


def robot_probe(x: np.ndarray, hand: np.ndarray) -> np.ndarray:
  """(k,) R^2 of the least-squares linear probe (with intercept) from each keypoint x[:, j]
  (N, k, 3) to the fingertip position `hand` (N, 3), over the N frames given: how much of the
  robot's known position each keypoint follows."""
  N, k, _ = x.shape
  ss_tot = np.sum((hand - hand.mean(0)) ** 2)
  r2 = np.empty(k)
  for j in range(k):
    a = np.concatenate([x[:, j].astype(np.float64), np.ones((N, 1))], axis=1)
    coef, *_ = np.linalg.lstsq(a, hand.astype(np.float64), rcond=None)
    r2[j] = 1.0 - np.sum((hand - a @ coef) ** 2) / max(ss_tot, 1e-12)
  return r2


def probe_keypoints(
  env: Env, method: Method, cfg: MPCConfig, ds: store.Dataset, max_frames: int = 2000
) -> tuple[Method, dict[str, Any]]:
  """`method` with `object_keypoints` set to the keypoints whose `robot_probe` R^2 on (up to
  `max_frames` of) the dataset's training frames is at most `cfg.robot_r2`, and a record of the
  probe for the JSON. Learned keypoints come from encoding the frames' fixed images,
  oracle_keypoints' from the frames' joint positions."""
  idx = ds.split("train")
  idx = idx[np.linspace(0, len(idx) - 1, min(max_frames, len(idx))).round().astype(int)]
  hand = np.asarray(ds["hand_pos"][idx], np.float32)
  if method.name == "oracle_keypoints":
    keep = _keep_tracked(env, cfg)

    @jax.jit
    def fn(qs):  # the reset inside the jit: run eagerly, MJX's reset is a thousand small compiles
      state = env.reset(jax.random.PRNGKey(0))
      return jax.vmap(lambda q: env.tracked_positions(env.set_configuration(state, q).data))(qs)

    x = []
    for _, count, i in padded_chunks(len(idx), 256):
      x.append(np.asarray(fn(jnp.asarray(ds["qpos"][idx[i]])))[:count, keep])
    x = np.concatenate(x)
  else:
    from kpnerf_jax.train.dynamics import encode_dataset_images

    z = encode_dataset_images(method.encoder, ds, idx)
    k = (z.shape[1] - method.robot_dims) // 3
    x = z[:, : 3 * k].reshape(len(z), k, 3)
  r2 = robot_probe(x, hand)
  objects = tuple(int(j) for j in np.nonzero(r2 <= cfg.robot_r2)[0])
  record = {
    "frames": int(len(idx)),
    "split": "train",
    "threshold": cfg.robot_r2,
    "r2_to_hand": [float(v) for v in r2],
    "object_keypoints": list(objects),
  }
  if not objects:
    flag = "--cost-keypoints objects" if cfg.keypoints == "objects" else "--reach-weight"
    raise KpnerfError(
      f"{flag}: every keypoint of {method.name} follows the fingertip (probe R^2 "
      f"{', '.join(f'{v:.2f}' for v in r2)} > {cfg.robot_r2}); no object keypoint is left"
    )
  return dataclasses.replace(method, object_keypoints=objects), record


# ------------------------------------------------------------------------------------------ summary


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
    "goal_image_error_mean": float(np.mean(out["goal_image_error"])),
    "goal_image_error_max": float(np.max(out["goal_image_error"])),
  }
  if np.any(
    lat
  ):  # methods with a representation (learned, oracle_keypoints): eq. (9) at the states reached
    d["representation_cost_relative"] = [float(x) for x in (lat / first).mean(0)]
  return d


def protocol_record(method_name: str, cfg: MPCConfig) -> dict[str, Any]:
  """What the results JSON says of the protocol: its name (None: not a named one), the planner,
  the goal image and the cost, as they apply to `method_name`."""
  spec = METHODS[method_name]
  planned = method_name not in ("expert", "random")
  return {
    "name": protocol_of(cfg),
    "paper": protocol_of(cfg) == "paper" and spec.representation_cost,
    "planner": cfg.planner if planned else None,
    "goal_image": cfg.goal_image,
    "cost": cost_name(cfg)
    if spec.representation_cost
    else ("true" if method_name == "oracle" else None),
    # the read-out, for the methods that learn keypoints (the others have none to hold)
    "track": cfg.track if method_name in KEYPOINT_READERS else None,
  }


def summarise(env: Env, out: dict[str, Any]) -> dict[str, Any]:
  """The results of the outcomes `out` (stacked over trials): rates, intervals, errors."""
  final = out["final"]
  succ = np.asarray(final["success"], bool)
  n = len(succ)
  res: dict[str, Any] = {
    "trials": n,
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
  }
  if "success_strict" in final:
    s2 = np.asarray(final["success_strict"], bool)
    res["success_rate_strict"] = float(s2.mean())
    res["success_strict_ci95"] = wilson_interval(int(s2.sum()), n)
  res["error_unit"] = (
    "m (target block to goal)" if env.name == "block" else "rad (door angle to goal)"
  )
  return res


def _partial_path(out: pathlib.Path) -> pathlib.Path:
  return out.with_name(out.name + ".partial.npz")


def _flat(tree: dict[str, Any], prefix: str = "") -> dict[str, np.ndarray]:
  flat = {}
  for k, v in tree.items():
    if isinstance(v, dict):
      flat.update(_flat(v, f"{prefix}{k}/"))
    else:
      flat[prefix + k] = np.asarray(v)
  return flat


def _unflat(flat: dict[str, np.ndarray]) -> dict[str, Any]:
  tree: dict[str, Any] = {}
  for k, v in flat.items():
    *path, leaf = k.split("/")
    node = tree
    for p in path:
      node = node.setdefault(p, {})
    node[leaf] = v
  return tree


def _write_npz(path: pathlib.Path, arrays: dict[str, np.ndarray]) -> None:
  with atomic_path(path) as tmp:
    np.savez(tmp, **arrays)


# ------------------------------------------------------------------------------------------ evaluate


def evaluate_mpc(
  env_name: str,
  method_name: str,
  cfg: MPCConfig,
  data_dir: str | pathlib.Path,
  run: str | None = None,
  dyn: str | None = None,
  gif: str | pathlib.Path | None = None,
  out: str | pathlib.Path | None = None,
  chunk: int | None = None,
  resume: bool = False,
  gif_trial: int | str = 0,
) -> dict[str, Any]:
  """Success rates and errors of `cfg.trials` closed-loop trials of one method on one task.

  `data_dir` is a dataset of the task (any views): it fixes the image size and the renderer
  settings the encoder was trained on, and its training frames feed the robot probe. With `out`
  the results JSON is written there; a SIGTERM or SIGINT then ends the run after the chunk of
  `chunk` trials in flight, writes the trials done (JSON marked "interrupted", their outcomes in
  OUT.partial.npz) and raises `Interrupted`; `resume` continues such a file, and gives what an
  uninterrupted run would. The GIF shows trial `gif_trial` ("success": the first that succeeded,
  trial 0 where none did), recorded as "gif_trial"."""
  check_method_options(method_name, cfg)  # before anything is loaded
  if gif_trial != "success" and not 0 <= int(gif_trial) < cfg.trials:
    raise KpnerfError(f"--gif-trial {gif_trial} is not one of the {cfg.trials} trials")
  if chunk is not None and chunk <= 0:
    raise KpnerfError(f"--chunk must be positive, got {chunk}")
  if resume and out is None:
    raise KpnerfError("--resume needs --out")
  ds = store.load(data_dir, verify=False)
  if ds.meta["config"]["env"] != env_name:
    raise KpnerfError(f"--env {env_name} but {data_dir} holds the {ds.meta['config']['env']} task")
  env = make_env(env_name)
  method = load_method(method_name, run, dyn, ds)
  check_method_options(method_name, cfg, method.keypoints)
  size = int(ds.meta["image_size"])
  render_cfg = from_dict(RenderConfig, ds.meta["config"]["render"])
  head: dict[str, Any] = {
    "task": env_name,
    "method": method_name,
    "run": run,
    "dyn": dyn,
    "dyn_step": method.dyn_step,
    "data": str(data_dir),
    "steps": cfg.steps,
    "config": to_dict(cfg),
    "protocol": protocol_record(method_name, cfg),
  }
  if (
    METHODS[method_name].representation_cost
    and method.keypoints
    and method.object_keypoints is None  # oracle_keypoints_dyn's are all objects'
    and (cfg.keypoints == "objects" or cfg.reach_weight)
  ):
    method, head["robot_probe"] = probe_keypoints(env, method, cfg, ds)
  from kpnerf_jax.eval.render_eval import SURE_GATES

  if cfg.track in SURE_GATES and method.read is not None:  # the sure gate's reference
    method = dataclasses.replace(method, spread_ref=sure_reference(method, data_dir))
    head["track_reference_spread"] = method.spread_ref.tolist()
  out = None if out is None else pathlib.Path(out)
  prior, timing0 = {}, {"compile_s": 0.0, "run_s": 0.0, "chunks": 0}
  if resume:
    prior, timing0, chunk = _load_partial(out, head, chunk)
  done = len(prior["initial_error"]) if prior else 0
  stop = StopSignals()
  with stop:
    new, timing = run_trials(
      env, method, cfg, size, render_cfg, chunk=chunk, start=done, stop=lambda: stop.requested
    )
  outcomes = concat_outcomes([prior, new])
  n_done = len(outcomes["initial_error"])
  timing = {k: timing0[k] + timing[k] for k in ("compile_s", "run_s", "chunks")}
  timing["s_per_control_step"] = timing["run_s"] / cfg.steps / max(1, timing["chunks"])
  res = {"provenance": provenance(), **head, "chunk": chunk, **summarise(env, outcomes), **timing}
  if n_done < cfg.trials:
    what = f"after {n_done} of {cfg.trials} trials"
    if out is None:
      raise stop.interrupted(what)
    res.update(interrupted=True, trials_done=n_done)
    _write_npz(_partial_path(out), _flat(outcomes))
    write_json(out, res)
    raise stop.interrupted(
      f"{what}; wrote the partial results to {out}", "rerun with --resume to continue"
    )
  if stop.requested:  # the signal came while the last chunk ran: every trial is done
    what = f"after all {cfg.trials} trials"
    if out is None:
      raise stop.interrupted(what)
    write_json(out, res)
    _partial_path(out).unlink(missing_ok=True)
    raise stop.interrupted(f"{what}; wrote the results to {out}", "the GIF was not made")
  if gif:
    trial = gif_trial
    if trial == "success":  # the first trial that succeeded, trial 0 where none did
      won = np.flatnonzero(np.asarray(outcomes["final"]["success"]))
      trial = int(won[0]) if len(won) else 0
    _write_gif(env, method, outcomes, size, render_cfg, ds, gif, int(trial))
    res.update(gif=str(gif), gif_trial=int(trial))
  if out is not None:
    write_json(out, res)
    _partial_path(out).unlink(missing_ok=True)
  return res


def _load_partial(out: pathlib.Path, head: dict[str, Any], chunk: int | None):
  """The outcomes and timing of an interrupted run at `out`, checked against this run's `head`;
  the chunk it ran with unless `chunk` is given."""
  import json

  part = _partial_path(out)
  if not out.exists():
    raise KpnerfError(f"--resume: {out} does not exist; nothing to resume")
  try:
    saved = json.loads(out.read_text())
  except (OSError, ValueError) as e:
    raise KpnerfError(f"--resume: {out} is not a results JSON ({e})") from None
  if not saved.get("interrupted"):
    raise KpnerfError(f"--resume: {out} holds a finished run, not an interrupted one")
  for key in ("task", "method", "run", "dyn", "data", "config"):
    if saved.get(key) != json.loads(json.dumps(head[key])):
      raise KpnerfError(f"--resume: the run in {out} differs from this one ({key})")
  if not part.exists():
    raise KpnerfError(f"--resume: {part}, the partial outcomes, is missing")
  with np.load(part) as z:
    prior = _unflat({k: z[k] for k in z.files})
  if len(prior["initial_error"]) != saved.get("trials_done"):
    raise KpnerfError(f"--resume: {part} does not hold the {saved.get('trials_done')} trials done")
  timing = {k: saved.get(k, 0) for k in ("compile_s", "run_s", "chunks")}
  return prior, timing, chunk or saved.get("chunk")


# ------------------------------------------------------------------------------------------ GIF


def rollout_views(
  env: Env,
  method: Method,
  out: dict[str, Any],
  size: int,
  render_cfg: RenderConfig,
  ds: store.Dataset,
  trial: int = 0,
  side_offset: tuple[float, float, float] = (0.5, -0.4, 0.45),
) -> dict[str, Any]:
  """The pictures of a Figure-6-style rollout of one trial, rendered: the fixed-camera observation
  at each step (T, S, S, 3) uint8; a view from another camera (the field's render of each step's
  z, with its keypoints projected, for KP-NeRF and NeRF; the simulator's picture otherwise, with
  the true tracked positions marked for oracle_keypoints); the goal image (S, S, 3) uint8 (with
  oracle_keypoints' goal positions marked); marks as pixel coordinates (n, 2) per picture."""
  from kpnerf_jax.config import CameraConfig
  from kpnerf_jax.data.rollout import make_frame_renderer
  from kpnerf_jax.envs.camera import Camera, camera_to_world, intrinsics, look_at, project
  from kpnerf_jax.eval.render_eval import geom_poses_from_qpos, make_chunk_renderer, render_image
  from kpnerf_jax.models.scene import KEYPOINT_MODELS

  qpos = np.concatenate([out["qpos0"][trial][None], out["traj"]["qpos"][trial]])
  xpos, xmat = geom_poses_from_qpos(env, qpos)
  draw = make_frame_renderer(raycaster(env, render_cfg), size)
  cam_f = fixed_camera(env)
  cam_cfg = from_dict(CameraConfig, ds.meta["config"]["camera"])
  centre = np.asarray(cam_cfg.center, np.float32)
  side_pos = jnp.asarray(centre + np.asarray(side_offset, np.float32))[None]  # front right, above
  cam_side = Camera(
    pos=side_pos,
    xmat=look_at(side_pos[0], jnp.asarray(centre))[None],
    fovy=jnp.full((1,), cam_cfg.fovy_deg, jnp.float32),
  )
  T = len(qpos)
  batch = lambda cam: jax.tree.map(lambda a: jnp.broadcast_to(a, (T,) + a.shape[1:]), cam)
  poses = GeomPoses(xpos=jnp.asarray(xpos), xmat=jnp.asarray(xmat))
  fixed = np.asarray(
    draw(poses, jax.tree.map(lambda a: jnp.broadcast_to(a, (T,) + a.shape), cam_f))[0]
  )
  side = np.asarray(draw(poses, batch(cam_side))[0])
  K_m = jnp.asarray(
    intrinsics(float(ds.meta["config"]["camera"]["fovy_deg"]), size, size, np), jnp.float32
  )
  c2w = camera_to_world(jax.tree.map(lambda a: a[0], cam_side))
  zs = np.asarray(out["traj"]["z"][trial])
  z_of = lambda t: zs[min(t, len(zs) - 1)]  # the encoding of observation t (the last one: of t - 1)
  goal = (np.clip(out["goal_image"][trial], 0, 1) * 255).astype(np.uint8)
  views, marks, goal_marks = side, None, None
  enc = method.encoder
  scene = getattr(enc, "scene", None)
  uv_of = lambda p, K, c: np.asarray(project(jnp.asarray(p.reshape(-1, 3)), K, c)[0])
  if method.name == "oracle_keypoints":  # z is the tracked geoms' world positions
    K_f = jnp.asarray(intrinsics(float(cam_f.fovy), size, size, np), jnp.float32)
    goal_marks = uv_of(np.asarray(out["z_goal"][trial]), K_f, camera_to_world(cam_f))
    marks = np.stack([uv_of(z_of(t), K_m, c2w) for t in range(T)])
  elif scene is not None:
    from kpnerf_jax.train.dynamics import condition

    chunk = make_chunk_renderer(scene)
    views = np.stack(
      [
        (
          np.clip(
            render_image(
              chunk, enc.params, condition(scene, jnp.asarray(z_of(t))), K_m, c2w, size, 4096
            ),
            0,
            1,
          )
          * 255
        ).astype(np.uint8)
        for t in range(T)
      ]
    )
    if scene.cfg.model in KEYPOINT_MODELS:
      k = (zs.shape[-1] - method.robot_dims) // 3
      marks = np.stack([uv_of(z_of(t)[: 3 * k], K_m, c2w) for t in range(T)])
  return {
    "observations": fixed,
    "views": views,
    "goal": goal,
    "view_marks": marks,
    "goal_marks": goal_marks,
  }


def _write_gif(env, method, out, size, render_cfg, ds, path, trial: int = 0) -> None:
  from kpnerf_jax.eval.figures import rollout_gif

  rollout_gif(**rollout_views(env, method, out, size, render_cfg, ds, trial=trial), path=path)
