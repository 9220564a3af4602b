"""`kpnerf <verb>`: parse the arguments, check them, build the config, call one library function.

Bad input ends in one line, `kpnerf <verb>: error: ...`, and exit status 2, before any work:
every verb first checks that its inputs exist and have the expected schema (datasets, run
folders and their newest checkpoint, encodings), that its outputs can be created (the parent a
writable folder, the path not a folder where a file goes or a file where a folder goes, nothing
inside a dataset folder) and that its numbers are in range. Errors name the flag as typed:
abbreviated flags are off (`allow_abbrev=False`: `--ray` is refused, not read as `--rays`), and
config checks that name a config field (`--rays-per-frame`) are renamed to the verb's flag
(`--rays`). A training run stopped by SIGTERM or SIGINT saves a checkpoint and ends in one line
with exit status 143 or 130 (`train.loop.StopSignals`).

The verbs are one table, `VERBS`: each verb's handler, help and options. An option that sets a
config field is declared once, on that field in config.py (`_options.opt`: its flag, help and
choices; the type from the annotation), and `Fields` lists which fields a verb exposes; its
default None leaves the value to the preset (then the recipe or protocol on top), and `_typed`
reads back the ones typed. Options that set no config field (paths, --resume, --quiet) are
`Option`s in the verb's row.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import pathlib
import re
import sys
from typing import Any, Callable, Iterator, Sequence

from kpnerf_jax import recipes
from kpnerf_jax.errors import Interrupted, KpnerfError, end_process, exit_status
from kpnerf_jax._util import enable_compilation_cache, write_json
from kpnerf_jax._options import Fields, Option, option
from kpnerf_jax.config import (
  FIGURE7_METHODS,
  SAMPLERS,
  TRACK_GATES,
  DataConfig,
  DynConfig,
  MPCConfig,
  RenderTrainConfig,
  VAEConfig,
)


class _Parser(argparse.ArgumentParser):
  def __init__(self, *args, **kwargs):
    kwargs.setdefault("allow_abbrev", False)  # a flag is named as typed, or refused
    super().__init__(*args, **kwargs)

  def error(self, message: str):  # one line instead of usage + error
    self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


# --------------------------------------------------------------------------- up-front checks


@contextlib.contextmanager
def _as_typed(**flags: str) -> Iterator[None]:
  """Config checks name config fields as flags (`--rays-per-frame`); inside this block their
  one-line errors name the verb's flags instead (`rays_per_frame="--rays"`)."""
  try:
    yield
  except KpnerfError as e:
    message = str(e)
    for field, flag in flags.items():
      message = re.sub(rf"(?<![\w-])--{field.replace('_', '-')}(?![\w-])", flag, message)
    raise KpnerfError(message) from None


def _positive(args: argparse.Namespace, *names: str, allow_zero: tuple[str, ...] = ()) -> None:
  """The given ones of these options (attribute names) are > 0 (>= 0 for `allow_zero`)."""
  for name in names + allow_zero:
    v = getattr(args, name, None)
    if v is None:
      continue
    if not (v >= 0 if name in allow_zero else v > 0) or v != v:
      what = "non-negative" if name in allow_zero else "positive"
      raise KpnerfError(f"--{name.replace('_', '-')} must be {what}, got {v}")


def _dataset_holding(path: pathlib.Path) -> pathlib.Path | None:
  """The kpnerf dataset folder that is `path` or holds it, if any."""
  from kpnerf_jax.data.store import FORMAT, META

  for folder in [path, *path.parents]:
    meta = folder / META
    if meta.is_file():
      try:
        if json.loads(meta.read_text()).get("format") == FORMAT:
          return folder
      except (OSError, ValueError, AttributeError):
        pass
  return None


def _creatable(path: pathlib.Path, flag: str) -> None:
  """`path` (absent, or to be replaced) can be made: its nearest existing ancestor is a writable
  folder (write_json and friends make the missing folders between)."""
  parent = path.parent
  while not parent.exists() and parent != parent.parent:
    parent = parent.parent
  if not parent.is_dir():
    raise KpnerfError(f"{flag} {path} cannot be created: {parent} is a file, not a folder")
  if not os.access(parent, os.W_OK | os.X_OK):
    raise KpnerfError(f"{flag} {path} cannot be created: {parent} is not writable")


def _output_file(
  path: str | os.PathLike, flag: str, beside: tuple[str, ...] = (), in_dataset: bool = False
) -> pathlib.Path:
  """A file a verb writes at the end of its work (through a temporary file and a rename), and the
  files with the suffixes `beside` it (a .png grid, a .gif): none is a folder, all can be created,
  and none lands in a dataset folder (unless `in_dataset`)."""
  out = pathlib.Path(path).absolute()
  for p in (out, *(out.with_suffix(s) for s in beside)):
    if p.is_dir():
      raise KpnerfError(f"{flag} {path}: {p} is a folder, not a file")
  for s in beside:
    if out.with_suffix(s) == out:
      raise KpnerfError(f"{flag} {path}: the {s} file written beside it would replace it")
  _creatable(out, flag)
  holder = None if in_dataset else _dataset_holding(out.parent)
  if holder is not None:
    raise KpnerfError(f"{flag} {path} is inside the dataset {holder}; write it elsewhere")
  return pathlib.Path(path)


def _output_folder(path: str | os.PathLike, flag: str, dataset: bool = False) -> pathlib.Path:
  """A folder a verb fills (a run, a dataset, a reproduction): not a file, writable or creatable,
  and not inside a dataset folder (nor one itself, unless `dataset`: `kpnerf data --overwrite`)."""
  out = pathlib.Path(path).absolute()
  if out.exists() and not out.is_dir():
    raise KpnerfError(f"{flag} {path} is a file, not a folder")
  if out.is_dir():
    if not os.access(out, os.W_OK | os.X_OK):
      raise KpnerfError(f"{flag} {path} is not writable")
  else:
    _creatable(out, flag)
  holder = _dataset_holding(out.parent if dataset else out)
  if holder is not None:
    raise KpnerfError(f"{flag} {path} is inside the dataset {holder}; choose a folder outside it")
  return pathlib.Path(path)


def _dataset(path: str | os.PathLike, flag: str, multi: str | None = None):
  """The dataset given as `flag`, its meta.json and arrays checked (not the checksums, which the
  library checks where it reads the pixels); `multi` names a verb that needs moving views."""
  from kpnerf_jax.data.store import load

  try:
    ds = load(path, verify=False)
  except KpnerfError as e:
    raise KpnerfError(f"{flag} {e}") from None
  if multi and ds.views != "multi":
    raise KpnerfError(f"{flag} {path} is a single-view dataset; {multi} needs --views multi")
  return ds


def _run(path: str | os.PathLike, flag: str, *kinds: str) -> dict:
  """The saved config of the run folder given as `flag`, of one of `kinds`, whose newest
  checkpoint (the one the verb restores) is intact."""
  from kpnerf_jax.train.checkpoint import check_run

  return check_run(path, kinds, flag)


def _split(ds, split: str) -> None:
  if split not in ds.meta["splits"]:
    raise KpnerfError(f"unknown --split {split!r}; the dataset has {', '.join(ds.meta['splits'])}")


# The train-render options that train-render shares with the multi-model drivers (`reproduce`,
# experiments/table1.py and experiments/train_length.py, which apply them to every field alike),
# in --help order; their flags are declared on the fields (config.RenderTrainConfig, FieldConfig).
RENDER_OPTIONS = Fields(
  RenderTrainConfig,
  "warmup",
  "change_ray_fraction",
  "change_reference",
  "change_exclude_robot",
  "keypoint_concentration",
  "field.num_keypoints",
  "field.locality_radius",
  "field.depth_coords",
  "field.keypoint_plane",
  "field.plane_height",
  "field.mask_robot",
  "field.mask_channel",
  "temporal_separation",
  "temporal_sigma",
  "temporal_slowness",
  "window",
  "multiview_consistency",
  "foreground_coverage",
  "foreground_presence",
  "foreground_threshold",
  "rest_slowness",
  "rest_radius",
  "rest_reach",
  "keypoint_surface",
  "rest_start",
  "field.sampler",
  "field.n_fine",
  "field.bf16",
)
RENDER_SEED = Fields(RenderTrainConfig, "seed")  # train-render and the experiments; not reproduce


def add_render_options(p: argparse.ArgumentParser, prefix: str = "", seed: bool = True) -> None:
  """RENDER_OPTIONS (and --seed) on `p`, each help after `prefix`; `render_overrides` reads them
  back."""
  RENDER_OPTIONS.with_prefix(prefix).add_to(p)
  if seed:
    RENDER_SEED.with_prefix(prefix).add_to(p)


def render_overrides(args: argparse.Namespace, steps: int | None) -> dict:
  """`RenderTrainConfig` overrides from the options of `add_render_options` (the ones given) and
  `steps`."""
  over = RENDER_OPTIONS.overrides(args) | RENDER_SEED.overrides(args)
  return over if steps is None else over | {"steps": steps}


def _typed(args: argparse.Namespace) -> dict[str, Any]:
  """The config overrides typed for verb `args.verb`: its config options (VERBS) that were given,
  named as the config builders take them (field_num_keypoints, cem_population)."""
  return {k: v for f in VERBS[args.verb].fields for k, v in f.overrides(args).items()}


def _named_as_typed(args: argparse.Namespace, **flags: str) -> contextlib.AbstractContextManager:
  """`_as_typed` for the verb's config options whose flag is not the field's name (`--rays` for
  rays_per_frame), and for `flags`."""
  return _as_typed(
    **{k: v for f in VERBS[args.verb].fields for k, v in f.renamed().items()}, **flags
  )


def cmd_data(args) -> int:
  from kpnerf_jax import config
  from kpnerf_jax.data.generate import generate

  with _named_as_typed(args):
    cfg = config.data_config(preset=args.preset, **_typed(args))  # env and views among them
  out = _output_folder(
    args.out or f"data/{cfg.env}_{args.preset}_{cfg.views}", "--out", dataset=True
  )
  meta = generate(cfg, out, overwrite=args.overwrite, progress=not args.quiet)
  s = meta["run_stats"]
  print(
    f"wrote {out}: {meta['counts']['frames']} frames ({cfg.episodes} episodes x {cfg.steps} "
    f"steps, {cfg.views}-view, {cfg.size}px); objects moved in {100 * s['moving_fraction']:.1f}% "
    f"of frames; simulation {s['sim_seconds']:.1f} s, rendering {s['frames_per_second']:.1f} frames/s"
  )
  return 0


def cmd_show_data(args) -> int:
  from kpnerf_jax.data.store import load
  from kpnerf_jax.eval.figures import contact_sheet

  _positive(args, "episodes", "columns")
  ds = load(args.dir, verify=not args.no_verify)
  out = _output_file(
    args.out or pathlib.Path(args.dir) / "contact_sheet.png", "--out", in_dataset=True
  )
  out = contact_sheet(
    ds,
    out,
    episodes=args.episodes,
    columns=args.columns,
  )
  print(f"wrote {out}")
  return 0


def cmd_bench(args) -> int:
  from kpnerf_jax import config
  from kpnerf_jax.bench import bench_render, bench_sim

  for name in ("batch", "render_batch", "sizes"):
    if any(v <= 0 for v in getattr(args, name)):
      raise KpnerfError(f"--{name.replace('_', '-')} values must be positive")
  _positive(args, "steps", "repeats")
  if args.out:
    _output_file(args.out, "--out")
  if args.trace_dir:
    _output_folder(args.trace_dir, "--trace-dir")
  if args.against is not None and args.what != "render":
    raise KpnerfError("--against compares two codes' bench render; drop it for bench " + args.what)
  if args.what == "scaling":
    for m in args.models:
      config.render_config(m, args.preset)
    if any(n <= 0 for n in args.devices):
      raise KpnerfError("--devices values must be positive")
    from kpnerf_jax.bench import bench_scaling

    results = bench_scaling(
      args.preset,
      tuple(args.models),
      tuple(args.devices),
      steps=args.steps,
      repeats=args.repeats,
      bf16=args.bf16,
    )
  elif args.what == "profile":
    over = {} if args.n_fine is None else {"field_n_fine": args.n_fine}
    runs = {
      m if len(args.samplers) == 1 else f"{m}_{s}": (m, s)
      for m in args.models
      for s in args.samplers
    }
    for m, sampler in runs.values():
      config.render_config(m, args.preset, field_sampler=sampler, **over)
    from kpnerf_jax.bench import bench_profile

    results = {
      name: bench_profile(
        args.preset,
        m,
        bf16=args.bf16,
        steps=args.steps,
        out_dir=None if args.trace_dir is None else str(pathlib.Path(args.trace_dir) / name),
        sampler=sampler,
        overrides=over,
      )
      for name, (m, sampler) in runs.items()
    }
  elif args.what == "precision":
    from kpnerf_jax.bench import bench_precision

    results = bench_precision(size=args.sizes[0], steps=args.steps)
  elif args.what == "sim":
    results = bench_sim(
      batches=tuple(args.batch),
      render_batches=tuple(args.render_batch),
      sizes=tuple(args.sizes),
      steps=args.steps,
      repeats=args.repeats,
    )
  else:
    over = {} if args.n_fine is None else {"field_n_fine": args.n_fine}
    for m in args.models:  # validates names, and each sampler's config
      for sampler in args.samplers:
        config.render_config(m, args.preset, field_sampler=sampler, **over)
    results = bench_render(
      args.preset,
      models=tuple(args.models),
      steps=args.steps,
      repeats=args.repeats,
      dtypes=tuple(args.dtypes),
      samplers=tuple(args.samplers),
      overrides={} if args.n_fine is None else {"field_n_fine": args.n_fine},
      against=args.against,
      rounds=args.rounds,
    )
  if args.out:
    write_json(pathlib.Path(args.out), results)
    print(f"wrote {args.out}")
  return 0


def train_render_config(args) -> Any:
  """train-render's config from its parsed arguments: the preset, the recipe (--recipe) on top,
  then the flags typed."""
  from kpnerf_jax import config

  over = _typed(args)
  model, recipe = over.pop("field_model", None), over.pop("recipe", None)
  with _named_as_typed(args):
    if recipe:  # preset -> recipe -> the flags typed
      cfg = recipes.render_config_of(recipe, args.preset, model=model, **over)
    else:
      cfg = config.render_config(model or "kpnerf", args.preset, **over)
  return cfg


def cmd_train_render(args) -> int:
  from kpnerf_jax.train.render import train_render

  cfg = train_render_config(args)
  ds = _dataset(args.data, "--data", multi="train-render")
  if args.env and ds.meta["config"]["env"] != args.env:
    raise KpnerfError(f"--env {args.env} but {args.data} holds the {ds.meta['config']['env']} task")
  name = args.recipe or cfg.field.model
  out = _output_folder(args.out or f"runs/{ds.meta['config']['env']}_{name}_{args.preset}", "--out")
  out = pathlib.Path(out)
  if args.distributed:  # several hosts: coordinator and process ids from the environment
    import jax

    jax.distributed.initialize()
  row = train_render(cfg, args.data, out, resume=args.resume, progress=not args.quiet)
  print(
    f"trained {out}: step {row.get('step')}, loss {row.get('train/loss', float('nan')):.5f}, "
    f"train PSNR {row.get('train/psnr', float('nan')):.2f} dB, "
    f"{row.get('perf/rays_per_s', 0):,.0f} rays/s"
  )
  return 0


def cmd_recipes(args) -> int:
  """`kpnerf recipes`: each recipe, its one line, where it was measured and what it changes from
  the preset."""
  diffs = {name: recipes.differences(name, args.preset) for name in recipes.RECIPES}  # validated
  for name, r in recipes.RECIPES.items():
    print(f"{name}: {r.description}")
    if r.measured:
      print(f"  measured: {r.measured}")
    diff = diffs[name]
    if not diff:
      print(f"  the {args.preset} preset's kpnerf as it is")
    for key, (was, now) in diff.items():
      print(f"  {key}: {was} -> {now}")
  return 0


def cmd_eval_render(args) -> int:
  from kpnerf_jax.eval.render_eval import evaluate_render

  _positive(args, "max_frames")
  _run(args.run, "--run", "train-render")
  _split(_dataset(args.data, "--data", multi="eval-render"), args.split)
  out = _output_file(
    args.out or pathlib.Path(args.run) / f"eval_{args.split}.json", "--out", beside=(".png",)
  )
  grid = out.with_suffix(".png")
  res = evaluate_render(
    args.run, args.data, args.split, max_frames=args.max_frames, grid=grid, progress=not args.quiet
  )
  write_json(out, res)
  line = (
    f"{res['task']} {res['model']} ({res['frames']} {args.split} frames): PSNR {res['psnr']:.2f} dB, "
    f"MSE {res['mse']:.4f}, SSIM {res['ssim']:.3f}; object pixels PSNR {res['object_psnr']:.2f} dB; "
    f"static-scene floor {res['static_floor_psnr']:.2f} dB"
  )
  if "keypoint_binding" in res:
    kb = res["keypoint_binding"]
    line += (
      f"; keypoints follow {', '.join(kb['bodies_followed']) or 'nothing'}"
      f" ({kb['collapsed']} of {len(kb['keypoints'])} collapsed)"
    )
  print(line)
  print(f"wrote {out} and {grid}")
  return 0


def cmd_encode(args) -> int:
  from kpnerf_jax.train.dynamics import encode_dataset, save_encoding

  if args.batch <= 0:
    raise KpnerfError(f"--batch must be positive, got {args.batch}")
  out = pathlib.Path(args.out)
  if out.exists() and not out.is_dir() and not args.overwrite:
    raise KpnerfError(f"{out} exists; pass --overwrite to replace it")
  saved = _run(args.run, "--run", "train-render", "train-vae")
  if args.track:  # refused before any encoding
    from kpnerf_jax.config import KEYPOINT_MODELS

    model = _run_model(saved)
    if model not in KEYPOINT_MODELS:
      raise KpnerfError(f"--track holds a keypoint model's keypoints; {model} has none")
  _dataset(args.data, "--data")
  _output_file(out, "--out")
  enc = encode_dataset(args.run, args.data, batch=args.batch, progress=not args.quiet)
  if args.track:
    from kpnerf_jax.eval.render_eval import track_encoding

    enc = track_encoding(enc, args.data, args.track)
  save_encoding(out, enc)
  m = enc["meta"]
  held = f", tracked ({m['tracked']['held']:.0%} of keypoint steps held)" if args.track else ""
  print(
    f"wrote {out}: {len(enc['z'])} frames of {m['env']} as {m['model']} representations "
    f"(dim {m['dim']}){held}"
  )
  return 0


def _print_selected(out, best: int | None, fmt: str) -> None:
  """The step whose parameters a select="best_val" run kept, and its validation loss."""
  if best is None:
    return
  from kpnerf_jax.train import checkpoint as ckpt

  val = next(r["val/loss"] for r in ckpt.read_metrics(out) if r["step"] == best)
  print(f"  used from here on: step {best} (lowest val {val:{fmt}}; --select last for the end)")


def _run_model(saved: dict) -> str:
  """The representation of a run folder's saved config: vae, or the train-render run's field."""
  return "vae" if saved["kind"] == "train-vae" else saved["config"]["field"]["model"]


def _gif_trial(value: str) -> int | str:
  if value == "success":
    return value
  if not value.isdigit():
    raise KpnerfError(f"--gif-trial is a trial index or success, got {value!r}")
  return int(value)


def _tracked_encoding(args, saved: dict | None, cfg: Any, out: pathlib.Path) -> dict | None:
  """train-dyn --track: the encoding of --data with the learned keypoints read as `kpnerf encode
  --track` reads them (auto: sure for a robot-aware run, whose dynamics eval-mpc --protocol best
  plans with on keypoints read that way; none for the others); None where train_dyn encodes (or
  reads --encoding, or resumes from the run folder's own) as it is."""
  from kpnerf_jax.config import MPC_TRACKS, ROBOT_MODELS
  from kpnerf_jax.train.dynamics import ENCODING, encode_dataset
  from kpnerf_jax.train.loop import check_run_folder

  tracks = ("auto", *MPC_TRACKS)
  if args.track not in tracks:
    raise KpnerfError(f"--track is one of {', '.join(tracks)}; got {args.track!r}")
  if args.encoding is not None or saved is None or (args.resume and (out / ENCODING).exists()):
    return None
  model = _run_model(saved)
  track = ("sure" if model in ROBOT_MODELS else "none") if args.track == "auto" else args.track
  if track == "none":
    return None
  from kpnerf_jax.eval.render_eval import track_encoding

  check_run_folder(out, args.resume)  # before the encoding, which can take long
  enc = encode_dataset(args.run, args.data, cfg.encode_batch, not args.quiet)
  return track_encoding(enc, args.data, track)


def cmd_train_dyn(args) -> int:
  from kpnerf_jax import config
  from kpnerf_jax.train.dynamics import best_step, train_dyn

  if args.lr is not None and not args.lr > 0:
    raise KpnerfError(f"--lr must be positive, got {args.lr}")
  with _named_as_typed(args):
    cfg = config.dyn_config(args.preset, **_typed(args))
  out = _output_folder(args.out, "--out")
  encoded = None
  if args.truth:
    if args.run is not None or args.encoding is not None:
      raise KpnerfError("--truth learns on DATA's true positions; it takes no --run or --encoding")
    if args.data is None:
      raise KpnerfError("--truth needs --data")
    _dataset(args.data, "--data")
    from kpnerf_jax.train.dynamics import ENCODING, truth_encoding
    from kpnerf_jax.train.loop import check_run_folder

    if not (args.resume and (out / ENCODING).exists()):
      check_run_folder(out, args.resume)
      encoded = truth_encoding(args.data)
  elif args.encoding is not None:
    from kpnerf_jax.train.dynamics import load_encoding

    load_encoding(args.encoding)
  elif not (args.resume and (out / "encoded.npz").exists()):
    if args.run is None or args.data is None:
      raise KpnerfError("train-dyn needs --run and --data (or --encoding)")
  saved = _run(args.run, "--run", "train-render", "train-vae") if args.run is not None else None
  if args.data is not None:
    _dataset(args.data, "--data")
  if not args.truth:
    encoded = _tracked_encoding(args, saved, cfg, out)
  row = train_dyn(
    cfg,
    args.run,
    args.data,
    args.out,
    resume=args.resume,
    progress=not args.quiet,
    encoding=args.encoding,
    encoded=encoded,
  )
  print(
    f"trained {args.out}: step {row.get('step')}, eq. (8) loss {row.get('train/loss', float('nan')):.4f} "
    f"(val {row.get('val/loss', float('nan')):.4f}, H={cfg.horizon}), "
    f"{row.get('perf/windows_per_s', 0):,.0f} windows/s"
  )
  if cfg.select == "best_val":
    _print_selected(args.out, best_step(args.out), ".4f")
  return 0


def cmd_eval_video(args) -> int:
  from kpnerf_jax.eval.video import evaluate_video

  _positive(args, "max_episodes")
  _run(args.run, "--run", "train-render")
  _run(args.dyn, "--dyn", "train-dyn")
  _split(_dataset(args.data, "--data", multi="eval-video"), args.split)
  out = _output_file(
    args.out or pathlib.Path(args.dyn) / f"video_{args.split}.json", "--out", beside=(".png",)
  )
  strip = out.with_suffix(".png")
  res = evaluate_video(
    args.run,
    args.dyn,
    args.data,
    horizon=args.horizon,
    split=args.split,
    max_episodes=args.max_episodes,
    strip=strip,
    progress=not args.quiet,
  )
  write_json(out, res)
  ps = res["per_step"]
  print(
    f"{res['task']} {res['model']} ({res['episodes']} {args.split} episodes, {res['horizon']} steps): "
    f"predicted PSNR {ps['pred_psnr'][1]:.2f} dB at t+1 -> {ps['pred_psnr'][-1]:.2f} dB at t+{res['horizon']} "
    f"(mean {res['mean_pred_psnr']:.2f}; encoded truth {res['mean_encoded_psnr']:.2f}, "
    f"no-motion hold {res['mean_hold_psnr']:.2f})"
  )
  print(f"wrote {out} and {strip}")
  return 0


def cmd_train_vae(args) -> int:
  from kpnerf_jax import config
  from kpnerf_jax.train.vae import best_step, train_vae

  with _named_as_typed(args):
    cfg = config.vae_config(args.preset, **_typed(args))
  _dataset(args.data, "--data")
  _output_folder(args.out, "--out")
  row = train_vae(cfg, args.data, args.out, resume=args.resume, progress=not args.quiet)
  print(
    f"trained {args.out}: step {row.get('step')}, loss {row.get('train/loss', float('nan')):.1f} "
    f"(val {row.get('val/loss', float('nan')):.1f}), "
    f"reconstruction MSE {row.get('train/recon_mse', float('nan')):.5f}, "
    f"{row.get('perf/images_per_s', 0):,.0f} images/s"
  )
  if cfg.select == "best_val":
    _print_selected(args.out, best_step(args.out), ".1f")
  return 0


def cmd_eval_mpc(args) -> int:
  from kpnerf_jax import config
  from kpnerf_jax.control.mpc import ORACLES, evaluate_mpc

  over, typed = _typed(args), {}
  if args.method in ORACLES:  # the oracles have their own (smaller) sample budget
    for name in ("population", "iterations"):  # --population, --iterations set it
      if f"cem_{name}" in over:
        over[f"oracle_{name}"] = over.pop(f"cem_{name}")
      typed[f"oracle_{name}"] = f"--{name}"
  with _named_as_typed(args, **typed):
    cfg = config.mpc_config(args.preset, protocol=args.protocol, **over)
  _dataset(args.data, "--data")  # inputs and outputs before the trials (minutes)
  if args.run:
    _run(args.run, "--run", "train-render", "train-vae")
  if args.dyn:
    _run(args.dyn, "--dyn", "train-dyn")
  out = _output_file(args.out, "--out", beside=() if args.no_gif else (".gif",))
  res = evaluate_mpc(
    args.env,
    args.method,
    cfg,
    args.data,
    run=args.run,
    dyn=args.dyn,
    gif=None if args.no_gif else out.with_suffix(".gif"),
    out=out,
    chunk=args.chunk,
    resume=args.resume,
    gif_trial=_gif_trial(args.gif_trial),
  )
  line = (
    f"{args.env} {args.method}: success {100 * res['success_rate']:.0f}% of {res['trials']} trials "
    f"(95% CI {100 * res['success_ci95'][0]:.0f}-{100 * res['success_ci95'][1]:.0f}%)"
  )
  if "success_rate_strict" in res:
    line += f", {100 * res['success_rate_strict']:.0f}% within 5 cm"
  line += (
    f"; final error {res['final_error_mean']:.3f} {res['error_unit'].split()[0]} (from "
    f"{res['initial_error_mean']:.3f}); {1000 * res['s_per_control_step']:.1f} ms per control step "
    f"for a chunk of trials"
  )
  print(line)
  print(f"wrote {out}" + ("" if args.no_gif else f" and {out.with_suffix('.gif')}"))
  return 0


def cmd_reproduce(args) -> int:
  from kpnerf_jax import config
  from kpnerf_jax.reproduce import MODELS, Reproduction

  pick = lambda **kw: {k: v for k, v in kw.items() if v is not None}
  _positive(
    args,
    "episodes",
    "single_episodes",
    "max_eval_frames",
    "horizon",
    "video_episodes",
    "trials",
    "mpc_steps",
    "population",
    allow_zero=("budget_s",),
  )
  render = render_overrides(args, args.render_steps)
  dyn_over, vae_over = pick(steps=args.dyn_steps), pick(steps=args.vae_steps)
  mpc_over = pick(
    trials=args.trials,
    steps=args.mpc_steps,
    cem_population=args.population,
    goal_image=args.goal_image,
  )
  # Reproduction checks these too, but every config calls its steps --steps.
  with _as_typed(steps="--render-steps"):
    for m in args.models:
      if m in MODELS:
        config.shared_render_config(m, args.preset, render)
  with _as_typed(steps="--dyn-steps"):
    config.dyn_config(args.preset, **dyn_over)
  with _as_typed(steps="--vae-steps"):
    config.vae_config(args.preset, **vae_over)
  with _as_typed(steps="--mpc-steps"):
    config.mpc_config(args.preset, protocol="paper", **mpc_over)
  _output_folder(args.out, "--out")
  rep = Reproduction(
    args.out,
    args.preset,
    tasks=args.tasks,
    budget_s=args.budget_s,
    render_over=render,
    dyn_over=dyn_over,
    vae_over=vae_over,
    mpc_over=mpc_over,
    data_over=pick(episodes=args.episodes),
    single_over=pick(episodes=args.single_episodes),
    max_eval_frames=args.max_eval_frames,
    video_episodes=args.video_episodes,
    horizon=args.horizon,
    models=args.models,
    methods=args.methods,
    progress=not args.quiet,
  )
  try:
    status = rep.run(args.stages)
  except Interrupted as e:  # a trainer stopped by a signal: its run resumes with the stage
    raise Interrupted(e.detail, e.signum, "run the same command to go on") from None
  if status["complete"]:
    print(f"reproduce: all stages done in {status['seconds']:.0f} s; results in {rep.results}")
  else:
    print(
      f"reproduce: stopped before {status['stopped_before']} (budget); run the same command to go on"
    )
  return 0


def cmd_plot(args) -> int:
  """`kpnerf plot RUN`: a PNG of a run's curves (its metrics.jsonl), without TensorBoard."""
  from kpnerf_jax.train.checkpoint import CONFIG, METRICS

  run = pathlib.Path(args.run)
  if not run.is_dir():
    raise KpnerfError(f"{run} is not a folder")
  if not (run / METRICS).is_file():
    if (run / CONFIG).is_file():
      raise KpnerfError(f"{run} holds no curves yet: no {METRICS}")
    raise KpnerfError(f"{run} is not a run folder: no {METRICS}")
  if args.out is not None:
    _output_file(args.out, "--out")
  elif not os.access(run, os.W_OK | os.X_OK):  # the PNG goes in RUN
    raise KpnerfError(f"{run} is not writable; pass --out")
  from kpnerf_jax.eval.curves import plot_run

  print(f"wrote {plot_run(args.run, args.out)}")
  return 0


# --------------------------------------------------------------------------- the verbs


@dataclasses.dataclass(frozen=True)
class Verb:
  """A subcommand: its handler, its help and description, and its options in --help order:
  `Fields` (config fields, whose flags are declared on the fields) and `Option`s (the rest)."""

  name: str
  fn: Callable[[argparse.Namespace], int]
  help: str
  description: str
  options: tuple[Fields | Option, ...]

  @property
  def fields(self) -> tuple[Fields, ...]:
    return tuple(o for o in self.options if isinstance(o, Fields))


def _preset(help: str, default: str = "tiny") -> Option:
  return option("--preset", default=default, help=help)


QUIET = option("--quiet", action="store_true", help="no progress bar")
RESUME = option(
  "--resume", action="store_true", help="continue the run in --out from its last checkpoint"
)
SPLIT = option("--split", default="test", help="train | val | test (default test)")
RENDER_RUN = option("--run", required=True, help="train-render run folder")
MULTI_DATA = option("--data", required=True, help="multi-view dataset folder")

VERBS: dict[str, Verb] = {
  v.name: v
  for v in (
    Verb(
      "data",
      cmd_data,
      "generate a dataset of exploration rollouts",
      "Batched MJX rollouts of the exploration policy, rendered from the fixed camera (and a "
      "moving camera for --views multi), written atomically.",
      (
        Fields(DataConfig, "env"),
        _preset("tiny (CPU, seconds) or paper (200x50, 128px)"),
        Fields(DataConfig, "views", "episodes", "steps", "size", "seed", "render.hidden"),
        option("--out", help="output folder (default data/<env>_<preset>_<views>)"),
        option("--overwrite", action="store_true", help="replace an existing dataset folder"),
        QUIET,
      ),
    ),
    Verb(
      "show-data",
      cmd_show_data,
      "write a PNG contact sheet of a dataset",
      "Fixed and moving views across episodes of a dataset, as a PNG.",
      (
        option("dir", help="dataset folder"),
        option("--out", help="PNG path (default DIR/contact_sheet.png)"),
        option("--episodes", type=int, default=2, help="episodes to show (default 2)"),
        option("--columns", type=int, default=8, help="frames per episode (default 8)"),
        option("--no-verify", action="store_true", help="skip the sha256 checks"),
      ),
    ),
    Verb(
      "train-render",
      cmd_train_render,
      "train KP-NeRF or a baseline on a multi-view dataset",
      "Fit a scene model (encoder + conditioned radiance field) with the L2 loss of eq. (5); "
      "orbax checkpoints, metrics.jsonl and config.json in --out.",
      (
        option(
          "--data", required=True, help="multi-view dataset folder (kpnerf data --views multi)"
        ),
        option("--env", help="task the dataset must hold (block or door; checked)"),
        Fields(RenderTrainConfig, "field.model"),
        _preset("tiny (CPU) or paper (100,000 steps, 8x256 trunk)"),
        Fields(
          RenderTrainConfig,
          "recipe",
          "steps",
          "frames_per_step",
          "rays_per_frame",
          "fixed_ray_fraction",
          "keypoint_separation",
        ),
        RENDER_OPTIONS,
        RENDER_SEED,
        option("--out", help="run folder (default runs/<env>_<model>_<preset>)"),
        RESUME,
        option(
          "--distributed",
          action="store_true",
          help="multi-host: call jax.distributed.initialize() first (every host runs the same "
          "command on the same dataset; the batch is sharded over all hosts' devices)",
        ),
        QUIET,
      ),
    ),
    Verb(
      "recipes",
      cmd_recipes,
      "list the named train-render configurations (train-render --recipe)",
      "Each recipe with its one-line description, where it was measured, and the settings it "
      "changes from the preset (preset -> recipe -> the flags typed).",
      (_preset("the preset to compare with (tiny or paper)"),),
    ),
    Verb(
      "eval-render",
      cmd_eval_render,
      "novel-view PSNR/MSE/SSIM and keypoint binding of a run",
      "Render the moving-camera views of held-out episodes; write JSON and a Figure-3-style PNG "
      "grid beside it.",
      (
        RENDER_RUN,
        MULTI_DATA,
        SPLIT,
        option("--max-frames", type=int, help="evaluate at most this many frames (evenly spaced)"),
        option("--out", help="JSON path (default RUN/eval_<split>.json); the grid goes beside it"),
        QUIET,
      ),
    ),
    Verb(
      "encode",
      cmd_encode,
      "the representation of every fixed-camera frame of a dataset",
      "Run a train-render run's encoder over every fixed-camera frame of a dataset (single- or "
      "multi-view): keypoints for kpnerf/kpnerf_nolocal, the embedding for nerf/nerf_lowdim. "
      "Writes an .npz with z, actions, episodes and the ground truth.",
      (
        RENDER_RUN,
        option("--data", required=True, help="dataset folder (kpnerf data --views single, say)"),
        option("--out", required=True, help="output .npz path"),
        option("--batch", type=int, default=256, help="frames per jitted call (default 256)"),
        option("--overwrite", action="store_true", help="replace an existing --out"),
        option(
          "--track",
          nargs="?",
          const="change",
          choices=TRACK_GATES,
          help="keypoint models: each learned keypoint takes its frame's position only where "
          "the image changed near it, off the robot's pixels, and keeps its last one elsewhere "
          "(the change-gated tracker of eval-render's tracked_binding; not in the paper); "
          "--track sure also holds it where its heatmap's spread exceeds 3x its median over the "
          "train frames (sure_tracked_binding); --track cover also where the robot covers the "
          "pixel its frame puts it at (cover_tracked_binding)",
        ),
        QUIET,
      ),
    ),
    Verb(
      "train-dyn",
      cmd_train_dyn,
      "train the keypoint (or embedding) dynamics model F_dyn",
      "Encode DATA with RUN's encoder (kept in OUT/encoded.npz), then fit F_dyn(z_t, a_t) -> "
      "z_{t+1} with the H-step loss of eq. (8). Checkpoints, metrics.jsonl and config.json in "
      "OUT; --resume continues exactly.",
      (
        option("--run", help="train-render or train-vae run folder (its encoder defines z)"),
        option("--data", help="dataset to learn from (the single-view one, paper Sec. III-B)"),
        _preset("tiny (CPU) or paper (4x512 MLP, H=10, 20,000 steps)"),
        option("--out", required=True, help="run folder"),
        option("--encoding", help="use this kpnerf encode .npz instead of encoding DATA with RUN"),
        option(
          "--track",
          default="auto",
          help="the learned keypoints as `kpnerf encode --track` reads them: none (each frame's "
          "own), change, sure, cover; auto (default): sure for a robot-aware run (kpnerf_robot), "
          "as eval-mpc --protocol best reads them, none for the others",
        ),
        option(
          "--truth",
          action="store_true",
          help="learn on the true object positions and the fingertip of DATA's frames instead of "
          "a run's encoding (not in the paper; eval-mpc --method oracle_keypoints_dyn plans on it)",
        ),
        Fields(
          DynConfig,
          "steps",
          "horizon",
          "batch",
          "width",
          "depth",
          "lr",
          "seed",
          "select",
          "episodes",
          "start_noise",
          "shift",
          "relative",
        ),
        RESUME,
        QUIET,
      ),
    ),
    Verb(
      "eval-video",
      cmd_eval_video,
      "action-conditioned video prediction PSNR per step (Fig. 4)",
      "From the first frame of each held-out episode, roll the dynamics with the recorded "
      "actions, render every predicted step from the fixed and that step's moving camera, and "
      "report PSNR per step against the true frames (with the encoded-truth ceiling and the "
      "no-motion floor). A Figure-5 strip goes beside.",
      (
        RENDER_RUN,
        option("--dyn", required=True, help="train-dyn run folder"),
        MULTI_DATA,
        option("--horizon", type=int, default=20, help="prediction steps (default 20)"),
        SPLIT,
        option("--max-episodes", type=int, help="evaluate at most this many episodes"),
        option(
          "--out", help="JSON path (default DYN/video_<split>.json); the strip goes beside it"
        ),
        QUIET,
      ),
    ),
    Verb(
      "train-vae",
      cmd_train_vae,
      "train the 2-D VAE baseline on fixed-camera frames",
      "A variational autoencoder of a dataset's fixed-camera images (the paper's 2-D "
      "baseline); its mean latent is the representation for train-dyn and eval-mpc --method "
      "vae.",
      (
        option("--data", required=True, help="dataset folder (the single-view one, say)"),
        option("--out", required=True, help="run folder"),
        _preset("tiny (CPU) or paper"),
        Fields(VAEConfig, "steps", "latent", "batch", "seed", "select"),
        RESUME,
        QUIET,
      ),
    ),
    Verb(
      "eval-mpc",
      cmd_eval_mpc,
      "image-goal MPC with CEM: success rates over batched trials (Fig. 7)",
      "Closed-loop trials, all under one vmap: a random start and goal, the goal image's "
      "representation as target, each step render -> encode -> CEM on the learned dynamics "
      "with the cost of eq. (9) -> the first action in MJX. Writes JSON and a Figure-6 "
      "rollout GIF beside it.",
      (
        option("--env", default="block", help="task: block or door"),
        option(
          "--method",
          default="kpnerf",
          help="kpnerf | nerf | vae | oracle | oracle_keypoints (CEM on MJX with eq. (9) on the "
          "true positions of the hand and objects: perfect keypoints under the image-goal "
          "protocol) | oracle_keypoints_dyn (perfect keypoints, dynamics of train-dyn --truth "
          "as --dyn) | kpnerf_sim (a KP-NeRF --run's keypoints read from frames the simulator "
          "renders along each plan: MJX as the model) | expert (the scripted push, run to the "
          "goal) | random",
        ),
        option("--run", help="train-render run (kpnerf, nerf) or train-vae run (vae)"),
        option("--dyn", help="train-dyn run on that run's representation"),
        option(
          "--data",
          required=True,
          help="a dataset of the task (sets image size and renderer; its training frames feed "
          "the robot probe of --cost-keypoints objects)",
        ),
        _preset("tiny (4 trials x 10 steps) or paper (100 x 40)"),
        option(
          "--protocol",
          help="a named protocol: paper (CEM, goal image with the hand at home, eq. (9) on every "
          "keypoint summed over the horizon, each frame's own keypoints) or best (iCEM, the "
          "scripted push's last frame as goal image, eq. (9) on the object keypoints + reach "
          "behind the object, keypoints read with --track sure); the options below override it",
        ),
        Fields(
          MPCConfig,
          "trials",
          "steps",
          "seed",
          "planner",
          "cem.population",
          "cem.iterations",
          "cem.horizon",
          "cem.cost",
          "keypoints",
          "robot_r2",
          "reach_weight",
          "reach_to",
          "cem.noise_beta",
          "cem.keep_elites",
          "cem.population_decay",
          "goal_image",
          "track",
          "oracle_bodies",
          "oracle_reach",
        ),
        option("--out", required=True, help="JSON path; the GIF goes beside it"),
        option("--no-gif", action="store_true", help="skip the rollout GIF"),
        option(
          "--gif-trial",
          default="0",
          help="the trial the GIF shows: its index (default 0), or success (the first that "
          "succeeded; trial 0 where none did); the JSON records which",
        ),
        option(
          "--chunk", type=int, help="trials per jitted call (default: all); one compile serves all"
        ),
        option(
          "--resume",
          action="store_true",
          help="continue the interrupted run whose partial results are in --out",
        ),
      ),
    ),
    Verb(
      "reproduce",
      cmd_reproduce,
      "the paper's experiments in resumable stages (Table I, Figs. 4 and 7)",
      "Stages data, table1, figure4, figure7 into OUT (data/, runs/, results/). Finished pieces "
      "are skipped and half-trained runs resume, so the same command continues an interrupted "
      "reproduction; --budget-s stops before new work.",
      (
        _preset("paper (GPU) or tiny (CPU, minutes)", default="paper"),
        option("--out", default="runs/reproduce", help="output folder (default runs/reproduce)"),
        option(
          "--stages",
          nargs="+",
          default=["data", "table1", "figure4", "figure7"],
          help="stages to run",
        ),
        option("--tasks", nargs="+", default=["block", "door"], help="tasks"),
        option(
          "--models",
          nargs="+",
          default=["nerf_lowdim", "nerf", "kpnerf_nolocal", "kpnerf"],
          help="table1: the fields to train and evaluate",
        ),
        option(
          "--methods",
          nargs="+",
          default=list(FIGURE7_METHODS),
          help="figure7: the MPC methods, in this order (oracle_keypoints too, if named)",
        ),
        option("--budget-s", type=float, help="start no new piece of work after this many seconds"),
        option("--episodes", type=int, help="multi-view episodes per task (default: the preset's)"),
        option(
          "--single-episodes",
          type=int,
          help="single-view episodes per task (default: the preset's)",
        ),
        option(
          "--render-steps", type=int, help="train-render steps per field (default: the preset's)"
        ),
        RENDER_OPTIONS.with_prefix("train-render: "),
        option(
          "--max-eval-frames",
          type=int,
          default=200,
          help="test frames per eval-render (default 200)",
        ),
        option("--dyn-steps", type=int, help="train-dyn steps"),
        option(
          "--horizon", type=int, help="eval-video horizon (default 20, or what the episodes hold)"
        ),
        option("--video-episodes", type=int, help="eval-video test episodes (default all)"),
        option("--vae-steps", type=int, help="train-vae steps"),
        option("--trials", type=int, help="MPC trials per method and task"),
        option("--mpc-steps", type=int, help="MPC control steps per trial"),
        option("--population", type=int, help="CEM population of the learned methods"),
        option(
          "--goal-image",
          "--goal-hand",
          dest="goal_image",
          help="figure7: the goal images, home (default: the paper's protocol), scripted or "
          "push_end",
        ),
        option("--quiet", action="store_true", help="no progress bars"),
      ),
    ),
    Verb(
      "bench",
      cmd_bench,
      "benchmarks (sim: env-steps/s, frames/s; render: training rays/s)",
      "sim: batched env-steps/s and rendered frames/s; render: train-render rays/s, field "
      "evaluations/s and the fraction of the measured matmul rate (float32 and bfloat16), on "
      "the default JAX device; scaling: data-parallel train-render rays/s on the first n local "
      "devices, weak and strong scaling; precision: whether frames and physics change with the "
      "default matmul precision (TensorFloat32 on recent NVIDIA GPUs), with and without the "
      "geometry guard.",
      (
        option(
          "what",
          choices=["sim", "render", "scaling", "precision", "profile"],
          help="what to measure (scaling: train-render rays/s on 1, 2, 4, 8 local devices; "
          "precision: frames at default against highest matmul precision, at the first --sizes; "
          "profile: one train-render step's device time by kind of work, from a jax.profiler "
          "trace)",
        ),
        option("--trace-dir", help="profile: keep the raw trace and the optimised HLO here"),
        option(
          "--against",
          metavar="DIR",
          help="render: also time the code in DIR/src (git archive <commit> src | tar -x -C "
          "DIR), both in subprocesses, alternating, and print old and new rays/s with their "
          "ratio",
        ),
        option("--rounds", type=int, default=2, help="render --against: rounds of each code"),
        option(
          "--samplers",
          nargs="+",
          choices=list(SAMPLERS),
          default=["hierarchical"],
          help="render, profile: the samplers to time (proposal: mip-NeRF 360's proposal MLP)",
        ),
        option("--n-fine", type=int, help="render, profile: resampled points (default: preset's)"),
        option(
          "--dtypes",
          nargs="+",
          choices=["float32", "bfloat16"],
          default=["float32", "bfloat16"],
          help="render: matmul dtypes to time",
        ),
        option(
          "--devices", type=int, nargs="+", default=[1, 2, 4, 8], help="scaling: device counts"
        ),
        option(
          "--bf16", action="store_true", help="scaling, profile: bfloat16 matmuls in the field"
        ),
        _preset("render: the train-render preset to time"),
        option("--models", nargs="+", default=["kpnerf", "nerf"], help="render: fields to time"),
        option("--batch", type=int, nargs="+", default=[1, 16, 64], help="scenes stepped at once"),
        option(
          "--render-batch", type=int, nargs="+", default=[1, 16], help="frames rendered at once"
        ),
        option("--sizes", type=int, nargs="+", default=[64, 128], help="image sizes"),
        option("--steps", type=int, default=20, help="control steps per timed call"),
        option("--repeats", type=int, default=3, help="timed calls (best is kept)"),
        option("--out", help="write the results as JSON here"),
      ),
    ),
    Verb(
      "plot",
      cmd_plot,
      "a PNG of a run's curves without TensorBoard",
      "The curves of a train-render, train-dyn or train-vae run, drawn from its metrics.jsonl "
      "into one PNG: a panel per quantity, its train and validation values together.",
      (
        option("run", metavar="RUN", help="run folder (train-render, train-dyn or train-vae)"),
        option("--out", metavar="PNG", help="PNG path (default RUN/curves.png)"),
      ),
    ),
  )
}


def build_parser() -> argparse.ArgumentParser:
  """`kpnerf`'s parser: a subcommand per row of VERBS, its options in their order."""
  p = _Parser(prog="kpnerf", description="Keypoint-conditioned NeRF, dynamics and MPC in JAX.")
  sub = p.add_subparsers(dest="verb", required=True, parser_class=_Parser)
  for verb in VERBS.values():
    s = sub.add_parser(verb.name, help=verb.help, description=verb.description)
    for o in verb.options:
      o.add_to(s)
    s.set_defaults(fn=verb.fn)
  return p


def main(argv: Sequence[str] | None = None) -> int:
  parser = build_parser()
  args = parser.parse_args(argv)
  prog = f"kpnerf {args.verb}"
  try:
    enable_compilation_cache()
    return exit_status(prog, args.fn, args)
  except KeyboardInterrupt:
    print(f"{prog}: interrupted", file=sys.stderr)
    return 130


def entry() -> None:
  """The `kpnerf` console script: `main` in a process of its own (see `errors.end_process`)."""
  end_process(main())


if __name__ == "__main__":
  entry()
