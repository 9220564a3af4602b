"""Would a depth camera fix the keypoints' depth? A trained run's keypoints lifted by true depth.

For every frame of a dataset: the run's learned keypoints (their pixels from its heatmaps) are
lifted to 3-D by the simulator's depth image, as an RGB-D camera would give it (the depth under
each heatmap, its expectation at the map's resolution; robot pixels take the robot-free median
depth, as the mask_robot encoder sees the robot-free plate there; and the same over the heatmap's
mass on object pixels only, those nearer than the empty scene; and, with no depth at all, each
keypoint where its pixel's ray meets the horizontal plane at its own median height, as
`--keypoint-plane` places them), and scored beside the run's
own keypoints by the binding measure: the best displacement correlation per object over all
steps and while it moves, with the occlusion hold (`metrics.hold_covered`) and the change-gated
tracker (`metrics.track_changed`). Beside them, the moving steps' correlation in the image plane
and with each keypoint at the body's own depth (an oracle): how much of the gap is depth. A
diagnostic of keypoint binding (NOTES.md, "A depth camera"), not a trained variant: the field was
conditioned on the run's own keypoints.

  python experiments/diagnostics/depth_lift.py --run runs/bx6k/block/robot+chan+cover+rest@half+reach_seed0 \\
      --train-data data/bind_block64 --data data/bind_block64_s1 --out depth_lift.json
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


def lift(run: str, train_data: str, data: str) -> dict:
  import jax
  import jax.numpy as jnp
  import numpy as np

  from kpnerf_jax.config import RenderConfig
  from kpnerf_jax.data.rollout import fixed_camera
  from kpnerf_jax.envs.base import make_env
  from kpnerf_jax.envs.camera import project, ray_plane_depth, unproject
  from kpnerf_jax.envs.raycast import GeomPoses, raycaster
  from kpnerf_jax.eval import metrics
  from kpnerf_jax.eval.render_eval import encode_run_frames, geom_poses_from_qpos
  from kpnerf_jax.train.render import robot_pixels

  r = encode_run_frames(run, train_data, data, heatmaps=True)
  ds, K, c2w, enc = r.ds, r.K, r.c2w, r.enc
  env = make_env(ds.meta["config"]["env"])
  N, S = len(ds["episode"]), int(ds.meta["image_size"])
  xpos, xmat = geom_poses_from_qpos(env, ds["qpos"][:])
  rc, cam = raycaster(env, RenderConfig()), fixed_camera(env)
  render = jax.jit(jax.vmap(lambda p: rc.render(p, cam, S, S).depth))
  depth = np.concatenate(
    [
      np.asarray(
        render(GeomPoses(xpos=jnp.asarray(xpos[s : s + 64]), xmat=jnp.asarray(xmat[s : s + 64])))
      )
      for s in range(0, N, 64)
    ]
  )
  far = depth[np.isfinite(depth)].max()
  depth = np.where(np.isfinite(depth), depth, far)  # background: the farthest surface seen
  robot = robot_pixels(ds, np.arange(N))
  seen = np.nanmedian(np.where(robot, np.nan, depth), axis=0)  # all-nan where always covered
  plate_depth = np.where(np.isnan(seen), np.median(depth, axis=0), seen)
  depth = np.where(robot, plate_depth, depth)
  h, w = enc["heatmaps"].shape[1:3]
  pooled = depth.reshape(N, h, S // h, w, S // w).mean(axis=(2, 4))
  heat, uv = enc["heatmaps"], enc["uv"]
  up = lambda z: np.asarray(unproject(jnp.asarray(uv), jnp.asarray(z), K, c2w))
  z = np.einsum("nhwk,nhw->nk", heat, pooled)
  # the depth camera on the objects only: the heatmap's mass on pixels nearer than the empty
  # scene (each pixel's farthest depth over the frames) by 1 cm, where it has any
  near = depth < depth.max(axis=0) - 0.01
  cells = lambda a: a.reshape(N, h, S // h, w, S // w).mean(axis=(2, 4))
  obj, obj_depth = cells(near), cells(near * depth)  # per map cell: object share, its depth sum
  on_obj = np.einsum("nhwk,nhw->nk", heat, obj)
  z_obj = np.where(
    on_obj > 1e-3, np.einsum("nhwk,nhw->nk", heat, obj_depth) / np.maximum(on_obj, 1e-9), z
  )
  names, gid = list(env.tracked), env.tracked_geoms
  bodies, episode = xpos[:, gid], np.asarray(ds["episode"][:])
  images = np.asarray(ds["fixed_rgb"][:])
  # where depth is the whole story: the moving steps' correlation in the image plane (keypoint
  # pixels against the body's projected pixels), and in 3-D with each keypoint at the body's own
  # depth (an oracle, per body)
  same = episode[1:] == episode[:-1]
  diff = lambda a: (a[1:] - a[:-1])[same]
  body_uv, body_z = (np.asarray(a) for a in project(jnp.asarray(bodies), K, c2w))
  moving_steps = {}
  for b, n in enumerate(names):
    if n == "hand":
      continue
    mov = np.linalg.norm(diff(bodies)[:, b], axis=-1) > metrics.MOVING_STEP
    oracle = up(np.repeat(body_z[:, b : b + 1], uv.shape[1], axis=1))
    moving_steps[n] = {
      "image_plane": float(metrics._corr(diff(uv)[mov], diff(body_uv)[mov, b]).max()),
      "body_depth": float(metrics._corr(diff(oracle)[mov], diff(bodies)[mov, b]).max()),
    }
  out = {"moving_steps": moving_steps}
  # planar keypoints without retraining: each keypoint where its pixel's ray meets the horizontal
  # plane at its own median height over the frames (what --keypoint-plane trains with)
  height = np.median(np.asarray(enc["keypoints"])[..., 2], axis=0)
  planar = up(np.asarray(ray_plane_depth(jnp.asarray(uv), jnp.asarray(height), K, c2w)))
  for label, kp in (
    ("own", enc["keypoints"]),
    ("depth_camera", up(z)),
    ("depth_camera_objects", up(z_obj)),
    ("plane", planar),
  ):
    held = metrics.hold_covered(kp, enc["uv"], robot, episode)[0]
    tracked = metrics.track_changed(kp, enc["uv"], images, robot, episode)[0]
    scores = {}
    for what, k in (("as_is", kp), ("held", held), ("tracked", tracked)):
      b = metrics.keypoint_binding(k, bodies, episode, names)
      scores[what] = {
        n: {"corr": b["best_corr_per_body"][n], "while_moving": b["while_moving"][n]["best_corr"]}
        for n in names
        if n != "hand"
      }
    out[label] = scores
  return {"run": repo_relative(run), "run_step": r.step, "data": repo_relative(data), **out}


def _main(argv=None) -> None:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--run", required=True, help="a train-render run of a keypoint model")
  p.add_argument("--train-data", required=True, help="the run's training data")
  p.add_argument("--data", required=True, help="the frames to score (another dataset of the task)")
  p.add_argument("--out", required=True, help="results JSON")
  args = p.parse_args(argv)
  res = lift(args.run, args.train_data, args.data)
  res["command"] = command_line("experiments/diagnostics/depth_lift.py", list(argv or sys.argv[1:]))
  res["provenance"] = provenance()
  write_json(pathlib.Path(args.out), res)
  print("moving steps:", res["moving_steps"])
  for label in ("own", "depth_camera", "depth_camera_objects", "plane"):
    print(
      label,
      "; ".join(
        f"{what}: "
        + ", ".join(f"{n} {v['corr']:.2f} ({v['while_moving']:.2f} moving)" for n, v in s.items())
        for what, s in res[label].items()
      ),
    )


def main(argv=None) -> int:
  enable_compilation_cache()
  return exit_status("depth_lift", _main, argv)


if __name__ == "__main__":
  end_process(main())
