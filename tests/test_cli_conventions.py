"""CLI conventions: --version, help texts that show their own stage, choices, options refused before
anything is written, results on stdout and logs on stderr and in OUT/_logs/."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from solnav.cli import app

from conftest import DEMO_MANIFEST, demo_overrides

runner = CliRunner()


def test_version() -> None:
    from solnav.pipeline.stage import package_version

    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0 and res.stdout == f"solnav-pipeline {package_version()}\n"


@pytest.mark.parametrize("stage", ["convert", "augment", "train", "eval", "dagger"])
def test_stage_help_names_its_own_table(stage: str) -> None:
    res = runner.invoke(app, ["run", stage, "--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0
    assert f"[{stage}] table" in res.stdout
    assert f"--set {stage}." in res.stdout
    if stage != "convert":
        assert "convert.shards" not in res.stdout


@pytest.mark.parametrize(
    ("args", "choices"),
    [
        (["run", "convert", str(DEMO_MANIFEST), "--executor", "slurm"], "local, ray"),
        (["run", "convert", str(DEMO_MANIFEST), "--actions", "guess"], "gt, rederive"),
        (["demo", "--format", "habitat"], "'r2r' or 'rxr'"),
        (["prompt", "x.json", "--style", "fancy"], "paper, solnav_code, compact"),
    ],
)
def test_enumerated_options_name_their_choices(args: list[str], choices: str, tmp_path: Path) -> None:
    """Refused as the CLI's one error line (exit 2) before anything is written; the help lists them."""
    res = runner.invoke(app, [*args, "--out", str(tmp_path / "d")] if args[0] == "demo" else args)
    (line,) = [x for x in res.stderr.splitlines() if x.startswith("error: ")]
    assert res.exit_code == 2 and args[-2] in line and choices in line
    assert not (tmp_path / "d").exists()
    shown = runner.invoke(app, [*args[: 1 if args[0] != "run" else 2], "--help"], env={"COLUMNS": "200"})
    assert choices.replace(", ", "|").replace("'", "").replace(" or ", "|") in shown.stdout


def test_bad_options_write_nothing(demo_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "c"
    sets = [a for o in demo_overrides(demo_root, out) for a in ("--set", o)]
    res = runner.invoke(app, ["run", "convert", str(DEMO_MANIFEST), *sets, "-j", "0"])
    assert res.exit_code == 2 and "-j/--jobs" in res.stderr and not out.exists()
    res = runner.invoke(app, ["run", "convert", str(DEMO_MANIFEST), *sets, "--set", "convert.shards=0"])
    assert res.exit_code == 2 and "convert.shards" in res.stderr and not out.exists()


def test_results_on_stdout_logs_on_stderr_and_in_the_out_dir(demo_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "c"
    sets = [a for o in demo_overrides(demo_root, out) for a in ("--set", o)]
    sets += ["--set", "convert.splits=['val_seen']"]
    res = runner.invoke(app, ["run", "convert", str(DEMO_MANIFEST), *sets])
    assert res.exit_code == 0, res.output
    assert "converted" in res.stdout and "resolved config" not in res.stdout
    assert "resolved config" in res.stderr and "INFO: convert:" in res.stderr
    log = (out / "_logs" / "convert.log").read_text()
    assert "convert: converted" in log
    quiet = runner.invoke(app, ["-q", "run", "convert", str(DEMO_MANIFEST), *sets])
    assert quiet.exit_code == 0 and quiet.stderr == "" and "up to date" in quiet.stdout
    assert "up to date" in (out / "_logs" / "convert.log").read_text()


def test_eval_summary_is_one_table(capsys: pytest.CaptureFixture[str]) -> None:
    from solnav.cli import _print_eval

    metrics = {"ne": 1.234, "success": 0.5, "oracle_success": 0.75, "spl": 0.4, "episodes": 4}
    policy = {"metrics": metrics, "episodes_evaluated": 4, "skip_reasons": {"unknown_scene": 1}}
    result = {"out": "o", "split": "val_unseen", "strategy": "greedy", "spec_mismatches": []}
    _print_eval({**result, "policies": {"checkpoint": policy, "random": {**policy, "metrics": {}}}})
    out = capsys.readouterr().out
    lines = [line for line in out.splitlines() if "checkpoint" in line or "random" in line]
    assert len(lines) == 2 and "1.23" in lines[0] and "50.0" in lines[0] and "{" not in out


def test_the_conversion_path_imports_no_plotting_and_no_hub() -> None:
    """matplotlib is the `plot` extra and huggingface_hub the `hub` extra: a conversion-only install
    never needs them (every import of them is lazy)."""
    import subprocess
    import sys

    code = (
        "import sys; import solnav.cli, solnav.inspect, solnav.push, solnav.stages.convert, "
        "solnav.pipeline.sim.mesh, solnav.pipeline.corpus; "
        "bad = [m for m in ('matplotlib', 'huggingface_hub', 'torch') if m in sys.modules]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
