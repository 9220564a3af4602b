"""Frozen configuration dataclasses, each with two presets.

`tiny` runs on a laptop CPU in minutes (the demo and the tests use it); `paper` is the paper's
scale (Section III-A: 200 episodes x 50 steps = 10,000 multi-view pairs; Section III-B: 50,000
single-view frames), meant for a GPU. `resolve(cls, preset, **overrides)` builds one, refusing
unknown presets and fields with a one-line `KpnerfError`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

from kpnerf_jax.errors import KpnerfError

PRESETS = ("tiny", "paper")
TASKS = ("block", "door")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
  """A simulated task. The physics is the same at both presets."""

  task: str = "block"
  frame_skip: int = 10  # physics steps (5 ms each) per control step: 20 Hz control
  max_delta: float = 0.02  # metres of fingertip set-point motion per axis per control step
  # Fingertip workspace (x, y, z), metres; the set point is clipped to it.
  hand_low: tuple[float, float, float] = (-0.25, -0.25, 0.015)
  hand_high: tuple[float, float, float] = (0.25, 0.25, 0.25)
  # Initial fingertip position range.
  hand_init_low: tuple[float, float, float] = (-0.2, -0.2, 0.08)
  hand_init_high: tuple[float, float, float] = (0.2, 0.2, 0.2)
  home: tuple[float, float, float] = (0.0, -0.2, 0.2)  # hand pose in goal images
  # block: initial block centres in this square (x, y), at least `block_gap` apart.
  block_range: float = 0.15
  block_gap: float = 0.09
  # block: goals are the target block moved by this distance range, kept on the table.
  goal_dist: tuple[float, float] = (0.05, 0.15)
  goal_range: float = 0.2
  success_radius: float = 0.10  # paper: within 0.1 m
  success_radius_strict: float = 0.05  # Meta-World's push threshold
  # door: initial hinge angle range (radians, 0 = closed) and success tolerance.
  door_init: tuple[float, float] = (0.6, 1.3)
  door_tolerance: float = 0.1  # paper: within 0.1 rad
  door_goal_margin: float = 0.15  # goals are at least this much more closed than the start


@dataclasses.dataclass(frozen=True)
class CameraConfig:
  """The moving camera: a random pose on a spherical cap looking at the workspace centre."""

  center: tuple[float, float, float] = (0.0, 0.0, 0.06)
  radius: tuple[float, float] = (0.6, 0.85)
  elevation_deg: tuple[float, float] = (20.0, 70.0)
  azimuth_deg: tuple[float, float] = (-180.0, 180.0)
  fovy_deg: float = 45.0


@dataclasses.dataclass(frozen=True)
class RenderConfig:
  """The mjx.ray camera renderer."""

  shadows: bool = True
  background: tuple[float, float, float] = (0.78, 0.84, 0.92)
  chunk: int = 16  # frames rendered per jitted call when writing datasets


@dataclasses.dataclass(frozen=True)
class ExploreConfig:
  """The exploration policy: random segments, and directed pushes at the objects."""

  directed_prob: float = 0.6  # chance that a new segment is a directed push
  segment: tuple[int, int] = (4, 10)  # segment length range in control steps
  noise: float = 0.25  # action noise added to directed pushes
  gain: float = 1.5  # proportional gain towards the aim, in units of max_delta


@dataclasses.dataclass(frozen=True)
class DataConfig:
  """`kpnerf data`: batched MJX rollouts rendered to a dataset on disk."""

  env: str = "block"
  views: str = "multi"  # multi: fixed + moving camera per frame; single: fixed only
  episodes: int = 6
  steps: int = 12
  size: int = 32
  seed: int = 0
  val_fraction: float = 0.1
  test_fraction: float = 0.1
  camera: CameraConfig = CameraConfig()
  render: RenderConfig = RenderConfig()
  explore: ExploreConfig = ExploreConfig()


DATA_PRESETS: dict[str, dict[str, Any]] = {
    "tiny": dict(episodes=6, steps=12, size=32),
    # 200 x 50 = 10,000 multi-view pairs (Sec. III-A); single-view: 1,000 x 50 = 50,000 frames.
    "paper": dict(episodes=200, steps=50, size=128, render=RenderConfig(chunk=256)),
}
PAPER_SINGLE_VIEW_EPISODES = 1000

MIN_SIZE, MAX_SIZE = 16, 512


T = TypeVar("T")


def _check_preset(preset: str) -> None:
  if preset not in PRESETS:
    raise KpnerfError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")


def check_task(task: str) -> None:
  if task not in TASKS:
    raise KpnerfError(f"unknown task {task!r}; choose one of {', '.join(TASKS)}")


def replace(cfg: T, **overrides: Any) -> T:
  """`dataclasses.replace` that skips `None` values and names unknown fields in one line."""
  fields = {f.name for f in dataclasses.fields(cfg)}  # type: ignore[arg-type]
  unknown = sorted(set(overrides) - fields)
  if unknown:
    raise KpnerfError(f"unknown {type(cfg).__name__} field(s): {', '.join(unknown)}")
  return dataclasses.replace(cfg, **{k: v for k, v in overrides.items() if v is not None})  # type: ignore[type-var]


def env_config(task: str, preset: str = "tiny", **overrides: Any) -> EnvConfig:
  check_task(task)
  _check_preset(preset)
  cfg = EnvConfig(task=task)
  if task == "door":
    # The hand stays in front of the door frame (y = 0.16) and above the door's bottom edge.
    cfg = dataclasses.replace(cfg, hand_high=(0.25, 0.1, 0.25), hand_low=(-0.25, -0.25, 0.03))
  return replace(cfg, **overrides)


def data_config(env: str, preset: str = "tiny", views: str = "multi", **overrides: Any) -> DataConfig:
  """The dataset config of `preset`, with overrides; validated."""
  check_task(env)
  _check_preset(preset)
  if views not in ("multi", "single"):
    raise KpnerfError(f"unknown views {views!r}; choose multi or single")
  base = dict(DATA_PRESETS[preset])
  if preset == "paper" and views == "single":
    base["episodes"] = PAPER_SINGLE_VIEW_EPISODES
  cfg = replace(DataConfig(env=env, views=views, **base), **overrides)
  for name in ("episodes", "steps"):
    if getattr(cfg, name) <= 0:
      raise KpnerfError(f"--{name} must be positive, got {getattr(cfg, name)}")
  if not (MIN_SIZE <= cfg.size <= MAX_SIZE) or cfg.size % 8:
    raise KpnerfError(
        f"unsupported image size {cfg.size}; use a multiple of 8 from {MIN_SIZE} to {MAX_SIZE}")
  if cfg.seed < 0:
    raise KpnerfError(f"--seed must be non-negative, got {cfg.seed}")
  if cfg.render.chunk <= 0:
    raise KpnerfError(f"render chunk must be positive, got {cfg.render.chunk}")
  return cfg


def to_dict(cfg: Any) -> dict[str, Any]:
  """A JSON-ready dict of a (nested) config dataclass."""
  return dataclasses.asdict(cfg)
