"""The synthetic demo: MP3D-format files that the real readers load, R2R-CE / RxR-CE episode files that
follow docs/formats.md, and gt actions that replay exactly in the mesh backend."""

from __future__ import annotations

import gzip
import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh
from plyfile import PlyData

from solnav.pipeline.demo.generate import generate
from solnav.pipeline.demo.houses import PALETTE
from solnav.pipeline.demo.trajectories import replay_deviation
from solnav.pipeline.obs.actions import habitat_to_solnav
from solnav.pipeline.obs.semantics import MPCAT40
from solnav.pipeline.sim.base import PRESETS, Pose, SimConfig, yaw_from_quaternion
from solnav.pipeline.sim.mesh import MeshSimulator

SPLITS = ("train", "val_seen", "val_unseen")


def _load(path: Path):
    with gzip.open(path, "rt") as fh:
        return json.load(fh)


def _vec(x, n: int) -> bool:
    return isinstance(x, list) and len(x) == n and all(isinstance(v, float | int) for v in x)


def _check_episode(e: dict, rxr: bool) -> None:
    idt = str if rxr else int
    assert isinstance(e["episode_id"], idt) and isinstance(e["trajectory_id"], idt)
    assert e["scene_id"].startswith("synthetic/") and e["scene_id"].endswith(".glb")
    assert _vec(e["start_position"], 3) and _vec(e["start_rotation"], 4)
    q = e["start_rotation"]
    assert q[0] == 0 and q[2] == 0 and math.isclose(q[1] ** 2 + q[3] ** 2, 1.0)  # yaw only, [x, y, z, w]
    assert e["info"]["geodesic_distance"] > 0
    assert len(e["goals"]) == 1 and _vec(e["goals"][0]["position"], 3) and e["goals"][0]["radius"] == 3.0
    assert all(_vec(p, 3) for p in e["reference_path"]) and len(e["reference_path"]) >= 2
    assert (
        e["reference_path"][0] == e["start_position"] and e["reference_path"][-1] == e["goals"][0]["position"]
    )
    ins = e["instruction"]
    assert isinstance(ins["instruction_text"], str) and ins["instruction_text"]
    if rxr:
        assert isinstance(ins["instruction_id"], str)
        assert ins["language"] in ("en-US", "en-IN", "hi-IN", "te-IN")
        assert {"annotator_id", "edit_distance", "timed_instruction"} <= ins.keys()
        assert all({"word", "start_time", "end_time"} <= w.keys() for w in ins["timed_instruction"])
    else:
        assert len(ins["instruction_tokens"]) == 200 and all(
            isinstance(t, int) for t in ins["instruction_tokens"]
        )


def _check_gt(gt: dict, episodes: list[dict]) -> None:
    assert set(gt) == {str(e["episode_id"]) for e in episodes}
    for g in gt.values():
        assert g["actions"][-1] == 0 and all(a in (0, 1, 2, 3) for a in g["actions"])
        assert g["forward_steps"] == sum(1 for a in g["actions"] if a == 1)
        locs = g["locations"]
        assert all(_vec(p, 3) for p in locs)
        assert all(p != q for p, q in zip(locs[:-1], locs[1:], strict=True))  # duplicates dropped
        assert len(locs) <= g["forward_steps"] + 1 < len(g["actions"])


def test_scene_files_load_with_standard_readers(demo_root: Path) -> None:
    root = demo_root / "scene_datasets" / "synthetic"
    scenes = sorted(p for p in root.iterdir() if p.is_dir())
    assert len(scenes) == 3
    assert json.loads((root / "mp3d.scene_dataset_config.json").read_text())["stages"]["default_attributes"]
    seen_categories: set[str] = set()
    for d in scenes:
        name = d.name
        mesh = trimesh.load(d / f"{name}.glb", force="mesh")
        ply = PlyData.read(str(d / f"{name}_semantic.ply"))
        assert ply.text is False  # binary
        assert "object_id" in {p.name for p in ply["face"].properties}
        # habitat-sim needs 8-bit vertex colours in a semantic PLY, as real MP3D files have.
        assert {("red", "u1"), ("green", "u1"), ("blue", "u1")} <= {
            (p.name, p.val_dtype) for p in ply["vertex"].properties
        }
        assert len(ply["face"]) == len(mesh.faces)
        # Straightforward reader of habitat-sim's .house format: C lines by position, O lines by index.
        lines = (d / f"{name}.house").read_text().splitlines()
        assert lines[0] == "ASCII 1.1"
        cats = [ln.split() for ln in lines if ln.startswith("C ")]
        objs = [ln.split() for ln in lines if ln.startswith("O ")]
        for c in cats:
            assert MPCAT40[int(c[4])] == c[5]
        ids = set(np.asarray(ply["face"]["object_id"]).tolist())
        assert ids <= {int(o[1]) for o in objs}
        seen_categories |= {cats[int(o[3])][5] for o in objs}
        # z-up: the ceiling is at file z = 2.6 + 0.05.
        assert np.asarray(ply["vertex"]["z"]).max() == pytest.approx(2.65, abs=1e-5)
        assert (d / f"{name}.navmap.npz").is_file()
    assert len(seen_categories) >= 25


def test_episode_files_follow_spec(demo_root: Path) -> None:
    root = demo_root / "datasets" / "R2R_VLNCE_synthetic"
    scenes_by_split = {}
    for split in SPLITS:
        doc = _load(root / split / f"{split}.json.gz")
        assert set(doc) == {"episodes", "instruction_vocab"}
        assert doc["episodes"], split
        for e in doc["episodes"]:
            _check_episode(e, rxr=False)
        _check_gt(_load(root / split / f"{split}_gt.json.gz"), doc["episodes"])
        scenes_by_split[split] = {e["scene_id"] for e in doc["episodes"]}
        by_traj: dict[int, list[dict]] = {}
        for e in doc["episodes"]:
            by_traj.setdefault(e["trajectory_id"], []).append(e)
        assert all(1 <= len(v) <= 3 for v in by_traj.values())
        for v in by_traj.values():  # instructions of one path differ; the path does not
            assert len({e["instruction"]["instruction_text"] for e in v}) == len(v)
            assert len({json.dumps(e["reference_path"]) for e in v}) == 1
    assert not scenes_by_split["val_unseen"] & (scenes_by_split["train"] | scenes_by_split["val_seen"])
    assert scenes_by_split["val_seen"] <= scenes_by_split["train"]


def test_paths_are_r2r_like(demo_root: Path) -> None:
    doc = _load(demo_root / "datasets" / "R2R_VLNCE_synthetic" / "train" / "train.json.gz")
    for e in doc["episodes"]:
        assert 4.0 <= e["info"]["geodesic_distance"] <= 15.5
        text = e["instruction"]["instruction_text"].lower()
        assert any(r in text for r in ("room", "kitchen", "bathroom", "hallway", "office"))


@pytest.mark.slow
def test_gt_replays_exactly(demo_root: Path) -> None:
    cfg = SimConfig(preset="r2r_ce", **PRESETS["r2r_ce"])  # type: ignore[arg-type]
    sim = MeshSimulator(cfg)
    root = demo_root / "datasets" / "R2R_VLNCE_synthetic"
    worst_dev, worst_final, n = 0.0, 0.0, 0
    for split in SPLITS:
        episodes = _load(root / split / f"{split}.json.gz")["episodes"]
        gt = _load(root / split / f"{split}_gt.json.gz")
        for e in episodes:
            sim.open_scene(demo_root / "scene_datasets" / e["scene_id"])
            g = gt[str(e["episode_id"])]
            traj = {
                **g,
                "start_position": e["start_position"],
                "start_rotation": e["start_rotation"],
                "goal": e["goals"][0]["position"],
            }
            dev, final = replay_deviation(sim, traj)
            worst_dev, worst_final, n = max(worst_dev, dev), max(worst_final, final), n + 1
    print(
        f"replayed {n} episodes: max location deviation {worst_dev:.2e} m, "
        f"max final distance {worst_final:.3f} m"
    )
    assert n > 0 and worst_dev <= 1e-9 and worst_final < 0.5


def test_rederived_actions_match_gt(demo_root: Path) -> None:
    """The spec's re-derivation procedure in the gt action space gives back the gt actions."""
    from solnav.pipeline.sim.follow import follow_waypoints

    cfg = SimConfig(preset="r2r_ce", **PRESETS["r2r_ce"])  # type: ignore[arg-type]
    sim = MeshSimulator(cfg)
    root = demo_root / "datasets" / "R2R_VLNCE_synthetic" / "val_seen"
    episodes = _load(root / "val_seen.json.gz")["episodes"]
    gt = _load(root / "val_seen_gt.json.gz")
    for e in episodes[:3]:
        sim.open_scene(demo_root / "scene_datasets" / e["scene_id"])
        start = Pose(np.array(e["start_position"]), yaw_from_quaternion(e["start_rotation"]))
        waypoints = e["reference_path"][1:]
        actions, _, done = follow_waypoints(sim, start, waypoints, 0.125)
        assert done and [int(a) for a in actions] == [
            int(a) for a in habitat_to_solnav(gt[str(e["episode_id"])]["actions"])
        ]


def test_demo_is_deterministic(tmp_path: Path) -> None:
    def digest(root: Path) -> dict[str, str]:
        return {
            str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*"))
            if p.is_file()
        }

    a = generate(tmp_path / "a", scenes=2, episodes_per_scene=1, seed=3, fmt="r2r", progress=False)
    b = generate(tmp_path / "b", scenes=2, episodes_per_scene=1, seed=3, fmt="r2r", progress=False)
    assert digest(tmp_path / "a") == digest(tmp_path / "b")
    assert a["episodes"] == b["episodes"]


def test_rxr_format(tmp_path: Path) -> None:
    s = generate(tmp_path, scenes=2, episodes_per_scene=2, seed=1, fmt="rxr", progress=False)
    root = tmp_path / "datasets" / "RxR_VLNCE_synthetic"
    ids = set()
    for split in SPLITS:
        for role in ("guide", "follower"):
            doc = _load(root / split / f"{split}_{role}.json.gz")
            assert set(doc) == {"episodes"}
            for e in doc["episodes"]:
                _check_episode(e, rxr=True)
            gt = _load(root / split / f"{split}_{role}_gt.json.gz")
            _check_gt(gt, doc["episodes"])
            ids |= {e["episode_id"] for e in doc["episodes"]}
    assert len(ids) == sum(s["episodes"].values())  # unique across roles
    assert s["replay_max_location_deviation_m"] == 0.0 and s["replay_max_final_distance_m"] < 0.5
    # 30 degree gt: rotations between forward steps come in 30 degree units, so a 15 degree agent
    # replaying it would be wrong; the mesh backend with the RxR preset reproduces it.
    cfg = SimConfig(preset="rxr_ce", **PRESETS["rxr_ce"])  # type: ignore[arg-type]
    sim = MeshSimulator(cfg)
    doc = _load(root / "train" / "train_guide.json.gz")
    gt = _load(root / "train" / "train_guide_gt.json.gz")
    e = doc["episodes"][0]
    sim.open_scene(tmp_path / "scene_datasets" / e["scene_id"])
    traj = {
        **gt[e["episode_id"]],
        "start_position": e["start_position"],
        "start_rotation": e["start_rotation"],
        "goal": e["goals"][0]["position"],
    }
    assert replay_deviation(sim, traj)[0] == 0.0


def test_palette_covers_every_colour_name() -> None:
    from solnav.pipeline.obs.colors import DEFAULT_COLOR_TABLE

    for name, colours in PALETTE.items():
        for rgb in colours:
            assert DEFAULT_COLOR_TABLE.name(rgb) == name
    assert set(PALETTE) == set(DEFAULT_COLOR_TABLE.names)


def test_cli_demo(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from solnav.cli import app

    runner = CliRunner()
    res = runner.invoke(
        app, ["demo", "--out", str(tmp_path), "--scenes", "1", "--episodes-per-scene", "1", "--json"]
    )
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["episodes"]["train"] >= 1 and summary["episodes"]["val_unseen"] == 0
    assert (tmp_path / "datasets" / "R2R_VLNCE_synthetic" / "train" / "train_gt.json.gz").is_file()
    bad = runner.invoke(app, ["demo", "--out", str(tmp_path), "--scenes", "0"])
    assert bad.exit_code == 2 and "--scenes" in bad.output


def _episodes(root: Path, split: str) -> list[dict]:
    path = root / "datasets" / "R2R_VLNCE_synthetic" / split / f"{split}.json.gz"
    with gzip.open(path, "rt", encoding="utf-8") as f:
        return json.load(f)["episodes"]


def _gt(root: Path, split: str) -> bytes:
    return (root / "datasets" / "R2R_VLNCE_synthetic" / split / f"{split}_gt.json.gz").read_bytes()


def test_larger_validation_splits_leave_the_training_data_alone(tmp_path: Path) -> None:
    base = generate(tmp_path / "a", scenes=4, episodes_per_scene=4, seed=2, fmt="r2r", progress=False)
    more = generate(
        tmp_path / "b", scenes=4, episodes_per_scene=4, seed=2, fmt="r2r", progress=False,
        unseen_scenes=2, val_seen_paths=2,
    )  # fmt: skip
    assert more["episodes"]["train"] == base["episodes"]["train"]
    assert more["episodes"]["val_unseen"] > base["episodes"]["val_unseen"]
    assert more["episodes"]["val_seen"] > base["episodes"]["val_seen"]
    strip = ("instruction_tokens",)  # the R2R vocabulary grows with the new texts
    for split in ("train", "val_seen", "val_unseen"):
        old = _episodes(tmp_path / "a", split)
        new = _episodes(tmp_path / "b", split)[: len(old)]  # the default episodes come first, unchanged
        keep = [{k: v for k, v in e.items() if k != "instruction"} for e in old]
        assert keep == [{k: v for k, v in e.items() if k != "instruction"} for e in new]
        assert [e["instruction"]["instruction_text"] for e in old] == [
            e["instruction"]["instruction_text"] for e in new
        ]
        assert all(strip[0] in e["instruction"] for e in new)
    assert _gt(tmp_path / "a", "train") == _gt(tmp_path / "b", "train")
    a_scenes = {p.name for p in (tmp_path / "a" / "scene_datasets" / "synthetic").iterdir()}
    b_scenes = {p.name for p in (tmp_path / "b" / "scene_datasets" / "synthetic").iterdir()}
    assert a_scenes < b_scenes and len(b_scenes - a_scenes) == 2
    for name in a_scenes - {"mp3d.scene_dataset_config.json"}:
        glb = tmp_path / "a" / "scene_datasets" / "synthetic" / name / f"{name}.glb"
        assert glb.read_bytes() == (tmp_path / "b" / glb.relative_to(tmp_path / "a")).read_bytes()
    extra = {s["scene"]: s["split"] for s in more["scenes"]}
    assert [extra[n] for n in sorted(b_scenes - a_scenes)] == ["val_unseen", "val_unseen"]
    ids = [e["episode_id"] for s in ("train", "val_seen", "val_unseen") for e in _episodes(tmp_path / "b", s)]
    assert len(ids) == len(set(ids))
