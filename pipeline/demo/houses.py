"""Procedural houses for the demo: rooms on a grid, walls with doorways, doors, windows, furniture.

Everything is built from axis-aligned boxes in the habitat world frame (y up, metres, floor top at y = 0; a
two-storey house's upper floor top at y = :data:`STOREY`, reached by a staircase of solid steps through an
opening in the slab); :mod:`pipeline.demo.scene_files` writes them in MP3D's z-up file frame. Every box is
one part of a ``.house`` object with an mpcat40 category and one colour from :data:`PALETTE`, whose entries
cover every name of the default colour table.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from solnav.pipeline.obs.semantics import MPCAT40_INDEX

WALL_T = 0.06
"""Each room has its own wall panels; two rooms' panels meet back to back (0.12 m walls)."""
CEILING = 2.6
DOOR_H = 2.05
STOREY = 2.8
"""Floor-to-floor height of a two-storey house: the upper floor's top is at y = 2.8."""
RISER, TREAD, STAIR_WIDTH = 0.175, 0.25, 1.2
"""The staircase: 16 risers of 0.175 m (habitat's max climb is 0.2 m), 0.25 m treads (35 deg, under the
45 deg max slope), 1.2 m wide."""
STAIR_START = 1.0
"""The first riser's distance from the stair room's x0 wall (room to turn onto the stairs)."""
STAIR_ROOM_WIDTH = 6.0
"""A two-storey house's stair room is at least this wide: the run (3.75 m) plus the landings."""

PALETTE: dict[str, list[tuple[int, int, int]]] = {
    "black": [(25, 25, 28), (40, 35, 30)],
    "white": [(245, 245, 240), (235, 235, 230)],
    "light_gray": [(190, 190, 190), (170, 172, 175)],
    "gray": [(120, 120, 120), (95, 95, 100)],
    "brown": [(110, 70, 40), (90, 55, 30)],
    "beige": [(225, 205, 170), (230, 215, 185)],
    "light_brown": [(190, 150, 110), (170, 130, 95)],
    "dark_orange": [(170, 95, 30), (180, 100, 40)],
    "orange": [(240, 140, 40), (230, 120, 30)],
    "dark_yellow": [(140, 130, 20), (150, 135, 35)],
    "yellow": [(235, 215, 60), (245, 230, 90)],
    "yellow_green": [(150, 200, 60), (140, 180, 50)],
    "green": [(50, 150, 70), (40, 110, 50)],
    "cyan": [(50, 180, 190), (60, 170, 200)],
    "light_blue": [(170, 200, 235), (190, 215, 240)],
    "blue": [(40, 80, 200), (70, 120, 210)],
    "blue_purple": [(90, 60, 200), (100, 80, 190)],
    "purple": [(130, 50, 170), (120, 40, 150)],
    "pink": [(235, 170, 200), (240, 180, 190)],
    "magenta": [(200, 40, 170), (190, 50, 160)],
    "rose_red": [(210, 40, 100), (200, 30, 90)],
    "red": [(200, 30, 30), (170, 25, 25)],
}
"""Colours by the default colour table's name for them (checked in tests)."""

WALL_COLORS = [
    "white", "light_gray", "beige", "yellow", "pink", "cyan", "yellow_green", "light_brown", "light_blue",
]  # fmt: skip
FLOOR_COLORS = ["brown", "light_brown", "gray", "beige", "dark_orange", "black", "light_gray"]
WOOD = ["brown", "light_brown", "dark_orange", "beige", "black", "white"]
BRIGHT = [n for n in PALETTE if n not in ("white", "light_gray", "gray")]

# MP3D region label codes (habitat-sim's kRegionCategoryMap).
REGION_CODE = {
    "bathroom": "a", "bedroom": "b", "dining room": "d", "hallway": "h", "kitchen": "k",
    "living room": "l", "office": "o",
}  # fmt: skip


@dataclass
class Part:
    lo: np.ndarray
    hi: np.ndarray
    color: tuple[int, int, int]


@dataclass
class Obj:
    index: int
    category: str
    """mpcat40 name."""
    room: int
    label: str
    """What instructions call it ("red sofa")."""
    parts: list[Part] = field(default_factory=list)

    @property
    def center(self) -> np.ndarray:
        lo = np.min([p.lo for p in self.parts], axis=0)
        hi = np.max([p.hi for p in self.parts], axis=0)
        return (lo + hi) / 2


@dataclass
class Room:
    index: int
    kind: str
    lo: np.ndarray
    """(x, z) min corner."""
    hi: np.ndarray
    level: int = 0
    """Storey: 0 ground floor, 1 the floor above (its floor top at y = :data:`STOREY`)."""

    @property
    def center(self) -> np.ndarray:
        return (self.lo + self.hi) / 2

    @property
    def y(self) -> float:
        """Height of the room's floor top."""
        return self.level * STOREY


@dataclass
class Door:
    rooms: tuple[int, int]
    center: np.ndarray
    """(x, z) centre of the doorway."""
    axis: int
    """0: the wall runs along x (doorway crossed along z); 1: the wall runs along z."""
    width: float


@dataclass
class House:
    name: str
    rooms: list[Room]
    doors: list[Door]
    objects: list[Obj]

    def room_at(self, xz: np.ndarray) -> int:
        return int(self.rooms_at(np.asarray(xz)[None])[0])

    def rooms_at(self, xz: np.ndarray, y: np.ndarray | None = None) -> np.ndarray:
        """Room index of each (x, z) point (-1 outside every room; the first room wins on a shared wall);
        with heights ``y``, only rooms of the storey each point is on count (else ground-floor rooms)."""
        out = np.full(len(xz), -1, dtype=np.int64)
        level = np.zeros(len(xz), dtype=np.int64) if y is None else np.floor(np.asarray(y) / STOREY + 0.5)
        for r in reversed(self.rooms):
            inside = np.all((xz >= r.lo) & (xz <= r.hi), axis=1) & (level == r.level)
            out[inside] = r.index
        return out

    @property
    def storeys(self) -> int:
        return 1 + max((r.level for r in self.rooms), default=0)

    def mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(vertices world (V,3), faces (F,3), vertex colours uint8 (V,3), face object ids (F,))."""
        cube = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=np.float64)
        tris = np.array(
            [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
             [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
        )  # fmt: skip
        verts, faces, cols, oids = [], [], [], []
        n = 0
        for obj in self.objects:
            for p in obj.parts:
                verts.append(p.lo + cube * (p.hi - p.lo))
                faces.append(tris + n)
                cols.append(np.tile(np.array(p.color, dtype=np.uint8), (8, 1)))
                oids.append(np.full(12, obj.index))
                n += 8
        return np.concatenate(verts), np.concatenate(faces), np.concatenate(cols), np.concatenate(oids)


def _box(x0: float, y0: float, z0: float, x1: float, y1: float, z1: float, color) -> Part:
    return Part(np.array([x0, y0, z0], float), np.array([x1, y1, z1], float), tuple(int(c) for c in color))


# Furniture by room kind: (category, label, width along wall, height, depth, y base, placement)
# placement: "wall" (back against a wall), "center", "onwall" (hung on a wall at y base), "beam" (a
# ceiling beam across the room).
FURNITURE: dict[str, list[tuple[str, str, float, float, float, float, str]]] = {
    "living room": [
        ("sofa", "sofa", 2.0, 0.85, 0.9, 0.0, "wall"),
        ("tv_monitor", "tv", 1.2, 0.7, 0.08, 0.75, "onwall"),
        ("cabinet", "tv cabinet", 1.5, 0.55, 0.45, 0.0, "wall"),
        ("table", "coffee table", 1.0, 0.45, 0.6, 0.0, "center"),
        ("plant", "plant", 0.45, 1.1, 0.45, 0.0, "wall"),
        ("picture", "painting", 0.9, 0.6, 0.03, 1.3, "onwall"),
        ("fireplace", "fireplace", 1.4, 1.1, 0.5, 0.0, "wall"),
        ("shelving", "bookshelf", 1.0, 1.8, 0.4, 0.0, "wall"),
        ("seating", "armchair", 0.8, 0.8, 0.8, 0.0, "wall"),
        ("lighting", "floor lamp", 0.3, 1.6, 0.3, 0.0, "wall"),
        ("column", "column", 0.3, CEILING, 0.3, 0.0, "wall"),
        ("chair", "chair", 0.5, 0.9, 0.5, 0.0, "wall"),
    ],
    "kitchen": [
        ("counter", "counter", 2.4, 0.9, 0.6, 0.0, "wall"),
        ("appliances", "fridge", 0.8, 1.8, 0.7, 0.0, "wall"),
        ("cabinet", "cupboard", 1.2, 0.9, 0.5, 0.0, "wall"),
        ("stool", "stool", 0.4, 0.7, 0.4, 0.0, "wall"),
        ("table", "kitchen table", 1.0, 0.75, 0.8, 0.0, "center"),
        ("lighting", "ceiling light", 0.5, 0.25, 0.5, CEILING - 0.25, "center"),
        ("objects", "box", 0.4, 0.4, 0.4, 0.0, "wall"),
        ("gym_equipment", "exercise bike", 0.6, 1.1, 1.0, 0.0, "wall"),
    ],
    "bedroom": [
        ("bed", "bed", 1.6, 0.55, 2.0, 0.0, "wall"),
        ("chest_of_drawers", "dresser", 1.0, 0.9, 0.5, 0.0, "wall"),
        ("cabinet", "wardrobe", 1.2, 2.0, 0.6, 0.0, "wall"),
        ("picture", "picture", 0.7, 0.5, 0.03, 1.4, "onwall"),
        ("mirror", "mirror", 0.6, 1.0, 0.03, 0.8, "onwall"),
        ("clothes", "clothes", 0.5, 0.3, 0.4, 0.0, "wall"),
        ("plant", "plant", 0.4, 0.9, 0.4, 0.0, "wall"),
        ("furniture", "nightstand", 0.5, 0.55, 0.45, 0.0, "wall"),
    ],
    "bathroom": [
        ("toilet", "toilet", 0.45, 0.8, 0.7, 0.0, "wall"),
        ("sink", "sink", 0.7, 0.9, 0.5, 0.0, "wall"),
        ("bathtub", "bathtub", 1.6, 0.6, 0.75, 0.0, "wall"),
        ("shower", "shower", 0.9, 2.1, 0.9, 0.0, "wall"),
        ("towel", "towel", 0.5, 0.8, 0.05, 1.0, "onwall"),
        ("mirror", "mirror", 0.7, 0.9, 0.03, 1.2, "onwall"),
    ],
    "dining room": [
        ("table", "dining table", 1.6, 0.75, 0.9, 0.0, "center"),
        ("cabinet", "sideboard", 1.6, 0.85, 0.45, 0.0, "wall"),
        ("picture", "painting", 1.0, 0.7, 0.03, 1.3, "onwall"),
        ("plant", "plant", 0.45, 1.2, 0.45, 0.0, "wall"),
        ("lighting", "chandelier", 0.6, 0.3, 0.6, CEILING - 0.3, "center"),
    ],
    "office": [
        ("table", "desk", 1.4, 0.75, 0.7, 0.0, "wall"),
        ("shelving", "shelves", 1.2, 1.9, 0.4, 0.0, "wall"),
        ("gym_equipment", "treadmill", 0.8, 1.2, 1.6, 0.0, "wall"),
        ("board_panel", "whiteboard", 1.2, 0.9, 0.03, 1.0, "onwall"),
        ("misc", "crate", 0.5, 0.5, 0.5, 0.0, "wall"),
        ("seating", "bench", 1.2, 0.45, 0.4, 0.0, "wall"),
        ("chair", "office chair", 0.55, 1.0, 0.55, 0.0, "wall"),
        ("railing", "railing", 1.2, 1.0, 0.05, 0.0, "wall"),
    ],
    "hallway": [
        ("stairs", "staircase", 1.0, 2.4, 2.4, 0.0, "wall"),
        ("picture", "picture", 0.6, 0.5, 0.03, 1.4, "onwall"),
        ("plant", "plant", 0.4, 1.0, 0.4, 0.0, "wall"),
        ("railing", "railing", 1.5, 1.0, 0.05, 0.0, "wall"),
        ("beam", "beam", 0.2, 0.25, 0.2, CEILING - 0.25, "beam"),
    ],
}

KINDS_FIRST = ["living room", "kitchen", "bedroom", "bathroom"]
KINDS_MORE = ["bedroom", "dining room", "office", "hallway"]


def _rects_overlap(
    a: tuple[float, float, float, float], b: tuple[float, float, float, float], m: float
) -> bool:
    return not (a[2] + m <= b[0] or b[2] + m <= a[0] or a[3] + m <= b[1] or b[3] + m <= a[1])


class _Builder:
    def __init__(self, name: str, rng: np.random.Generator):
        self.rng = rng
        self.name = name
        self.objects: list[Obj] = []

    def color(self, names: list[str]) -> tuple[int, int, int]:
        name = names[int(self.rng.integers(len(names)))]
        opts = PALETTE[name]
        return opts[int(self.rng.integers(len(opts)))]

    def obj(self, category: str, room: int, label: str) -> Obj:
        assert category in MPCAT40_INDEX, category
        o = Obj(len(self.objects), category, room, label)
        self.objects.append(o)
        return o


def _color_word(rgb: tuple[int, int, int]) -> str:
    for name, opts in PALETTE.items():
        if tuple(rgb) in opts:
            return name.replace("_", " ")
    return ""


def build_house(name: str, rng: np.random.Generator, two_storey: bool = False) -> House:
    """A house of 4-6 rooms on a 2 x (2|3) grid, connected through doorways. ``two_storey``: a second
    floor of as many rooms over the same grid (its own doorways and furniture), reached by a staircase
    along the z0 wall of room 0 through an opening in the slab (a railing guards its open sides)."""
    ncols = int(rng.integers(2, 4))
    nrows = 2
    widths = rng.uniform(3.6, 5.4, ncols)
    depths = rng.uniform(3.6, 5.0, nrows)
    if two_storey:
        widths[0] = max(widths[0], STAIR_ROOM_WIDTH)
    xs = np.concatenate([[0.0], np.cumsum(widths)])
    zs = np.concatenate([[0.0], np.cumsum(depths)])
    rooms, doors = _floor_plan(rng, xs, zs, KINDS_FIRST, KINDS_MORE, 0)
    bld = _Builder(name, rng)
    if not two_storey:
        for room in rooms:
            _build_room(bld, room, rooms, doors, xs, zs)
        for d in doors:
            _build_door(bld, d)
        for room in rooms:
            _furnish(bld, room, doors)
        return House(name, rooms, doors, bld.objects)
    stair = _stair_rect(rooms[0])
    up_rooms, up_doors = _floor_plan(rng, xs, zs, KINDS_UP, KINDS_UP_MORE, len(rooms), level=1)
    for plan_rooms, plan_doors in ((rooms, doors), (up_rooms, up_doors)):
        first = len(bld.objects)
        for room in plan_rooms:
            hole = stair if room is plan_rooms[0] else None
            holes = {"floor_hole": hole} if room.level else {"ceiling_hole": hole}
            _build_room(bld, room, plan_rooms, plan_doors, xs, zs, **holes)
        for d in plan_doors:
            _build_door(bld, d)
        # Keep furniture off the stairs, the landing at their top and the approach to their foot.
        avoid = [(stair[0] - 1.0, stair[1], rooms[0].hi[0], stair[3] + 0.8)]
        for room in plan_rooms:
            _furnish(bld, room, plan_doors, avoid if room is plan_rooms[0] else [])
        if plan_rooms is up_rooms:
            _railing(bld, up_rooms[0], stair)
            for o in bld.objects[first:]:
                for part in o.parts:
                    part.lo[1] += STOREY
                    part.hi[1] += STOREY
    _build_stairs(bld, rooms[0], stair)
    return House(name, rooms + up_rooms, doors + up_doors, bld.objects)


KINDS_UP = ["bedroom", "bedroom", "bathroom", "office"]
KINDS_UP_MORE = ["bedroom", "office", "bathroom", "dining room"]


def _floor_plan(
    rng: np.random.Generator,
    xs: np.ndarray,
    zs: np.ndarray,
    first: list[str],
    more: list[str],
    base: int,
    level: int = 0,
) -> tuple[list[Room], list[Door]]:
    """Rooms on the grid ``xs`` x ``zs`` (indices from ``base``) and their doorways: a random spanning
    tree of the room grid plus some extra connections."""
    ncols, nrows = len(xs) - 1, len(zs) - 1
    n = ncols * nrows
    kinds = list(first) + [more[int(i)] for i in rng.permutation(len(more))[: n - 4]]
    kinds = [kinds[int(i)] for i in rng.permutation(n)]
    rooms = []
    for r in range(nrows):
        for c in range(ncols):
            i = r * ncols + c
            lo, hi = np.array([xs[c], zs[r]]), np.array([xs[c + 1], zs[r + 1]])
            rooms.append(Room(base + i, kinds[i], lo, hi, level))
    edges = []
    for r in range(nrows):
        for c in range(ncols):
            i = r * ncols + c
            if c + 1 < ncols:
                edges.append((i, i + 1, 1))
            if r + 1 < nrows:
                edges.append((i, i + ncols, 0))
    order = [edges[int(k)] for k in rng.permutation(len(edges))]
    parent = list(range(n))

    def find(a: int) -> int:
        while parent[a] != a:
            a = parent[a]
        return a

    doors: list[Door] = []
    for a, b, axis in order:
        ra, rb = find(a), find(b)
        if ra != rb or rng.random() < 0.25:
            parent[ra] = rb
            width = float(rng.uniform(0.9, 1.1))
            A, B = rooms[a], rooms[b]
            if axis == 1:  # rooms side by side in x: wall along z at x = A.hi[0]
                lo, hi = max(A.lo[1], B.lo[1]) + 0.5 + width / 2, min(A.hi[1], B.hi[1]) - 0.5 - width / 2
                centre = np.array([A.hi[0], rng.uniform(lo, hi)])
            else:  # stacked in z: wall along x at z = A.hi[1]
                lo, hi = max(A.lo[0], B.lo[0]) + 0.5 + width / 2, min(A.hi[0], B.hi[0]) - 0.5 - width / 2
                centre = np.array([rng.uniform(lo, hi), A.hi[1]])
            doors.append(Door((base + a, base + b), centre, axis, width))
    return rooms, doors


def _stair_rect(room: Room) -> tuple[float, float, float, float]:
    """(x0, z0, x1, z1) of the staircase's footprint in ``room``: along its z0 wall, rising toward +x."""
    x0 = room.lo[0] + STAIR_START
    z0 = room.lo[1] + WALL_T
    return (x0, z0, x0 + _steps() * TREAD, z0 + STAIR_WIDTH)


def _steps() -> int:
    """Treads below the upper floor (the last riser climbs onto the slab)."""
    return round(STOREY / RISER) - 1


def _build_stairs(bld: _Builder, room: Room, rect: tuple[float, float, float, float]) -> None:
    """Solid steps (mpcat40 ``stairs``) from the ground floor to the slab, and the wall above the
    ground-floor wall where the opening cuts the slab."""
    x0, z0, _x1, z1 = rect
    o = bld.obj("stairs", room.index, "staircase")
    col = bld.color(WOOD)
    for k in range(1, _steps() + 1):
        xa = x0 + (k - 1) * TREAD
        o.parts.append(_box(xa, 0.0, z0, xa + TREAD, k * RISER, z1, col))


def _railing(bld: _Builder, room: Room, rect: tuple[float, float, float, float]) -> None:
    """A 1 m railing along the opening's open sides (its z1 side and its x0 end), in floor coordinates."""
    x0, z0, x1, z1 = rect
    o = bld.obj("railing", room.index, "railing")
    col = bld.color(WOOD)
    o.parts.append(_box(x0 - 0.05, 0.0, z1, x1, 1.0, z1 + 0.05, col))
    o.parts.append(_box(x0 - 0.05, 0.0, z0, x0, 1.0, z1, col))


def _wall_segments(room: Room, side: str, doors: list[Door]) -> list[tuple[float, float]]:
    """Open intervals along a wall side after cutting doorways; side in {'x0', 'x1', 'z0', 'z1'}."""
    if side in ("x0", "x1"):
        coord, span, axis = (room.lo[0] if side == "x0" else room.hi[0]), (room.lo[1], room.hi[1]), 1
    else:
        coord, span, axis = (room.lo[1] if side == "z0" else room.hi[1]), (room.lo[0], room.hi[0]), 0
    gaps = []
    for d in doors:
        if room.index in d.rooms and d.axis == axis and abs(d.center[0 if axis == 1 else 1] - coord) < 1e-9:
            c = d.center[1 if axis == 1 else 0]
            gaps.append((c - d.width / 2, c + d.width / 2))
    segs, pos = [], span[0]
    for g0, g1 in sorted(gaps):
        segs.append((pos, g0))
        pos = g1
    segs.append((pos, span[1]))
    return [(a, b) for a, b in segs if b - a > 1e-6]


def _build_room(
    bld: _Builder,
    room: Room,
    rooms: list[Room],
    doors: list[Door],
    xs,
    zs,
    floor_hole: tuple[float, float, float, float] | None = None,
    ceiling_hole: tuple[float, float, float, float] | None = None,
) -> None:
    """Floor, ceiling, walls (doorways cut) and windows of one room, in its storey's floor coordinates;
    ``floor_hole`` / ``ceiling_hole``: a stairwell (x0, z0, x1, z1) cut from the floor (the stairs arrive
    from below) or from the ceiling (they leave for the floor above)."""
    x0, z0 = room.lo
    x1, z1 = room.hi
    floor = bld.obj("floor", room.index, "floor")
    fc = bld.color(FLOOR_COLORS)
    for a, b, c, d in _cut((x0, z0, x1, z1), floor_hole):
        floor.parts.append(_box(a, -0.05, b, c, 0.0, d, fc))
    ceil = bld.obj("ceiling", room.index, "ceiling")
    cc = bld.color(["white", "light_gray", "beige"])
    for a, b, c, d in _cut((x0, z0, x1, z1), ceiling_hole):
        ceil.parts.append(_box(a, CEILING, b, c, CEILING + 0.05, d, cc))
    wall = bld.obj("wall", room.index, "wall")
    wc = bld.color(WALL_COLORS)
    t = WALL_T
    for side in ("x0", "x1", "z0", "z1"):
        for a, b in _wall_segments(room, side, doors):
            if side == "x0":
                wall.parts.append(_box(x0, 0.0, a, x0 + t, CEILING, b, wc))
            elif side == "x1":
                wall.parts.append(_box(x1 - t, 0.0, a, x1, CEILING, b, wc))
            elif side == "z0":
                wall.parts.append(_box(a, 0.0, z0, b, CEILING, z0 + t, wc))
            else:
                wall.parts.append(_box(a, 0.0, z1 - t, b, CEILING, z1, wc))
        exterior = (
            (side == "x0" and x0 == xs[0])
            or (side == "x1" and x1 == xs[-1])
            or (side == "z0" and z0 == zs[0])
            or (side == "z1" and z1 == zs[-1])
        )
        stairwell = floor_hole or ceiling_hole
        if exterior and not (stairwell and side == "z0") and bld.rng.random() < 0.75:
            _window(bld, room, side)
    if ceiling_hole is not None:  # close the wall up to the slab beside the stairwell
        wall.parts.append(_box(ceiling_hole[0], CEILING, z0, ceiling_hole[2], STOREY, z0 + t, wc))


def _cut(
    rect: tuple[float, float, float, float], hole: tuple[float, float, float, float] | None
) -> list[tuple[float, float, float, float]]:
    """``rect`` (x0, z0, x1, z1), or the up to four rectangles around ``hole`` inside it."""
    if hole is None:
        return [rect]
    x0, z0, x1, z1 = rect
    hx0, hz0, hx1, hz1 = hole
    parts = [(x0, z0, hx0, z1), (hx1, z0, x1, z1), (hx0, z0, hx1, hz0), (hx0, hz1, hx1, z1)]
    return [p for p in parts if p[2] - p[0] > 1e-6 and p[3] - p[1] > 1e-6]


def _window(bld: _Builder, room: Room, side: str) -> None:
    rng = bld.rng
    along = (room.lo[1], room.hi[1]) if side in ("x0", "x1") else (room.lo[0], room.hi[0])
    w = float(rng.uniform(1.0, 1.6))
    c = float(rng.uniform(along[0] + 0.5 + w / 2, along[1] - 0.5 - w / 2))
    t = WALL_T
    win = bld.obj("window", room.index, "window")
    glass = bld.color(["cyan", "blue", "light_gray", "white"])
    y0, y1 = 0.9, 2.1
    extra = []
    style = rng.random()
    if style < 0.4:
        extra.append(("curtain", "curtains", 0.35, 0.1, 2.4, bld.color(BRIGHT)))
    elif style < 0.7:
        extra.append(("blinds", "blinds", w, y1 - 0.5, y1, bld.color(WOOD)))
    if side in ("x0", "x1"):
        inner = room.lo[0] + t if side == "x0" else room.hi[0] - t
        s = 1.0 if side == "x0" else -1.0
        win.parts.append(_box(*_xz_box(inner, inner + s * 0.02, c - w / 2, c + w / 2, y0, y1), glass))
    else:
        inner = room.lo[1] + t if side == "z0" else room.hi[1] - t
        s = 1.0 if side == "z0" else -1.0
        win.parts.append(_box(*_zx_box(inner, inner + s * 0.02, c - w / 2, c + w / 2, y0, y1), glass))
    for cat, label, width, ya, yb, col in extra:
        o = bld.obj(cat, room.index, f"{_color_word(col)} {label}".strip())
        spans = (
            [(c - w / 2 - width, c - w / 2), (c + w / 2, c + w / 2 + width)]
            if cat == "curtain"
            else [(c - w / 2, c + w / 2)]
        )
        for a, b in spans:
            if side in ("x0", "x1"):
                o.parts.append(_box(*_xz_box(inner + s * 0.02, inner + s * 0.07, a, b, ya, yb), col))
            else:
                o.parts.append(_box(*_zx_box(inner + s * 0.02, inner + s * 0.07, a, b, ya, yb), col))


def _xz_box(xa: float, xb: float, za: float, zb: float, ya: float, yb: float) -> tuple[float, ...]:
    return (min(xa, xb), ya, min(za, zb), max(xa, xb), yb, max(za, zb))


def _zx_box(za: float, zb: float, xa: float, xb: float, ya: float, yb: float) -> tuple[float, ...]:
    return (min(xa, xb), ya, min(za, zb), max(xa, xb), yb, max(za, zb))


def _build_door(bld: _Builder, d: Door) -> None:
    """Lintel above the doorway and an open door leaf folded back against the wall of the first room."""
    col = bld.color(WOOD)
    o = bld.obj("door", d.rooms[0], f"{_color_word(col)} door".strip())
    t = WALL_T
    cx, cz = d.center
    h = d.width / 2
    if d.axis == 1:  # wall along z at x = cx; room 0 is on the -x side
        o.parts.append(_box(cx - t, DOOR_H, cz - h, cx + t, CEILING, cz + h, col))
        o.parts.append(_box(cx - t - 0.04, 0.0, cz + h, cx - t, DOOR_H, cz + h + d.width, col))
    else:  # wall along x at z = cz; room 0 is on the -z side
        o.parts.append(_box(cx - h, DOOR_H, cz - t, cx + h, CEILING, cz + t, col))
        o.parts.append(_box(cx + h, 0.0, cz - t - 0.04, cx + h + d.width, DOOR_H, cz - t, col))
    # Threshold: floor strip under the doorway so the floor is continuous through the wall.
    sill = bld.obj("floor", d.rooms[0], "floor")
    if d.axis == 1:
        sill.parts.append(_box(cx - t, -0.05, cz - h, cx + t, 0.0, cz + h, (150, 110, 70)))
    else:
        sill.parts.append(_box(cx - h, -0.05, cz - t, cx + h, 0.0, cz + t, (150, 110, 70)))


Rect = tuple[float, float, float, float]
"""A floor rectangle (x0, z0, x1, z1)."""
Item = tuple[str, str, float, float, float, float, str]
"""A :data:`FURNITURE` entry: category, label, width, height, depth, base height, placement mode."""


def _furnish(bld: _Builder, room: Room, doors: list[Door], avoid: list[Rect] = ()) -> None:
    """Place the room kind's furniture against walls / in the centre, keeping doorways and the
    rectangles ``avoid`` (x0, z0, x1, z1) clear."""
    x0, z0 = room.lo + WALL_T
    x1, z1 = room.hi - WALL_T
    inner = (x0, z0, x1, z1)
    keep = _door_clearances(room, doors) + list(avoid)
    placed: list[Rect] = []
    wall_used: list[tuple[str, float, float, float, float]] = []  # hung items: side, along range, y range
    for item in FURNITURE[room.kind]:
        cat, label, w, hgt, _dep, yb, mode = item
        col = bld.color(BRIGHT if cat not in ("table", "cabinet", "chest_of_drawers", "furniture") else WOOD)
        word = f"{_color_word(col)} {label}".strip()
        if mode == "beam":
            o = bld.obj(cat, room.index, label)
            zc = float(bld.rng.uniform(z0 + 0.8, z1 - 0.8))
            o.parts.append(_box(x0, yb, zc - w / 2, x1, yb + hgt, zc + w / 2, col))
        elif mode == "center":
            _place_center(bld, room, item, col, word, inner, keep, placed)
        else:
            _place_at_wall(bld, room, item, col, word, inner, keep, placed, wall_used)


def _door_clearances(room: Room, doors: list[Door]) -> list[Rect]:
    """The floor in front of and behind each of the room's doorways, kept free of furniture."""
    keep: list[Rect] = []
    for d in doors:
        if room.index in d.rooms:
            cx, cz = d.center
            h = d.width / 2 + 0.45
            keep.append(
                (cx - 1.3, cz - h, cx + 1.3, cz + h) if d.axis == 1 else (cx - h, cz - 1.3, cx + h, cz + 1.3)
            )
    return keep


def _place_center(
    bld: _Builder,
    room: Room,
    item: Item,
    col: tuple[int, int, int],
    word: str,
    inner: Rect,
    keep: list[Rect],
    placed: list[Rect],
) -> None:
    """A centre item: a ceiling fixture, or a table (chairs around a dining table) where it fits clear."""
    cat, label, w, hgt, dep, yb, _mode = item
    x0, z0, x1, z1 = inner
    cx, cz = room.center
    if yb > 1.9:  # ceiling fixture: no footprint
        o = bld.obj(cat, room.index, label)
        o.parts.append(_box(cx - w / 2, yb, cz - dep / 2, cx + w / 2, yb + hgt, cz + dep / 2, col))
        return
    rect = (cx - w / 2, cz - dep / 2, cx + w / 2, cz + dep / 2)
    if (x1 - x0) - w < 2.2 or (z1 - z0) - dep < 2.2:
        return
    if any(_rects_overlap(rect, k, 0.9) for k in keep + placed):
        return
    o = bld.obj(cat, room.index, word)
    o.parts.append(_box(rect[0], yb, rect[1], rect[2], yb + hgt, rect[3], col))
    placed.append(rect)
    if label == "dining table":
        ccol = bld.color(WOOD + BRIGHT)
        for dx, dz in ((0.0, -1.0), (0.0, 1.0), (-1.0, 0.0), (1.0, 0.0)):
            px = cx + dx * (w / 2 + 0.3)
            pz = cz + dz * (dep / 2 + 0.3)
            ch = bld.obj("chair", room.index, f"{_color_word(ccol)} chair".strip())
            ch.parts.append(_box(px - 0.22, 0.0, pz - 0.22, px + 0.22, 0.45, pz + 0.22, ccol))
            ch.parts.append(_box(px - 0.22, 0.45, pz - 0.22, px + 0.22, 0.95, pz - 0.18, ccol))


def _place_at_wall(
    bld: _Builder,
    room: Room,
    item: Item,
    col: tuple[int, int, int],
    word: str,
    inner: Rect,
    keep: list[Rect],
    placed: list[Rect],
    wall_used: list[tuple[str, float, float, float, float]],
) -> None:
    """A wall item (standing against a wall, or hung on it: ``onwall``) at the first of 12 random spots
    that is clear; standing ones get their decorations."""
    cat, _label, w, hgt, dep, yb, mode = item
    x0, z0, x1, z1 = inner
    for _attempt in range(12):
        side = ("x0", "x1", "z0", "z1")[int(bld.rng.integers(4))]
        along = (z0, z1) if side in ("x0", "x1") else (x0, x1)
        if along[1] - along[0] < w + 0.1:
            continue
        a = float(bld.rng.uniform(along[0] + 0.05, along[1] - 0.05 - w))
        b = a + w
        gap = 0.0 if mode == "onwall" else 0.02
        if side == "x0":
            rect = (x0 + gap, a, x0 + gap + dep, b)
        elif side == "x1":
            rect = (x1 - gap - dep, a, x1 - gap, b)
        elif side == "z0":
            rect = (a, z0 + gap, b, z0 + gap + dep)
        else:
            rect = (a, z1 - gap - dep, b, z1 - gap)
        if mode == "onwall":
            if any(s == side and a < q1 + 0.1 and q0 < b + 0.1 for s, q0, q1, _y0, _y1 in wall_used):
                continue
            if any(_rects_overlap(rect, k, 0.0) for k in keep):
                continue
        elif any(_rects_overlap(rect, k, 0.05) for k in keep + placed):
            continue
        o = bld.obj(cat, room.index, word)
        o.parts.append(_box(rect[0], yb, rect[1], rect[2], yb + hgt, rect[3], col))
        if mode == "onwall":
            wall_used.append((side, a, b, yb, yb + hgt))
        else:
            placed.append(rect)
            wall_used.append((side, a, b, 0.0, yb + hgt))
            _decorate(bld, room, cat, rect, yb + hgt, side)
        return


def _decorate(bld: _Builder, room: Room, cat: str, rect, top: float, side: str) -> None:
    """Small objects on top of furniture: cushions on sofas and beds, a sink in a counter, a lamp."""
    rx0, rz0, rx1, rz1 = rect
    cx, cz = (rx0 + rx1) / 2, (rz0 + rz1) / 2
    if cat in ("sofa", "bed"):
        col = bld.color(BRIGHT)
        for k in (-1, 1):
            o = bld.obj("cushion", room.index, f"{_color_word(col)} cushion".strip())
            if side in ("x0", "x1"):
                zc = cz + k * (rz1 - rz0) / 4
                xc = rx0 + 0.2 if side == "x0" else rx1 - 0.2
                o.parts.append(_box(xc - 0.15, top, zc - 0.25, xc + 0.15, top + 0.2, zc + 0.25, col))
            else:
                xc = cx + k * (rx1 - rx0) / 4
                zc = rz0 + 0.2 if side == "z0" else rz1 - 0.2
                o.parts.append(_box(xc - 0.25, top, zc - 0.15, xc + 0.25, top + 0.2, zc + 0.15, col))
    elif cat == "counter":
        col = bld.color(["white", "light_gray", "gray"])
        o = bld.obj("sink", room.index, "kitchen sink")
        o.parts.append(_box(cx - 0.3, top, cz - 0.2, cx + 0.3, top + 0.05, cz + 0.2, col))
    elif cat == "furniture":
        col = bld.color(["yellow", "white", "orange"])
        o = bld.obj("lighting", room.index, f"{_color_word(col)} lamp".strip())
        o.parts.append(_box(cx - 0.12, top, cz - 0.12, cx + 0.12, top + 0.4, cz + 0.12, col))
