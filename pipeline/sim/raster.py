"""Exact full frames for the mesh backend by rasterisation: every pixel centre, no ray-tracing overhead.

A camera frame is the one query where every ray leaves the same point through a regular pixel grid, so
the closest hit per pixel is cheaper to find triangle by triangle than ray by ray: project each triangle,
visit only the pixel centres inside its screen bounding box, and keep the nearest hit per pixel (a depth
buffer). The per-pixel test is the Moeller-Trumbore ray/triangle intersection with the eye as origin;
with the origin fixed, its determinant and barycentric numerators are linear in the ray direction, so a
pixel costs three dot products. The result is embree's output for the same rays (triangle id, z-depth
``t`` along a ray with unit forward component, barycentrics ``u, v`` of vertices 1 and 2) in float64
instead of float32, so the colour lookup, the semantic table and the grid extractor are shared with the
ray caster.

Why not a library: habitat-sim and OpenGL need a GL context (none on a headless CPU-only machine without
EGL/OSMesa packages), and embree has no coherent-camera API in ``embreex``; a numba kernel keeps the mesh
backend a pure pip install. ``pipeline bench render`` compares it with per-pixel ray casting.
"""

from __future__ import annotations

import math

import numba
import numpy as np

NEAR = 1e-4
"""Triangles are clipped at this distance in front of the eye before their bounding box is taken (hits
closer than this are not rendered; the agent's radius keeps every surface farther)."""
TILE = 8
"""Side (pixels) of the screen tiles whose farthest depth the culled renderer keeps (:mod:`culling`)."""


@numba.njit(cache=True)
def _clipped_bbox(p, near, f, cw, ch, width, height):  # noqa: ANN001  # pragma: no cover - compiled
    """Pixel-index bounding box (r0, r1, c0, c1), inclusive, of the part of triangle ``p`` (3x3, camera
    frame) in front of the near plane; r1 < r0 when nothing of it is in front or on screen."""
    cmin = rmin = 1e30
    cmax = rmax = -1e30
    for i in range(3):
        a = p[i]
        b = p[(i + 1) % 3]
        za, zb = -a[2], -b[2]
        if za >= near:  # vertex a in front: project it
            cc = a[0] / za * f + cw
            rr = -a[1] / za * f + ch
            cmin, cmax, rmin, rmax = min(cmin, cc), max(cmax, cc), min(rmin, rr), max(rmax, rr)
        if (za >= near) != (zb >= near):  # the edge crosses the near plane: project the crossing
            s = (near - za) / (zb - za)
            x = a[0] + s * (b[0] - a[0])
            y = a[1] + s * (b[1] - a[1])
            cc = x / near * f + cw
            rr = -y / near * f + ch
            cmin, cmax, rmin, rmax = min(cmin, cc), max(cmax, cc), min(rmin, rr), max(rmax, rr)
    if cmax < cmin:
        return 0, -1, 0, -1
    # One pixel of slack on each side: the exact ray test below decides, the box only has to contain.
    c0 = max(int(math.floor(cmin)) - 1, 0)
    c1 = min(int(math.ceil(cmax)) + 1, width - 1)
    r0 = max(int(math.floor(rmin)) - 1, 0)
    r1 = min(int(math.ceil(rmax)) + 1, height - 1)
    return r0, r1, c0, c1


@numba.njit(cache=True)
def _span(a, b, lo, hi):  # noqa: ANN001  # pragma: no cover - compiled
    """Narrow [lo, hi] to the x where a * x + b >= 0."""
    if a > 0.0:
        lo = max(lo, -b / a)
    elif a < 0.0:
        hi = min(hi, -b / a)
    elif b < 0.0:
        hi = lo - 1.0
    return lo, hi


@numba.njit(cache=True)
def _raster_triangle(p, k, width, height, f, cw, ch, prim, depth, bu, bv, dirty, tiles_x):  # noqa: ANN001  # pragma: no cover
    """Depth-test triangle ``k`` (camera-frame vertices ``p``, 3x3) at every pixel centre it covers, and
    mark the :data:`TILE` x :data:`TILE` tiles whose depths it changed in ``dirty`` (``tiles_x`` tiles a
    row; an empty ``dirty`` marks nothing).

    A pixel takes the hit with the smallest (t, k): the nearest, and on an exact tie the lowest triangle
    index, whatever order the triangles come in (the order the full loop visits them in gives the same).
    A ray hits with t > 0 exactly when the three barycentric numerators and ``det - u - v`` share the
    sign of ``t``'s numerator; each is linear in the ray's x on a pixel row, so a row's covered columns
    are an interval (solved, widened by a pixel, then each pixel tested exactly)."""
    r0, r1, c0, c1 = _clipped_bbox(p, NEAR, f, cw, ch, width, height)
    if r1 < r0 or c1 < c0:
        return
    e1x, e1y, e1z = p[1, 0] - p[0, 0], p[1, 1] - p[0, 1], p[1, 2] - p[0, 2]
    e2x, e2y, e2z = p[2, 0] - p[0, 0], p[2, 1] - p[0, 1], p[2, 2] - p[0, 2]
    tx, ty, tz = -p[0, 0], -p[0, 1], -p[0, 2]
    # det = D.(e2 x e1), u = D.(e2 x T) / det, v = D.(T x e1) / det, t = e2.(T x e1) / det.
    ax, ay, az = e2y * e1z - e2z * e1y, e2z * e1x - e2x * e1z, e2x * e1y - e2y * e1x
    bx, by, bz = e2y * tz - e2z * ty, e2z * tx - e2x * tz, e2x * ty - e2y * tx
    qx, qy, qz = ty * e1z - tz * e1y, tz * e1x - tx * e1z, tx * e1y - ty * e1x
    tn = e2x * qx + e2y * qy + e2z * qz
    if tn == 0.0:  # the triangle's plane passes through the eye: seen edge-on
        return
    sg = 1.0 if tn > 0.0 else -1.0
    for r in range(r0, r1 + 1):
        y = -(r - ch) / f
        # Per row, in x: det = ax x + dr, un = bx x + ur, vn = qx x + vr (D = (x, y, -1)).
        dr, ur, vr = ay * y - az, by * y - bz, qy * y - qz
        lo, hi = (c0 - cw) / f, (c1 - cw) / f
        lo, hi = _span(sg * bx, sg * ur, lo, hi)
        lo, hi = _span(sg * qx, sg * vr, lo, hi)
        lo, hi = _span(sg * (ax - bx - qx), sg * (dr - ur - vr), lo, hi)
        if hi < lo:
            continue
        ca = max(int(math.floor(lo * f + cw)) - 1, c0)
        cb = min(int(math.ceil(hi * f + cw)) + 1, c1)
        for c in range(ca, cb + 1):
            x = (c - cw) / f
            det = ax * x + dr
            if det == 0.0:
                continue
            inv = 1.0 / det
            t = tn * inv
            idx = r * width + c
            if t <= 0.0 or t > depth[idx] or (t == depth[idx] and k >= prim[idx]):
                continue
            u = (bx * x + ur) * inv
            v = (qx * x + vr) * inv
            if u < 0.0 or v < 0.0 or u + v > 1.0:
                continue
            depth[idx] = t
            prim[idx] = k
            bu[idx] = u
            bv[idx] = v
            if dirty.size:
                dirty[(r // TILE) * tiles_x + c // TILE] = True


@numba.njit(cache=True)
def raster_kernel(verts, faces, width, height, f, prim, depth, bu, bv):  # noqa: ANN001  # pragma: no cover
    """Closest hit per pixel centre of every triangle of ``faces`` over camera-frame ``verts`` (x right,
    y up, looking along -z). Writes ``prim`` (-1: no hit), ``depth`` (z-depth), ``bu``/``bv``."""
    cw = width / 2.0 - 0.5
    ch = height / 2.0 - 0.5
    for i in range(width * height):
        prim[i] = -1
        depth[i] = np.inf
    p = np.empty((3, 3))
    no_tiles = np.zeros(0, dtype=np.bool_)
    for k in range(faces.shape[0]):
        for j in range(3):
            for q in range(3):
                p[j, q] = verts[faces[k, j], q]
        _raster_triangle(p, k, width, height, f, cw, ch, prim, depth, bu, bv, no_tiles, 0)


def camera_frame(vertices: np.ndarray, eye: np.ndarray, yaw: float) -> np.ndarray:
    """World vertices in the camera frame of an eye at ``eye`` turned ``yaw`` about +y (x right, y up,
    looking along -z): the inverse of the rotation the ray caster applies to its ray directions."""
    c, s = math.cos(yaw), math.sin(yaw)
    d = np.asarray(vertices, dtype=np.float64) - np.asarray(eye, dtype=np.float64)
    out = np.empty_like(d)
    out[:, 0] = c * d[:, 0] - s * d[:, 2]
    out[:, 1] = d[:, 1]
    out[:, 2] = s * d[:, 0] + c * d[:, 2]
    return out


def rasterize(
    vertices: np.ndarray,
    faces: np.ndarray,
    eye: np.ndarray,
    yaw: float,
    width: int,
    height: int,
    focal: float,
) -> dict[str, np.ndarray]:
    """embree-style hits (``primID``, ``tfar``, ``u``, ``v``; one per pixel, row-major) of the camera
    rays through every pixel centre of a ``width`` x ``height`` frame with focal length ``focal`` px."""
    verts = camera_frame(vertices, eye, yaw)
    n = width * height
    prim = np.empty(n, dtype=np.int32)
    depth = np.empty(n, dtype=np.float64)
    bu = np.zeros(n, dtype=np.float64)
    bv = np.zeros(n, dtype=np.float64)
    raster_kernel(
        verts, np.ascontiguousarray(faces, dtype=np.int64), width, height, float(focal), prim, depth, bu, bv
    )
    return {"primID": prim, "tfar": depth, "u": bu, "v": bv}
