"""Demo trajectories: shortest paths planned on a house's navigability map (or walkable surface, over the
stairs), their R2R-like reference paths, and gt actions from the greedy follower stepping the mesh backend
(so replaying them reproduces ``locations`` exactly: :func:`replay_deviation`)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from solnav.pipeline.demo.houses import STOREY, House
from solnav.pipeline.demo.mp3d_scale import DetailedHouse
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.actions import Action, habitat_to_solnav, solnav_to_habitat
from solnav.pipeline.sim.base import PRESETS, Pose, SimConfig, quaternion_from_yaw, yaw_from_quaternion
from solnav.pipeline.sim.follow import dedup_locations, follow_waypoints
from solnav.pipeline.sim.mesh import LEVEL_TOLERANCE, PLAN_MARGIN, SNAP_DISTANCE, MeshSimulator
from solnav.pipeline.sim.navmap import NavGrid
from solnav.pipeline.sim.surface import SurfaceGrid

NAV_AGENT_HEIGHT = 1.5
"""The navigability map is rasterised for the tallest preset agent (R2R-CE); shorter agents reuse it."""
PLAN_RADIUS = max(float(p["agent"].radius) for p in PRESETS.values())  # type: ignore[attr-defined]
"""Reference paths keep clear of obstacles for the widest preset agent, so every preset can follow them."""
MIN_PATH, MAX_PATH = 5.0, 15.0


def sim_config(fmt: str) -> SimConfig:
    preset = "rxr_ce" if fmt == "rxr" else "r2r_ce"
    p = PRESETS[preset]
    return SimConfig(preset=preset, camera=p["camera"], agent=p["agent"], actions=p["actions"])  # type: ignore[arg-type]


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


def scene_trajectories(
    house: House, glb: Path, fmt: str, n_traj: int, rng: np.random.Generator
) -> list[dict[str, Any]]:
    """Trajectories of one scene: path, start pose, gt actions / locations (format's action space)."""
    cfg = sim_config(fmt)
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
