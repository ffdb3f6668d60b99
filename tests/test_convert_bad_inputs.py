"""Bad inputs: whole-file problems stop the job with a clear error; per-episode problems are skipped
and recorded in manifest.json with a reason. Also: shared paths are rendered once, and re-derived
actions follow the reference path."""

from __future__ import annotations

import copy
import gzip
import json
import shutil
from pathlib import Path

import pytest

from solnav.pipeline.config import load_stage_config
from solnav.pipeline.errors import PipelineError

from conftest import DEMO_MANIFEST

pytestmark = pytest.mark.slow

SPLIT = "val_seen"


def _read(path: Path):
    with gzip.open(path, "rt") as fh:
        return json.load(fh)


def _write(path: Path, doc) -> None:
    with gzip.open(path, "wt") as fh:
        json.dump(doc, fh)


@pytest.fixture()
def dataset(demo_root: Path, tmp_path: Path) -> Path:
    """A private copy of the demo's episode files (scenes stay shared)."""
    src = demo_root / "datasets" / "R2R_VLNCE_synthetic" / SPLIT
    dst = tmp_path / "R2R" / SPLIT
    shutil.copytree(src, dst)
    return dst.parent


def _run(demo_root: Path, dataset: Path, out: Path, *extra: str) -> dict:
    from solnav.stages.convert import ConvertConfig, run

    overrides = [
        f'convert.episodes="{dataset}"',
        f'convert.scenes="{demo_root / "scene_datasets"}"',
        f'convert.out="{out}"',
        f"convert.splits=['{SPLIT}']",
        "convert.shards=1",
        *extra,
    ]
    run(load_stage_config(DEMO_MANIFEST, "convert", ConvertConfig, overrides), progress=False)
    return json.loads((out / "manifest.json").read_text())


def test_whole_file_problems_raise_naming_the_file(demo_root: Path, dataset: Path, tmp_path: Path) -> None:
    f = dataset / SPLIT / f"{SPLIT}.json.gz"
    raw = f.read_bytes()
    f.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(PipelineError, match=rf"{SPLIT}\.json\.gz: corrupt or truncated gzip"):
        _run(demo_root, dataset, tmp_path / "o1")
    with gzip.open(f, "wt") as fh:
        fh.write('{"episodes": [{"episode_id": 1,,}]}')
    with pytest.raises(PipelineError, match=rf"{SPLIT}\.json\.gz: malformed JSON at line 1"):
        _run(demo_root, dataset, tmp_path / "o2")
    assert not (tmp_path / "o1" / "manifest.json").exists()


def test_per_episode_problems_are_skipped_with_reasons(
    demo_root: Path, dataset: Path, tmp_path: Path
) -> None:
    ep_file = dataset / SPLIT / f"{SPLIT}.json.gz"
    gt_file = dataset / SPLIT / f"{SPLIT}_gt.json.gz"
    doc, gt = _read(ep_file), _read(gt_file)
    eps = doc["episodes"]
    assert len(eps) >= 1
    base = eps[0]
    next_id = max(int(e["episode_id"]) for e in eps) + 1
    bad = {}

    def add(reason: str, change, gt_entry=True) -> None:
        nonlocal next_id
        e = copy.deepcopy(base)
        e["episode_id"] = next_id
        e["trajectory_id"] = 10_000 + next_id
        change(e)
        eps.append(e)
        if gt_entry:
            gt[str(next_id)] = copy.deepcopy(gt[str(base["episode_id"])])
        bad[str(next_id)] = reason
        next_id += 1

    add("missing_gt", lambda e: None, gt_entry=False)
    add("unknown_scene", lambda e: e.update(scene_id="synthetic/nowhere/nowhere.glb"))
    add("empty_instruction", lambda e: e["instruction"].update(instruction_text=""))
    add("start_not_navigable", lambda e: e.update(start_position=[500.0, e["start_position"][1], 500.0]))
    del gt[str(next_id - 1)]["locations"]  # kept, they would not fit the moved start (bad_locations)
    add("action_out_of_range", lambda e: None)
    gt[str(next_id - 1)]["actions"] = [1, 7, 0]
    _write(ep_file, doc)
    _write(gt_file, gt)

    m = _run(demo_root, dataset, tmp_path / "out")
    status = {e["episode_id"]: e for e in m["episodes"]}
    for eid, reason in bad.items():
        assert status[eid]["status"] == "skipped" and status[eid]["reason"] == reason, status[eid]
        assert status[eid]["detail"]
    assert status[str(base["episode_id"])]["status"] == "converted"
    assert m["counts"]["skipped_by_reason"] == {r: 1 for r in sorted(bad.values())}
    assert m["counts"]["episodes"] == len(eps)


def test_shared_paths_render_once_unless_they_disagree(
    demo_root: Path, dataset: Path, tmp_path: Path
) -> None:
    ep_file = dataset / SPLIT / f"{SPLIT}.json.gz"
    gt_file = dataset / SPLIT / f"{SPLIT}_gt.json.gz"
    doc, gt = _read(ep_file), _read(gt_file)
    base = doc["episodes"][0]
    tid = base["trajectory_id"]
    sharing = sum(e["trajectory_id"] == tid for e in doc["episodes"])  # the demo shares paths too
    twin = copy.deepcopy(base) | {"episode_id": 900001}
    twin["instruction"] = {"instruction_text": "a second instruction for the same path"}
    odd = copy.deepcopy(base) | {"episode_id": 900002}
    odd["instruction"] = {"instruction_text": "same path id, but the agent turns first"}
    doc["episodes"] += [twin, odd]
    gt["900001"] = gt[str(base["episode_id"])]
    gt["900002"] = copy.deepcopy(gt[str(base["episode_id"])])
    gt["900002"]["actions"] = [2] + gt["900002"]["actions"]
    _write(ep_file, doc)
    _write(gt_file, gt)

    out = tmp_path / "out"
    m = _run(demo_root, dataset, out)
    status = {e["episode_id"]: e for e in m["episodes"]}
    a, b, c = (status[str(i)] for i in (base["episode_id"], 900001, 900002))
    assert a["frames_key"] == b["frames_key"] == f"{SPLIT}/{tid}"
    assert c["frames_key"] == f"{SPLIT}/{tid}~900002" and "rendered apart" in c["note"]
    import duckdb

    q = f"select frames_key, count(*) from read_parquet('{out}/frames/*.parquet') group by 1"
    per_key = dict(duckdb.sql(q).fetchall())
    assert per_key[a["frames_key"]] == a["steps"] and per_key[c["frames_key"]] == c["steps"] == a["steps"] + 1
    q = f"select count(*) from read_parquet('{out}/samples/*.parquet') where frames_key = '{a['frames_key']}'"
    assert duckdb.sql(q).fetchall()[0][0] == (sharing + 1) * a["steps"]
    assert sum(e.get("frames_key") == a["frames_key"] for e in m["episodes"]) == sharing + 1


def test_rederive_follows_reference_path_and_records_drift(
    demo_root: Path, dataset: Path, tmp_path: Path
) -> None:
    m = _run(demo_root, dataset, tmp_path / "re", "convert.actions='rederive'")
    conv = [e for e in m["episodes"] if e["status"] == "converted"]
    assert conv, m["counts"]
    for e in conv:
        assert e["drift"] is not None and e["drift"]["final_m"] >= 0.0
    # the follower stops within its radius of each waypoint: the path ends near the goal
    assert m["drift"]["final_m_mean"] < 1.0
    assert m["config"]["sim"]["actions"] == {"forward_m": 0.25, "turn_deg": 15.0}


def test_limit_is_accounted_for_and_changed_inputs_refuse(
    demo_root: Path, dataset: Path, tmp_path: Path
) -> None:
    out = tmp_path / "lim"
    m = _run(demo_root, dataset, out, "convert.limit=1")
    by_status = {e["status"] for e in m["episodes"]}
    assert m["counts"]["converted"] == 1 and by_status == {"converted", "skipped"}
    assert set(m["counts"]["skipped_by_reason"]) == {"limit"}
    ep_file = dataset / SPLIT / f"{SPLIT}.json.gz"
    doc = _read(ep_file)
    doc["episodes"][0]["instruction"]["instruction_text"] += " Then stop."
    _write(ep_file, doc)
    with pytest.raises(
        PipelineError, match=r"written from other input files \(input .*val_seen.json.gz changed"
    ):
        _run(demo_root, dataset, out, "convert.limit=1")
