"""Pose replay: frames rendered where the gt ``locations`` put habitat's agent, whatever this backend's
navigation does; simulated replay stays available and reports its drift."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from solnav.pipeline.config import load_stage_config
from solnav.pipeline.episodes import read_split
from solnav.pipeline.obs.actions import Action
from solnav.pipeline.sim import make_simulator
from solnav.pipeline.sim.base import Pose
from solnav.pipeline.sim.replay import pose_track, usable_locations
from solnav.stages.convert import ConvertConfig, _color_table, drift, group_trajectories
from solnav.stages.sources.vlnce import _replay

from conftest import DEMO_MANIFEST, demo_overrides

F, L, R, S = Action.MOVE_FORWARD, Action.TURN_LEFT, Action.TURN_RIGHT, Action.STOP


class LineSim:
    """Steps 1 m along -z per forward action (x grows with a left turn's heading), blocked at the
    forward steps listed in ``walls`` (1-based): a navigation that may disagree with the gt."""

    def __init__(self, walls: set[int] = frozenset()) -> None:
        self.config = SimpleNamespace(actions=SimpleNamespace(turn_deg=90.0))
        self.walls, self.forwards, self.pose = walls, 0, Pose(np.zeros(3), 0.0)

    def place(self, pose: Pose) -> None:
        self.pose = Pose(np.asarray(pose.position, dtype=np.float64).copy(), pose.yaw)

    def get_pose(self) -> Pose:
        return self.pose

    def step(self, action: Action) -> bool:
        self.forwards += 1
        if self.forwards in self.walls:
            return True
        d = np.array([-math.sin(self.pose.yaw), 0.0, -math.cos(self.pose.yaw)])
        self.pose = Pose(self.pose.position + d, self.pose.yaw)
        return False


START = Pose(np.zeros(3), 0.0)
# habitat's record: the start, then one point per forward step that moved (turns add none)
LOCATIONS = [[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, -1.0], [-2.0, 0.0, -1.0]]


def test_forward_steps_snap_to_the_locations_and_turns_integrate_the_start_yaw():
    track = pose_track(LineSim({2, 3}), START, [F, L, F, F, S], LOCATIONS)  # the backend blocks twice
    assert [p.position.tolist() for p in track.poses] == [LOCATIONS[0], LOCATIONS[1], LOCATIONS[1]] + [
        LOCATIONS[2],
        LOCATIONS[3],
    ]
    assert [p.yaw for p in track.poses] == [0.0, 0.0, math.pi / 2, math.pi / 2, math.pi / 2]
    assert track.final.position.tolist() == LOCATIONS[3] and track.disagreements == 2


def test_a_step_habitat_was_blocked_on_is_found_by_the_backend_or_by_the_counts():
    actions = [F, F, F, S]  # three forward steps, two moved (habitat recorded two new points)
    locations = [[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 0.0, -2.0]]
    agreeing = pose_track(LineSim({2}), START, actions, locations)  # the backend is blocked where habitat was
    assert [p.position[2] for p in agreeing.poses] == [0.0, -1.0, -1.0, -2.0] and agreeing.disagreements == 0
    freely = pose_track(LineSim(), START, actions, locations)  # it never blocks: the last step stays
    assert freely.final.position.tolist() == locations[-1] and freely.disagreements == 1
    assert usable_locations(START.position, locations, 3) and not usable_locations(
        START.position, locations, 1
    )
    assert not usable_locations(START.position, None, 3)


@pytest.fixture(scope="module")
def demo(demo_root: Path, tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("replay")
    cfg = load_stage_config(DEMO_MANIFEST, "convert", ConvertConfig, demo_overrides(demo_root, out))
    split = read_split("r2r", cfg.episodes, "train", cfg.scenes)
    trajs, _ = group_trajectories(split.episodes, "gt", True)
    traj = max(trajs, key=lambda t: len(t.actions or ()))
    return cfg, traj


def _run(cfg: ConvertConfig, traj, replay: str, walls: int = 0):
    """Replay ``traj``; ``walls`` > 0 blocks every ``walls``-th forward step in this backend (a navmesh
    that disagrees with the one the gt was recorded on)."""
    import dataclasses

    sim = make_simulator(cfg.sim)
    sim.open_scene(traj.scene_path)
    if walls:
        real, count = sim.step, [0]

        def step(action: Action) -> bool:
            count[0] += action == Action.MOVE_FORWARD
            return True if action == Action.MOVE_FORWARD and count[0] % walls == 0 else real(action)

        sim.step = step
    rep = _replay(sim, traj, dataclasses.replace(cfg, replay=replay), _color_table(cfg))
    sim.close()
    replayed = [p for p, _ in rep.poses] + [rep.final_position]
    return rep, drift(replayed, traj.episodes[0].gt_locations)


def test_pose_replay_renders_the_simulated_frames_where_navigation_agrees(demo):
    cfg, traj = demo
    assert cfg.replay == "pose"
    pose, pose_drift = _run(cfg, traj, "pose")
    sim, sim_drift = _run(cfg, traj, "simulate")
    assert pose.mode == "pose" and sim.mode == "simulate" and pose.disagreements == 0
    assert pose_drift["hausdorff_m"] == sim_drift["hausdorff_m"] == 0.0
    for a, b in zip(pose.frames, sim.frames, strict=True):
        for n in a:
            assert np.array_equal(a[n].depth, b[n].depth) and np.array_equal(a[n].semantic, b[n].semantic)


def test_pose_replay_does_not_drift_where_simulation_does(demo):
    cfg, traj = demo
    clean, _ = _run(cfg, traj, "pose")
    sim, sim_drift = _run(cfg, traj, "simulate", walls=6)
    pose, pose_drift = _run(cfg, traj, "pose", walls=6)
    assert sim_drift["final_m"] > 0.5  # blocked steps leave the simulated agent short of the gt path
    assert pose_drift["final_m"] == 0.0 and pose_drift["hausdorff_m"] == 0.0
    assert pose.disagreements > 0
    assert all(
        np.array_equal(a[n].depth, b[n].depth)
        for a, b in zip(pose.frames, clean.frames, strict=True)
        for n in a
    )


@pytest.mark.habitat
@pytest.mark.slow
def test_pose_replay_in_habitat_renders_at_the_gt_locations(demo, tmp_path, monkeypatch):
    pytest.importorskip("habitat_sim", reason="habitat-sim not installed (conda install habitat-sim)")
    import dataclasses

    monkeypatch.setenv("SOLNAV_CACHE", str(tmp_path))
    cfg, traj = demo
    hab = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, backend="habitat"))
    rep, d = _run(hab, traj, "pose", walls=6)  # habitat's own navmesh, blocked every 6th forward step
    gt = np.asarray(traj.episodes[0].gt_locations)
    assert rep.mode == "pose" and d["hausdorff_m"] < 1e-5 and rep.disagreements > 0
    assert np.allclose(rep.final_position, gt[-1], atol=1e-5)
