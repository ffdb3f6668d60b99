"""Analytic tests of the mesh backend on hand-built MP3D-format scenes (written z-up, read back y-up)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from solnav.pipeline.demo.houses import House, Obj, Part
from solnav.pipeline.demo.scene_files import write_scene
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.actions import Action
from solnav.pipeline.obs.semantics import MPCAT40_INDEX
from solnav.pipeline.sim import make_simulator
from solnav.pipeline.sim.base import AgentConfig, CameraConfig, Pose, SimConfig
from solnav.pipeline.sim.follow import follow_waypoints
from solnav.pipeline.sim.mesh import MeshSimulator
from solnav.pipeline.sim.navmap import NavMap
from solnav.pipeline.sim.scene_io import world_to_mp3d

SOFA_RGB = (200, 30, 30)


def _obj(i: int, cat: str, lo, hi, rgb=(128, 128, 128)) -> Obj:
    o = Obj(i, cat, 0, cat)
    o.parts.append(Part(np.array(lo, float), np.array(hi, float), rgb))
    return o


def box_scene(tmp: Path) -> Path:
    """A 10 x 10 m floor, a wall whose front face is the plane z = -3, a red sofa box with its front
    face at z = -1.5, and a cabinet box on the -x side with its front face at x = -2."""
    objs = [
        _obj(0, "floor", (-5, -0.05, -5), (5, 0.0, 5), (120, 70, 40)),
        _obj(1, "wall", (-5, 0.0, -3.05), (5, 3.0, -3.0), (245, 245, 240)),
        _obj(2, "sofa", (-0.5, 0.5, -2.0), (0.5, 2.0, -1.5), SOFA_RGB),
        _obj(3, "cabinet", (-2.5, 0.0, -0.5), (-2.0, 2.0, 0.5), (40, 80, 200)),
    ]
    house = House("boxes", [], [], objs)
    write_scene(house, tmp / "boxes")
    return tmp / "boxes" / "boxes.glb"


def _sim(glb: Path, w: int = 64, h: int = 64, hfov: float = 90.0, sliding: bool = True) -> MeshSimulator:
    cfg = SimConfig(
        camera=CameraConfig(w, h, hfov, 1.25, 0.0, 10.0), agent=AgentConfig(1.5, 0.1, sliding), render="full"
    )
    sim = make_simulator(cfg)
    assert isinstance(sim, MeshSimulator)
    sim.open_scene(glb)
    return sim


def _ray_y(h: int, w: int, hfov: float) -> np.ndarray:
    f = w / (2 * math.tan(math.radians(hfov) / 2))
    return -(np.arange(h) + 0.5 - h / 2) / f


def test_plane_depth_is_z_depth(tmp_path: Path) -> None:
    sim = _sim(box_scene(tmp_path))
    sim.set_pose(Pose(np.array([3.0, 0.0, 0.0]), 0.0))  # sofa out of view (x in [-0.5, 0.5] is left)
    obs = sim.render()
    wall = obs.semantic == MPCAT40_INDEX["wall"]
    floor = obs.semantic == MPCAT40_INDEX["floor"]
    assert wall.sum() > 500 and floor.sum() > 200
    np.testing.assert_allclose(obs.depth[wall], 3.0, atol=1e-4)
    # Floor pixels: the ray (x, y, -1) from 1.25 m reaches y = 0 at z-depth 1.25 / -y.
    y = _ray_y(64, 64, 90.0)[:, None].repeat(64, axis=1)
    np.testing.assert_allclose(obs.depth[floor], 1.25 / -y[floor], atol=1e-4)


def test_box_depth_at_two_poses(tmp_path: Path) -> None:
    sim = _sim(box_scene(tmp_path))
    sim.set_pose(Pose(np.array([0.0, 0.0, 0.0]), 0.0))
    obs = sim.render()
    sofa = obs.semantic == MPCAT40_INDEX["sofa"]
    assert sofa[32, 32] and sofa.sum() > 100
    np.testing.assert_allclose(obs.depth[sofa], 1.5, atol=1e-4)
    # Facing -x (yaw +90 deg: a left turn), the cabinet's face x = -2 is 2 m ahead.
    sim.set_pose(Pose(np.array([0.0, 0.0, 0.0]), math.pi / 2))
    obs = sim.render()
    cab = obs.semantic == MPCAT40_INDEX["cabinet"]
    assert cab[32, 32]
    np.testing.assert_allclose(obs.depth[cab], 2.0, atol=1e-4)


def test_semantic_and_colour_of_known_object(tmp_path: Path) -> None:
    sim = _sim(box_scene(tmp_path))
    sim.set_pose(Pose(np.array([0.0, 0.0, 0.0]), 0.0))
    obs = sim.render()
    assert obs.semantic_table[obs.semantic[32, 32]] == "sofa"
    assert tuple(obs.rgb[32, 32]) == SOFA_RGB
    sofa = obs.semantic == MPCAT40_INDEX["sofa"]
    assert (obs.rgb[sofa] == SOFA_RGB).all()


def test_textured_glb_colour_comes_from_texel(tmp_path: Path) -> None:
    """A textured quad (real MP3D glbs are textured): the colour at a hit is the texel at its UV."""
    d = tmp_path / "tex"
    d.mkdir()
    img = np.zeros((2, 2, 3), np.uint8)
    img[:, 0] = (10, 200, 30)  # left half green
    img[:, 1] = (220, 20, 60)  # right half red
    v_world = np.array([[-2, -1, -2], [2, -1, -2], [2, 4, -2], [-2, 4, -2]], float)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    mesh = trimesh.Trimesh(world_to_mp3d(v_world), [[0, 1, 2], [0, 2, 3]], process=False)
    mat = trimesh.visual.material.PBRMaterial(
        baseColorTexture=Image.fromarray(img), baseColorFactor=[255] * 4
    )
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv, material=mat)
    (d / "tex.glb").write_bytes(trimesh.exchange.gltf.export_glb(trimesh.Scene(mesh)))
    # The semantic mesh and house of a one-object scene.
    house = House("tex", [], [], [_obj(0, "picture", (-2, -1, -2.01), (2, 4, -2.0))])
    write_scene(house, tmp_path / "tex_sem")
    for suffix in ("_semantic.ply", ".house"):
        (d / f"tex{suffix}").write_bytes((tmp_path / "tex_sem" / f"tex{suffix}").read_bytes())
    sim = _sim(d / "tex.glb")
    sim._position = np.zeros(3)  # no floor in this scene: place the camera directly
    obs = sim.render()
    assert tuple(obs.rgb[32, 8]) == (10, 200, 30)
    assert tuple(obs.rgb[32, 56]) == (220, 20, 60)
    np.testing.assert_allclose(obs.depth[32, 32], 2.0, atol=1e-4)


def test_turns_return_to_start_heading(tmp_path: Path) -> None:
    sim = _sim(box_scene(tmp_path))
    start = Pose(np.array([3.0, 0.0, 1.0]), 0.3)
    sim.set_pose(start)
    for _ in range(24):
        assert sim.step(Action.TURN_LEFT) is False
    assert math.isclose(math.remainder(sim.get_pose().yaw - 0.3, 2 * math.pi), 0.0, abs_tol=1e-9)
    np.testing.assert_array_equal(sim.get_pose().position, start.position)
    for _ in range(24):
        sim.step(Action.TURN_RIGHT)
    assert math.isclose(math.remainder(sim.get_pose().yaw - 0.3, 2 * math.pi), 0.0, abs_tol=1e-9)


@pytest.mark.parametrize("sliding", [True, False])
def test_forward_into_wall_does_not_pass_it(tmp_path: Path, sliding: bool) -> None:
    sim = _sim(box_scene(tmp_path), sliding=sliding)
    sim.set_pose(Pose(np.array([3.0, 0.0, -1.0]), 0.0))  # facing the wall z = -3
    collided = [sim.step(Action.MOVE_FORWARD) for _ in range(20)]
    z = sim.get_pose().position[2]
    assert z > -3.0 + 0.1 - 1e-9  # the agent's disc stays in front of the wall face
    assert z < -2.7  # it did walk up to the wall
    assert collided[-1] and not collided[0]
    # Pushing on does not move it further.
    sim.step(Action.MOVE_FORWARD)
    assert sim.get_pose().position[2] == z


def test_pose_off_navigable_area_is_named(tmp_path: Path) -> None:
    sim = _sim(box_scene(tmp_path))
    with pytest.raises(PipelineError, match=r"off the navigable area"):
        sim.set_pose(Pose(np.array([0.0, 0.0, -1.75]), 0.0))  # inside the sofa
    with pytest.raises(PipelineError, match=r"\[3\.0, 0\.0, -3\.02\]"):
        sim.set_pose(Pose(np.array([3.0, 0.0, -3.02]), 0.0))  # inside the wall
    assert not sim.is_navigable(np.array([20.0, 0.0, 0.0]))


def _walled_map(gap: bool = True) -> NavMap:
    """10 x 10 m, a 0.1 m wall at x in [4.95, 5.05] from z = 0 to z = 8 (or closed)."""
    free = np.ones((200, 200), bool)
    free[: 200 if not gap else 160, 99:101] = False
    return NavMap(np.array([0.0, 0.0]), 0.05, 0.0, 1.5, free)


def test_geodesic_distance_matches_analytic_value() -> None:
    grid = _walled_map().eroded(0.0)
    a, b = np.array([2.0, 1.0]), np.array([8.0, 1.0])
    # Around the wall end: to its two corners (4.95, 8) and (5.05, 8), across, and down.
    expected = math.hypot(4.95 - 2.0, 8.0 - 1.0) + 0.1 + math.hypot(8.0 - 5.05, 8.0 - 1.0)
    assert grid.distance_to(a, b) == pytest.approx(expected, abs=1e-3)
    # In plain sight: Euclidean.
    assert grid.distance_to(a, np.array([4.0, 9.0])) == pytest.approx(math.hypot(2.0, 8.0), abs=1e-9)
    # Symmetric, and the path's polyline has the same length.
    assert grid.distance_to(b, a) == pytest.approx(expected, abs=1e-3)
    path = grid.shortest_path(a, b)
    assert sum(np.linalg.norm(q - p) for p, q in zip(path[:-1], path[1:], strict=True)) == pytest.approx(
        expected, abs=1e-3
    )
    closed = _walled_map(gap=False).eroded(0.0)
    assert math.isinf(closed.distance_to(a, b))


def test_geodesic_with_radius_erosion() -> None:
    """With radius r the wall grows by r rounded up to whole cells (chessboard erosion): the corners move
    to (4.95 - e, 8 + e) and (5.05 + e, 8 + e) with e = 0.1 for r = 0.1 (2 cells beyond the wall cells)."""
    grid = _walled_map().eroded(0.1)
    e = 0.1
    a, b = np.array([2.0, 1.0]), np.array([8.0, 1.0])
    expected = 2 * math.hypot(4.95 - e - 2.0, 8.0 + e - 1.0) + 0.1 + 2 * e
    assert grid.distance_to(a, b) == pytest.approx(expected, abs=1e-3)


def test_greedy_follower_reaches_goal_around_obstacle(tmp_path: Path) -> None:
    sim = _sim(box_scene(tmp_path))
    start = Pose(np.array([0.0, 0.0, 1.0]), 0.0)
    goal = np.array([0.0, 0.0, -2.6])  # behind the sofa (its footprint has clearance 0.5 m above floor
    # is 0.5: the sofa box floats at y 0.5..2.0, inside the body slab)
    actions, positions, done = follow_waypoints(sim, start, [goal], goal_radius=0.125)
    assert done and actions[-1] == Action.STOP
    assert np.linalg.norm(positions[-1][[0, 2]] - goal[[0, 2]]) < 0.25
    geo = sim.geodesic_distance(start.position, goal)
    assert geo > 3.6  # not through the sofa (straight line 3.6 m)
    forward = sum(1 for a in actions if a == Action.MOVE_FORWARD) * 0.25
    assert geo - 0.25 <= forward <= geo * 1.15


def test_sparse_samples_are_full_frame_pixels(tmp_path: Path) -> None:
    glb = box_scene(tmp_path)
    cfg = SimConfig(camera=CameraConfig(64, 48, 79.0, 1.25, 0.0, 10.0), render="sparse", sparse_rays=2)
    sim = MeshSimulator(cfg)
    sim.open_scene(glb)
    sim.set_pose(Pose(np.array([0.3, 0.0, 0.5]), 0.2))
    sparse = sim.render()
    full = sim.render_full()
    assert sparse.sparse and sparse.depth.shape == (24, 24)
    from solnav.pipeline.sim.mesh import _stratified

    rows, cols = _stratified(48, 12, 2), _stratified(64, 12, 2)
    # Each 2x2 block lies inside its cell of the 12 x 12 refinement.
    for b in range(12):
        assert all(b * 48 // 12 <= r < (b + 1) * 48 // 12 for r in rows[2 * b : 2 * b + 2])
    np.testing.assert_array_equal(sparse.semantic, full.semantic[np.ix_(rows, cols)])
    np.testing.assert_array_equal(sparse.rgb, full.rgb[np.ix_(rows, cols)])
    np.testing.assert_allclose(sparse.depth, full.depth[np.ix_(rows, cols)], atol=1e-6)


def test_depth_clipped_to_camera_range(tmp_path: Path) -> None:
    glb = box_scene(tmp_path)
    cfg = SimConfig(camera=CameraConfig(32, 32, 90.0, 1.25, 0.5, 2.5), render="full")
    sim = MeshSimulator(cfg)
    sim.open_scene(glb)
    sim.set_pose(Pose(np.array([3.0, 0.0, 0.0]), 0.0))
    obs = sim.render()
    assert obs.depth.max() == pytest.approx(2.5) and obs.depth[obs.depth > 0].min() >= 0.5
    sim.set_pose(Pose(np.array([3.0, 0.0, 0.0]), math.pi))  # facing +z: floor, then nothing
    obs = sim.render()
    assert (obs.depth[obs.semantic == MPCAT40_INDEX["void"]] == 0).all()


def test_distance_field_fallback_for_cluttered_maps() -> None:
    """Past ``max_nodes`` corners the grid uses a 16-neighbour distance field: within 3% of the
    visibility graph's any-angle distance, never shorter than it by more than a cell."""
    free = np.ones((120, 120), bool)
    free[10:110:12, 10:110:12] = False  # 9 x 9 pillars: 324 corners
    free[20:100, 60:62] = False  # and a wall to walk around
    nm = NavMap(np.array([0.0, 0.0]), 0.05, 0.0, 1.5, free)
    exact, approx = nm.eroded(0.0), nm.eroded(0.0)
    approx.max_nodes = 50
    assert exact.uses_graph and not approx.uses_graph
    rng = np.random.default_rng(0)
    for _ in range(5):
        a = rng.uniform([0.2, 0.2], [2.5, 5.8])
        b = rng.uniform([3.5, 0.2], [5.8, 5.8])
        if not (exact.free_at(a) and exact.free_at(b)):
            continue
        d0, d1 = exact.distance_to(a, b), approx.distance_to(a, b)
        assert d0 - 0.05 <= d1 <= d0 * 1.03
        path = approx.shortest_path(a, b)
        assert path is not None and np.allclose(path[-1], b)
        assert approx.los(np.array(path[:-1]), np.array(path[1:])).all()
        aim = approx.next_waypoint(a, b, 0.25)
        assert aim is not None and approx.los(a, aim)[0]


def test_glb_node_transforms_are_applied(tmp_path: Path) -> None:
    """Real glbs are scene graphs: each node's transform (file frame) is applied before the axis change."""
    glb = box_scene(tmp_path)
    scene = trimesh.load(glb, force="scene", process=False)
    quad = trimesh.Trimesh(
        world_to_mp3d(np.array([[-1, 0, 0], [1, 0, 0], [1, 3, 0], [-1, 3, 0]], float)),
        [[0, 1, 2], [0, 2, 3]],
        vertex_colors=[[10, 200, 30, 255]] * 4,
        process=False,
    )
    # Translate by world (0, 0, -1.2), i.e. file (0, 1.2, 0): a green panel in front of the sofa.
    scene.add_geometry(quad, transform=trimesh.transformations.translation_matrix([0.0, 1.2, 0.0]))
    glb.write_bytes(trimesh.exchange.gltf.export_glb(scene))
    sim = _sim(glb)
    sim.set_pose(Pose(np.array([0.0, 0.0, 0.0]), 0.0))
    obs = sim.render()
    assert tuple(obs.rgb[32, 32]) == (10, 200, 30)
    np.testing.assert_allclose(obs.depth[32, 32], 1.2, atol=1e-4)
    # The panel is not in the semantic mesh: its pixels take the semantic mesh's own hit (the sofa).
    assert obs.semantic_table[obs.semantic[32, 32]] == "sofa"


def test_second_floor_level_is_rasterised_on_demand(tmp_path: Path) -> None:
    """Real MP3D houses have several floors: a pose on the upper floor gets its own navigability map."""
    objs = [
        _obj(0, "floor", (-5, -0.05, -5), (5, 0.0, 5)),
        _obj(1, "floor", (-5, 2.95, -5), (0, 3.0, 5)),  # upper floor over x < 0 only
    ]
    write_scene(House("two", [], [], objs), tmp_path / "two")
    sim = _sim(tmp_path / "two" / "two.glb")
    assert sim.is_navigable(np.array([2.0, 0.0, 0.0])) and sim.is_navigable(np.array([-2.0, 0.0, 0.0]))
    assert sim.is_navigable(np.array([-2.0, 3.0, 0.0]))
    assert not sim.is_navigable(np.array([2.0, 3.0, 0.0]))  # no floor up there
    sim.set_pose(Pose(np.array([-2.0, 3.0, 0.0]), -math.pi / 2))  # facing +x, toward the edge
    for _ in range(20):
        sim.step(Action.MOVE_FORWARD)
    assert sim.get_pose().position[0] < 0.0  # does not walk off the edge
    assert len(sim.scene.levels) == 2


def test_rotated_walls_block_and_route(tmp_path: Path) -> None:
    """A generic (non axis-aligned) mesh, as in real MP3D: a wall at 30 deg across the room blocks
    walking into it, and the geodesic around its end is longer than the straight line."""
    from solnav.pipeline.sim.scene_io import (
        HouseCategory,
        HouseObject,
        write_glb,
        write_house,
        write_semantic_ply,
    )

    floor = trimesh.creation.box((10.0, 0.05, 10.0))
    floor.apply_translation((0.0, -0.025, 0.0))
    wall = trimesh.creation.box((6.0, 2.5, 0.1))
    rot = trimesh.transformations.rotation_matrix(math.radians(30), [0, 1, 0])
    wall.apply_transform(rot)
    wall.apply_translation((-1.0, 1.25, 0.0))  # spans x in about [-3.6, 1.6]
    mesh = trimesh.util.concatenate([floor, wall])
    ids = np.r_[np.zeros(len(floor.faces), int), np.ones(len(wall.faces), int)]
    d = tmp_path / "rot"
    d.mkdir()
    v = world_to_mp3d(mesh.vertices)
    write_glb(d / "rot.glb", v, mesh.faces, np.full((len(v), 3), 200, np.uint8))
    write_semantic_ply(d / "rot_semantic.ply", v, mesh.faces, ids)
    cats = [HouseCategory(0, 1, "floor", 2, "floor"), HouseCategory(1, 2, "wall", 1, "wall")]
    objs = [HouseObject(0, 0, 0, (0, 0, 0)), HouseObject(1, 0, 1, (0, 0, 0))]
    write_house(d / "rot.house", "rot", cats, [], objs, (np.full(3, -5.0), np.full(3, 5.0)))
    sim = _sim(d / "rot.glb")
    a, b = np.array([-1.0, 0.0, 2.0]), np.array([-1.0, 0.0, -2.0])
    sim.set_pose(Pose(a, 0.0))  # facing -z, the wall is 2 m ahead
    for _ in range(16):
        sim.step(Action.MOVE_FORWARD)
    assert sim.get_pose().position[2] > 0.0  # slid along the wall, never through it
    geo = sim.geodesic_distance(a, b)
    assert 4.0 < geo < 12.0
    actions, positions, done = follow_waypoints(sim, Pose(a, 0.0), [b], goal_radius=0.125)
    assert done and np.linalg.norm(positions[-1][[0, 2]] - b[[0, 2]]) < 0.25
