"""The embedded ``mesh`` backend: MP3D-format scenes rendered by ray casting (embree), no habitat-sim.

RGB and depth come from the stage ``.glb`` (texture at the hit's UV or vertex colour, unlit like
habitat-sim's MP3D rendering), semantics from the separate ``_semantic.ply`` (face ``object_id`` ->
``.house`` O line -> C line -> mpcat40). When both meshes have the same triangles (the synthetic demo)
one ray cast serves both. Depth is z-depth: camera rays have a unit forward component, so embree's hit
parameter *is* the distance along the optical axis.

Sparse mode casts only a stratified sample of rays: for the full frame's L x L common refinement of the
grids (L = 12 for 6/4/2), k x k pixels of every refinement cell, at the centres of a k x k stratification
of the cell (deterministic). The result is an (L*k) x (L*k) image whose k x k blocks are those samples,
so the grid extractor applied to it gives per-cell statistics of the full frame.

Navigation runs on one :class:`~pipeline.sim.navmap.NavMap` per floor level: rasterised from habitat's
``{scene}.navmesh`` beside the ``.glb`` when there is one (its polygons, already eroded for the agent
radius it was baked for), else read from ``{scene}.navmap.npz`` (the demo writes one) or rasterised
from the mesh at the agent's floor height. Floors are joined by the scene's layered walkable surface
(:class:`~pipeline.sim.surface.Surface`, from the same navmesh or the mesh): where it links floors (a
staircase), steps the floor map blocks and steps on the stairs are taken on it with y following its
height, and geodesics between floors are measured over it; single-floor scenes never use it.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from pathlib import Path

import numba
import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.actions import Action
from solnav.pipeline.obs.semantics import MPCAT40
from solnav.pipeline.sim.base import Observation, Pose, SimConfig, clip_depth
from solnav.pipeline.sim.culling import MeshBVH, rasterize_culled
from solnav.pipeline.sim.navmap import NAV_CELL, NavGrid, NavMap, build_navmap
from solnav.pipeline.sim.navmesh import navmesh_navmap, navmesh_surface, read_navmesh
from solnav.pipeline.sim.raster import rasterize
from solnav.pipeline.sim.scene_io import (
    UNLABELED,
    VOID,
    read_glb,
    read_house,
    read_semantic_ply,
    scene_files,
    scene_inputs,
)
from solnav.pipeline.sim.surface import Surface, SurfaceGrid, build_surface

PLAN_MARGIN = 0.05
"""The follower plans on a map eroded this much beyond the agent radius, so quantised headings do not
graze obstacles (collisions are still checked at the true radius)."""
LEVEL_TOLERANCE = 0.5
"""A position belongs to a floor level when its height is within this of the level's floor."""
SNAP_DISTANCE = 0.5
"""Geodesic queries move a point this close to the navigable area onto it (habitat snaps to the navmesh)."""


def nav_file(glb: Path) -> Path:
    """Where the mesh backend's navigability map for a scene lives: ``{scene}.navmap.npz``."""
    return glb.with_suffix(".navmap.npz")


class _Caster:
    """Closest-hit ray queries on one triangle mesh."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self.scene = rtcore_scene.EmbreeScene()
        TriangleMesh(self.scene, vertices.astype(np.float32), faces.astype(np.int32))

    def run(self, origins: np.ndarray, dirs: np.ndarray) -> dict[str, np.ndarray]:
        o = np.ascontiguousarray(origins, dtype=np.float32)
        d = np.ascontiguousarray(dirs, dtype=np.float32)
        return self.scene.run(o, d, output=1)

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = self.run(origins, dirs)
        t = np.where(r["primID"] >= 0, r["tfar"].astype(np.float64), np.inf)
        return t, r["Ng"]


@dataclass
class _Level:
    navmap: NavMap
    grids: dict[float, NavGrid] = field(default_factory=dict)

    def grid(self, radius: float) -> NavGrid:
        key = round(radius, 6)
        if key not in self.grids:
            self.grids[key] = self.navmap.eroded(radius)
        return self.grids[key]


class MeshScene:
    """One loaded MP3D-format scene: casters, per-face colour and category, navigation levels."""

    def __init__(self, glb: Path):
        glb, ply, house_path = scene_files(Path(glb))
        self.path = glb
        self.render = read_glb(glb)
        house = read_house(house_path)
        sem = read_semantic_ply(ply)
        n_obj = int(max(sem.object_ids.max(initial=-1), max(house.objects, default=-1))) + 1
        table = house.object_category_table(n_obj)
        ids = sem.object_ids
        face_cat = np.where(ids >= 0, table[np.clip(ids, 0, n_obj - 1)], UNLABELED).astype(np.int32)
        self.caster = _Caster(self.render.vertices, self.render.faces)
        rf, sf = self.render.faces, sem.faces
        shared = len(rf) == len(sf) and np.allclose(self.render.vertices[rf], sem.vertices[sf], atol=1e-4)
        self.sem_caster = None if shared else _Caster(sem.vertices, sem.faces)
        self.semantic_mesh = sem
        self.face_category = face_cat
        self.lo = self.render.vertices.min(axis=0)
        self.hi = self.render.vertices.max(axis=0)
        self.levels: list[_Level] = []
        self._surfaces: dict[float, Surface] = {}
        navmesh = glb.with_suffix(".navmesh")
        self.navmesh = read_navmesh(navmesh) if navmesh.is_file() else None
        nf = nav_file(glb)
        if nf.is_file() and self.navmesh is None:
            try:
                self.levels.append(_Level(NavMap.load(nf)))
            except PipelineError as exc:  # a corrupt or truncated map: rasterise it from the mesh instead
                warnings.warn(f"{exc}; rasterising the navigability map from the mesh", stacklevel=2)

    def level(self, y: float, agent_height: float) -> _Level:
        """The floor level at height ``y``; rasterised from the mesh the first time it is needed."""
        for lv in self.levels:
            if (
                abs(lv.navmap.floor_y - y) <= LEVEL_TOLERANCE
                and lv.navmap.agent_height >= agent_height - 1e-6
            ):
                return lv
        if self.navmesh is not None:
            navmap = navmesh_navmap(self.navmesh, y, NAV_CELL, LEVEL_TOLERANCE)
        else:
            navmap = build_navmap(self.caster.cast, (self.lo, self.hi), y, agent_height)
        lv = _Level(navmap)
        self.levels.append(lv)
        return lv

    @cached_property
    def bvh(self) -> MeshBVH:
        """The render mesh's hierarchy for frustum and occlusion culling (built on the first frame)."""
        return MeshBVH.build(self.render.vertices, self.render.faces)

    @cached_property
    def semantic_bvh(self) -> MeshBVH:
        """The same for the semantic mesh, when it is not the render mesh."""
        return MeshBVH.build(self.semantic_mesh.vertices, self.semantic_mesh.faces)

    def surface(self, agent_height: float) -> Surface:
        """The layered walkable surface of every floor and staircase, from the scene's ``.navmesh`` when it
        has one, else rasterised from the mesh (on first use)."""
        key = round(agent_height, 6)
        if key not in self._surfaces:
            if self.navmesh is not None:
                self._surfaces[key] = navmesh_surface(self.navmesh, NAV_CELL)
            else:
                self._surfaces[key] = build_surface(self.caster.cast, (self.lo, self.hi), agent_height)
        return self._surfaces[key]

    def find_level(self, y: float, agent_height: float) -> _Level | None:
        """The floor level a position at height ``y`` belongs to. A new level's height is ``y`` itself,
        except where the scene's surface links floors: near a floor it links it is that floor's height,
        and a height between them near neither (on the stairs) has no level (None)."""
        for lv in self.levels:
            if (
                abs(lv.navmap.floor_y - y) <= LEVEL_TOLERANCE
                and lv.navmap.agent_height >= agent_height - 1e-6
            ):
                return lv
        surface = self.surface(agent_height)
        if surface.links_floors:
            if surface.on_stairs(y, LEVEL_TOLERANCE):
                return None
            floors = surface.floor_heights
            near = floors[np.abs(floors - y) <= LEVEL_TOLERANCE]
            y = float(near[np.argmin(np.abs(near - y))]) if near.size else y
        return self.level(y, agent_height)


@lru_cache(maxsize=3)
def _load_scene(path: str, stamps: tuple[tuple[str, int, int], ...]) -> MeshScene:
    """A loaded scene, reused while none of its files (``stamps``: name, size, mtime) changed."""
    return MeshScene(Path(path))


def _stamps(glb: Path) -> tuple[tuple[str, int, int], ...]:
    return tuple((f.name, f.stat().st_size, f.stat().st_mtime_ns) for f in scene_inputs(glb))


@numba.njit(cache=True)
def _pixels_kernel(prim, tfar, sem_prim, flat, flat_rgb, face_cat, depth, rgb, sem, shaded):  # noqa: ANN001  # pragma: no cover
    """One pass over a frame's hits: z-depth, the colour of one-colour faces (the others marked in
    ``shaded``), the category of the semantic triangle; misses stay 0 / black / void. The same values
    as numpy's masked gathers, without their temporaries."""
    for i in range(prim.shape[0]):
        k = prim[i]
        if k >= 0:
            depth[i] = tfar[i]
            if flat[k]:
                rgb[i, 0], rgb[i, 1], rgb[i, 2] = flat_rgb[k, 0], flat_rgb[k, 1], flat_rgb[k, 2]
            else:
                shaded[i] = True
        if sem_prim[i] >= 0:
            sem[i] = face_cat[sem_prim[i]]


def _stratified(n: int, parts: int, k: int) -> np.ndarray:
    """Pixel indices (parts*k,) along one axis: k stratum centres inside each of ``parts`` cells."""
    out = np.empty(parts * k, dtype=np.int64)
    for p in range(parts):
        a, b = p * n // parts, (p + 1) * n // parts
        span = max(b - a, 1)
        out[p * k : (p + 1) * k] = np.minimum(a + ((2 * np.arange(k) + 1) * span) // (2 * k), n - 1)
    return out


class MeshSimulator:
    """The :class:`~pipeline.sim.base.Simulator` protocol on trimesh-format scenes and embree."""

    def __init__(self, config: SimConfig):
        for key in ("sparse_rays", "sparse_refinement"):
            if int(getattr(config, key)) < 1:
                raise PipelineError(f"sim.{key}: must be >= 1, got {getattr(config, key)}")
        self.config = config
        self.scene: MeshScene | None = None
        self._position = np.zeros(3)
        self._yaw = 0.0
        self.frame_cost: dict[str, int] = {}
        """What the last :meth:`render_full` drew: nodes tested, leaves and triangles drawn (benchmarks)."""
        self._rays_key: object = None
        self._rays: tuple[np.ndarray, np.ndarray, np.ndarray] = (np.zeros(0), np.zeros(0), np.zeros((0, 3)))

    # ----------------------------------------------------------------------------------------- scene
    def open_scene(self, scene_path: Path) -> None:
        p = Path(scene_path)
        if not p.is_file():
            raise PipelineError(f"{p}: scene mesh not found")
        self.scene = _load_scene(str(p.resolve()), _stamps(p))

    def _require_scene(self) -> MeshScene:
        if self.scene is None:
            raise PipelineError("simulator: no scene open (call open_scene first)")
        return self.scene

    def _grid(self, y: float, extra: float = 0.0) -> NavGrid:
        lv = self._require_scene().level(y, self.config.agent.height)
        return lv.grid(self.config.agent.radius + extra)

    def _on_level(self, p: np.ndarray) -> NavGrid | None:
        """The level grid ``p`` stands on (within LEVEL_TOLERANCE of its floor, on a free cell), or None."""
        lv = self._require_scene().find_level(float(p[1]), self.config.agent.height)
        if lv is None or abs(lv.navmap.floor_y - p[1]) > LEVEL_TOLERANCE:
            return None
        grid = lv.grid(self.config.agent.radius)
        return grid if grid.free_point(float(p[0]), float(p[2])) else None

    def surface_grid(self, radius: float) -> SurfaceGrid | None:
        """The open scene's walkable surface eroded by ``radius`` when it links floors (multi-floor
        scenes), else None: single-floor scenes navigate on their level grids alone. (The demo plans its
        paths over the stairs on a wider agent's surface.)"""
        surface = self._require_scene().surface(self.config.agent.height)
        return surface.eroded_for(radius) if surface.links_floors else None

    def _surface_grid(self, extra: float = 0.0) -> SurfaceGrid | None:
        return self.surface_grid(self.config.agent.radius + extra)

    def navmap(self, y: float, agent_height: float | None = None) -> NavMap:
        """The open scene's navigability map at floor height ``y`` (rasterised on first use)."""
        h = self.config.agent.height if agent_height is None else agent_height
        return self._require_scene().level(y, h).navmap

    def nav_grid(self, y: float, radius: float) -> NavGrid:
        """The map at ``y`` eroded by ``radius`` (the demo plans its paths on a wider agent's grid)."""
        return self._require_scene().level(y, self.config.agent.height).grid(radius)

    # ------------------------------------------------------------------------------------------ pose
    def set_pose(self, pose: Pose) -> None:
        scene = self._require_scene()
        p = np.asarray(pose.position, dtype=np.float64).reshape(3)
        if not self.is_navigable(p):
            raise PipelineError(
                f"{scene.path.name}: pose position {p.round(4).tolist()} yaw {pose.yaw:.4f} is off the "
                f"navigable area (agent radius {self.config.agent.radius} m)"
            )
        self.place(Pose(p, pose.yaw))

    def place(self, pose: Pose) -> None:
        self._require_scene()
        self._position = np.asarray(pose.position, dtype=np.float64).reshape(3).copy()
        self._yaw = math.remainder(float(pose.yaw), 2 * math.pi)

    def get_pose(self) -> Pose:
        return Pose(self._position.copy(), self._yaw)

    def is_navigable(self, p: np.ndarray) -> bool:
        """On a floor level's free area, or (multi-floor scenes) on the stairs' free surface."""
        scene = self._require_scene()
        p = np.asarray(p, dtype=np.float64).reshape(3)
        lv = scene.find_level(float(p[1]), self.config.agent.height)
        on_floor = lv is not None and abs(lv.navmap.floor_y - p[1]) <= LEVEL_TOLERANCE
        if on_floor and lv.grid(self.config.agent.radius).free_point(float(p[0]), float(p[2])):
            return True
        surface = self._surface_grid()
        return surface is not None and surface.locate(p, LEVEL_TOLERANCE) is not None

    # ---------------------------------------------------------------------------------------- motion
    def _forward_vector(self) -> np.ndarray:
        s = self.config.actions.forward_m
        return np.array([-math.sin(self._yaw) * s, -math.cos(self._yaw) * s])

    def _advance(
        self, xz: np.ndarray, d: np.ndarray, free: Callable[[np.ndarray, np.ndarray], float]
    ) -> tuple[np.ndarray, bool]:
        """(where a forward step ``d`` from ``xz`` ends, whether it collided) given ``free(a, b)``, the
        fraction of segment a-b that can be travelled."""
        frac = free(xz, xz + d)
        if frac >= 1.0:
            return xz + d, False
        target = xz + d
        candidates = [xz + frac * d]
        if self.config.agent.allow_sliding:
            # Slide along the obstacle: keep the largest free part of each axis component and end at the
            # candidate nearest the intended target (habitat projects onto its navmesh).
            for comp in (np.array([d[0], 0.0]), np.array([0.0, d[1]])):
                candidates.append(xz + free(xz, xz + comp) * comp)
        return min(candidates, key=lambda c: float(np.linalg.norm(c - target))), True

    def step(self, action: Action) -> bool:
        """Turn, or move forward with collision. On a floor the step is checked on the floor's level grid
        (y unchanged); where that blocks or the agent is on stairs and the scene's surface links floors,
        on the surface, and y follows the surface (habitat snaps its agent to the navmesh)."""
        a = Action(int(action))
        if a == Action.STOP:
            return False
        if a in (Action.TURN_LEFT, Action.TURN_RIGHT):
            turn = math.radians(self.config.actions.turn_deg)
            self._yaw = math.remainder(self._yaw + (turn if a == Action.TURN_LEFT else -turn), 2 * math.pi)
            return False
        p, xz, d = self._position, self._position[[0, 2]], self._forward_vector()
        level = self._on_level(p)
        surface = self._surface_grid()
        node = surface.locate(p, LEVEL_TOLERANCE) if surface is not None else None
        if level is not None and level.free_segment(xz, xz + d) >= 1.0:
            y = float(p[1])  # multi-floor scenes: the surface's height there (stepping off the stairs)
            if surface is not None and node is not None and surface.walk(xz, node, xz + d)[0] >= 1.0:
                y = surface.height_after(xz, node, xz + d)
            self._position = np.array([xz[0] + d[0], y, xz[1] + d[1]])
            return False
        on_surface = surface is not None and node is not None
        if on_surface and (level is None or surface.walk(xz, node, xz + d)[0] >= 1.0):
            new, collided = self._advance(xz, d, lambda u, v: surface.walk(u, node, v)[0])
            self._position = np.array([new[0], surface.height_after(xz, node, new), new[1]])
            return collided
        if level is None:
            lv = self._require_scene().find_level(float(p[1]), self.config.agent.height)
            if lv is None:
                return True  # on the stairs' height but off their free surface: stuck, as off a floor
            level = lv.grid(self.config.agent.radius)
        new, collided = self._advance(xz, d, level.free_segment)
        self._position = np.array([new[0], p[1], new[1]])
        return collided

    def _same_level(self, a: np.ndarray, b: np.ndarray) -> NavGrid | None:
        """The level grid both points stand on, or None (different floors, or one on the stairs)."""
        ga, gb = self._on_level(a), self._on_level(b)
        return ga if ga is not None and ga is gb else None

    def geodesic_distance(self, a: np.ndarray, b: np.ndarray) -> float:
        """On one floor: the level grid's visibility-graph distance. Between floors, or when the floor
        alone does not connect them (multi-floor scenes): the surface's 3D distance over the stairs;
        inf between floors that nothing walkable connects."""
        a = np.asarray(a, dtype=np.float64).reshape(3)
        b = np.asarray(b, dtype=np.float64).reshape(3)
        d = self._level_distance(a, b) if self._same_level(a, b) is not None else math.inf
        if math.isfinite(d):
            return d
        surface = self._surface_grid()
        if surface is not None:
            return surface.distance(a, b, SNAP_DISTANCE, LEVEL_TOLERANCE)
        scene, height = self._require_scene(), self.config.agent.height
        la, lb = scene.find_level(float(a[1]), height), scene.find_level(float(b[1]), height)
        if la is not None and lb is not None and la is not lb:
            return math.inf  # floors that no stairs connect
        return self._level_distance(a, b)

    def _level_distance(self, a: np.ndarray, b: np.ndarray) -> float:
        grid = self._grid(float(a[1]))
        pa = grid.snap(a[[0, 2]], SNAP_DISTANCE)
        pb = grid.snap(b[[0, 2]], SNAP_DISTANCE)
        if pa is None or pb is None:
            return math.inf
        return grid.distance_to(pa, pb)

    def greedy_action(self, goal: np.ndarray, goal_radius: float) -> Action:
        """Turn toward the next corner of the shortest path (planned with a safety margin) until the
        heading is within half a turn of it, then move forward; STOP inside ``goal_radius``, or when one
        step from the goal and a step would not bring the agent closer. The path is planned on the level
        grid when agent and goal share a floor, else (multi-floor scenes) on the surface over the stairs."""
        goal = np.asarray(goal, dtype=np.float64).reshape(3)
        xz = self._position[[0, 2]]
        g = goal[[0, 2]]
        dist = float(np.linalg.norm(g - xz))
        near = abs(goal[1] - self._position[1]) <= LEVEL_TOLERANCE
        if dist < goal_radius and near:
            return Action.STOP
        same = self._same_level(self._position, goal) is not None
        surface = None if same else self._surface_grid(PLAN_MARGIN)
        aim = self._level_aim(xz, g) if surface is None else None
        if aim is None and surface is None:  # no way on this floor: the stairs may still lead there
            surface = self._surface_grid(PLAN_MARGIN)
        if aim is None and surface is not None:
            aim = surface.next_waypoint(self._position, goal, SNAP_DISTANCE, LEVEL_TOLERANCE)
        if aim is None:
            return Action.STOP
        if np.linalg.norm(aim - xz) < 1e-9:
            aim = g
        desired = math.atan2(-(aim[0] - xz[0]), -(aim[1] - xz[1]))
        err = math.remainder(desired - self._yaw, 2 * math.pi)
        half = math.radians(self.config.actions.turn_deg) / 2 + 1e-9
        if abs(err) <= half:
            step = self._forward_vector()
            if near and dist < self.config.actions.forward_m and np.linalg.norm(xz + step - g) >= dist:
                return Action.STOP
            return Action.MOVE_FORWARD
        return Action.TURN_LEFT if err > 0 else Action.TURN_RIGHT

    def _level_aim(self, xz: np.ndarray, g: np.ndarray) -> np.ndarray | None:
        """The next corner toward ``g`` on the agent's level, planned with the safety margin."""
        plan = self._grid(float(self._position[1]), PLAN_MARGIN)
        start = plan.snap(xz, SNAP_DISTANCE)
        target = plan.snap(g, SNAP_DISTANCE)
        if start is None or target is None:
            return None
        return plan.next_waypoint(start, target, lookahead=self.config.actions.forward_m)

    # ------------------------------------------------------------------------------------------ render
    def render(self) -> Observation:
        return self.render_sparse() if self.config.render == "sparse" else self.render_full()

    def render_full(self, cull: bool = True) -> Observation:
        """The exact frame: every pixel centre's closest hit, rasterised (:mod:`pipeline.sim.raster`) from
        the triangles the camera can see (``cull``, :mod:`pipeline.sim.culling`), or from every triangle
        (the reference, bit for bit the same frame). :attr:`frame_cost` gets what the frame drew."""
        scene = self._require_scene()
        cam = self.config.camera
        eye, focal = self._eye(), self._focal()
        size = (cam.width, cam.height, focal)
        meshes = [(scene.render, "bvh")]
        if scene.sem_caster is not None:
            meshes.append((scene.semantic_mesh, "semantic_bvh"))
        hits, cost = [], {"triangles_drawn": 0}
        for mesh, bvh in meshes:
            if cull:
                hit, c = rasterize_culled(getattr(scene, bvh), eye, self._yaw, *size)
                cost = {k: cost.get(k, 0) + v for k, v in c.items()}
            else:
                hit = rasterize(mesh.vertices, mesh.faces, eye, self._yaw, *size)
                cost["triangles_drawn"] += len(mesh.faces)
            hits.append(hit)
        self.frame_cost = cost
        sem_prim = hits[1]["primID"] if len(hits) > 1 else None
        return self._observation(hits[0], sem_prim, (cam.height, cam.width), sparse=False)

    def render_raycast(self) -> Observation:
        """The exact frame by one embree ray per pixel centre: the reference :meth:`render_full` is checked
        against (``pipeline bench render``, tests)."""
        cam = self.config.camera
        return self._render_pixels(np.arange(cam.height), np.arange(cam.width), sparse=False)

    def render_sparse(self) -> Observation:
        cam = self.config.camera
        L, k = self.config.sparse_refinement, self.config.sparse_rays
        rows = _stratified(cam.height, L, k)
        cols = _stratified(cam.width, L, k)
        return self._render_pixels(rows, cols, sparse=True)

    def _focal(self) -> float:
        cam = self.config.camera
        return cam.width / (2.0 * math.tan(math.radians(cam.hfov_deg) / 2.0))

    def _eye(self) -> np.ndarray:
        return self._position + np.array([0.0, self.config.camera.sensor_height, 0.0])

    def _camera_rays(self, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Camera-frame ray components (x, y per ray; forward is -1) through pixel centres, cached."""
        cam = self.config.camera
        key = (cam, rows.tobytes(), cols.tobytes())
        if self._rays_key != key:
            f = self._focal()
            x = (cols + 0.5 - cam.width / 2.0) / f
            y = -(rows + 0.5 - cam.height / 2.0) / f
            gx, gy = np.meshgrid(x, y)
            self._rays = (gx.ravel(), gy.ravel(), np.empty((gx.size, 3), dtype=np.float32))
            self._rays_key = key
        return self._rays

    def _render_pixels(self, rows: np.ndarray, cols: np.ndarray, sparse: bool) -> Observation:
        """Cast one embree ray through the centre of every full-frame pixel (rows x cols)."""
        scene = self._require_scene()
        gx, gy, dirs = self._camera_rays(rows, cols)
        c, s = math.cos(self._yaw), math.sin(self._yaw)
        # Camera frame (x right, y up, looking along -z) rotated by yaw about +y.
        dirs[:, 0] = c * gx - s
        dirs[:, 1] = gy
        dirs[:, 2] = -s * gx - c
        origins = np.empty_like(dirs)
        origins[:] = self._eye().astype(np.float32)
        hit = scene.caster.run(origins, dirs)
        sem_prim = None if scene.sem_caster is None else scene.sem_caster.run(origins, dirs)["primID"]
        return self._observation(hit, sem_prim, (len(rows), len(cols)), sparse)

    def _observation(
        self, hit: dict[str, np.ndarray], sem_prim: np.ndarray | None, shape: tuple[int, int], sparse: bool
    ) -> Observation:
        """RGB, clipped z-depth and mpcat40 ids from per-pixel hits (``sem_prim``: the semantic mesh's
        triangle per pixel when it is not the render mesh)."""
        scene = self._require_scene()
        cam = self.config.camera
        prim = hit["primID"]
        n = len(prim)
        depth = np.zeros(n, dtype=np.float32)
        rgb = np.zeros((n, 3), dtype=np.uint8)
        sem = np.full(n, VOID, dtype=np.int32)
        flat, flat_rgb = scene.render.flat_faces
        shaded = np.zeros(n, dtype=np.bool_)
        _pixels_kernel(
            prim, hit["tfar"], prim if sem_prim is None else sem_prim, flat, flat_rgb, scene.face_category,
            depth, rgb, sem, shaded,
        )  # fmt: skip
        if shaded.any():  # textured or vertex-interpolated faces
            rgb[shaded] = scene.render.shade(prim[shaded], hit["u"][shaded], hit["v"][shaded])
        return Observation(
            rgb=rgb.reshape(*shape, 3),
            depth=clip_depth(depth.reshape(shape), cam),
            semantic=sem.reshape(shape),
            semantic_table=MPCAT40,
            sparse=sparse,
        )

    def close(self) -> None:
        self.scene = None
