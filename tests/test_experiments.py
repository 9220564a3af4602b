"""The experiments/ scripts' argument handling (their runs are CPU- or GPU-minutes, not tested)."""

import pathlib
import sys

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "experiments"))
import levers  # noqa: E402

from kpnerf_jax import KpnerfError  # noqa: E402


def test_levers_settings_take_their_config_field_types():
  assert levers.parse_setting("baseline=") == ("baseline", {})
  assert levers.parse_setting("encoder_lr=3e-3") == ("encoder_lr=3e-3", {"encoder_lr": 3e-3})
  label, over = levers.parse_setting("field_num_keypoints=8")
  assert label == "field_num_keypoints=8" and over == {"field_num_keypoints": 8}
  assert type(over["field_num_keypoints"]) is int
  assert levers.parse_setting("field_bf16=true")[1] == {"field_bf16": True}
  for text, message in [("baseline=1", "takes no value"), ("steps=10", "the same for every setting"),
                        ("field_num_keypoints=1.5", "is not a int"), ("nope=1", "has no field 'nope'"),
                        ("encoder_lr", "wants NAME=VALUE"), ("field_bf16=maybe", "is not a bool")]:
    with pytest.raises(KpnerfError, match=message):
      levers.parse_setting(text)


def test_levers_bad_settings_stop_before_any_training(tmp_path, capsys):
  out = tmp_path / "levers.json"
  code = levers.main(["--data", str(tmp_path), "--runs", str(tmp_path / "runs"), "--out", str(out),
                      "--set", "baseline=", "--set", "baseline="])
  err = capsys.readouterr().err.strip()
  assert code == 2 and len(err.splitlines()) == 1 and "repeats a setting: baseline" in err
  assert not out.exists() and not (tmp_path / "runs").exists()


def test_table1_include_of_a_missing_or_broken_file_is_one_line(tmp_path, capsys):
  import table1  # noqa: E402

  bad = tmp_path / "bad.json"
  bad.write_text("{x")
  for f, message in [(tmp_path / "missing.json", "no such file"), (bad, "is not valid JSON")]:
    assert table1.main(["--include", str(f), "--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("table1: error: ") and message in err, err
  assert not (tmp_path / "out").exists()
