"""Navigability maps and geodesic distances for the mesh backend.

A :class:`NavMap` is a 2D grid over the world x-z plane at one floor height: a cell is *free* when the floor
is there (a surface no steeper than ``MAX_SLOPE_DEG``) and nothing occupies the agent's body slab above it
(from ``max_climb`` to the agent height). Stairs are obstacles in it; what joins floors is the layered
:class:`~pipeline.sim.surface.Surface`. It is built from the scene mesh by ray casting, so the same code
serves the synthetic demo and real MP3D stages (habitat-sim uses a Recast navmesh instead; ours is the
embedded equivalent).

A :class:`NavGrid` is a map eroded by the agent radius. The free region is the union of its cells'
squares; shortest paths in such a region bend only at convex obstacle corners, so geodesic distances
come from a visibility graph over those corners (exact up to the line-of-sight sampling, no 8-neighbour
grid bias). scipy has no any-angle planner, so the graph is built here and its shortest paths are
scipy's Dijkstra.
"""

from __future__ import annotations

import io
import math
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numba
import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra, shortest_path

from solnav.pipeline.errors import PipelineError

NAV_CELL = 0.05
"""Grid cell (metres)."""
MAX_CLIMB = 0.2
"""Obstacles lower than this above the floor do not block (habitat's navmesh agent_max_climb)."""
MAX_SLOPE_DEG = 45.0
"""Steeper surfaces are not floor (habitat's navmesh agent_max_slope)."""
FLOOR_TOLERANCE = 0.15
"""A downward ray hitting within this below the floor height counts as floor."""
MAX_GRAPH_NODES = 1000
"""Above this many obstacle corners (cluttered real scenes) an all-pairs visibility graph is too costly;
geodesics then come from a Dijkstra distance field on the 16-neighbour cell graph (any-angle paths
approximated within about 3%)."""
_NEIGHBOURS = ((0, 1), (1, 0), (1, 1), (1, -1), (1, 2), (2, 1), (2, -1), (1, -2))  # half of 16; undirected
_EPS = 1e-3  # corner nodes sit this fraction of a cell inside the free cell
_LOS_STEP = 0.25  # line-of-sight samples per cell length (4 samples a cell)


@numba.njit(cache=True)
def _los_kernel(ok, ox, oz, cell, a, b, out):  # pragma: no cover - compiled
    """Sample each segment every ``_LOS_STEP`` cells, stopping at the first blocked cell (numba: the
    early exit is what makes all-pairs visibility affordable; numpy would sample every segment fully)."""
    h, w = ok.shape
    for k in range(a.shape[0]):
        dx = b[k, 0] - a[k, 0]
        dz = b[k, 1] - a[k, 1]
        n = int(math.ceil(math.sqrt(dx * dx + dz * dz) / (cell * _LOS_STEP))) + 2
        good = True
        for i in range(n):
            t = i / (n - 1)
            c = int(math.floor((a[k, 0] + t * dx - ox) / cell)) + 1
            r = int(math.floor((a[k, 1] + t * dz - oz) / cell)) + 1
            if r < 0 or c < 0 or r >= h or c >= w or not ok[r, c]:
                good = False
                break
        out[k] = good


CastFn = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
"""(origins (n,3), directions (n,3)) -> (t (n,) with inf for a miss, hit normals (n,3))."""


@dataclass
class NavMap:
    origin: np.ndarray
    """(2,) world (x, z) of the corner of cell [0, 0]; row index follows z, column index follows x."""
    cell: float
    floor_y: float
    agent_height: float
    free: np.ndarray
    """bool (rows, cols): floor and an empty body slab, before erosion by the agent radius."""
    eroded_by: float = 0.0
    """Clearance already in ``free`` (a habitat navmesh is baked for an agent radius): erosion for an
    agent of radius r removes only r - eroded_by more."""

    def save(self, path: Path) -> None:
        """An ``.npz`` (loadable by ``np.load``) with fixed zip timestamps, so reruns are byte-identical."""
        arrays = {
            "origin": self.origin,
            "cell": np.float64(self.cell),
            "floor_y": np.float64(self.floor_y),
            "agent_height": np.float64(self.agent_height),
            "free": self.free,
        }
        with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for name, arr in arrays.items():
                buf = io.BytesIO()
                np.lib.format.write_array(buf, np.asarray(arr), allow_pickle=False)
                zf.writestr(
                    zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0)),
                    buf.getvalue(),
                    compress_type=zipfile.ZIP_DEFLATED,
                )

    @classmethod
    def load(cls, path: Path) -> NavMap:
        try:
            with np.load(path) as z:
                return cls(
                    origin=np.asarray(z["origin"], dtype=np.float64),
                    cell=float(z["cell"]),
                    floor_y=float(z["floor_y"]),
                    agent_height=float(z["agent_height"]),
                    free=np.asarray(z["free"], dtype=bool),
                )
        except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            raise PipelineError(f"{path}: not a navigability map: {exc}") from exc

    def eroded(self, radius: float) -> NavGrid:
        return NavGrid(self, radius)


def multi_hits(
    cast: CastFn, origins: np.ndarray, direction: np.ndarray, max_hits: int = 256
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every hit along parallel rays (the ray restarts just past each hit): (ray index (n,), hit points
    (n, 3), hit normals (n, 3))."""
    rays, hits, normals = [], [], []
    o = origins.copy()
    d = np.broadcast_to(direction, o.shape).copy()
    alive = np.arange(len(o))
    for _ in range(max_hits):
        if alive.size == 0:
            break
        t, n = cast(o[alive], d[alive])
        ok = np.isfinite(t)
        alive = alive[ok]
        p = o[alive] + d[alive] * t[ok, None]
        rays.append(alive)
        hits.append(p)
        normals.append(np.asarray(n, dtype=np.float64).reshape(-1, 3)[ok])
        o[alive] = p + d[alive] * 1e-4
    if not hits:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(rays), np.concatenate(hits), np.concatenate(normals)


def grid_layout(lo: np.ndarray, hi: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(origin (x, z) of cell [0, 0], cell-centre xs, cell-centre zs) of the grid over a scene's bounds,
    one cell of margin on the low side: the floor maps and the walkable surface share these cells."""
    origin = np.array([lo[0], lo[2]]) - cell
    cols = int(math.ceil((hi[0] - origin[0]) / cell)) + 1
    rows = int(math.ceil((hi[2] - origin[1]) / cell)) + 1
    return origin, origin[0] + (np.arange(cols) + 0.5) * cell, origin[1] + (np.arange(rows) + 0.5) * cell


def build_navmap(
    cast: CastFn,
    bounds: tuple[np.ndarray, np.ndarray],
    floor_y: float,
    agent_height: float,
    cell: float = NAV_CELL,
    sweeps: int = 6,
) -> NavMap:
    """Rasterise a mesh's navigable floor at ``floor_y``.

    Downward rays from the agent's head height find the floor (first hit near ``floor_y`` on a surface
    no steeper than ``MAX_SLOPE_DEG``) or an overhanging obstacle (first hit inside the body slab).
    Vertical surfaces are invisible to vertical rays, so horizontal rays swept along every grid row and
    column at ``sweeps`` heights in the slab mark each cell a wall, a door leaf or a chair back passes
    through.
    """
    lo, hi = (np.asarray(b, dtype=np.float64) for b in bounds)
    origin, xs, zs = grid_layout(lo, hi, cell)
    rows, cols = len(zs), len(xs)
    gx, gz = np.meshgrid(xs, zs)
    top = floor_y + agent_height
    o = np.stack([gx.ravel(), np.full(gx.size, top), gz.ravel()], axis=1)
    t, normal = cast(o, np.broadcast_to([0.0, -1.0, 0.0], o.shape).copy())
    hit_y = top - t
    normal = np.asarray(normal, dtype=np.float64).reshape(-1, 3)
    flat = (
        np.abs(normal[:, 1]) >= math.cos(math.radians(MAX_SLOPE_DEG)) * np.linalg.norm(normal, axis=1) - 1e-6
    )
    floor = (hit_y >= floor_y - FLOOR_TOLERANCE) & (hit_y <= floor_y + MAX_CLIMB) & flat
    free = floor.reshape(rows, cols)

    blocked = np.zeros_like(free)
    heights = floor_y + np.linspace(MAX_CLIMB + 0.05, agent_height - 0.05, sweeps)
    for h in heights:
        ro = np.stack([np.full(rows, origin[0] - 1.0), np.full(rows, h), zs], axis=1)
        co = np.stack([xs, np.full(cols, h), np.full(cols, origin[1] - 1.0)], axis=1)
        for orig, direction in ((ro, np.array([1.0, 0.0, 0.0])), (co, np.array([0.0, 0.0, 1.0]))):
            _, p, _ = multi_hits(cast, orig, direction)
            c = np.floor((p[:, 0] - origin[0]) / cell).astype(np.int64)
            r = np.floor((p[:, 2] - origin[1]) / cell).astype(np.int64)
            ok = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
            blocked[r[ok], c[ok]] = True
    return NavMap(origin, cell, float(floor_y), float(agent_height), free & ~blocked)


class NavGrid:
    """A :class:`NavMap` eroded by the agent radius, with collision checks and geodesic distances.

    Erosion uses the chessboard distance, so axis-aligned obstacles keep square corners (one graph node
    per corner instead of a staircase); a cell is kept when its centre is at least ``radius`` plus half
    a cell from every blocked cell's square.
    """

    def __init__(self, navmap: NavMap, radius: float):
        self.map = navmap
        self.radius = float(radius)
        self.cell = navmap.cell
        self.origin = navmap.origin
        padded = np.pad(navmap.free, 1, constant_values=False)
        radius = max(float(radius) - navmap.eroded_by, 0.0)
        need = int(math.ceil(radius / navmap.cell + 0.5 - 1e-9)) if radius > 0 else 1
        dist = ndimage.distance_transform_cdt(padded, metric="chessboard")
        self.ok_padded = dist >= need
        """bool (rows+2, cols+2): the eroded map with a blocked border (index = cell index + 1)."""
        self.ok = self.ok_padded[1:-1, 1:-1]
        self.max_nodes = MAX_GRAPH_NODES
        self._goal_cache: dict[tuple[float, float], tuple[np.ndarray, np.ndarray]] = {}
        self._field_cache: dict[tuple[float, float], np.ndarray] = {}

    # ---------------------------------------------------------------------------------------- lookups
    def cell_of(self, xz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xz = np.asarray(xz, dtype=np.float64)
        c = np.floor((xz[..., 0] - self.origin[0]) / self.cell).astype(np.int64)
        r = np.floor((xz[..., 1] - self.origin[1]) / self.cell).astype(np.int64)
        return r, c

    def free_at(self, xz: np.ndarray) -> np.ndarray:
        r, c = self.cell_of(xz)
        h, w = self.ok_padded.shape
        return self.ok_padded[np.clip(r + 1, 0, h - 1), np.clip(c + 1, 0, w - 1)]

    def free_point(self, x: float, z: float) -> bool:
        """:meth:`free_at` for one point without array overhead (eval samples maps point by point)."""
        h, w = self.ok_padded.shape
        c = math.floor((x - self.origin[0]) / self.cell) + 1
        r = math.floor((z - self.origin[1]) / self.cell) + 1
        return bool(self.ok_padded[min(max(r, 0), h - 1), min(max(c, 0), w - 1)])

    def los(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Line of sight between point pairs: bool (n,); every sample along a-b lies in a free cell."""
        a = np.atleast_2d(np.asarray(a, dtype=np.float64))
        b = np.atleast_2d(np.asarray(b, dtype=np.float64))
        a, b = np.broadcast_arrays(a, b)
        out = np.zeros(len(a), dtype=np.bool_)
        _los_kernel(
            self.ok_padded, float(self.origin[0]), float(self.origin[1]), self.cell,
            np.ascontiguousarray(a), np.ascontiguousarray(b), out,
        )  # fmt: skip
        return out

    def free_segment(self, a: np.ndarray, b: np.ndarray, step: float = 0.01) -> float:
        """Fraction in [0, 1] of segment a-b that can be travelled before entering a blocked cell."""
        n = max(2, int(math.ceil(np.linalg.norm(b - a) / step)) + 1)
        t = np.linspace(0.0, 1.0, n)
        ok = self.free_at(a[None, :] + t[:, None] * (b - a)[None, :])
        if ok.all():
            return 1.0
        first = int(np.argmin(ok))
        return float(t[first - 1]) if first > 0 else 0.0

    @cached_property
    def _nearest(self) -> tuple[np.ndarray, np.ndarray]:
        dist, idx = ndimage.distance_transform_edt(~self.ok, return_indices=True)
        return dist * self.cell, idx

    def snap(self, xz: np.ndarray, max_dist: float) -> np.ndarray | None:
        """The point itself if free, else the nearest free cell centre within ``max_dist`` (or None)."""
        xz = np.asarray(xz, dtype=np.float64)
        if self.free_at(xz):
            return xz
        r, c = self.cell_of(xz)
        h, w = self.ok.shape
        if not (0 <= r < h and 0 <= c < w):
            return None
        dist, idx = self._nearest
        if dist[r, c] > max_dist or not self.ok.any():
            return None
        rr, cc = idx[0][r, c], idx[1][r, c]
        return self.origin + (np.array([cc, rr]) + 0.5) * self.cell

    # --------------------------------------------------------------------------------- visibility graph
    @cached_property
    def nodes(self) -> np.ndarray:
        """(N, 2) convex corners of the free region: grid vertices with exactly one blocked cell of four,
        moved a hair into the diagonal free cell."""
        p = self.ok_padded
        q00, q01, q10, q11 = p[:-1, :-1], p[:-1, 1:], p[1:, :-1], p[1:, 1:]
        nb = (~q00).astype(int) + (~q01) + (~q10) + (~q11)
        corner = nb == 1
        rr, cc = np.nonzero(corner)
        # Vertex (rr, cc) of the padded grid is cell-vertex (rr - 1, cc - 1) + 1 of the original grid,
        # i.e. world origin + (cc, rr) * cell (the padding shift and the vertex offset cancel).
        base = self.origin + np.stack([cc, rr], axis=1) * self.cell
        # Push the node away from the blocked quadrant.
        bx = np.where(~q01[rr, cc] | ~q11[rr, cc], -1.0, 1.0)
        bz = np.where(~q10[rr, cc] | ~q11[rr, cc], -1.0, 1.0)
        return base + np.stack([bx, bz], axis=1) * (_EPS * self.cell)

    @cached_property
    def _graph(self) -> tuple[np.ndarray, np.ndarray]:
        """(edge weight matrix with inf for no edge, all-pairs shortest distances) over the nodes."""
        nodes = self.nodes
        n = len(nodes)
        w = np.full((n, n), np.inf)
        if n:
            i, j = np.triu_indices(n, k=1)
            vis = self.los(nodes[i], nodes[j])
            i, j = i[vis], j[vis]
            d = np.linalg.norm(nodes[i] - nodes[j], axis=1)
            w[i, j] = d
            w[j, i] = d
            np.fill_diagonal(w, 0.0)
            sparse = csr_matrix(
                (np.concatenate([d, d]), (np.concatenate([i, j]), np.concatenate([j, i]))), (n, n)
            )
            all_pairs = shortest_path(sparse, method="D", directed=False)
        else:
            all_pairs = w.copy()
        return w, all_pairs

    def _goal_field(self, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distance from each node to ``goal``, bool: node sees goal directly)."""
        key = (round(float(goal[0]), 6), round(float(goal[1]), 6))
        if key not in self._goal_cache:
            nodes = self.nodes
            _, all_pairs = self._graph
            if len(nodes) == 0:
                field = np.zeros(0)
                sees = np.zeros(0, dtype=bool)
            else:
                sees = self.los(nodes, goal[None, :])
                dg = np.linalg.norm(nodes - goal, axis=1)
                field = np.full(len(nodes), np.inf)
                if sees.any():
                    field = np.min(dg[sees][:, None] + all_pairs[sees], axis=0)
            if len(self._goal_cache) > 64:
                self._goal_cache.clear()
            self._goal_cache[key] = (field, sees)
        return self._goal_cache[key]

    def distance_to(self, p: np.ndarray, goal: np.ndarray) -> float:
        """Geodesic distance between two free points (x, z); inf if unreachable."""
        p = np.asarray(p, dtype=np.float64)
        goal = np.asarray(goal, dtype=np.float64)
        if self.los(p, goal)[0]:
            return float(np.linalg.norm(goal - p))
        if not self.uses_graph:
            r, c = self.cell_of(p)
            return float(self._cell_field(goal)[r, c])
        field, _ = self._goal_field(goal)
        if field.size == 0:
            return math.inf
        vis = self.los(np.broadcast_to(p, self.nodes.shape), self.nodes)
        if not vis.any():
            return math.inf
        return float(np.min(np.linalg.norm(self.nodes[vis] - p, axis=1) + field[vis]))

    def next_waypoint(self, p: np.ndarray, goal: np.ndarray, lookahead: float) -> np.ndarray | None:
        """The point to head for on the shortest path from ``p`` to ``goal`` (None if unreachable); a
        corner closer than ``lookahead`` is passed over for its successor when that is visible."""
        p = np.asarray(p, dtype=np.float64)
        goal = np.asarray(goal, dtype=np.float64)
        if self.los(p, goal)[0]:
            return goal
        if not self.uses_graph:
            walk = self._descend(p, goal, int(math.ceil(2.0 / self.cell)))
            if not walk:
                return None
            vis = self.los(np.broadcast_to(p, (len(walk), 2)), np.array(walk))
            return walk[int(np.flatnonzero(vis)[-1])] if vis.any() else walk[0]
        field, sees = self._goal_field(goal)
        nodes = self.nodes
        if field.size == 0:
            return None
        vis = self.los(np.broadcast_to(p, nodes.shape), nodes)
        cost = np.where(vis, np.linalg.norm(nodes - p, axis=1) + field, np.inf)
        j = int(np.argmin(cost))
        if not np.isfinite(cost[j]):
            return None
        if np.linalg.norm(nodes[j] - p) >= lookahead:
            return nodes[j]
        if sees[j] and abs(np.linalg.norm(nodes[j] - goal) - field[j]) < 1e-9:
            nxt = goal
        else:
            w, _ = self._graph
            k = int(np.argmin(w[j] + np.where(np.arange(len(nodes)) == j, np.inf, field)))
            nxt = nodes[k]
        return nxt if self.los(p, nxt)[0] else nodes[j]

    def shortest_path(self, a: np.ndarray, b: np.ndarray) -> list[np.ndarray] | None:
        """Polyline (x, z) points from ``a`` to ``b`` through corner nodes, or None if unreachable."""
        a = np.asarray(a, dtype=np.float64)
        b = np.asarray(b, dtype=np.float64)
        if self.los(a, b)[0]:
            return [a, b]
        if not self.uses_graph:
            return self._pulled_path(a, b)
        nodes = self.nodes
        n = len(nodes)
        if n == 0:
            return None
        w, _ = self._graph
        big = np.full((n + 2, n + 2), np.inf)
        big[:n, :n] = w
        for k, pt in ((n, a), (n + 1, b)):
            vis = self.los(np.broadcast_to(pt, nodes.shape), nodes)
            d = np.where(vis, np.linalg.norm(nodes - pt, axis=1), np.inf)
            big[k, :n] = d
            big[:n, k] = d
        big[~np.isfinite(big)] = 0.0  # csgraph: zero = no edge
        np.fill_diagonal(big, 0.0)
        dist, pred = dijkstra(csr_matrix(big), directed=False, indices=n, return_predecessors=True)
        if not np.isfinite(dist[n + 1]):
            return None
        path = [n + 1]
        while path[-1] != n:
            path.append(int(pred[path[-1]]))
        pts = np.concatenate([nodes, a[None], b[None]])
        return [pts[k] for k in reversed(path)]

    # ------------------------------------------------------------------- distance field (large maps)
    @property
    def uses_graph(self) -> bool:
        """Whether geodesics use the visibility graph (else the grid distance field)."""
        return len(self.nodes) <= self.max_nodes

    @cached_property
    def _cell_graph(self) -> csr_matrix:
        """Free cells joined to their 16-neighbourhood where the centre-to-centre segment is clear."""
        h, w = self.ok.shape
        idx = np.arange(h * w).reshape(h, w)
        rr, cc = np.nonzero(self.ok)
        src, dst, wts = [], [], []
        for dr, dc in _NEIGHBOURS:
            r2, c2 = rr + dr, cc + dc
            inside = (r2 < h) & (c2 >= 0) & (c2 < w)
            r1, c1, r2, c2 = rr[inside], cc[inside], r2[inside], c2[inside]
            both = self.ok[r2, c2]
            r1, c1, r2, c2 = r1[both], c1[both], r2[both], c2[both]
            a = self.origin + (np.stack([c1, r1], axis=1) + 0.5) * self.cell
            b = self.origin + (np.stack([c2, r2], axis=1) + 0.5) * self.cell
            clear = self.los(a, b)
            src.append(idx[r1[clear], c1[clear]])
            dst.append(idx[r2[clear], c2[clear]])
            wts.append(np.full(int(clear.sum()), math.hypot(dr, dc) * self.cell))
        s, d, wt = np.concatenate(src), np.concatenate(dst), np.concatenate(wts)
        return csr_matrix((wt, (s, d)), shape=(h * w, h * w))

    def _cell_field(self, goal: np.ndarray) -> np.ndarray:
        """(rows, cols) geodesic distance of every cell centre to ``goal``'s cell (inf: unreachable)."""
        key = (round(float(goal[0]), 6), round(float(goal[1]), 6))
        if key not in self._field_cache:
            r, c = self.cell_of(goal)
            h, w = self.ok.shape
            field = dijkstra(self._cell_graph, directed=False, indices=int(r) * w + int(c)).reshape(h, w)
            if len(self._field_cache) > 16:
                self._field_cache.clear()
            self._field_cache[key] = field
        return self._field_cache[key]

    def _descend(self, p: np.ndarray, goal: np.ndarray, steps: int) -> list[np.ndarray]:
        """Cell centres met walking down the distance field from ``p`` toward ``goal``."""
        field = self._cell_field(goal)
        h, w = field.shape
        r, c = (int(v) for v in self.cell_of(p))
        if not (0 <= r < h and 0 <= c < w) or not np.isfinite(field[r, c]):
            return []
        out = []
        for _ in range(steps):
            best = (field[r, c], r, c)
            for dr in (-1, 0, 1):
                for dc in (-1, 0, 1):
                    rr, cc = r + dr, c + dc
                    if 0 <= rr < h and 0 <= cc < w and field[rr, cc] < best[0]:
                        best = (field[rr, cc], rr, cc)
            if best[1:] == (r, c):
                break
            r, c = best[1], best[2]
            out.append(self.origin + (np.array([c, r]) + 0.5) * self.cell)
        return out

    def _pulled_path(self, a: np.ndarray, b: np.ndarray) -> list[np.ndarray] | None:
        """The descent from ``a`` to ``b``, string-pulled: each vertex is the farthest visible one."""
        walk = [a, *self._descend(a, b, self.ok.size), b]
        if len(walk) == 2 and not self.los(a, b)[0]:
            return None
        pts = np.array(walk)
        path, i = [a], 0
        while i < len(pts) - 1:
            vis = self.los(np.broadcast_to(pts[i], (len(pts) - i - 1, 2)), pts[i + 1 :])
            i = i + 1 + int(np.flatnonzero(vis)[-1]) if vis.any() else i + 1
            path.append(pts[i])
        return path
