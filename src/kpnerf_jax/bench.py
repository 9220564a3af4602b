"""Benchmarks: batched env-steps/s and rendered frames/s on whatever device JAX sees."""

from __future__ import annotations

import platform
import sys
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from kpnerf_jax.data.generate import package_versions
from kpnerf_jax.data.rollout import make_frame_renderer, moving_cameras
from kpnerf_jax.config import CameraConfig, RenderConfig
from kpnerf_jax.envs.base import make_env
from kpnerf_jax.envs.raycast import GeomPoses, raycaster as make_raycaster


def _time(fn: Callable[[], Any], repeats: int) -> float:
  """Best-of-`repeats` seconds of `fn()` after one warm-up (compile) call."""
  jax.block_until_ready(fn())
  best = float("inf")
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    best = min(best, time.perf_counter() - t0)
  return best


def device_info() -> dict[str, Any]:
  dev = jax.devices()[0]
  return {
    "platform": dev.platform,
    "device_kind": dev.device_kind,
    "device_count": jax.device_count(),
    "host": platform.machine(),
    "python": sys.version.split()[0],
    "packages": package_versions(),
  }


def bench_sim(
  tasks=("block", "door"),
  batches=(1, 16, 64),
  render_batches=(1, 16),
  sizes=(64, 128),
  steps: int = 20,
  repeats: int = 3,
  log: Callable[[str], None] = print,
) -> dict[str, Any]:
  """env-steps/s of `vmap(env.step)` scanned over `steps` control steps, and frames/s of
  `vmap(render)` over moving-camera views of as many different scenes."""
  results: dict[str, Any] = {
    "device": device_info(),
    "steps_per_call": steps,
    "repeats": repeats,
    "shadow_rays": RenderConfig().shadows,
    "sim": [],
    "render": [],
  }
  for task in tasks:
    env = make_env(task)
    raycaster = make_raycaster(env, RenderConfig())
    for b in batches:
      keys = jax.random.split(jax.random.PRNGKey(0), b)
      states = jax.jit(jax.vmap(env.reset))(keys)
      actions = jax.random.uniform(jax.random.PRNGKey(1), (steps, b, 3), minval=-1, maxval=1)

      @jax.jit
      def run(s, a):
        return jax.lax.scan(lambda s, a_t: (jax.vmap(env.step)(s, a_t), None), s, a)[0]

      sec = _time(lambda: run(states, actions), repeats)
      row = {
        "task": task,
        "batch": b,
        "env_steps_per_s": b * steps / sec,
        "physics_steps_per_s": b * steps * env.cfg.frame_skip / sec,
      }
      results["sim"].append(row)
      log(
        f"sim    {task:5s} batch {b:5d}: {row['env_steps_per_s']:12,.0f} env-steps/s "
        f"({row['physics_steps_per_s']:,.0f} physics steps/s)"
      )
    for b in render_batches:
      keys = jax.random.split(jax.random.PRNGKey(0), b)
      poses = GeomPoses.of(jax.jit(jax.vmap(env.reset))(keys).data)
      cams = moving_cameras(CameraConfig(), jax.random.PRNGKey(2), b)
      for size in sizes:
        render = make_frame_renderer(raycaster, size)
        sec = _time(lambda: render(poses, cams), repeats)
        row = {
          "task": task,
          "batch": b,
          "size": size,
          "frames_per_s": b / sec,
          "rays_per_s": b * size * size / sec,
        }
        results["render"].append(row)
        log(
          f"render {task:5s} batch {b:5d} {size}x{size}: {row['frames_per_s']:10,.1f} frames/s "
          f"({row['rays_per_s']:,.0f} rays/s)"
        )
  return results


def bench_precision(
  tasks=("block", "door"),
  scenes: int = 8,
  size: int = 64,
  steps: int = 20,
  log: Callable[[str], None] = print,
) -> dict[str, Any]:
  """Do frames and physics depend on the default matmul precision? `scenes` random rollouts of
  `steps` control steps per task, each final scene rendered from a moving camera, three ways: at
  "highest" default precision, at the device's default (TensorFloat32 on recent NVIDIA GPUs), and
  at the default with the geometry guard off (`_util.GEOMETRY_PRECISION = None`, the code before
  the guard). Reports, against the first, the fraction of pixels whose uint8 colour differs, the
  fraction whose geom id differs, and the largest joint-position difference. The guard holds when
  the "default" rows are all zero; the "unguarded" rows show what it fixes (zero on a CPU, which
  has no TensorFloat32)."""
  import contextlib

  from kpnerf_jax import _util
  from kpnerf_jax.envs.raycast import Raycaster, to_uint8

  modes = {
    "highest": ("highest", "highest"),
    "default": (None, "highest"),
    "unguarded": (None, None),
  }
  results: dict[str, Any] = {
    "device": device_info(),
    "scenes": scenes,
    "size": size,
    "steps": steps,
    "rows": [],
  }
  for task in tasks:
    env = make_env(task)
    keys = jax.random.split(jax.random.PRNGKey(0), scenes)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (steps, scenes, 3), minval=-1, maxval=1)
    cams = moving_cameras(CameraConfig(), jax.random.PRNGKey(2), scenes)
    got = {}
    for mode, (default, guard) in modes.items():
      old = _util.GEOMETRY_PRECISION
      _util.GEOMETRY_PRECISION = guard
      try:
        with jax.default_matmul_precision(default) if default else contextlib.nullcontext():
          rc = Raycaster(env.mj_model, RenderConfig())  # fresh: nothing traced under another mode

          @jax.jit
          def run(keys, actions, cams):
            s = jax.vmap(env.reset)(keys)
            if steps:
              s = jax.lax.scan(lambda s, a: (jax.vmap(env.step)(s, a), None), s, actions)[0]
            img = jax.vmap(lambda d, c: rc.render(GeomPoses.of(d), c, size, size))(s.data, cams)
            return s.data.qpos, to_uint8(img.rgb), img.seg

          got[mode] = jax.device_get(run(keys, actions, cams))
      finally:
        _util.GEOMETRY_PRECISION = old
    ref = got["highest"]
    for mode in ("default", "unguarded"):
      q, rgb, seg = got[mode]
      row = {
        "task": task,
        "mode": mode,
        "rgb_pixels_differing": float(np.mean(np.any(rgb != ref[1], axis=-1))),
        "rgb_max_abs_diff": int(np.max(np.abs(rgb.astype(np.int32) - ref[1]))),
        "seg_pixels_differing": float(np.mean(seg != ref[2])),
        "qpos_max_abs_diff": float(np.max(np.abs(q - ref[0]))),
      }
      results["rows"].append(row)
      log(
        f"precision {task:5s} {mode:9s} vs highest: {100 * row['rgb_pixels_differing']:6.2f}% pixels differ "
        f"(max {row['rgb_max_abs_diff']} levels), seg {100 * row['seg_pixels_differing']:.2f}%, "
        f"qpos {row['qpos_max_abs_diff']:.2e}"
      )
  return results


def matmul_rate(dtype: str, n: int | None = None, repeats: int = 5) -> float:
  """Measured FLOP/s of an n x n x n matrix product in `dtype` on the default device."""
  if n is None:
    n = 8192 if jax.devices()[0].platform == "gpu" else 1024
  a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.dtype(dtype))
  b = jax.random.normal(jax.random.PRNGKey(1), (n, n), jnp.dtype(dtype))
  f = jax.jit(lambda x, y: x @ y)
  return 2 * n**3 / _time(lambda: f(a, b), repeats)


def _synthetic_render_data(size: int, n: int = 64):
  """RenderData of `n` random frames with real camera geometry (the step's cost does not depend
  on the pixels)."""
  from kpnerf_jax.envs.camera import Camera, camera_to_world, intrinsics, look_at
  from kpnerf_jax.train import render as tr

  cam_pos = jnp.array([0.0, -0.55, 0.5])
  fixed = Camera(
    pos=cam_pos, xmat=look_at(cam_pos, jnp.array([0.0, 0.0, 0.05])), fovy=jnp.asarray(45.0)
  )
  moving = moving_cameras(CameraConfig(), jax.random.PRNGKey(3), n)
  K = intrinsics(45.0, size, size)
  imgs = jax.random.randint(jax.random.PRNGKey(4), (2, n, size, size, 3), 0, 256).astype(jnp.uint8)
  return tr.RenderData(
    fixed_rgb=imgs[0],
    fixed_change=jnp.zeros(imgs.shape[1:4], bool),
    moving_rgb=imgs[1],
    moving_c2w=jax.vmap(camera_to_world)(moving),
    K_fixed=K,
    c2w_fixed=camera_to_world(fixed),
    K_moving=K,
    hand_pos=jax.random.uniform(jax.random.PRNGKey(5), (n, 3), minval=-0.2, maxval=0.2),
    window_starts=jnp.arange(n - 3, dtype=jnp.int32),  # 4 frames of one run each
  )


def _seconds_per_step(step_fn: Callable, state: Any, data: Any, steps: int, repeats: int) -> float:
  """Best-of-`repeats` seconds per call of a train step that donates its state (carried from
  call to call), after one warm-up batch of `steps` calls."""
  held = [state]

  def run():
    for _ in range(steps):
      held[0], stats = step_fn(held[0], data)
    return stats["train/loss"]

  jax.block_until_ready(run())
  return _time(run, repeats) / steps


def bench_scaling(
  preset: str = "paper",
  models=("kpnerf",),
  device_counts=(1, 2, 4, 8),
  steps: int = 20,
  repeats: int = 3,
  bf16: bool = False,
  log: Callable[[str], None] = print,
) -> dict[str, Any]:
  """Data-parallel train-render rays/s on the first n local devices for each n: weak scaling
  (frames per step = the preset's x n, the per-device batch fixed) and strong scaling (the
  preset's batch split n ways). Speed-up and efficiency are against the smallest device count
  measured (one device when 1 is among the counts), scaled to perfect linear scaling."""
  from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

  from kpnerf_jax.config import render_config
  from kpnerf_jax.models.scene import SceneModel
  from kpnerf_jax.train import render as tr

  have = jax.device_count()
  counts = [n for n in device_counts if n <= have]
  size = 128 if preset == "paper" else 32
  data = _synthetic_render_data(size)
  results: dict[str, Any] = {
    "device": device_info(),
    "devices_available": have,
    "preset": preset,
    "models": list(models),
    "bf16": bf16,
    "image_size": size,
    "rows": [],
    "skipped_device_counts": [n for n in device_counts if n > have],
  }
  for model, mode in [(m, mode) for m in models for mode in ("weak", "strong")]:
    base = render_config(model, preset)
    one = first = None
    for n in counts:
      frames = base.frames_per_step * n if mode == "weak" else base.frames_per_step
      if frames % n:
        continue
      cfg = render_config(
        model,
        preset,
        steps=10**6,
        frames_per_step=frames,
        field_bf16=bf16,
        field_encoder_bf16=bf16,
      )
      mesh = Mesh(np.array(jax.devices()[:n]), ("data",))
      sm = SceneModel(cfg.field)
      tx = tr.make_optimizer(cfg)
      state = jax.device_put(
        tr.initial_state(sm, cfg, tx, size, data.K_fixed, data.c2w_fixed), NamedSharding(mesh, P())
      )
      dev_data = jax.device_put(data, NamedSharding(mesh, P()))
      sec = _seconds_per_step(
        tr.make_train_step(sm, cfg, tx, mesh), state, dev_data, steps, repeats
      )
      rays_s = frames * cfg.rays_per_frame / sec
      if one is None:
        one, first = rays_s, n
      eff = rays_s / (
        one * n / first
      )  # against perfect linear scaling from the first count measured
      row = {
        "model": model,
        "mode": mode,
        "devices": n,
        "frames_per_step": frames,
        "rays_per_step": frames * cfg.rays_per_frame,
        "step_seconds": sec,
        "rays_per_s": rays_s,
        "speedup": rays_s / one * first,
        "efficiency": eff,
      }
      results["rows"].append(row)
      log(
        f"{model} {mode:6s} {n} device(s): {rays_s:14,.0f} rays/s, speed-up {row['speedup']:.2f}, "
        f"efficiency {100 * eff:5.1f}%"
      )
  return results


def bench_render(
  preset: str = "tiny",
  models=("kpnerf", "nerf"),
  steps: int = 20,
  repeats: int = 3,
  dtypes=("float32", "bfloat16"),
  size: int | None = None,
  log: Callable[[str], None] = print,
) -> dict[str, Any]:
  """Training rays/s and field evaluations/s of train-render's jitted step on synthetic frames,
  with the trunk's FLOPs per step and the fraction of the measured matmul rate they reach."""
  from jax.sharding import Mesh

  from kpnerf_jax.config import render_config
  from kpnerf_jax.models.fields import Field
  from kpnerf_jax.models.scene import SceneModel, condition_points, points_per_ray
  from kpnerf_jax.train import render as tr

  size = size or (128 if preset == "paper" else 32)
  data = _synthetic_render_data(size)
  mesh = Mesh(np.array(jax.devices()), ("data",))
  results: dict[str, Any] = {
    "device": device_info(),
    "preset": preset,
    "image_size": size,
    "rows": [],
  }
  for dtype in dtypes:
    rate = matmul_rate(dtype)
    results.setdefault("matmul_flops_per_s", {})[dtype] = rate
    log(f"matmul {dtype}: {rate / 1e12:.2f} TFLOP/s measured")
    for name in models:
      bf16 = dtype == "bfloat16"  # as --bf16: the field's matmuls, the encoder's convolutions
      cfg = render_config(name, preset, steps=10**6, field_bf16=bf16, field_encoder_bf16=bf16)
      model = SceneModel(cfg.field)
      tx = tr.make_optimizer(cfg)
      state = tr.initial_state(model, cfg, tx, size, data.K_fixed, data.c2w_fixed)
      sec = _seconds_per_step(tr.make_train_step(model, cfg, tx, mesh), state, data, steps, repeats)
      rays = cfg.frames_per_step * cfg.rays_per_frame
      f = cfg.field
      points = rays * points_per_ray(f)["field"]
      dim = f.embed_dim if name == "nerf" else f.lowdim_embed
      per_point = Field(
        kind=name,
        width=f.width,
        depth=f.depth,
        pos_freqs=f.pos_freqs,
        kp_freqs=f.kp_freqs,
        view_freqs=f.view_freqs,
        use_position=f.use_position,
      ).trunk_flops(condition_points(f), dim)
      flops = 3 * per_point * points  # forward + backward (about twice the forward)
      row = {
        "model": name,
        "dtype": dtype,
        "rays_per_step": rays,
        "points_per_step": points,
        "step_seconds": sec,
        "rays_per_s": rays / sec,
        "field_evals_per_s": points / sec,
        "field_flops_per_step": flops,
        "field_flops_per_s": flops / sec,
        "fraction_of_matmul_rate": flops / sec / rate,
      }
      results["rows"].append(row)
      log(
        f"train  {name:14s} {dtype:8s}: {row['rays_per_s']:12,.0f} rays/s, {row['field_evals_per_s']:14,.0f} "
        f"field evals/s, {flops / 1e9:8.2f} GFLOP/step = {100 * row['fraction_of_matmul_rate']:5.1f}% of matmul rate"
      )
  return results


# Kinds of work in a train-render step, from the name scopes of an HLO op (its metadata op_name):
# the first pattern that matches names the kind.
PROFILE_KINDS = (
  ("optimiser", ("optimizer",)),
  ("ray and pixel sampling", ("sample_batch",)),
  ("encoder", ("/encoder/",)),
  ("positional encoding", ("positional_encoding",)),
  ("samples and sorting", ("sample_pdf", "stratified_samples", "sort_samples")),
  ("compositing", ("composite",)),
  ("field matmuls", ("/field/|dot_general",)),
  ("field elementwise", ("/field/",)),
)


def op_kind(op_name: str, kernel: str = "") -> str:
  """The kind of work (PROFILE_KINDS) of an HLO op from its op_name; copies and transposes by the
  kernel's name; 'other' for the rest (loss, reductions, the step's bookkeeping)."""
  for kind, patterns in PROFILE_KINDS:
    for pat in patterns:
      if all(part in op_name for part in pat.split("|")):
        return kind
  low = kernel.lower()
  if low.startswith(("copy", "transpose")) or "memcpy" in low or "memset" in low:
    return "copies"
  return "other"


def hlo_op_names(hlo_text: str) -> dict[str, str]:
  """{instruction name: metadata op_name} of every instruction of an optimised HLO module."""
  import re

  out = {}
  for m in re.finditer(
    r"^\s*(?:ROOT )?%?([\w.\-]+) = [^\n]*?metadata=\{[^}]*?op_name=\"([^\"]*)\"",
    hlo_text,
    re.MULTILINE,
  ):
    out.setdefault(m.group(1), m.group(2))
  return out


def summarise_trace(trace: dict, hlo_text: str, steps: int) -> dict[str, Any]:
  """Device time per step by kind (op_kind) and the top kernels, from a profiler trace
  (Chrome trace JSON: `*.trace.json.gz`) of `steps` train steps and the step's optimised HLO."""
  names = hlo_op_names(hlo_text)
  procs = {
    e["pid"]: e["args"]["name"]
    for e in trace["traceEvents"]
    if e.get("ph") == "M" and e.get("name") == "process_name"
  }
  gpu = {pid for pid, n in procs.items() if "/device:GPU" in n}
  by_kind: dict[str, float] = {}
  by_op: dict[str, list] = {}
  for e in trace["traceEvents"]:
    args = e.get("args", {})
    op = args.get("hlo_op", e.get("name", ""))
    # A GPU's kernels; on a CPU, the host events named after the step's HLO instructions.
    if e.get("ph") != "X" or (e.get("pid") not in gpu if gpu else op not in names):
      continue
    kind = op_kind(names.get(op, ""), e.get("name", ""))
    by_kind[kind] = by_kind.get(kind, 0.0) + e["dur"]
    rec = by_op.setdefault(op, [0.0, 0, kind, names.get(op, "")[:160]])
    rec[0] += e["dur"]
    rec[1] += 1
  total = sum(by_kind.values())
  top = sorted(by_op.items(), key=lambda kv: -kv[1][0])[:40]
  return {
    "device_us_per_step": total / steps,
    "by_kind_us_per_step": {
      k: v / steps for k, v in sorted(by_kind.items(), key=lambda kv: -kv[1])
    },
    "by_kind_fraction": {
      k: v / max(total, 1e-9) for k, v in sorted(by_kind.items(), key=lambda kv: -kv[1])
    },
    "top_ops": [
      {
        "op": op,
        "us_per_step": r[0] / steps,
        "calls_per_step": r[1] / steps,
        "kind": r[2],
        "op_name": r[3],
      }
      for op, r in top
    ],
  }


def bench_profile(
  preset: str = "paper",
  model: str = "kpnerf",
  bf16: bool = True,
  steps: int = 5,
  out_dir: str | None = None,
  log: Callable[[str], None] = print,
) -> dict[str, Any]:
  """One train-render step of `model` at `preset` profiled: wall time per step, XLA's cost analysis
  (FLOPs, bytes) beside `Field.trunk_flops`, and, from a `jax.profiler` trace of `steps` steps,
  device time by kind of work (`summarise_trace`). `out_dir` keeps the raw trace and the
  optimised HLO for a closer look."""
  import gzip
  import json
  import pathlib
  import tempfile

  from jax.sharding import Mesh

  from kpnerf_jax.config import render_config
  from kpnerf_jax.models.fields import Field
  from kpnerf_jax.models.scene import SceneModel, condition_points, points_per_ray
  from kpnerf_jax.train import render as tr

  size = 128 if preset == "paper" else 32
  data = _synthetic_render_data(size)
  mesh = Mesh(np.array(jax.devices()), ("data",))
  cfg = render_config(model, preset, steps=10**6, field_bf16=bf16, field_encoder_bf16=bf16)
  sm = SceneModel(cfg.field)
  tx = tr.make_optimizer(cfg)
  state = tr.initial_state(sm, cfg, tx, size, data.K_fixed, data.c2w_fixed)
  step_fn = tr.make_train_step(sm, cfg, tx, mesh)
  compiled = step_fn.lower(state, data).compile()
  cost = compiled.cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  hlo = compiled.as_text()
  sec = _seconds_per_step(step_fn, state, data, 10, 3)
  held = [tr.initial_state(sm, cfg, tx, size, data.K_fixed, data.c2w_fixed)]
  for _ in range(3):
    held[0], stats = step_fn(held[0], data)
  jax.block_until_ready(stats)
  tmp = pathlib.Path(out_dir or tempfile.mkdtemp(prefix="kpnerf_profile_"))
  tmp.mkdir(parents=True, exist_ok=True)
  with jax.profiler.trace(str(tmp / "trace")):
    for _ in range(steps):
      held[0], stats = step_fn(held[0], data)
    jax.block_until_ready(stats)
  trace_file = max((tmp / "trace").rglob("*.trace.json.gz"), key=lambda p: p.stat().st_mtime)
  with gzip.open(trace_file) as f:
    summary = summarise_trace(json.load(f), hlo, steps)
  if out_dir:
    with gzip.open(tmp / "hlo.txt.gz", "wt") as f:
      f.write(hlo)
  f = cfg.field
  points = cfg.frames_per_step * cfg.rays_per_frame * points_per_ray(f)["field"]
  dim = f.embed_dim if model == "nerf" else f.lowdim_embed
  per_point = Field(
    kind=model,
    width=f.width,
    depth=f.depth,
    pos_freqs=f.pos_freqs,
    kp_freqs=f.kp_freqs,
    view_freqs=f.view_freqs,
    use_position=f.use_position,
  ).trunk_flops(condition_points(f), dim)
  res = {
    "device": device_info(),
    "preset": preset,
    "model": model,
    "bf16": bf16,
    "step_seconds": sec,
    "rays_per_s": cfg.frames_per_step * cfg.rays_per_frame / sec,
    "xla_flops_per_step": float(cost.get("flops", float("nan"))),
    "xla_bytes_accessed_per_step": float(cost.get("bytes accessed", float("nan"))),
    "analytic_field_flops_per_step": float(3 * per_point * points),
    "points_per_step": points,
    "trace": summary,
    "trace_file": str(trace_file) if out_dir else None,
  }
  log(
    f"profile {model} {preset} bf16={bf16}: {1e3 * sec:.2f} ms/step wall, "
    f"{summary['device_us_per_step'] / 1e3:.2f} ms/step on the device; XLA {res['xla_flops_per_step'] / 1e9:.1f} "
    f"GFLOP, {res['xla_bytes_accessed_per_step'] / 1e9:.2f} GB; analytic field {res['analytic_field_flops_per_step'] / 1e9:.1f} GFLOP"
  )
  for k, v in summary["by_kind_us_per_step"].items():
    log(f"  {k:24s} {v / 1e3:8.3f} ms  {100 * summary['by_kind_fraction'][k]:5.1f}%")
  return res
