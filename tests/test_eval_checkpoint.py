"""The checkpoint policy end to end: a tiny model trained on the demo conversion, evaluated closed loop
with its own prompt config, refused with another one, scored offline, and timed by the latency bench."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from solnav.bench.latency import bench_latency
from solnav.eval import run as eval_run
from solnav.eval.run import EvalConfig
from solnav.pipeline.config import load_manifest, load_stage_config
from solnav.pipeline.errors import PipelineError

from conftest import DEMO_MANIFEST


@pytest.fixture(scope="module")
def checkpoint(demo_checkpoint: Path) -> Path:
    return demo_checkpoint


def cfg_for(demo_root: Path, out: Path, checkpoint: Path, *overrides: str) -> EvalConfig:
    doc = load_manifest(DEMO_MANIFEST)
    doc["eval"].pop("offline", None)
    sets = [
        f'eval.episodes="{demo_root / "datasets" / "R2R_VLNCE_synthetic"}"',
        f'eval.scenes="{demo_root / "scene_datasets"}"',
        f'eval.out="{out}"',
        f'eval.checkpoint="{checkpoint}"',
        'eval.policies=["checkpoint"]',
        "eval.limit=2",
        "eval.max_steps=30",
        "eval.maps=1",
    ]
    return load_stage_config(doc, "eval", EvalConfig, sets + list(overrides))


@pytest.mark.slow
def test_checkpoint_runs_closed_loop_with_its_prompt_config(
    demo_root: Path, demo_convert: Path, checkpoint: Path, tmp_path: Path
) -> None:
    cfg = cfg_for(
        demo_root, tmp_path / "e", checkpoint, f'eval.offline="{demo_convert}"', "eval.offline_limit=40"
    )
    res = eval_run.run(cfg, progress=False)
    s = res["policies"]["checkpoint"]
    assert s["metrics"]["episodes"] == 2
    assert s["latency_median_s"]["t_model"] > 0 and s["latency_median_s"]["t_sop"] > 0
    bound = json.loads((tmp_path / "e" / "checkpoint" / "config.json").read_text())["config"]
    assert bound["prompt"]["style"] == "compact" and bound["prompt"]["history"] is False
    for f in (tmp_path / "e" / "checkpoint" / "episodes").glob("*.json"):
        rec = json.loads(f.read_text())
        assert rec["queries"] == rec["steps"] == len(rec["actions"])  # strategy "first": one query a step
        assert rec["steps"] <= 30 and len(rec["positions"]) == rec["steps"] + 1
    off = s["offline"]
    assert off["samples"] == 40 and 0.0 <= off["step0_accuracy"] <= 1.0
    assert all(f"step{k}_accuracy" in off for k in range(4)) and sum(map(sum, off["confusion_step0"])) == 40
    assert json.loads((tmp_path / "e" / "checkpoint" / "offline.json").read_text())["samples"] == 40


def test_checkpoint_with_another_prompt_config_is_refused(
    demo_root: Path, checkpoint: Path, tmp_path: Path
) -> None:
    cfg = cfg_for(demo_root, tmp_path / "e", checkpoint, 'eval.prompt.style="paper"')
    with pytest.raises(PipelineError, match=r"eval.prompt.current: eval has 6, checkpoint .* has 4"):
        eval_run.run(cfg, progress=False)
    assert not (tmp_path / "e" / "checkpoint").exists()


def test_missing_checkpoint_dir_is_named(demo_root: Path, tmp_path: Path) -> None:
    cfg = cfg_for(demo_root, tmp_path / "e", tmp_path / "no-such-train")
    with pytest.raises(PipelineError, match="eval.checkpoint: .*no-such-train: not found"):
        eval_run.run(cfg, progress=False)


@pytest.mark.slow
def test_latency_bench_reports_every_part(checkpoint: Path) -> None:
    r: dict[str, Any] = bench_latency(checkpoint, steps=8)
    m = r["median_ms"]
    assert r["steps"] == 8
    for key in ("render_sparse", "render_full", "render_full_640", "sop_sparse", "sop_full", "model"):
        assert m[key] is not None and m[key] > 0, key
    assert m["render_full_640"] > m["render_full"]  # 4.7x the pixels
    assert "model forward" in r["table"]


@pytest.mark.slow
def test_closed_loop_ablations_paired_differences_and_what_it_reads(
    demo_root: Path, demo_convert: Path, checkpoint: Path, tmp_path: Path
) -> None:
    policies = '["checkpoint", "checkpoint:grids_swapped", "checkpoint:grids_blank", "stop", "random"]'
    cfg = cfg_for(
        demo_root, tmp_path / "e", checkpoint, f"eval.policies={policies}", f'eval.offline="{demo_convert}"',
        "eval.offline_limit=20", "eval.reads_samples=30", 'eval.strategy="chain"',
    )  # fmt: skip
    res = eval_run.run(cfg, progress=False)
    pol = res["policies"]
    for name in ("checkpoint:grids_swapped", "checkpoint:grids_blank"):
        assert pol[name]["metrics"]["episodes"] == 2 and pol[name]["checkpoint"] == str(checkpoint)
        assert (tmp_path / "e" / name.replace(":", "-") / "episodes.parquet").is_file()
    # the same episodes, paired against both baselines, every policy but the baselines themselves
    assert set(res["paired"]) == {"checkpoint", "checkpoint:grids_swapped", "checkpoint:grids_blank"}
    d = res["paired"]["checkpoint"]["stop"]
    assert d["episodes"] == 2 and set(d) >= {"success", "ne", "spl", "ndtw"}
    stop = {r["episode_id"]: r["ne"] for r in _records(tmp_path / "e" / "stop")}
    mine = {r["episode_id"]: r["ne"] for r in _records(tmp_path / "e" / "checkpoint")}
    assert d["ne"]["mean"] == pytest.approx(sum(mine[k] - stop[k] for k in stop) / 2)
    ci = pol["checkpoint"]["metrics"]["ci95"]
    assert 0.0 <= ci["success"][0] <= pol["checkpoint"]["metrics"]["success"] <= ci["success"][1] <= 1.0
    assert ci["ne"][0] <= pol["checkpoint"]["metrics"]["ne"] <= ci["ne"][1]
    assert "dSR [95% CI]" in res["table"] and "| checkpoint:grids_swapped | stop | 2 |" in res["table"]
    reads = pol["checkpoint"]["offline"]["reads"]
    assert (
        reads["samples"] == 30 and "grids" in reads["parts"] and "what the checkpoint reads" in res["table"]
    )
    summary = json.loads((tmp_path / "e" / "summary.json").read_text())
    assert summary["paired"]["checkpoint"]["random"]["episodes"] == 2


def _records(policy_dir: Path) -> list[dict[str, Any]]:
    return [json.loads(f.read_text()) for f in sorted((policy_dir / "episodes").glob("*.json"))]


def test_grids_swapped_without_a_donor_corpus_is_a_config_error(
    demo_root: Path, checkpoint: Path, tmp_path: Path
) -> None:
    cfg = cfg_for(demo_root, tmp_path / "e", checkpoint, 'eval.policies=["checkpoint:grids_swapped"]')
    with pytest.raises(PipelineError, match="needs a corpus to take grids from"):
        eval_run.run(cfg, progress=False)
    assert not (tmp_path / "e").exists()
    with pytest.raises(PipelineError, match="unknown policy 'checkpoint:colour'"):
        cfg_for(demo_root, tmp_path / "e", checkpoint, 'eval.policies=["checkpoint:colour"]')
