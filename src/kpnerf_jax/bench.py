"""Benchmarks: batched env-steps/s and rendered frames/s on whatever device JAX sees."""

from __future__ import annotations

import pathlib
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
  for each dtype x model x sampler of `spec` (keys preset, models, dtypes, samplers, overrides,
  steps, repeats, size), and each dtype's measured matmul rate.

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
    for name in spec["models"]:
      for sampler in spec["samplers"]:
        row: dict[str, Any] = {"model": name, "dtype": dtype, "sampler": sampler}
        over = dict(spec.get("overrides") or {})
        if sampler != "hierarchical":
          over["field_sampler"] = sampler
        if dtype == "bfloat16":
          over.update(bf16)
        try:
          cfg = render_config(name, spec["preset"], steps=10**6, **over)
        except KpnerfError as e:
          out["rows"].append({**row, "error": str(e)})
          log(f"train  {name:14s} {dtype:8s} {sampler:12s}: not built by this code ({e})")
          continue
        model = SceneModel(cfg.field)
        tx = tr.make_optimizer(cfg)
        state = tr.initial_state(model, cfg, tx, size, data.K_fixed, data.c2w_fixed)
        step_fn = tr.make_train_step(model, cfg, tx, mesh)
        sec = _seconds_per_step(step_fn, state, data, spec["steps"], spec["repeats"])
        rays = cfg.frames_per_step * cfg.rays_per_frame
        row.update(step_seconds=sec, rays_per_step=rays, rays_per_s=rays / sec)
        out["rows"].append(row)
        log(f"train  {name:14s} {dtype:8s} {sampler:12s}: {rays / sec:12,.0f} rays/s")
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


def _run_child(src: pathlib.Path, spec: dict[str, Any], log: Callable[[str], None]) -> dict:
  """The harness over the package in `src` (a folder holding kpnerf_jax/), in a subprocess."""
  import json
  import os
  import subprocess
  import tempfile

  from kpnerf_jax.errors import KpnerfError

  src = src.resolve()
  env = dict(os.environ)
  env["PYTHONPATH"] = os.pathsep.join([str(src)] + [p for p in [env.get("PYTHONPATH")] if p])
  spec = {**spec, "src": str(src)}
  with tempfile.TemporaryDirectory(prefix="kpnerf_bench_") as cwd:  # nothing to import from cwd
    proc = subprocess.Popen(
      [sys.executable, "-c", _child_script(), json.dumps(spec)],
      cwd=cwd,
      env=env,
      stdout=subprocess.PIPE,
      stderr=subprocess.PIPE,
      text=True,
    )
    lines = []
    for line in proc.stderr:  # the child's log as it comes
      lines.append(line.rstrip())
      if line.startswith(("matmul", "train")):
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
) -> dict[str, Any]:
  """Training rays/s and field evaluations/s of train-render's jitted step on synthetic frames,
  with the field's FLOPs per step, the fraction of the measured matmul rate they reach and the
  estimated minutes per 100,000 steps, for each dtype x model x sampler; `overrides` are
  `render_config` overrides for every row.

  `against`: a folder holding another commit's `src/` (`git archive <commit> src | tar -x -C
  DIR`). Both codes are then timed by this harness in subprocesses (the parent never touches the
  device), `rounds` times in alternating order (old, new, new, old, ...), best time kept per
  row; the baseline's rows carry its own rays/s, and 'comparison' pairs each row of this code
  with the baseline's row of its model and dtype (the baseline samples hierarchically: it may
  have no other sampler) and their ratio.
  """
  import pathlib

  overrides = dict(overrides or {})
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
    base_spec = {**spec, "samplers": ["hierarchical"], "cache_dir": cache}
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
  for row in new_rows:
    if "error" in row:
      results["rows"].append(row)
      log(f"train  {row['model']:14s} {row['dtype']:8s} {row['sampler']}: {row['error']}")
      continue
    row = _render_row(row, preset, overrides, rates[row["dtype"]])
    results["rows"].append(row)
    log(
      f"train  {row['model']:14s} {row['dtype']:8s} {row['sampler']:12s}: "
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
    base = {(r["model"], r["dtype"]): r for r in old_rows if "rays_per_s" in r}
    log(f"{'model':14s} {'dtype':8s} {'sampler':12s} {'old rays/s':>12s} {'new rays/s':>12s} ratio")
    for row in results["rows"]:
      old = base.get((row["model"], row["dtype"]))
      if old is None or "rays_per_s" not in row:
        continue
      cmp = {
        "model": row["model"],
        "dtype": row["dtype"],
        "sampler": row["sampler"],
        "old_rays_per_s": old["rays_per_s"],
        "new_rays_per_s": row["rays_per_s"],
        "ratio": row["rays_per_s"] / old["rays_per_s"],
        "old_minutes_per_100k_steps": old["minutes_per_100k_steps"],
        "new_minutes_per_100k_steps": row["minutes_per_100k_steps"],
      }
      results["comparison"].append(cmp)
      log(
        f"{row['model']:14s} {row['dtype']:8s} {row['sampler']:12s} "
        f"{cmp['old_rays_per_s']:12,.0f} {cmp['new_rays_per_s']:12,.0f} {cmp['ratio']:5.2f}x"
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
  ("proposal MLP", ("/proposal/",)),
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
  sampler: str = "hierarchical",
  overrides: dict[str, Any] | None = None,
  log: Callable[[str], None] = print,
) -> dict[str, Any]:
  """One train-render step of `model` at `preset` profiled: wall time per step, XLA's cost analysis
  (FLOPs, bytes) beside `Field.trunk_flops`, and, from a `jax.profiler` trace of `steps` steps,
  device time by kind of work (`summarise_trace`). `out_dir` keeps the raw trace and the
  optimised HLO for a closer look. `bf16` is `--bf16`: bfloat16 in the field and the encoder's
  convolutions; `overrides` are further `render_config` overrides."""
  import gzip
  import json
  import pathlib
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
  points, flops = render_points(cfg), render_flops(cfg)
  rate = matmul_rate("bfloat16" if bf16 else "float32")  # 8192^3 on a GPU
  res = {
    "device": device_info(),
    "preset": preset,
    "model": model,
    "bf16": bf16,
    "step_seconds": sec,
    "rays_per_s": cfg.frames_per_step * cfg.rays_per_frame / sec,
    "xla_flops_per_step": float(cost.get("flops", float("nan"))),
    "xla_bytes_accessed_per_step": float(cost.get("bytes accessed", float("nan"))),
    "sampler": sampler,
    "analytic_field_flops_per_step": flops["field"],
    "analytic_proposal_flops_per_step": flops["proposal"],
    "points_per_step": points["field"],
    "proposal_points_per_step": points["proposal"],
    "matmul_flops_per_s": rate,
    "field_fraction_of_matmul_rate": flops["field"] / sec / rate,
    "trace": summary,
    "trace_file": str(trace_file) if out_dir else None,
  }
  log(
    f"profile {model} {preset} {sampler} bf16={bf16}: {1e3 * sec:.2f} ms/step wall, "
    f"{summary['device_us_per_step'] / 1e3:.2f} ms/step on the device; XLA {res['xla_flops_per_step'] / 1e9:.1f} "
    f"GFLOP, {res['xla_bytes_accessed_per_step'] / 1e9:.2f} GB; analytic field {res['analytic_field_flops_per_step'] / 1e9:.1f} GFLOP"
    f" (+ proposal {flops['proposal'] / 1e9:.1f}) = {100 * res['field_fraction_of_matmul_rate']:.1f}% "
    f"of the measured matmul rate ({rate / 1e12:.1f} TFLOP/s)"
  )
  for k, v in summary["by_kind_us_per_step"].items():
    log(f"  {k:24s} {v / 1e3:8.3f} ms  {100 * summary['by_kind_fraction'][k]:5.1f}%")
  return res
