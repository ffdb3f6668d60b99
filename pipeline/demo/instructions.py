"""Templated instructions for a demo path: the rooms, doors and landmarks along it (R2R-style English
templates, stair templates for paths between floors, and a code-mixed Hindi template for RxR)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from solnav.pipeline.demo.houses import House
from solnav.pipeline.demo.mp3d_scale import DetailedHouse

SALIENT_SKIP = {
    "door",
    "wall",
    "floor",
    "ceiling",
    "window",
    "beam",
    "lighting",
    "column",
    "blinds",
    "curtain",
}


def _turn_word(before: np.ndarray, after: np.ndarray) -> str:
    """'left' / 'right' / 'straight' for a heading change (x, z vectors; y up)."""
    b = before / (np.linalg.norm(before) + 1e-12)
    a = after / (np.linalg.norm(after) + 1e-12)
    cross = a[0] * b[1] - a[1] * b[0]  # > 0: ``after`` points to the left of ``before``
    angle = math.degrees(math.acos(float(np.clip(a @ b, -1.0, 1.0))))
    if angle < 30:
        return "straight"
    if angle > 150:
        return "around"
    return "left" if cross > 0 else "right"


class _Describer:
    """Rooms and landmarks along a path, for the instruction templates."""

    def __init__(self, house: House):
        self.house = house
        self.salient = [o for o in house.objects if o.category not in SALIENT_SKIP]

    def rooms_along(self, pts: np.ndarray) -> list[tuple[int, int]]:
        """[(room, index of the first sample in it)] along densely sampled path points ((x, z), or
        (x, y, z) on a two-storey house's paths)."""
        seq: list[tuple[int, int]] = []
        rooms = (
            self.house.rooms_at(pts[:, [0, 2]], pts[:, 1]) if pts.shape[1] == 3 else self.house.rooms_at(pts)
        )
        for i, r in enumerate(rooms):
            if r >= 0 and (not seq or seq[-1][0] != r):
                seq.append((r, i))
        return seq

    def landmark(self, room: int, pts: np.ndarray, exclude: set[int]) -> str | None:
        cands = [o for o in self.salient if o.room == room and o.index not in exclude]
        if not cands:
            return None
        d = [float(np.min(np.linalg.norm(pts - o.center[[0, 2]], axis=1))) for o in cands]
        o = cands[int(np.argmin(d))]
        exclude.add(o.index)
        return o.label

    def door_word(self, at: np.ndarray) -> str:
        """The door nearest to a point of the path (where it crosses from one room to the next)."""
        doors = [o for o in self.house.objects if o.category == "door"]
        if not doors:
            return "door"
        return min(doors, key=lambda o: float(np.linalg.norm(o.center[[0, 2]] - at))).label


def _densify(path: list[np.ndarray], step: float = 0.25) -> np.ndarray:
    pts = [path[0]]
    for a, b in zip(path[:-1], path[1:], strict=True):
        n = max(1, int(math.ceil(np.linalg.norm(b - a) / step)))
        pts.extend(a + (b - a) * (k / n) for k in range(1, n + 1))
    return np.array(pts)


def _instructions(
    house: House, path: list[np.ndarray], start_yaw: float, rng: np.random.Generator, n: int
) -> list[str]:
    """``n`` different templated instructions naming the rooms, doors and landmarks along the path."""
    desc = _Describer(house)
    pts = _densify(path)
    seq = desc.rooms_along(pts)
    rooms = [house.rooms[r].kind for r, _ in seq]
    used: set[int] = set()
    marks = [desc.landmark(r, pts[i : i + 12], used) for r, i in seq]
    goal_room = seq[-1][0]
    goal_mark = desc.landmark(goal_room, pts[-2:], used) or "doorway"
    facing = np.array([-math.sin(start_yaw), -math.cos(start_yaw)])
    first = _turn_word(facing, path[1] - path[0])
    turns = []
    for _r, i in seq[1:]:
        a = pts[max(0, i - 6)]
        b = pts[i]
        c = pts[min(len(pts) - 1, i + 6)]
        turns.append(_turn_word(b - a, c - b))
    start_phrase = {
        "straight": "Walk forward",
        "around": "Turn around",
        "left": "Turn left",
        "right": "Turn right",
    }[first]

    def enter(k: int) -> str:
        t = turns[k - 1]
        verb = "go straight" if t in ("straight", "around") else f"turn {t}"
        return f"{verb} into the {rooms[k]}"

    out = []
    # Template 1: step by step through each room.
    door = desc.door_word(pts[seq[1][1]])
    s = [f"{start_phrase} and leave the {rooms[0]} through the {door}."]
    for k in range(1, len(rooms)):
        m = marks[k]
        s.append(
            f"{enter(k).capitalize()}" + (f" and walk past the {m}." if m and k < len(rooms) - 1 else ".")
        )
    s.append(f"Stop next to the {goal_mark}.")
    out.append(" ".join(s))
    # Template 2: landmark first, terse.
    via = f", passing the {marks[0]}" if marks[0] else ""
    mid = f" Continue through the {rooms[1]}." if len(rooms) > 2 else ""
    out.append(
        f"Exit the {rooms[0]}{via} and go through the {door}.{mid} "
        f"Enter the {rooms[-1]} and wait by the {goal_mark}."
    )
    # Template 3: goal oriented.
    last = f"turn {turns[-1]} and stop" if turns[-1] in ("left", "right") else "stop"
    via3 = f" by way of the {rooms[1]}" if len(rooms) > 2 else ""
    out.append(f"Go to the {rooms[-1]}{via3}. Once you are inside, {last} in front of the {goal_mark}.")
    order = rng.permutation(len(out))[:n]
    return [out[int(i)] for i in order]


def hindi_text(house: House, path: list[np.ndarray]) -> str:
    """A code-mixed Hindi template (room and object names stay English, as in many RxR hi-IN texts)."""
    desc = _Describer(house)
    pts = _densify(path)
    seq = desc.rooms_along(pts)
    goal = desc.landmark(seq[-1][0], pts[-2:, [0, -1]], set()) or "doorway"
    stairs = ""
    if len(path[0]) == 3:  # over the stairs: up (ऊपर) or down (नीचे)
        stairs = f", सीढ़ियों से {'ऊपर' if path[-1][1] > path[0][1] else 'नीचे'} जाइए और "
    return (
        f"{house.rooms[seq[0][0]].kind} से बाहर निकलिए{stairs or ' और '}{house.rooms[seq[-1][0]].kind} में "
        f"जाइए। {goal} के पास रुक जाइए।"
    )


def _stair_instructions(
    house: House, path: list[np.ndarray], start_yaw: float, rng: np.random.Generator, n: int
) -> list[str]:
    """``n`` different templated instructions for a path (x, y, z points) from one floor to the other."""
    desc = _Describer(house)
    pts = _densify(path)
    seq = desc.rooms_along(pts)
    start, goal = house.rooms[seq[0][0]], house.rooms[seq[-1][0]]
    stair_room = next(
        r for r in house.rooms if r.level == start.level and np.allclose(r.lo, house.rooms[0].lo)
    )
    way, floor = ("up", "upper") if path[-1][1] > path[0][1] else ("down", "lower")
    used: set[int] = set()
    goal_mark = desc.landmark(goal.index, pts[-2:, [0, 2]], used) or "doorway"
    start_mark = desc.landmark(start.index, pts[:12, [0, 2]], used)
    facing = np.array([-math.sin(start_yaw), -math.cos(start_yaw)])
    first = _turn_word(facing, (path[1] - path[0])[[0, 2]])
    start_phrase = {
        "straight": "Walk forward",
        "around": "Turn around",
        "left": "Turn left",
        "right": "Turn right",
    }[first]
    passing = f", passing the {start_mark}," if start_mark else ""
    out = [
        f"{start_phrase} and walk to the staircase in the {stair_room.kind}. Go {way} the stairs, then go "
        f"into the {goal.kind} and stop next to the {goal_mark}.",
        f"Leave the {start.kind}{passing} and take the stairs {way} to the {floor} floor. Enter the "
        f"{goal.kind} and wait by the {goal_mark}.",
        f"Go {way}stairs to the {goal.kind}. Once you are inside, stop in front of the {goal_mark}.",
    ]
    order = rng.permutation(len(out))[:n]
    return [out[int(i)] for i in order]


def texts(house: House, traj: dict[str, Any], rng: np.random.Generator, n: int) -> list[str]:
    """The trajectory's templated instructions: over the stairs, or on one floor."""
    make = _stair_instructions if len(traj["path"][0]) == 3 else _instructions
    return make(described(house, traj), traj["path"], traj["yaw"], rng, n)


def described(house: House, traj: dict[str, Any]) -> House:
    """The house an instruction describes: a Matterport-scale house's path is on one of its floors."""
    return house.storey_view(traj["level"]) if isinstance(house, DetailedHouse) else house
