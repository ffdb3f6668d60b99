"""``pipeline demo``: synthetic MP3D-format houses and R2R-CE / RxR-CE format episodes.

Layout (``docs/contracts.md``)::

    {out}/scene_datasets/synthetic/mp3d.scene_dataset_config.json       (habitat-sim's MP3D stage frame)
    {out}/scene_datasets/synthetic/{scene}/{scene}.glb | _semantic.ply | .house | .navmap.npz
    {out}/datasets/R2R_VLNCE_synthetic/{split}/{split}.json.gz | {split}_gt.json.gz          (fmt="r2r")
    {out}/datasets/RxR_VLNCE_synthetic/{split}/{split}_{role}.json.gz | ..._{role}_gt.json.gz  (fmt="rxr")

Scenes are stored z-up like MP3D, so reading them goes through the real loader's axis transform. Each
trajectory is a shortest path (visibility graph on the navigability map, eroded for the widest preset agent)
from a room to a room one or two doorways away, 5-15 m long; its gt actions come from the greedy follower of
the format's action space (R2R: 15 deg, RxR: 30 deg) stepping the mesh backend, so replaying them reproduces
``locations`` exactly. In a two-storey house (``generate(two_storey=...)``) every path goes between the floors
over the stairs: planned on the walkable surface (3D points; positions carry each floor's y and the treads'
heights) and measured with cross-floor geodesics. ``episodes_per_scene`` counts trajectories; each gets up to
three templated instructions (R2R) or one guide and one follower instruction (RxR). Everything is seeded:
the same arguments give byte-identical files.
"""

from __future__ import annotations

import gzip
import json
import math
import re
import time
from pathlib import Path
from typing import Any

import numpy as np

from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.actions import Action, solnav_to_habitat
from solnav.pipeline.obs.semantics import MPCAT40_INDEX
from solnav.pipeline.sim.base import PRESETS, Pose, SimConfig, quaternion_from_yaw, yaw_from_quaternion
from solnav.pipeline.sim.follow import dedup_locations, follow_waypoints
from solnav.pipeline.sim.mesh import LEVEL_TOLERANCE, PLAN_MARGIN, SNAP_DISTANCE, MeshSimulator, nav_file
from solnav.pipeline.sim.mp3d_scale import DetailedHouse, mp3d_scale_house
from solnav.pipeline.sim.navmap import NavGrid
from solnav.pipeline.sim.scene_io import (
    HouseCategory,
    HouseObject,
    HouseRegion,
    world_to_mp3d,
    write_dataset_config,
    write_glb,
    write_house,
    write_semantic_ply,
)
from solnav.pipeline.sim.surface import SurfaceGrid
from solnav.pipeline.sim.synthetic import CEILING, REGION_CODE, STOREY, House, build_house

SPLITS = ("train", "val_seen", "val_unseen")
R2R_DIR = "R2R_VLNCE_synthetic"
RXR_DIR = "RxR_VLNCE_synthetic"
NAV_AGENT_HEIGHT = 1.5
"""The navigability map is rasterised for the tallest preset agent (R2R-CE); shorter agents reuse it."""
PLAN_RADIUS = max(float(p["agent"].radius) for p in PRESETS.values())  # type: ignore[attr-defined]
"""Reference paths keep clear of obstacles for the widest preset agent, so every preset can follow them."""
MIN_PATH, MAX_PATH = 5.0, 15.0
SUCCESS_RADIUS = 3.0
MAX_TOKENS = 200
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


def _sim_config(fmt: str) -> SimConfig:
    preset = "rxr_ce" if fmt == "rxr" else "r2r_ce"
    p = PRESETS[preset]
    return SimConfig(preset=preset, camera=p["camera"], agent=p["agent"], actions=p["actions"])  # type: ignore[arg-type]


def _write_json_gz(path: Path, obj: Any) -> None:
    """Deterministic gzip (no timestamp, no file name in the header)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    data = json.dumps(obj, separators=(",", ":")).encode()
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("wb") as raw, gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) as gz:
        gz.write(data)
    tmp.replace(path)


# ------------------------------------------------------------------------------------------ scenes


def write_scene(house: House, scene_dir: Path) -> dict[str, Any]:
    """The MP3D-format files of one house; returns mesh statistics."""
    scene_dir.mkdir(parents=True, exist_ok=True)
    verts, faces, colors, oids = house.mesh()
    file_verts = world_to_mp3d(verts)
    name = house.name
    write_glb(scene_dir / f"{name}.glb", file_verts, faces, colors)
    write_semantic_ply(scene_dir / f"{name}_semantic.ply", file_verts, faces, oids)
    used = sorted({o.category for o in house.objects}, key=lambda c: MPCAT40_INDEX[c])
    cat_index = {c: i for i, c in enumerate(used)}
    categories = [
        HouseCategory(i, i + 1, c.replace("_", " "), MPCAT40_INDEX[c], c) for c, i in cat_index.items()
    ]
    regions = []
    for r in house.rooms:
        c = world_to_mp3d(np.array([[r.center[0], r.y + 1.3, r.center[1]]]))[0]
        regions.append(HouseRegion(r.index, r.level, REGION_CODE[r.kind], (c[0], c[1], c[2])))
    objects = []
    for o in house.objects:
        c = world_to_mp3d(o.center[None])[0]
        objects.append(HouseObject(o.index, o.room, cat_index[o.category], (c[0], c[1], c[2])))
    lo = world_to_mp3d(np.array([[verts[:, 0].min(), -0.05, verts[:, 2].max()]]))[0]
    top = CEILING + 0.05 + (house.storeys - 1) * STOREY
    hi = world_to_mp3d(np.array([[verts[:, 0].max(), top, verts[:, 2].min()]]))[0]
    write_house(scene_dir / f"{name}.house", name, categories, regions, objects, (lo, hi))
    return {"faces": int(len(faces)), "objects": len(house.objects), "categories": used}


# ---------------------------------------------------------------------------------------- episodes


def _tokenize(text: str) -> list[str]:
    return re.findall(r"[\w']+|[.,!?;]", text.lower())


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


def _hindi(house: House, path: list[np.ndarray]) -> str:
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


def _texts(house: House, traj: dict[str, Any], rng: np.random.Generator, n: int) -> list[str]:
    """The trajectory's templated instructions: over the stairs, or on one floor."""
    make = _stair_instructions if len(traj["path"][0]) == 3 else _instructions
    return make(_described(house, traj), traj["path"], traj["yaw"], rng, n)


def _described(house: House, traj: dict[str, Any]) -> House:
    """The house an instruction describes: a Matterport-scale house's path is on one of its floors."""
    return house.storey_view(traj["level"]) if isinstance(house, DetailedHouse) else house


def _adjacency(house: House) -> dict[int, set[int]]:
    """Rooms joined by a doorway."""
    adj: dict[int, set[int]] = {r.index: set() for r in house.rooms}
    for d in house.doors:
        adj[d.rooms[0]].add(d.rooms[1])
        adj[d.rooms[1]].add(d.rooms[0])
    return adj


def _plan_trajectory(
    house: House, plan: NavGrid, rng: np.random.Generator, free_cells: np.ndarray, room_of_cell: np.ndarray
) -> list[np.ndarray] | None:
    """A shortest path from one room to a room 1-2 doorways away, 5-15 m long."""
    n_rooms = len(house.rooms)
    adj = _adjacency(house)
    for _ in range(60):
        a = int(rng.integers(n_rooms))
        hop1 = sorted(adj[a])
        hop2 = sorted({c for b in hop1 for c in adj[b]} - {a} - set(hop1))
        targets = hop2 if hop2 and rng.random() < 0.6 else hop1
        if not targets:
            continue
        b = targets[int(rng.integers(len(targets)))]
        sa = free_cells[room_of_cell == a]
        sb = free_cells[room_of_cell == b]
        if len(sa) == 0 or len(sb) == 0:
            continue
        p0 = sa[int(rng.integers(len(sa)))]
        p1 = sb[int(rng.integers(len(sb)))]
        path = plan.shortest_path(p0, p1)
        if path is None:
            continue
        if MIN_PATH <= _length(path) <= MAX_PATH:
            return path
    return None


def _length(path: list[np.ndarray]) -> float:
    return float(sum(np.linalg.norm(q - p) for p, q in zip(path[:-1], path[1:], strict=True)))


def _plan_stair_trajectory(
    house: House, plan: SurfaceGrid, rng: np.random.Generator, nodes: np.ndarray, room_of_node: np.ndarray
) -> list[np.ndarray] | None:
    """A shortest path (x, y, z points) over the stairs, from the stairwell's room or a room next to it
    on one floor to the same on the other floor, 5-15 m long."""
    adj = _adjacency(house)
    stair = [
        next(r.index for r in house.rooms if r.level == lv and np.allclose(r.lo, house.rooms[0].lo))
        for lv in (0, 1)
    ]
    for _ in range(60):
        ends = []
        for lv in (0, 1) if rng.random() < 0.5 else (1, 0):
            near = [stair[lv], *sorted(adj[stair[lv]])]
            cells = nodes[room_of_node == near[int(rng.integers(len(near)))]]
            ends.append(cells[int(rng.integers(len(cells)))] if len(cells) else None)
        if ends[0] is None or ends[1] is None:
            continue
        path = plan.path(ends[0], ends[1], SNAP_DISTANCE, LEVEL_TOLERANCE)
        if path is not None and MIN_PATH <= _length(path) <= MAX_PATH:
            return path
    return None


def _floor_cells(sim: MeshSimulator, view: House, level: int) -> tuple[NavGrid, np.ndarray, np.ndarray]:
    """(planning grid, free cell centres (x, z), room of each in ``view``) of one floor of a house."""
    plan = sim.nav_grid(level * STOREY, PLAN_RADIUS + PLAN_MARGIN)
    rr, cc = np.nonzero(plan.ok)
    cells = plan.origin + (np.stack([cc, rr], axis=1) + 0.5) * plan.cell
    return plan, cells, view.rooms_at(cells)


def _waypoints(path: list[np.ndarray], spacing: float = 2.5) -> list[np.ndarray]:
    """R2R-like reference path: the path's corners plus points so that no gap exceeds ``spacing``."""
    out = [path[0]]
    for a, b in zip(path[:-1], path[1:], strict=True):
        n = max(1, int(math.ceil(np.linalg.norm(b - a) / spacing)))
        out.extend(a + (b - a) * (k / n) for k in range(1, n + 1))
    return out


def _scene_episodes(
    house: House, glb: Path, fmt: str, n_traj: int, rng: np.random.Generator
) -> list[dict[str, Any]]:
    """Trajectories of one scene: path, start pose, gt actions / locations (format's action space)."""
    cfg = _sim_config(fmt)
    sim = MeshSimulator(cfg)
    sim.open_scene(glb)
    level = 0  # the floor of the path being planned (a Matterport-scale house has 2-3)
    if isinstance(house, DetailedHouse):  # each path on one floor, any floor
        views = [house.storey_view(lv) for lv in range(house.storeys)]
        floors = [_floor_cells(sim, views[lv], lv) for lv in range(house.storeys)]

        def planner() -> list[np.ndarray] | None:
            nonlocal level
            level = int(rng.integers(house.storeys))
            plan, cells, room_of_cell = floors[level]
            return _plan_trajectory(views[level], plan, rng, cells, room_of_cell)
    elif house.storeys > 1:
        surface = sim.surface_grid(PLAN_RADIUS + PLAN_MARGIN)
        if surface is None:
            raise PipelineError(f"{glb}: the staircase does not connect the floors")
        ll, rr, cc = np.nonzero(surface.ok)
        ys = surface.height[ll, rr, cc]
        on_floor = np.min(np.abs(ys[:, None] - np.array([0.0, STOREY])[None]), axis=1) < 1e-6
        xz = surface.origin + (np.stack([cc, rr], axis=1) + 0.5) * surface.cell
        cells = np.stack([xz[:, 0], ys, xz[:, 1]], axis=1)[on_floor]
        room_of_cell = house.rooms_at(cells[:, [0, 2]], cells[:, 1])

        def planner() -> list[np.ndarray] | None:
            return _plan_stair_trajectory(house, surface, rng, cells, room_of_cell)
    else:
        plan = sim.nav_grid(0.0, PLAN_RADIUS + PLAN_MARGIN)
        rr, cc = np.nonzero(plan.ok)
        cells = plan.origin + (np.stack([cc, rr], axis=1) + 0.5) * plan.cell
        room_of_cell = house.rooms_at(cells)

        def planner() -> list[np.ndarray] | None:
            return _plan_trajectory(house, plan, rng, cells, room_of_cell)

    trajectories = []
    attempts = 0
    while len(trajectories) < n_traj and attempts < n_traj * 10:
        attempts += 1
        path = planner()
        if path is None:
            continue
        waypoints = _waypoints(path)
        y = level * STOREY
        pts3 = [np.array([p[0], y, p[1]]) if len(p) == 2 else np.asarray(p) for p in waypoints]
        yaw = float(rng.uniform(-math.pi, math.pi))
        q = quaternion_from_yaw(yaw)
        start = Pose(pts3[0], yaw_from_quaternion(q))
        actions, positions, done = follow_waypoints(sim, start, pts3[1:], cfg.actions.forward_m / 2)
        final = float(np.linalg.norm(positions[-1] - pts3[-1]))
        if not done or final > 0.5:
            continue
        trajectories.append(
            {
                "path": path,
                "reference_path": [[float(v) for v in p] for p in pts3],
                "start_position": [float(v) for v in pts3[0]],
                "start_rotation": q,
                "yaw": start.yaw,
                "goal": [float(v) for v in pts3[-1]],
                "geodesic_distance": sim.geodesic_distance(pts3[0], pts3[-1]),
                "actions": solnav_to_habitat(actions),
                "forward_steps": sum(1 for a in actions if a == Action.MOVE_FORWARD),
                "locations": dedup_locations(pts3[0], positions),
                **({"level": level} if isinstance(house, DetailedHouse) else {}),
            }
        )
    sim.close()
    return trajectories


def replay_deviation(sim: MeshSimulator, traj: dict[str, Any]) -> tuple[float, float]:
    """(max deviation from gt ``locations`` in m, final distance to the goal) replaying gt actions."""
    from solnav.pipeline.obs.actions import habitat_to_solnav

    start = np.asarray(traj["start_position"], dtype=np.float64)
    sim.set_pose(Pose(start, yaw_from_quaternion(traj["start_rotation"])))
    positions = []
    for a in habitat_to_solnav(traj["actions"]):
        sim.step(a)
        positions.append(sim.get_pose().position)
    locs = np.array(dedup_locations(start, positions))
    gt = np.array(traj["locations"])
    if locs.shape != gt.shape:
        return math.inf, math.inf
    dev = float(np.max(np.linalg.norm(locs - gt, axis=1)))
    final = float(np.linalg.norm(locs[-1] - np.asarray(traj["goal"])))
    return dev, final


# -------------------------------------------------------------------------------------------- files


def _episode_record(
    e: dict[str, Any], episode_id: Any, trajectory_id: Any, instruction: dict[str, Any]
) -> dict:
    """The fields R2R-CE and RxR-CE episodes share (ids are ints in R2R, strings in RxR)."""
    t = e["traj"]
    return {
        "episode_id": episode_id,
        "trajectory_id": trajectory_id,
        "scene_id": e["scene_id"],
        "start_position": t["start_position"],
        "start_rotation": t["start_rotation"],
        "info": {"geodesic_distance": t["geodesic_distance"]},
        "goals": [{"position": t["goal"], "radius": SUCCESS_RADIUS}],
        "instruction": instruction,
        "reference_path": t["reference_path"],
    }


def _gt_record(t: dict[str, Any]) -> dict[str, Any]:
    return {"actions": t["actions"], "forward_steps": t["forward_steps"], "locations": t["locations"]}


def _r2r_files(root: Path, split_eps: dict[str, list[dict[str, Any]]]) -> None:
    words = sorted({w for eps in split_eps.values() for e in eps for w in _tokenize(e["text"])})
    itos = ["<PAD>", "<UNK>", *words]
    stoi = {w: i for i, w in enumerate(itos)}
    vocab = {
        "word_list": itos,
        "word2idx_dict": stoi,
        "itos": itos,
        "stoi": stoi,
        "num_vocab": len(itos),
        "UNK_INDEX": 1,
        "PAD_INDEX": 0,
    }
    for split in SPLITS:
        episodes, gt = [], {}
        for e in split_eps[split]:
            t = e["traj"]
            tokens = [stoi.get(w, 1) for w in _tokenize(e["text"])][:MAX_TOKENS]
            instruction = {
                "instruction_text": e["text"],
                "instruction_tokens": tokens + [0] * (MAX_TOKENS - len(tokens)),
            }
            episodes.append(_episode_record(e, e["episode_id"], e["trajectory_id"], instruction))
            gt[str(e["episode_id"])] = _gt_record(t)
        d = root / split
        _write_json_gz(d / f"{split}.json.gz", {"episodes": episodes, "instruction_vocab": vocab})
        _write_json_gz(d / f"{split}_gt.json.gz", gt)


def _rxr_files(root: Path, split_eps: dict[str, list[dict[str, Any]]]) -> None:
    for split in SPLITS:
        for role in ("guide", "follower"):
            episodes, gt = [], {}
            for e in split_eps[split]:
                if e["role"] != role:
                    continue
                t = e["traj"]
                words = e["text"].split()
                timed = [
                    {"word": w, "start_time": round(0.4 * i, 2), "end_time": round(0.4 * i + 0.35, 2)}
                    for i, w in enumerate(words)
                ]
                instruction = {
                    "instruction_id": str(e["instruction_id"]),
                    "instruction_text": e["text"],
                    "language": e["language"],
                    "annotator_id": str(e["annotator_id"]),
                    "edit_distance": e["edit_distance"],
                    "timed_instruction": timed,
                }
                episodes.append(
                    _episode_record(e, str(e["episode_id"]), str(e["trajectory_id"]), instruction)
                )
                gt[str(e["episode_id"])] = _gt_record(t)
            d = root / split
            _write_json_gz(d / f"{split}_{role}.json.gz", {"episodes": episodes})
            _write_json_gz(d / f"{split}_{role}_gt.json.gz", gt)


class _Writer:
    """Scenes and episodes as :func:`generate` writes them: one house at a time, episode and trajectory
    ids counted in the order houses are added, so extra validation houses and paths added after the
    default ones leave the default episodes (and so the training data) as they were."""

    def __init__(self, out: Path, seed: int, fmt: str) -> None:
        self.out, self.seed, self.fmt = out, seed, fmt
        self.scene_root = out / "scene_datasets" / "synthetic"
        self.scene_root.mkdir(parents=True, exist_ok=True)
        write_dataset_config(self.scene_root)
        self.split_eps: dict[str, list[dict[str, Any]]] = {s: [] for s in SPLITS}
        self.scene_info: list[dict[str, Any]] = []
        self.categories: set[str] = set()
        self.episode_id = 1 if fmt == "r2r" else 0
        self.trajectory_id = 1
        self.max_dev, self.max_final = 0.0, 0.0
        self.replay_sim = MeshSimulator(_sim_config(fmt))

    def name(self, i: int) -> str:
        return f"synth{self.seed % 1000:03d}_{i:02d}"

    def house(self, i: int, kind: str) -> tuple[House, Path, np.random.Generator, dict[str, Any]]:
        """Build and write house ``i`` (``plain``, ``two_storey`` or ``mp3d``-scale, its navigability map
        included): the house, its glb, the random generator that goes on to plan its paths, and its
        file statistics."""
        name = self.name(i)
        rng = np.random.default_rng([self.seed, i])
        if kind == "mp3d":
            house: House = mp3d_scale_house(name, rng)
        else:
            house = build_house(name, rng, two_storey=kind == "two_storey")
        scene_dir = self.scene_root / name
        stats = write_scene(house, scene_dir)
        self.categories.update(stats["categories"])
        glb = scene_dir / f"{name}.glb"
        nf = nav_file(glb)
        nf.unlink(missing_ok=True)
        nav_sim = MeshSimulator(_sim_config("r2r"))
        nav_sim.open_scene(glb)
        nav_sim.navmap(0.0, NAV_AGENT_HEIGHT).save(nf)
        return house, glb, rng, {k: v for k, v in stats.items() if k != "categories"}

    def paths(self, house: House, glb: Path, n: int, rng: np.random.Generator, split_of: Any) -> int:
        """Plan ``n`` trajectories in a house and add their episodes; ``split_of(k, count)`` names the
        split of the k-th. Returns how many were planned."""
        trajs = _scene_episodes(house, glb, self.fmt, n, rng)
        self.replay_sim.open_scene(glb)
        for k, t in enumerate(trajs):
            dev, final = replay_deviation(self.replay_sim, t)
            self.max_dev, self.max_final = max(self.max_dev, dev), max(self.max_final, final)
            self._episodes(house, t, glb, rng, split_of(k, len(trajs)))
            self.trajectory_id += 1
        return len(trajs)

    def _episodes(
        self, house: House, t: dict[str, Any], glb: Path, rng: np.random.Generator, split: str
    ) -> None:
        scene_id = f"synthetic/{glb.stem}/{glb.name}"
        if self.fmt == "r2r":
            n_instr = 3 if rng.random() < 0.8 else 2
            for text in _texts(house, t, rng, n_instr):
                self._add(split, {"text": text, "traj": t, "scene_id": scene_id})
            return
        langs = ["en-US", "en-IN", "hi-IN"]
        for role in ("guide", "follower"):
            lang = langs[int(rng.integers(len(langs)))]
            hindi = lang == "hi-IN"
            text = _hindi(_described(house, t), t["path"]) if hindi else _texts(house, t, rng, 1)[0]
            extra = {"instruction_id": self.episode_id, "role": role, "language": lang}
            extra.update(annotator_id=int(rng.integers(100)), edit_distance=round(float(rng.random()), 3))
            self._add(split, {"text": text, "traj": t, "scene_id": scene_id, **extra})

    def _add(self, split: str, episode: dict[str, Any]) -> None:
        ids = {"episode_id": self.episode_id, "trajectory_id": self.trajectory_id}
        self.split_eps[split].append({**ids, **episode})
        self.episode_id += 1

    def summary(self, t0: float) -> dict[str, Any]:
        """Write the episode files; the JSON-able summary of everything written."""
        ds_root = self.out / "datasets" / (R2R_DIR if self.fmt == "r2r" else RXR_DIR)
        (_r2r_files if self.fmt == "r2r" else _rxr_files)(ds_root, self.split_eps)
        eps = self.split_eps
        return {
            "out": str(self.out),
            "format": self.fmt,
            "seed": self.seed,
            "scenes": self.scene_info,
            "episodes": {s: len(v) for s, v in eps.items()},
            "trajectories": {s: len({e["trajectory_id"] for e in v}) for s, v in eps.items()},
            "gt_steps": {
                s: int(sum(len(t["actions"]) for t in {id(e["traj"]): e["traj"] for e in v}.values()))
                for s, v in eps.items()
            },
            "categories": sorted(self.categories, key=lambda c: MPCAT40_INDEX[c]),
            "replay_max_location_deviation_m": self.max_dev,
            "replay_max_final_distance_m": self.max_final,
            "episodes_dir": str(ds_root),
            "scenes_dir": str(self.out / "scene_datasets"),
            "seconds": round(time.perf_counter() - t0, 2),
        }


def _seen_split(k: int, count: int) -> str:
    """Every 4th path of a seen scene is val_seen (the last one when a scene has 2-3 paths)."""
    held = k % 4 == 3 or (2 <= count < 4 and k == count - 1)
    return "val_seen" if held else "train"


def _unseen_split(k: int, count: int) -> str:
    return "val_unseen"


def _val_seen_split(k: int, count: int) -> str:
    return "val_seen"


def generate(
    out: Path,
    scenes: int,
    episodes_per_scene: int,
    seed: int,
    fmt: str,
    progress: bool = True,
    two_storey: int = 0,
    unseen_scenes: int = 0,
    val_seen_paths: int = 0,
    mp3d_scale: int = 0,
) -> dict[str, Any]:
    """Write the demo scenes and episodes under ``out``; returns a JSON-able summary. The last
    ``mp3d_scale`` scenes are Matterport-scale houses (:mod:`pipeline.sim.mp3d_scale`: 2-3 floors,
    18-27 rooms, 0.6-1M triangles; each path on one floor); the ``two_storey`` scenes before them are
    two-storey houses whose paths all take the stairs (the others, and so the default output, are as
    without either).

    Larger validation splits without more training data: ``unseen_scenes`` more houses whose
    ``episodes_per_scene`` paths are all val_unseen, and ``val_seen_paths`` more paths in every seen house,
    all val_seen. They are drawn from their own seeds after the default houses, so the training episodes
    and the default validation episodes keep their scenes, paths, texts and ids."""
    if fmt not in ("r2r", "rxr"):
        raise PipelineError(f"--format: expected 'r2r' or 'rxr', got {fmt!r}")
    if scenes < 1 or episodes_per_scene < 1:
        raise PipelineError(
            f"--scenes / --episodes-per-scene must be >= 1, got {scenes}, {episodes_per_scene}"
        )
    if not 0 <= two_storey <= scenes:
        raise PipelineError(f"--two-storey: expected 0..{scenes} (at most --scenes), got {two_storey}")
    if not 0 <= mp3d_scale <= scenes - two_storey:
        raise PipelineError(
            f"--mp3d-scale: expected 0..{scenes - two_storey} (--scenes minus --two-storey), got {mp3d_scale}"
        )
    if unseen_scenes < 0 or val_seen_paths < 0:
        raise PipelineError(
            f"--unseen-scenes / --val-seen-paths: expected >= 0, got {unseen_scenes}, {val_seen_paths}"
        )
    t0 = time.perf_counter()
    w = _Writer(Path(out), seed, fmt)
    n_unseen = scenes // 4 if scenes >= 4 else (1 if scenes >= 2 else 0)
    unseen = {int(i) for i in np.random.default_rng([seed, 7]).permutation(scenes)[:n_unseen]}
    from rich.progress import track

    total = scenes + unseen_scenes
    houses = track(range(total), description="demo scenes") if progress else range(total)
    seen: list[tuple[int, House, Path]] = []
    for i in houses:
        extra = i >= scenes
        kind = "mp3d" if not extra and i >= scenes - mp3d_scale else "plain"
        if not extra and scenes - mp3d_scale - two_storey <= i < scenes - mp3d_scale:
            kind = "two_storey"
        house, glb, rng, stats = w.house(i, kind)
        held = extra or i in unseen
        n = w.paths(house, glb, episodes_per_scene, rng, _unseen_split if held else _seen_split)
        info = {"scene": glb.stem, "split": "val_unseen" if held else "train/val_seen", "trajectories": n}
        w.scene_info.append({**info, **stats, **({"storeys": house.storeys} if house.storeys > 1 else {})})
        if not held:
            seen.append((i, house, glb))
        if i == scenes - 1 and val_seen_paths:  # after every default house, before the extra ones
            for j, h, g in seen:
                w.paths(h, g, val_seen_paths, np.random.default_rng([seed, j, 1]), _val_seen_split)
    return w.summary(t0)
