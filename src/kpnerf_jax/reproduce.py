"""`kpnerf reproduce`: the paper's three experiments in resumable stages (`make reproduce`).

    data     multi-view (200 x 50) and single-view (1,000 x 50) datasets of both tasks
    table1   the four fields trained and evaluated on both tasks (Table I, Fig. 3)
    figure4  F_dyn on kpnerf keypoints and nerf embeddings; video prediction (Figs. 4-5)
    figure7  the VAE and its dynamics; MPC for kpnerf, nerf, vae, oracle, random (Figs. 6-7;
             oracle_keypoints too, if named in --methods)

Everything lands in OUT: data/, runs/ (render, dyn, vae run folders), results/ (JSON, tables,
pictures) and results/stages.json (what each stage did and how long it took). A stage skips
what it already finished (its result JSON exists) and resumes a half-trained run from its
checkpoint, so an interrupted call is repeated with the same command. `--budget-s` stops
before starting a piece of work once that many seconds have passed, so a run can be spread
over several calls of a time-limited machine.
"""

from __future__ import annotations

import json
import pathlib
import sys
import time
from typing import Any

from kpnerf_jax import config
from kpnerf_jax._util import provenance, repo_relative_fields, write_json, write_text
from kpnerf_jax.errors import KpnerfError

STAGES = ("data", "table1", "figure4", "figure7")
MODELS = ("nerf_lowdim", "nerf", "kpnerf_nolocal", "kpnerf")
LABELS = {
  "nerf_lowdim": "NeRF low dim",
  "nerf": "NeRF",
  "kpnerf_nolocal": "KP-NeRF w/o local encoding",
  "kpnerf": "KP-NeRF (ours)",
}
# Table I of the paper: (PSNR, MSE) for block, door.
PAPER_TABLE1 = {
  "nerf_lowdim": ((18.30, 0.0154), (23.00, 0.0050)),
  "nerf": ((20.42, 0.0095), (23.19, 0.0050)),
  "kpnerf_nolocal": ((12.86, 0.0524), (12.99, 0.0512)),
  "kpnerf": ((22.85, 0.0054), (23.65, 0.0045)),
}
VIDEO_REPS = ("kpnerf", "nerf")
MPC_METHODS, FIGURE7_METHODS = config.MPC_METHODS, config.FIGURE7_METHODS


class OutOfBudget(Exception):
  pass


def table1_markdown(rows: dict) -> str:
  """Table I in the paper's layout, ours beside the paper's, with the static-scene floor."""
  tasks = [t for t in ("block", "door") if t in rows]
  head = (
    "| | "
    + " | ".join(
      f"{t} PSNR | {t} MSE | {t} object PSNR | paper {t} PSNR | paper {t} MSE" for t in tasks
    )
    + " |"
  )
  lines = [head, "|---" * (1 + 5 * len(tasks)) + "|"]
  for m in MODELS:
    cells = [LABELS[m]]
    for t in tasks:
      r = rows[t].get(m)
      p = PAPER_TABLE1[m][("block", "door").index(t)]
      cells += (
        [f"{r['psnr']:.2f}", f"{r['mse']:.4f}", f"{r['object_psnr']:.2f}"] if r else ["-"] * 3
      )
      cells += [f"{p[0]:.2f}", f"{p[1]:.4f}"]
    lines.append("| " + " | ".join(cells) + " |")
  floors = [
    f"{t}: {next(iter(rows[t].values()))['static_floor_psnr']:.2f} dB" for t in tasks if rows[t]
  ]
  lines += [
    "",
    "Static-scene floor (the scene rendered with every moving body removed): " + ", ".join(floors),
  ]
  return "\n".join(lines) + "\n"


def figure4_curves(results: dict) -> dict:
  """figure4.json's results -> video_curves' lines: per task and representation, the predicted,
  encoded (ceiling) and hold (its own field rendering the first frame's z: the floor) PSNR per
  step."""
  return {
    task: {
      f"{r} ({name})": v["per_step"][f"{key}_psnr"]
      for r, v in reps.items()
      for name, key in (("predicted", "pred"), ("encoded", "encoded"), ("hold", "hold"))
    }
    for task, reps in results.items()
  }


def _finished(run: pathlib.Path, cfg: Any, steps: int) -> bool:
  """Whether `run` already holds a checkpoint at `steps` of this very config."""
  from kpnerf_jax.train import checkpoint as ckpt

  if not (run / ckpt.CONFIG).exists():
    return False
  saved = json.loads((run / ckpt.CONFIG).read_text())
  if not isinstance(saved.get("config"), dict):
    return False
  if config.fill_defaults(type(cfg), saved["config"]) != json.loads(
    json.dumps(config.to_dict(cfg))
  ):
    return False
  rows = ckpt.read_metrics(run)
  return bool(rows) and rows[-1]["step"] >= steps and (run / "checkpoints" / str(steps)).exists()


def train_and_evaluate(
  cfg: Any,
  data: pathlib.Path,
  run: pathlib.Path,
  grid: pathlib.Path,
  max_frames: int | None,
  progress: bool = True,
  reuse_finished: bool = False,
) -> tuple[dict[str, Any], dict[str, Any]]:
  """Trains (or resumes) a train-render run and evaluates it on the test split: (eval-render
  result, {config, train_s, eval_s, last_metrics}). `reuse_finished` evaluates a run that already
  holds the last checkpoint of this config without the resume checks (a run trained elsewhere,
  on a copy of the data)."""
  from kpnerf_jax.eval.render_eval import evaluate_render
  from kpnerf_jax.train import checkpoint as ckpt
  from kpnerf_jax.train.render import train_render

  t0 = time.time()
  if reuse_finished and _finished(run, cfg, cfg.steps):
    last = ckpt.read_metrics(run)[-1]
  else:
    last = train_render(cfg, data, run, resume=(run / ckpt.CONFIG).exists(), progress=progress)
  t1 = time.time()
  res = evaluate_render(run, data, "test", max_frames=max_frames, grid=grid, progress=progress)
  return res, {
    "config": config.to_dict(cfg),
    "train_s": round(t1 - t0, 1),
    "eval_s": round(time.time() - t1, 1),
    "last_metrics": last,
  }


class Reproduction:
  def __init__(
    self,
    out: str | pathlib.Path,
    preset: str = "paper",
    tasks=("block", "door"),
    budget_s: float | None = None,
    render_over: dict | None = None,
    dyn_over: dict | None = None,
    vae_over: dict | None = None,
    mpc_over: dict | None = None,
    data_over: dict | None = None,
    single_over: dict | None = None,
    max_eval_frames: int | None = 200,
    video_episodes: int | None = None,
    horizon: int | None = None,
    models=MODELS,
    methods=FIGURE7_METHODS,
    progress: bool = True,
  ):
    self.out = pathlib.Path(out)
    self.preset, self.tasks, self.budget_s = preset, tuple(tasks), budget_s
    self.render_over, self.dyn_over, self.vae_over = (
      render_over or {},
      dyn_over or {},
      vae_over or {},
    )
    self.mpc_over, self.data_over, self.single_over = (
      mpc_over or {},
      data_over or {},
      single_over or {},
    )
    self.max_eval_frames, self.video_episodes, self.horizon, self.progress = (
      max_eval_frames,
      video_episodes,
      horizon,
      progress,
    )
    self.models, self.methods = tuple(models), tuple(methods)
    bad = sorted(set(self.models) - set(MODELS)) + sorted(set(self.methods) - set(MPC_METHODS))
    if bad:
      raise KpnerfError(f"unknown model(s) or method(s): {', '.join(bad)}")
    # Bad settings of a late stage fail here, not after the early stages have run.
    for m in self.models:
      self.render_config(m)
    config.dyn_config(preset, **self.dyn_over)
    config.vae_config(preset, **self.vae_over)
    config.mpc_config(preset, protocol="paper", **self.mpc_over)
    self.t0 = time.time()
    self.results = self.out / "results"
    self.stages_path = self.results / "stages.json"
    self.stages = json.loads(self.stages_path.read_text()) if self.stages_path.exists() else {}
    # Finished pieces are reused by name, so one OUT holds one set of settings.
    settings = json.loads(
      json.dumps(
        {
          "preset": preset,
          "render": self.render_over,
          "dyn": self.dyn_over,
          "vae": self.vae_over,
          "mpc": self.mpc_over,
          "data": self.data_over,
          "single": self.single_over,
          "max_eval_frames": max_eval_frames,
          "video_episodes": video_episodes,
          "horizon": horizon,
        }
      )
    )
    old = self.stages.get("settings")
    if old is not None and old != settings:
      changed = sorted(k for k in set(old) | set(settings) if old.get(k) != settings.get(k))
      raise KpnerfError(
        f"{self.out} holds a reproduction with other settings ({', '.join(changed)}); "
        f"repeat its command or choose another --out"
      )
    self.stages["settings"] = settings
    for t in self.tasks:
      config.check_task(t)

  # -- bookkeeping ------------------------------------------------------------------------
  def _check_budget(self, what: str) -> None:
    """Stops before `what` once the budget is spent; else logs its start (one line, stderr)."""
    elapsed = time.time() - self.t0
    if self.budget_s is not None and elapsed > self.budget_s:
      raise OutOfBudget(what)
    print(f"reproduce [{elapsed:5.0f} s] {what}", file=sys.stderr, flush=True)

  def _record(self, stage: str, **info: Any) -> None:
    entry = self.stages.setdefault(stage, {"seconds": 0.0, "calls": 0})
    entry.update({k: v for k, v in info.items() if k != "seconds"})
    entry["seconds"] = round(entry["seconds"] + info.get("seconds", 0.0), 1)
    write_json(self.stages_path, self.stages)

  def data_dir(self, task: str, views: str) -> pathlib.Path:
    return self.out / "data" / f"{task}_{views}"

  def render_config(self, model: str) -> config.RenderTrainConfig:
    """`model`'s train-render config: the preset with the render overrides, the keypoint losses
    for the keypoint models only."""
    return config.shared_render_config(model, self.preset, self.render_over)

  def render_run(self, task: str, model: str) -> pathlib.Path:
    return self.out / "runs" / f"{task}_{model}"

  def _meta(self) -> dict[str, Any]:
    return {
      "preset": self.preset,
      "provenance": provenance(),
      "overrides": {
        "render": self.render_over,
        "dyn": self.dyn_over,
        "vae": self.vae_over,
        "mpc": self.mpc_over,
        "data": self.data_over,
        "single": self.single_over,
      },
    }

  # -- stages -----------------------------------------------------------------------------
  def stage_data(self) -> None:
    from kpnerf_jax.data import store
    from kpnerf_jax.data.generate import ensure

    for task in self.tasks:
      for views, over in (("multi", self.data_over), ("single", self.single_over)):
        d = self.data_dir(task, views)
        if not (d / store.META).exists():
          self._check_budget(f"data {task} {views}")
        # A folder left by a call with other data settings is refused, not reused.
        ensure(
          config.data_config(task, self.preset, views, **over),
          d,
          progress=self.progress,
          verify=False,
        )

  def stage_table1(self) -> None:
    path = self.results / "table1.json"
    table = json.loads(path.read_text()) if path.exists() else {"results": {}, "runs": {}}
    for task in self.tasks:
      for model in self.models:
        if model in table["results"].get(task, {}):
          continue
        self._check_budget(f"table1 {task} {model}")
        run = self.render_run(task, model)
        cfg = self.render_config(model)
        res, info = train_and_evaluate(
          cfg,
          self.data_dir(task, "multi"),
          run,
          self.results / f"table1_{task}_{model}.png",
          self.max_eval_frames,
          self.progress,
          reuse_finished=True,
        )
        table["results"].setdefault(task, {})[model] = repo_relative_fields(res)
        table["runs"].setdefault(task, {})[model] = info
        table.update(self._meta(), paper=PAPER_TABLE1)
        write_json(path, table)
        write_text(self.results / "table1.md", table1_markdown(table["results"]))

  def stage_figure4(self) -> None:
    from kpnerf_jax.eval.figures import video_curves
    from kpnerf_jax.eval.video import evaluate_video
    from kpnerf_jax.train import checkpoint as ckpt
    from kpnerf_jax.train.dynamics import train_dyn

    path = self.results / "figure4.json"
    fig = json.loads(path.read_text()) if path.exists() else {"results": {}}
    dcfg = config.dyn_config(self.preset, **self.dyn_over)
    for task in self.tasks:
      for rep in [r for r in VIDEO_REPS if r in self.models]:  # the fields table1 trains
        if rep in fig["results"].get(task, {}):
          continue
        self._check_budget(f"figure4 {task} {rep}")
        run, dyn = self.render_run(task, rep), self.out / "runs" / f"{task}_{rep}_dyn"
        if not (run / ckpt.CONFIG).exists():
          raise KpnerfError(f"figure4 needs the table1 run {run}; run the table1 stage first")
        t0 = time.time()
        last = train_dyn(
          dcfg,
          run,
          self.data_dir(task, "single"),
          dyn,
          resume=(dyn / ckpt.CONFIG).exists(),
          progress=self.progress,
        )
        t1 = time.time()
        T = int(config.data_config(task, self.preset, "multi", **self.data_over).steps)
        horizon = self.horizon or min(20, T - 1)  # the paper's 20 steps, or what tiny episodes hold
        res = evaluate_video(
          run,
          dyn,
          self.data_dir(task, "multi"),
          horizon=horizon,
          max_episodes=self.video_episodes,
          strip=self.results / f"figure5_{task}_{rep}.png",
          progress=self.progress,
        )
        res.update(
          train_dyn_s=round(t1 - t0, 1),
          eval_s=round(time.time() - t1, 1),
          last_metrics=last,
          dyn_config=config.to_dict(dcfg),
        )
        fig["results"].setdefault(task, {})[rep] = repo_relative_fields(res)
        fig.update(self._meta())
        write_json(path, fig)
        video_curves(figure4_curves(fig["results"]), self.results / "figure4.png")

  def stage_figure7(self) -> None:
    from kpnerf_jax.control.mpc import evaluate_mpc
    from kpnerf_jax.eval.figures import success_bars
    from kpnerf_jax.train import checkpoint as ckpt
    from kpnerf_jax.train.dynamics import train_dyn
    from kpnerf_jax.train.vae import train_vae

    path = self.results / "figure7.json"
    fig = json.loads(path.read_text()) if path.exists() else {"results": {}}
    # Figure 7 is the paper's artefact: its protocol (MPC_PROTOCOLS["paper"]) under the overrides.
    mcfg = config.mpc_config(self.preset, protocol="paper", **self.mpc_over)
    dcfg = config.dyn_config(self.preset, **self.dyn_over)
    for task in self.tasks:
      single = self.data_dir(task, "single")
      for method in self.methods:
        if method in fig["results"].get(task, {}):
          continue
        if method in VIDEO_REPS and method not in self.models:
          print(
            f"reproduce: figure7 {task} {method} skipped ({method} is not among --models, so it has no "
            f"render run)",
            file=sys.stderr,
            flush=True,
          )
          continue
        self._check_budget(f"figure7 {task} {method}")
        run = dyn = None
        t0 = time.time()
        if method == "vae":
          run, dyn = self.out / "runs" / f"{task}_vae", self.out / "runs" / f"{task}_vae_dyn"
          train_vae(
            config.vae_config(self.preset, **self.vae_over),
            single,
            run,
            resume=(run / ckpt.CONFIG).exists(),
            progress=self.progress,
          )
          train_dyn(
            dcfg, run, single, dyn, resume=(dyn / ckpt.CONFIG).exists(), progress=self.progress
          )
        elif method in ("kpnerf", "nerf"):
          run, dyn = self.render_run(task, method), self.out / "runs" / f"{task}_{method}_dyn"
          if not (dyn / ckpt.CONFIG).exists():
            raise KpnerfError(
              f"figure7 needs the figure4 dynamics run {dyn}; run the figure4 stage first"
            )
        t1 = time.time()
        res = evaluate_mpc(
          task,
          method,
          mcfg,
          single,
          run=None if run is None else str(run),
          dyn=None if dyn is None else str(dyn),
          gif=self.results / f"figure6_{task}_{method}.gif",
        )
        res.update(
          train_s=round(t1 - t0, 1), eval_s=round(time.time() - t1, 1), config=config.to_dict(mcfg)
        )
        fig["results"].setdefault(task, {})[method] = repo_relative_fields(res)
        fig.update(self._meta())
        write_json(path, fig)
        success_bars(fig["results"], self.results / "figure7.png")

  def run(self, stages=STAGES) -> dict[str, Any]:
    """Runs `stages` in order; returns {'complete': bool, 'stopped_before': str | None}."""
    unknown = sorted(set(stages) - set(STAGES))
    if unknown:
      raise KpnerfError(f"unknown stage(s) {', '.join(unknown)}; choose from {', '.join(STAGES)}")
    self.results.mkdir(parents=True, exist_ok=True)
    stopped = None
    for stage in [s for s in STAGES if s in stages]:
      t0 = time.time()
      try:
        getattr(self, f"stage_{stage}")()
        self._record(stage, seconds=time.time() - t0, done=True)
      except OutOfBudget as e:
        self._record(stage, seconds=time.time() - t0, done=False)
        stopped = str(e)
        break
      finally:
        entry = self.stages.setdefault(stage, {"seconds": 0.0, "calls": 0})
        entry["calls"] = entry.get("calls", 0) + 1
        write_json(self.stages_path, self.stages)
    return {
      "complete": stopped is None,
      "stopped_before": stopped,
      "seconds": round(time.time() - self.t0, 1),
    }
