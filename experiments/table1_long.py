"""Table I at a long training length over many short calls of a time-limited GPU host.

  python experiments/table1_long.py --root runs/t1long --preset paper --bf16 --budget-s 480
  python experiments/table1_long.py --root runs/t1long --status
  python experiments/table1_long.py --root runs/t1long --pack OUT/t1long   # OUT/t1long.tar.00 ...
  python experiments/table1_long.py --root runs/t1long --unpack OUT/t1long

The fields (tasks x models x samplers, seed 0) train towards `--target` steps (the paper's
100,000), milestone by milestone (`--evals`, default 2,000 10,000 30,000 100,000): every field
reaches a milestone and is evaluated there (eval-render on the test split: PSNR, MSE, SSIM,
object-pixel PSNR, keypoint binding; its grid) before any field trains past it, so a call that
stops leaves complete tables of the milestones behind it. Each field's learning-rate schedule is
the `--target`-step one throughout: the 2,000-step evaluation is of a 100,000-step run at step
2,000.

One call does what fits in `--budget-s` seconds (and at most `--steps-per-call` steps a field)
and ends cleanly: a trainer still running at the
deadline gets SIGTERM, saves a checkpoint and stops (the trainers' own handling), and no
evaluation starts with less than `--eval-s` seconds left. The next call, given the same ROOT (or
`--unpack`ed from what the last one packed), resumes every field from its checkpoint exactly.

ROOT is the same absolute path in every call (a GPU host's /tmp/..., say): the runs record their
datasets by path. The datasets are regenerated from their seeds on the host (ROOT/data; deterministic): their
arrays' sha256 must equal those recorded in ROOT/status.json by the first call, and every run
records them in its config, so a field never resumes on other data. `--pack` writes ROOT without
the datasets and without all but each run's newest checkpoint, as a tar split into pieces of at
most `--piece-mb` MB (what a host's transfer limits allow).

Results: ROOT/results/table_<milestone>_<sampler>.md and .json (the paper's layout, with the paper's
numbers), curves_<task>_<sampler>.png (PSNR, object PSNR, keypoint probes against the step) and
status.json: per field its step, the milestones evaluated and the next one.
"""

from __future__ import annotations

import argparse
import glob
import io
import json
import os
import pathlib
import signal
import tarfile
import threading
import time

from kpnerf_jax import config, ensure_dataset, reproduce
from kpnerf_jax._util import enable_compilation_cache, provenance, write_json, write_text
from kpnerf_jax.errors import Interrupted, KpnerfError, end_process, exit_status
from kpnerf_jax.train import checkpoint as ckpt

MILESTONES = (2_000, 10_000, 30_000, 100_000)
STATUS = "status.json"


def field_name(task: str, model: str, sampler: str) -> str:
  return f"{task}_{model}_{sampler}"


def field_configs(args) -> dict[str, tuple[str, config.RenderTrainConfig]]:
  """{field name: (task, config)}: the preset's config with `--target` steps, the sampler and
  bfloat16 as asked; validated before any work."""
  over: dict = {"steps": args.target}
  if args.bf16:
    over.update(field_bf16=True, field_encoder_bf16=True)
  return {
    field_name(t, m, s): (t, config.render_config(m, args.preset, field_sampler=s, **over))
    for t in args.tasks
    for m in args.models
    for s in args.samplers
  }


def result_path(root: pathlib.Path, name: str, m: int) -> pathlib.Path:
  """The evaluation of field `name` at milestone `m`; its existence marks the milestone done."""
  return root / "results" / f"{name}_{m}.json"


def run_step(run: pathlib.Path) -> int:
  """The newest checkpointed step of a run folder (0 if none)."""
  return ckpt.latest_step(run) or 0


def read_status(root: pathlib.Path) -> dict:
  path = root / STATUS
  return ckpt.read_json(path, "status file") if path.exists() else {}


def check_data(root: pathlib.Path, task: str, ds, status: dict) -> None:
  """The dataset's array hashes equal the ones the first call recorded (or are recorded now)."""
  sha = {k: v["sha256"] for k, v in ds.meta["arrays"].items()}
  want = status.setdefault("data_sha", {}).setdefault(task, sha)
  if want != sha:
    bad = sorted(k for k in set(want) | set(sha) if want.get(k) != sha.get(k))
    raise KpnerfError(
      f"{root / 'data' / task} differs from the dataset the runs were trained on ({', '.join(bad)})"
    )


class Deadline:
  """While armed: from `at` (time.time()) on, SIGTERM to this process every second, so that a
  trainer inside its loop saves a checkpoint and stops (its own handler); a signal that lands
  outside a trainer's loop is only noted here (`hit`) instead of ending the process."""

  def __init__(self, at: float | None):
    self.at, self.hit = at, False
    self._stop, self._thread, self._previous = threading.Event(), None, None

  def left(self) -> float:
    return float("inf") if self.at is None else self.at - time.time()

  def _note(self, signum, frame) -> None:
    self.hit = True

  def _fire(self) -> None:
    if self._stop.wait(max(self.left(), 0.0)):
      return
    while not self._stop.is_set():
      os.kill(os.getpid(), signal.SIGTERM)
      self._stop.wait(1.0)

  def __enter__(self):
    if self.at is not None:
      self._stop.clear()
      self._previous = signal.signal(signal.SIGTERM, self._note)
      self._thread = threading.Thread(target=self._fire, daemon=True)
      self._thread.start()
    return self

  def __exit__(self, *exc):
    if self._thread is not None:
      self._stop.set()
      self._thread.join()
      signal.signal(signal.SIGTERM, self._previous)
      self._thread = None


def evaluate(root: pathlib.Path, name: str, run: pathlib.Path, data: pathlib.Path, m: int, args):
  from kpnerf_jax.eval.render_eval import evaluate_render

  path = result_path(root, name, m)
  t0 = time.time()
  res = evaluate_render(
    run, data, "test", max_frames=args.max_frames, grid=path.with_suffix(".png"), progress=False
  )
  res = dict(res, step=m, eval_s=round(time.time() - t0, 1), provenance=provenance())
  write_json(path, res)
  return res


def tables(root: pathlib.Path, fields: dict, milestones: list[int], preset: str, target: int):
  """table_<m>_<sampler>.md/.json for every milestone and sampler with an evaluated field, and
  curves_<task>_<sampler>.png: PSNR, object PSNR and keypoint probes against the step (the
  train-length figure)."""
  import train_length

  curves: dict = {}
  for m in milestones:
    by_sampler: dict = {}
    for name, (task, cfg) in fields.items():
      f = result_path(root, name, m)
      if f.exists():
        res = json.loads(f.read_text())
        s, model = cfg.field.sampler, cfg.field.model
        by_sampler.setdefault(s, {}).setdefault(task, {})[model] = res
        pts = curves.setdefault((task, s), {}).setdefault(model, {})
        pts[str(m)] = train_length.summary(res)
    for sampler, rows in by_sampler.items():
      stem = root / "results" / f"table_{m}_{sampler}"
      write_json(stem.with_suffix(".json"), {"step": m, "preset": preset, "rows": rows})
      write_text(stem.with_suffix(".md"), reproduce.table1_markdown(rows))
  for (task, sampler), points in curves.items():
    result = {"points": points, "settings": {"env": f"{task} ({sampler})", "steps": target}}
    train_length.plot(result, root / "results" / f"curves_{task}_{sampler}.png")


def status_lines(root: pathlib.Path, fields: dict, milestones: list[int]) -> list[str]:
  lines = []
  for name in fields:
    run = root / "runs" / name
    done = [m for m in milestones if result_path(root, name, m).exists()]
    nxt = next((m for m in milestones if m not in done), None)
    lines.append(
      f"{name:36s} step {run_step(run):>7,d}  evaluated at {done or '-'}  next: {nxt or 'done'}"
    )
  return lines


def train(root: pathlib.Path, fields: dict, milestones: list[int], args) -> str:
  """Trains and evaluates milestone by milestone within the budget; 'done' or why it stopped."""
  from kpnerf_jax.train.render import train_render

  t_start = time.time()
  deadline = Deadline(None if args.budget_s is None else t_start + args.budget_s)
  status = read_status(root)
  here = str(root.resolve())
  if status.setdefault("root", here) != here:  # the runs' configs name their data by its path
    raise KpnerfError(
      f"{root} was started as {status['root']}: its runs record their data there; "
      f"use --root {status['root']} (unpack there)"
    )
  status.update(preset=args.preset, target=args.target, milestones=milestones)
  status.setdefault("calls", []).append({"provenance": provenance(), "trained": {}})
  call = status["calls"][-1]
  datasets = {}
  try:
    for task in dict.fromkeys(t for t, _ in fields.values()):
      data = root / "data" / task
      ds = ensure_dataset(config.data_config(task, args.preset), data, progress=args.progress)
      check_data(root, task, ds, status)
      datasets[task] = data.resolve()
    write_json(root / STATUS, status)
    for m in milestones:
      for name, (task, cfg) in fields.items():
        run = root / "runs" / name
        if result_path(root, name, m).exists():
          continue
        step = run_step(run)
        if step < m:
          if deadline.left() < args.eval_s:
            return f"budget spent before training {name} towards {m}"
          room = m - step
          if args.steps_per_call is not None:  # less what this call trained the field already
            spans = call["trained"].get(name, [])
            room = min(room, args.steps_per_call - sum(b - a for a, b, _ in spans))
            if room <= 0:
              continue
          t0 = time.time()
          try:
            with deadline:
              train_render(
                cfg,
                datasets[task],
                run,
                resume=(run / ckpt.CONFIG).exists(),
                progress=args.progress,
                stop_after=room,
              )
          except Interrupted:
            deadline.hit = True
          now = run_step(run)
          call["trained"].setdefault(name, []).append([step, now, round(time.time() - t0, 1)])
          if deadline.hit:
            return f"budget spent while training {name} (now at step {now})"
          if now < m:
            continue  # this call's steps for the field are spent
        if deadline.left() < args.eval_s:
          return f"budget spent before evaluating {name} at {m}"
        res = evaluate(root, name, run, datasets[task], m, args)
        print(
          f"{name} at {m}: PSNR {res['psnr']:.2f} dB, object PSNR {res['object_psnr']:.2f} dB",
          flush=True,
        )
        tables(root, fields, milestones, args.preset, args.target)
    last = milestones[-1]
    finished = all(result_path(root, n, last).exists() for n in fields)
    return "done" if finished else "steps per call spent"
  finally:
    call["seconds"] = round(time.time() - t_start, 1)
    write_json(root / STATUS, status)


def pack(root: pathlib.Path, prefix: str, piece_mb: float) -> list[pathlib.Path]:
  """ROOT without data/ and without older checkpoints, as PREFIX.tar.00, .01, ... pieces."""
  buf = io.BytesIO()
  with tarfile.open(fileobj=buf, mode="w:gz") as tar:
    for path in sorted(root.rglob("*")):
      rel = path.relative_to(root)
      if not path.is_file() or rel.parts[0] == "data":
        continue
      if rel.parts[0] == "runs" and len(rel.parts) > 3 and rel.parts[2] == "checkpoints":
        newest = run_step(root / "runs" / rel.parts[1])
        if rel.parts[3].isdigit() and int(rel.parts[3]) != newest:
          continue
      tar.add(path, arcname=str(rel))
  blob, size = buf.getvalue(), int(piece_mb * 2**20)
  out = []
  for i in range(0, max(len(blob), 1), size):
    piece = pathlib.Path(f"{prefix}.tar.{i // size:02d}")
    piece.parent.mkdir(parents=True, exist_ok=True)
    tmp = piece.with_name(piece.name + ".tmp")
    tmp.write_bytes(blob[i : i + size])
    tmp.replace(piece)
    out.append(piece)
  return out


def unpack(root: pathlib.Path, prefix: str) -> int:
  pieces = sorted(glob.glob(f"{prefix}.tar.[0-9][0-9]"))
  if not pieces:
    raise KpnerfError(f"--unpack {prefix}: no {prefix}.tar.00 pieces")
  blob = b"".join(pathlib.Path(p).read_bytes() for p in pieces)
  with tarfile.open(fileobj=io.BytesIO(blob), mode="r:gz") as tar:
    tar.extractall(root, filter="data")
  return len(pieces)


def _main(argv=None) -> None:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--root", required=True, help="the folder of data, runs, results, status")
  p.add_argument("--preset", default="paper")
  p.add_argument("--tasks", nargs="+", default=["block", "door"])
  p.add_argument("--models", nargs="+", default=list(reproduce.MODELS))
  p.add_argument("--samplers", nargs="+", default=["hierarchical"])
  p.add_argument("--bf16", action="store_true", help="bfloat16 field and encoder convolutions")
  p.add_argument("--target", type=int, default=100_000, help="each field's training length")
  p.add_argument("--evals", type=int, nargs="+", help="milestones (default 2k 10k 30k 100k)")
  p.add_argument("--max-frames", type=int, default=200, help="test frames per evaluation")
  p.add_argument("--budget-s", type=float, help="stop cleanly after this many seconds")
  p.add_argument("--eval-s", type=float, default=90.0, help="time an evaluation needs")
  p.add_argument("--steps-per-call", type=int, help="train each field at most this many steps")
  p.add_argument(
    "--status", action="store_true", help="print where the fields stand, train nothing"
  )
  p.add_argument("--pack", metavar="PREFIX", help="write ROOT's runs and results as tar pieces")
  p.add_argument("--unpack", metavar="PREFIX", help="restore ROOT from tar pieces, then go on")
  p.add_argument("--piece-mb", type=float, default=15.0)
  p.add_argument("--progress", action="store_true", help="progress bars")
  args = p.parse_args(argv)
  root = pathlib.Path(args.root)
  milestones = sorted(set(args.evals or [m for m in MILESTONES if m < args.target]) | {args.target})
  if milestones[0] < 1 or milestones[-1] > args.target:
    raise KpnerfError(f"--evals must lie in 1..--target ({args.target}), got {args.evals}")
  fields = field_configs(args)
  if args.unpack:
    print(f"unpacked {unpack(root, args.unpack)} pieces into {root}", flush=True)
  if not args.status:
    print(f"stopped: {train(root, fields, milestones, args)}", flush=True)
  for line in status_lines(root, fields, milestones):
    print(line, flush=True)
  if args.pack:
    pieces = pack(root, args.pack, args.piece_mb)
    print(f"packed {root} into {len(pieces)} pieces of at most {args.piece_mb} MB", flush=True)


def main(argv=None) -> int:
  enable_compilation_cache()
  return exit_status("table1_long", _main, argv)


if __name__ == "__main__":
  end_process(main())
