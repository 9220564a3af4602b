"""The CLI's options, declared once on the config fields (`_options.py`), are the ones the hand-
written parser had: every verb's flags, aliases, dests, types, choices, defaults, nargs, metavars
and help texts, in the same --help order, against a snapshot of that parser (cli_options.json,
written by `python tests/test_options.py` before the options moved to the fields). An option
meant to change: run it again to write the snapshot anew, and review the snapshot's diff. The
flags typed reach each verb's config, and errors name them as typed. Parser-only: nothing
compiles, nothing trains.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import types

import pytest

SNAPSHOT = pathlib.Path(__file__).with_name("cli_options.json")


def describe(action: argparse.Action) -> dict:
  """What one argparse action stands for, as JSON."""
  return {
    "flags": list(action.option_strings),
    "dest": action.dest,
    "action": type(action).__name__,
    "type": getattr(action.type, "__name__", action.type),
    "choices": None if action.choices is None else list(action.choices),
    "default": action.default,
    "nargs": action.nargs,
    "const": action.const,
    "metavar": action.metavar,
    "required": action.required,
    "help": action.help,
  }


def parser_options(parser: argparse.ArgumentParser) -> dict:
  """{verb: its help, description and options in --help order} of `kpnerf`'s parser."""
  sub = parser._subparsers._group_actions[0]
  helps = {a.dest: a.help for a in sub._choices_actions}
  return {
    "": {"description": parser.description},
    **{
      name: {
        "help": helps[name],
        "description": p.description,
        "options": [describe(a) for a in p._actions],
      }
      for name, p in sub.choices.items()
    },
  }


# What the old parser had that the new one gives differently, on purpose: the two switches that
# set a config field read None when not typed, as the other switches always did (--mask-robot),
# where the hand-written parser had False; either leaves the preset's value.
CHANGED = {
  (verb, dest): {"default": (False, None)}
  for verb in ("train-render", "reproduce")
  for dest in ("change_exclude_robot", "bf16")
}
NEW_VERBS = ("plot",)


def test_every_verb_has_the_options_of_the_hand_written_parser():
  from kpnerf_jax.cli import build_parser

  old = json.loads(SNAPSHOT.read_text())
  new = json.loads(json.dumps(parser_options(build_parser())))  # tuples as JSON has them
  assert set(old) <= set(new) and set(new) - set(old) <= set(NEW_VERBS)
  for verb, was in old.items():
    now = new[verb]
    assert {k: v for k, v in now.items() if k != "options"} == {
      k: v for k, v in was.items() if k != "options"
    }, verb
    assert [o["flags"] for o in now.get("options", [])] == [
      o["flags"] for o in was.get("options", [])
    ], verb  # the same options in the same --help order
    for a, b in zip(was.get("options", []), now.get("options", [])):
      differs = {k: (a[k], b[k]) for k in a if a[k] != b[k]}
      assert differs in ({}, CHANGED.get((verb, a["dest"]))), (verb, a["flags"], differs)


def flagged(cls: type, prefix: str = "") -> set[str]:
  """The dotted paths of `cls`'s fields (nested configs included) that declare a flag."""
  from kpnerf_jax._options import FLAG

  out = set()
  for f in dataclasses.fields(cls):
    if dataclasses.is_dataclass(f.default):
      out |= flagged(type(f.default), f"{prefix}{f.name}.")
    elif FLAG in f.metadata:
      out.add(prefix + f.name)
  return out


def test_each_flag_is_declared_once_and_every_declared_flag_is_some_verbs():
  from kpnerf_jax import config
  from kpnerf_jax.cli import VERBS

  exposed: dict[type, list[str]] = {}
  for verb in VERBS.values():
    paths = [p for f in verb.fields for p in f.paths]
    assert len(paths) == len(set(paths)), verb.name
    for f in verb.fields:
      exposed.setdefault(f.cls, []).extend(f.paths)
  configs = (config.DataConfig, config.RenderTrainConfig, config.DynConfig, config.VAEConfig)
  for cls in configs + (config.MPCConfig,):
    assert flagged(cls) == set(exposed[cls]), cls.__name__


def test_a_field_without_a_flag_is_refused_on_import():
  from kpnerf_jax._options import Fields
  from kpnerf_jax.config import RenderTrainConfig

  with pytest.raises(TypeError, match=r"RenderTrainConfig.field.width has no command-line flag"):
    Fields(RenderTrainConfig, "field.width")


# Every render option typed, and the overrides the hand-written render_overrides made of them.
RENDER_FLAGS = (
  "--warmup 7 --change-ray-fraction 0.25 --change-reference dataset --change-exclude-robot "
  "--keypoint-concentration 0.5 --num-keypoints 8 --locality-radius 0.1 --depth-coords "
  "--keypoint-plane --plane-height 0.02 --mask-robot --mask-channel --temporal-separation 0.3 "
  "--temporal-sigma 0.04 --temporal-slowness 0.6 --window 2 --multiview-consistency 0.7 "
  "--foreground-coverage 0.8 --foreground-presence 0.9 --foreground-threshold 0.2 "
  "--rest-slowness 1.5 --rest-radius 0.3 --rest-reach 3 --keypoint-surface 2.5 --rest-start 0.4 "
  "--sampler proposal --n-fine 16 --bf16 --seed 5"
).split()
RENDER_OVERRIDES = dict(
  warmup=7,
  change_ray_fraction=0.25,
  change_reference="dataset",
  change_exclude_robot=True,
  keypoint_concentration=0.5,
  field_num_keypoints=8,
  field_locality_radius=0.1,
  field_depth_coords=True,
  field_keypoint_plane=True,
  field_plane_height=0.02,
  field_mask_robot=True,
  field_mask_channel=True,
  temporal_separation=0.3,
  temporal_sigma=0.04,
  temporal_slowness=0.6,
  window=2,
  multiview_consistency=0.7,
  foreground_coverage=0.8,
  foreground_presence=0.9,
  foreground_threshold=0.2,
  rest_slowness=1.5,
  rest_radius=0.3,
  rest_reach=3,
  keypoint_surface=2.5,
  rest_start=0.4,
  field_sampler="proposal",
  field_n_fine=16,
  field_bf16=True,
  field_encoder_bf16=True,
  seed=5,
)


def test_render_overrides_reads_back_what_add_render_options_declares():
  """As experiments/table1.py and train_length.py use them, on a parser of their own."""
  from kpnerf_jax.cli import add_render_options, render_overrides

  p = argparse.ArgumentParser()
  add_render_options(p)
  assert render_overrides(p.parse_args(RENDER_FLAGS), 11) == RENDER_OVERRIDES | {"steps": 11}
  assert render_overrides(p.parse_args([]), None) == {}
  p = argparse.ArgumentParser()
  add_render_options(p, prefix="all: ", seed=False)
  assert render_overrides(p.parse_args(RENDER_FLAGS[:-2]), None) == {
    k: v for k, v in RENDER_OVERRIDES.items() if k != "seed"
  }
  assert all(a.help.startswith("all: ") for a in p._actions[1:])


def test_the_typed_flags_reach_each_verbs_config():
  from kpnerf_jax import cli
  from kpnerf_jax.config import to_dict

  def typed(*argv):
    return cli._typed(cli.build_parser().parse_args(argv))

  assert typed("train-render", "--data", "d", *RENDER_FLAGS, "--rays", "9", "--model", "nerf") == (
    RENDER_OVERRIDES | {"rays_per_frame": 9, "field_model": "nerf"}
  )
  assert typed("data", "--hide", "arm", "hand", "--size", "16") == {
    "env": "block",
    "views": "multi",
    "size": 16,
    "render_hidden": ("arm", "hand"),
  }
  assert typed("train-dyn", "--out", "o", "--lr", "0.5", "--select", "last") == {
    "lr": 0.5,
    "select": "last",
  }
  assert typed("eval-mpc", "--data", "d", "--out", "o", "--beta", "1", "--goal-hand", "home") == {
    "cem_noise_beta": 1.0,
    "goal_image": "home",
  }
  args = cli.build_parser().parse_args(["train-render", "--data", "d", "--frames", "4"])
  assert to_dict(cli.train_render_config(args))["frames_per_step"] == 4
  assert cli.build_parser().parse_args(["train-render", "--data", "d"]).mask_robot is None


@pytest.mark.parametrize(
  "argv,message",
  [
    (["train-render", "--data", "d", "--rays", "0"], "error: --rays must be positive, got 0"),
    (["eval-mpc", "--method", "oracle", "--population", "0"], "error: --population must be"),
    (["eval-mpc", "--method", "oracle", "--iterations", "0"], "error: --iterations must be"),
    (["eval-mpc", "--method", "kpnerf", "--population", "0"], "error: --population must be"),
    (["eval-mpc", "--cost-keypoints", "some"], "error: unknown --cost-keypoints 'some'"),
    (["train-vae", "--data", "d", "--out", "o", "--select", "x"], "invalid choice: 'x'"),
  ],
)
def test_config_errors_name_the_flags_as_typed(argv, message, tmp_path, capsys):
  """Before any input is read: a config refused names the flag the user typed."""
  from kpnerf_jax.cli import main

  if argv[0] == "eval-mpc":
    argv = argv + ["--data", str(tmp_path / "none"), "--out", str(tmp_path / "m.json")]
  try:
    rc = main(argv)
  except SystemExit as e:  # argparse's own
    rc = e.code
  err = capsys.readouterr().err.strip()
  assert rc == 2 and len(err.splitlines()) == 1 and message in err, err
  assert list(tmp_path.iterdir()) == []


def test_plot_writes_the_png_of_a_run_and_refuses_what_is_no_run(tmp_path, capsys, monkeypatch):
  from kpnerf_jax.cli import main

  calls = []
  fake = types.ModuleType("kpnerf_jax.eval.curves")
  fake.plot_run = lambda run, out=None: calls.append((run, out)) or pathlib.Path(out or "c.png")
  monkeypatch.setitem(sys.modules, "kpnerf_jax.eval.curves", fake)
  run = tmp_path / "run"
  run.mkdir()
  assert main(["plot", str(tmp_path / "none")]) == 2
  assert "none is not a folder" in capsys.readouterr().err
  assert main(["plot", str(run)]) == 2
  assert "is not a run folder: no metrics.jsonl" in capsys.readouterr().err
  (run / "config.json").write_text("{}")
  assert main(["plot", str(run)]) == 2
  assert "holds no curves yet: no metrics.jsonl" in capsys.readouterr().err
  (run / "metrics.jsonl").write_text('{"step": 1}\n')
  assert main(["plot", str(run), "--out", str(tmp_path)]) == 2
  assert "is a folder, not a file" in capsys.readouterr().err
  assert calls == []
  assert main(["plot", str(run), "--out", str(tmp_path / "c.png")]) == 0
  assert capsys.readouterr().out == f"wrote {tmp_path / 'c.png'}\n"
  assert main(["plot", str(run)]) == 0
  assert calls == [(str(run), str(tmp_path / "c.png")), (str(run), None)]


def dumps(options: dict) -> str:
  """The snapshot's JSON, one option a line."""
  verbs = []
  for name, verb in options.items():
    lines = [f"  {json.dumps(k)}: {json.dumps(v)}" for k, v in verb.items() if k != "options"]
    if "options" in verb:
      rows = ",\n".join(f"   {json.dumps(o)}" for o in verb["options"])
      lines.append(f'  "options": [\n{rows}\n  ]')
    verbs.append(f" {json.dumps(name)}: {{\n" + ",\n".join(lines) + "\n }")
  return "{\n" + ",\n".join(verbs) + "\n}\n"


if __name__ == "__main__":  # the snapshot of the parser as it is now
  sys.path.insert(0, str(SNAPSHOT.parents[1] / "src"))
  from kpnerf_jax.cli import build_parser

  SNAPSHOT.write_text(dumps(parser_options(build_parser())))
  print(f"wrote {SNAPSHOT}")
