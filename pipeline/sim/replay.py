"""Pose replay: the poses of a gt trajectory taken from its recorded ``locations``, not from stepping
this backend's navigation.

VLN-CE's ``{split}_gt.json.gz`` ``locations`` are where habitat's agent stood: the start, then the
position after every action, consecutive duplicates dropped (the same rule as VLN-CE's nDTW measure
builds the agent's path with, ``habitat_extensions/measures.py``), so turns and forward steps that did not
move add no point. Replaying the actions on another navigation map (the mesh backend's grid, another
habitat-sim build) can block or slide where habitat did not and drift; pose replay instead puts the agent
at the recorded location after every forward step that moved, with the heading integrated from the start
rotation (habitat's forward steps never turn the agent, sliding or not).

Which forward steps moved is known from the counts when every forward step added a point; when some were
blocked (more forward steps than new locations) the backend's own step from the recorded pose breaks the
tie, and the count rule still forces every location to be used, in order.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from solnav.pipeline.obs.actions import Action
from solnav.pipeline.sim.base import Pose, Simulator

START_TOLERANCE = 0.01
"""A first location within 1 cm of the start pose is the start itself (VLN-CE's gt includes it)."""
MOVED = 1e-3
"""A backend step that moves less than 1 mm did not move (blocked)."""
STEP_TOLERANCE = 0.05
"""How much farther than one forward step (horizontally, in metres) consecutive gt locations may lie."""
CLIMB_LIMIT = 0.5
"""How far up or down (metres) one forward step may take the agent (a stair step, not a storey)."""
BLOCKED_SHARE = 0.25
"""The share of forward steps that may have added no location (blocked by an obstacle)."""


@dataclass
class Replay:
    """One trajectory as convert writes it: the actions, every step's grids and pose, the final position,
    and where the poses came from. The simulator replay and the recorded-frames playback both return it."""

    actions: list[int]
    frames: list[dict]
    poses: list[tuple[np.ndarray, float]]
    final_position: np.ndarray
    timing: dict[str, float]
    mode: str = "simulate"
    """How the poses were made: ``pose`` (from the gt locations), ``simulate`` or ``recorded``."""
    disagreements: int | None = None
    """Pose replay: forward steps this backend's own step would have blocked or moved otherwise."""


@dataclass(frozen=True)
class PoseTrack:
    """The poses before each action, the pose after the last one, and the forward steps where this
    backend's own step disagreed with the gt (moved where habitat was blocked, or the reverse)."""

    poses: list[Pose]
    final: Pose
    disagreements: int


def usable_locations(
    start: Sequence[float], locations: Sequence[Sequence[float]] | None, forwards: int
) -> bool:
    """Whether ``locations`` can drive pose replay: present, and no more new points than forward steps."""
    if not locations:
        return False
    return len(_targets(np.asarray(start, dtype=np.float64), locations)) <= forwards


def location_problem(
    start: Sequence[float], locations: Sequence[Sequence[float]], actions: Sequence[int], forward_m: float
) -> str | None:
    """Why gt ``locations`` cannot be where ``actions`` (SOL-Nav ids) took the agent, else None: more
    new points than forward steps, more than :data:`BLOCKED_SHARE` of the forward steps adding none (a
    truncated list), or a point farther than one forward step (+ :data:`STEP_TOLERANCE` horizontally,
    :data:`CLIMB_LIMIT` vertically) from the one before it (a point outside the scene)."""
    origin = np.asarray(start, dtype=np.float64)
    targets = _targets(origin, locations)
    skipped = len(locations) - len(targets)
    forwards = sum(int(a) == Action.MOVE_FORWARD for a in actions)
    if len(targets) > forwards:
        return f"{len(targets)} new locations for {forwards} forward steps"
    if forwards - len(targets) > BLOCKED_SHARE * forwards:
        return (
            f"{len(targets)} new locations for {forwards} forward steps: more than "
            f"{BLOCKED_SHARE:.0%} of the forward steps would have been blocked (a truncated list?)"
        )
    prev = origin
    for i, p in enumerate(targets):
        flat = float(np.hypot(p[0] - prev[0], p[2] - prev[2]))
        climb = float(abs(p[1] - prev[1]))
        if flat > forward_m + STEP_TOLERANCE or climb > CLIMB_LIMIT:
            return (
                f"locations[{i + skipped}] lies {flat:.3g} m across and {climb:.3g} m up or down from the "
                f"point before it; one forward step is {forward_m:g} m"
            )
        prev = p
    return None


def _targets(start: np.ndarray, locations: Sequence[Sequence[float]]) -> list[np.ndarray]:
    pts = [np.asarray(p, dtype=np.float64) for p in locations]
    if pts and np.linalg.norm(pts[0] - start) <= START_TOLERANCE:
        pts = pts[1:]
    return pts


def pose_track(
    sim: Simulator, start: Pose, actions: Sequence[int], locations: Sequence[Sequence[float]]
) -> PoseTrack:
    """The gt trajectory's poses from ``locations`` (see the module docstring); ``actions`` are SOL-Nav
    ids. Uses ``sim`` only to break ties between blocked and moving forward steps (:meth:`place` +
    :meth:`step`); check :func:`usable_locations` first."""
    turn = math.radians(sim.config.actions.turn_deg)
    position = np.asarray(start.position, dtype=np.float64).copy()
    yaw = float(start.yaw)
    targets = _targets(position, locations)
    k, forwards_left = 0, sum(int(a) == Action.MOVE_FORWARD for a in actions)
    poses: list[Pose] = []
    disagreements = 0
    for a in map(int, actions):
        poses.append(Pose(position.copy(), yaw))
        if a in (Action.TURN_LEFT, Action.TURN_RIGHT):
            yaw = math.remainder(yaw + (turn if a == Action.TURN_LEFT else -turn), 2 * math.pi)
        elif a == Action.MOVE_FORWARD:
            sim.place(Pose(position, yaw))
            sim.step(Action.MOVE_FORWARD)
            backend_moved = float(np.linalg.norm(sim.get_pose().position - position)) > MOVED
            left = len(targets) - k
            moved = left > 0 and (backend_moved or forwards_left <= left)
            disagreements += moved != backend_moved
            if moved:
                position = targets[k].copy()
                k += 1
            forwards_left -= 1
    return PoseTrack(poses, Pose(position, yaw), int(disagreements))
