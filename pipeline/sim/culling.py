"""Exact frames at Matterport scale: draw only the triangles the camera can see.

The rasteriser (:mod:`pipeline.sim.raster`) costs per triangle, so a house of a million triangles would
cost a million triangle setups a frame although a frame sees a few rooms. :class:`MeshBVH` groups the
triangles into a bounding volume hierarchy; :func:`rasterize_culled` walks it nearest child first and
skips a node whose box is behind the eye, off screen, or *occluded*: every pixel its screen rectangle
covers already holds a hit nearer than the nearest point of the box. What is drawn first (the room the
camera stands in, its walls) hides the rest of the house, so the cost of a frame follows what it shows.

The frame is bit for bit the one :func:`pipeline.sim.raster.rasterize` draws from every triangle: a pixel
keeps the hit with the smallest (depth, triangle index), which does not depend on the order triangles
are drawn in, and a skipped node holds no triangle that could win a pixel (its nearest point is behind
every pixel it could cover, by a margin far above rounding). The occlusion test reads a per-tile
farthest depth (tiles of :data:`~pipeline.sim.raster.TILE` pixels, recomputed when drawing changed them)
where a tile lies inside the rectangle and the pixels themselves on its border.

Why hand-written: embree (``embreex``) has no coherent-camera or occlusion-culling API, and an OpenGL
rasteriser needs a GL context (none on a headless CPU-only machine); this keeps the mesh backend a pure
pip install. The hierarchy is a linear BVH (Lauterbach et al.'s LBVH): triangles sorted by the Morton
code of their centroid, ranges split where the codes' highest differing bit changes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from solnav.pipeline.sim.raster import NEAR, TILE, _raster_triangle

LEAF = 16
"""Triangles per leaf of the hierarchy at most (fewer leaves drawn in vain vs more nodes to test)."""
_BITS = 21
"""Morton code bits per axis (63 bits in all)."""


@numba.njit(cache=True)
def _spread(v):  # noqa: ANN001  # pragma: no cover - compiled
    """The 21 low bits of ``v`` spread to every third bit of a 63-bit code."""
    v &= 0x1FFFFF
    v = (v | (v << 32)) & 0x1F00000000FFFF
    v = (v | (v << 16)) & 0x1F0000FF0000FF
    v = (v | (v << 8)) & 0x100F00F00F00F00F
    v = (v | (v << 4)) & 0x10C30C30C30C30C3
    v = (v | (v << 2)) & 0x1249249249249249
    return v


@numba.njit(cache=True)
def _morton(q):  # noqa: ANN001  # pragma: no cover - compiled
    out = np.empty(q.shape[0], dtype=np.int64)
    for i in range(q.shape[0]):
        out[i] = (_spread(q[i, 0]) << 2) | (_spread(q[i, 1]) << 1) | _spread(q[i, 2])
    return out


@numba.njit(cache=True)
def _split(codes, a, b):  # noqa: ANN001  # pragma: no cover - compiled
    """Where [a, b) splits: the first index whose code differs from ``codes[a]`` in the highest bit in
    which ``codes[a]`` and ``codes[b - 1]`` differ, kept within the middle three quarters (balance)."""
    lo, hi = a + (b - a) // 8 + 1, b - (b - a) // 8 - 1
    x = codes[a] ^ codes[b - 1]
    if x == 0:
        return (a + b) // 2
    bit = 62
    while not (x >> bit) & 1:
        bit -= 1
    first, last = a, b - 1  # binary search: the first index with that bit set
    while first < last:
        mid = (first + last) // 2
        if (codes[mid] >> bit) & 1:
            last = mid
        else:
            first = mid + 1
    return min(max(first, lo), hi)


@numba.njit(cache=True)
def _build(codes, tris, leaf):  # noqa: ANN001  # pragma: no cover - compiled
    """Nodes of the hierarchy over Morton-sorted ``tris``: (lo, hi, left child or -1, right child,
    first triangle, triangle count), children after their parent."""
    n = codes.shape[0]
    cap = 16 * (n // max(leaf, 1)) + 16
    lo = np.empty((cap, 3))
    hi = np.empty((cap, 3))
    left = np.full(cap, -1, dtype=np.int64)
    right = np.full(cap, -1, dtype=np.int64)
    first = np.zeros(cap, dtype=np.int64)
    count = np.zeros(cap, dtype=np.int64)
    stack = np.empty((256, 3), dtype=np.int64)
    stack[0, 0], stack[0, 1], stack[0, 2] = 0, 0, n
    top, used = 1, 1
    while top:
        top -= 1
        node, a, b = stack[top, 0], stack[top, 1], stack[top, 2]
        first[node], count[node] = a, b - a
        if b - a <= leaf:
            continue
        m = _split(codes, a, b)
        left[node], right[node] = used, used + 1
        stack[top, 0], stack[top, 1], stack[top, 2] = used, a, m
        stack[top + 1, 0], stack[top + 1, 1], stack[top + 1, 2] = used + 1, m, b
        top += 2
        used += 2
    for node in range(used - 1, -1, -1):  # boxes bottom-up: children have larger indices
        if left[node] < 0:
            for q in range(3):
                lo[node, q], hi[node, q] = np.inf, -np.inf
            for t in range(first[node], first[node] + count[node]):
                for j in range(3):
                    for q in range(3):
                        lo[node, q] = min(lo[node, q], tris[t, j, q])
                        hi[node, q] = max(hi[node, q], tris[t, j, q])
        else:
            for q in range(3):
                lo[node, q] = min(lo[left[node], q], lo[right[node], q])
                hi[node, q] = max(hi[left[node], q], hi[right[node], q])
    return lo[:used], hi[:used], left[:used], right[:used], first[:used], count[:used]


@numba.njit(cache=True)
def _box_rect(lo, hi, eye, c, s, f, cw, ch, width, height):  # noqa: ANN001  # pragma: no cover
    """(nearest z-depth, r0, r1, c0, c1) of an axis-aligned box on screen; r1 < r0: the box is wholly
    behind the near plane or off screen. A box reaching behind the near plane gets the whole screen at
    z-depth 0 (never occluded)."""
    zmin = np.inf
    cmin = rmin = np.inf
    cmax = rmax = -np.inf
    behind = 0
    for i in range(8):
        x = (hi[0] if i & 1 else lo[0]) - eye[0]
        y = (hi[1] if i & 2 else lo[1]) - eye[1]
        z = (hi[2] if i & 4 else lo[2]) - eye[2]
        zd = -(s * x + c * z)  # z-depth: distance along the optical axis
        if zd < NEAR:
            behind += 1
            continue
        zmin = min(zmin, zd)
        cc = (c * x - s * z) / zd * f + cw
        rr = -y / zd * f + ch
        cmin, cmax, rmin, rmax = min(cmin, cc), max(cmax, cc), min(rmin, rr), max(rmax, rr)
    if behind == 8:
        return np.inf, 0, -1, 0, -1
    if behind > 0:
        return 0.0, 0, height - 1, 0, width - 1
    c0, c1 = max(int(math.floor(cmin)) - 1, 0), min(int(math.ceil(cmax)) + 1, width - 1)
    r0, r1 = max(int(math.floor(rmin)) - 1, 0), min(int(math.ceil(rmax)) + 1, height - 1)
    if c1 < c0 or r1 < r0:
        return np.inf, 0, -1, 0, -1
    return zmin, r0, r1, c0, c1


@numba.njit(cache=True)
def _tile_max(depth, tmax, dirty, t, tiles_x, width, height):  # noqa: ANN001  # pragma: no cover
    """The farthest depth in tile ``t``, recomputed if drawing changed the tile since it was last read."""
    if dirty[t]:
        r0, c0 = (t // tiles_x) * TILE, (t % tiles_x) * TILE
        m = 0.0
        for r in range(r0, min(r0 + TILE, height)):
            for col in range(c0, min(c0 + TILE, width)):
                m = max(m, depth[r * width + col])
        tmax[t], dirty[t] = m, False
    return tmax[t]


@numba.njit(cache=True)
def _occluded(depth, tmax, dirty, tiles_x, width, height, r0, r1, c0, c1, zmin):  # noqa: ANN001  # pragma: no cover
    """Whether every pixel of the rectangle already holds a hit nearer than ``zmin`` (less a margin far
    above rounding), so nothing at ``zmin`` or beyond can win one of them, ties included."""
    limit = zmin * (1.0 - 1e-9) - 1e-9
    for tr in range(r0 // TILE, r1 // TILE + 1):
        for tc in range(c0 // TILE, c1 // TILE + 1):
            t = tr * tiles_x + tc
            if _tile_max(depth, tmax, dirty, t, tiles_x, width, height) < limit:
                continue  # the whole tile is nearer
            pr0, pc0 = tr * TILE, tc * TILE
            pr1, pc1 = min(pr0 + TILE, height) - 1, min(pc0 + TILE, width) - 1
            if r0 <= pr0 and pr1 <= r1 and c0 <= pc0 and pc1 <= c1:
                return False  # a tile inside the rectangle has a farther pixel
            for r in range(max(r0, pr0), min(r1, pr1) + 1):
                for col in range(max(c0, pc0), min(c1, pc1) + 1):
                    if depth[r * width + col] >= limit:
                        return False
    return True


@numba.njit(cache=True)
def culled_kernel(  # noqa: ANN001  # pragma: no cover - compiled
    tris, ids, lo, hi, left, right, first, count, eye, c, s, width, height, f, prim, depth, bu, bv, stats
):
    """The hits of :func:`pipeline.sim.raster.raster_kernel` over the triangles of the nodes that can
    contribute (module docstring). ``stats`` gets (nodes tested, leaves drawn, triangles drawn)."""
    cw, ch = width / 2.0 - 0.5, height / 2.0 - 0.5
    for i in range(width * height):
        prim[i] = -1
        depth[i] = np.inf
    tiles_x = (width + TILE - 1) // TILE
    ntiles = tiles_x * ((height + TILE - 1) // TILE)
    tmax = np.full(ntiles, np.inf)
    dirty = np.zeros(ntiles, dtype=np.bool_)
    p = np.empty((3, 3))
    stack = np.empty(512, dtype=np.int64)
    stack[0], top = 0, 1
    tested = leaves = drawn = 0
    while top:
        top -= 1
        node = stack[top]
        tested += 1
        zmin, r0, r1, c0, c1 = _box_rect(lo[node], hi[node], eye, c, s, f, cw, ch, width, height)
        if r1 < r0 or _occluded(depth, tmax, dirty, tiles_x, width, height, r0, r1, c0, c1, zmin):
            continue
        a, b = left[node], right[node]
        if a >= 0:  # push the farther child first: the nearer is drawn first and may hide it
            da = _centre_distance(lo[a], hi[a], eye)
            db = _centre_distance(lo[b], hi[b], eye)
            near, far = (a, b) if da <= db else (b, a)
            stack[top], stack[top + 1] = far, near
            top += 2
            continue
        leaves += 1
        for t in range(first[node], first[node] + count[node]):
            for j in range(3):  # camera_frame's arithmetic, operation for operation
                dx = tris[t, j, 0] - eye[0]
                dy = tris[t, j, 1] - eye[1]
                dz = tris[t, j, 2] - eye[2]
                p[j, 0] = c * dx - s * dz
                p[j, 1] = dy
                p[j, 2] = s * dx + c * dz
            _raster_triangle(p, ids[t], width, height, f, cw, ch, prim, depth, bu, bv, dirty, tiles_x)
        drawn += count[node]
    stats[0], stats[1], stats[2] = tested, leaves, drawn


@numba.njit(cache=True)
def _centre_distance(lo, hi, eye):  # noqa: ANN001  # pragma: no cover - compiled
    d = 0.0
    for q in range(3):
        x = 0.5 * (lo[q] + hi[q]) - eye[q]
        d += x * x
    return d


@dataclass(frozen=True)
class MeshBVH:
    """A triangle mesh's bounding volume hierarchy for :func:`rasterize_culled`."""

    tris: np.ndarray
    """(F, 3, 3) float64 world vertices in Morton order of their centroids."""
    ids: np.ndarray
    """(F,) int64 index of each triangle in the mesh."""
    lo: np.ndarray
    """(N, 3) node box minimum (node 0 is the root)."""
    hi: np.ndarray
    left: np.ndarray
    """(N,) int64 children of a node, -1 for a leaf."""
    right: np.ndarray
    first: np.ndarray
    """(N,) int64 a node's triangles are ``tris[first:first + count]``."""
    count: np.ndarray

    @classmethod
    def build(cls, vertices: np.ndarray, faces: np.ndarray, leaf: int = LEAF) -> MeshBVH:
        tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces, dtype=np.int64)]
        cent = tri.mean(axis=1)
        lo, hi = cent.min(axis=0), cent.max(axis=0)
        scale = ((1 << _BITS) - 1) / np.maximum(hi - lo, 1e-9)
        q = np.clip(((cent - lo) * scale).astype(np.int64), 0, (1 << _BITS) - 1)
        codes = _morton(q)
        order = np.argsort(codes, kind="stable")
        tri = np.ascontiguousarray(tri[order])
        nodes = _build(np.ascontiguousarray(codes[order]), tri, leaf)
        return cls(tri, order.astype(np.int64), *nodes)


def rasterize_culled(
    bvh: MeshBVH, eye: np.ndarray, yaw: float, width: int, height: int, focal: float
) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    """:func:`pipeline.sim.raster.rasterize`'s hits, bit for bit, drawing only the triangles of the
    hierarchy's nodes the camera can see; and what the frame cost (nodes tested, leaves and triangles
    drawn)."""
    n = width * height
    prim = np.empty(n, dtype=np.int32)
    depth = np.empty(n, dtype=np.float64)
    bu = np.zeros(n, dtype=np.float64)
    bv = np.zeros(n, dtype=np.float64)
    stats = np.zeros(3, dtype=np.int64)
    culled_kernel(
        bvh.tris, bvh.ids, bvh.lo, bvh.hi, bvh.left, bvh.right, bvh.first, bvh.count,
        np.asarray(eye, dtype=np.float64), math.cos(yaw), math.sin(yaw), width, height, float(focal),
        prim, depth, bu, bv, stats,
    )  # fmt: skip
    cost = {"nodes_tested": int(stats[0]), "leaves_drawn": int(stats[1]), "triangles_drawn": int(stats[2])}
    return {"primID": prim, "tfar": depth, "u": bu, "v": bv}, cost
