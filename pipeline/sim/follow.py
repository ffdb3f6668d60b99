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
