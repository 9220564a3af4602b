"""Benchmarks: batched env-steps/s and rendered frames/s on whatever device JAX sees."""

from __future__ import annotations

import pathlib
import platform
import re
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


def _seconds_per_step(
  step_fn: Callable, state: Any, data: Any, steps: int, repeats: int, per_call: int = 1
) -> float:
  """Best-of-`repeats` seconds per train step of a step function that donates its state (carried
  from call to call) and runs `per_call` steps a call (`steps_per_call`), timed over
  ceil(steps / per_call) calls after one warm-up batch of them."""
  held = [state]
  calls = max(1, -(-steps // per_call))

  def run():
    for _ in range(calls):
      held[0], stats = step_fn(held[0], data)
    return stats["train/loss"]

  jax.block_until_ready(run())
  return _time(run, repeats) / (calls * per_call)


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
      cfg = render_config(model, preset, steps=10**6, frames_per_step=frames, field_bf16=bf16)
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


def time_train_steps(spec: dict[str, Any], log: Callable[[str], None] = print) -> dict[str, Any]:
  """The timing harness of `bench render`: seconds per train-render step on synthetic frames
  for each dtype x model x sampler x variant of `spec` (keys preset, models, dtypes, samplers,
  overrides, variants, steps, repeats, size), and each dtype's measured matmul rate. `variants`
  {name: overrides} (optional): one row each, with these `render_config` overrides on top of
  `overrides`, named in the row's 'variant'; none: one row, without the key. A config of
  `steps_per_call` N times N steps a call and reports seconds per step.

  Self-contained (imports inside; `_time`, `matmul_rate`, `_seconds_per_step` beside it) and
  calling only what every commit since the benchmark began has (`render_config`, `SceneModel`,
  `train.render.make_optimizer / initial_state / make_train_step`, `_synthetic_render_data`),
  so `bench render --against` runs its source over another commit's code too (`_child_script`).
  A row this code cannot build (a sampler it lacks) gets an 'error' instead of a time.
  bfloat16 is what `--bf16` means to the code: bfloat16 matmuls in the field, and in the
  encoder's convolutions where the config has `encoder_bf16`."""
  import dataclasses
  import platform
  import sys

  import jax
  import numpy as np
  from jax.sharding import Mesh

  import kpnerf_jax
  from kpnerf_jax import bench
  from kpnerf_jax.config import FieldConfig, render_config
  from kpnerf_jax.errors import KpnerfError
  from kpnerf_jax.models.scene import SceneModel
  from kpnerf_jax.train import render as tr

  size = spec.get("size") or (128 if spec["preset"] == "paper" else 32)
  data = bench._synthetic_render_data(size)
  mesh = Mesh(np.array(jax.devices()), ("data",))
  have = {f.name for f in dataclasses.fields(FieldConfig)}
  dev = jax.devices()[0]
  out: dict[str, Any] = {
    "code": str(kpnerf_jax.__file__),
    "device": {
      "platform": dev.platform,
      "device_kind": dev.device_kind,
      "device_count": jax.device_count(),
      "host": platform.machine(),
      "python": sys.version.split()[0],
      "jax": jax.__version__,
    },
    "matmul_flops_per_s": {},
    "rows": [],
  }
  for dtype in spec["dtypes"]:
    rate = matmul_rate(dtype)
    out["matmul_flops_per_s"][dtype] = rate
    log(f"matmul {dtype}: {rate / 1e12:.2f} TFLOP/s measured")
    bf16 = {f"field_{n}": True for n in ("bf16", "encoder_bf16") if n in have}
    variants = spec.get("variants") or {None: {}}
    for name in spec["models"]:
      for sampler in spec["samplers"]:
        for variant, extra in variants.items():
          row: dict[str, Any] = {"model": name, "dtype": dtype, "sampler": sampler}
          if variant is not None:
            row["variant"] = variant
          label = f"{name:14s} {dtype:8s} {sampler:12s}" + (f" {variant}" if variant else "")
          over = {**(spec.get("overrides") or {}), **extra}
          if sampler != "hierarchical":
            over["field_sampler"] = sampler
          if dtype == "bfloat16":
            over.update(bf16)
          try:
            cfg = render_config(name, spec["preset"], steps=10**6, **over)
          except KpnerfError as e:
            out["rows"].append({**row, "error": str(e)})
            log(f"train  {label}: not built by this code ({e})")
            continue
          per_call = getattr(cfg, "steps_per_call", 1)
          model = SceneModel(cfg.field)
          tx = tr.make_optimizer(cfg)
          state = tr.initial_state(model, cfg, tx, size, data.K_fixed, data.c2w_fixed)
          step_fn = tr.make_train_step(model, cfg, tx, mesh)
          sec = _seconds_per_step(step_fn, state, data, spec["steps"], spec["repeats"], per_call)
          rays = cfg.frames_per_step * cfg.rays_per_frame
          row.update(step_seconds=sec, rays_per_step=rays, rays_per_s=rays / sec)
          row["steps_per_call"] = per_call
          out["rows"].append(row)
          log(f"train  {label}: {rays / sec:12,.0f} rays/s")
  return out


RESULT_MARK = "KPNERF_BENCH_RESULT"


def _child_main(argv: list[str]) -> int:
  """`time_train_steps` of the JSON spec argv[1], in a subprocess: its result on one line of
  stdout after RESULT_MARK, its log on stderr."""
  import json

  spec = json.loads(argv[1])
  if spec.get("cache_dir"):
    jax.config.update("jax_compilation_cache_dir", spec["cache_dir"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
  import kpnerf_jax

  if not str(pathlib.Path(kpnerf_jax.__file__).resolve()).startswith(spec["src"]):
    print(f"kpnerf_jax came from {kpnerf_jax.__file__}, not from {spec['src']}", file=sys.stderr)
    return 3
  res = time_train_steps(spec, log=lambda s: print(s, file=sys.stderr, flush=True))
  print(f"{RESULT_MARK} {json.dumps(res)}", flush=True)
  return 0


def _child_script() -> str:
  """A script of the timing harness's own source (this commit's), to run over any commit's
  `src/`: `python -c SCRIPT SPEC_JSON`."""
  import inspect

  head = (
    "from __future__ import annotations\n"
    "import pathlib, sys, time\n"
    "from typing import Any, Callable\n"
    "import jax\n"
    "import jax.numpy as jnp\n"
    "import numpy as np\n"
    f"RESULT_MARK = {RESULT_MARK!r}\n"
  )
  fns = (_time, matmul_rate, _seconds_per_step, time_train_steps, _child_main)
  body = "\n\n".join(inspect.getsource(f) for f in fns)
  return f"{head}\n{body}\n\nsys.exit(_child_main(sys.argv))\n"


def _run_child(
  src: pathlib.Path,
  spec: dict[str, Any],
  log: Callable[[str], None],
  script: str | None = None,
  env: dict[str, str] | None = None,
  forward: tuple[str, ...] | None = ("matmul", "train"),
) -> dict:
  """The harness over the package in `src` (a folder holding kpnerf_jax/), in a subprocess:
  `script` (default `_child_script()`) run with the JSON of `spec` as its argument, `env` over
  this process's environment; the child's log lines that start with `forward` are logged here
  (None: every line, as it is)."""
  import json
  import os
  import subprocess
  import tempfile

  from kpnerf_jax.errors import KpnerfError

  src = src.resolve()
  env = {**os.environ, **(env or {})}
  env["PYTHONPATH"] = os.pathsep.join([str(src)] + [p for p in [env.get("PYTHONPATH")] if p])
  spec = {**spec, "src": str(src)}
  with tempfile.TemporaryDirectory(prefix="kpnerf_bench_") as cwd:  # nothing to import from cwd
    proc = subprocess.Popen(
      [sys.executable, "-c", script or _child_script(), json.dumps(spec)],
      cwd=cwd,
      env=env,
      stdout=subprocess.PIPE,
      stderr=subprocess.PIPE,
      text=True,
    )
    lines = []
    for line in proc.stderr:  # the child's log as it comes
      lines.append(line.rstrip())
      if forward is None:
        log(line.rstrip())
      elif line.startswith(forward):
        log(f"  [{src.parent.name or src}] {line.rstrip()}")
    stdout = proc.stdout.read()
    proc.wait()
  found = [ln for ln in stdout.splitlines() if ln.startswith(RESULT_MARK)]
  if proc.returncode or not found:
    tail = " | ".join(lines[-3:])
    raise KpnerfError(f"the benchmark of {src} failed (exit {proc.returncode}): {tail}")
  return json.loads(found[-1][len(RESULT_MARK) :])


def render_points(cfg: Any) -> dict[str, int]:
  """Points per train-render step that the field and the proposal MLP evaluate."""
  from kpnerf_jax.models.scene import points_per_ray

  rays = cfg.frames_per_step * cfg.rays_per_frame
  return {k: rays * n for k, n in points_per_ray(cfg.field).items()}


def render_flops(cfg: Any) -> dict[str, float]:
  """Matmul FLOPs per train-render step of the field (the trunk and its heads) and of the
  proposal MLP: forward plus backward, the backward taken as twice the forward."""
  from kpnerf_jax.models.fields import Field, ProposalField
  from kpnerf_jax.models.scene import condition_points

  f = cfg.field
  inputs = dict(
    kind=f.model, pos_freqs=f.pos_freqs, kp_freqs=f.kp_freqs, use_position=f.use_position
  )
  trunk = Field(width=f.width, depth=f.depth, view_freqs=f.view_freqs, **inputs)
  prop = ProposalField(width=f.proposal_width, depth=f.proposal_depth, **inputs)
  points = render_points(cfg)
  k = condition_points(f)
  return {
    "field": 3.0 * trunk.trunk_flops(k) * points["field"],
    "proposal": 3.0 * prop.flops(k) * points["proposal"],
  }


def _render_row(row: dict[str, Any], preset: str, overrides: dict, rate: float) -> dict[str, Any]:
  """A timed row of this code with its points, FLOPs, matmul-rate fraction and the estimated
  minutes per 100,000 steps."""
  from kpnerf_jax.config import render_config

  over = dict(overrides)
  if row["sampler"] != "hierarchical":
    over["field_sampler"] = row["sampler"]
  cfg = render_config(row["model"], preset, steps=10**6, **over)
  points, flops = render_points(cfg), render_flops(cfg)
  sec = row["step_seconds"]
  return {
    **row,
    "points_per_step": points["field"],
    "proposal_points_per_step": points["proposal"],
    "field_evals_per_s": points["field"] / sec,
    "field_flops_per_step": flops["field"],
    "proposal_flops_per_step": flops["proposal"],
    "field_flops_per_s": flops["field"] / sec,
    # the trunk's (and its heads') matmul FLOP/s over the same dtype's measured matmul rate
    "fraction_of_matmul_rate": flops["field"] / sec / rate,
    "minutes_per_100k_steps": 1e5 * sec / 60.0,
  }


def bench_render(
  preset: str = "tiny",
  models=("kpnerf", "nerf"),
  steps: int = 20,
  repeats: int = 3,
  dtypes=("float32", "bfloat16"),
  size: int | None = None,
  samplers=("hierarchical",),
  overrides: dict[str, Any] | None = None,
  against: str | None = None,
  rounds: int = 2,
  log: Callable[[str], None] = print,
  variants: dict[str, dict[str, Any]] | None = None,
) -> dict[str, Any]:
  """Training rays/s and field evaluations/s of train-render's jitted step on synthetic frames,
  with the field's FLOPs per step, the fraction of the measured matmul rate they reach and the
  estimated minutes per 100,000 steps, for each dtype x model x sampler (x variant); `overrides`
  are `render_config` overrides for every row. `variants` {name: overrides} (`parse_variants`
  reads them from `name=key:value,...` strings): a row each, its overrides on top of
  `overrides`, in one process, named in the row's 'variant' (an empty dict: the code's default);
  with `against`, the baseline times its default alone, and every variant is compared with it.

  `against`: a folder holding another commit's `src/` (`git archive <commit> src | tar -x -C
  DIR`). Both codes are then timed by this harness in subprocesses (the parent never touches the
  device), `rounds` times in alternating order (old, new, new, old, ...), best time kept per
  row; the baseline's rows carry its own rays/s, and 'comparison' pairs each row of this code
  with the baseline's row of its model, dtype and sampler (its hierarchical row where the
  baseline has no such sampler: 'baseline_sampler' says which) and their ratio.
  """
  import pathlib

  overrides = dict(overrides or {})
  variants = {k: dict(v) for k, v in (variants or {}).items()}
  spec = dict(
    preset=preset,
    models=list(models),
    dtypes=list(dtypes),
    samplers=list(samplers),
    overrides=overrides,
    steps=steps,
    repeats=repeats,
    size=size,
  )
  if variants:
    spec["variants"] = variants
  if against is None:
    new = time_train_steps(spec, log=lambda s: None)
    runs = {"new": [new]}
  else:
    from kpnerf_jax.errors import KpnerfError

    old_src = pathlib.Path(against) / "src"
    if not (old_src / "kpnerf_jax" / "__init__.py").exists():
      raise KpnerfError(
        f"--against {against}: no src/kpnerf_jax there (make it with `git archive <commit> src "
        f"| tar -x -C {against}`)"
      )
    if rounds < 1:
      raise KpnerfError(f"--rounds must be positive, got {rounds}")
    here = pathlib.Path(__file__).resolve().parents[1]
    cache = jax.config.jax_compilation_cache_dir
    base_spec = {
      **spec,
      "cache_dir": cache,
    }  # each sampler against its own (an error row if absent)
    base_spec.pop("variants", None)  # the baseline: its own default
    runs = {"old": [], "new": []}
    for r in range(rounds):
      order = ("old", "new") if r % 2 == 0 else ("new", "old")
      for side in order:
        log(f"round {r + 1}/{rounds}: {side} code ({old_src if side == 'old' else here})")
        if side == "old":
          runs["old"].append(_run_child(old_src, base_spec, log))
        else:
          runs["new"].append(_run_child(here, {**spec, "cache_dir": cache}, log))

  def best(side: str) -> tuple[dict, list[dict]]:
    first = runs[side][0]
    rows = []
    for i, row in enumerate(first["rows"]):
      times = [r["rows"][i].get("step_seconds") for r in runs[side]]
      if "error" in row:
        rows.append(row)
        continue
      sec = min(times)
      rows.append({**row, "step_seconds": sec, "rays_per_s": row["rays_per_step"] / sec})
    rates = {
      d: max(r["matmul_flops_per_s"][d] for r in runs[side]) for d in first["matmul_flops_per_s"]
    }
    return {**first, "matmul_flops_per_s": rates}, rows

  new_run, new_rows = best("new")
  rates = new_run["matmul_flops_per_s"]
  results: dict[str, Any] = {
    "device": {**new_run["device"], "packages": package_versions()},
    "preset": preset,
    "image_size": size or (128 if preset == "paper" else 32),
    "overrides": overrides,
    "matmul_flops_per_s": rates,
    "rows": [],
  }
  if variants:
    results["variants"] = variants
  label = lambda r: (  # noqa: E731
    f"{r['model']:14s} {r['dtype']:8s} {r['sampler']:12s}"
    + (f" {r['variant']:12s}" if "variant" in r else "")
  )
  for row in new_rows:
    if "error" in row:
      results["rows"].append(row)
      log(f"train  {label(row)}: {row['error']}")
      continue
    over = {**overrides, **variants.get(row.get("variant"), {})}
    row = _render_row(row, preset, over, rates[row["dtype"]])
    results["rows"].append(row)
    log(
      f"train  {label(row)}: "
      f"{row['rays_per_s']:12,.0f} rays/s, {row['field_evals_per_s']:14,.0f} field evals/s, "
      f"{row['field_flops_per_step'] / 1e9:8.2f} GFLOP/step = "
      f"{100 * row['fraction_of_matmul_rate']:5.1f}% of the {row['dtype']} matmul rate "
      f"({rates[row['dtype']] / 1e12:.1f} TFLOP/s); 100k steps in "
      f"{row['minutes_per_100k_steps']:.1f} min"
    )
  if against is not None:
    old_run, old_rows = best("old")
    for row in old_rows:
      if "rays_per_s" in row:
        row["minutes_per_100k_steps"] = 1e5 * row["step_seconds"] / 60.0
    results.update(
      against=str(pathlib.Path(against).resolve()),
      rounds=rounds,
      baseline_code=old_run["code"],
      baseline_device=old_run["device"],
      baseline_matmul_flops_per_s=old_run["matmul_flops_per_s"],
      baseline_rows=old_rows,
      comparison=[],
    )
    base = {(r["model"], r["dtype"], r["sampler"]): r for r in old_rows if "rays_per_s" in r}
    head = f"{'model':14s} {'dtype':8s} {'sampler':12s}" + (f" {'variant':12s}" if variants else "")
    log(f"{head} {'old rays/s':>12s} {'new rays/s':>12s} ratio")
    for row in results["rows"]:
      # the baseline's row of the same sampler; its hierarchical one where it has no other
      old = base.get((row["model"], row["dtype"], row["sampler"]))
      old = old or base.get((row["model"], row["dtype"], "hierarchical"))
      if old is None or "rays_per_s" not in row:
        continue
      cmp = {
        "model": row["model"],
        "dtype": row["dtype"],
        "sampler": row["sampler"],
        "baseline_sampler": old["sampler"],
        **({"variant": row["variant"]} if "variant" in row else {}),
        "old_rays_per_s": old["rays_per_s"],
        "new_rays_per_s": row["rays_per_s"],
        "ratio": row["rays_per_s"] / old["rays_per_s"],
        "old_minutes_per_100k_steps": old["minutes_per_100k_steps"],
        "new_minutes_per_100k_steps": row["minutes_per_100k_steps"],
      }
      results["comparison"].append(cmp)
      log(
        f"{label(row)} "
        f"{cmp['old_rays_per_s']:12,.0f} {cmp['new_rays_per_s']:12,.0f} {cmp['ratio']:5.2f}x"
      )
  return results


def bench_variants(
  variants: dict[str, dict[str, Any]],
  out: str | pathlib.Path | None = None,
  preset: str = "paper",
  models=("kpnerf",),
  dtypes=("bfloat16",),
  samplers=("hierarchical", "proposal"),
  log: Callable[[str], None] = print,
  **kw: Any,
) -> dict[str, Any]:
  """`bench_render` of each variant x sampler in turn, in this process, in that order (the
  first variant first, each over every sampler), the rows gathered into one result with the
  seconds each took to build, compile and time ('wall_s'), written to `out` (JSON) after every
  row: a run cut short keeps the rows it finished. `kw`: bench_render's other arguments (steps,
  repeats, size, overrides; not `against`)."""
  import json

  from kpnerf_jax.errors import KpnerfError

  if "against" in kw or "variants" in kw:
    raise KpnerfError("bench_variants times this code's variants: no against, no variants=")
  res: dict[str, Any] = {"variants": variants, "rows": []}
  for name, over in variants.items():
    for sampler in samplers:
      t0 = time.perf_counter()
      got = bench_render(
        preset,
        models=models,
        dtypes=dtypes,
        samplers=(sampler,),
        variants={name: over},
        log=log,
        **kw,
      )
      wall = time.perf_counter() - t0
      for row in got["rows"]:
        row["wall_s"] = wall / len(got["rows"])
      res.update({k: v for k, v in got.items() if k not in ("rows", "variants")})
      res["rows"] += got["rows"]
      if out is not None:
        pathlib.Path(out).write_text(json.dumps(res, indent=1))
      log(f"variant {name} {sampler}: {wall:.0f} s with its compile")
  return res


def parse_variants(items: list[str] | tuple[str, ...]) -> dict[str, dict[str, Any]]:
  """`bench_render`'s variants from strings `name=key:value,key:value` (`name=` or a bare
  `name`: no overrides, the code's default): keys as `render_config` takes them (steps_per_call,
  field_remat, field_n_fine, ...), values read as JSON where they parse (8, 0.5, true), else as
  strings (trunk_dots). Names must be unique; a malformed item is a one-line KpnerfError.

      parse_variants(["base", "spc8=steps_per_call:8", "remat=field_remat:trunk"])
      == {"base": {}, "spc8": {"steps_per_call": 8}, "remat": {"field_remat": "trunk"}}"""
  import json

  from kpnerf_jax.errors import KpnerfError

  out: dict[str, dict[str, Any]] = {}
  for item in items:
    name, _, rest = item.partition("=")
    name = name.strip()
    if not re.fullmatch(r"[\w.\-]+", name):
      raise KpnerfError(
        f"variant {item!r}: give it a name of letters, digits, _ . - (name=key:value,...)"
      )
    if name in out:
      raise KpnerfError(f"variant {name!r} is given twice")
    over: dict[str, Any] = {}
    for pair in filter(None, (p.strip() for p in rest.split(","))):
      key, sep, text = pair.partition(":")
      if not sep or not key.strip() or not text.strip():
        raise KpnerfError(f"variant {item!r}: {pair!r} is not key:value")
      try:
        value = json.loads(text.strip())
      except ValueError:
        value = text.strip()
      over[key.strip()] = value
    out[name] = over
  return out


# `bench profile`: a train-render step's device time booked by part of the model, with each
# part's bytes and FLOPs from the optimised HLO.

# The parts, in the order the table lists them, with how each is recognised from an HLO
# instruction's metadata op_name: the name stack JAX records, e.g.
# `jit(step)/transpose(jvp(vmap(SceneModel.render)))/SceneModel._field/field/trunk/trunk_1/
# dot_general`, its scopes being the names between '/', '(' and ')' (flax adds each module's
# name and each SceneModel method's; `jax.named_scope` the rest). `op_part` applies the rules.
PROFILE_PARTS = (
  ("encoder forward", "scope encoder or SceneModel.encode, not under transpose(...)"),
  ("encoder backward", "the same under transpose(...): the gradient"),
  (
    "positional encoding",
    "positional_encoding, field_inputs (the fields' encoded inputs), both ways",
  ),
  ("trunk forward", "field, not heads: the trunk's layers and ReLUs, not under transpose(...)"),
  ("trunk backward", "the same under transpose(...)"),
  (
    "heads",
    "field/heads (density, feature, view and colour layers) and SceneModel._field, both ways",
  ),
  ("proposal MLP", "proposal (its layers and weights; its samples are ray sampling)"),
  (
    "ray sampling",
    "stratified_samples, sample_pdf, sort_samples, SceneModel._points, SceneModel.render",
  ),
  ("compositing", "composite, SceneModel._composite"),
  ("loss", "interlevel_loss, and the differentiated (jvp) work outside the model"),
  ("batch sampling", "sample_batch: the step's frames, pixels and rays"),
  ("random keys", "threefry and jax.random outside the parts above (the step's keys)"),
  ("optimiser", "optimizer"),
  ("copies/transposes", "copy and transpose instructions, fusions of only those, memcpy kernels"),
  ("unnamed", "the rest: no part's scope in the op_name, or a kernel of no instruction"),
)
UNNAMED = "unnamed"
COPIES = "copies/transposes"
# XLA's GPU flag that lists the commands put into CUDA graphs; empty turns command buffers off,
# so every kernel is launched (and traced) under its own instruction's name.
NO_COMMAND_BUFFERS = "--xla_gpu_enable_command_buffer="


def op_part(op_name: str) -> str:
  """The part (PROFILE_PARTS) of an HLO instruction from its metadata op_name. XLA joins the
  op_names of merged instructions with ';': the first one that names a part wins."""
  for name in op_name.split(";"):
    scopes = set(re.split(r"[/()]+", name)) - {""}
    has = lambda *names: not scopes.isdisjoint(names)  # noqa: E731
    back = "transpose(" in name  # JAX's name for the backward pass of what follows
    if has("optimizer"):
      return "optimiser"
    if has("sample_batch"):
      return "batch sampling"
    if has("encoder", "SceneModel.encode"):
      return "encoder backward" if back else "encoder forward"
    if has("positional_encoding", "field_inputs"):
      return "positional encoding"
    if has("stratified_samples", "sample_pdf", "sort_samples", "SceneModel._points"):
      return "ray sampling"
    if has("interlevel_loss"):
      return "loss"
    if has("proposal"):
      return "proposal MLP"
    if has("composite", "SceneModel._composite"):
      return "compositing"
    if has("field"):
      if has("heads", "sigma", "feature", "view", "rgb"):  # the layers' names before `heads`
        return "heads"
      return "trunk backward" if back else "trunk forward"
    if has("SceneModel._field"):  # the density's mask on rays that miss the box
      return "heads"
    if any(s.startswith("SceneModel.") for s in scopes):  # render's keys, bins, concatenations
      return "ray sampling"
    if any("threefry" in s or s.startswith(("random_", "_uniform", "_randint")) for s in scopes):
      return "random keys"
    if has("jvp"):  # differentiated, outside the model: the loss's terms
      return "loss"
  return UNNAMED


# Bytes per element of HLO's element types (f8 and f4 kinds by prefix, in `_element_bytes`).
_ELEMENT_BYTES = {
  "pred": 1,
  "s8": 1,
  "u8": 1,
  "s16": 2,
  "u16": 2,
  "f16": 2,
  "bf16": 2,
  "s32": 4,
  "u32": 4,
  "f32": 4,
  "s64": 8,
  "u64": 8,
  "f64": 8,
  "c64": 8,
  "c128": 16,
  "token": 0,
}
# Opcodes by what `_HloCosts` makes of them. Free: move no data themselves (views, bookkeeping,
# control flow: the loops' and calls' bodies are counted instruction by instruction).
_FREE_OPS = frozenset(
  "parameter constant get-tuple-element tuple bitcast while call conditional after-all "
  "opt-barrier add-dependency domain partition-id replica-id async-start async-update "
  "async-done copy-done".split()
)
# Move: copies and transposes (with views, a fusion of only those is one).
_MOVE_OPS = frozenset("copy transpose copy-start".split())
_VIEW_OPS = frozenset("parameter bitcast reshape tuple get-tuple-element copy transpose".split())
_SLICE_OPS = frozenset(("slice", "dynamic-slice", "gather"))
# Elementwise: one FLOP an element in XLA's count (its transcendentals are counted apart).
_ELEMENTWISE = frozenset(
  "add subtract multiply divide maximum minimum compare select clamp negate abs sign and or "
  "xor not remainder floor ceil round-nearest-afz round-nearest-even convert shift-left "
  "shift-right-logical shift-right-arithmetic is-finite popcnt".split()
)


def _element_bytes(dtype: str) -> float:
  if dtype in _ELEMENT_BYTES:
    return _ELEMENT_BYTES[dtype]
  if dtype.startswith(("f8", "s8", "u8")):
    return 1
  if dtype.startswith(("f4", "s4", "u4", "s2", "u2")):
    return 0.5
  return 4


def shape_arrays(shape: str) -> list[tuple[str, list[int]]]:
  """(element type, dims) of each array of an HLO shape: `f32[16384,128]{1,0}` gives one, a
  tuple `(f32[8]{0}, u8[1024]{0})` one per element, in order (bounded dims `<=n` as n)."""
  out = []
  for dtype, dims in re.findall(r"\b([a-z][a-z0-9]*)\[([^\]]*)\]", shape):
    out.append((dtype, [int(d.strip().lstrip("<=")) for d in dims.split(",") if d.strip()]))
  return out


def _elements(dims: list[int]) -> int:
  n = 1
  for d in dims:
    n *= d
  return n


def shape_bytes(shape: str) -> int:
  """Bytes of an HLO shape (a tuple's arrays summed): bf16 2 a number, f32 and s32 4, pred 1."""
  return int(sum(_element_bytes(t) * _elements(d) for t, d in shape_arrays(shape)))


class HloInstruction:
  """One instruction of an HLO module's text: its name, shape, opcode, operand names, the text
  of its attributes and its metadata op_name."""

  __slots__ = ("name", "shape", "opcode", "operands", "attrs", "op_name", "computation", "is_root")

  def __init__(self, name, shape, opcode, operands, attrs, op_name, computation, is_root=False):
    self.name, self.shape, self.opcode, self.operands = name, shape, opcode, operands
    self.attrs, self.op_name, self.computation = attrs, op_name, computation
    self.is_root = is_root

  def attr(self, key: str) -> str | None:
    """An attribute's value (`calls=%f` gives 'f', `lhs_contracting_dims={1}` '1'), or None."""
    m = re.search(rf"(?:^|[\s,]){re.escape(key)}=(\{{[^}}]*\}}|\"[^\"]*\"|[^\s,]+)", self.attrs)
    return None if m is None else m.group(1).strip('{}"').replace("%", "")

  def __repr__(self) -> str:
    return f"HloInstruction({self.name} = {self.shape} {self.opcode}({', '.join(self.operands)}))"


def _closing(text: str, start: int) -> int:
  """The index of the bracket that closes the one at text[start] (any of (, {, [)."""
  depth = 0
  for i in range(start, len(text)):
    c = text[i]
    if c in "({[":
      depth += 1
    elif c in ")}]":
      depth -= 1
      if depth == 0:
        return i
  return len(text) - 1


def _split_top(text: str) -> list[str]:
  """`text` split at the commas outside brackets."""
  parts, depth, last = [], 0, 0
  for i, c in enumerate(text):
    if c in "({[":
      depth += 1
    elif c in ")}]":
      depth -= 1
    elif c == "," and depth == 0:
      parts.append(text[last:i])
      last = i + 1
  parts.append(text[last:])
  return [p.strip() for p in parts if p.strip()]


def parse_hlo(hlo_text: str) -> tuple[str, str, dict[str, list[HloInstruction]]]:
  """(module name, entry computation, {computation: its instructions}) of an HLO module's text
  (`compiled.as_text()`)."""
  module, entry, comps, current = "", "", {}, None
  head = re.compile(r"^(ENTRY\s+)?%?([\w.\-]+)\s*\(.*\{\s*$")
  inst = re.compile(r"^\s+(ROOT\s+)?%?([\w.\-]+)\s*=\s*")
  op_name = re.compile(r"metadata=\{[^}]*?op_name=\"((?:[^\"\\]|\\.)*)\"")
  for line in hlo_text.splitlines():
    if line.startswith("HloModule"):
      module = line.split()[1].rstrip(",")
      continue
    if current is None:
      m = head.match(line)
      if m:
        current = m.group(2)
        comps[current] = []
        entry = current if m.group(1) else entry
      continue
    if line.startswith("}"):
      current = None
      continue
    m = inst.match(line)
    if not m:
      continue
    rest = line[m.end() :]
    if rest.startswith("("):
      end = _closing(rest, 0)
      shape, rest = rest[: end + 1], rest[end + 1 :].lstrip()
    else:
      shape, _, rest = rest.partition(" ")
    m2 = re.match(r"([\w\-]+)\(", rest)
    if not m2:
      continue
    end = _closing(rest, m2.end() - 1)
    operands = [t.split()[-1].lstrip("%") for t in _split_top(rest[m2.end() : end])]
    attrs = rest[end + 1 :]
    mo = op_name.search(attrs)
    name, opcode, op = m.group(2), m2.group(1), mo.group(1) if mo else ""
    comps[current].append(
      HloInstruction(name, shape, opcode, operands, attrs, op, current, bool(m.group(1)))
    )
  return module, entry, comps


def hlo_op_names(hlo_text: str) -> dict[str, str]:
  """{instruction name: metadata op_name} of every instruction of an HLO module that has one."""
  _, _, comps = parse_hlo(hlo_text)
  return {i.name: i.op_name for c in comps.values() for i in c if i.op_name}


class _HloCosts:
  """Bytes, FLOPs and parts of the instructions of a parsed HLO module that run as kernels."""

  def __init__(self, hlo_text: str):
    self.module, self.entry, self.comps = parse_hlo(hlo_text)
    self.by_name = {i.name: i for c in self.comps.values() for i in c}
    self.users: dict[str, list[str]] = {}
    for c in self.comps.values():
      for i in c:
        for o in i.operands:
          self.users.setdefault(o, []).append(i.name)
    self._named: dict[str, tuple[str, str]] = {}

  def shape(self, name: str) -> str:
    ins = self.by_name.get(name)
    return ins.shape if ins is not None else ""

  def called(self, ins: HloInstruction) -> list[str]:
    """The computations a fusion (or nested call) runs as part of itself."""
    c = ins.attr("calls")
    return [n.strip() for n in c.split(",")] if c else []

  def kernels(self) -> dict[str, float]:
    """{computation: times it runs per execution} of the entry and of the computations control
    flow runs from it (loop bodies by their known trip count, else once; calls; branches):
    their instructions are the kernels. Fused and reducer computations are not among them."""
    runs = {self.entry: 1.0}
    todo = [self.entry]
    while todo:
      comp = todo.pop()
      for ins in self.comps.get(comp, []):
        callees: list[tuple[str | None, float]] = []
        if ins.opcode == "while":
          m = re.search(r"\"known_trip_count\":\{\"n\":\"(\d+)\"", ins.attrs)
          trips = float(m.group(1)) if m else 1.0
          callees = [(ins.attr("body"), trips), (ins.attr("condition"), trips)]
        elif ins.opcode == "call":
          callees = [(ins.attr("to_apply"), 1.0)]
        elif ins.opcode == "conditional":
          names = ins.attr("branch_computations")
          names = names.split(",") if names else []
          names += [ins.attr("true_computation") or "", ins.attr("false_computation") or ""]
          branches = [n.strip() for n in names if n and n.strip()]
          callees = [(b, 1.0 / max(len(branches), 1)) for b in branches]
        elif ins.opcode == "async-start":
          callees = [(n, 1.0) for n in self.called(ins)]
        for callee, times in callees:
          if callee and callee in self.comps and callee not in runs:
            runs[callee] = runs[comp] * times
            todo.append(callee)
    return runs

  def inner(self, ins: HloInstruction) -> list[HloInstruction]:
    """The instructions of a fusion's computations, nested fusions' included."""
    out = []
    for comp in self.called(ins):
      for sub in self.comps.get(comp, []):
        out.append(sub)
        if sub.opcode == "fusion":
          out.extend(self.inner(sub))
    return out

  def matmul_flops(self, ins: HloInstruction) -> float:
    """2 x multiply-adds of a dot (2 M N K, batch dims in M N), a convolution (2 x output elements x
    the kernel's window x its input features), a cuBLAS or cuDNN custom call; 0 otherwise."""
    arrays = shape_arrays(ins.shape)
    if not arrays or len(ins.operands) < 2:
      return 0.0
    out = _elements(arrays[0][1])
    target = ins.attr("custom_call_target") or ""
    gemm = ins.opcode == "custom-call" and ("$gemm" in target or "$matmul" in target)
    if ins.opcode == "dot" or gemm:
      lhs = shape_arrays(self.shape(ins.operands[0]))
      if not lhs:
        return 0.0
      if ins.opcode == "dot":
        dims = ins.attr("lhs_contracting_dims") or ""
        contracting = [int(d) for d in dims.split(",") if d.strip()]
      else:
        m = re.search(r"\"lhs_contracting_dimensions\":\[([^\]]*)\]", ins.attrs)
        contracting = [int(d) for d in re.findall(r"\d+", m.group(1))] if m else []
      k = _elements([lhs[0][1][d] for d in contracting if d < len(lhs[0][1])])
      return 2.0 * out * k
    if ins.opcode == "convolution" or (ins.opcode == "custom-call" and "$conv" in target):
      kernel = shape_arrays(self.shape(ins.operands[1]))
      labels = ins.attr("dim_labels") or ""
      m = re.match(r"[^_]*_([^-]*)->", labels)
      if not kernel or not m or "o" not in m.group(1):
        return 0.0
      dims = kernel[0][1]
      o = m.group(1).index("o")
      return 2.0 * out * _elements(dims) / max(dims[o] if o < len(dims) else 1, 1)
    return 0.0

  def elementwise_flops(self, ins: HloInstruction) -> float:
    """What XLA's cost analysis counts besides matmuls: one FLOP per output element of an
    arithmetic elementwise op, one per input element of a reduction (transcendentals apart)."""
    if ins.opcode in _ELEMENTWISE:
      arrays = shape_arrays(ins.shape)
      return float(_elements(arrays[0][1])) if arrays else 0.0
    if ins.opcode in ("reduce", "reduce-window"):
      arrays = shape_arrays(self.shape(ins.operands[0])) if ins.operands else []
      return float(_elements(arrays[0][1])) if arrays else 0.0
    return 0.0

  def flops(self, ins: HloInstruction) -> tuple[float, float]:
    """(matmul FLOPs, other FLOPs) of a kernel instruction, a fusion's from its insides."""
    inside = self.inner(ins) if ins.opcode == "fusion" else [ins]
    return (
      sum(self.matmul_flops(i) for i in inside),
      sum(self.elementwise_flops(i) for i in inside),
    )

  def bytes(self, ins: HloInstruction) -> float:
    """Bytes a kernel instruction reads and writes, from the shapes: its operands and its
    output, as XLA's cost analysis counts them in the main. An operand that a fusion only slices
    (slice, dynamic-slice, gather) counts the slices; a buffer updated in place (a
    dynamic-update-slice, a fusion's root or a kernel of its own) counts the update, not the
    whole buffer; the workspace of a cuBLAS or cuDNN call (a custom call's trailing s8 or u8
    array) is not counted. XLA's analysis refines more (what a fusion reads of a broadcast
    operand, an operand it reads twice), hence the ratio `bench profile` reports."""
    if ins.opcode in _FREE_OPS:
      return 0.0
    out = shape_arrays(ins.shape)
    if ins.opcode == "custom-call" and len(out) > 1 and out[-1][0] in ("s8", "u8"):
      out = out[:-1]
    written = float(sum(_element_bytes(t) * _elements(d) for t, d in out))
    operands = [float(shape_bytes(self.shape(o))) for o in ins.operands]
    if ins.opcode in _SLICE_OPS:
      return 2.0 * written + sum(operands[1:])
    if ins.opcode == "dynamic-update-slice" and len(operands) > 1:
      return 2.0 * operands[1] + sum(operands[2:])
    if ins.opcode != "fusion":
      return written + sum(operands)
    comps = self.called(ins)
    fused = self.comps.get(comps[0], []) if comps else []
    users: dict[str, list[HloInstruction]] = {}
    for sub in fused:
      for o in sub.operands:
        users.setdefault(o, []).append(sub)
    root = next((sub for sub in fused if sub.is_root), fused[-1] if fused else None)
    roots = (
      [root]
      if root is None or root.opcode != "tuple"
      else [self.by_name.get(o) for o in root.operands]
    )
    read = 0.0
    for sub in fused:
      if sub.opcode != "parameter" or not sub.operands or int(sub.operands[0]) >= len(operands):
        continue
      size, use = operands[int(sub.operands[0])], users.get(sub.name, [])
      in_place = [
        u
        for u in use
        if u.opcode == "dynamic-update-slice" and u in roots and u.operands[0] == sub.name
      ]
      if in_place:  # the output is this buffer: only the update is written
        written += sum(shape_bytes(self.shape(u.operands[1])) for u in in_place) - size
      elif use and all(u.opcode in _SLICE_OPS and u.operands[0] == sub.name for u in use):
        read += min(size, sum(float(shape_bytes(u.shape)) for u in use))
      else:
        read += size
    return max(read + written, 0.0)

  def named(self, ins: HloInstruction) -> tuple[str, str]:
    """(part, the op_name that names it) of an instruction from its own metadata: copies and
    transposes (and fusions of only those) by their opcode; a fusion or instruction with
    matmuls by its largest matmul's op_name; else its own op_name; else the op_names inside it,
    weighted by their output elements. ('unnamed', '') where none names a part."""
    if ins.name in self._named:
      return self._named[ins.name]
    inside = self.inner(ins) if ins.opcode == "fusion" else []
    out = (UNNAMED, "")
    if ins.opcode in _MOVE_OPS or (
      inside
      and all(i.opcode in _VIEW_OPS for i in inside)
      and any(i.opcode in _MOVE_OPS for i in inside)
    ):
      out = (COPIES, ins.op_name)
    else:
      mm = sorted(
        ((self.matmul_flops(i), i.op_name) for i in inside + [ins] if self.matmul_flops(i) > 0),
        reverse=True,
      )
      votes: dict[tuple[str, str], float] = {}
      for i in inside:
        q = op_part(i.op_name)
        if q != UNNAMED:
          arrays = shape_arrays(i.shape)
          votes[q, i.op_name] = votes.get((q, i.op_name), 0.0) + (
            _elements(arrays[0][1]) if arrays else 1
          )
      for name in [m[1] for m in mm[:1]] + [ins.op_name]:
        if op_part(name) != UNNAMED:
          out = (op_part(name), name)
          break
      else:
        if votes:
          out = max(votes, key=votes.get)
    self._named[ins.name] = out
    return out

  def part(self, ins: HloInstruction) -> str:
    """The part a kernel instruction's time and costs go to: `named`'s; for an instruction
    that XLA made without metadata (a weight gradient's dot or convolution, a broadcast of a
    constant), the part of the instructions that feed it (through unnamed ones, copies and
    transposes, a few steps back), a backward one first (a weight gradient takes its output's
    gradient and its input's activation: the gradient's part is its part), else the most
    common; failing those, of the instructions that use it."""
    part, _ = self.named(ins)
    if part != UNNAMED:
      return part
    for edges in (lambda i: i.operands, lambda i: self.users.get(i.name, [])):
      found: dict[tuple[str, bool], int] = {}
      for start in edges(ins):
        named = self._first_named(start, edges)
        if named is not None:
          found[named] = found.get(named, 0) + 1
      back = {k: n for k, n in found.items() if k[1]}
      if back or found:
        return max(back or found, key=(back or found).get)[0]
    return UNNAMED

  def _first_named(self, start: str, edges, steps: int = 4) -> tuple[str, bool] | None:
    """(part, backward?) of the nearest instruction that names a part, from `start` along
    `edges` through unnamed ones and copies, at most `steps` away; None if none is."""
    seen, frontier = {start}, [start]
    for _ in range(steps):
      nxt = []
      for name in frontier:
        ins = self.by_name.get(name)
        if ins is None:
          continue
        q, op_name = self.named(ins)
        if q not in (UNNAMED, COPIES):
          return q, "transpose(" in op_name
        nxt += [o for o in edges(ins) if o not in seen]
        seen.update(nxt)
      frontier = nxt
    return None

  def table(self) -> dict[str, dict[str, Any]]:
    """{kernel instruction: its part, opcode, op_name, bytes, matmul and other FLOPs per
    execution of the module (a loop body's times its trip count)}."""
    out = {}
    for comp, times in self.kernels().items():
      for ins in self.comps.get(comp, []):
        mm, ew = self.flops(ins)
        out[ins.name] = {
          "part": self.part(ins),
          "opcode": ins.opcode,
          "op_name": ins.op_name,
          "bytes": times * self.bytes(ins),
          "flops": times * mm,
          "other_flops": times * ew,
          "runs": times,
        }
    return out


def hlo_costs(hlo_text: str) -> tuple[str, dict[str, dict[str, Any]]]:
  """(module name, {kernel instruction: part, opcode, op_name, bytes, flops (matmuls and
  convolutions), other_flops (elementwise and reductions), runs}) of an optimised HLO module's
  text, per execution of the module. Bytes are operands read plus output written, from the
  shapes; see `_HloCosts.bytes` for how they differ from XLA's `cost_analysis()`."""
  costs = _HloCosts(hlo_text)
  return costs.module, costs.table()


# Lines that trace viewers derive from the kernels (they repeat the kernels' time): never booked.
_DERIVED_LINES = (
  "XLA Modules",
  "XLA Ops",
  "XLA TraceMe",
  "Steps",
  "Framework Ops",
  "Framework Name Scope",
  "TensorFlow Ops",
  "TensorFlow Name Scope",
  "Source code",
  "Launch Stats",
)


def trace_kernels(trace: dict, module: str = "") -> list[tuple[str, str, float]]:
  """(HLO instruction, kernel name, self time in us) of each kernel of a profiler trace (Chrome
  trace JSON, `*.trace.json.gz`): on a GPU every event of its streams (not of the lines derived
  from them), on a CPU the host events of the thunks that name an instruction of `module` (XLA's
  module name, '' for any). Self time: an event's duration less its children's on its line (a
  CPU's loop and call thunks hold their bodies' events)."""
  out = []
  by_line: dict[tuple, list] = {}
  for e in kernel_events(trace, module):
    by_line.setdefault((e["pid"], e.get("tid")), []).append(e)
  for line in by_line.values():
    line.sort(key=lambda e: (e["ts"], -e["dur"]))
    stack: list[list] = []  # [end, self time, op, name]
    for e in line:
      while stack and e["ts"] >= stack[-1][0] - 1e-3:
        _, self_us, op, name = stack.pop()
        out.append((op, name, max(self_us, 0.0)))
      if stack:
        stack[-1][1] -= e["dur"]
      args = e.get("args", {})
      stack.append([e["ts"] + e["dur"], float(e["dur"]), args.get("hlo_op", ""), e.get("name", "")])
    out.extend((op, name, max(self_us, 0.0)) for _, self_us, op, name in stack)
  return out


def kernel_events(trace: dict, module: str = "") -> list[dict]:
  """The trace events (Chrome trace 'X' events: ts, dur in us, name, args) of the kernels that
  `trace_kernels` books: a GPU's stream events (the first GPU's), a CPU's thunks of `module`."""
  events = trace.get("traceEvents", [])
  meta = [e for e in events if e.get("ph") == "M"]
  procs = {e["pid"]: e.get("args", {}).get("name", "") for e in meta if e["name"] == "process_name"}
  lines = {
    (e["pid"], e.get("tid")): e.get("args", {}).get("name", "")
    for e in meta
    if e["name"] == "thread_name"
  }
  gpus = {pid for pid, n in procs.items() if "/device:GPU" in n}
  first = {pid for pid in gpus if re.search(r"/device:GPU:0(?!\d)", procs[pid])}
  gpus = first or gpus  # a step sharded over several GPUs: the first one's kernels
  spans = [e for e in events if e.get("ph") == "X" and "dur" in e]
  if gpus:
    keep = {k for k, n in lines.items() if k[0] in gpus and not n.startswith(_DERIVED_LINES)}
    streams = {k for k in keep if "stream" in lines[k].lower()}
    keep = streams or keep
    spans = [
      e for e in spans if (e["pid"], e.get("tid")) in keep or (not keep and e["pid"] in gpus)
    ]
  else:
    spans = [e for e in spans if "hlo_op" in e.get("args", {})]
  if module:
    mine = [e for e in spans if e.get("args", {}).get("hlo_module", module) == module]
    spans = mine or spans  # a module named otherwise in the trace: keep them all
  return spans


SHORT_KERNEL_US = 5.0  # `trace_timeline`: a kernel shorter than this is mostly its launch


def _kernel_label(e: dict) -> str:
  return e.get("args", {}).get("hlo_op") or e.get("name", "")


def _step_chunks(spans: list[dict], steps: int) -> tuple[list[list[dict]], str]:
  """The kernels (sorted by start) split into `steps` steps, and how: 'equal_chunks' where
  every step ran the same kernels (the count divides evenly and each chunk holds the same
  instructions as the first), else 'largest_gaps': cut at the steps - 1 longest idle gaps."""
  n = len(spans)
  if steps <= 1 or n < steps:
    return [spans], "one_step" if steps <= 1 else "too_few_kernels"
  if n % steps == 0:
    k = n // steps
    chunks = [spans[i * k : (i + 1) * k] for i in range(steps)]
    first = sorted(_kernel_label(e) for e in chunks[0])
    if all(sorted(_kernel_label(e) for e in c) == first for c in chunks[1:]):
      return chunks, "equal_chunks"
  end, gaps = spans[0]["ts"] + spans[0]["dur"], []
  for i in range(1, n):
    gaps.append((spans[i]["ts"] - end, i))
    end = max(end, spans[i]["ts"] + spans[i]["dur"])
  cuts = sorted(i for _, i in sorted(gaps, reverse=True)[: steps - 1])
  bounds = [0] + cuts + [n]
  return [spans[a:b] for a, b in zip(bounds[:-1], bounds[1:])], "largest_gaps"


def trace_timeline(trace: dict, module: str, steps: int, top: int = 10) -> dict[str, Any]:
  """Where the device sits idle in a trace of `steps` consecutive executions of `module` (its
  kernels as `kernel_events` picks them, split into steps by `_step_chunks`): kernels per step,
  those shorter than SHORT_KERNEL_US, the kernels' busy time (the union of their intervals), the
  idle time within a step (its first kernel's start to its last kernel's end, less the busy
  time) and between steps (the end of step i's last kernel to the start of step i+1's first),
  and the `top` within-step gaps summed per step by the kernels either side of them. On a CPU the
  'kernels' are XLA's thunks (a loop's holds its body's), run on the host's threads."""
  spans = sorted(kernel_events(trace, module), key=lambda e: (e["ts"], -e["dur"]))
  if not spans:
    return {"kernels_per_step": 0.0, "split": "no_kernels"}
  chunks, split = _step_chunks(spans, steps)
  per = max(len(chunks), 1)
  within, busy, span_us = 0.0, 0.0, 0.0
  by_pair: dict[tuple[str, str], list[float]] = {}
  lasts, firsts = [], []
  for chunk in chunks:
    start, end, prev = chunk[0]["ts"], chunk[0]["ts"] + chunk[0]["dur"], chunk[0]
    union = chunk[0]["dur"]
    for e in chunk[1:]:
      e_end = e["ts"] + e["dur"]
      gap = e["ts"] - end
      if gap > 0:
        within += gap
        r = by_pair.setdefault((_kernel_label(prev), _kernel_label(e)), [0.0, 0])
        r[0] += gap
        r[1] += 1
        union += e["dur"]
      elif e_end > end:
        union += e_end - end
      if e_end > end:
        end, prev = e_end, e
    busy += union
    span_us += end - start
    firsts.append(start)
    lasts.append(end)
  between = [max(0.0, f - last) for last, f in zip(lasts[:-1], firsts[1:])]
  short = sum(1 for e in spans if e["dur"] < SHORT_KERNEL_US)
  gaps = sorted(by_pair.items(), key=lambda kv: -kv[1][0])[:top]
  return {
    "split": split,
    "steps_found": len(chunks),
    "kernels_per_step": len(spans) / per,
    "short_kernels_per_step": short / per,
    "short_kernel_us": SHORT_KERNEL_US,
    "short_kernels_us_per_step": sum(e["dur"] for e in spans if e["dur"] < SHORT_KERNEL_US) / per,
    "busy_us_per_step": busy / per,
    "step_span_us": span_us / per,
    "idle_within_steps_us_per_step": within / per,
    "idle_between_steps_us": sum(between) / len(between) if between else None,
    "idle_within_fraction": within / span_us if span_us else 0.0,
    "top_gaps_within_steps": [
      {"after": a, "before": b, "us_per_step": r[0] / per, "count_per_step": r[1] / per}
      for (a, b), r in gaps
    ],
  }


def hlo_control_flow(hlo_text: str) -> dict[str, Any]:
  """The while loops and conditionals of an optimised HLO module that its execution reaches
  (the entry and the computations its loops, calls and branches run): how many there are, each
  loop's trip count (XLA's known_trip_count, None where unknown), how often it runs per execution
  and its iterations (runs x trips), and the part of the model it belongs to (`op_part`). On a
  GPU a loop whose trip count is unknown copies its condition to the host on every iteration
  (a device-to-host sync); a conditional copies its predicate once a run."""
  costs = _HloCosts(hlo_text)
  runs = costs.kernels()
  loops, conds = [], []
  for comp, times in runs.items():
    for ins in costs.comps.get(comp, []):
      if ins.opcode == "while":
        m = re.search(r"\"known_trip_count\":\{\"n\":\"(\d+)\"", ins.attrs)
        trips = int(m.group(1)) if m else None
        loops.append(
          {
            "name": ins.name,
            "trip_count": trips,
            "runs": times,
            "iterations": None if trips is None else times * trips,
            "part": op_part(ins.op_name),
            "op_name": ins.op_name[:160],
          }
        )
      elif ins.opcode == "conditional":
        conds.append(
          {
            "name": ins.name,
            "runs": times,
            "part": op_part(ins.op_name),
            "op_name": ins.op_name[:160],
          }
        )
  return {
    "while_loops": len(loops),
    "while_loops_unknown_trip_count": sum(1 for r in loops if r["trip_count"] is None),
    "while_iterations": sum(r["iterations"] for r in loops if r["iterations"] is not None),
    "unknown_trip_count_runs": sum(r["runs"] for r in loops if r["trip_count"] is None),
    "conditionals": len(conds),
    "conditional_runs": sum(r["runs"] for r in conds),
    "loops": loops,
    "conditional_list": conds,
  }


def summarise_trace(
  trace: dict, hlo_text: str, steps: int, steps_per_call: int = 1
) -> dict[str, Any]:
  """Device time per step by part of the model (`PROFILE_PARTS`), each part's bytes and FLOPs
  per step from the optimised HLO (`hlo_costs`) and the GB/s and TFLOP/s they come to, and the
  top kernels, from a profiler trace of `steps` executions of the step's optimised HLO; with
  `steps_per_call` N, each execution is N train steps (`make_train_step` under `lax.scan`) and
  the times, bytes and FLOPs are per train step. 'timeline' (`trace_timeline`) is where the
  device idles, per execution (N steps), and 'control_flow' (`hlo_control_flow`) the module's
  loops and conditionals, per execution.

  A kernel is booked to the part of the HLO instruction it runs (its `hlo_op`, else the
  instruction its name names); a kernel of no instruction of the module (a command buffer:
  XLA's GPU flag turns them off) to 'unnamed', a memcpy or memset to copies. 'by_kind_*' are
  the old keys: the same times by part, largest first."""
  module, costs = hlo_costs(hlo_text)
  timeline = trace_timeline(trace, module, steps)
  control_flow = hlo_control_flow(hlo_text)
  if steps_per_call > 1:  # per train step: an execution of the module runs N of them
    scale = ("bytes", "flops", "other_flops", "runs")
    costs = {k: {**r, **{q: r[q] / steps_per_call for q in scale}} for k, r in costs.items()}
    steps = steps * steps_per_call
  kernel_names = {re.sub(r"[.\-]", "_", k): k for k in costs}  # XLA:GPU's kernel names
  time: dict[str, float] = {}
  by_op: dict[str, list] = {}
  for op, name, us in trace_kernels(trace, module):
    if op not in costs:  # no hlo_op: a kernel named after its instruction
      op = name if name in costs else kernel_names.get(name, op)
    rec = costs.get(op)
    if rec is not None:
      part = rec["part"]
    elif any(w in name.lower() for w in ("memcpy", "memset")):
      part = COPIES
    else:
      part = UNNAMED
    time[part] = time.get(part, 0.0) + us
    r = by_op.setdefault(op or name, [0.0, 0, part])
    r[0] += us
    r[1] += 1
  total = sum(time.values())
  order = [p for p, _ in PROFILE_PARTS]
  sums: dict[str, dict[str, float]] = {}
  for rec in costs.values():
    s = sums.setdefault(rec["part"], {"bytes": 0.0, "flops": 0.0, "other_flops": 0.0})
    for k in s:
      s[k] += rec[k]
  parts = []
  for part in order + sorted((set(time) | set(sums)) - set(order)):
    us = time.get(part, 0.0) / steps
    s = sums.get(part, {"bytes": 0.0, "flops": 0.0, "other_flops": 0.0})
    if not us and not s["bytes"] and not s["flops"]:
      continue
    parts.append(
      {
        "part": part,
        "us_per_step": us,
        "fraction": time.get(part, 0.0) / total if total else 0.0,
        "bytes": s["bytes"],
        "flops": s["flops"],
        "other_flops": s["other_flops"],
        "gbps": s["bytes"] / us / 1e3 if us else None,
        "tflops": s["flops"] / us / 1e6 if us else None,
      }
    )
  ranked = sorted(parts, key=lambda p: -p["us_per_step"])
  top = sorted(by_op.items(), key=lambda kv: -kv[1][0])[:40]
  return {
    "device_us_per_step": total / steps,
    "parts": parts,
    "unnamed_fraction": time.get(UNNAMED, 0.0) / total if total else 0.0,
    "hlo_bytes_per_step": sum(r["bytes"] for r in costs.values()),
    "hlo_flops_per_step": sum(r["flops"] for r in costs.values()),
    "hlo_other_flops_per_step": sum(r["other_flops"] for r in costs.values()),
    "by_kind_us_per_step": {p["part"]: p["us_per_step"] for p in ranked},
    "by_kind_fraction": {p["part"]: p["fraction"] for p in ranked},
    "top_ops": [
      {
        "op": op,
        "us_per_step": r[0] / steps,
        "calls_per_step": r[1] / steps,
        "kind": r[2],
        "bytes": costs.get(op, {}).get("bytes", 0.0),
        "flops": costs.get(op, {}).get("flops", 0.0),
        "op_name": costs.get(op, {}).get("op_name", "")[:160],
      }
      for op, r in top
    ],
    "steps_per_call": steps_per_call,
    "timeline": timeline,
    "control_flow": control_flow,
  }


def parts_table(parts: list[dict[str, Any]]) -> list[str]:
  """The lines of the parts table `bench profile` logs."""
  heads = ("ms/step", "share", "MB", "GFLOP", "GB/s", "TFLOP/s")
  rows = [f"  {'part':20s} " + " ".join(f"{h:>{w}s}" for h, w in zip(heads, (8, 6, 9, 8, 7, 7)))]
  for p in parts:
    gbps = "" if p["gbps"] is None else f"{p['gbps']:7.1f}"
    tflops = "" if p["tflops"] is None else f"{p['tflops']:7.2f}"
    rows.append(
      f"  {p['part']:20s} {p['us_per_step'] / 1e3:8.3f} {100 * p['fraction']:5.1f}% "
      f"{p['bytes'] / 1e6:9.1f} {p['flops'] / 1e9:8.2f} {gbps:>7s} {tflops:>7s}"
    )
  return rows


def command_buffers_off(flags: str) -> bool:
  """Whether XLA_FLAGS `flags` turn XLA's GPU command buffers off (the flag's last value empty)."""
  values = re.findall(r"--xla_gpu_enable_command_buffer=(\S*)", flags)
  return bool(values) and values[-1] == ""


def _profile_child_main(argv: list[str]) -> int:
  """`_profile_here` of the JSON spec argv[1], in a subprocess started with XLA_FLAGS of its own:
  the result on one line of stdout after RESULT_MARK, the log on stderr."""
  import json

  spec = json.loads(argv[1])
  cache = spec.pop("cache_dir", None)
  if cache:
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
  import kpnerf_jax

  src = spec.pop("src")
  if not str(pathlib.Path(kpnerf_jax.__file__).resolve()).startswith(src):
    print(f"kpnerf_jax came from {kpnerf_jax.__file__}, not from {src}", file=sys.stderr)
    return 3
  res = _profile_here(**spec, log=lambda s: print(s, file=sys.stderr, flush=True))
  print(f"{RESULT_MARK} {json.dumps(res)}", flush=True)
  return 0


def _ratio(a: float, b: float) -> float:
  return a / b if b else float("nan")


def _profile_here(
  preset: str,
  model: str,
  bf16: bool,
  steps: int,
  out_dir: str | None,
  sampler: str,
  overrides: dict[str, Any],
  timing_steps: int,
  timing_repeats: int,
  log: Callable[[str], None] = print,
) -> dict[str, Any]:
  """`bench_profile` in this process, under whatever XLA_FLAGS it started with."""
  import gzip
  import json
  import os
  import tempfile

  from jax.sharding import Mesh

  from kpnerf_jax.config import render_config
  from kpnerf_jax.models.scene import SceneModel
  from kpnerf_jax.train import render as tr

  size = 128 if preset == "paper" else 32
  data = _synthetic_render_data(size)
  mesh = Mesh(np.array(jax.devices()), ("data",))
  over = dict(overrides or {}, field_sampler=sampler)
  if bf16:
    over.update(field_bf16=True, field_encoder_bf16=True)
  cfg = render_config(model, preset, steps=10**6, **over)
  sm = SceneModel(cfg.field)
  tx = tr.make_optimizer(cfg)
  state = tr.initial_state(sm, cfg, tx, size, data.K_fixed, data.c2w_fixed)
  step_fn = tr.make_train_step(sm, cfg, tx, mesh)
  compiled = step_fn.lower(state, data).compile()
  cost = compiled.cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  hlo = compiled.as_text()
  per_call = getattr(cfg, "steps_per_call", 1)
  sec = _seconds_per_step(step_fn, state, data, timing_steps, timing_repeats, per_call)
  held = [tr.initial_state(sm, cfg, tx, size, data.K_fixed, data.c2w_fixed)]
  for _ in range(3):
    held[0], stats = step_fn(held[0], data)
  jax.block_until_ready(stats)
  with tempfile.TemporaryDirectory(prefix="kpnerf_profile_") as scratch:
    tmp = pathlib.Path(out_dir or scratch)
    tmp.mkdir(parents=True, exist_ok=True)
    with jax.profiler.trace(str(tmp / "trace")):
      for _ in range(steps):
        held[0], stats = step_fn(held[0], data)
      jax.block_until_ready(stats)
    trace_file = max((tmp / "trace").rglob("*.trace.json.gz"), key=lambda p: p.stat().st_mtime)
    with gzip.open(trace_file) as f:
      summary = summarise_trace(json.load(f), hlo, steps, per_call)
  if out_dir:
    with gzip.open(tmp / "hlo.txt.gz", "wt") as f:
      f.write(hlo)
  points, flops = render_points(cfg), render_flops(cfg)
  rate = matmul_rate("bfloat16" if bf16 else "float32")  # 8192^3 on a GPU
  xla_flops = float(cost.get("flops", float("nan"))) / per_call  # per train step
  xla_bytes = float(cost.get("bytes accessed", float("nan"))) / per_call
  flags = os.environ.get("XLA_FLAGS", "")
  res = {
    "device": device_info(),
    "preset": preset,
    "model": model,
    "bf16": bf16,
    "sampler": sampler,
    "steps_per_call": per_call,
    "xla_flags": flags,
    "command_buffers": not command_buffers_off(flags),
    # wall time with command buffers as `xla_flags` have them (off: every kernel launched
    # apart, so slower than `bench render`'s step); the parts' times are device time
    "step_seconds": sec,
    "rays_per_s": cfg.frames_per_step * cfg.rays_per_frame / sec,
    "xla_flops_per_step": xla_flops,
    "xla_bytes_accessed_per_step": xla_bytes,
    "analytic_field_flops_per_step": flops["field"],
    "analytic_proposal_flops_per_step": flops["proposal"],
    "points_per_step": points["field"],
    "proposal_points_per_step": points["proposal"],
    "matmul_flops_per_s": rate,
    "field_fraction_of_matmul_rate": flops["field"] / sec / rate,
    "parts": summary["parts"],
    "unnamed_fraction": summary["unnamed_fraction"],
    "device_us_per_step": summary["device_us_per_step"],
    "hlo_bytes_per_step": summary["hlo_bytes_per_step"],
    "hlo_flops_per_step": summary["hlo_flops_per_step"],
    "hlo_other_flops_per_step": summary["hlo_other_flops_per_step"],
    # The parts' sums against XLA's own count. Bytes: operands read and outputs written of each
    # kernel from the shapes (`_HloCosts.bytes`), loop bodies times their trip count; XLA's
    # analysis counts what a fusion reads of a broadcast or reused operand more finely, and a
    # loop's body once. FLOPs: matmuls and convolutions from their dimensions plus one per
    # element of elementwise ops and reductions, as XLA counts them (up to its per-op details).
    "hlo_bytes_ratio_to_xla": _ratio(summary["hlo_bytes_per_step"], xla_bytes),
    "hlo_flops_ratio_to_xla": _ratio(
      summary["hlo_flops_per_step"] + summary["hlo_other_flops_per_step"], xla_flops
    ),
    "trace": summary,
    "timeline": summary["timeline"],
    "control_flow": {k: v for k, v in summary["control_flow"].items() if k != "loops"},
    "trace_file": str(trace_file) if out_dir else None,
  }
  buffers = "on" if res["command_buffers"] else "off"
  log(
    f"profile {model} {preset} {sampler} bf16={bf16}: {1e3 * sec:.2f} ms/step wall (command "
    f"buffers {buffers}), {summary['device_us_per_step'] / 1e3:.2f} ms/step on the device; XLA "
    f"{xla_flops / 1e9:.1f} GFLOP, {xla_bytes / 1e9:.2f} GB (the parts' sums: "
    f"{res['hlo_flops_ratio_to_xla']:.2f}x, {res['hlo_bytes_ratio_to_xla']:.2f}x); analytic "
    f"field {flops['field'] / 1e9:.1f} GFLOP (+ proposal {flops['proposal'] / 1e9:.1f}) = "
    f"{100 * res['field_fraction_of_matmul_rate']:.1f}% of the measured matmul rate "
    f"({rate / 1e12:.1f} TFLOP/s)"
  )
  for line in parts_table(summary["parts"]):
    log(line)
  log(f"  unnamed: {100 * summary['unnamed_fraction']:.1f}% of the device time")
  for line in timeline_lines(summary["timeline"], summary["control_flow"], per_call):
    log(line)
  return res


def timeline_lines(timeline: dict[str, Any], flow: dict[str, Any], per_call: int = 1) -> list[str]:
  """The lines `bench profile` logs of `trace_timeline` and `hlo_control_flow`."""
  unit = "step" if per_call == 1 else f"call of {per_call} steps"
  if not timeline.get("kernels_per_step"):
    return [f"  timeline: no kernels found ({timeline.get('split')})"]
  between = timeline["idle_between_steps_us"]
  lines = [
    f"  timeline per {unit} ({timeline['split']}, {timeline['steps_found']} found): "
    f"{timeline['kernels_per_step']:.0f} kernels, {timeline['short_kernels_per_step']:.0f} "
    f"under {timeline['short_kernel_us']:g} us ({timeline['short_kernels_us_per_step'] / 1e3:.2f} "
    f"ms); first to last kernel {timeline['step_span_us'] / 1e3:.2f} ms, busy "
    f"{timeline['busy_us_per_step'] / 1e3:.2f} ms, idle within "
    f"{timeline['idle_within_steps_us_per_step'] / 1e3:.2f} ms "
    f"({100 * timeline['idle_within_fraction']:.1f}%), idle between "
    + ("-" if between is None else f"{between / 1e3:.2f} ms"),
    f"  control flow per execution: {flow['while_loops']} while loops "
    f"({flow['while_loops_unknown_trip_count']} of unknown trip count), "
    f"{flow['while_iterations']:.0f} iterations of known ones, {flow['conditionals']} "
    f"conditionals ({flow['conditional_runs']:.0f} runs)",
  ]
  for g in timeline["top_gaps_within_steps"][:5]:
    lines.append(
      f"    gap {g['us_per_step']:8.1f} us/{unit.split()[0]} ({g['count_per_step']:.1f}x) after "
      f"{g['after'][:50]} before {g['before'][:50]}"
    )
  return lines


def bench_profile(
  preset: str = "paper",
  model: str = "kpnerf",
  bf16: bool = True,
  steps: int = 5,
  out_dir: str | None = None,
  sampler: str = "hierarchical",
  overrides: dict[str, Any] | None = None,
  log: Callable[[str], None] = print,
  command_buffers: bool = False,
  timing_steps: int = 10,
  timing_repeats: int = 3,
) -> dict[str, Any]:
  """One train-render step of `model` at `preset` profiled: wall time per step, XLA's cost
  analysis (FLOPs, bytes) beside `Field.trunk_flops`, and, from a `jax.profiler` trace of
  `steps` steps, the device time by part of the model (`PROFILE_PARTS`, `summarise_trace`) with
  each part's bytes and FLOPs from the optimised HLO and the GB/s and TFLOP/s they come to.

  With command buffers on, XLA runs the whole step as one CUDA graph, and the trace shows one
  kernel of no instruction: so by default the profile runs in a subprocess whose XLA_FLAGS add
  NO_COMMAND_BUFFERS (they must be set before the backend starts; a CPU ignores them), and the
  result records the flags. `command_buffers=True` profiles here, under this process's flags.
  `out_dir` keeps the raw trace and the optimised HLO for a closer look. `bf16` is `--bf16`:
  bfloat16 in the field and the encoder's convolutions; `overrides` are further `render_config`
  overrides; `timing_steps` x `timing_repeats` steps time the wall clock."""
  import os

  spec = dict(
    preset=preset,
    model=model,
    bf16=bf16,
    steps=steps,
    out_dir=None if out_dir is None else str(pathlib.Path(out_dir).resolve()),
    sampler=sampler,
    overrides=dict(overrides or {}),
    timing_steps=timing_steps,
    timing_repeats=timing_repeats,
  )
  if command_buffers:
    return _profile_here(**spec, log=log)
  from jax._src import xla_bridge

  env = {"XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} {NO_COMMAND_BUFFERS}".strip()}
  if xla_bridge.backends_are_initialized():  # this process may hold most of the GPU's memory
    env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
  script = "import sys\nfrom kpnerf_jax.bench import _profile_child_main\n"
  script += "sys.exit(_profile_child_main(sys.argv))\n"
  here = pathlib.Path(__file__).resolve().parents[1]
  spec["cache_dir"] = jax.config.jax_compilation_cache_dir
  return _run_child(here, spec, log, script=script, env=env, forward=None)
