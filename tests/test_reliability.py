"""Reliability: no silent stale data, no traceback for bad input, one run per output directory, no
worker outliving its driver. Each test is a case that once went wrong (issue "Reliability")."""

from __future__ import annotations

import gzip
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from solnav.cli import app
from solnav.pipeline.config import load_stage_config
from solnav.pipeline.episodes import read_split
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.lock import out_dir_lock
from solnav.stages.convert import ConvertConfig
from solnav.stages.convert import run as convert

from conftest import DEMO_MANIFEST, demo_overrides


def _convert_args(demo_root: Path, out: Path, *extra: str) -> list[str]:
    sets = [*demo_overrides(demo_root, out), "convert.splits=['val_seen']", *extra]
    return ["run", "convert", str(DEMO_MANIFEST), "--json"] + [x for s in sets for x in ("--set", s)]


def _error_line(output: str) -> str:
    (line,) = [x for x in output.splitlines() if x.startswith("error: ")]
    return line


# --- stale data ------------------------------------------------------------------------------------------


@pytest.fixture()
def tiny_demo(tmp_path: Path) -> Path:
    from solnav.pipeline.demo.generate import generate

    root = tmp_path / "demo"
    generate(root, scenes=1, episodes_per_scene=2, seed=3, fmt="r2r", progress=False)
    return root


def test_a_changed_scene_file_is_never_up_to_date(tiny_demo: Path, tmp_path: Path) -> None:
    out = tmp_path / "c"
    cfg = load_stage_config(DEMO_MANIFEST, "convert", ConvertConfig, demo_overrides(tiny_demo, out))
    convert(cfg, progress=False)
    assert convert(cfg, progress=False)["status"] == "up to date: nothing to do"
    manifest = json.loads((out / "manifest.json").read_text())
    # published input names are relative to their root: scenes/... under convert.scenes
    rel = next(i["path"] for i in manifest["inputs"] if i["path"].endswith(".house"))
    house = tiny_demo / "scene_datasets" / rel.removeprefix("scenes/")
    house.write_text(house.read_text() + "\n")
    with pytest.raises(PipelineError, match=rf"input {house} changed since this output was written"):
        convert(cfg, progress=False)


def test_two_corpora_of_the_same_folder_name_load_as_themselves(
    demo_root: Path, demo_convert: Path, tmp_path: Path
) -> None:
    import datasets

    datasets.disable_progress_bars()
    a, b = tmp_path / "a" / "convert", tmp_path / "b" / "convert"
    shutil.copytree(demo_convert, a)
    cfg = load_stage_config(
        DEMO_MANIFEST, "convert", ConvertConfig, [*demo_overrides(demo_root, b), "convert.limit=2"]
    )
    convert(cfg, progress=False)
    cache = tmp_path / "hf-cache"
    for corpus in (a, b, a):
        want = json.loads((corpus / "manifest.json").read_text())["counts"]["splits"]["train"]
        got = datasets.load_dataset(str(corpus), "samples", cache_dir=str(cache))["train"]
        rows = sum(pq.ParquetFile(f).metadata.num_rows for f in (corpus / "samples").glob("train-*.parquet"))
        assert got.num_rows == rows and want["converted"] > 0
    shutil.rmtree(b)  # rewritten in place with other content: loads as its new content
    cfg = load_stage_config(
        DEMO_MANIFEST, "convert", ConvertConfig, [*demo_overrides(demo_root, b), "convert.limit=1"]
    )
    convert(cfg, progress=False)
    got = datasets.load_dataset(str(b), "samples", cache_dir=str(cache))["train"]
    assert got.num_rows == sum(
        pq.ParquetFile(f).metadata.num_rows for f in (b / "samples").glob("train-*.parquet")
    )


# --- bad fields skip one episode ---------------------------------------------------------------------------


def _episode(eid: int, **kw: object) -> dict:
    ep = {
        "episode_id": eid,
        "trajectory_id": eid,
        "scene_id": "mp3d/sA/sA.glb",
        "start_position": [1.0, 0.1, -2.0],
        "start_rotation": [0, math.sin(0.3), 0, math.cos(0.3)],
        "goals": [{"position": [2.0, 0.1, -4.0], "radius": 3.0}],
        "instruction": {"instruction_text": f"walk to room {eid}"},
        "reference_path": [[1.0, 0.1, -2.0], [2.0, 0.1, -4.0]],
    }
    ep.update(kw)
    return ep


def _write_gz(path: Path, doc: object) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with gzip.open(path, "wt", encoding="utf-8") as fh:
        json.dump(doc, fh)


def test_bad_fields_skip_their_episode_with_a_reason(tmp_path: Path) -> None:
    scenes = tmp_path / "scenes"
    (scenes / "mp3d" / "sA").mkdir(parents=True)
    (scenes / "mp3d" / "sA" / "sA.glb").write_bytes(b"glTF")
    eps = [
        _episode(1),
        _episode(2, start_rotation=[0, float("nan"), 0, 1]),
        _episode(3, start_rotation=[0, 0, 0, 0]),
        _episode(4, goals=[{"position": [2.0, 0.1, -4.0], "radius": "three"}]),
        _episode(5),
    ]
    gt = {str(i): {"actions": [1, 1, 0], "locations": [[1.0, 0.1, -2.0]]} for i in range(1, 6)}
    gt["5"]["actions"] = [1, 1.9, 0]
    root = tmp_path / "R2R"
    _write_gz(root / "train" / "train.json.gz", {"episodes": eps})
    _write_gz(root / "train" / "train_gt.json.gz", gt)
    got = read_split("r2r", root, "train", scenes)
    assert [e.episode_id for e in got.episodes] == ["1"]
    reasons = {s.episode_id: (s.reason, s.detail) for s in got.skipped}
    assert reasons["2"][0] == "bad_field" and "start_rotation[1]" in reasons["2"][1]
    assert reasons["3"][0] == "bad_field" and "not a unit quaternion" in reasons["3"][1]
    assert reasons["4"][0] == "bad_field" and "goals[0].radius" in reasons["4"][1]
    assert reasons["5"][0] == "action_out_of_range" and "1.9" in reasons["5"][1]


# --- one line, exit 2 --------------------------------------------------------------------------------------


def test_os_errors_are_one_line_with_exit_2(demo_root: Path, tmp_path: Path, capsys) -> None:
    import typer

    from solnav.cli import _guard

    a_file = tmp_path / "taken"
    a_file.write_text("not a directory")
    for out in (a_file, a_file / "below"):
        res = CliRunner().invoke(app, _convert_args(demo_root, out))
        assert res.exit_code == 2, res.output
        assert str(a_file) in _error_line(res.output)
    where = tmp_path / "ro" / "config.json"

    def read_only() -> None:  # what a read-only out dir gives (root cannot make one here)
        raise PermissionError(13, "Permission denied", str(where))

    with pytest.raises(typer.Exit) as stopped:
        _guard(read_only)
    assert stopped.value.exit_code == 2
    assert capsys.readouterr().err == f"error: {where}: Permission denied\n"


def test_error_lines_and_the_config_dump_are_not_wrapped(demo_root: Path, tmp_path: Path) -> None:
    deep = tmp_path / ("a-rather-long-directory-name-" * 4) / "out"
    cmd = [sys.executable, "-m", "solnav.cli", *_convert_args(demo_root, deep)]
    cmd.remove("--json")
    done = subprocess.run([*cmd, "--set", "convert.shards=0"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 2
    assert _error_line(done.stderr) == "error: convert: convert.shards: must be >= 1, got 0"
    done = subprocess.run([*cmd, "--set", "convert.limit=1"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert f'"out": "{deep}",' in done.stderr  # the config dump keeps the long path on one line


def test_options_are_checked_before_anything_is_written(demo_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "o"
    for option in (["--executor", "rey"], ["-j", "0"]):
        res = CliRunner().invoke(app, _convert_args(demo_root, out) + option)
        assert res.exit_code == 2 and not out.exists(), res.output
    assert CliRunner().invoke(app, _convert_args(demo_root, out, "convert.limit=1")).exit_code == 0
    res = CliRunner().invoke(app, _convert_args(demo_root, out, "convert.limit=1") + ["--executor", "rey"])
    assert res.exit_code == 2 and "--executor" in _error_line(res.output)  # also when up to date


def test_a_corrupt_adapter_is_named(demo_root: Path, demo_checkpoint: Path, tmp_path: Path) -> None:
    broken = tmp_path / "ck"
    shutil.copytree(demo_checkpoint, broken)
    weights = broken / "adapter_model.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])
    sets = [
        f'eval.episodes="{demo_root / "datasets" / "R2R_VLNCE_synthetic"}"',
        f'eval.scenes="{demo_root / "scene_datasets"}"',
        f'eval.out="{tmp_path / "e"}"',
        f'eval.checkpoint="{broken}"',
    ]
    res = CliRunner().invoke(
        app, ["run", "eval", str(DEMO_MANIFEST)] + [x for s in sets for x in ("--set", s)]
    )
    assert res.exit_code == 2 and str(weights) in _error_line(res.output)


def test_a_truncated_frames_shard_is_named_before_training(demo_convert: Path, tmp_path: Path) -> None:
    from solnav.pipeline.corpus import Corpus

    copy = tmp_path / "c"
    shutil.copytree(demo_convert, copy)
    shard = sorted((copy / "frames").glob("train-*.parquet"))[0]
    shard.write_bytes(shard.read_bytes()[:2000])
    with pytest.raises(PipelineError, match=rf"{shard}: not a readable Parquet file"):
        Corpus.open(copy).frames([2], ["train"])


def test_a_corrupt_navigability_map_is_rebuilt(tiny_demo: Path) -> None:
    from solnav.pipeline.sim import make_simulator
    from solnav.pipeline.sim.base import SimConfig, resolve_sim

    glb = next((tiny_demo / "scene_datasets").rglob("*.glb"))
    nav = glb.with_suffix(".navmap.npz")
    assert nav.is_file()
    nav.write_bytes(b"PK\x03\x04 broken")
    sim = make_simulator(resolve_sim(SimConfig()))
    try:
        with pytest.warns(UserWarning, match="rasterising the navigability map"):
            sim.open_scene(glb)
        ep = read_split(
            "r2r", tiny_demo / "datasets" / "R2R_VLNCE_synthetic", "train", tiny_demo / "scene_datasets"
        )
        start = ep.episodes[0].start_position
        import numpy as np

        assert sim.is_navigable(np.asarray(start))
    finally:
        sim.close()


def test_augment_refuses_action_ids_outside_the_action_space(demo_convert: Path, tmp_path: Path) -> None:
    import pyarrow as pa

    from solnav.stages.augment import AugmentConfig
    from solnav.stages.augment import run as augment

    bad = tmp_path / "bad"
    shutil.copytree(demo_convert, bad)
    shard = sorted((bad / "samples").glob("train-*.parquet"))[0]
    table = pq.read_table(shard)
    chunks = table.column("actions").to_pylist()
    chunks[0] = [7, 0, 0, 0]
    table = table.set_column(
        table.schema.get_field_index("actions"),
        "actions",
        pa.array(chunks, table.schema.field("actions").type),
    )
    pq.write_table(table, shard)
    sets = [f'augment.input="{bad}"', f'augment.out="{tmp_path / "a"}"']
    with pytest.raises(PipelineError, match=rf"{shard}: field 'actions': action id outside 0..3"):
        augment(load_stage_config(DEMO_MANIFEST, "augment", AugmentConfig, sets), progress=False)


def test_an_empty_split_is_named_and_eval_of_nothing_exits_2(demo_root: Path, tmp_path: Path) -> None:
    root = tmp_path / "R2R"
    shutil.copytree(demo_root / "datasets" / "R2R_VLNCE_synthetic", root)
    gt_file = root / "val_unseen" / "val_unseen_gt.json.gz"
    with gzip.open(gt_file, "rt") as fh:
        gt = json.load(fh)
    _write_gz(gt_file, {k: {**v, "actions": [1, 7, 0]} for k, v in gt.items()})  # every one skipped
    sets = [
        f'convert.episodes="{root}"',
        f'convert.scenes="{demo_root / "scene_datasets"}"',
        f'convert.out="{tmp_path / "c"}"',
        "convert.splits=['val_seen', 'val_unseen']",
    ]
    summary = convert(load_stage_config(DEMO_MANIFEST, "convert", ConvertConfig, sets), progress=False)
    assert summary["empty_splits"] == ["val_unseen"] and summary["converted"] > 0
    # a job in which every trajectory is skipped while replaying converted nothing: it records nothing
    sets[2] = f'convert.out="{tmp_path / "none"}"'
    cfg = load_stage_config(DEMO_MANIFEST, "convert", ConvertConfig, [*sets, "convert.max_steps=1"])
    with pytest.raises(PipelineError, match=r"no episode .* was converted: .*too_long"):
        convert(cfg, progress=False)
    assert not (tmp_path / "none" / "manifest.json").exists()
    assert [p.name for p in (tmp_path / "none" / "_state").iterdir()] == ["inputs.json"]
    eval_sets = [
        f'eval.episodes="{demo_root / "datasets" / "R2R_VLNCE_synthetic"}"',
        f'eval.scenes="{demo_root / "scene_datasets"}"',
        f'eval.out="{tmp_path / "e"}"',
        'eval.policies=["forward"]',
        'eval.episode_ids=["no-such-episode"]',
    ]
    res = CliRunner().invoke(
        app, ["run", "eval", str(DEMO_MANIFEST)] + [x for s in eval_sets for x in ("--set", s)]
    )
    assert res.exit_code == 2 and "no episode of split 'val_unseen' was evaluated" in _error_line(res.output)


# --- one run per output directory ----------------------------------------------------------------------


def test_a_second_run_on_a_held_out_dir_stops_or_waits(demo_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "c"
    args = _convert_args(demo_root, out, "convert.limit=1")
    with out_dir_lock(out):
        res = CliRunner().invoke(app, args)
        assert res.exit_code == 2
        assert f"another run holds {out} (pid {os.getpid()})" in _error_line(res.output)
        assert not (out / "config.json").exists()  # nothing touched without the lock

    release = threading.Event()

    def hold() -> None:
        with out_dir_lock(out):
            release.set()
            time.sleep(1.5)

    holder = threading.Thread(target=hold)
    holder.start()
    release.wait()
    t0 = time.perf_counter()
    res = CliRunner().invoke(app, [*args, "--wait"])
    holder.join()
    assert res.exit_code == 0 and time.perf_counter() - t0 >= 1.0, res.output


SLOW_CONVERT = ("convert.shards=4", "convert.splits=['train']", "convert.sim.render='full'")
"""A conversion that runs long enough (full frames) for a second process to start while it holds OUT."""


def _popen_convert(demo_root: Path, out: Path, jobs: int) -> subprocess.Popen:
    args = _convert_args(demo_root, out, *SLOW_CONVERT)
    return subprocess.Popen(
        [sys.executable, "-m", "solnav.cli", *args, "-j", str(jobs)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip


@pytest.mark.slow
def test_concurrent_converts_do_not_corrupt_each_other(demo_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "c"
    first = _popen_convert(demo_root, out, 1)
    deadline = time.time() + 120
    while not (out / ".lock").is_file() or not (out / ".lock").read_text().strip():
        assert time.time() < deadline and first.poll() is None
        time.sleep(0.1)
    again = _convert_args(demo_root, out, *SLOW_CONVERT)
    second = subprocess.run(
        [sys.executable, "-m", "solnav.cli", *again], capture_output=True, text=True, timeout=300
    )
    assert first.poll() is None, "the first conversion ended before the second one started"
    assert second.returncode == 2 and f"(pid {first.pid})" in _error_line(second.stderr)
    assert first.wait(timeout=600) == 0, first.stderr.read() if first.stderr else ""


@pytest.mark.slow
def test_workers_die_with_their_driver(demo_root: Path, tmp_path: Path) -> None:
    import psutil

    driver = _popen_convert(demo_root, tmp_path / "c", 2)
    proc = psutil.Process(driver.pid)
    deadline = time.time() + 120
    workers: list[psutil.Process] = []
    while len(workers) < 2:  # the fork server's children: the pool workers
        assert time.time() < deadline and driver.poll() is None, (
            "the conversion ended before its workers started"
        )
        workers = [g for k in proc.children() for g in k.children()]
        time.sleep(0.2)
    family = [*proc.children(), *workers]
    time.sleep(1.0)  # well inside the job
    os.kill(driver.pid, signal.SIGKILL)
    driver.wait()
    _, alive = psutil.wait_procs(family, timeout=10)
    for p in alive:
        p.kill()
    assert not alive, f"{len(alive)} process(es) outlived the driver by 10 s: {[p.pid for p in alive]}"
