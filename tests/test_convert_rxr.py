"""RxR-CE format end to end: role files, language filter, string ids, re-derived 15 deg actions."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from solnav.pipeline.config import load_stage_config

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]


def test_rxr_manifest_converts_the_rxr_demo(tmp_path: Path) -> None:
    import duckdb

    from solnav.pipeline.demo.generate import generate
    from solnav.pipeline.episodes import read_split
    from solnav.stages.convert import ConvertConfig, run

    root = tmp_path / "demo"
    generate(root, scenes=2, episodes_per_scene=2, seed=3, fmt="rxr", progress=False)
    ds = root / "datasets" / "RxR_VLNCE_synthetic"
    out = tmp_path / "out"
    overrides = [
        f'convert.episodes="{ds}"',
        f'convert.scenes="{root / "scene_datasets"}"',
        f'convert.out="{out}"',
        "convert.shards=2",
        "convert.roles=['guide', 'follower']",
        "convert.languages=['en-US', 'en-IN']",
        "convert.sim.preset='r2r_ce'",  # the demo's houses are built for the R2R agent height
    ]
    cfg = load_stage_config(REPO / "manifests" / "rxr_ce.toml", "convert", ConvertConfig, overrides)
    assert cfg.actions == "rederive" and cfg.sim.actions.turn_deg == 15.0
    summary = run(cfg, progress=False)
    m = json.loads((out / "manifest.json").read_text())

    inputs = []
    for split in cfg.splits:
        part = read_split("rxr", ds, split, root / "scene_datasets", roles=cfg.roles)
        inputs += [(split, e.episode_id, e.language) for e in part.episodes]
    listed = {(e["split"], e["episode_id"]): e for e in m["episodes"]}
    assert sorted(listed) == sorted((s, i) for s, i, _ in inputs)
    for split, eid, lang in inputs:
        e = listed[(split, eid)]
        if lang == "hi-IN":
            assert e["status"] == "skipped" and e["reason"] == "language_filtered"
        else:
            assert e["status"] == "converted", e
            assert e["drift"]["final_m"] < 0.5  # the follower re-derives the same path
    assert summary["converted"] == sum(lang != "hi-IN" for *_, lang in inputs) > 0
    rows = duckdb.sql(
        f"select distinct language, episode_id from read_parquet('{out}/samples/*.parquet')"
    ).fetchall()
    assert {r[0] for r in rows} <= {"en-US", "en-IN"} and all(isinstance(r[1], str) for r in rows)
    acts = duckdb.sql(
        f"select list_distinct(flatten(list(actions))) from read_parquet('{out}/samples/*.parquet')"
    )
    assert set(acts.fetchall()[0][0]) <= {0, 1, 2, 3}
    timed = duckdb.sql(
        f"select instruction, timed_instruction from read_parquet('{out}/samples/*.parquet')"
    ).fetchall()
    assert timed and all([w["word"] for w in words] == text.split() for text, words in timed)
    assert all(w["start_time"] is not None for _, words in timed[:20] for w in words)
