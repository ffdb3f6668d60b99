"""The CLI's shared behaviour: help, doctor, errors as one line with exit code 2."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from solnav.cli import app

runner = CliRunner()


def test_help_lists_every_command():
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    for name in ("run", "demo", "prompt", "inspect", "bench", "doctor", "rounds"):
        assert name in result.output
    result = runner.invoke(app, ["run", "--help"])
    for stage in ("convert", "augment", "train", "eval", "dagger"):
        assert stage in result.output


def test_doctor_json_reports_backends():
    result = runner.invoke(app, ["doctor", "--json"])
    assert result.exit_code == 0, result.output
    info = json.loads(result.stdout)
    assert info["backends"]["mesh"] == "ok"
    assert "habitat" in info["backends"]
    assert info["packages"]["numpy"] != "missing"


def test_bad_manifest_is_one_line_error_exit_2(tmp_path):
    result = runner.invoke(app, ["run", "convert", str(tmp_path / "missing.toml")])
    assert result.exit_code == 2
    assert "manifest not found" in result.output
