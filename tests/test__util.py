"""kpnerf_jax._util: repository-relative paths and provenance."""

from __future__ import annotations

from kpnerf_jax._util import command_line, repo_relative, repo_relative_fields


def test_provenance_names_the_commit_and_whether_the_tree_differs_from_it(tmp_path, monkeypatch):
  """git_commit is HEAD of the checkout that holds the package, git_dirty whether a tracked file
  differs from it; $KPNERF_GIT_COMMIT (a tree copied without its history) overrides both."""
  import subprocess

  from kpnerf_jax import _util

  git = lambda *a: subprocess.run(
    ["git", "-c", "user.name=t", "-c", "user.email=t@t", *a],
    cwd=tmp_path,
    check=True,
    capture_output=True,
    text=True,
  ).stdout.strip()
  git("init", "-q")
  (tmp_path / "mod.py").write_text("x = 1\n")
  git("add", "mod.py")
  git("commit", "-qm", "one")
  head = git("rev-parse", "HEAD")
  monkeypatch.delenv("KPNERF_GIT_COMMIT", raising=False)
  monkeypatch.setattr(_util, "__file__", str(tmp_path / "mod.py"))
  p = _util.provenance()
  assert (p["git_commit"], p["git_dirty"]) == (head, False)
  (tmp_path / "mod.py").write_text("x = 2\n")
  assert _util.provenance()["git_dirty"] is True
  monkeypatch.setenv("KPNERF_GIT_COMMIT", "abc123")
  p = _util.provenance()
  assert (p["git_commit"], p["git_dirty"]) == ("abc123", None)


def test_repo_relative_paths(tmp_path, monkeypatch):
  monkeypatch.chdir(tmp_path)
  assert repo_relative(tmp_path / "runs" / "a") == "runs/a"
  assert repo_relative("runs/b/") == "runs/b"
  assert repo_relative(tmp_path) == "."
  assert repo_relative("/elsewhere/c") == "/elsewhere/c"  # not under the current directory
  assert repo_relative("../d") == "../d"
  res = repo_relative_fields({"run": str(tmp_path / "r"), "dyn": None, "psnr": 20.0})
  assert res == {"run": "r", "dyn": None, "psnr": 20.0}
  cmd = command_line("experiments/x.py", ["--data", str(tmp_path / "d"), "--out", "/o/p.json"])
  assert cmd == "python experiments/x.py --data d --out /o/p.json"
