"""Planning without a simulator: path sharing, the deterministic shard plan, drift, config checks."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest

from solnav.pipeline.episodes import Episode
from solnav.pipeline.errors import PipelineError
from solnav.stages.convert import ConvertConfig, drift, group_trajectories, natural_key, plan_shards


def _ep(
    eid: str, tid: str, scene: str = "a", actions=(3, 3, 0), start=(0.0, 0.0, 0.0), split="train"
) -> Episode:
    return Episode(
        dataset="r2r", split=split, episode_id=eid, trajectory_id=tid, scene=scene,
        scene_path=Path(f"/s/{scene}/{scene}.glb"), start_position=start, start_yaw=0.5,
        goals=((1.0, 0.0, 1.0),), goal_radius=3.0, reference_path=((0.0, 0.0, 0.0), (1.0, 0.0, 1.0)),
        instruction=f"go {eid}", instruction_id=eid, language="en-US", role="", gt_actions=tuple(actions),
        gt_locations=None, source="x", geodesic_distance=None,
    )  # fmt: skip


def test_sharing_episodes_render_once_and_disagreeing_ones_apart() -> None:
    eps = [_ep("1", "7"), _ep("2", "7"), _ep("3", "7", actions=(2, 3, 0)), _ep("4", "8", scene="b")]
    eps.append(_ep("5", "7", start=(0.00001, 0.0, 0.0)))  # below the 0.1 mm rounding: same pose
    trajs, notes = group_trajectories(eps, "gt", share=True)
    keys = {t.key: [e.episode_id for e in t.episodes] for t in trajs}
    assert keys == {"7": ["1", "2", "5"], "7~3": ["3"], "8": ["4"]}
    assert set(notes) == {"3"} and "differ from episode 1" in notes["3"]
    alone, _ = group_trajectories(eps, "gt", share=False)
    assert len(alone) == len(eps)


def test_shard_plan_is_deterministic_and_keeps_scenes_together() -> None:
    eps = [_ep(str(i), str(i), scene=f"s{i % 3}") for i in range(1, 12)]
    shuffled = eps[:]
    random.Random(0).shuffle(shuffled)
    a = plan_shards(group_trajectories(eps, "gt", True)[0], "train", 3)
    b = plan_shards(group_trajectories(shuffled, "gt", True)[0], "train", 3)
    assert [[t.key for t in p] for p in a] == [[t.key for t in p] for p in b]
    assert [len(p) for p in a] == [3, 4, 4]
    flat = [t for p in a for t in p]
    assert [t.scene for t in flat] == sorted(t.scene for t in flat)
    assert len(plan_shards(flat, "train", 50)) == 11 and plan_shards(flat, "val_seen", 3) == []
    assert sorted(["10", "9", "x", "1"], key=natural_key) == ["1", "9", "10", "x"]


def test_drift_final_and_hausdorff() -> None:
    replayed = [np.array([0.0, 0, 0]), np.array([0.0, 0, 0]), np.array([0.25, 0, 0]), np.array([0.5, 0, 0])]
    assert drift(replayed, [(0.0, 0, 0), (0.25, 0, 0), (0.5, 0, 0)]) == {
        "final_m": 0.0, "hausdorff_m": 0.0, "points": 3, "gt_points": 3,
    }  # fmt: skip
    d = drift(replayed, [(0.0, 0, 0), (0.25, 0, 0), (0.5, 0, 0.3)])
    assert d["final_m"] == pytest.approx(0.3) and d["hausdorff_m"] == pytest.approx(0.3)
    assert drift(replayed, None) is None


def test_config_checks_name_the_key(tmp_path: Path) -> None:
    base = {"episodes": tmp_path, "scenes": tmp_path, "out": tmp_path}
    with pytest.raises(PipelineError, match="convert.shards"):
        ConvertConfig(**base, shards=0)
    with pytest.raises(
        PipelineError, match=r"convert.resolutions: the prompt needs grid resolution\(s\) \[2\]"
    ):
        ConvertConfig(**base, resolutions=[6, 4])
    assert ConvertConfig(**base, resolutions=[6, 4], write_prompt=False).resolutions == [6, 4]
    cfg = ConvertConfig(**base, actions="rederive")
    assert cfg.sim.camera.width == 256 and cfg.sim.actions.turn_deg == 15.0  # preset applied


@pytest.mark.parametrize("style", ["paper", "solnav_code", "compact", "lean"])
def test_shared_prompt_template_equals_direct_rendering(style: str) -> None:
    """Convert renders a step's observation text once and fills each instruction into it."""
    from solnav.pipeline.obs.grids import Grid
    from solnav.pipeline.obs.prompt import PromptConfig, frame_steps, prompt_template, render_prompt

    rng = np.random.default_rng(0)
    names = np.array(["wall", "floor", "door"], dtype=object)

    def frame() -> dict:
        return {n: Grid(rng.random((n, n)) * 5, names[rng.integers(0, 3, (n, n))],
                        names[rng.integers(0, 3, (n, n))]) for n in (6, 4, 2)}  # fmt: skip

    frames = [frame() for _ in range(5)]
    cfg = PromptConfig(style=style)
    for t in range(5):
        seq = [frames[s] for s in frame_steps(t, cfg)]
        tpl = prompt_template(seq, cfg)
        for text in ("Go to the kitchen.", "  odd   spacing \\n and $pecial {chars}", "\x00instruction\x00"):
            assert tpl.fill(text) == render_prompt(seq, text, cfg)
