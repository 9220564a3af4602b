"""Figure 7 under several protocols: one table of method x planner x goal image x cost per task.

Each row is one `evaluate_mpc` call (its own compile; trials batched): the scripted expert, the
true-cost oracle (CEM and iCEM), oracle_keypoints (perfect keypoints and a perfect model under
every goal image and representation cost), the learned methods where their runs are given, and
random actions. A row reports the success rate, its 95% Wilson interval, the final error and the
number of trials; the paper's configuration (`MPC_PROTOCOLS["paper"]`: CEM, the goal image with
the hand at home, eq. (9) on every keypoint summed over the horizon) is marked. Finished rows are
kept in the JSON, so the same command continues an interrupted table.

  kpnerf data --env block --preset tiny --views single --episodes 20 --steps 20 --out data/block_tiny_single
  kpnerf data --env door --preset tiny --views single --episodes 20 --steps 20 --out data/door_tiny_single
  python experiments/figure7_protocols.py --data block=data/block_tiny_single \\
      --data door=data/door_tiny_single --trials 16 --out experiments/results/figure7

Learned rows: `--learned block:kpnerf=RUN,DYN` (a train-render or train-vae run and its train-dyn
run) adds that method's rows on that task.

`--collect TASK=DIR ... --machine M` adds eval-mpc JSONs made elsewhere (DIR/NAME_PROTOCOL_PRESET.json,
as `experiments/closed_loop_gpu.sh`'s rows stage writes them) to the table's "closed_loop" part:
one row per file, named by NAME (bound, paper_kpnerf, nerf, vae, perfect, perfect_dyn, bound_sim,
...) with the protocol, the CEM budget and the machine it ran on.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time
from typing import Any

import jax

from kpnerf_jax import config
from kpnerf_jax._util import (
  enable_compilation_cache,
  provenance,
  renamed_prefixes,
  rewrite_prefixes,
  write_json,
  write_text,
)
from kpnerf_jax.errors import KpnerfError, end_process, exit_status

# A row's protocol: (planner, goal image, cost). Cost names: "eq9-{all|objects}[+reach[-behind]]-
# {sum|final}" (config.cost_name), "true" (the oracle's), "-" (no planning).
PAPER = ("cem", "home", "eq9-all-sum")
BEST = ("icem", "scripted", "eq9-objects+reach-behind-sum")
PROTOCOLS: dict[str, list[tuple[str, str, str]]] = {
  "expert": [("-", "-", "-")],
  "random": [("-", "-", "-")],
  "oracle": [("cem", "-", "true"), ("icem", "-", "true")],
  "oracle_keypoints": [
    BEST,
    PAPER,
    ("cem", "scripted", "eq9-all-sum"),  # the paper's but for the goal image
    ("cem", "push_end", "eq9-all-sum"),
    ("icem", "home", BEST[2]),  # the best but for the goal image
    ("icem", "push_end", BEST[2]),
    ("icem", "scripted", "eq9-all-sum"),  # the best but for the cost
    ("icem", "scripted", "eq9-objects-sum"),
    ("icem", "scripted", "eq9-objects+reach-sum"),
    ("cem",) + BEST[1:],  # the best but for the planner
    ("icem", "scripted", "eq9-objects+reach-behind-final"),  # ...but for the horizon's end
  ],
  "learned": [PAPER, BEST, ("cem", "scripted", "eq9-all-sum")],
}
# The order the table is filled in (each entry for every task): the ceilings, the best protocol
# and the paper's, then one change at a time.
PRIORITY = [("expert", 0), ("oracle", 0)] + [("oracle_keypoints", i) for i in range(3)]
PRIORITY += [("random", 0)] + [("oracle_keypoints", i) for i in range(3, 11)]
PRIORITY += [("oracle", 1)] + [("learned", i) for i in range(3)]


def mpc_settings(planner: str, goal: str, cost: str) -> dict[str, Any]:
  """MPCConfig overrides of a row's protocol (the goal image of a method that ignores it: home,
  which needs no scripted push in the program). `cost` is config.cost_name's form."""
  over: dict[str, Any] = {"planner": planner if planner != "-" else "cem"}
  over["goal_image"] = goal if goal != "-" else "home"
  if cost.startswith("eq9-"):
    body, _, how = cost[len("eq9-") :].rpartition("-")
    keypoints, _, reach = body.partition("+")
    over.update(keypoints=keypoints, cem_cost=how, reach_weight=REACH_WEIGHT if reach else 0.0)
    if reach:
      over["reach_to"] = "behind" if reach == "reach-behind" else "nearest"
  return over


REACH_WEIGHT = 1.0  # of the +reach costs: metres^2 against eq. (9)'s metres^2


def row_key(task: str, method: str, planner: str, goal: str, cost: str) -> str:
  return f"{task}/{method}/{planner}/{goal}/{cost}"


def summary_row(task, method, planner, goal, cost, res) -> dict[str, Any]:
  return {
    "task": task,
    "method": method,
    "planner": planner,
    "goal_image": goal,
    "cost": cost,
    "paper_protocol": bool(res["protocol"]["paper"]),
    "trials": res["trials"],
    "success_rate": res["success_rate"],
    "success_ci95": res["success_ci95"],
    "final_error_mean": res["final_error_mean"],
    "initial_error_mean": res["initial_error_mean"],
    "error_unit": res["error_unit"].split()[0],
    "success_rate_strict": res.get("success_rate_strict"),
    "s_per_control_step": res["s_per_control_step"],
    "compile_s": res["compile_s"],
  }


def markdown(table: dict[str, Any]) -> str:
  lines = [
    "# Figure 7 under several protocols",
    "",
    f"{table['machine']}; {table['trials']} trials x {table['steps']} control steps a row, seed "
    f"{table['seed']}, the tiny preset (CEM {table['cem']}; oracles {table['oracle_budget']}); "
    f"commit {table['provenance']['git_commit'][:10]}. **Bold**: the paper's configuration "
    "(CEM, goal image with the hand at home, eq. (9) on every keypoint summed over the horizon). "
    "Costs: eq9-{all|objects}[+reach]-{sum|final}; true: the oracle's ground-truth cost.",
    "",
  ]
  for task in table["tasks"]:
    rows = [r for r in table["rows"].values() if r["task"] == task]
    unit = rows[0]["error_unit"] if rows else ""
    lines += [
      f"## {task}",
      "",
      f"| method | planner | goal image | cost | success | 95% CI | final error ({unit}; from) | trials |",
      "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
      cells = [
        r["method"],
        r["planner"],
        r["goal_image"],
        r["cost"],
        f"{r['success_rate']:.2f}",
        f"{r['success_ci95'][0]:.2f}-{r['success_ci95'][1]:.2f}",
        f"{r['final_error_mean']:.3f} ({r['initial_error_mean']:.3f})",
        str(r["trials"]),
      ]
      if r["paper_protocol"]:
        cells = [f"**{c}**" for c in cells]
      lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
  if table.get("closed_loop"):
    lines += closed_loop_markdown(table["closed_loop"])
  return "\n".join(lines)


# closed_loop_gpu.sh's row names: what each one is (the learned methods under their own dynamics).
ROW_NAMES = {
  "bound": "KP-NeRF, the bound recipe (learned keypoints, learned dynamics)",
  "bound_big": "KP-NeRF, the bound recipe; the table's dynamics",
  "bound_cover_big": "the same, keypoints also held where the robot covers them (--track cover)",
  "paper_kpnerf": "KP-NeRF as in the paper",
  "paper_kpnerf_big": "KP-NeRF as in the paper; the table's dynamics",
  "nerf": "NeRF (128-d embedding)",
  "nerf_big": "NeRF; the table's dynamics",
  "vae": "VAE (18-d latent)",
  "vae_big": "VAE; the table's dynamics",
  "perfect": "perfect keypoints and the simulator (oracle_keypoints)",
  "perfect_dyn": "perfect keypoints, learned dynamics (oracle_keypoints_dyn)",
  "perfect_dyn_big": "perfect keypoints, the table's dynamics",
  "bound_sim": "the bound recipe's keypoints, the simulator as the model (kpnerf_sim)",
  "expert": "expert (the scripted push, true state)",
  "oracle": "oracle (CEM on MJX, the true cost)",
  "random": "random actions",
}


def collected_row(name: str, protocol: str, preset: str, res: dict[str, Any]) -> dict[str, Any]:
  """A closed-loop row from one eval-mpc JSON."""
  cfg = res["config"]
  oracle = res["method"] in ("oracle", "oracle_keypoints", "kpnerf_sim")
  budget = (
    f"{cfg['oracle_population']} x {cfg['oracle_iterations']}"
    if oracle
    else f"{cfg['cem']['population']} x {cfg['cem']['iterations']}"
  )
  return {
    "task": res["task"],
    "name": name,
    "what": ROW_NAMES.get(name, name),
    "method": res["method"],
    "protocol": protocol,
    "preset": preset,
    "planner": res["protocol"]["planner"],
    "goal_image": res["protocol"]["goal_image"],
    "cost": res["protocol"]["cost"],
    "track": res["protocol"]["track"],
    "budget": f"{budget}, horizon {cfg['cem']['horizon']}",
    "trials": res["trials"],
    "steps": res["steps"],
    "seed": cfg["seed"],
    "success_rate": res["success_rate"],
    "success_ci95": res["success_ci95"],
    "final_error_mean": res["final_error_mean"],
    "initial_error_mean": res["initial_error_mean"],
    "error_unit": res["error_unit"].split()[0],
    "dyn_step": res.get("dyn_step"),
    "object_keypoints": (res.get("robot_probe") or {}).get("object_keypoints"),
    "s_per_control_step": res["s_per_control_step"],
  }


def collect(
  table: dict[str, Any], items: list[str], machine: str, rename: dict[str, str] | None = None
) -> dict[str, Any]:
  """The rows of `items` (TASK=DIR of NAME_PROTOCOL_PRESET.json files) into table["closed_loop"],
  each file's full JSON beside its row (`results`), the path prefixes of `rename` (OLD: NEW, the
  machine's run folders) written as NEW in both."""
  part = table.setdefault("closed_loop", {"rows": {}})
  part.setdefault("results", {})
  rename = rename or {}
  if rename:
    part["paths_renamed"] = sorted({*part.get("paths_renamed", []), *renamed_prefixes(rename)})
  for item in items:
    task, _, folder = item.partition("=")
    files = sorted(pathlib.Path(folder).glob("*.json"))
    if not task or not files:
      raise KpnerfError(f"--collect wants TASK=DIR of eval-mpc JSONs, got {item!r}")
    for f in files:
      name, protocol, preset = f.stem.rsplit("_", 2)
      res = json.loads(rewrite_prefixes(f.read_text(), rename))
      if res.get("interrupted") or res.get("task") != task:
        raise KpnerfError(f"{f}: an interrupted run or not of the {task} task")
      row = collected_row(name, protocol, preset, res)
      row["machine"] = machine
      row["commit"] = (res.get("provenance") or {}).get("git_commit")
      key = f"{task}/{name}/{protocol}/{preset}"
      part["rows"][key] = row
      part["results"][key] = {k: v for k, v in res.items() if k != "per_trial"}
  return table


def closed_loop_markdown(part: dict[str, Any]) -> list[str]:
  rows = list(part["rows"].values())
  lines = [
    "## From pixels: the learned methods, the diagnostic rows and the remedies",
    "",
    "Each row one eval-mpc JSON (trial seed 9001, never used in training), its machine and budget "
    "in the columns; `best`: iCEM, the scripted push's last frame as the goal image, eq. (9) on "
    "the object keypoints plus the reach term behind the object, keypoints read with memory "
    "(for NeRF and VAE, whose z has no keypoints: eq. (9) on all of z, no reach term); "
    "`paper`: the paper's protocol.",
    "",
  ]
  for task in sorted({r["task"] for r in rows}):
    for preset in ("tiny", "paper"):
      sel = [r for r in rows if r["task"] == task and r["preset"] == preset]
      if not sel:
        continue
      order = list(ROW_NAMES)
      sel.sort(key=lambda r: (order.index(r["name"]) if r["name"] in order else 99, r["protocol"]))
      unit = sel[0]["error_unit"]
      lines += [
        f"### {task}, the {preset} preset's CEM budget",
        "",
        f"| row | protocol | success | 95% CI | final error ({unit}; from) | trials x steps | budget | machine |",
        "|---|---|---|---|---|---|---|---|",
      ]
      for r in sel:
        planned = r["method"] not in ("expert", "random")  # no protocol, no budget
        lines.append(
          f"| {r['what']} | {r['protocol'] if planned else '-'} | {r['success_rate']:.2f} | "
          f"{r['success_ci95'][0]:.2f}-{r['success_ci95'][1]:.2f} | "
          f"{r['final_error_mean']:.3f} ({r['initial_error_mean']:.3f}) | "
          f"{r['trials']} x {r['steps']} | {r['budget'] if planned else '-'} | {r['machine']} |"
        )
      lines.append("")
  return lines


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--data", action="append", default=[], help="TASK=DATASET (single-view)")
  p.add_argument("--tasks", nargs="+", default=["block", "door"])
  p.add_argument("--methods", nargs="+", default=["expert", "oracle", "oracle_keypoints", "random"])
  p.add_argument("--learned", action="append", default=[], help="TASK:METHOD=RUN,DYN")
  p.add_argument("--trials", type=int, default=16)
  p.add_argument("--expert-trials", type=int, default=64, help="trials of expert and random")
  p.add_argument("--steps", type=int, default=40)
  p.add_argument("--horizon", type=int, default=10)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--chunk", type=int, help="trials per jitted call")
  p.add_argument("--machine", default="2-core CPU (shared with other jobs)")
  p.add_argument("--out", default="experiments/results/figure7")
  p.add_argument("--only", nargs="*", default=[], help="run only rows whose key contains these")
  p.add_argument(
    "--collect", nargs="+", default=[], help="TASK=DIR of eval-mpc JSONs to add (no trials run)"
  )
  p.add_argument(
    "--rename", nargs="*", default=[], help="OLD=NEW path prefixes to rewrite in collected JSONs"
  )
  args = p.parse_args(argv)
  enable_compilation_cache()
  return exit_status("figure7_protocols", run, args)


def run(args) -> int:
  from kpnerf_jax.control.mpc import evaluate_mpc

  data = dict(d.split("=", 1) for d in args.data)
  learned: dict[tuple[str, str], tuple[str, str]] = {}
  for item in args.learned:
    head, _, paths = item.partition("=")
    task, _, method = head.partition(":")
    run_dir, _, dyn = paths.partition(",")
    if not (task and method and run_dir and dyn):
      raise KpnerfError(f"--learned wants TASK:METHOD=RUN,DYN, got {item!r}")
    learned[(task, method)] = (run_dir, dyn)
  out = pathlib.Path(args.out)
  jpath, mpath = out / "figure7_protocols.json", out / "figure7_protocols.md"
  table = json.loads(jpath.read_text()) if jpath.exists() else {"rows": {}, "results": {}}
  if args.collect:  # rows run elsewhere: nothing else changes
    collect(table, args.collect, args.machine, dict(r.split("=", 1) for r in args.rename))
    write_json(jpath, table)
    write_text(mpath, markdown(table))
    return 0
  for task in args.tasks:
    if task not in data:
      raise KpnerfError(f"--data names no dataset of the {task} task")
  base = config.mpc_config("tiny", trials=args.trials, steps=args.steps, seed=args.seed)
  table.update(
    machine=args.machine,
    tasks=args.tasks,
    trials=args.trials,
    steps=args.steps,
    seed=args.seed,
    cem=f"{base.cem.population} x {base.cem.iterations}, {base.cem.elites} elites, horizon "
    f"{args.horizon}",
    oracle_budget=f"{base.oracle_population} x {base.oracle_iterations}",
    reach_weight=REACH_WEIGHT,
    command="python experiments/figure7_protocols.py " + " ".join(sys.argv[1:]),
  )
  todo = []
  for kind, i in PRIORITY:
    for task in args.tasks:
      methods = [m for (t, m) in learned if t == task] if kind == "learned" else [kind]
      for method in methods:
        if method in args.methods or kind == "learned":
          todo.append((task, method) + PROTOCOLS[kind][i])
  for task, method, planner, goal, cost in todo:
    key = row_key(task, method, planner, goal, cost)
    if key in table["rows"] or (args.only and not any(o in key for o in args.only)):
      continue
    trials = args.expert_trials if method in ("expert", "random") else args.trials
    cfg = config.mpc_config(
      "tiny",
      trials=trials,
      steps=args.steps,
      seed=args.seed,
      cem_horizon=args.horizon,
      **mpc_settings(planner, goal, cost),
    )
    run_dir, dyn = learned.get((task, method), (None, None))
    t0 = time.time()
    print(f"figure7_protocols: {key} ...", file=sys.stderr, flush=True)
    jax.clear_caches()
    try:
      res = evaluate_mpc(task, method, cfg, data[task], run=run_dir, dyn=dyn, chunk=args.chunk)
    except KpnerfError as e:  # a protocol this method cannot take (no object keypoint left)
      print(f"figure7_protocols: {key}: not run ({e})", file=sys.stderr, flush=True)
      table["skipped"] = {**table.get("skipped", {}), key: str(e)}
      continue
    row = summary_row(task, method, planner, goal, cost, res)
    print(
      f"figure7_protocols: {key}: {100 * row['success_rate']:.0f}% of {row['trials']} "
      f"({time.time() - t0:.0f} s)",
      file=sys.stderr,
      flush=True,
    )
    table["rows"][key] = row
    table["results"][key] = res
    table["provenance"] = provenance()
    write_json(jpath, table)
    write_text(mpath, markdown(table))
  if table["rows"]:
    table["provenance"] = table.get("provenance") or provenance()
    write_json(jpath, table)
    write_text(mpath, markdown(table))
  return 0


if __name__ == "__main__":
  end_process(main())
