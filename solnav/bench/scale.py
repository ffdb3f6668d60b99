"""Benchmarks at the scale of real scenes: ``pipeline bench render --curve`` and ``pipeline bench surface``.

* The render curve: frames/s per core of the mesh backend's exact frame (culled, the default) against the
  scene's triangle count, 2k to 2M, on generated houses (:mod:`pipeline.demo.mp3d_scale`) whose furniture
  has the same detail at every size: more rooms and floors, not denser rooms, as real houses grow. Beside
  it the frame drawn from every triangle (the reference it must equal, checked pose by pose), what the
  culled frame drew, and habitat-sim (where it imports) on the same poses. The ``--mp3d-scale`` demo house
  (0.7M triangles at the default detail, point ``mp3d``) is measured too: the target frame rate is for it.
* The walkable surface (:mod:`pipeline.sim.surface`) of a three-floor house about 50 x 50 m: build time
  and memory (numpy's peak allocation while building, and what the surface keeps).

Frames per core are frames over process CPU time (every thread, habitat's llvmpipe renders on several), the
best of two passes over the poses.
"""

from __future__ import annotations

import importlib.util
import math
import tempfile
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np

from solnav.pipeline.demo.houses import STOREY, House, build_house
from solnav.pipeline.demo.mp3d_scale import DETAIL, build_mp3d_house
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.sim.base import CameraConfig, Pose, SimConfig, Simulator
from solnav.pipeline.sim.mesh import MeshSimulator

CURVE_DETAIL = 0.08
"""Furniture detail (m) of every house of the curve: about 10k triangles a room."""
POINTS: dict[str, tuple[tuple[int, int, int] | None, float]] = {
    "2k": (None, 0.0),  # the demo's own house (boxes, no furniture detail)
    "20k": ((1, 2, 1), CURVE_DETAIL),
    "60k": ((1, 3, 2), CURVE_DETAIL),
    "200k": ((2, 3, 3), CURVE_DETAIL),
    "550k": ((3, 4, 4), CURVE_DETAIL),
    "2M": ((3, 8, 8), CURVE_DETAIL),
    "mp3d": ((2, 3, 3), DETAIL),
}
"""Curve points: ((floors, room columns, room rows), furniture detail). ``mp3d`` is the two-floor house of
``pipeline demo --mp3d-scale`` at its default detail (about 0.7M triangles): the frame-rate target's."""
CAMERA = CameraConfig(256, 256, 90.0, 1.25, 0.0, 10.0)
"""The R2R-CE preset's camera."""
TARGET_FPS = 100.0
SURFACE_HOUSE = (3, 10, 10, 0.15)
"""floors, columns, rows, detail: about 54 x 50 m (furniture kept coarse: the surface cost is the area)."""


def _write(house: House, root: Path) -> Path:
    from solnav.pipeline.demo.scene_files import write_scene
    from solnav.pipeline.sim.scene_io import write_dataset_config

    scene_root = root / "scene_datasets" / "synthetic"
    scene_root.mkdir(parents=True, exist_ok=True)
    write_dataset_config(scene_root)
    write_scene(house, scene_root / house.name)
    return scene_root / house.name / f"{house.name}.glb"


def _poses(house: House, n: int, rng: np.random.Generator) -> list[Pose]:
    """``n`` poses in random rooms of random floors, clear of walls and furniture by 0.25 m (checked
    against every part in the agent's height above the floor), random headings."""
    out: list[Pose] = []
    parts = [(p.lo, p.hi) for o in house.objects if o.category not in ("floor", "ceiling") for p in o.parts]
    lo = np.array([p[0] for p in parts])
    hi = np.array([p[1] for p in parts])
    tries = 0
    while len(out) < n and tries < 200 * n:
        tries += 1
        room = house.rooms[int(rng.integers(len(house.rooms)))]
        x, z = rng.uniform(room.lo + 0.3, room.hi - 0.3)
        y = room.level * STOREY
        near = (lo[:, 0] - 0.25 < x) & (x < hi[:, 0] + 0.25) & (lo[:, 2] - 0.25 < z) & (z < hi[:, 2] + 0.25)
        if np.any(near & (lo[:, 1] < y + 1.5) & (hi[:, 1] > y + 0.05)):
            continue
        out.append(Pose(np.array([x, y, z]), float(rng.uniform(-math.pi, math.pi))))
    return out


def _fps(sim: Simulator, poses: list[Pose], render: Any, repeats: int = 2) -> tuple[float, float]:
    """(frames per CPU second, per wall second), the best of ``repeats`` passes."""
    best_cpu = best_wall = math.inf
    for _ in range(repeats):
        wall0, cpu0 = time.perf_counter(), time.process_time()
        for pose in poses:
            sim.place(pose)
            render()
        best_wall = min(best_wall, time.perf_counter() - wall0)
        best_cpu = min(best_cpu, time.process_time() - cpu0)
    return len(poses) / best_cpu, len(poses) / best_wall


def _mesh_row(glb: Path, poses: list[Pose], reference_poses: int) -> dict[str, Any]:
    """Culled frames/s, what they drew, the every-triangle frame's frames/s and the equality of both."""
    sim = MeshSimulator(SimConfig(camera=CAMERA))
    t0 = time.perf_counter()
    sim.open_scene(glb)
    sim.place(poses[0])
    sim.render_full()  # the hierarchy is built on the first frame
    load = time.perf_counter() - t0
    cpu, wall = _fps(sim, poses, sim.render_full)
    drawn, tested = [], []
    for pose in poses:
        sim.place(pose)
        sim.render_full()
        drawn.append(sim.frame_cost["triangles_drawn"])
        tested.append(sim.frame_cost["nodes_tested"])
    ref = poses[:reference_poses]
    ref_cpu, _ = _fps(sim, ref, lambda: sim.render_full(cull=False), repeats=1)
    same = 0
    for pose in ref:
        sim.place(pose)
        a, b = sim.render_full(), sim.render_full(cull=False)
        same += bool(np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth, b.depth))
        same -= not np.array_equal(a.semantic, b.semantic)
    faces = len(sim._require_scene().render.faces)
    return {
        "triangles": faces,
        "mesh_exact_fps_per_core": round(cpu, 1),
        "mesh_exact_fps_wall": round(wall, 1),
        "triangles_drawn_median": int(np.median(drawn)),
        "triangles_drawn_p90": int(np.percentile(drawn, 90)),
        "drawn_fraction_median": round(float(np.median(drawn)) / faces, 4),
        "nodes_tested_median": int(np.median(tested)),
        "every_triangle_fps_per_core": round(ref_cpu, 1),
        "culled_equals_every_triangle": f"{same}/{len(ref)} poses",
        "load_and_build_s": round(load, 1),
    }


def _habitat_row(glb: Path, poses: list[Pose]) -> dict[str, Any]:
    from solnav.pipeline.sim.habitat import HabitatSimulator

    sim = HabitatSimulator(SimConfig(camera=CAMERA, backend="habitat"))
    try:
        t0 = time.perf_counter()
        sim.open_scene(glb)
        load = time.perf_counter() - t0
        sim.place(poses[0])
        sim.render()
        cpu, wall = _fps(sim, poses, sim.render)
    finally:
        sim.close()
    return {
        "habitat_fps_per_core": round(cpu, 1),
        "habitat_fps_wall": round(wall, 1),
        "habitat_load_s": round(load, 1),
    }


def _house(name: str, spec: tuple[int, int, int] | None, detail: float) -> House:
    rng = np.random.default_rng(0)
    if spec is None:
        return build_house(f"curve_{name}", rng)
    return build_mp3d_house(f"curve_{name}", rng, *spec, detail=detail)


def bench_render_curve(
    sizes: list[str] | None = None, poses: int = 40, reference_poses: int = 8, habitat: bool = True
) -> dict[str, Any]:
    """Frames/s per core against triangle count (module docstring); ``sizes`` picks curve points."""
    names = sizes or list(POINTS)
    bad = [s for s in names if s not in POINTS]
    if bad:
        raise PipelineError(f"--sizes: unknown curve point {bad[0]!r} (one of {', '.join(POINTS)})")
    use_habitat = habitat and importlib.util.find_spec("habitat_sim") is not None
    points = [(n, *POINTS[n]) for n in names]
    rows = []
    with tempfile.TemporaryDirectory(prefix="solnav-curve-") as tmp:
        for name, spec, detail in points:
            house = _house(name, spec, detail)
            glb = _write(house, Path(tmp))
            ps = _poses(house, poses, np.random.default_rng(1))
            row: dict[str, Any] = {"point": name, "floors": house.storeys, "rooms": len(house.rooms)}
            row.update(_mesh_row(glb, ps, reference_poses))
            if use_habitat:
                row.update(_habitat_row(glb, ps))
            rows.append(row)
            for f in glb.parent.iterdir():
                f.unlink()  # the next house may be large: keep the temporary disk use to one house
    return {
        "camera": f"{CAMERA.width}x{CAMERA.height} HFOV {CAMERA.hfov_deg:g}",
        "poses_per_house": poses,
        "curve_detail_m": CURVE_DETAIL,
        "rows": rows,
        "targets": _targets(rows),
        "habitat": _habitat_note(habitat, use_habitat),
    }


def _habitat_note(asked: bool, used: bool) -> str:
    if used:
        import habitat_sim

        return f"habitat-sim {habitat_sim.__version__}"
    return "skipped (habitat-sim not importable)" if asked else "skipped (--no-habitat)"


def _targets(rows: list[dict[str, Any]]) -> dict[str, Any]:
    by = {r["point"]: r for r in rows}
    out: dict[str, Any] = {}
    target = by.get("mp3d")
    if target:
        fps = target["mesh_exact_fps_per_core"]
        out["fps_per_core_at_mp3d_scale"] = {
            "triangles": target["triangles"],
            "fps": fps,
            "met": fps >= TARGET_FPS,
        }
    if "20k" in by and "2M" in by:
        ratio = by["20k"]["mesh_exact_fps_per_core"] / by["2M"]["mesh_exact_fps_per_core"]
        out["slowdown_2M_vs_20k"] = {"ratio": round(ratio, 2), "met": ratio <= 2.0}
    return out


def bench_surface(
    spec: tuple[int, int, int, float] = SURFACE_HOUSE, agent_height: float = 1.5, radius: float = 0.1
) -> dict[str, Any]:
    """The walkable surface of a three-floor house about 50 x 50 m, as the mesh backend builds it on first
    use (the surface, its links and components, the grid eroded for the agent), then the first geodesic
    between floors (its 16-neighbour graph and one Dijkstra field): time and numpy's peak allocation."""
    from solnav.pipeline.sim.surface import build_surface

    floors, cols, rows, detail = spec
    house = build_mp3d_house("surface", np.random.default_rng(0), floors, cols, rows, detail=detail)
    with tempfile.TemporaryDirectory(prefix="solnav-surface-") as tmp:
        glb = _write(house, Path(tmp))
        sim = MeshSimulator(SimConfig())
        sim.open_scene(glb)
        scene = sim._require_scene()
        tracemalloc.start()
        t0, cpu0 = time.perf_counter(), time.process_time()
        surface = build_surface(scene.caster.cast, (scene.lo, scene.hi), agent_height)
        grid = surface.eroded_for(radius) if surface.links_floors else None
        build = (time.perf_counter() - t0, time.process_time() - cpu0, tracemalloc.get_traced_memory()[1])
        kept = surface.height.nbytes + surface.links.nbytes + (grid.ok.nbytes if grid is not None else 0)
        tracemalloc.reset_peak()
        t0 = time.perf_counter()
        geodesic = math.nan
        if grid is not None:  # from a free node on the ground floor to one on the top floor
            ll, rr, cc = np.nonzero(grid.ok)
            ys = grid.height[ll, rr, cc]
            ends = [int(np.flatnonzero(np.abs(ys - y) < 0.01)[0]) for y in (0.0, (floors - 1) * STOREY)]
            a, b = (grid.centre((int(ll[i]), int(rr[i]), int(cc[i]))) for i in ends)
            geodesic = grid.distance(a, b, 0.5, 0.5)
        graph = (time.perf_counter() - t0, tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    size = scene.hi - scene.lo
    return {
        "house": {
            "floors": floors,
            "rooms": len(house.rooms),
            "triangles": len(scene.render.faces),
            "size_m": [round(float(size[0]), 1), round(float(size[2]), 1), round(float(size[1]), 1)],
        },  # fmt: skip
        "grid": {
            "layers": int(surface.height.shape[0]),
            "rows": int(surface.height.shape[1]),
            "cols": int(surface.height.shape[2]),
            "cell_m": surface.cell,
        },  # fmt: skip
        "links_floors": grid is not None,
        "build_s": round(build[0], 1),
        "build_cpu_s": round(build[1], 1),
        "build_peak_alloc_mib": round(build[2] / 2**20, 1),
        "kept_mib": round(kept / 2**20, 1),
        "first_cross_floor_geodesic": {
            "m": round(float(geodesic), 2),
            "s": round(graph[0], 1),
            "peak_alloc_mib": round(graph[1] / 2**20, 1),
        },
        "targets": {"memory_gib": 1.0, "build_s": 30.0, "met": build[2] <= 2**30 and build[0] <= 30.0},
    }
