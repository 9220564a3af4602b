"""`kpnerf <verb>`: parse the arguments, build the config, call one library function.

Bad input ends in one line, `kpnerf <verb>: error: ...`, and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
from typing import Sequence

from kpnerf_jax.errors import KpnerfError


class _Parser(argparse.ArgumentParser):
  def error(self, message: str):  # one line instead of usage + error
    self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _enable_compilation_cache() -> None:
  """JAX's persistent compilation cache: MJX compiles take 10-20 s each on a CPU."""
  import jax

  path = os.environ.get("KPNERF_JAX_CACHE", str(pathlib.Path.home() / ".cache" / "kpnerf_jax" / "jax"))
  if path and path != "0":
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def _write_json(path: pathlib.Path, obj) -> None:
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
  tmp.write_text(json.dumps(obj, indent=1, sort_keys=True) + "\n")
  tmp.replace(path)


def cmd_data(args) -> int:
  from kpnerf_jax import config
  from kpnerf_jax.data.generate import generate

  cfg = config.data_config(args.env, args.preset, args.views, episodes=args.episodes,
                           steps=args.steps, size=args.size, seed=args.seed)
  out = pathlib.Path(args.out or f"data/{cfg.env}_{args.preset}_{cfg.views}")
  meta = generate(cfg, out, overwrite=args.overwrite, progress=not args.quiet)
  s = meta["run_stats"]
  print(f"wrote {out}: {meta['counts']['frames']} frames ({cfg.episodes} episodes x {cfg.steps} "
        f"steps, {cfg.views}-view, {cfg.size}px); objects moved in {100 * s['moving_fraction']:.1f}% "
        f"of frames; simulation {s['sim_seconds']:.1f} s, rendering {s['frames_per_second']:.1f} frames/s")
  return 0


def cmd_show_data(args) -> int:
  from kpnerf_jax.data.store import load
  from kpnerf_jax.eval.figures import contact_sheet

  ds = load(args.dir, verify=not args.no_verify)
  out = contact_sheet(ds, args.out or pathlib.Path(args.dir) / "contact_sheet.png",
                      episodes=args.episodes, columns=args.columns)
  print(f"wrote {out}")
  return 0


def cmd_bench(args) -> int:
  from kpnerf_jax.bench import bench_sim

  for name in ("batch", "render_batch", "sizes"):
    if any(v <= 0 for v in getattr(args, name)):
      raise KpnerfError(f"--{name.replace('_', '-')} values must be positive")
  results = bench_sim(batches=tuple(args.batch), render_batches=tuple(args.render_batch),
                      sizes=tuple(args.sizes), steps=args.steps, repeats=args.repeats)
  if args.out:
    _write_json(pathlib.Path(args.out), results)
    print(f"wrote {args.out}")
  return 0


def build_parser() -> argparse.ArgumentParser:
  p = _Parser(prog="kpnerf", description="Keypoint-conditioned NeRF, dynamics and MPC in JAX.")
  sub = p.add_subparsers(dest="verb", required=True, parser_class=_Parser)

  d = sub.add_parser("data", help="generate a dataset of exploration rollouts",
                     description="Batched MJX rollouts of the exploration policy, rendered from the "
                     "fixed camera (and a moving camera for --views multi), written atomically.")
  d.add_argument("--env", default="block", help="task: block or door (default block)")
  d.add_argument("--preset", default="tiny", help="tiny (CPU, seconds) or paper (200x50, 128px)")
  d.add_argument("--views", default="multi", help="multi (fixed + moving camera) or single")
  d.add_argument("--episodes", type=int, help="number of episodes (default: the preset's)")
  d.add_argument("--steps", type=int, help="control steps per episode (default: the preset's)")
  d.add_argument("--size", type=int, help="image side in pixels, a multiple of 8 in [16, 512]")
  d.add_argument("--seed", type=int, help="random seed (default 0); same seed, same bytes")
  d.add_argument("--out", help="output folder (default data/<env>_<preset>_<views>)")
  d.add_argument("--overwrite", action="store_true", help="replace an existing dataset folder")
  d.add_argument("--quiet", action="store_true", help="no progress bar")
  d.set_defaults(fn=cmd_data)

  s = sub.add_parser("show-data", help="write a PNG contact sheet of a dataset",
                     description="Fixed and moving views across episodes of a dataset, as a PNG.")
  s.add_argument("dir", help="dataset folder")
  s.add_argument("--out", help="PNG path (default DIR/contact_sheet.png)")
  s.add_argument("--episodes", type=int, default=2, help="episodes to show (default 2)")
  s.add_argument("--columns", type=int, default=8, help="frames per episode (default 8)")
  s.add_argument("--no-verify", action="store_true", help="skip the sha256 checks")
  s.set_defaults(fn=cmd_show_data)

  b = sub.add_parser("bench", help="benchmarks (sim: env-steps/s and frames/s)",
                     description="Batched env-steps/s and rendered frames/s on the default JAX device.")
  b.add_argument("what", choices=["sim"], help="what to measure")
  b.add_argument("--batch", type=int, nargs="+", default=[1, 16, 64], help="scenes stepped at once")
  b.add_argument("--render-batch", type=int, nargs="+", default=[1, 16], help="frames rendered at once")
  b.add_argument("--sizes", type=int, nargs="+", default=[64, 128], help="image sizes")
  b.add_argument("--steps", type=int, default=20, help="control steps per timed call")
  b.add_argument("--repeats", type=int, default=3, help="timed calls (best is kept)")
  b.add_argument("--out", help="write the results as JSON here")
  b.set_defaults(fn=cmd_bench)
  return p


def main(argv: Sequence[str] | None = None) -> int:
  parser = build_parser()
  args = parser.parse_args(argv)
  prog = f"kpnerf {args.verb}"
  try:
    _enable_compilation_cache()
    return args.fn(args)
  except KpnerfError as e:
    print(f"{prog}: error: {e}", file=sys.stderr)
    return 2
  except KeyboardInterrupt:
    print(f"{prog}: interrupted", file=sys.stderr)
    return 130


if __name__ == "__main__":
  sys.exit(main())
