"""R2R-CE and RxR-CE: episode and gt files (docs/formats.md), replayed in a simulator.

Every trajectory is replayed once: at the gt ``locations``' poses (``convert.replay = "pose"``), by
stepping the gt actions, or with actions re-derived by the greedy follower; each step is rendered and
its grids extracted. RxR-CE samples keep the instructions' word timings (``timed_instruction``).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa

from solnav.pipeline.config import config_hash
from solnav.pipeline.episodes import Episode, SplitEpisodes, read_split
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.actions import Action
from solnav.pipeline.shards import TIMED_INSTRUCTION, with_timed_instruction
from solnav.pipeline.sim import check_backend
from solnav.pipeline.sim.base import Pose, SimConfig
from solnav.pipeline.sim.replay import Replay
from solnav.pipeline.sim.scene_io import scene_inputs
from solnav.stages.sources.base import EpisodeSource, Player, Trajectory, TrajectoryProblem, register_source

if TYPE_CHECKING:
    from solnav.stages.convert import ConvertConfig

VLN_CE = "https://github.com/jacobkrantz/VLN-CE"


class _VlnCe(EpisodeSource):
    """What R2R-CE and RxR-CE share: the files, the scenes, the simulator replay."""

    def read_split(self, cfg: ConvertConfig, split: str) -> SplitEpisodes:
        return read_split(
            self.name,
            cfg.episodes,
            split,
            cfg.scenes,
            roles=cfg.roles,
            languages=cfg.languages or None,
            need_actions=cfg.actions == "gt",
            require_gt=cfg.actions == "gt",
            forward_m=cfg.sim.actions.forward_m if cfg.actions == "gt" else None,
        )

    def input_files(
        self, cfg: ConvertConfig, files: Sequence[Path], episodes: Sequence[Episode]
    ) -> dict[Path, str]:
        """Episode and gt files, and the scene files of every scene an episode uses."""
        kinds = {p: "gt" if p.name.endswith("_gt.json.gz") else "episodes" for p in files}
        for scene in sorted({ep.scene_path for ep in episodes}):
            kinds.update({p: "scene" for p in scene_inputs(scene)})
        return kinds

    def validate(self, cfg: ConvertConfig, episodes: Sequence[Episode]) -> None:
        check_backend(cfg.sim)

    def player(self, cfg: ConvertConfig, color_table: Any) -> Player:
        entry = _simulator(cfg.sim)

        def play(traj: Trajectory) -> Replay:
            loaded = 0.0
            if entry[1] != traj.scene_path:  # trajectories come sorted by scene: each opens once
                t0 = time.perf_counter()
                entry[0].open_scene(traj.scene_path)
                entry[1] = traj.scene_path
                loaded = time.perf_counter() - t0
            rep = _replay(entry[0], traj, cfg, color_table)
            rep.timing["scene_load_s"] = loaded
            return rep

        return play


@register_source
class R2RCE(_VlnCe):
    name = "r2r"
    title = "R2R-CE"
    tag = "r2r-ce"
    citation = ("R2R-CE (VLN-CE)", VLN_CE)


@register_source
class RxRCE(_VlnCe):
    name = "rxr"
    title = "RxR-CE"
    tag = "rxr-ce"
    citation = ("RxR-CE (VLN-CE)", VLN_CE)

    def samples_schema(self, schema: pa.Schema) -> pa.Schema:
        return with_timed_instruction(schema)

    def extra_columns(self, traj: Trajectory, steps: int) -> dict[str, pa.Array]:
        """Each sample's ``timed_instruction`` (its episode's, repeated over the steps; null if none)."""
        rows: list[list[dict[str, Any]] | None] = []
        for ep in traj.episodes:
            words = None
            if ep.timed_instruction is not None:
                words = [{"word": w, "start_time": a, "end_time": b} for w, a, b in ep.timed_instruction]
            rows += [words] * steps
        return {TIMED_INSTRUCTION.name: pa.array(rows, TIMED_INSTRUCTION.type)}


# --- replay (runs in the workers) --------------------------------------------------------------------

_SIM_CACHE: dict[str, list[Any]] = {}
"""config hash -> [simulator, path of the scene it has open]."""


def _simulator(sim_cfg: SimConfig) -> list[Any]:
    """One simulator per worker process, reused across its tasks (scenes are loaded once): the cache
    entry ``[simulator, open scene]``."""
    key = config_hash(sim_cfg)
    if key not in _SIM_CACHE:
        from solnav.pipeline.sim import make_simulator

        for old, _ in _SIM_CACHE.values():
            old.close()
        _SIM_CACHE.clear()
        _SIM_CACHE[key] = [make_simulator(sim_cfg), None]
    return _SIM_CACHE[key]


def scene_simulator(sim_cfg: SimConfig, scene_path: Path) -> Any:
    """This process's simulator for ``sim_cfg`` with ``scene_path`` open (each loaded once; DAgger's
    rollouts use it too)."""
    entry = _simulator(sim_cfg)
    if entry[1] != scene_path:
        entry[0].open_scene(scene_path)
        entry[1] = scene_path
    return entry[0]


def _derive_actions(sim: Any, traj: Trajectory, cfg: ConvertConfig) -> list[int]:
    """Re-derive the expert actions (docs/formats.md), with the follower the demo generator also uses."""
    from solnav.pipeline.sim.follow import follow_waypoints

    if not traj.waypoints:
        raise TrajectoryProblem("no_reference_path", "no reference_path or goal to re-derive actions from")
    radius = cfg.follower_radius or cfg.sim.actions.forward_m / 2.0
    start = Pose(np.asarray(traj.start_position, dtype=np.float64), traj.start_yaw)
    actions, _, finished = follow_waypoints(sim, start, traj.waypoints, radius, cfg.max_steps)
    if not finished:
        raise TrajectoryProblem(
            "rederive_failed", f"follower did not reach the goal within max_steps={cfg.max_steps}"
        )
    return [int(a) for a in actions]


def _start(sim: Any, traj: Trajectory) -> None:
    p = np.asarray(traj.start_position, dtype=np.float64)
    if not sim.is_navigable(p):
        raise TrajectoryProblem(
            "start_not_navigable", f"start position {list(traj.start_position)} is off the navigable area"
        )
    try:
        sim.set_pose(Pose(p, traj.start_yaw))
    except PipelineError as exc:
        raise TrajectoryProblem("start_not_navigable", str(exc)) from None


def _pose_track(sim: Any, traj: Trajectory, cfg: ConvertConfig, actions: list[int]) -> Any:
    """The gt locations' poses (a ``PoseTrack``) when ``convert.replay = "pose"`` applies to this
    trajectory, else None (simulated replay)."""
    from solnav.pipeline.sim.replay import pose_track, usable_locations

    locations = traj.episodes[0].gt_locations
    forwards = sum(a == Action.MOVE_FORWARD for a in actions)
    if (
        cfg.actions != "gt"
        or cfg.replay != "pose"
        or not usable_locations(traj.start_position, locations, forwards)
    ):
        return None
    assert locations is not None
    start = Pose(np.asarray(traj.start_position, dtype=np.float64), traj.start_yaw)
    return pose_track(sim, start, actions, locations)


def _replay(sim: Any, traj: Trajectory, cfg: ConvertConfig, color_table: Any) -> Replay:
    from solnav.pipeline.obs.grids import extract_grids

    t0 = time.perf_counter()
    if cfg.actions == "rederive":
        _start(sim, traj)
        actions = _derive_actions(sim, traj, cfg)
    else:
        assert traj.actions is not None
        actions = list(traj.actions)
    if len(actions) > cfg.max_steps:
        raise TrajectoryProblem("too_long", f"{len(actions)} actions exceed max_steps={cfg.max_steps}")
    track = _pose_track(sim, traj, cfg, actions)  # pose replay needs no navigable start on this map
    if track is None:
        _start(sim, traj)
    t1 = time.perf_counter()
    frames, poses = [], []
    render_s = grids_s = 0.0
    for i, a in enumerate(actions):
        if track is not None:
            sim.place(track.poses[i])
        pose = sim.get_pose()
        poses.append((np.asarray(pose.position, dtype=np.float64).copy(), float(pose.yaw)))
        r0 = time.perf_counter()
        obs = sim.render()
        r1 = time.perf_counter()
        frames.append(
            extract_grids(obs.rgb, obs.depth, obs.semantic, obs.semantic_table, cfg.resolutions, color_table)
        )
        grids_s += time.perf_counter() - r1
        render_s += r1 - r0
        if a != Action.STOP and track is None:
            sim.step(Action(a))
    final_pose = track.final if track is not None else sim.get_pose()
    final = np.asarray(final_pose.position, dtype=np.float64).copy()
    step_s = time.perf_counter() - t1 - render_s - grids_s
    timing = {"derive_s": t1 - t0, "render_s": render_s, "grids_s": grids_s, "step_s": step_s}
    if track is None:
        return Replay(actions, frames, poses, final, timing)
    return Replay(actions, frames, poses, final, timing, "pose", track.disagreements)
