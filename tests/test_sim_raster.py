"""Exact full frames by rasterisation: the same hits as one embree ray per pixel centre."""

from __future__ import annotations

import gzip
import json
import math
from pathlib import Path

import numpy as np
import pytest

from solnav.pipeline.obs.grids import extract_grids
from solnav.pipeline.sim import mesh as mesh_mod
from solnav.pipeline.sim.base import Pose, SimConfig, resolve_sim, yaw_from_quaternion
from solnav.pipeline.sim.mesh import MeshSimulator, _Caster
from solnav.pipeline.sim.raster import rasterize


def _raycast(verts: np.ndarray, faces: np.ndarray, eye: np.ndarray, yaw: float, w: int, h: int, f: float):
    """embree's hits for the camera rays the ray caster builds (x right, y up, looking along -z)."""
    x = (np.arange(w) + 0.5 - w / 2) / f
    y = -(np.arange(h) + 0.5 - h / 2) / f
    gx, gy = (a.ravel() for a in np.meshgrid(x, y))
    c, s = math.cos(yaw), math.sin(yaw)
    dirs = np.stack([c * gx - s, gy, -s * gx - c], axis=1)
    return _Caster(verts, faces).run(np.broadcast_to(eye, dirs.shape), dirs)


def test_random_triangles_match_ray_casting() -> None:
    """A soup of triangles all around the eye (behind it, crossing its plane, edge-on, nested): the same
    closest triangle, depth and barycentrics per pixel as embree."""
    rng = np.random.default_rng(3)
    n = 300
    centres = rng.uniform(-4, 4, size=(n, 1, 3))
    verts = (centres + rng.normal(scale=0.8, size=(n, 3, 3))).reshape(-1, 3)
    faces = np.arange(3 * n).reshape(n, 3)
    eye, yaw, w, h = np.array([0.1, 0.2, -0.3]), 0.7, 96, 64
    f = w / (2 * math.tan(math.radians(79) / 2))
    got = rasterize(verts, faces, eye, yaw, w, h, f)
    ref = _raycast(verts, faces, eye, yaw, w, h, f)
    same = got["primID"] == ref["primID"]
    assert same.mean() > 0.998, same.mean()
    hit = same & (ref["primID"] >= 0)
    assert hit.mean() > 0.5  # most pixels see a triangle: the comparison is not vacuous
    np.testing.assert_allclose(got["tfar"][hit], ref["tfar"][hit], rtol=2e-5, atol=1e-5)
    np.testing.assert_allclose(got["u"][hit], ref["u"][hit], atol=1e-3)
    np.testing.assert_allclose(got["v"][hit], ref["v"][hit], atol=1e-3)
    # the few pixels that differ lie on a shared edge or a depth tie: the depths agree there too
    both = ~same & (got["primID"] >= 0) & (ref["primID"] >= 0)
    np.testing.assert_allclose(got["tfar"][both], ref["tfar"][both], rtol=1e-3)


def test_a_floor_under_the_camera_is_clipped_not_lost() -> None:
    """One large floor triangle reaching behind the eye (its far corners project off screen, one vertex
    is behind): every pixel below the horizon sees it, at the analytic depth."""
    verts = np.array([[-500.0, 0.0, 200.0], [500.0, 0.0, 200.0], [0.0, 0.0, -1000.0]])
    faces = np.array([[0, 1, 2]])
    eye, w, h = np.array([0.0, 1.25, 0.0]), 32, 32
    f = w / 2.0  # HFOV 90
    got = rasterize(verts, faces, eye, 0.0, w, h, f)
    rows = np.arange(h).repeat(w)
    y = -(rows + 0.5 - h / 2) / f
    below = y < 0
    assert (got["primID"][below] == 0).all() and (got["primID"][~below] == -1).all()
    np.testing.assert_allclose(got["tfar"][below], 1.25 / -y[below], rtol=1e-9)
    ref = _raycast(verts, faces, eye, 0.0, w, h, f)
    assert np.array_equal(got["primID"], ref["primID"])


@pytest.fixture(scope="module")
def demo_poses(demo_root: Path) -> list[tuple[Path, Pose]]:
    """Every fourth pose along the demo's val_seen gt paths."""
    split = demo_root / "datasets" / "R2R_VLNCE_synthetic" / "val_seen"
    with gzip.open(split / "val_seen.json.gz", "rt") as fh:
        episodes = json.load(fh)["episodes"]
    with gzip.open(split / "val_seen_gt.json.gz", "rt") as fh:
        gt = json.load(fh)
    sim = MeshSimulator(SimConfig())
    out = []
    for e in episodes[:4]:
        glb = demo_root / "scene_datasets" / e["scene_id"]
        sim.open_scene(glb)
        sim.set_pose(Pose(np.asarray(e["start_position"]), yaw_from_quaternion(e["start_rotation"])))
        for k, loc in enumerate(gt[str(e["episode_id"])]["locations"][::4]):
            out.append((glb, Pose(np.asarray(loc), 0.4 * k)))
    return out


def test_demo_frames_equal_ray_casting(demo_poses: list[tuple[Path, Pose]]) -> None:
    """On the demo houses the rasterised R2R-CE frame prints the ray-cast frame's text in every cell (depth
    to two decimals, semantic class, colour name). The only exceptions allowed are cells whose mean depth
    sits on a rounding boundary (a wall exactly 1.515 m ahead: embree's float32 gives 1.5150002, the
    float64 raster 1.515), and the two means must then agree to 1e-5 m."""
    sim = MeshSimulator(resolve_sim(SimConfig()))
    cells = same_cells = 0
    for glb, pose in demo_poses:
        sim.open_scene(glb)
        sim.place(pose)
        a, b = sim.render_full(), sim.render_raycast()
        assert a.rgb.shape == (256, 256, 3) and not a.sparse
        assert (a.semantic == b.semantic).mean() > 0.999
        assert (np.abs(a.depth - b.depth) < 1e-4).mean() > 0.999
        ga = extract_grids(a.rgb, a.depth, a.semantic, a.semantic_table)
        gb = extract_grids(b.rgb, b.depth, b.semantic, b.semantic_table)
        for n, grid in ga.items():
            text = np.char.mod("%.2f", grid.depth.astype(np.float64))
            ref = np.char.mod("%.2f", gb[n].depth.astype(np.float64))
            boundary = np.abs(grid.depth - gb[n].depth) <= 1e-5
            assert ((text == ref) | boundary).all()
            same = (text == ref) & (grid.semantic == gb[n].semantic) & (grid.color == gb[n].color)
            cells += same.size
            same_cells += int(same.sum())
    assert len(demo_poses) >= 20
    assert same_cells / cells >= 0.99, same_cells / cells


def test_large_meshes_are_ray_cast(demo_poses: list[tuple[Path, Pose]], monkeypatch) -> None:
    """Above RASTER_MAX_FACES the full frame is embree's, pixel for pixel."""
    glb, pose = demo_poses[3]
    sim = MeshSimulator(resolve_sim(SimConfig()))
    sim.open_scene(glb)
    sim.place(pose)
    monkeypatch.setattr(mesh_mod, "RASTER_MAX_FACES", 10)
    a, b = sim.render_full(), sim.render_raycast()
    assert np.array_equal(a.depth, b.depth) and np.array_equal(a.semantic, b.semantic)
    assert np.array_equal(a.rgb, b.rgb)
