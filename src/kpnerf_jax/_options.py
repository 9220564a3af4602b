"""Command-line options declared once: on the config field each one sets.

A config field that a verb exposes carries its flag in the field's metadata,

  steps: int = opt(1500, "training steps (default: the preset's)")
  rays_per_frame: int = opt(64, "rays per frame", name="--rays")

and `Fields(cls, *paths)` turns those fields into a verb's options (dotted paths reach nested
configs: "field.num_keypoints", "cem.population"): the flag is `--<field-name>` unless named, the
type comes from the annotation (int, float, a str as typed, a bool a store_true switch, a tuple
the items of `nargs`), help, choices and the rest from the metadata, and the default is None, so
that a flag not typed leaves the value to the preset (and to the recipe or protocol on top of it).
`Fields.overrides(args)` reads back the ones typed, named as the config builders take them (a
nested field's parent and name joined by `_`: `field_num_keypoints`, `cem_population`).

Options that set no config field (paths, --resume, --quiet) are `Option`s, an `add_argument`
call kept as data. The verbs list both (`cli.VERBS`). As in tyro's dataclass-derived CLIs (as
nerfstudio uses them) the dataclass is the one declaration; unlike tyro's, the flags keep the
names the hand-written parser gave them (`--rays`, not `--rays-per-frame`), so the commands,
scripts and tests written against them keep working.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import types
import typing
from typing import Any, Sequence

FLAG = "cli"  # the metadata key of a field's Flag


@dataclasses.dataclass(frozen=True)
class Flag:
  """A config field's command-line flag: its help, and what the field's name and type do not say.

  `keep_default`: the flag's default is the field's own instead of None, for a setting that no
  preset changes and that the config builder takes as an argument (data's --env and --views).
  `also`: sibling fields the flag sets to the same value (--bf16: the encoder's bf16 too)."""

  help: str
  name: str | None = None  # default --<field-name>
  aliases: tuple[str, ...] = ()  # other spellings (--goal-hand for --goal-image)
  choices: Sequence[str] | None = None
  nargs: str | None = None  # a tuple field's: "+"
  metavar: str | None = None
  keep_default: bool = False
  also: tuple[str, ...] = ()


def opt(default: Any, help: str, **flag: Any) -> Any:
  """A dataclass field with `default` whose command-line flag is `Flag(help, **flag)`."""
  return dataclasses.field(default=default, metadata={FLAG: Flag(help, **flag)})


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
  return typing.get_type_hints(cls)


def _argparse_type(annotation: Any) -> dict[str, Any]:
  """add_argument's type (or action) for a field of this annotation."""
  if annotation is bool:
    return {"action": "store_true"}
  origin = typing.get_origin(annotation)
  if origin in (typing.Union, types.UnionType):  # `str | None`: the value's type
    (annotation,) = [a for a in typing.get_args(annotation) if a is not type(None)]
    return _argparse_type(annotation)
  if origin is tuple:  # the items of nargs
    return _argparse_type(typing.get_args(annotation)[0])
  return {"type": annotation} if annotation in (int, float) else {}  # a str as typed


@dataclasses.dataclass(frozen=True)
class _Spec:
  """One config field as an option: the override key it fills and the argparse call."""

  key: str  # the config builder's name for it: field_num_keypoints
  also: tuple[str, ...]  # the keys of the sibling fields it sets too
  is_tuple: bool
  names: tuple[str, ...]
  kwargs: dict[str, Any]

  @property
  def dest(self) -> str:
    return self.kwargs["dest"]


def _spec(cls: type, path: str, prefix: str) -> _Spec:
  *parents, leaf = path.split(".")
  owner = cls
  for name in parents:  # a nested config: the type of its default
    owner = type({f.name: f for f in dataclasses.fields(owner)}[name].default)
  fields = {f.name: f for f in dataclasses.fields(owner)}
  if leaf not in fields or FLAG not in fields[leaf].metadata:
    raise TypeError(f"{cls.__name__}.{path} has no command-line flag (declare it with opt())")
  f, annotation = fields[leaf], _hints(owner)[leaf]
  flag: Flag = f.metadata[FLAG]
  names = (flag.name or "--" + leaf.replace("_", "-"), *flag.aliases)
  kwargs: dict[str, Any] = {"dest": names[0].lstrip("-").replace("-", "_")}
  kwargs |= _argparse_type(annotation)
  kwargs["default"] = f.default if flag.keep_default else None
  for name in ("choices", "nargs", "metavar"):
    if getattr(flag, name) is not None:
      kwargs[name] = list(flag.choices) if name == "choices" else getattr(flag, name)
  kwargs["help"] = prefix + flag.help
  base = "_".join(parents + [""])
  return _Spec(
    base + leaf,
    tuple(base + a for a in flag.also),
    typing.get_origin(annotation) is tuple,
    names,
    kwargs,
  )


class Fields:
  """The options of some fields of config class `cls` (dotted `paths` reach nested configs), in
  that order; `prefix` goes before each help (reproduce: "train-render: ")."""

  def __init__(self, cls: type, *paths: str, prefix: str = ""):
    self.cls, self.paths, self.prefix = cls, paths, prefix
    self.specs = tuple(_spec(cls, p, prefix) for p in paths)  # a missing flag fails on import

  def with_prefix(self, prefix: str) -> Fields:
    return Fields(self.cls, *self.paths, prefix=prefix)

  def add_to(self, parser: argparse.ArgumentParser) -> None:
    for s in self.specs:
      parser.add_argument(*s.names, **s.kwargs)

  def overrides(self, args: argparse.Namespace) -> dict[str, Any]:
    """{config builder key: value} of the options typed (not None; absent ones skipped)."""
    out: dict[str, Any] = {}
    for s in self.specs:
      v = getattr(args, s.dest, None)
      if v is None:
        continue
      v = tuple(v) if s.is_tuple else v
      out.update(dict.fromkeys((s.key, *s.also), v))
    return out

  def renamed(self) -> dict[str, str]:
    """{field name: flag} where the flag is not `--<field-name>` (rays_per_frame: --rays), for the
    config checks' messages, which name the fields."""
    out = {}
    for path, s in zip(self.paths, self.specs):
      leaf = path.rsplit(".", 1)[-1]
      if s.names[0] != "--" + leaf.replace("_", "-"):
        out[leaf] = s.names[0]
    return out


@dataclasses.dataclass(frozen=True)
class Option:
  """An option that sets no config field (a path, --resume, --quiet): an add_argument call."""

  names: tuple[str, ...]
  kwargs: dict[str, Any]

  def add_to(self, parser: argparse.ArgumentParser) -> None:
    parser.add_argument(*self.names, **self.kwargs)


def option(*names: str, **kwargs: Any) -> Option:
  return Option(names, kwargs)
