"""Datasets on disk: a folder of memory-mappable `.npy` arrays and a `meta.json`.

`meta.json` holds the schema version, the resolved config, the seed, counts, camera intrinsics,
package versions, the episode splits and every array's file, shape, dtype and sha256. A writer
fills a hidden temporary folder beside the destination and renames it into place, so a crash
leaves nothing half-written; `load` checks the schema, the shapes and the checksums.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import pathlib
import shutil
from collections.abc import Iterator
from typing import Any

import numpy as np

from kpnerf_jax.errors import KpnerfError

FORMAT = "kpnerf-dataset"
SCHEMA_VERSION = 1
META = "meta.json"
# The arrays every dataset holds, and those of the moving camera that a multi-view one adds.
ARRAYS = ("fixed_rgb", "fixed_seg", "action", "qpos", "moved", "episode", "step")
MOVING_ARRAYS = ("moving_rgb", "moving_seg", "moving_c2w")
SPLITS = ("train", "val", "test")

_INT, _NUM, _STR = "an integer", "a number", "a string"
# The fields of meta.json (schema version 1) that the readers use: dotted path -> what it is.
META_FIELDS = {
  "config": dict,
  "config.env": _STR,
  "config.views": _STR,
  "config.episodes": _INT,
  "config.steps": _INT,
  "config.size": _INT,
  "config.render": dict,
  "config.render.background": list,
  "config.camera": dict,
  "config.camera.center": list,
  "config.camera.fovy_deg": _NUM,
  "counts": dict,
  "counts.episodes": _INT,
  "counts.steps": _INT,
  "counts.frames": _INT,
  "image_size": _INT,
  "cameras": dict,
  "cameras.fixed": dict,
  "cameras.fixed.K": list,
  "cameras.fixed.c2w": list,
  "cameras.fixed.fovy": _NUM,
  "splits": dict,
  "arrays": dict,
}


def sha256(path: pathlib.Path) -> str:
  h = hashlib.sha256()
  with open(path, "rb") as f:
    for block in iter(lambda: f.read(1 << 22), b""):
      h.update(block)
  return h.hexdigest()


def check_destination(out: pathlib.Path, overwrite: bool) -> None:
  """Refuse an existing `out` unless `overwrite`, and never overwrite a non-dataset folder."""
  if not out.exists():
    if not out.parent.exists():
      out.parent.mkdir(parents=True, exist_ok=True)
    return
  if not overwrite:
    raise KpnerfError(f"output folder {out} exists; pass --overwrite to replace it")
  if not out.is_dir() or (any(out.iterdir()) and not (out / META).exists()):
    raise KpnerfError(f"refusing to overwrite {out}: it is not a kpnerf dataset folder")


@contextlib.contextmanager
def atomic_folder(out: pathlib.Path, overwrite: bool) -> Iterator[pathlib.Path]:
  """Yields a temporary folder that becomes `out` only if the block finishes."""
  check_destination(out, overwrite)
  tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
  shutil.rmtree(tmp, ignore_errors=True)
  tmp.mkdir()
  try:
    yield tmp
  except BaseException:
    shutil.rmtree(tmp, ignore_errors=True)
    raise
  old = out.parent / f".{out.name}.old-{os.getpid()}"
  if out.exists():
    out.rename(old)
  tmp.rename(out)
  shutil.rmtree(old, ignore_errors=True)


class Writer:
  """Streams arrays into a folder: `allocate` memory-maps a new array, `finish` writes meta."""

  def __init__(self, folder: pathlib.Path):
    self.folder = folder
    self.arrays: dict[str, np.ndarray] = {}

  def allocate(self, name: str, shape: tuple[int, ...], dtype: Any) -> np.ndarray:
    arr = np.lib.format.open_memmap(
      self.folder / f"{name}.npy", mode="w+", dtype=dtype, shape=shape
    )
    self.arrays[name] = arr
    return arr

  def put(self, name: str, value: np.ndarray) -> None:
    value = np.ascontiguousarray(value)
    self.allocate(name, value.shape, value.dtype)[...] = value

  def finish(self, meta: dict[str, Any]) -> dict[str, Any]:
    entries = {}
    for name, arr in self.arrays.items():
      arr.flush()
      path = self.folder / f"{name}.npy"
      entries[name] = {
        "file": path.name,
        "shape": list(arr.shape),
        "dtype": str(arr.dtype),
        "sha256": sha256(path),
      }
    self.arrays.clear()
    meta = dict(meta, format=FORMAT, schema_version=SCHEMA_VERSION, arrays=entries)
    (self.folder / META).write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    return meta


class Dataset:
  """A loaded dataset: `meta`, memory-mapped `arrays`, and frame indices per split."""

  def __init__(self, path: pathlib.Path, meta: dict[str, Any], arrays: dict[str, np.ndarray]):
    self.path, self.meta, self.arrays = path, meta, arrays

  def __len__(self) -> int:
    return int(self.meta["counts"]["frames"])

  def __getitem__(self, name: str) -> np.ndarray:
    return self.arrays[name]

  @property
  def views(self) -> str:
    return self.meta["config"]["views"]

  def split(self, name: str) -> np.ndarray:
    """Indices of the frames of the episodes in split `name` ('train', 'val' or 'test')."""
    if name not in self.meta["splits"]:
      raise KpnerfError(
        f"unknown split {name!r}; this dataset has {', '.join(self.meta['splits'])}"
      )
    return np.nonzero(np.isin(self.arrays["episode"], self.meta["splits"][name]))[0]

  def camera_matrices(self, camera: str, index: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(K, c2w) of the `fixed` camera, or of the `moving` camera at frame `index`."""
    cams = self.meta["cameras"]
    K = np.asarray(cams[camera]["K"], np.float32)
    if camera == "fixed":
      return K, np.asarray(cams["fixed"]["c2w"], np.float32)
    return K, np.asarray(self.arrays["moving_c2w"][index])


def _kind_ok(value: Any, kind: Any) -> bool:
  if kind is _INT:
    return isinstance(value, int) and not isinstance(value, bool)
  if kind is _NUM:
    return isinstance(value, (int, float)) and not isinstance(value, bool)
  if kind is _STR:
    return isinstance(value, str)
  return isinstance(value, kind)


def check_meta(meta: dict[str, Any], path: pathlib.Path) -> None:
  """The fields of a schema-1 meta.json that the readers use are there, of the right kind and
  consistent (views, splits, the arrays each view needs, counts); a one-line KpnerfError
  naming the first field that is not."""
  where = f"{path}: {META}"
  for field, kind in META_FIELDS.items():
    value: Any = meta
    for key in field.split("."):
      if not isinstance(value, dict) or key not in value:
        raise KpnerfError(f"{where} lacks {field} (an incomplete or hand-edited dataset)")
      value = value[key]
    if not _kind_ok(value, kind):
      what = kind if isinstance(kind, str) else {dict: "an object", list: "a list"}[kind]
      raise KpnerfError(f"{where}: {field} is {value!r:.40}, not {what}")
  views = meta["config"]["views"]
  if views not in ("multi", "single"):
    raise KpnerfError(f"{where}: config.views is {views!r}, not multi or single")
  if views == "multi":
    for field in ("cameras.moving", "cameras.moving.K", "cameras.moving.fovy"):
      value = meta
      for key in field.split("."):
        if not isinstance(value, dict) or key not in value:
          raise KpnerfError(f"{where} lacks {field}, which a multi-view dataset has")
        value = value[key]
  for name in SPLITS:
    split = meta["splits"].get(name)
    if not isinstance(split, list) or not all(
      isinstance(e, int) and 0 <= e < meta["counts"]["episodes"] for e in split
    ):
      raise KpnerfError(
        f"{where}: splits.{name} is {'missing' if split is None else 'not a list of episodes'}"
      )
  for name in ARRAYS + (MOVING_ARRAYS if views == "multi" else ()):
    if name not in meta["arrays"]:
      raise KpnerfError(f"{where}: arrays.{name} is missing")
  for name, entry in meta["arrays"].items():
    need = {"file": str, "shape": list, "dtype": str, "sha256": str}
    if not isinstance(entry, dict) or any(not isinstance(entry.get(k), t) for k, t in need.items()):
      raise KpnerfError(f"{where}: arrays.{name} lacks one of file, shape, dtype, sha256")
    if pathlib.Path(entry["file"]).name != entry["file"]:
      raise KpnerfError(f"{where}: arrays.{name}.file {entry['file']!r} is not a file name")
    if not entry["shape"] or entry["shape"][0] != meta["counts"]["frames"]:
      raise KpnerfError(
        f"{where}: arrays.{name} has {entry['shape'][:1] or 'no'} frames, "
        f"counts.frames says {meta['counts']['frames']}"
      )
  S = meta["image_size"]
  if meta["arrays"]["fixed_rgb"]["shape"][1:] != [S, S, 3]:
    raise KpnerfError(f"{where}: arrays.fixed_rgb is not of image_size {S}")


def load(path: str | os.PathLike, verify: bool = True) -> Dataset:
  """Opens the dataset at `path`; checks schema, shapes and (if `verify`) sha256 checksums."""
  path = pathlib.Path(path)
  if not path.is_dir():
    raise KpnerfError(f"{path} is not a folder")
  meta_path = path / META
  if not meta_path.exists():
    raise KpnerfError(f"{path} is not a kpnerf dataset: no {META}")
  try:
    meta = json.loads(meta_path.read_text())
  except (json.JSONDecodeError, UnicodeDecodeError) as e:
    raise KpnerfError(f"{meta_path} is not valid JSON ({e})") from None
  if not isinstance(meta, dict) or meta.get("format") != FORMAT:
    raise KpnerfError(f"{path} is not a kpnerf dataset: {META} has no format {FORMAT!r}")
  if meta.get("schema_version") != SCHEMA_VERSION:
    raise KpnerfError(
      f"{path} has schema version {meta.get('schema_version')}; "
      f"this kpnerf_jax reads version {SCHEMA_VERSION}"
    )
  check_meta(meta, path)
  arrays = {}
  for name, entry in meta["arrays"].items():
    file = path / entry["file"]
    if not file.exists():
      raise KpnerfError(f"{path}: array file {entry['file']} is missing")
    try:
      arr = np.load(file, mmap_mode="r")
    except (ValueError, OSError, EOFError) as e:
      raise KpnerfError(f"{path}: array {entry['file']} is truncated or unreadable ({e})") from None
    if list(arr.shape) != entry["shape"] or str(arr.dtype) != entry["dtype"]:
      raise KpnerfError(
        f"{path}: array {entry['file']} has shape {list(arr.shape)} {arr.dtype}, "
        f"meta.json says {entry['shape']} {entry['dtype']}"
      )
    if verify and sha256(file) != entry["sha256"]:
      raise KpnerfError(f"{path}: checksum mismatch in {entry['file']} (the file was modified)")
    arrays[name] = arr
  return Dataset(path, meta, arrays)
