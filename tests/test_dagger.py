"""The DAgger stage: labels are the expert's actions at the recorded poses, provenance per row and in the
manifest, the corpus checks (readers agree, spec equals the source's), resume and -j byte-identical, and
config faults refused before anything is written."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from solnav.pipeline.corpus import Corpus
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.jsonio import read_json
from solnav.pipeline.obs.actions import Action
from solnav.stages.dagger import DaggerConfig, DaggerStage, run

from conftest import DEMO_MANIFEST

LOOSE = {"keep_goal_radius": 1e3, "keep_ratio": 1e3, "keep_ratio_takeover": 1e3}
"""Keep every rolled-out episode (the filter itself is tested on its own)."""


def _cfg(demo_root: Path, convert: Path, checkpoint: Path, out: Path, **kw: object) -> DaggerConfig:
    base = {
        "corpus": convert,
        "checkpoint": checkpoint,
        "out": out,
        "episodes": demo_root / "datasets" / "R2R_VLNCE_synthetic",
        "scenes": demo_root / "scene_datasets",
        "limit": 4,
        "max_steps": 60,
        "beta": 0.5,
        "strategy": "chain",
        "shards": 2,
        **LOOSE,
    }
    base.update(kw)
    return DaggerConfig(**base)  # type: ignore[arg-type]


def _digests(out: Path) -> dict[str, str]:
    return {
        str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
        for kind in ("frames", "samples")
        for p in sorted((out / kind).glob("*.parquet"))
    }


@pytest.fixture(scope="module")
def collected(demo_root: Path, demo_convert: Path, demo_checkpoint: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dagger") / "out"
    run(_cfg(demo_root, demo_convert, demo_checkpoint, out), progress=False)
    return out


def _sim(corpus: Path):
    from solnav.pipeline.sim import make_simulator

    spec = Corpus.open(corpus).spec
    assert spec is not None
    return make_simulator(spec.sim_config())


def test_labels_are_the_followers_actions_at_the_recorded_poses(demo_root, demo_convert, collected) -> None:
    """Place a fresh simulator at every recorded pose and ask the greedy follower directly, aimed at the
    recorded waypoint (passing waypoints within 0.5 m, stopping within 0.25 m of the goal): its next four
    actions are the row's label."""
    from solnav.pipeline.episodes import read_split
    from solnav.pipeline.sim.base import Pose

    eps = {
        e.episode_id: e
        for e in read_split(
            "r2r", demo_root / "datasets" / "R2R_VLNCE_synthetic", "train", demo_root / "scene_datasets"
        ).episodes
    }
    corpus = Corpus.open(collected)
    frames = {(r["frames_key"], r["step"]): r for r in pq.read_table(collected / "frames").to_pylist()}
    sim, scene, checked = _sim(demo_convert), None, 0
    for row in corpus.samples("train"):
        ep = eps[row["episode_id"]]
        if ep.scene_path != scene:
            sim.open_scene(ep.scene_path)
            scene = ep.scene_path
        f = frames[(row["frames_key"], row["step"])]
        sim.place(Pose(np.asarray(f["position"], dtype=np.float64), float(f["yaw"])))
        path, wp, want = list(ep.reference_path), row["expert_waypoint"], []
        while len(want) < 4:
            last = wp == len(path) - 1
            a = sim.greedy_action(np.asarray(path[wp]), 0.25 if last else 0.5)
            if a == Action.STOP and not last:
                wp += 1
                continue
            want.append(int(a))
            if a == Action.STOP:
                break
            sim.step(a)
        want += [int(Action.STOP)] * (4 - len(want))
        assert list(row["actions"]) == want, row["sample_id"]
        checked += 1
    sim.close()
    assert checked == corpus.num_samples("train") > 0


def test_provenance_per_row_and_in_the_manifest(collected, demo_convert) -> None:
    manifest = read_json(collected / "manifest.json")
    d = manifest["dagger"]
    assert manifest["stage"] == "dagger" and d["round"] == 1 and d["beta"] == 0.5
    rows = pq.read_table(collected / "samples").to_pylist()
    assert {r["dagger_round"] for r in rows} == {1}
    assert {r["beta"] for r in rows} == {0.5}
    assert {r["checkpoint_sha256"] for r in rows} == {d["checkpoint_sha256"]}
    actors = {r["actor"] for r in rows}
    assert actors == {"policy", "expert"}, actors  # beta 0.5 over four episodes: both act
    frames = pq.read_table(collected / "frames", columns=["frames_key", "step", "action"]).to_pylist()
    assert len(frames) == len(rows)  # one sample per visited state (one instruction per rollout)
    assert all(r["sample_id"].startswith("train/r1/") for r in rows)  # never a source corpus's id
    kept = [a for a in manifest["episodes"] if a["status"] == "collected"]
    assert len(kept) == d["kept"] == manifest["counts"]["collected"] == 4
    assert sum(a["policy_steps"] for a in kept) == sum(r["actor"] == "policy" for r in rows)
    # the spec is the source corpus's, so the collected rows train beside it
    assert manifest["observation_spec"] == read_json(demo_convert / "manifest.json")["observation_spec"]
    assert (collected / "README.md").read_text().count("DAgger") >= 1


def test_readers_agree_on_the_collected_corpus(collected) -> None:
    import datasets
    import duckdb
    import polars as pl

    n = read_json(collected / "manifest.json")["counts"]["samples"]
    ds = datasets.load_dataset(str(collected), "samples", split="train")
    con = duckdb.connect()
    sql = con.execute(f"select count(*) from '{collected}/samples/*.parquet'").fetchone()[0]
    frames_sql = con.execute(f"select count(*) from '{collected}/frames/*.parquet'").fetchone()[0]
    pols = pl.scan_parquet(f"{collected}/samples/*.parquet").select(pl.len()).collect().item()
    assert len(ds) == sql == pols == frames_sql == n
    assert set(ds.column_names) >= {"actor", "beta", "dagger_round", "checkpoint_sha256", "expert_waypoint"}


def test_rerun_is_up_to_date_and_jobs_give_the_same_bytes(
    demo_root, demo_convert, demo_checkpoint, collected, tmp_path
) -> None:
    cfg = _cfg(demo_root, demo_convert, demo_checkpoint, collected)
    assert run(cfg, progress=False)["status"].startswith("up to date")
    two = _cfg(demo_root, demo_convert, demo_checkpoint, tmp_path / "j2")
    run(two, progress=False, jobs=2)
    assert _digests(tmp_path / "j2") == _digests(collected)


def test_keep_filter_drops_efficient_and_unfinished_episodes(
    demo_root, demo_convert, demo_checkpoint, tmp_path
):
    """beta 1: the expert walks the reference path, as efficient as it (ratio about 1), so the anchor's
    filter keeps none of them, and an empty corpus is refused, never published."""
    cfg = _cfg(demo_root, demo_convert, demo_checkpoint, tmp_path / "o", beta=1.0, max_steps=300,
               keep_goal_radius=0.5, keep_ratio=0.85, keep_ratio_takeover=0.93)  # fmt: skip
    with pytest.raises(PipelineError, match="no episode was kept .*too_efficient 4"):
        run(cfg, progress=False)
    assert not (tmp_path / "o" / "manifest.json").exists()


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ({"p": 1.5}, "dagger.p: must be in"),
        ({"strategy": "best"}, "dagger.strategy: expected one of"),
        ({"round": 0}, "dagger.round: must be >= 1"),
    ],
)
def test_bad_settings_are_refused(demo_root, demo_convert, demo_checkpoint, tmp_path, override, message):
    with pytest.raises(PipelineError, match=message):
        _cfg(demo_root, demo_convert, demo_checkpoint, tmp_path / "o", **override)
    assert not (tmp_path / "o").exists()


def test_wrong_inputs_stop_before_anything_is_written(demo_root, demo_convert, demo_checkpoint, tmp_path):
    with pytest.raises(PipelineError, match="dagger.checkpoint: .*not found"):
        DaggerStage(_cfg(demo_root, demo_convert, tmp_path / "nope", tmp_path / "o"))
    with pytest.raises(PipelineError, match="dagger.corpus: .*no samples shards"):
        DaggerStage(_cfg(demo_root, demo_checkpoint.parent, demo_checkpoint, tmp_path / "o"))
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_kill_9_then_rerun_is_byte_identical(demo_root, demo_convert, demo_checkpoint, collected, tmp_path):
    """A collection killed with SIGKILL after its first shard is recorded resumes to the same bytes."""
    out = tmp_path / "killed"
    sets = [
        f'dagger.corpus="{demo_convert}"', f'dagger.checkpoint="{demo_checkpoint}"', f'dagger.out="{out}"',
        f'dagger.episodes="{demo_root / "datasets" / "R2R_VLNCE_synthetic"}"',
        f'dagger.scenes="{demo_root / "scene_datasets"}"', "dagger.limit=4", "dagger.max_steps=60",
        "dagger.beta=0.5", 'dagger.strategy="chain"', "dagger.shards=2",
        *(f"dagger.{k}={v}" for k, v in LOOSE.items()),
    ]  # fmt: skip
    cmd = [sys.executable, "-m", "solnav.cli", "run", "dagger", str(DEMO_MANIFEST), "--json"]
    cmd += [a for s in sets for a in ("--set", s)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 300
    while time.time() < deadline and not list((out / "_state").glob("train-*.json")):
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "manifest.json").exists()
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    assert _digests(out) == _digests(collected)


@pytest.mark.slow
def test_rounds_collect_train_on_the_union_and_evaluate(demo_root, demo_convert, demo_checkpoint, tmp_path):
    """One round of ``pipeline rounds`` on the tiny policy: round 0 evaluated, round 1 collected, trained
    on the source corpus plus the collected one, evaluated; a rerun finds every step done."""
    from solnav.rounds import run_rounds

    from train_support import TRAINED_PROMPT

    ds = demo_root / "datasets" / "R2R_VLNCE_synthetic"
    sets = [
        f'dagger.corpus="{demo_convert}"', f'dagger.checkpoint="{demo_checkpoint}"',
        f'dagger.episodes="{ds}"', f'dagger.scenes="{demo_root / "scene_datasets"}"', "dagger.limit=3",
        "dagger.rounds=1", f'dagger.rounds_out="{tmp_path / "rounds"}"', "dagger.max_steps=60",
        *(f"dagger.{k}={v}" for k, v in LOOSE.items()),
        f'train.data=["{demo_convert}"]', f'train.model="{_model(demo_checkpoint)}"',
        "train.max_steps=2", "train.eval_steps=2", "train.max_train_samples=16", "train.max_eval_samples=8",
        "train.length_stats_samples=8", "train.reads_samples=8", 'train.eval_splits=["val_seen"]',
        'train.selection={split = "val_seen", holdout = 0.0}', "train.max_length=256",
        f'eval.episodes="{ds}"', f'eval.scenes="{demo_root / "scene_datasets"}"', "eval.limit=2",
        'eval.policies=["checkpoint", "stop"]', "eval.max_steps=20", "eval.maps=0",
        f'eval.offline="{demo_convert}"', "eval.offline_limit=4", "eval.reads_samples=0",
    ]  # fmt: skip
    sets.append("train.prompt=" + _toml_table(TRAINED_PROMPT))
    result = run_rounds(DEMO_MANIFEST, sets, progress=False)
    rows = result["rounds"]
    assert [r["round"] for r in rows] == [0, 1]
    assert rows[1]["collected"]["collected"] == 3
    config = read_json(tmp_path / "rounds" / "round-1" / "train" / "train_config.json")
    data = config.get("config", config)["data"]
    assert len(data) == 2 and data[1].endswith("collect")
    assert rows[1]["eval"]["checkpoint"]["episodes"] == 2
    assert (tmp_path / "rounds" / "rounds.md").read_text().count("| 1 |") == 1
    again = run_rounds(DEMO_MANIFEST, sets, progress=False)
    assert again["rounds"][1]["collected"]["collected"] == 3


def _model(checkpoint: Path) -> str:
    doc = read_json(Path(checkpoint) / "train_config.json")
    return str((Path(checkpoint) / doc["config"]["model"]).resolve())  # published relative to the checkpoint


def _toml_table(cfg: object) -> str:
    from solnav.pipeline.config import to_dict

    items = ", ".join(f"{k} = {_toml_value(v)}" for k, v in to_dict(cfg).items() if v is not None)
    return "{" + items + "}"


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return str(v)


@pytest.mark.slow
def test_ray_executor_gives_the_same_bytes(demo_root, demo_convert, demo_checkpoint, collected, tmp_path):
    pytest.importorskip("ray")
    run(
        _cfg(demo_root, demo_convert, demo_checkpoint, tmp_path / "ray"),
        progress=False,
        jobs=2,
        executor="ray",
    )
    assert _digests(tmp_path / "ray") == _digests(collected)


def test_a_changed_checkpoint_is_never_up_to_date(demo_root, demo_convert, demo_checkpoint, tmp_path) -> None:
    import shutil

    ckpt = tmp_path / "ckpt"
    shutil.copytree(demo_checkpoint, ckpt)
    cfg = _cfg(demo_root, demo_convert, ckpt, tmp_path / "o", limit=1, max_steps=10)
    run(cfg, progress=False)
    card = ckpt / "README.md"
    card.write_text(card.read_text() + "\nedited\n")
    with pytest.raises(PipelineError, match="other input files .*README.md"):
        run(cfg, progress=False)
