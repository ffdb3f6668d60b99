"""A height-aware navigable surface for the mesh backend: what lets the agent take the stairs.

A :class:`~pipeline.sim.navmap.NavMap` is one floor seen from above, so a staircase is an obstacle in it.
A :class:`Surface` is the scene's walkable surface as a *layered* 2.5D grid (Recast's heightfield idea,
with habitat's navmesh defaults for VLN-CE agents: max climb 0.2 m, max slope 45 deg, agent height
1.5 m): every x-z cell holds up to :data:`MAX_LAYERS` walkable heights (a floor, a tread, the floor
above), each with enough head room and nothing in the agent's body slab, and a cell's layer is linked to
a neighbour's layer whose height is within the max climb. Stairs with risers of at most 0.2 m are thus
one connected surface with both floors.

Why a second structure instead of replacing the per-floor maps: single-floor navigation keeps its exact
visibility-graph geodesics and its numbers; the surface answers only what a floor map cannot (motion
onto and along stairs, is-navigable on stairs, distances between floors), and only in scenes where it
links floors (a connected surface rising more than :data:`FLOOR_LINK_RISE`). Its geodesics are Dijkstra
distances over (cell, layer) nodes with 16 neighbours (any-angle lengths within about 3%), and edge
lengths are 3D over heights smoothed across a tread, so a staircase costs its ramp length (as on
habitat's navmesh, whose stair polygons are ramps), not the run plus every riser.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import numba
import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from solnav.pipeline.sim.navmap import MAX_CLIMB, MAX_SLOPE_DEG, NAV_CELL, CastFn, grid_layout, multi_hits

MAX_LAYERS = 6
"""Walkable heights kept per cell (floors, treads, furniture tops, the floors above)."""
SWEEP_STEP = 0.1
"""Vertical spacing (m) of the horizontal rays that find walls, risers and door leaves in the body slab."""
SWEEP_BATCH = 16
"""Sweep heights cast together (bounds the memory of the marks on large scenes)."""
DOWN_RAYS = 65_536
"""Downward rays cast together (whole grid rows): bounds the memory of their hits on large scenes (a
three-floor 50 x 50 m house held 1.5 GiB of them at once)."""
MERGE = 0.02
"""Hits this close vertically are one surface (coincident faces of touching boxes)."""
FLOOR_LINK_RISE = 1.0
"""A connected walkable surface that rises more than this links floors (a few steps between rooms do not)."""
FLOOR_AREA = 2.0
"""A flat patch (m^2, heights within the max climb) this large is a floor: levels are made only there."""
SMOOTHING = 12
"""Neighbour-averaging passes over heights before edge lengths are measured (treads of up to ~0.3 m)."""
_DIRS = ((0, 1), (1, 0), (0, -1), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1))
"""8-neighbour offsets (dr, dc); the link arrays are indexed in this order."""
_KNIGHTS = (((0, 1), (1, 1)), ((1, 0), (1, 1)), ((0, -1), (1, -1)), ((1, 0), (1, -1)))
"""Knight moves (1, 2), (2, 1), (1, -2), (2, -1) as the two 8-neighbour steps that make them up; both
orders must link (undirected graph: one half of the 8 moves)."""


def _dir_table() -> np.ndarray:
    t = np.full((3, 3), -1, dtype=np.int64)
    for k, (dr, dc) in enumerate(_DIRS):
        t[dr + 1, dc + 1] = k
    return t


_DIR_TABLE = _dir_table()


@numba.njit(cache=True)
def _span_kernel(ray, y, walk, agent_height, merge, out):  # pragma: no cover - compiled
    """Walkable heights per ray from its hits sorted by (ray, descending y): a cluster of hits within
    ``merge`` is one surface; it is walkable when one of its hits is and the lowest hit of the cluster
    above it is more than ``agent_height`` higher. Writes at most ``out.shape[0]`` heights per ray."""
    n = ray.shape[0]
    i = 0
    while i < n:
        r = ray[i]
        above = np.inf
        count = 0
        while i < n and ray[i] == r:
            top = y[i]
            j = i
            w = False
            while j < n and ray[j] == r and top - y[j] <= merge:
                w = w or walk[j]
                j += 1
            if w and above - top > agent_height and count < out.shape[0]:
                out[count, r] = top
                count += 1
            above = y[j - 1]
            i = j


@numba.njit(cache=True)
def _walk_kernel(ok, links, table, ox, oz, cell, ax, az, layer, bx, bz, step):  # pragma: no cover
    """Follow segment a-b over linked cells from ``layer`` at a; (fraction travelled before the first
    unlinked or eroded cell, layer reached). Samples every ``step`` metres (at most a quarter cell)."""
    nl, h, w = ok.shape
    r = int(math.floor((az - oz) / cell))
    c = int(math.floor((ax - ox) / cell))
    if r < 0 or c < 0 or r >= h or c >= w or not ok[layer, r, c]:
        return 0.0, layer
    dx, dz = bx - ax, bz - az
    n = max(2, int(math.ceil(math.sqrt(dx * dx + dz * dz) / step)) + 1)
    last = 0.0
    for i in range(1, n):
        t = i / (n - 1)
        r2 = int(math.floor((az + t * dz - oz) / cell))
        c2 = int(math.floor((ax + t * dx - ox) / cell))
        if r2 != r or c2 != c:
            if r2 < 0 or c2 < 0 or r2 >= h or c2 >= w or abs(r2 - r) > 1 or abs(c2 - c) > 1:
                return last, layer
            l2 = links[table[r2 - r + 1, c2 - c + 1], layer, r, c]
            if l2 < 0 or not ok[l2, r2, c2]:
                return last, layer
            r, c, layer = r2, c2, l2
        last = t
    return 1.0, layer


@dataclass
class Surface:
    """Walkable heights per cell and layer, on the grid a level's NavMap of the same bounds uses."""

    origin: np.ndarray
    """(2,) world (x, z) of the corner of cell [0, 0]."""
    cell: float
    height: np.ndarray
    """float (layers, rows, cols): walkable surface heights ascending per cell, NaN where none."""
    max_climb: float = MAX_CLIMB
    eroded_by: float = 0.0
    """Clearance already in the surface (a habitat navmesh is baked for an agent radius)."""
    _grids: dict[float, SurfaceGrid] = field(default_factory=dict, repr=False, compare=False)

    @cached_property
    def links(self) -> np.ndarray:
        """int8 (8, layers, rows, cols): the neighbour's layer (in :data:`_DIRS` order) within the max
        climb, nearest in height, or -1."""
        h = self.height
        nl, rows, cols = h.shape
        out = np.full((8, nl, rows, cols), -1, dtype=np.int8)
        pad = np.pad(h, ((0, 0), (1, 1), (1, 1)), constant_values=np.nan)
        for k, (dr, dc) in enumerate(_DIRS):
            nb = pad[:, 1 + dr : 1 + dr + rows, 1 + dc : 1 + dc + cols]  # (L', R, C)
            for layer in range(nl):  # pairwise per layer: (R, C) temporaries even on large scenes
                best = np.full((rows, cols), np.inf)
                for other in range(nl):
                    diff = np.abs(h[layer] - nb[other])
                    better = (diff <= self.max_climb + 1e-9) & (diff < best)  # NaN compares False
                    best = np.where(better, diff, best)
                    out[k, layer][better] = other
        return out

    @cached_property
    def _components(self) -> tuple[np.ndarray, np.ndarray]:
        """(node index per (layer, row, col) or -1, connected-component label per node)."""
        walk = np.isfinite(self.height)
        index = np.full(walk.shape, -1, dtype=np.int64)
        index[walk] = np.arange(int(walk.sum()))
        src, dst = [], []
        for k in range(4):  # the 4 orthogonal links suffice for connectivity
            a, b = _link_pairs(self.links, walk, index, k)
            src.append(a)
            dst.append(b)
        n = int(walk.sum())
        # structure only: int32 indices and one-byte entries (a 50 x 50 m three-floor house has 13M links)
        s, d = np.concatenate(src).astype(np.int32), np.concatenate(dst).astype(np.int32)
        graph = csr_matrix((np.ones(len(s), dtype=np.int8), (s, d)), shape=(n, n))
        _, labels = connected_components(graph, directed=False)
        return index, labels

    @cached_property
    def _rises(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(lowest height, highest height, whether it links floors) per connected component."""
        index, labels = self._components
        n = int(labels.max()) + 1 if labels.size else 0
        lo, hi = np.full(n, np.inf), np.full(n, -np.inf)
        hs = self.height[index >= 0]
        np.minimum.at(lo, labels, hs)
        np.maximum.at(hi, labels, hs)
        return lo, hi, hi - lo > FLOOR_LINK_RISE

    @cached_property
    def links_floors(self) -> bool:
        """Whether some connected walkable surface rises more than :data:`FLOOR_LINK_RISE`."""
        return bool(self._rises[2].any())

    @cached_property
    def floor_heights(self) -> np.ndarray:
        """Heights of the floors that stairs link: where at least :data:`FLOOR_AREA` of a linking
        surface lies within +-5 cm (a tread or a landing is smaller, furniture tops link nothing); one
        height per group of such heights closer than the max climb, the most common one (to 1 cm)."""
        index, labels = self._components
        hs = np.sort(self.height[index >= 0][self._rises[2][labels]])
        u, count = np.unique(np.round(hs, 2), return_counts=True)
        area = (np.searchsorted(hs, u + 0.05, "right") - np.searchsorted(hs, u - 0.05)) * self.cell**2
        u, count = u[area >= FLOOR_AREA], count[area >= FLOOR_AREA]
        groups = np.split(np.arange(u.size), np.flatnonzero(np.diff(u) > self.max_climb) + 1)
        return np.array([float(u[g[np.argmax(count[g])]]) for g in groups if g.size])

    def on_stairs(self, y: float, tolerance: float) -> bool:
        """Whether height ``y`` is between the floors a linking surface joins and near none of them."""
        lo, hi, linking = self._rises
        between = bool(np.any(linking & (lo <= y) & (y <= hi)))
        return between and not bool(np.any(np.abs(self.floor_heights - y) <= tolerance))

    def eroded_for(self, radius: float) -> SurfaceGrid:
        """The surface eroded by ``radius`` (cached: its distance fields are reused across queries)."""
        key = round(radius, 6)
        if key not in self._grids:
            self._grids[key] = SurfaceGrid(self, radius)
        return self._grids[key]


def _link_pairs(
    links: np.ndarray, ok: np.ndarray, index: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """(node, neighbour node) index pairs joined by link ``k`` where both ends are in ``ok``."""
    nl, rows, cols = ok.shape
    dr, dc = _DIRS[k]
    ll, rr, cc = np.nonzero(ok & (links[k] >= 0))
    r2, c2 = rr + dr, cc + dc
    inside = (r2 >= 0) & (r2 < rows) & (c2 >= 0) & (c2 < cols)
    ll, rr, cc, r2, c2 = ll[inside], rr[inside], cc[inside], r2[inside], c2[inside]
    l2 = links[k][ll, rr, cc].astype(np.int64)
    both = ok[l2, r2, c2]
    return index[ll[both], rr[both], cc[both]], index[l2[both], r2[both], c2[both]]


def build_surface(
    cast: CastFn,
    bounds: tuple[np.ndarray, np.ndarray],
    agent_height: float,
    cell: float = NAV_CELL,
    max_climb: float = MAX_CLIMB,
    max_slope_deg: float = MAX_SLOPE_DEG,
) -> Surface:
    """Rasterise a mesh's walkable surface on every floor at once.

    Downward rays from above the scene record every surface per cell; a surface facing up within the
    max slope with head room above is a candidate height. Vertical faces (walls, risers, door leaves) are
    invisible to vertical rays, so horizontal rays swept along every row and column every
    :data:`SWEEP_STEP` metres of height mark the cells they cross at that height; a candidate is dropped
    when a marked height lies in its body slab (max climb to agent height above it), as the per-floor
    :func:`~pipeline.sim.navmap.build_navmap` does for one floor.
    """
    lo, hi = (np.asarray(b, dtype=np.float64) for b in bounds)
    origin, xs, zs = grid_layout(lo, hi, cell)
    rows, cols = len(zs), len(xs)
    spans = np.full((MAX_LAYERS, rows * cols), np.nan)
    band = max(1, DOWN_RAYS // cols)
    for r0 in range(0, rows, band):  # a band of rows at a time: every hit of a ray is held at once
        gx, gz = np.meshgrid(xs, zs[r0 : r0 + band])
        o = np.stack([gx.ravel(), np.full(gx.size, hi[1] + 1.0), gz.ravel()], axis=1)
        ray, pts, nrm = multi_hits(cast, o, np.array([0.0, -1.0, 0.0]))
        ny = np.abs(nrm[:, 1]) / np.maximum(np.linalg.norm(nrm, axis=1), 1e-12)
        walk = ny >= math.cos(math.radians(max_slope_deg)) - 1e-6
        order = np.lexsort((-pts[:, 1], ray))
        part = spans[:, r0 * cols : r0 * cols + gx.size]  # a view: the kernel fills spans
        _span_kernel(ray[order], pts[order, 1], walk[order], float(agent_height), MERGE, part)
    # float32 ray hits put a floor at y = 0 some 1e-7 m off; heights are kept to 0.1 mm (+ 0.0: no -0.0)
    spans = np.round(spans.reshape(MAX_LAYERS, rows, cols), 4) + 0.0

    sweeps = np.arange(lo[1] + max_climb, hi[1] + SWEEP_STEP, SWEEP_STEP)
    finite = np.isfinite(spans)
    h = np.where(finite, spans, 0.0)
    s0 = np.searchsorted(sweeps, h + max_climb + 0.05 - 1e-9)
    s1 = np.searchsorted(sweeps, h + agent_height - 0.05 + 1e-9)
    blocked = np.zeros(spans.shape, dtype=bool)
    for k0 in range(0, len(sweeps), SWEEP_BATCH):
        heights = sweeps[k0 : k0 + SWEEP_BATCH]
        marked = _sweep(cast, origin, cell, xs, zs, heights)
        for k in range(len(heights)):
            blocked |= marked[k][None] & (s0 <= k0 + k) & (k0 + k < s1)
    spans = np.sort(np.where(finite & ~blocked, spans, np.nan), axis=0)
    keep = np.isfinite(spans).any(axis=(1, 2))
    return Surface(origin, cell, spans[keep] if keep.any() else spans[:1], max_climb)


def _sweep(
    cast: CastFn, origin: np.ndarray, cell: float, xs: np.ndarray, zs: np.ndarray, heights: np.ndarray
) -> np.ndarray:
    """bool (heights, rows, cols): cells that horizontal rays along every row and column at each height
    hit something in (one batch of rays per direction)."""
    rows, cols = len(zs), len(xs)
    marked = np.zeros((len(heights), rows, cols), dtype=bool)
    for along_x in (True, False):  # rays along x, one per row; rays along z, one per column
        n = rows if along_x else cols
        ys, across = np.repeat(heights, n), np.tile(zs if along_x else xs, len(heights))
        start = np.full(ys.size, (origin[0] if along_x else origin[1]) - 1.0)
        orig = np.stack([start, ys, across] if along_x else [across, ys, start], axis=1)
        ray, p, _ = multi_hits(cast, orig, np.array([1.0, 0.0, 0.0] if along_x else [0.0, 0.0, 1.0]))
        c = np.floor((p[:, 0] - origin[0]) / cell).astype(np.int64)
        r = np.floor((p[:, 2] - origin[1]) / cell).astype(np.int64)
        ok = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
        marked[ray[ok] // n, r[ok], c[ok]] = True
    return marked


class SurfaceGrid:
    """A :class:`Surface` eroded by the agent radius (chessboard, over linked cells, like
    :class:`~pipeline.sim.navmap.NavGrid`), with point location, motion and geodesics."""

    def __init__(self, surface: Surface, radius: float):
        self.surface = surface
        self.cell = surface.cell
        self.origin = surface.origin
        self.height = surface.height
        links = surface.links
        ok = np.isfinite(surface.height)
        radius = max(float(radius) - surface.eroded_by, 0.0)
        need = int(math.ceil(radius / self.cell + 0.5 - 1e-9)) if radius > 0 else 1
        nl, rows, cols = ok.shape
        for _ in range(need - 1):
            pad = np.pad(ok, ((0, 0), (1, 1), (1, 1)), constant_values=False)
            keep = ok.copy()
            for k, (dr, dc) in enumerate(_DIRS):
                li = links[k].astype(np.int64)
                rr = np.arange(rows)[:, None] + 1 + dr
                cc = np.arange(cols)[None, :] + 1 + dc
                nb = pad[np.clip(li, 0, nl - 1), rr[None], cc[None]]
                keep &= (li >= 0) & nb
            ok = keep
        self.ok = ok
        """bool (layers, rows, cols): nodes the agent's disc fits on."""
        self._fields: dict[tuple[int, int, int], np.ndarray] = {}

    # ----------------------------------------------------------------------------------------- points
    def centre(self, node: tuple[int, int, int]) -> np.ndarray:
        """World (x, y, z) of a node: its cell centre at its surface height."""
        layer, r, c = node
        return np.array(
            [
                self.origin[0] + (c + 0.5) * self.cell,
                float(self.height[layer, r, c]),
                self.origin[1] + (r + 0.5) * self.cell,
            ]
        )

    def locate(self, p: np.ndarray, max_dy: float) -> tuple[int, int, int] | None:
        """The node under ``p`` (x, y, z) whose height is nearest ``p``'s y within ``max_dy``, or None."""
        c = math.floor((p[0] - self.origin[0]) / self.cell)
        r = math.floor((p[2] - self.origin[1]) / self.cell)
        nl, rows, cols = self.ok.shape
        if not (0 <= r < rows and 0 <= c < cols):
            return None
        dy = np.where(self.ok[:, r, c], np.abs(self.height[:, r, c] - p[1]), np.inf)
        layer = int(np.argmin(dy))
        return (layer, r, c) if dy[layer] <= max_dy else None

    def snap(self, p: np.ndarray, max_dist: float, max_dy: float) -> tuple[int, int, int] | None:
        """:meth:`locate`, else the nearest node (in x-z) within ``max_dist`` at a height within
        ``max_dy``."""
        node = self.locate(p, max_dy)
        if node is not None:
            return node
        k = int(math.ceil(max_dist / self.cell))
        c0 = math.floor((p[0] - self.origin[0]) / self.cell)
        r0 = math.floor((p[2] - self.origin[1]) / self.cell)
        nl, rows, cols = self.ok.shape
        ra, rb, ca, cb = max(r0 - k, 0), min(r0 + k + 1, rows), max(c0 - k, 0), min(c0 + k + 1, cols)
        if ra >= rb or ca >= cb:
            return None
        hs = self.height[:, ra:rb, ca:cb]
        cand = self.ok[:, ra:rb, ca:cb] & (np.abs(np.where(np.isfinite(hs), hs, np.inf) - p[1]) <= max_dy)
        ll, rr, cc = np.nonzero(cand)
        if ll.size == 0:
            return None
        x = self.origin[0] + (cc + ca + 0.5) * self.cell
        z = self.origin[1] + (rr + ra + 0.5) * self.cell
        d = np.hypot(x - p[0], z - p[2])
        j = int(np.argmin(d))
        return (int(ll[j]), int(rr[j] + ra), int(cc[j] + ca)) if d[j] <= max_dist else None

    def walk(
        self, a: np.ndarray, node: tuple[int, int, int], b: np.ndarray, step: float = 0.01
    ) -> tuple[float, int]:
        """(fraction of x-z segment a-b travelled over linked free nodes from ``node`` at a, layer
        reached)."""
        frac, layer = _walk_kernel(
            self.ok, self.surface.links, _DIR_TABLE, float(self.origin[0]), float(self.origin[1]), self.cell,
            float(a[0]), float(a[1]), int(node[0]), float(b[0]), float(b[1]), min(step, self.cell / 4),
        )  # fmt: skip
        return float(frac), int(layer)

    def reaches(self, a: np.ndarray, node: tuple[int, int, int], target: tuple[int, int, int]) -> bool:
        """Whether the straight x-z line from ``a`` (on ``node``) ends on ``target`` itself, not on another
        floor above or below its cell."""
        frac, layer = self.walk(a, node, self.centre(target)[[0, 2]])
        return frac >= 1.0 and layer == target[0]

    def height_after(self, a: np.ndarray, node: tuple[int, int, int], b: np.ndarray) -> float:
        """Surface height at x-z point ``b`` reached by walking from ``node`` at ``a``."""
        _, layer = self.walk(a, node, b)
        c = math.floor((b[0] - self.origin[0]) / self.cell)
        r = math.floor((b[1] - self.origin[1]) / self.cell)
        return float(self.height[layer, r, c])

    # -------------------------------------------------------------------------------------- geodesics
    @cached_property
    def _graph(self) -> tuple[csr_matrix, np.ndarray]:
        """(16-neighbour graph over the free nodes, 3D edge lengths over smoothed heights; node index)."""
        links, ok = self.surface.links, self.ok
        index = np.full(ok.shape, -1, dtype=np.int64)
        index[ok] = np.arange(int(ok.sum()))
        hs = _smoothed(self.height, links, ok)
        src, dst = [], []
        for k in range(8):
            a, b = _link_pairs(links, ok, index, k)
            src.append(a)
            dst.append(b)
        for s1, s2 in _KNIGHTS:
            a, b = _knight_pairs(links, ok, index, s1, s2)
            src.append(a)
            dst.append(b)
        s, d = np.concatenate(src), np.concatenate(dst)
        flat_h = hs[ok]
        ll, rr, cc = np.nonzero(ok)
        dxz = np.hypot(rr[s] - rr[d], cc[s] - cc[d]) * self.cell
        w = np.sqrt(dxz**2 + (flat_h[s] - flat_h[d]) ** 2)
        n = int(ok.sum())
        return csr_matrix((w, (s, d)), shape=(n, n)), index

    def field(self, goal: tuple[int, int, int]) -> np.ndarray:
        """(layers, rows, cols) geodesic distance of every node to ``goal`` (inf: unreachable or not free)."""
        if goal not in self._fields:
            graph, index = self._graph
            dist = dijkstra(graph, directed=False, indices=int(index[goal]))
            out = np.full(self.ok.shape, np.inf)
            out[self.ok] = dist
            if len(self._fields) > 16:
                self._fields.clear()
            self._fields[goal] = out
        return self._fields[goal]

    def distance(self, a: np.ndarray, b: np.ndarray, max_dist: float, max_dy: float) -> float:
        """Geodesic distance between 3D points (each snapped within ``max_dist``); inf if unreachable."""
        na, nb = self.snap(a, max_dist, max_dy), self.snap(b, max_dist, max_dy)
        if na is None or nb is None:
            return math.inf
        if na == nb:
            return float(np.linalg.norm(np.asarray(b) - np.asarray(a)))
        return float(self.field(nb)[na])

    def descend(
        self, start: tuple[int, int, int], goal: tuple[int, int, int], steps: int
    ) -> list[tuple[int, int, int]]:
        """Nodes met walking down the distance field from ``start`` toward ``goal`` (8-neighbour steps)."""
        field, links = self.field(goal), self.surface.links
        nl, rows, cols = self.ok.shape
        node, out = start, []
        for _ in range(steps):
            layer, r, c = node
            best, nxt = field[node], None
            for k, (dr, dc) in enumerate(_DIRS):
                l2 = int(links[k, layer, r, c])
                r2, c2 = r + dr, c + dc
                if l2 >= 0 and 0 <= r2 < rows and 0 <= c2 < cols and field[l2, r2, c2] < best:
                    best, nxt = field[l2, r2, c2], (l2, r2, c2)
            if nxt is None:
                break
            node = nxt
            out.append(node)
        return out

    def next_waypoint(
        self, p: np.ndarray, goal: np.ndarray, max_dist: float, max_dy: float
    ) -> np.ndarray | None:
        """The x-z point to head for from ``p`` toward ``goal`` (3D points), or None if unreachable: the
        farthest node within about 2 m down the distance field that ``p`` reaches in a straight line."""
        a, g = self.snap(p, max_dist, max_dy), self.snap(goal, max_dist, max_dy)
        if a is None or g is None or not np.isfinite(self.field(g)[a]):
            return None
        if a == g:
            return np.asarray(goal, dtype=np.float64)[[0, 2]]
        walk = self.descend(a, g, int(math.ceil(2.0 / self.cell)))
        own = self.locate(p, max_dy) == a
        start = np.asarray(p, dtype=np.float64)[[0, 2]] if own else self.centre(a)[[0, 2]]
        for node in reversed(walk):
            if self.reaches(start, a, node):
                return self.centre(node)[[0, 2]]
        return self.centre(walk[0])[[0, 2]] if walk else None

    def path(self, a: np.ndarray, b: np.ndarray, max_dist: float, max_dy: float) -> list[np.ndarray] | None:
        """3D polyline from ``a`` to ``b`` down the distance field, string-pulled (each vertex the farthest
        node reachable in a straight line), or None if unreachable."""
        na, nb = self.snap(a, max_dist, max_dy), self.snap(b, max_dist, max_dy)
        if na is None or nb is None or not np.isfinite(self.field(nb)[na]):
            return None
        nodes = [na, *self.descend(na, nb, self.ok.size)]
        out, i = [self.centre(na)], 0
        while i < len(nodes) - 1:
            here = self.centre(nodes[i])[[0, 2]]
            j = len(nodes) - 1
            while j > i + 1 and not self.reaches(here, nodes[i], nodes[j]):
                j -= 1
            i = j
            out.append(self.centre(nodes[i]))
        return out


def _knight_pairs(
    links: np.ndarray, ok: np.ndarray, index: np.ndarray, s1: tuple[int, int], s2: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Node pairs a knight move apart whose two 8-neighbour step orders (s1 then s2, s2 then s1) both
    link free nodes and reach the same layer."""
    nl, rows, cols = ok.shape

    def step(ll, rr, cc, d):
        k = _DIR_TABLE[d[0] + 1, d[1] + 1]
        r2, c2 = rr + d[0], cc + d[1]
        inside = (r2 >= 0) & (r2 < rows) & (c2 >= 0) & (c2 < cols)
        l2 = np.where(inside, links[k][ll, rr, cc], -1).astype(np.int64)
        r2, c2 = np.clip(r2, 0, rows - 1), np.clip(c2, 0, cols - 1)
        good = (l2 >= 0) & ok[np.clip(l2, 0, nl - 1), r2, c2]
        return np.where(good, l2, -1), r2, c2

    ll, rr, cc = np.nonzero(ok)
    la, ra, ca = step(ll, rr, cc, s1)
    la2, ra2, ca2 = step(np.maximum(la, 0), ra, ca, s2)
    la2 = np.where(la >= 0, la2, -1)
    lb, rb, cb = step(ll, rr, cc, s2)
    lb2, _, _ = step(np.maximum(lb, 0), rb, cb, s1)
    lb2 = np.where(lb >= 0, lb2, -1)
    good = (la2 >= 0) & (la2 == lb2)
    return index[ll[good], rr[good], cc[good]], index[la2[good], ra2[good], ca2[good]]


def _smoothed(height: np.ndarray, links: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Heights averaged :data:`SMOOTHING` times with their linked 4-neighbours (a staircase becomes its
    ramp; flat floors stay flat)."""
    nl, rows, cols = height.shape
    h = np.where(ok, height, 0.0)
    for _ in range(SMOOTHING):
        total, count = h.copy(), np.ones_like(h)
        pad = np.pad(h, ((0, 0), (1, 1), (1, 1)))
        okp = np.pad(ok, ((0, 0), (1, 1), (1, 1)))
        for k in range(4):
            dr, dc = _DIRS[k]
            li = links[k].astype(np.int64)
            rr = np.arange(rows)[:, None] + 1 + dr
            cc = np.arange(cols)[None, :] + 1 + dc
            sel = np.clip(li, 0, nl - 1)
            good = ok & (li >= 0) & okp[sel, rr[None], cc[None]]
            total += np.where(good, pad[sel, rr[None], cc[None]], 0.0)
            count += good
        h = np.where(ok, total / count, 0.0)
    return h
