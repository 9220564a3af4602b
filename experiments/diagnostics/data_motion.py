"""Does the exploration policy move the objects enough? Body motion in a dataset's episodes.

Replays the exploration rollouts of a dataset config (states only, no images: the same
`batched_rollout` and key that `kpnerf data` uses) and reports, per moving body, how far it
travels within an episode, how often it moves, and how much its position varies over all
frames: a check of the data before blaming the model for keypoints that do not follow the blocks
(NOTES.md, "Does the data move the objects?"). A one-off diagnostic, run from the repository root:

  python experiments/diagnostics/data_motion.py --preset paper --out experiments/results/data/data_motion.json
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from kpnerf_jax import config
from kpnerf_jax._util import enable_compilation_cache, provenance, write_json
from kpnerf_jax.data.rollout import batched_rollout
from kpnerf_jax.envs import make_env
from kpnerf_jax.errors import end_process, exit_status


def bodies(truth: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
  """Named (E, T, d) tracks of the moving bodies: positions (block_pos (E, T, 2, 3) split into
  the target and the other block) and the door's hinge angle; orientations are left out."""
  out = {}
  for k, v in truth.items():
    v = np.asarray(v)
    if k == "block_pos":
      out["block_target"], out["block_other"] = v[:, :, 0], v[:, :, 1]
    elif k.endswith("_pos"):
      out[k.removesuffix("_pos")] = v
    elif k == "door_angle":
      out[k] = v[..., None]
  return out


def motion(track: np.ndarray, step_eps: float, episode_eps: float, unit: str) -> dict[str, float]:
  """Statistics of one (E, T, d) track: a step moves it by more than `step_eps`, an episode
  changes it by more than `episode_eps` (net, first to last frame)."""
  travel = np.linalg.norm(track[:, -1] - track[:, 0], axis=-1)
  step = np.linalg.norm(np.diff(track, axis=1), axis=-1)
  return {
    "unit": unit,
    "episode_net_change_mean": float(travel.mean()),
    "episode_threshold": episode_eps,
    "episodes_changed_fraction": float((travel > episode_eps).mean()),
    "step_threshold": step_eps,
    "steps_moving_fraction": float((step > step_eps).mean()),
    "within_episode_std": float(np.linalg.norm(track.std(axis=1), axis=-1).mean()),
    "over_all_frames_std": float(np.linalg.norm(track.reshape(-1, track.shape[-1]).std(0))),
  }


def _main(argv=None) -> None:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--preset", default="tiny", help="dataset preset (tiny or paper)")
  p.add_argument("--views", default="multi", help="multi or single (their seeds differ)")
  p.add_argument("--tasks", nargs="+", default=["block", "door"])
  p.add_argument("--episodes", type=int, help="episodes to replay (default: the preset's)")
  p.add_argument("--out", required=True, help="JSON path")
  args = p.parse_args(argv)
  result = {"preset": args.preset, "views": args.views, "provenance": provenance(), "tasks": {}}
  for task in args.tasks:
    over = {} if args.episodes is None else {"episodes": args.episodes}
    cfg = config.data_config(task, args.preset, args.views, **over)
    t0 = time.time()
    frames = batched_rollout(
      make_env(task), cfg.explore, jax.random.PRNGKey(cfg.seed), cfg.episodes, cfg.steps
    )
    frames = jax.tree.map(np.asarray, frames)
    # 1 mm a step, 2 cm an episode for positions; 0.01 and 0.1 rad for the door's hinge.
    rows = {
      name: motion(track, *((0.01, 0.1, "rad") if name == "door_angle" else (1e-3, 0.02, "m")))
      for name, track in bodies(frames.truth).items()
    }
    result["tasks"][task] = {
      "episodes": cfg.episodes,
      "steps": cfg.steps,
      "seed": cfg.seed,
      "frames_with_motion": float(frames.moved.mean()),
      "bodies": rows,
      "seconds": round(time.time() - t0, 1),
    }
    print(
      task,
      {n: round(r["episode_net_change_mean"], 3) for n, r in rows.items()},
      f"moving frames {frames.moved.mean():.2f}",
    )
  write_json(args.out, result)


def main(argv=None) -> int:
  enable_compilation_cache()
  return exit_status("data_motion", _main, argv)


if __name__ == "__main__":
  end_process(main())
