"""Exact full frames by rasterisation: the same hits as one embree ray per pixel centre, and culled frames
equal to frames drawn from every triangle."""

from __future__ import annotations

import gzip
import json
import math
from pathlib import Path

import numpy as np
import pytest

from solnav.pipeline.demo.mp3d_scale import build_mp3d_house
from solnav.pipeline.obs.grids import extract_grids
from solnav.pipeline.sim.base import Pose, SimConfig, resolve_sim, yaw_from_quaternion
from solnav.pipeline.sim.culling import MeshBVH, rasterize_culled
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


def test_culled_frames_equal_frames_of_every_triangle(demo_poses: list[tuple[Path, Pose]]) -> None:
    """The default frame (culled: only the triangles the camera can see) is bit for bit the frame drawn
    from every triangle, on every demo pose, and skips some of the house."""
    sim = MeshSimulator(resolve_sim(SimConfig()))
    drawn = []
    for glb, pose in demo_poses:
        sim.open_scene(glb)
        sim.place(pose)
        a = sim.render_full()
        drawn.append(sim.frame_cost["triangles_drawn"] / len(sim.scene.render.faces))
        b = sim.render_full(cull=False)
        assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth, b.depth)
        assert np.array_equal(a.semantic, b.semantic)
    assert np.mean(drawn) < 0.6, np.mean(drawn)


def _soup(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    centres = rng.uniform(-4, 4, size=(n, 1, 3))
    verts = (centres + rng.normal(scale=0.8, size=(n, 3, 3))).reshape(-1, 3)
    return verts, np.arange(3 * n).reshape(n, 3)


def test_culled_hits_equal_on_a_triangle_soup() -> None:
    """Triangles all around the eye (behind it, crossing the near plane, edge-on, coplanar duplicates
    that tie exactly): the culled hits equal the full loop's, triangle id, depth and barycentrics."""
    rng = np.random.default_rng(5)
    verts, faces = _soup(rng, 400)
    faces = np.concatenate([faces, faces[:50]])  # exact ties: the lower index must win in both
    tri = verts[faces]
    # one leaf holding the triangles in reverse order: the pixel's winner must not depend on the order
    reverse = MeshBVH(
        np.ascontiguousarray(tri[::-1]), np.arange(len(faces))[::-1].copy(), tri.min(axis=(0, 1))[None],
        tri.max(axis=(0, 1))[None], np.array([-1]), np.array([-1]), np.array([0]), np.array([len(faces)]),
    )  # fmt: skip
    for k in range(12):
        bvh = MeshBVH.build(verts, faces, leaf=4) if k % 3 else reverse
        eye, yaw = rng.uniform(-2, 2, size=3), float(rng.uniform(-math.pi, math.pi))
        w, h = (64, 48) if k % 2 else (40, 40)
        f = w / (2 * math.tan(math.radians(79) / 2))
        ref = rasterize(verts, faces, eye, yaw, w, h, f)
        got, cost = rasterize_culled(bvh, eye, yaw, w, h, f)
        for key in ("primID", "tfar", "u", "v"):
            assert np.array_equal(got[key], ref[key]), (k, key)
        assert cost["triangles_drawn"] <= len(faces)


def test_culling_follows_what_is_visible_in_a_large_house() -> None:
    """A two-floor house of detailed furniture: the same frames as every triangle, from a fraction of
    the triangles."""
    house = build_mp3d_house("big", np.random.default_rng(2), floors=2, cols=2, rows=2, detail=0.1)
    verts, faces, _, _ = house.mesh()
    bvh = MeshBVH.build(verts, faces)
    rng = np.random.default_rng(0)
    drawn = []
    for _ in range(8):
        room = house.rooms[int(rng.integers(len(house.rooms)))]
        xz = rng.uniform(room.lo + 0.6, room.hi - 0.6)
        eye = np.array([xz[0], room.y + 1.25, xz[1]])
        yaw = float(rng.uniform(-math.pi, math.pi))
        ref = rasterize(verts, faces, eye, yaw, 64, 64, 32.0)
        got, cost = rasterize_culled(bvh, eye, yaw, 64, 64, 32.0)
        assert all(np.array_equal(got[k], ref[k]) for k in ref)
        drawn.append(cost["triangles_drawn"] / len(faces))
    assert len(faces) > 50_000 and np.mean(drawn) < 0.25, (len(faces), np.mean(drawn))
