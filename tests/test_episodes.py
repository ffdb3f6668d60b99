"""R2R-CE / RxR-CE readers: ids as strings, SOL-Nav actions, filters, and every kind of bad input."""

from __future__ import annotations

import gzip
import json
import math
from pathlib import Path

import pytest

from solnav.pipeline.episodes import read_split
from solnav.pipeline.errors import PipelineError


def _episode(eid, tid=None, scene="mp3d/sA/sA.glb", **kw):
    ep = {
        "episode_id": eid,
        "trajectory_id": tid if tid is not None else eid,
        "scene_id": scene,
        "start_position": [1.0, 0.1, -2.0],
        "start_rotation": [0, math.sin(math.pi / 4), 0, math.cos(math.pi / 4)],
        "info": {"geodesic_distance": 3.0},
        "goals": [{"position": [2.0, 0.1, -4.0], "radius": 3.0}],
        "instruction": {"instruction_text": f"walk to room {eid}", "instruction_tokens": [1, 2]},
        "reference_path": [[1.0, 0.1, -2.0], [2.0, 0.1, -4.0]],
    }
    ep.update(kw)
    return ep


def _gt(actions=(1, 1, 2, 3, 0)):
    return {"actions": list(actions), "forward_steps": 2, "locations": [[1.0, 0.1, -2.0], [1.0, 0.1, -2.25]]}


def _write(path: Path, doc) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with gzip.open(path, "wt", encoding="utf-8") as fh:
        json.dump(doc, fh)


@pytest.fixture()
def scenes(tmp_path: Path) -> Path:
    root = tmp_path / "scene_datasets"
    (root / "mp3d" / "sA").mkdir(parents=True)
    (root / "mp3d" / "sA" / "sA.glb").write_bytes(b"glTF")
    return root


def _r2r(tmp_path: Path, episodes, gt) -> Path:
    root = tmp_path / "R2R"
    _write(root / "train" / "train.json.gz", {"episodes": episodes, "instruction_vocab": {}})
    _write(root / "train" / "train_gt.json.gz", gt)
    return root


def test_r2r_ids_as_strings_actions_in_solnav_ids(tmp_path: Path, scenes: Path) -> None:
    eps = [_episode(1, 7), _episode(2, 7, scene="data/scene_datasets/mp3d/sA/sA.glb")]
    root = _r2r(tmp_path, eps, {"1": _gt(), "2": _gt((1, 0))})
    got = read_split("r2r", root, "train", scenes)
    assert not got.skipped
    a, b = got.episodes
    assert (a.episode_id, a.trajectory_id, a.scene) == ("1", "7", "sA")
    # Habitat 1 FORWARD, 2 LEFT, 3 RIGHT, 0 STOP -> SOL-Nav 3, 1, 2, 0
    assert a.gt_actions == (3, 3, 1, 2, 0)
    assert b.gt_actions == (3, 0)
    assert b.scene_path == scenes / "mp3d" / "sA" / "sA.glb"  # leading data/scene_datasets/ stripped
    assert a.start_yaw == pytest.approx(math.pi / 2)
    assert a.gt_locations[1] == (1.0, 0.1, -2.25)
    assert a.goals == ((2.0, 0.1, -4.0),) and a.goal_radius == 3.0
    assert a.language == "en-US" and a.instruction == "walk to room 1"


def test_rxr_roles_languages_and_string_ids(tmp_path: Path, scenes: Path) -> None:
    root = tmp_path / "RxR"
    guide = [
        _episode(
            "g1", None, instruction={"instruction_text": "go", "language": "en-IN", "instruction_id": "100"}
        ),
        _episode(
            "g2", None, instruction={"instruction_text": "जाओ", "language": "hi-IN", "instruction_id": "101"}
        ),
    ]
    for e in guide:
        del e["trajectory_id"]
    follower = [_episode("f1", "t9", instruction={"instruction_text": "go", "language": "en-US"})]
    _write(root / "val_seen" / "val_seen_guide.json.gz", {"episodes": guide})
    _write(root / "val_seen" / "val_seen_guide_gt.json.gz", {"g1": _gt(), "g2": _gt()})
    _write(root / "val_seen" / "val_seen_follower.json.gz", {"episodes": follower})
    _write(root / "val_seen" / "val_seen_follower_gt.json.gz", {"f1": _gt()})

    got = read_split("rxr", root, "val_seen", scenes, roles=["guide"], languages=["en-IN", "en-US"])
    assert [e.episode_id for e in got.episodes] == ["g1"]
    assert got.episodes[0].trajectory_id == "g1"  # absent trajectory_id: keyed by episode
    assert got.episodes[0].instruction_id == "100" and got.episodes[0].role == "guide"
    assert [(s.episode_id, s.reason) for s in got.skipped] == [("g2", "language_filtered")]

    both = read_split("rxr", root, "val_seen", scenes, roles=["guide", "follower"])
    assert sorted(e.episode_id for e in both.episodes) == ["f1", "g1", "g2"]
    assert {e.role for e in both.episodes} == {"guide", "follower"}
    assert len(both.files) == 4


def test_rxr_timed_instruction_is_kept(tmp_path: Path, scenes: Path) -> None:
    """RxR's word timings come through as (word, start, end); a missing or non-finite time is None; a
    malformed list skips the episode naming the field."""
    root = tmp_path / "RxR"
    timed = [
        {"word": "go", "start_time": 0.5, "end_time": 0.9},
        {"word": "left", "start_time": float("nan"), "end_time": 1.4},
        {"word": "now"},
    ]
    good = {"instruction_text": "go left now", "language": "en-US", "timed_instruction": timed}
    bad = {"instruction_text": "go", "language": "en-US", "timed_instruction": [{"start_time": 1.0}]}
    plain = {"instruction_text": "go", "language": "en-US"}
    eps = [_episode("a", instruction=good), _episode("b", instruction=bad), _episode("c", instruction=plain)]
    _write(root / "train" / "train_guide.json.gz", {"episodes": eps})
    _write(root / "train" / "train_guide_gt.json.gz", {"a": _gt(), "b": _gt(), "c": _gt()})
    got = read_split("rxr", root, "train", scenes)
    by_id = {e.episode_id: e for e in got.episodes}
    assert by_id["a"].timed_instruction == (("go", 0.5, 0.9), ("left", None, 1.4), ("now", None, None))
    assert by_id["c"].timed_instruction is None
    assert [(s.episode_id, s.reason) for s in got.skipped] == [("b", "bad_field")]
    assert "instruction.timed_instruction[0]" in got.skipped[0].detail


def test_truncated_gzip_is_a_clear_error(tmp_path: Path, scenes: Path) -> None:
    root = _r2r(tmp_path, [_episode(1)], {"1": _gt()})
    f = root / "train" / "train.json.gz"
    f.write_bytes(f.read_bytes()[:-20])
    with pytest.raises(PipelineError, match=r"train\.json\.gz: corrupt or truncated gzip"):
        read_split("r2r", root, "train", scenes)


def test_malformed_json_names_file_and_line(tmp_path: Path, scenes: Path) -> None:
    root = _r2r(tmp_path, [_episode(1)], {"1": _gt()})
    with gzip.open(root / "train" / "train_gt.json.gz", "wt") as fh:
        fh.write('{"1": {"actions": [1, 0],\n "locations": [}')
    with pytest.raises(PipelineError, match=r"train_gt\.json\.gz: malformed JSON at line 2"):
        read_split("r2r", root, "train", scenes)


def test_wrong_top_level_and_duplicates_and_missing_gt_file(tmp_path: Path, scenes: Path) -> None:
    root = _r2r(tmp_path, [_episode(1)], {"1": _gt()})
    _write(root / "train" / "train.json.gz", [1, 2])
    with pytest.raises(PipelineError, match="'episodes' list"):
        read_split("r2r", root, "train", scenes)
    _write(root / "train" / "train.json.gz", {"episodes": [_episode(1), _episode(1)]})
    with pytest.raises(PipelineError, match="episode 1: duplicate episode id"):
        read_split("r2r", root, "train", scenes)
    _write(root / "train" / "train.json.gz", {"episodes": [_episode(1)]})
    (root / "train" / "train_gt.json.gz").unlink()
    with pytest.raises(PipelineError, match="gt file not found"):
        read_split("r2r", root, "train", scenes)
    assert len(read_split("r2r", root, "train", scenes, need_actions=False, require_gt=False).episodes) == 1


@pytest.mark.parametrize(
    ("episode", "gt", "reason", "field"),
    [
        (_episode(5), {}, "missing_gt", None),
        (_episode(5, scene="mp3d/nope/nope.glb"), {"5": _gt()}, "unknown_scene", "scene_id"),
        (_episode(5), {"5": _gt((1, 4, 0))}, "action_out_of_range", "actions"),
        (
            _episode(5, instruction={"instruction_text": "   "}),
            {"5": _gt()},
            "empty_instruction",
            "instruction",
        ),
        (_episode(5, start_position=None), {"5": _gt()}, "missing_field", "start_position"),
        (_episode(5, start_rotation=[0, 1]), {"5": _gt()}, "bad_field", "start_rotation"),
        (_episode(5, reference_path=[[1, 2]]), {"5": _gt()}, "bad_field", "reference_path[0]"),
    ],
)
def test_per_episode_problems_skip_with_reason(tmp_path, scenes, episode, gt, reason, field) -> None:
    root = _r2r(tmp_path, [_episode(1), episode], {"1": _gt(), **gt})
    got = read_split("r2r", root, "train", scenes)
    assert [e.episode_id for e in got.episodes] == ["1"]
    (skip,) = got.skipped
    assert (skip.split, skip.episode_id, skip.reason) == ("train", "5", reason)
    assert skip.detail.startswith("train.json.gz: episode 5")
    if field:
        assert f"field '{field}" in skip.detail


def test_rederive_mode_does_not_need_valid_gt_actions(tmp_path: Path, scenes: Path) -> None:
    # RxR v1 gt may carry look up/down ids (4/5); re-derivation ignores gt actions, keeps locations.
    root = _r2r(tmp_path, [_episode(1)], {"1": _gt((1, 4, 5, 0))})
    got = read_split("r2r", root, "train", scenes, need_actions=False)
    assert got.episodes[0].gt_actions is None and got.episodes[0].gt_locations is not None


def test_instructions_pass_verbatim_and_info_geodesic_is_read(tmp_path: Path, scenes: Path) -> None:
    text = "Walk past the sofa and stop at the door. "
    eps = [
        _episode(1, instruction={"instruction_text": text}),
        _episode(2, instruction={"instruction_text": " \n "}),
        _episode(3, info={}),
    ]
    root = _r2r(tmp_path, eps, {str(i): _gt() for i in (1, 2, 3)})
    got = read_split("r2r", root, "train", scenes)
    assert got.episodes[0].instruction == text  # R2R-CE keeps trailing spaces, so do the prompts
    assert got.episodes[0].geodesic_distance == 3.0 and got.episodes[1].geodesic_distance is None
    assert [(s.episode_id, s.reason) for s in got.skipped] == [("2", "empty_instruction")]
