"""Where does a keypoint leave its block? The jumps of each object's best keypoint, and the heatmap.

For every frame of a dataset: a trained run's learned keypoints, the change-gated tracker over them
(`metrics.track_changed` at `render_eval.TRACK`, as eval-render scores it), and per moving object
the keypoint that follows it best once tracked. A jump is a step of that keypoint of more than
`--jump` cm and more than twice the object's own step plus 1 cm: the object did not carry it. Each
jump is listed with the keypoint's heatmap spread before and at it (`encoder.heatmap_spread`: 0 for
a delta, 0.408 uniform), whether the robot covers the keypoint's pixel, whether the robot is
within 3 pixels of it, and whether the tracker took it. Beside them, a post-hoc check: the
tracker run on keypoints held wherever their heatmap's spread exceeds a factor times that
keypoint's median spread over the frames (a keypoint unsure of where it is keeps its last sure
position), scored by the binding measure. A diagnostic of keypoint binding (NOTES.md, "Where the
other block is lost"), not a trained variant.

  python experiments/diagnostics/jumps.py --run runs/pk0/block/robot+chan+cover+rest@half+reach+plane+k10_seed0 \\
      --train-data data/bind_block64 --data data/bind_block64_s1 --out jumps.json
"""

from __future__ import annotations

import argparse
import pathlib
import sys

from kpnerf_jax._util import (
  command_line,
  enable_compilation_cache,
  provenance,
  repo_relative,
  write_json,
)
from kpnerf_jax.errors import end_process, exit_status

FACTORS = (2.0, 3.0)  # the post-hoc gate's spread factors


def hold_unsure(kp, uv, spread, episode, factor: float):
  """Keypoints (N, k, 3) and pixels uv (N, k, 2) held, within runs of equal `episode` (N,),
  wherever a keypoint's heatmap spread (N, k) exceeds `factor` times its median over the frames."""
  import numpy as np

  from kpnerf_jax.eval.metrics import hold_where, unsure_where

  unsure = unsure_where(spread, np.median(spread, axis=0), factor)
  return hold_where(kp, unsure, episode), hold_where(uv, unsure, episode)


def jumps(run: str, train_data: str, data: str, jump_cm: float = 2.5) -> dict:
  import numpy as np

  from kpnerf_jax.envs.base import make_env
  from kpnerf_jax.eval import metrics, render_eval
  from kpnerf_jax.train.render import robot_pixels

  r = render_eval.encode_run_frames(run, train_data, data)
  ds, enc = r.ds, r.enc
  env = make_env(ds.meta["config"]["env"])
  names, gid = list(env.tracked), env.tracked_geoms
  N = len(ds["episode"])
  idx = np.arange(N)
  kp, uv, spread = (np.asarray(enc[k]) for k in ("keypoints", "uv", "spread"))
  bodies = render_eval.geom_poses_from_qpos(env, ds["qpos"][idx])[0][:, gid]
  ep = np.asarray(ds["episode"])
  robot = robot_pixels(ds, idx)
  images = np.asarray(ds["fixed_rgb"])
  tracked, took = metrics.track_changed(kp, uv, images, robot, ep, *render_eval.TRACK)
  H, W = robot.shape[1:]
  u, v = metrics.pixel_of(uv, H, W)
  covered = robot[idx[:, None], v, u]
  near = metrics.dilate(robot, 3)[idx[:, None], v, u]
  corr = lambda k: metrics.keypoint_binding(k, bodies, ep, names)
  b_tracked = corr(tracked)
  objects = {}
  for i, name in enumerate(names):
    if name == "hand":
      continue
    j = int(np.argmax([row["corr"][name] for row in b_tracked["keypoints"]]))
    rows = []
    for t in range(1, N):
      if ep[t] != ep[t - 1]:
        continue
      step_kp = 100 * float(np.linalg.norm(kp[t, j] - kp[t - 1, j]))
      step_body = 100 * float(np.linalg.norm(bodies[t, i] - bodies[t - 1, i]))
      if step_kp > jump_cm and step_kp > 2 * step_body + 1:
        rows.append(
          {
            "frame": t,
            "episode": int(ep[t]),
            "step_cm": step_kp,
            "object_step_cm": step_body,
            "spread_before": float(spread[t - 1, j]),
            "spread": float(spread[t, j]),
            "covered": bool(covered[t, j]),
            "robot_within_3px": bool(near[t, j]),
            "tracker_took": bool(took[t, j]),
          }
        )
    sp = np.delete(spread[:, j], [r["frame"] for r in rows])
    objects[name] = {
      "keypoint": j,
      "median_spread": float(np.median(spread[:, j])),
      "median_spread_off_jumps": float(np.median(sp)) if sp.size else None,
      "jumps": rows,
      "jumps_tracker_took": sum(r["tracker_took"] for r in rows),
    }
  gated = {}
  for f in FACTORS:
    held_kp, held_uv = hold_unsure(kp, uv, spread, ep, f)
    gated[str(f)] = corr(
      metrics.track_changed(held_kp, held_uv, images, robot, ep, *render_eval.TRACK)[0]
    )["best_corr_per_body"]
  return {
    "run": repo_relative(run),
    "run_step": r.step,
    "data": repo_relative(data),
    "jump_cm": jump_cm,
    "objects": objects,
    "best_corr": {
      "per_frame": corr(kp)["best_corr_per_body"],
      "tracked": b_tracked["best_corr_per_body"],
      **{f"unsure_held_x{f}+tracked": g for f, g in gated.items()},
    },
  }


def _main(argv=None) -> None:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--run", required=True, help="a train-render run of a keypoint model")
  p.add_argument("--train-data", required=True, help="the run's training data")
  p.add_argument("--data", required=True, help="the frames to score (another dataset of the task)")
  p.add_argument("--jump", type=float, default=2.5, help="a jump's least step in cm (2.5)")
  p.add_argument("--out", required=True, help="results JSON")
  args = p.parse_args(argv)
  res = jumps(args.run, args.train_data, args.data, args.jump)
  res["command"] = command_line("experiments/diagnostics/jumps.py", list(argv or sys.argv[1:]))
  res["provenance"] = provenance()
  write_json(pathlib.Path(args.out), res)
  for name, o in res["objects"].items():
    spread = [f"{r['spread_before']:.2f}->{r['spread']:.2f}" for r in o["jumps"]]
    print(
      f"{name}: keypoint {o['keypoint']}, median spread {o['median_spread']:.3f}, "
      f"{len(o['jumps'])} jumps ({o['jumps_tracker_took']} taken by the tracker), "
      f"covered {sum(r['covered'] for r in o['jumps'])}, robot within 3 px "
      f"{sum(r['robot_within_3px'] for r in o['jumps'])}; spread {' '.join(spread)}"
    )
  for what, c in res["best_corr"].items():
    print(what, ", ".join(f"{n} {v:.2f}" for n, v in c.items() if n != "hand"))


def main(argv=None) -> int:
  enable_compilation_cache()
  return exit_status("jumps", _main, argv)


if __name__ == "__main__":
  end_process(main())
