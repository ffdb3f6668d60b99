"""Convert's plan: which episodes share one rendering (a trajectory), and the fixed partition of every
split's sorted trajectories into shards (the plan depends only on the inputs and the config, so shard
names never change on resume)."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from typing import TYPE_CHECKING

from solnav.pipeline.episodes import Episode
from solnav.stages.sources import Trajectory

if TYPE_CHECKING:
    pass


def natural_key(s: str) -> tuple[int, int, str]:
    """Numeric ids in numeric order (``9`` before ``10``), then the rest as text: a stable total order."""
    return (0, int(s), "") if s.isdigit() else (1, 0, s)


def _waypoints(ep: Episode) -> tuple[tuple[float, float, float], ...]:
    return tuple(ep.reference_path[1:]) + (ep.goals[:1] if ep.goals else ())


def _signature(ep: Episode, mode: str) -> tuple:
    """What must agree for two instructions to share one rendering: scene, start pose (rounded to
    0.1 mm / 0.1 mrad) and the gt actions (rederive: the waypoints)."""
    pose = (str(ep.scene_path), tuple(round(v, 4) for v in ep.start_position), round(ep.start_yaw, 4))
    if mode == "gt":
        return pose + (ep.gt_actions,)
    return pose + (tuple(tuple(round(v, 4) for v in p) for p in _waypoints(ep)),)


def group_trajectories(
    episodes: Sequence[Episode], mode: str, share: bool
) -> tuple[list[Trajectory], dict[str, str]]:
    """Group by (split, trajectory_id); split a group where start pose or actions disagree.

    Returns the trajectories and, for every episode rendered apart from others on its trajectory id, a
    note saying why (stored in the manifest).
    """
    by_tid: dict[tuple[str, str], list[Episode]] = defaultdict(list)
    for ep in episodes:
        by_tid[(ep.split, ep.trajectory_id if share else f"{ep.trajectory_id}~{ep.episode_id}")].append(ep)
    out: list[Trajectory] = []
    notes: dict[str, str] = {}
    for (split, tid), eps in by_tid.items():
        eps = sorted(eps, key=lambda e: natural_key(e.episode_id))
        subgroups: dict[tuple, list[Episode]] = {}
        for ep in eps:
            subgroups.setdefault(_signature(ep, mode), []).append(ep)
        what = "scene, start pose or gt actions" if mode == "gt" else "scene, start pose or reference path"
        first = next(iter(subgroups.values()))[0].episode_id
        for i, members in enumerate(subgroups.values()):
            key = tid if i == 0 else f"{tid}~{members[0].episode_id}"
            if i > 0:
                for ep in members:
                    notes[ep.episode_id] = (
                        f"{what} differ from episode {first} on trajectory {tid}; rendered apart"
                    )
            lead = members[0]
            out.append(
                Trajectory(
                    split=split,
                    key=key,
                    scene=lead.scene,
                    scene_path=lead.scene_path,
                    start_position=lead.start_position,
                    start_yaw=lead.start_yaw,
                    actions=lead.gt_actions if mode == "gt" else None,
                    waypoints=_waypoints(lead),
                    episodes=tuple(members),
                )
            )
    out.sort(key=lambda t: (t.split, t.scene, natural_key(t.key)))
    return out, notes


def plan_shards(trajs: Sequence[Trajectory], split: str, shards: int) -> list[list[Trajectory]]:
    """Contiguous, equal-count pieces of the split's sorted trajectories (scenes stay together)."""
    items = [t for t in trajs if t.split == split]
    n = min(shards, len(items))
    return [items[i * len(items) // n : (i + 1) * len(items) // n] for i in range(n)]
