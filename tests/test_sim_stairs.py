"""Multi-floor navigation in the mesh backend: stairs connect floors (hand-built staircases and ramps,
and the demo's two-storey house), replay and closed-loop eval over them."""

from __future__ import annotations

import dataclasses
import gzip
import json
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh

from solnav.pipeline.demo.generate import generate
from solnav.pipeline.demo.houses import STOREY, House, Obj, Part
from solnav.pipeline.demo.scene_files import write_scene
from solnav.pipeline.obs.actions import Action
from solnav.pipeline.sim.base import AgentConfig, CameraConfig, Pose, SimConfig
from solnav.pipeline.sim.mesh import MeshSimulator
from solnav.pipeline.sim.scene_io import (
    HouseCategory,
    HouseObject,
    world_to_mp3d,
    write_glb,
    write_house,
    write_semantic_ply,
)

from conftest import DEMO_MANIFEST, demo_overrides

TREAD = 0.25
FOOT = 2.0
"""x of the first riser; the stairs rise toward +x over z in [0, 1.2]."""


def _obj(i: int, cat: str, lo, hi) -> Obj:
    o = Obj(i, cat, 0, cat)
    o.parts.append(Part(np.array(lo, float), np.array(hi, float), (128, 128, 128)))
    return o


def stair_scene(tmp: Path, rise: float) -> tuple[Path, float]:
    """A floor (8 x 3 m), solid steps of ``rise`` up to a slab at 2.8 m over x >= the top riser and over
    z >= 1.32 (a railing along the stairwell); returns the glb and the top riser's x."""
    risers = round(STOREY / rise)
    top = FOOT + (risers - 1) * TREAD
    steps = Obj(1, "stairs", 0, "stairs")
    for k in range(1, risers):
        x = FOOT + (k - 1) * TREAD
        steps.parts.append(Part(np.array([x, 0.0, 0.0]), np.array([x + TREAD, k * rise, 1.2]), (90, 90, 90)))
    objs = [
        _obj(0, "floor", (0, -0.05, 0), (8, 0, 3)),
        steps,
        _obj(2, "floor", (top, STOREY - 0.05, 0), (8, STOREY, 3)),
        _obj(3, "floor", (0, STOREY - 0.05, 1.32), (top, STOREY, 3)),
        _obj(4, "railing", (FOOT, STOREY, 1.26), (top, STOREY + 1.0, 1.32)),
    ]
    name = f"stairs{int(rise * 100)}"
    write_scene(House(name, [], [], objs), tmp / name)
    return tmp / name / f"{name}.glb", top


def ramp_scene(tmp: Path, slope_deg: float) -> Path:
    """A floor, a 1.2 m wide ramp at ``slope_deg`` up to a 1.2 m high platform (z in [0, 1.2])."""
    rise = 1.2
    run = rise / math.tan(math.radians(slope_deg))
    x0, x1 = FOOT, FOOT + run
    floor = trimesh.creation.box((12.0, 0.05, 3.0))
    floor.apply_translation((6.0, -0.025, 1.5))
    top = trimesh.creation.box((3.0, rise, 1.2))
    top.apply_translation((x1 + 1.5, rise / 2, 0.6))
    ramp = trimesh.Trimesh(
        [[x0, 0.0, 0.0], [x1, rise, 0.0], [x1, rise, 1.2], [x0, 0.0, 1.2], [x1, 0.0, 0.0], [x1, 0.0, 1.2]],
        [[0, 2, 1], [0, 3, 2], [0, 1, 4], [3, 5, 2], [1, 2, 5], [1, 5, 4]],
        process=False,
    )
    mesh = trimesh.util.concatenate([floor, top, ramp])
    ids = np.r_[np.zeros(len(floor.faces), int), np.ones(len(top.faces) + len(ramp.faces), int)]
    d = tmp / f"ramp{int(slope_deg)}"
    d.mkdir()
    v = world_to_mp3d(mesh.vertices)
    name = d.name
    write_glb(d / f"{name}.glb", v, mesh.faces, np.full((len(v), 3), 200, np.uint8))
    write_semantic_ply(d / f"{name}_semantic.ply", v, mesh.faces, ids)
    cats = [HouseCategory(0, 1, "floor", 2, "floor"), HouseCategory(1, 2, "stairs", 16, "stairs")]
    objs = [HouseObject(0, 0, 0, (0, 0, 0)), HouseObject(1, 0, 1, (0, 0, 0))]
    write_house(d / f"{name}.house", name, cats, [], objs, (np.full(3, -1.0), np.full(3, 12.0)))
    return d / f"{name}.glb"


def _sim(glb: Path) -> MeshSimulator:
    cfg = SimConfig(camera=CameraConfig(32, 32, 90.0, 1.25, 0.0, 10.0), agent=AgentConfig(1.5, 0.1, True))
    sim = MeshSimulator(cfg)
    sim.open_scene(glb)
    return sim


def _walk(sim: MeshSimulator, n: int) -> list[tuple[np.ndarray, bool]]:
    out = []
    for _ in range(n):
        collided = sim.step(Action.MOVE_FORWARD)
        out.append((sim.get_pose().position, collided))
    return out


def test_stairs_connect_the_floors_and_the_geodesic_is_the_ramp_length(tmp_path: Path) -> None:
    glb, top = stair_scene(tmp_path, 0.175)
    sim = _sim(glb)
    a, b = np.array([0.5, 0.0, 0.6]), np.array([7.0, STOREY, 0.6])
    geo = sim.geodesic_distance(a, b)
    # Straight along z = 0.6: floor to the foot, the ramp through the risers' midpoints (half a tread
    # before the first to half a tread after the last), then the landing.
    ramp = math.hypot(top - FOOT + TREAD, STOREY)
    expected = (FOOT - TREAD / 2 - a[0]) + ramp + (b[0] - top - TREAD / 2)
    assert geo == pytest.approx(expected, rel=0.02)
    assert geo > np.linalg.norm(b - a)
    assert sim.geodesic_distance(b, a) == pytest.approx(geo, rel=1e-6)
    mid = np.array([FOOT + 7.5 * TREAD, 8 * 0.175, 0.6])  # on the 8th tread
    assert sim.is_navigable(mid)
    assert not sim.is_navigable(mid + np.array([0.0, 1.0, 0.0]))  # in the air above it
    # A position on the upper floor's own level: same-floor geodesics stay the visibility graph's.
    c = np.array([7.0, STOREY, 2.5])
    assert sim.geodesic_distance(b, c) == pytest.approx(1.9, abs=1e-6)


def test_forward_steps_climb_and_descend_the_stairs(tmp_path: Path) -> None:
    glb, top = stair_scene(tmp_path, 0.175)
    sim = _sim(glb)
    sim.set_pose(Pose(np.array([0.5, 0.0, 0.6]), -math.pi / 2))  # facing +x, up the stairs
    up = _walk(sim, 24)
    assert not any(c for _, c in up)
    ys = np.array([p[1] for p, _ in up])
    assert np.all(np.diff(ys) >= -1e-9) and ys[-1] == pytest.approx(STOREY)

    def tread(x: float) -> float:
        return 0.0 if x < FOOT else (STOREY if x >= top else (math.floor((x - FOOT) / TREAD) + 1) * 0.175)

    for p, _ in up:  # y is the height of the tread under the agent (either one, on a riser's line)
        assert min(abs(p[1] - tread(p[0] + dx)) for dx in (-0.01, 0.01)) < 1e-5
    assert len(sim.scene.levels) == 2  # the floors got levels; the treads between them did not
    for _ in range(12):
        sim.step(Action.TURN_LEFT)
    down = _walk(sim, 24)
    assert not any(c for _, c in down)
    assert down[-1][0][1] == 0.0 and down[-1][0][0] < FOOT


def test_a_riser_higher_than_the_max_climb_blocks(tmp_path: Path) -> None:
    glb, _ = stair_scene(tmp_path, 0.3)
    sim = _sim(glb)
    sim.set_pose(Pose(np.array([0.5, 0.0, 0.6]), -math.pi / 2))
    path = _walk(sim, 12)
    assert path[-1][1] and all(p[1] == 0.0 for p, _ in path)
    assert path[-1][0][0] < FOOT  # stopped at the first riser
    assert math.isinf(sim.geodesic_distance(np.array([0.5, 0.0, 0.6]), np.array([7.0, STOREY, 0.6])))


@pytest.mark.parametrize(("slope", "walkable"), [(30.0, True), (55.0, False)])
def test_only_slopes_up_to_45_degrees_are_walkable(tmp_path: Path, slope: float, walkable: bool) -> None:
    sim = _sim(ramp_scene(tmp_path, slope))
    run = 1.2 / math.tan(math.radians(slope))
    mid = np.array([FOOT + run / 2, 0.6, 0.6])
    assert sim.is_navigable(mid) is walkable
    sim.set_pose(Pose(np.array([0.5, 0.0, 0.6]), -math.pi / 2))
    end = _walk(sim, 20)[-1][0]
    geo = sim.geodesic_distance(np.array([0.5, 0.0, 0.6]), np.array([FOOT + run + 1.5, 1.2, 0.6]))
    if walkable:
        assert end[1] == pytest.approx(1.2, abs=0.05)
        assert geo == pytest.approx(FOOT - 0.5 + math.hypot(run, 1.2) + 1.5, rel=0.03)
    else:
        assert end[1] == 0.0 and end[0] < FOOT and math.isinf(geo)


def _quad(x0: float, x1: float, z0: float, z1: float, y0: float, y1: float) -> list[list[list[float]]]:
    """Two navmesh detail triangles over [x0, x1] x [z0, z1], rising linearly from y0 to y1 along x."""
    a, b, c, d = [x0, y0, z0], [x1, y1, z0], [x1, y1, z1], [x0, y0, z1]
    return [[a, b, c], [a, c, d]]


def test_navmesh_stair_polygons_connect_the_floors(tmp_path: Path) -> None:
    """Recast bakes stairs into ramp polygons joined to both floors; a scene with a ``.navmesh`` takes
    its levels and its surface from those polygons (here a hand-made navmesh baked for radius 0.1)."""
    from solnav.pipeline.sim.navmesh import NavMesh, navmesh_surface

    tris = (
        _quad(0, 2, 0, 3, 0, 0) + _quad(2, 8, 1.4, 3, 0, 0)  # ground floor, beside and before the stairs
        + _quad(2, 6, 0.1, 1.1, 0, STOREY)  # the stairs' ramp
        + _quad(6, 8, 0, 3, STOREY, STOREY) + _quad(0, 6, 1.4, 3, STOREY, STOREY)  # the floor above
    )  # fmt: skip
    settings = {"agent_radius": 0.1, "agent_height": 1.5, "agent_max_climb": 0.2}
    owner = np.zeros(len(tris), int)
    mesh = NavMesh(tmp_path / "x.navmesh", np.zeros((0, 3)), [], np.array(tris, float), owner, settings)
    surface = navmesh_surface(mesh, 0.05)
    assert surface.links_floors and surface.floor_heights.tolist() == [0.0, STOREY]
    glb, _ = stair_scene(tmp_path, 0.175)  # renders; navigation comes from the navmesh
    sim = _sim(glb)
    sim.scene.navmesh, sim.scene.levels = mesh, []
    a, b = np.array([0.5, 0.0, 0.6]), np.array([7.5, STOREY, 0.6])
    expected = (2.0 - 0.5) + math.hypot(4.0, STOREY) + (7.5 - 6.0)
    assert sim.geodesic_distance(a, b) == pytest.approx(expected, rel=0.02)
    assert sim.geodesic_distance(a, np.array([7.5, 0.0, 2.0])) == pytest.approx(
        math.hypot(7.0, 1.4), rel=0.02
    )
    sim.set_pose(Pose(a, -math.pi / 2))
    path = _walk(sim, 30)
    assert not any(c for _, c in path[:-1]) and path[-1][0][1] == pytest.approx(STOREY)
    on_ramp = [p for p, _ in path if 2.1 < p[0] < 5.9]
    assert on_ramp and all(p[1] == pytest.approx((p[0] - 2.0) / 4.0 * STOREY, abs=0.02) for p in on_ramp)


# ------------------------------------------------------------------------------- the two-storey demo


@pytest.fixture(scope="module")
def two_storey(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("two_storey")
    summary = generate(root, scenes=1, episodes_per_scene=2, seed=0, fmt="r2r", progress=False, two_storey=1)
    assert summary["scenes"][0]["storeys"] == 2 and summary["replay_max_location_deviation_m"] == 0.0
    return root


def _episodes(root: Path) -> tuple[list[dict], dict]:
    d = root / "datasets" / "R2R_VLNCE_synthetic"
    eps, gt = [], {}
    for split in ("train", "val_seen"):
        eps += json.loads(gzip.decompress((d / split / f"{split}.json.gz").read_bytes()))["episodes"]
        gt.update(json.loads(gzip.decompress((d / split / f"{split}_gt.json.gz").read_bytes())))
    return eps, gt


def test_two_storey_episodes_go_between_floors(two_storey: Path) -> None:
    eps, gt = _episodes(two_storey)
    assert eps
    glb = next((two_storey / "scene_datasets" / "synthetic").glob("*/*.glb"))
    lines = glb.with_suffix(".house").read_text().splitlines()
    assert [x.split()[:2] for x in lines if x.startswith("L ")] == [
        ["L", "0"],
        ["L", "1"],
    ]  # habitat needs both
    sim = _sim(glb)
    for e in eps:
        start, goal = np.array(e["start_position"]), np.array(e["goals"][0]["position"])
        assert {round(start[1], 6), round(goal[1], 6)} == {0.0, STOREY}
        ref = np.array(e["reference_path"])
        assert np.allclose(ref[0], start) and np.allclose(ref[-1], goal)
        assert all(sim.is_navigable(p) for p in ref)
        locs = np.array(gt[str(e["episode_id"])]["locations"])
        assert len(np.unique(np.round(locs[:, 1], 3))) > 10  # y followed the treads
        geo = e["info"]["geodesic_distance"]
        assert np.linalg.norm(goal - start) < geo <= np.sum(np.linalg.norm(np.diff(ref, axis=0), axis=1))
        assert sim.geodesic_distance(start, goal) == pytest.approx(geo)
        assert "stairs" in e["instruction"]["instruction_text"]


@pytest.fixture(scope="module")
def stair_trajectory(two_storey: Path, tmp_path_factory: pytest.TempPathFactory):
    from solnav.pipeline.config import load_stage_config
    from solnav.pipeline.episodes import read_split
    from solnav.stages.convert import ConvertConfig, group_trajectories

    out = tmp_path_factory.mktemp("two_storey_convert")
    cfg = load_stage_config(DEMO_MANIFEST, "convert", ConvertConfig, demo_overrides(two_storey, out))
    split = read_split("r2r", cfg.episodes, "train", cfg.scenes)
    trajs, _ = group_trajectories(split.episodes, "gt", True)
    return cfg, trajs[0]


@pytest.mark.parametrize("replay", ["pose", "simulate"])
def test_convert_replays_a_two_storey_trajectory(stair_trajectory, replay: str) -> None:
    from solnav.stages.convert import _color_table, drift
    from solnav.stages.sources.vlnce import _replay

    cfg, traj = stair_trajectory
    sim = MeshSimulator(cfg.sim)
    sim.open_scene(traj.scene_path)
    rep = _replay(sim, traj, dataclasses.replace(cfg, replay=replay), _color_table(cfg))
    assert rep.mode == replay and len(rep.frames) == len(traj.actions)
    d = drift([p for p, _ in rep.poses] + [rep.final_position], traj.episodes[0].gt_locations)
    assert d["hausdorff_m"] < 1e-6 and d["final_m"] < 1e-6
    ys = [p[1] for p, _ in rep.poses]
    assert min(ys) == pytest.approx(0.0, abs=1e-6) and max(ys) == pytest.approx(STOREY, abs=1e-6)


def test_rederived_actions_reach_the_goal_on_the_other_floor(stair_trajectory) -> None:
    from solnav.stages.convert import _color_table
    from solnav.stages.sources.vlnce import _replay

    cfg, traj = stair_trajectory
    cfg = dataclasses.replace(cfg, actions="rederive", replay="simulate")
    sim = MeshSimulator(cfg.sim)
    sim.open_scene(traj.scene_path)
    rep = _replay(sim, traj, cfg, _color_table(cfg))
    goal = np.asarray(traj.episodes[0].goals[0])
    assert rep.actions[-1] == Action.STOP
    assert np.linalg.norm(rep.final_position - goal) < 0.25
    assert rep.final_position[1] == pytest.approx(goal[1], abs=1e-6)


def test_oracle_eval_succeeds_across_floors(stair_trajectory) -> None:
    from solnav.eval.agents import OracleAgent
    from solnav.eval.loop import goal_distances, run_episode
    from solnav.eval.metrics import episode_metrics
    from solnav.pipeline.obs.prompt import PromptConfig

    cfg, traj = stair_trajectory
    ep = traj.episodes[0]
    sim = MeshSimulator(cfg.sim)
    sim.open_scene(ep.scene_path)
    trace = run_episode(sim, ep, OracleAgent(), PromptConfig())
    goal = ep.goals[0]
    dist = goal_distances(sim, trace.positions, goal)
    m = episode_metrics(trace.positions, dist, trace.stop_called, ep.gt_locations)
    straight = float(np.linalg.norm(np.asarray(goal) - np.asarray(ep.start_position)))
    assert m["success"] == 1.0 and m["ne"] < 0.5 and m["ndtw"] > 0.99
    assert straight < m["d0"] == pytest.approx(ep.geodesic_distance)
    assert m["spl"] > 0.85


@pytest.mark.habitat
@pytest.mark.slow
def test_cross_floor_geodesics_agree_with_habitat(
    two_storey: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """habitat-sim bakes a navmesh for the two-storey house whose stair polygons join the floors; its
    geodesics between floors match the mesh backend's, with the mesh's own surface and with that navmesh."""
    pytest.importorskip("habitat_sim", reason="habitat-sim not installed (scripts/install.sh, or conda)")
    import shutil

    from solnav.pipeline.sim import make_simulator
    from solnav.pipeline.sim.base import resolve_sim

    monkeypatch.setenv("SOLNAV_CACHE", str(tmp_path / "cache"))
    root = tmp_path / "demo"
    shutil.copytree(two_storey, root)
    glb = next((root / "scene_datasets" / "synthetic").glob("*/*.glb"))
    cfg = resolve_sim(SimConfig(preset="r2r_ce"))
    hab = make_simulator(dataclasses.replace(cfg, backend="habitat"))
    hab.open_scene(glb)
    pairs = [(np.array(e["start_position"]), np.array(e["goals"][0]["position"])) for e in _episodes(root)[0]]
    theirs = [hab.geodesic_distance(a, b) for a, b in pairs]
    own = make_simulator(cfg)
    own.open_scene(glb)
    ours = [own.geodesic_distance(a, b) for a, b in pairs]
    shutil.copy(hab.navmesh_path, glb.with_suffix(".navmesh"))
    hab.close()
    with_navmesh = make_simulator(cfg)
    with_navmesh.open_scene(glb)
    assert with_navmesh.scene.navmesh is not None
    baked = [with_navmesh.geodesic_distance(a, b) for a, b in pairs]
    assert all(math.isfinite(t) for t in theirs)
    np.testing.assert_allclose(ours, theirs, rtol=0.03)
    np.testing.assert_allclose(baked, theirs, rtol=0.03)
