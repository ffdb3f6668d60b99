"""Expert actions from a greedy geodesic follower, through the Simulator protocol (either backend).

The procedure of ``docs/formats.md`` ("Re-deriving expert actions"): from the start pose, for each
waypoint ask the follower for actions until it answers STOP (never sending the intermediate STOPs),
then append one final STOP. The demo generator makes its gt actions this way, so re-deriving them in
the same action space reproduces them.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from solnav.pipeline.obs.actions import Action
from solnav.pipeline.sim.base import Pose, Simulator


def follow_waypoints(
    sim: Simulator,
    start: Pose,
    waypoints: Sequence[Sequence[float]],
    goal_radius: float,
    max_steps: int = 500,
) -> tuple[list[Action], list[np.ndarray], bool]:
    """(SOL-Nav actions ending with STOP, positions after each action, finished within ``max_steps``)."""
    sim.set_pose(start)
    actions: list[Action] = []
    positions: list[np.ndarray] = []
    for wp in waypoints:
        goal = np.asarray(wp, dtype=np.float64)
        while len(actions) < max_steps - 1:
            a = sim.greedy_action(goal, goal_radius)
            if a == Action.STOP:
                break
            sim.step(a)
            actions.append(a)
            positions.append(sim.get_pose().position)
        else:
            return actions + [Action.STOP], positions + [sim.get_pose().position], False
    actions.append(Action.STOP)
    positions.append(sim.get_pose().position)
    return actions, positions, True


def dedup_locations(start: np.ndarray, positions: Sequence[np.ndarray]) -> list[list[float]]:
    """gt ``locations``: the start and every position after an action, consecutive duplicates dropped."""
    out = [np.asarray(start, dtype=np.float64)]
    for p in positions:
        if not np.array_equal(p, out[-1]):
            out.append(np.asarray(p, dtype=np.float64))
    return [[float(v) for v in p] for p in out]


MID_GOAL_RADIUS = 0.5
"""DAgger's expert passes a reference-path waypoint once within this distance (StreamVLN's
``MIDGOAL_RADIUS``)."""
GOAL_RADIUS = 0.25
"""... and stops within this distance of the last one, the goal (StreamVLN's ``GOAL_RADIUS``)."""


class WaypointExpert:
    """The DAgger expert: the greedy geodesic follower (habitat's ``ShortestPathFollower`` under the
    habitat backend) aimed at the reference path's next waypoint, from wherever the agent is.

    A waypoint counts as passed once the follower would stop within ``mid_goal_radius`` of it, and the
    expert then aims at the one after; the last waypoint is the goal, with ``goal_radius``. Which waypoint
    is next is the only state (``waypoint``, an index into the path), so the expert's answer at a pose is
    reproducible from the pose and that index, which the DAgger corpus records per row."""

    def __init__(
        self,
        sim: Simulator,
        path: Sequence[Sequence[float]],
        mid_goal_radius: float = MID_GOAL_RADIUS,
        goal_radius: float = GOAL_RADIUS,
    ) -> None:
        if not path:
            raise ValueError("the expert needs a reference path or a goal")
        self.sim = sim
        self.path = [np.asarray(p, dtype=np.float64) for p in path]
        self.mid_goal_radius = mid_goal_radius
        self.goal_radius = goal_radius

    @property
    def first(self) -> int:
        """The waypoint aimed at from the start (the path's first point is the start itself)."""
        return min(1, len(self.path) - 1)

    def _radius(self, i: int) -> float:
        return self.goal_radius if i == len(self.path) - 1 else self.mid_goal_radius

    def action(self, waypoint: int) -> tuple[Action, int]:
        """The follower's action at the current pose and the waypoint it aims at (``waypoint`` or a later
        one: the ones already within their radius are passed). STOP only at the goal."""
        i = waypoint
        while True:
            a = self.sim.greedy_action(self.path[i], self._radius(i))
            if a != Action.STOP or i == len(self.path) - 1:
                return a, i
            i += 1

    def chunk(self, waypoint: int, size: int) -> tuple[list[int], int]:
        """The expert's next ``size`` actions from the current pose (stepped in the simulator, then the
        pose put back exactly), STOP-padded after the goal, and the waypoint it aims at now."""
        pose = self.sim.get_pose()
        actions: list[int] = []
        aimed = waypoint
        i = waypoint
        try:
            while len(actions) < size:
                a, i = self.action(i)
                if not actions:
                    aimed = i
                actions.append(int(a))
                if a == Action.STOP:
                    break
                self.sim.step(a)
        finally:
            self.sim.place(pose)
        return actions + [int(Action.STOP)] * (size - len(actions)), aimed
