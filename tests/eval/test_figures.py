"""Figures (eval/figures.py): the contact sheet of show-data."""

from kpnerf_jax.cli import main


def test_show_data_writes_a_contact_sheet(tiny_dataset, tmp_path, capsys):
  path, _ = tiny_dataset
  out = tmp_path / "sheet.png"
  assert main(["show-data", str(path), "--out", str(out)]) == 0
  assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
  assert "wrote" in capsys.readouterr().out
