"""A reader for the Recast/Detour ``.navmesh`` files that habitat-sim writes (``pathfinder.save_nav_mesh``;
MP3D scene datasets ship them), so the mesh backend can use habitat's own navigable polygons.

Layout (little-endian; found by reading habitat-sim 0.3.3's output against Detour's ``dtMeshHeader`` /
``dtPoly`` / ``dtPolyDetail`` structures, 32-bit poly refs, ``DT_NAVMESH_VERSION`` 7):

* set header: magic ``'MSET'``, version (1: Detour's sample format; 2: habitat-sim's, followed by its
  ``NavMeshSettings``: 13 floats and 4 bool bytes), tile count, ``dtNavMeshParams`` (origin, tile size,
  max tiles, max polys: 28 bytes);
* per tile: tile ref (uint32), data size (int32), then the tile: a 100-byte ``dtMeshHeader`` (magic
  ``'DNAV'``, version, x, y, layer, user id, poly / vert / link / detail-mesh / detail-vert / detail-tri /
  bv-node / off-mesh counts, off-mesh base; walkable height / radius / climb; bmin, bmax; bv quant
  factor), vertices (float32 x 3), polygons (32 bytes: first link, 6 vertex and 6 neighbour uint16,
  flags, vertex count, area and type), links (12 bytes), detail meshes (vert base, tri base, vert count,
  tri count; 12 bytes), detail vertices (float32 x 3), detail triangles (4 uint8), bv nodes (16 bytes),
  off-mesh connections (36 bytes).

Coordinates are habitat's world frame (y up). Detail triangles index the polygon's own vertices first,
then its detail vertices, and carry the exact surface heights. :func:`navmesh_navmap` rasterises one
floor level of them into a :class:`~pipeline.sim.navmap.NavMap`; :func:`navmesh_surface` rasterises
all of them, stair ramps included, into the layered surface that connects the levels.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numba
import numpy as np

from solnav.pipeline.errors import PipelineError
from solnav.pipeline.sim.navmap import MAX_CLIMB, NavMap
from solnav.pipeline.sim.surface import MAX_LAYERS, MERGE, Surface

SET_MAGIC = 0x4D534554  # 'MSET'
TILE_MAGIC = 0x444E4156  # 'DNAV'
TILE_VERSION = 7
SETTINGS_FIELDS = (
    "cell_size", "cell_height", "agent_height", "agent_radius", "agent_max_climb", "agent_max_slope",
    "region_min_size", "region_merge_size", "edge_max_len", "edge_max_error", "verts_per_poly",
    "detail_sample_dist", "detail_sample_max_error",
)  # fmt: skip
SETTINGS_FLAGS = (
    "filter_low_hanging_obstacles", "filter_ledge_spans", "filter_walkable_low_height_spans",
    "include_static_objects",
)  # fmt: skip
_POLY = np.dtype(
    [("first_link", "<u4"), ("verts", "<u2", 6), ("neis", "<u2", 6), ("flags", "<u2"), ("nverts", "u1"),
     ("area_type", "u1")]
)  # fmt: skip
_DETAIL = np.dtype(
    [("vert_base", "<u4"), ("tri_base", "<u4"), ("nverts", "u1"), ("ntris", "u1"), ("pad", "u2")]
)
_SIZES = {"link": 12, "bv": 16, "offmesh": 36}
POLY_GROUND = 0
"""A ground polygon (``area_type >> 6``); 1 marks an off-mesh connection."""


@dataclass
class NavMesh:
    """Navigable polygons (flattened over tiles) and their exact detail triangles."""

    path: Path
    vertices: np.ndarray
    """(V, 3) float64, every tile's polygon vertices."""
    polygons: list[np.ndarray]
    """Per ground polygon, the (n,) indices into ``vertices`` of its outline."""
    triangles: np.ndarray
    """(T, 3, 3) float64: the detail triangles' corners."""
    triangle_polygon: np.ndarray
    """(T,) int64: the polygon each detail triangle belongs to."""
    settings: dict[str, float | bool] = field(default_factory=dict)
    """habitat-sim's NavMeshSettings (version-2 files; empty for Detour's version 1)."""

    @property
    def area(self) -> float:
        """Surface area of the detail triangles (m^2)."""
        t = self.triangles
        return float(0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum())

    def surface_height(self, xz: np.ndarray, y: np.ndarray, max_dy: float = 0.5) -> np.ndarray:
        """(P,) height of the navmesh surface under each x-z point nearest to its ``y`` within
        ``max_dy`` (habitat's ``is_navigable`` tolerance), NaN where there is none."""
        p = np.atleast_2d(np.asarray(xz, dtype=np.float64))
        y = np.broadcast_to(np.asarray(y, dtype=np.float64), (len(p),))
        a, b, c = (self.triangles[:, i][:, [0, 2]] for i in range(3))
        out = np.full(len(p), np.nan)
        for i in range(len(p)):
            v0, v1, v2 = b - a, c - a, p[i] - a
            den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
            ok = np.abs(den) > 1e-12
            s = np.where(ok, (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / np.where(ok, den, 1), -1)
            t = np.where(ok, (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / np.where(ok, den, 1), -1)
            inside = ok & (s >= -1e-6) & (t >= -1e-6) & (s + t <= 1 + 1e-6)
            if inside.any():
                tri = self.triangles[inside]
                h = (
                    tri[:, 0, 1]
                    + s[inside] * (tri[:, 1, 1] - tri[:, 0, 1])
                    + t[inside] * (tri[:, 2, 1] - tri[:, 0, 1])
                )
                j = int(np.argmin(np.abs(h - y[i])))
                if abs(h[j] - y[i]) <= max_dy:
                    out[i] = h[j]
        return out


def _tile(data: bytes, path: Path, verts: list, polys: list, tris: list, owner: list) -> None:
    """Append one tile's ground polygons and detail triangles."""
    head = struct.unpack_from("<15i", data, 0)
    if head[0] != TILE_MAGIC or head[1] != TILE_VERSION:
        raise PipelineError(
            f"{path}: tile magic/version {head[0]:#x}/{head[1]}, expected 'DNAV'/{TILE_VERSION}"
        )
    npoly, nvert, nlink, ndmesh, ndvert, ndtri = head[6:12]
    off = 100
    v = np.frombuffer(data, "<f4", nvert * 3, off).reshape(-1, 3).astype(np.float64)
    off += nvert * 12
    poly = np.frombuffer(data, _POLY, npoly, off)
    off += npoly * _POLY.itemsize + nlink * _SIZES["link"]
    detail = np.frombuffer(data, _DETAIL, ndmesh, off)
    off += ndmesh * _DETAIL.itemsize
    dv = np.frombuffer(data, "<f4", ndvert * 3, off).reshape(-1, 3).astype(np.float64)
    off += ndvert * 12
    dt = np.frombuffer(data, "u1", ndtri * 4, off).reshape(-1, 4)
    base = sum(len(x) for x in verts)
    verts.append(v)
    for k in range(npoly):
        n = int(poly["nverts"][k])
        if int(poly["area_type"][k]) >> 6 != POLY_GROUND or k >= ndmesh:
            continue
        idx = poly["verts"][k][:n].astype(np.int64)
        pid = len(polys)
        polys.append(idx + base)
        d = detail[k]
        local = np.concatenate([v[idx], dv[int(d["vert_base"]) : int(d["vert_base"]) + int(d["nverts"])]])
        t = dt[int(d["tri_base"]) : int(d["tri_base"]) + int(d["ntris"]), :3].astype(np.int64)
        tris.append(local[t])
        owner.append(np.full(len(t), pid, dtype=np.int64))


def read_navmesh(path: Path) -> NavMesh:
    """Parse a Detour tiled ``.navmesh`` (habitat-sim's version 2, or Detour's sample version 1)."""
    path = Path(path)
    if not path.is_file():
        raise PipelineError(f"{path}: navmesh not found")
    b = path.read_bytes()
    try:
        magic, version, ntiles = struct.unpack_from("<3i", b, 0)
        if magic != SET_MAGIC or version not in (1, 2):
            raise PipelineError(f"{path}: not a Detour navmesh set (magic {magic:#x}, version {version})")
        off = 12 + 28
        settings: dict[str, float | bool] = {}
        if version == 2:
            values = struct.unpack_from("<13f4?", b, off)
            settings = dict(zip(SETTINGS_FIELDS + SETTINGS_FLAGS, values, strict=True))
            off += 56
        verts: list[np.ndarray] = []
        polys: list[np.ndarray] = []
        tris: list[np.ndarray] = []
        owner: list[np.ndarray] = []
        for _ in range(ntiles):
            _ref, size = struct.unpack_from("<Ii", b, off)
            off += 8
            if size <= 0 or off + size > len(b):
                raise PipelineError(f"{path}: tile of {size} bytes at offset {off} runs past the file end")
            _tile(b[off : off + size], path, verts, polys, tris, owner)
            off += size
    except struct.error as exc:
        raise PipelineError(f"{path}: truncated navmesh ({exc})") from None
    return NavMesh(
        path=path,
        vertices=np.concatenate(verts) if verts else np.zeros((0, 3)),
        polygons=polys,
        triangles=np.concatenate(tris) if tris else np.zeros((0, 3, 3)),
        triangle_polygon=np.concatenate(owner) if owner else np.zeros(0, dtype=np.int64),
        settings=settings,
    )


def navmesh_navmap(mesh: NavMesh, floor_y: float, cell: float, tolerance: float) -> NavMap:
    """The navmesh's polygons at one floor level as a navigability map: a cell is free when its centre
    lies on a detail triangle whose surface there is within ``tolerance`` of ``floor_y``. The map keeps
    the navmesh's own clearance (``eroded_by`` = its agent radius)."""
    tri = mesh.triangles
    level = tri[np.abs(tri[:, :, 1].mean(axis=1) - floor_y) <= tolerance]
    if len(level) == 0:
        raise PipelineError(f"{mesh.path}: no navmesh polygons within {tolerance} m of height {floor_y:.2f}")
    lo, hi = level[:, :, [0, 2]].min(axis=(0, 1)), level[:, :, [0, 2]].max(axis=(0, 1))
    origin = np.floor(lo / cell) * cell - cell
    cols, rows = (np.ceil((hi - origin) / cell).astype(int) + 2).tolist()
    free = np.zeros((rows, cols), dtype=bool)
    for t in level:
        xz = t[:, [0, 2]]
        c0, r0 = np.floor((xz.min(axis=0) - origin) / cell).astype(int)
        c1, r1 = np.ceil((xz.max(axis=0) - origin) / cell).astype(int)
        cc, rr = np.meshgrid(np.arange(c0, c1 + 1), np.arange(r0, r1 + 1))
        p = origin + (np.stack([cc.ravel(), rr.ravel()], axis=1) + 0.5) * cell
        a, b, c = xz
        d = [
            (q[0] - p[:, 0]) * (r[1] - p[:, 1]) - (q[1] - p[:, 1]) * (r[0] - p[:, 0])
            for q, r in ((a, b), (b, c), (c, a))
        ]
        d = np.stack(d)
        inside = np.all(d >= -1e-9, axis=0) | np.all(d <= 1e-9, axis=0)
        ok = inside & (rr.ravel() >= 0) & (rr.ravel() < rows) & (cc.ravel() >= 0) & (cc.ravel() < cols)
        free[rr.ravel()[ok], cc.ravel()[ok]] = True
    height = float(mesh.settings.get("agent_height", np.inf))
    radius = float(mesh.settings.get("agent_radius", 0.0))
    return NavMap(origin, cell, float(floor_y), height, free, eroded_by=radius)


@numba.njit(cache=True)
def _raster_kernel(tri, ox, oz, cell, merge, out):  # pragma: no cover - compiled
    """Write the height of every detail triangle (T, 3, 3) at each cell centre it covers into ``out``
    (layers, rows, cols; NaN = empty), ascending per cell; a height within ``merge`` of one already there
    is the same surface; past the last layer the highest heights are dropped (numba: a python loop over
    a real navmesh's tens of thousands of triangles takes seconds)."""
    nl, rows, cols = out.shape
    for k in range(tri.shape[0]):
        ax, ay, az = tri[k, 0, 0], tri[k, 0, 1], tri[k, 0, 2]
        bx, by, bz = tri[k, 1, 0], tri[k, 1, 1], tri[k, 1, 2]
        cx, cy, cz = tri[k, 2, 0], tri[k, 2, 1], tri[k, 2, 2]
        area2 = (bx - ax) * (cz - az) - (bz - az) * (cx - ax)
        if abs(area2) < 1e-12:
            continue
        c0 = max(int(math.floor((min(ax, bx, cx) - ox) / cell)), 0)
        c1 = min(int(math.ceil((max(ax, bx, cx) - ox) / cell)), cols - 1)
        r0 = max(int(math.floor((min(az, bz, cz) - oz) / cell)), 0)
        r1 = min(int(math.ceil((max(az, bz, cz) - oz) / cell)), rows - 1)
        for r in range(r0, r1 + 1):
            pz = oz + (r + 0.5) * cell
            for c in range(c0, c1 + 1):
                px = ox + (c + 0.5) * cell
                # Barycentric weights from the edge functions (twice the signed sub-triangle areas).
                wc = ((bx - ax) * (pz - az) - (bz - az) * (px - ax)) / area2
                wa = ((cx - bx) * (pz - bz) - (cz - bz) * (px - bx)) / area2
                wb = 1.0 - wa - wc
                if wa < -1e-9 or wb < -1e-9 or wc < -1e-9:
                    continue
                h = wa * ay + wb * by + wc * cy
                _insert(out, r, c, h, merge)


@numba.njit(cache=True)
def _insert(out, r, c, h, merge):  # pragma: no cover - compiled
    """Insert height ``h`` into cell (r, c)'s ascending layers unless one is within ``merge``."""
    nl = out.shape[0]
    pos = nl
    for i in range(nl):
        v = out[i, r, c]
        if v == v and abs(v - h) <= merge:  # v == v: not NaN
            return
        if pos == nl and (v != v or h < v):
            pos = i
    for i in range(nl - 1, pos, -1):
        out[i, r, c] = out[i - 1, r, c]
    if pos < nl:
        out[pos, r, c] = h


def navmesh_surface(mesh: NavMesh, cell: float) -> Surface:
    """The navmesh's detail triangles on every floor as one layered :class:`~pipeline.sim.surface.Surface`:
    a cell holds the surface height of each triangle over its centre (one per floor). Recast bakes
    stairs into ramp polygons joined to both floors, so the surface links them the way habitat's
    pathfinder does; the navmesh's own clearance is kept (``eroded_by`` = its agent radius)."""
    tri = mesh.triangles
    if len(tri) == 0:
        raise PipelineError(f"{mesh.path}: the navmesh has no polygons")
    lo, hi = tri[:, :, [0, 2]].min(axis=(0, 1)), tri[:, :, [0, 2]].max(axis=(0, 1))
    origin = np.floor(lo / cell) * cell - cell
    cols, rows = (np.ceil((hi - origin) / cell).astype(int) + 2).tolist()
    height = np.full((MAX_LAYERS, rows, cols), np.nan)
    _raster_kernel(np.ascontiguousarray(tri), float(origin[0]), float(origin[1]), cell, MERGE, height)
    used = np.isfinite(height).any(axis=(1, 2))
    height = np.round(height[: max(int(used.sum()), 1)], 4) + 0.0
    radius = float(mesh.settings.get("agent_radius", 0.0))
    climb = float(mesh.settings.get("agent_max_climb", MAX_CLIMB))
    return Surface(origin, cell, height, climb, eroded_by=radius)
