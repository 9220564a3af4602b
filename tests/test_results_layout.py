"""experiments/results: every file the README, the report and its notes name exists, every file
there is named by one of them, every anchor into the report or the notes names one of their
headings, the report and the README keep to their sizes, and no results JSON records an absolute
path of the machine that made it."""

from __future__ import annotations

import json
import os
import pathlib
import re

import pytest


ROOT = pathlib.Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"
REPORT = RESULTS / "REPORT.md"
# The explorations behind the report; like the report's, its links are relative to RESULTS.
NOTES = RESULTS / "NOTES.md"
README = ROOT / "README.md"
DOCUMENTS = (REPORT, NOTES)  # the naming documents inside experiments/results (not results files)
REPORT_MAX_BYTES = 40_000
README_MAX_BYTES = 12_000
# What the project's hook greps for: a JSON string that starts with an absolute path.
ABSOLUTE = re.compile(r'"/([A-Za-z0-9_.-]+/){2,}')
LINK = re.compile(r"\]\(([^)\s]+)\)")
NAMED = re.compile(r"experiments/results/[A-Za-z0-9_./{},-]*[A-Za-z0-9_/}]")


def results_files() -> set[pathlib.Path]:
  return {
    p
    for p in RESULTS.rglob("*")
    if p.is_file() and p not in DOCUMENTS and not any(part.startswith(".") for part in p.parts)
  }


def named(text: str, base: pathlib.Path) -> dict[pathlib.Path, str]:
  """Paths a markdown text names, each with the text that named it: its relative links (from
  `base`) and every `experiments/results/...` (from the repository root)."""
  out = {}
  for target in LINK.findall(text):
    target = target.split("#")[0]
    if target and not re.match(r"[a-z]+:", target):
      out[pathlib.Path(os.path.normpath(base / target))] = target
  for name in NAMED.findall(text):
    if "{" in name or "}" in name:
      raise AssertionError(f"{name}: name each file, no {{a,b}} patterns")
    out[pathlib.Path(os.path.normpath(ROOT / name.rstrip("/.")))] = name
  return out


def documented() -> dict[pathlib.Path, str]:
  return (
    named(README.read_text(), ROOT)
    | named(REPORT.read_text(), RESULTS)
    | named(NOTES.read_text(), RESULTS)
  )


def slug(heading: str) -> str:
  """GitHub's anchor of a markdown heading: lower case, punctuation dropped, spaces to hyphens."""
  text = re.sub(r"[`*]", "", heading.strip().lower())
  return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(path: pathlib.Path) -> set[str]:
  return {slug(m) for m in re.findall(r"^#+ (.+)$", path.read_text(), flags=re.M)}


def test_every_file_the_readme_and_report_name_exists():
  missing = sorted(f"{text} ({path})" for path, text in documented().items() if not path.exists())
  assert not missing, "named but missing: " + ", ".join(missing)


def test_every_results_file_is_named_by_the_report_or_readme():
  names = set(documented())
  unnamed = sorted(str(p.relative_to(RESULTS)) for p in results_files() if p not in names)
  assert not unnamed, (
    "results files the report, its notes and the README do not name: " + ", ".join(unnamed)
  )


def test_every_anchor_into_the_report_or_notes_names_a_heading():
  targets = {path.resolve(): anchors(path) for path in DOCUMENTS}
  broken = []
  for doc, base in ((README, ROOT), (REPORT, RESULTS), (NOTES, RESULTS)):
    for target in LINK.findall(doc.read_text()):
      file, _, anchor = target.partition("#")
      path = (base / file).resolve() if file else doc.resolve()
      if anchor and path in targets and anchor not in targets[path]:
        broken.append(f"{doc.name}: {target}")
  assert not broken, "anchors that name no heading: " + ", ".join(broken)


def test_the_report_and_the_readme_keep_to_their_sizes():
  sizes = {REPORT: REPORT_MAX_BYTES, README: README_MAX_BYTES}
  over = [
    f"{p.name} {p.stat().st_size} > {n} bytes" for p, n in sizes.items() if p.stat().st_size > n
  ]
  assert not over, "condense: " + ", ".join(over)


def test_results_sit_in_subfolders():
  loose = sorted(p.name for p in results_files() if p.parent == RESULTS)
  assert not loose, f"files directly in experiments/results (put them in a subfolder): {loose}"


@pytest.mark.parametrize(
  "path",
  sorted(p for p in results_files() if p.suffix == ".json"),
  ids=lambda p: str(p.relative_to(RESULTS)),
)
def test_results_json_records_no_absolute_path_and_its_results_paths_exist(path):
  text = path.read_text()
  assert not ABSOLUTE.search(text), f"{path.relative_to(ROOT)}: {ABSOLUTE.search(text).group(0)}"
  strings: list[str] = []

  def walk(x):
    if isinstance(x, dict):
      for v in x.values():
        walk(v)
    elif isinstance(x, list):
      for v in x:
        walk(v)
    elif isinstance(x, str):
      strings.append(x)

  walk(json.loads(text))
  gone = [s for s in strings if s.startswith("experiments/results/") and not (ROOT / s).exists()]
  assert not gone, f"{path.relative_to(ROOT)} names results files that do not exist: {gone}"


def test_the_checks_fail_on_a_broken_reference(tmp_path):
  """The matchers catch a link to a missing file, a brace pattern and an absolute path."""
  found = named("see [x](table1/nothing.json) and `experiments/results/figure7/none.png`", RESULTS)
  assert {p for p in found if not p.exists()} == {
    RESULTS / "table1" / "nothing.json",
    RESULTS / "figure7" / "none.png",
  }
  with pytest.raises(AssertionError, match="no"):
    named("experiments/results/table1/table1.{json,md}", RESULTS)
  assert ABSOLUTE.search(json.dumps({"run": "/work/main/runs/x"}))
  assert not ABSOLUTE.search(json.dumps({"run": "runs/x", "frac": "1/2"}))
  assert slug("Control from a goal image (`--protocol best`), 2") == (
    "control-from-a-goal-image---protocol-best-2"
  )
