"""The environment core: `State`, reset and step on one unbatched scene, and the registry.

An `Env` holds the static model (MuJoCo and MJX) and the task's ids, found once. Its methods
are pure functions of arrays: `jax.jit(env.step)`, `jax.vmap(env.reset)` and `lax.scan` over
`env.step` all work. The action is a fingertip displacement in [-1, 1]^3, scaled by
`max_delta` (2 cm) per axis and added to the position controller's set point, which is then
clipped to the workspace; `frame_skip` physics steps follow, as a `lax.scan`.
"""

from __future__ import annotations

import abc
import functools
import pathlib
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from kpnerf_jax._mjx import mjx, mujoco
from kpnerf_jax._util import full_precision
from kpnerf_jax.config import EnvConfig, env_config

SCENES = pathlib.Path(__file__).parent / "scenes"


def full_precision_methods(cls: type) -> type:
  """`cls` with every method it defines (not dunders, not abstract ones) traced at full float32
  matmul precision (`_util.full_precision`): its physics and geometry stay exact on GPUs that
  default to TensorFloat32."""
  for name, fn in list(vars(cls).items()):
    if (
      callable(fn)
      and not isinstance(fn, type)
      and not name.startswith("__")
      and not getattr(fn, "__isabstractmethod__", False)
    ):
      setattr(cls, name, full_precision(fn))
  return cls


class PushPlan(NamedTuple):
  """The scripted push from a state (`Env.push_plan`): whether the hand is `ready` () to push the
  object towards the goal; where it heads until it is (`approach` (3,), on a path round the
  objects) and while it is (`push` (3,)); `to_go` () the length of that path still to go (0 once
  ready), which falls as the hand follows it, waypoint switches included."""

  ready: jax.Array
  approach: jax.Array
  push: jax.Array
  to_go: jax.Array


@struct.dataclass
class State:
  """One scene: the MJX data, the controller's set point and the task's ground truth."""

  data: Any  # mjx.Data
  setpoint: jax.Array  # (3,) commanded fingertip position
  truth: dict[str, jax.Array]  # hand_pos (3,), and block_pos/block_quat or door_angle
  t: jax.Array  # () int32 control steps since reset


class Env(abc.ABC):
  """A task on one scene. Subclasses fill in the initial state, the truth and the goals."""

  name: str = ""
  xml: str = ""
  # The moving geoms whose world positions stand for the scene's state: the bodies that the
  # keypoint-binding measure compares keypoints with, and the "keypoints" of the oracle_keypoints
  # MPC method.
  tracked: tuple[str, ...] = ()

  def __init_subclass__(cls, **kwargs: Any):
    super().__init_subclass__(**kwargs)
    full_precision_methods(cls)  # a task's own methods too (goals, aims, reach points)

  def __init__(self, cfg: EnvConfig):
    self.cfg = cfg
    self.mj_model = mujoco.MjModel.from_xml_path(str(SCENES / self.xml))
    self.mjx_model = mjx.put_model(self.mj_model, impl="jax")
    self._data0 = mjx.make_data(self.mjx_model, impl="jax")
    self.qpos0 = jnp.asarray(self.mj_model.qpos0, jnp.float32)
    self.hand_qadr = np.array(
      [self.mj_model.joint(n).qposadr[0] for n in ("hand_x", "hand_y", "hand_z")]
    )
    self.hand_dofadr = np.array(
      [self.mj_model.joint(n).dofadr[0] for n in ("hand_x", "hand_y", "hand_z")]
    )
    self.hand_low = jnp.asarray(cfg.hand_low, jnp.float32)
    self.hand_high = jnp.asarray(cfg.hand_high, jnp.float32)
    self.tracked_geoms = np.array([self.mj_model.geom(n).id for n in self.tracked], np.int32)

  # -- physics -----------------------------------------------------------------------------
  def _make_state(self, qpos: jax.Array, setpoint: jax.Array) -> State:
    data = self._data0.replace(qpos=qpos, ctrl=setpoint)
    data = mjx.forward(self.mjx_model, data)
    return State(data=data, setpoint=setpoint, truth=self.truth(data), t=jnp.zeros((), jnp.int32))

  def reset(self, key: jax.Array) -> State:
    """A random initial configuration (objects by the task, the hand in `hand_init_*`)."""
    k_hand, k_task = jax.random.split(key)
    hand = jax.random.uniform(
      k_hand,
      (3,),
      minval=jnp.asarray(self.cfg.hand_init_low),
      maxval=jnp.asarray(self.cfg.hand_init_high),
    )
    hand = jnp.clip(hand, self.hand_low, self.hand_high)  # starts inside the workspace
    qpos = self.initial_qpos(k_task).at[self.hand_qadr].set(hand)
    return self._make_state(qpos, hand)

  def step(self, state: State, action: jax.Array) -> State:
    """One control step: move the set point by `max_delta * clip(action)`, then simulate."""
    delta = self.cfg.max_delta * jnp.clip(action, -1.0, 1.0)
    setpoint = jnp.clip(state.setpoint + delta, self.hand_low, self.hand_high)
    data = state.data.replace(ctrl=setpoint)

    def physics(d, _):
      return mjx.step(self.mjx_model, d), None

    data, _ = jax.lax.scan(physics, data, None, length=self.cfg.frame_skip)
    return State(data=data, setpoint=setpoint, truth=self.truth(data), t=state.t + 1)

  def hand_pos(self, data: Any) -> jax.Array:
    return data.qpos[self.hand_qadr]

  def tracked_positions(self, data: Any) -> jax.Array:
    """World positions (len(tracked), 3) of the `tracked` geoms at `data.qpos`. Kinematics runs
    again: after `step`, `data.geom_xpos` still holds the poses from before the last substep."""
    return mjx.kinematics(self.mjx_model, data).geom_xpos[self.tracked_geoms]

  def tracked_positions_at(self, qpos: jax.Array) -> jax.Array:
    """`tracked_positions` at joint positions `qpos` (nq,) alone: kinematics from the model's
    initial data, no reset or state needed (vmap it over frames)."""
    return self.tracked_positions(self._data0.replace(qpos=qpos))

  def object_tracked(self) -> np.ndarray:
    """Indices into `tracked` of the objects' geoms: every tracked geom but the hand."""
    return np.array([i for i, n in enumerate(self.tracked) if n != "hand"], np.int32)

  def set_configuration(self, state: State, qpos: jax.Array) -> State:
    """`state` moved to joint positions `qpos`, at rest, with the set point on the hand."""
    hand = qpos[self.hand_qadr]
    return self._make_state(qpos, hand).replace(t=state.t)

  # -- the task ----------------------------------------------------------------------------
  @abc.abstractmethod
  def initial_qpos(self, key: jax.Array) -> jax.Array:
    """Joint positions of a random start, before the hand is placed."""

  @abc.abstractmethod
  def truth(self, data: Any) -> dict[str, jax.Array]:
    """The task's ground truth of `data` (hand position and object state)."""

  @abc.abstractmethod
  def sample_goal(self, key: jax.Array, state: State) -> jax.Array:
    """A reachable goal configuration from `state`."""

  @abc.abstractmethod
  def goal_state(self, state: State, goal: jax.Array, hand: jax.Array | None = None) -> State:
    """`state` placed in the goal configuration, to render a goal image; the hand at `hand`
    (a position), or at `home` when None."""

  @abc.abstractmethod
  def push_end_hand(self, state: State, goal: jax.Array) -> jax.Array:
    """Where the hand stands once it has moved the object from `state` to `goal`: the hand pose
    of a goal image that shows the end of a successful push (`MPCConfig.goal_hand='push_end'`)."""

  def _clip_hand(self, pos: jax.Array) -> jax.Array:
    return jnp.clip(pos, jnp.asarray(self.cfg.hand_low), jnp.asarray(self.cfg.hand_high))

  @abc.abstractmethod
  def success(self, state: State, goal: jax.Array) -> dict[str, jax.Array]:
    """{'success': bool, 'error': distance to the goal, ...} by the paper's criteria."""

  def reach_point(self, state: State) -> jax.Array:
    """Where the hand must go to act on the task's object (the oracle planner's shaping term)."""
    return state.truth["hand_pos"]

  @abc.abstractmethod
  def exploration_aims(self, key: jax.Array, state: State) -> tuple[jax.Array, jax.Array]:
    """(pre-push point, push-through point) for a directed push at a random object."""

  @abc.abstractmethod
  def push_plan(self, state: State, goal: jax.Array) -> PushPlan:
    """The exploration policy's directed push (`exploration_aims`) aimed at `goal`, as a pure
    function of the state (no phase to carry)."""

  def expert_target(self, state: State, goal: jax.Array) -> jax.Array:
    """Where the scripted expert's fingertip heads next (`push_plan`), inside the workspace. The
    expert steers its set point there (`control.mpc`, method `expert`); goal images of
    `goal_image='scripted'` are the last frame of its push."""
    plan = self.push_plan(state, goal)
    return self._clip_hand(jnp.where(plan.ready, plan.push, plan.approach))

  @abc.abstractmethod
  def moved(self, before: dict[str, jax.Array], after: dict[str, jax.Array]) -> jax.Array:
    """Whether an object moved between two truths (for the dataset's contact statistics)."""


full_precision_methods(Env)

_REGISTRY: dict[str, type[Env]] = {}


def register(cls: type[Env]) -> type[Env]:
  _REGISTRY[cls.name] = cls
  return cls


def make_env(name: str, preset: str = "tiny", **overrides: Any) -> Env:
  """The task `name` ('block' or 'door') with the `preset` config and overrides.

  Envs are cached by config, so jitted functions built around one are reused.
  """
  return _make_env(env_config(name, preset, **overrides))


@functools.lru_cache(maxsize=16)
def _make_env(cfg: EnvConfig) -> Env:
  return _REGISTRY[cfg.task](cfg)
