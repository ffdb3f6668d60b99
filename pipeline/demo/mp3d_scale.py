"""Matterport-scale synthetic houses: 2-3 floors, 15+ rooms, half a million triangles and more.

The demo houses (:mod:`pipeline.demo.houses`) are about 1,500 triangles; real MP3D houses are hundreds
of thousands to millions, over up to three floors. Benchmarks and tests of what depends on scene size
(rendering, the walkable surface, navigation) need houses of that size in the same file formats, so
:func:`build_mp3d_house` lays out rooms on a grid per floor with the demo's rooms, doorways, doors, windows
and furniture, joins the floors by staircases (floor ``k`` to ``k + 1`` in its own stairwell), and
spends the triangles where a Matterport scan has them: on the furniture. Every furniture box becomes a
tessellated rounded box, and tables and chairs get legs, shelves books, plants leaves, lamps shades (all
inside the box the demo would have placed, so placement and clearances are the demo's).

:class:`DetailedHouse` is a :class:`~pipeline.demo.houses.House` whose parts may be triangle meshes
(:class:`MeshPart`); :func:`pipeline.demo.scene_files.write_scene` writes it as any house.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np

from solnav.pipeline.demo.houses import (
    PALETTE,
    STAIR_ROOM_WIDTH,
    STOREY,
    Door,
    House,
    Obj,
    Part,
    Room,
    _build_door,
    _build_room,
    _build_stairs,
    _Builder,
    _color_word,
    _floor_plan,
    _furnish,
    _railing,
    _stair_rect,
)

GROUND_KINDS = ["living room", "kitchen", "dining room", "hallway", "bathroom", "office", "bedroom"]
UPPER_KINDS = ["bedroom", "bedroom", "bathroom", "office", "hallway", "bedroom", "living room"]
SHELL = {"floor", "ceiling", "wall", "window", "door", "stairs", "railing", "beam", "column"}
"""Categories left as plain boxes: the shell of the house (and big occluders stay a few triangles)."""
DETAIL = 0.04
"""Default furniture tessellation (m): the edge of the quads of rounded boxes, the rim segments of
cylinders; the default house comes out at about 0.6-1M triangles."""


@dataclass
class MeshPart(Part):
    """A part given as triangles (world frame); ``lo`` / ``hi`` are its bounding box."""

    vertices: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), dtype=np.int64))


class DetailedHouse(House):
    """A house whose parts are boxes or :class:`MeshPart` triangle meshes."""

    def mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(vertices world (V,3), faces (F,3), vertex colours uint8 (V,3), face object ids (F,))."""
        cube_v, cube_f = _unit_cube()
        verts, faces, cols, oids = [], [], [], []
        n = 0
        for obj in self.objects:
            for p in obj.parts:
                if isinstance(p, MeshPart):
                    v, f = p.vertices, p.faces
                else:
                    v, f = p.lo + cube_v * (p.hi - p.lo), cube_f
                verts.append(v)
                faces.append(f + n)
                cols.append(np.broadcast_to(np.array(p.color, dtype=np.uint8), (len(v), 3)))
                oids.append(np.full(len(f), obj.index))
                n += len(v)
        return (
            np.concatenate(verts),
            np.concatenate(faces).astype(np.int64),
            np.concatenate(cols),
            np.concatenate(oids),
        )

    def storey_view(self, level: int) -> House:
        """One floor as a single-floor house (rooms re-indexed from 0, its own doors and objects), for
        describing a path on that floor with the demo's instruction templates."""
        rooms = [r for r in self.rooms if r.level == level]
        index = {r.index: i for i, r in enumerate(rooms)}
        view_rooms = [replace(r, index=i, level=0) for i, r in enumerate(rooms)]
        doors = [
            replace(d, rooms=(index[d.rooms[0]], index[d.rooms[1]]))
            for d in self.doors
            if d.rooms[0] in index and d.rooms[1] in index
        ]
        objects = [replace(o, room=index[o.room]) for o in self.objects if o.room in index]
        return House(self.name, view_rooms, doors, objects)


@lru_cache(maxsize=1)
def _unit_cube() -> tuple[np.ndarray, np.ndarray]:
    cube = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=np.float64)
    tris = np.array(
        [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
         [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
    )  # fmt: skip
    return cube, tris


# ------------------------------------------------------------------------------------------ shapes


MAX_QUADS = 40
"""At most this many quads along one edge of a rounded box (a 1.6 m top at 4 cm cells)."""


@lru_cache(maxsize=256)
def _cube_grid(nx: int, ny: int, nz: int) -> tuple[np.ndarray, np.ndarray]:
    """The surface of the cube [-1, 1]^3 as six quad grids, ``n`` quads along each axis: (points,
    triangles)."""
    counts = (nx, ny, nz)
    pts, tris = [], []
    offset = 0
    for axis in range(3):
        u, w = (axis + 1) % 3, (axis + 2) % 3
        nu, nw = counts[u], counts[w]
        a, b = (
            g.ravel()
            for g in np.meshgrid(np.linspace(-1, 1, nu + 1), np.linspace(-1, 1, nw + 1), indexing="ij")
        )
        q = np.arange(nu * nw)
        i, j = q // nw, q % nw
        k00, k01 = i * (nw + 1) + j, i * (nw + 1) + j + 1
        k10, k11 = k00 + nw + 1, k01 + nw + 1
        quad = np.concatenate([np.stack([k00, k10, k11], 1), np.stack([k00, k11, k01], 1)])
        for sign in (-1.0, 1.0):
            p = np.empty((len(a), 3))
            p[:, axis], p[:, u], p[:, w] = sign, a, b
            pts.append(p)
            tris.append(quad + offset)
            offset += len(a)
    return np.concatenate(pts), np.concatenate(tris)


def rounded_box(lo: np.ndarray, hi: np.ndarray, cell: float, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """A box with rounded edges and corners inside [lo, hi], its faces quad grids of about ``cell`` m."""
    counts = np.clip(np.ceil((hi - lo) / cell), 1, MAX_QUADS).astype(int)
    grid, tris = _cube_grid(*(int(c) for c in counts))
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    r = min(radius, 0.45 * float(half.min()))
    p = grid * half
    inner = np.clip(p, -(half - r), half - r)
    d = p - inner
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return centre + inner + r * d, tris


def cylinder(
    cx: float, cz: float, y0: float, y1: float, radius: float, cell: float, top: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """A closed vertical cylinder (a truncated cone with ``top`` as its upper radius), its rim cut in
    segments of about ``cell`` m (8 to 64)."""
    rt = radius if top is None else top
    segments = int(np.clip(math.ceil(2 * math.pi * max(radius, rt) / cell), 8, 64))
    ang = np.linspace(0.0, 2 * math.pi, segments, endpoint=False)
    ring = np.stack([np.cos(ang), np.sin(ang)], 1)
    low = np.stack([cx + radius * ring[:, 0], np.full(segments, y0), cz + radius * ring[:, 1]], 1)
    up = np.stack([cx + rt * ring[:, 0], np.full(segments, y1), cz + rt * ring[:, 1]], 1)
    verts = np.concatenate([low, up, [[cx, y0, cz], [cx, y1, cz]]])
    k = np.arange(segments)
    k1 = (k + 1) % segments
    c0, c1 = 2 * segments, 2 * segments + 1
    faces = np.concatenate(
        [
            np.stack([k, k1, k1 + segments], 1),
            np.stack([k, k1 + segments, k + segments], 1),
            np.stack([np.full(segments, c0), k1, k], 1),
            np.stack([np.full(segments, c1), k + segments, k1 + segments], 1),
        ]
    )
    return verts, faces


def _part(v: np.ndarray, f: np.ndarray, color: tuple[int, int, int]) -> MeshPart:
    return MeshPart(v.min(axis=0), v.max(axis=0), color, v, f)


# ----------------------------------------------------------------------------------------- detail


def _legs(lo: np.ndarray, hi: np.ndarray, top_y: float, color, cell: float) -> list[MeshPart]:
    """Four round legs under a top at ``top_y``, inset from the corners of the box's footprint."""
    r = max(0.015, min(0.04, 0.08 * float(min(hi[0] - lo[0], hi[2] - lo[2]))))
    out = []
    for x in (lo[0] + 2 * r, hi[0] - 2 * r):
        for z in (lo[2] + 2 * r, hi[2] - 2 * r):
            out.append(_part(*cylinder(float(x), float(z), float(lo[1]), top_y, r, cell / 2), color))
    return out


def _table(p: Part, cell: float) -> list[MeshPart]:
    """A top slab (a tenth of the height, at least 3 cm) on four legs."""
    lo, hi = p.lo, p.hi
    slab = max(0.03, 0.1 * float(hi[1] - lo[1]))
    top_lo = np.array([lo[0], hi[1] - slab, lo[2]])
    return [
        _part(*rounded_box(top_lo, hi, cell, 0.01), p.color),
        *_legs(lo, hi, float(hi[1] - slab), p.color, cell),
    ]


def _slice(lo: np.ndarray, hi: np.ndarray, axis: int, a: float, b: float) -> tuple[np.ndarray, np.ndarray]:
    """The part of box [lo, hi] between ``a`` and ``b`` along ``axis``."""
    s_lo, s_hi = lo.copy(), hi.copy()
    s_lo[axis], s_hi[axis] = a, b
    return s_lo, s_hi


def _shelves(p: Part, cell: float, rng: np.random.Generator) -> list[MeshPart]:
    """Two side panels, shelf boards and rows of books of random widths, heights and colours."""
    lo, hi = p.lo, p.hi
    height = float(hi[1] - lo[1])
    rows = max(2, int(height / 0.4))
    wide = 0 if hi[0] - lo[0] >= hi[2] - lo[2] else 2  # the axis the shelves run along
    other = 2 - wide
    out = [
        _part(*rounded_box(*_slice(lo, hi, wide, lo[wide], lo[wide] + 0.02), cell, 0.004), p.color),
        _part(*rounded_box(*_slice(lo, hi, wide, hi[wide] - 0.02, hi[wide]), cell, 0.004), p.color),
    ]
    inset = float(hi[other] - lo[other]) * 0.1
    gap = (height - 0.02) / rows
    for k in range(rows + 1):
        y = float(lo[1]) + k * gap
        out.append(_part(*rounded_box(*_slice(lo, hi, 1, y, y + 0.02), cell, 0.004), p.color))
        pos = float(lo[wide]) + 0.03
        while k < rows and pos < float(hi[wide]) - 0.08:
            w = float(rng.uniform(0.02, 0.05))
            book = _slice(lo, hi, wide, pos, pos + w)
            book = _slice(*book, 1, y + 0.02, y + 0.02 + float(rng.uniform(0.35, 0.8)) * gap)
            book = _slice(*book, other, float(lo[other]) + inset, float(hi[other]) - inset)
            color = tuple(int(c) for c in rng.integers(30, 230, 3))
            out.append(_part(*rounded_box(*book, cell, 0.003), color))
            pos += w + 0.004
    return out


def _plant(p: Part, cell: float, rng: np.random.Generator) -> list[MeshPart]:
    """A pot (the lower third) and leaves: small quads scattered through the crown above it (about one
    per 2 cell^3 of crown)."""
    lo, hi = p.lo, p.hi
    cx, cz = float(lo[0] + hi[0]) / 2, float(lo[2] + hi[2]) / 2
    rad = 0.5 * float(min(hi[0] - lo[0], hi[2] - lo[2]))
    pot_top = float(lo[1]) + (float(hi[1]) - float(lo[1])) / 3
    out = [_part(*cylinder(cx, cz, float(lo[1]), pot_top, 0.7 * rad, cell, top=0.9 * rad), p.color)]
    crown = (1.2 * rad) ** 2 * (float(hi[1]) - pot_top)
    leaves = int(np.clip(crown / (2 * cell**3), 50, 4000))
    box_lo, box_hi = [cx - 0.6 * rad, pot_top, cz - 0.6 * rad], [cx + 0.6 * rad, float(hi[1]), cz + 0.6 * rad]
    centre = rng.uniform(box_lo, box_hi, (leaves, 3))
    u = rng.normal(size=(leaves, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    w = np.cross(u, rng.normal(size=(leaves, 3)))
    w /= np.maximum(np.linalg.norm(w, axis=1, keepdims=True), 1e-9)
    size = 0.35 * rad
    quad = np.clip(
        np.stack([centre - size * u, centre + size * w, centre + size * u, centre - size * w], 1), lo, hi
    )
    k = 4 * np.arange(leaves)[:, None]
    faces = np.concatenate([k + [0, 1, 2], k + [0, 2, 3]])
    out.append(_part(quad.reshape(-1, 3), faces, (50, 150, 70)))
    return out


def _lamp(p: Part, cell: float) -> list[MeshPart]:
    """A base, a pole and a shade (a truncated cone) filling the lamp's box."""
    lo, hi = p.lo, p.hi
    cx, cz = float(lo[0] + hi[0]) / 2, float(lo[2] + hi[2]) / 2
    rad = 0.5 * float(min(hi[0] - lo[0], hi[2] - lo[2]))
    h = float(hi[1] - lo[1])
    shade = float(hi[1]) - 0.35 * h
    return [
        _part(*cylinder(cx, cz, float(lo[1]), float(lo[1]) + 0.05 * h, 0.8 * rad, cell / 2), p.color),
        _part(*cylinder(cx, cz, float(lo[1]), shade, 0.1 * rad, cell / 2), p.color),
        _part(*cylinder(cx, cz, shade, float(hi[1]), rad, cell / 2, top=0.6 * rad), p.color),
    ]


SURFACES = {"table", "counter", "cabinet", "chest_of_drawers", "furniture", "sink"}
"""Furniture whose top gets clutter (cups, bowls, vases, books, boxes), as scanned homes have."""


def _clutter(bld: _Builder, objects: list[Obj], cell: float) -> None:
    """Small things on the tops of :data:`SURFACES` furniture (about 8 a square metre, at most 16 a
    top), each its own ``objects`` object: a cylinder (cup, vase, bowl) or a rounded box (book, box)."""
    rng = bld.rng
    for o in list(objects):
        if o.category not in SURFACES:
            continue
        for p in list(o.parts):
            size = p.hi - p.lo
            if size[1] > 1.5 or min(size[0], size[2]) < 0.25:
                continue
            for _ in range(min(16, int(8 * size[0] * size[2]))):
                x, z = rng.uniform(p.lo[[0, 2]] + 0.06, p.hi[[0, 2]] - 0.06)
                h, r = float(rng.uniform(0.04, 0.3)), float(rng.uniform(0.03, 0.06))
                color, y0 = bld.color(list(PALETTE)), float(p.hi[1])
                if rng.random() < 0.6:
                    shape = cylinder(x, z, y0, y0 + h, r, cell / 4, top=r * float(rng.uniform(0.6, 1.2)))
                    kind = "vase" if h > 0.15 else "cup"
                else:
                    lo = np.array([x - r, y0, z - r])
                    shape = rounded_box(lo, lo + [2 * r, h, 2 * r], cell / 2, 0.005)
                    kind = "box"
                thing = bld.obj("objects", o.room, f"{_color_word(color)} {kind}".strip())
                thing.parts.append(_part(*shape, color))


def _detail_part(category: str, p: Part, cell: float, rng: np.random.Generator) -> list[Part]:
    """The detailed replacement of one furniture box of ``category`` (inside the same box)."""
    if isinstance(p, MeshPart) or category in SHELL:
        return [p]
    size = p.hi - p.lo
    if category in ("table", "stool", "chair") and size[1] > 0.3 and p.lo[1] < 0.05:
        return list(_table(p, cell))
    if category == "shelving":
        return list(_shelves(p, cell, rng))
    if category == "plant":
        return list(_plant(p, cell, rng))
    if category == "lighting" and size[1] > 0.5:
        return list(_lamp(p, cell))
    return [_part(*rounded_box(p.lo, p.hi, cell, 0.04), p.color)]


def detail_objects(objects: list[Obj], cell: float, rng: np.random.Generator) -> None:
    """Replace every furniture box of ``objects`` by its detailed triangle mesh (in place)."""
    for o in objects:
        o.parts = [q for p in o.parts for q in _detail_part(o.category, p, cell, rng)]


# ------------------------------------------------------------------------------------------- house


def _stair_rooms(cols: int, floors: int) -> list[int]:
    """Per staircase k (floor k to k + 1): the grid cell of its stairwell (row 0; alternating ends)."""
    return [0 if k % 2 == 0 else cols - 1 for k in range(floors - 1)]


def build_mp3d_house(
    name: str,
    rng: np.random.Generator,
    floors: int = 3,
    cols: int = 3,
    rows: int = 3,
    detail: float = DETAIL,
) -> DetailedHouse:
    """A house of ``floors`` storeys of ``cols`` x ``rows`` rooms (4-6.5 m a side; the stairwell rooms at
    least 6 m wide), doorways per floor as in the demo, a staircase from each floor to the next through an
    opening in the slab (guarded by a railing upstairs), and furniture tessellated at ``detail`` metres."""
    if floors < 1 or cols < 1 or rows < 1 or (floors > 2 and cols < 2):
        raise ValueError(f"floors {floors}, cols {cols}, rows {rows}: three floors need two columns")
    widths = rng.uniform(4.0, 6.5, cols)
    depths = rng.uniform(4.0, 6.0, rows)
    stair_cells = _stair_rooms(cols, floors)
    for c in stair_cells:
        widths[c] = max(widths[c], STAIR_ROOM_WIDTH)
    xs = np.concatenate([[0.0], np.cumsum(widths)])
    zs = np.concatenate([[0.0], np.cumsum(depths)])
    bld = _Builder(name, rng)
    all_rooms: list[Room] = []
    all_doors: list[Door] = []
    plans = []
    for level in range(floors):
        kinds = GROUND_KINDS if level == 0 else UPPER_KINDS
        picked = [kinds[int(i) % len(kinds)] for i in rng.permutation(max(cols * rows, len(kinds)))]
        rooms, doors = _floor_plan(rng, xs, zs, picked[: cols * rows], [], len(all_rooms), level)
        plans.append((rooms, doors))
        all_rooms += rooms
        all_doors += doors
    for level, (rooms, doors) in enumerate(plans):
        first = len(bld.objects)
        below = stair_cells[level - 1] if level > 0 else None
        above = stair_cells[level] if level < floors - 1 else None
        for c, room in enumerate(rooms):
            hole_down = _stair_rect(room) if c == below else None
            hole_up = _stair_rect(room) if c == above else None
            _build_room(bld, room, rooms, doors, xs, zs, floor_hole=hole_down, ceiling_hole=hole_up)
        for d in doors:
            _build_door(bld, d)
        furnished = len(bld.objects)
        for c, room in enumerate(rooms):
            avoid = []
            for cell in (below, above):
                if c == cell:
                    s = _stair_rect(room)
                    avoid.append((s[0] - 1.0, s[1], room.hi[0], s[3] + 0.8))
            _furnish(bld, room, doors, avoid)
        _clutter(bld, bld.objects[furnished:], detail)
        detail_objects(bld.objects[furnished:], detail, rng)
        if below is not None:
            _railing(bld, rooms[below], _stair_rect(rooms[below]))
        _lift(bld.objects[first:], level * STOREY)
    for k, cell in enumerate(stair_cells):
        room = plans[k][0][cell]
        first = len(bld.objects)
        _build_stairs(bld, room, _stair_rect(room))
        _lift(bld.objects[first:], k * STOREY)
    return DetailedHouse(name, all_rooms, all_doors, bld.objects)


def _lift(objects: list[Obj], dy: float) -> None:
    """Move objects built in floor coordinates up to their storey."""
    if dy == 0.0:
        return
    for o in objects:
        for i, p in enumerate(o.parts):
            if isinstance(p, MeshPart):
                o.parts[i] = MeshPart(
                    p.lo + [0, dy, 0], p.hi + [0, dy, 0], p.color, p.vertices + [0, dy, 0], p.faces
                )
            else:
                p.lo[1] += dy
                p.hi[1] += dy


def mp3d_scale_house(name: str, rng: np.random.Generator) -> DetailedHouse:
    """The ``pipeline demo --mp3d-scale`` house: 2 or 3 floors of 3 x 3 rooms (18-27 rooms), furniture
    at the default detail (about 0.6-1M triangles)."""
    floors = 2 + int(rng.integers(2))
    return build_mp3d_house(name, rng, floors=floors, cols=3, rows=3)
