"""Table I: novel-view synthesis of the four fields on both tasks (paper Section III-A).

  python experiments/table1.py --preset tiny [--steps N] [--out experiments/results/table1]

For each task: the multi-view dataset of the preset (generated if missing, under data/; one found
there must have been made with the preset's settings), then train-render and eval-render of
kpnerf, kpnerf_nolocal, nerf and nerf_lowdim (each resumes its run folder if it exists), then
`table1.json` and `table1.md` in the paper's layout, with the paper's numbers beside ours. A
table can be built over several calls: `--models` a subset, then `--include` the earlier
table1.json (made with the same preset and overrides) to keep its rows.
"""

from __future__ import annotations

import argparse
import pathlib
import shutil
import time

from kpnerf_jax import config, ensure_dataset, reproduce
from kpnerf_jax._util import enable_compilation_cache, provenance, repo_relative_fields, write_text
from kpnerf_jax.cli import add_render_options, render_overrides
from kpnerf_jax.errors import KpnerfError, end_process, exit_status
from kpnerf_jax.train import checkpoint as ckpt

MODELS, PAPER = reproduce.MODELS, reproduce.PAPER_TABLE1


def load_includes(files: list[str], preset: str, over: dict) -> tuple[dict, dict]:
  """Rows and run records of earlier table1.json files made with the same preset and overrides:
  (rows[task][model], runs[task]); a later file's row replaces an earlier one's."""
  rows: dict = {}
  meta: dict = {}
  for f in files:
    if not pathlib.Path(f).is_file():
      raise KpnerfError(f"--include {f}: no such file")
    old = ckpt.read_json(pathlib.Path(f), "table1.json")
    if "results" not in old:
      raise KpnerfError(f"{f} is not a table1.json (no 'results')")
    if (old.get("preset"), old.get("overrides")) != (preset, over):
      raise KpnerfError(
        f"--include {f} was made with other settings (preset {old.get('preset')}, "
        f"overrides {old.get('overrides')}; this call: preset {preset}, overrides {over})"
      )
    for t, r in old["results"].items():
      rows.setdefault(t, {}).update(r)
      task_meta = meta.setdefault(t, {"models": {}})
      record = old.get("runs", {}).get(t, {})
      task_meta.update(
        {k: v for k, v in record.items() if k != "models"}
      )  # the task's data time, provenance
      for m in r:  # a replaced row takes its own file's run record, or none
        task_meta["models"].pop(m, None)
      task_meta["models"].update(record.get("models", {}))
  return rows, meta


def _main(argv=None) -> None:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--preset", default="tiny")
  p.add_argument("--steps", type=int, help="training steps per model (default: the preset's)")
  p.add_argument("--tasks", nargs="+", default=["block", "door"])
  p.add_argument("--models", nargs="+", default=list(MODELS))
  p.add_argument("--max-frames", type=int, help="evaluate at most this many test frames")
  p.add_argument("--runs", default="runs/table1")
  p.add_argument("--out", default="experiments/results/table1")
  p.add_argument("--quiet", action="store_true", help="no progress bars")
  add_render_options(p)
  p.add_argument(
    "--include", nargs="*", default=[], help="earlier table1.json files whose rows to keep"
  )
  p.add_argument(
    "--export", nargs="*", default=[], help="models whose run folders to pack as .tar.gz into --out"
  )
  args = p.parse_args(argv)
  over = render_overrides(args, args.steps)
  # Validated up front, before any data or include is read.
  cfgs = {m: config.shared_render_config(m, args.preset, over) for m in args.models}
  rows, meta = load_includes(args.include, args.preset, over)
  out = pathlib.Path(args.out)
  for task in args.tasks:
    data = pathlib.Path(f"data/{task}_{args.preset}_multi")
    t0 = time.time()
    ensure_dataset(config.data_config(task, args.preset), data, progress=not args.quiet)
    rows.setdefault(task, {})
    meta[task] = {
      "provenance": provenance(),
      "data_s": round(time.time() - t0, 1),
      "models": meta.get(task, {}).get("models", {}),
    }
    for model in args.models:
      run = pathlib.Path(args.runs) / args.preset / f"{task}_{model}"
      res, info = reproduce.train_and_evaluate(
        cfgs[model], data, run, run / "eval_test.png", args.max_frames, progress=not args.quiet
      )
      ckpt.write_json(run / "eval_test.json", res)
      rows[task][model] = repo_relative_fields(res)
      meta[task]["models"][model] = info | {"provenance": provenance()}
      print(
        f"{task} {model}: PSNR {res['psnr']:.2f} dB, object PSNR {res['object_psnr']:.2f} dB, "
        f"train {info['train_s']:.0f} s",
        flush=True,
      )
      out.mkdir(parents=True, exist_ok=True)
      shutil.copyfile(run / "eval_test.png", out / f"table1_{task}_{model}.png")
      if model in args.export:
        shutil.make_archive(
          str(out / f"run_{task}_{model}"), "gztar", root_dir=run.parent, base_dir=run.name
        )
      ckpt.write_json(
        out / "table1.json",
        {"preset": args.preset, "overrides": over, "results": rows, "runs": meta, "paper": PAPER},
      )  # after each model
  write_text(out / "table1.md", reproduce.table1_markdown(rows))
  print((out / "table1.md").read_text())


def main(argv=None) -> int:
  enable_compilation_cache()
  return exit_status("table1", _main, argv)


if __name__ == "__main__":
  end_process(main())
