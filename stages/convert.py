"""``pipeline run convert``: replay VLN-CE trajectories in a simulator and write the SOL-Nav corpus.

Plan (in this process): read every split's episodes + gt, group the episodes that share a path (R2R:
up to three instructions per ``trajectory_id``) into one trajectory when their start pose and actions
agree, sort trajectories by (scene, key) and cut each split into ``shards`` contiguous pieces. The plan
depends only on the inputs and the config, so shard names never change on resume.

Work (one task per shard, any executor): open each scene once, replay each trajectory once (gt actions,
or actions re-derived with the simulator's greedy follower), extract every frame's grids once, write
``frames/`` rows, then the ``samples/`` rows of every instruction on that trajectory with prompts rendered
from the stored grids. Shards are published atomically and followed by a completion record; a rerun
reuses every shard whose record validates. ``manifest.json`` accounts for every input episode.
"""

from __future__ import annotations

import time
from collections import Counter, defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow as pa

from solnav.pipeline.config import config_hash, to_dict
from solnav.pipeline.datacard import languages, schema_section, sources_section, usage_section
from solnav.pipeline.episodes import Episode, Skipped, read_split
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.hashing import digest_of, fingerprints, local_files
from solnav.pipeline.obs.actions import CHUNK_SIZE, Action, action_chunk
from solnav.pipeline.obs.prompt import (
    PromptConfig,
    PromptTemplate,
    frame_steps,
    previous_actions,
    prompt_template,
)
from solnav.pipeline.portable import portable_name, public
from solnav.pipeline.recorded import (
    EpisodeProblem,
    LeRobotConfig,
    check_playback,
    play_back,
    read_lerobot_split,
)
from solnav.pipeline.report import console
from solnav.pipeline.shards import (
    CARD_LICENSE,
    SAMPLES_SCHEMA,
    SCHEMA_VERSION,
    ShardWriter,
    WriterOptions,
    dataset_card,
    frames_schema,
    load_manifest_json,
    load_valid_record,
    shard_name,
    shard_schemas,
    size_category,
    with_timed_instruction,
    write_manifest,
    write_record,
    write_text_atomic,
)
from solnav.pipeline.sim import check_backend
from solnav.pipeline.sim.base import ActionSpaceConfig, Pose, SimConfig, resolve_sim
from solnav.pipeline.sim.replay import Replay
from solnav.pipeline.sim.scene_io import scene_inputs
from solnav.pipeline.spec import ObservationSpec, spec_markdown
from solnav.pipeline.stage import BatchStage, identity_hash, package_version

STAGE = "convert"
PRELOAD = (
    "solnav.stages.convert",
    "solnav.pipeline.sim.mesh",
    "solnav.pipeline.obs.grids",
    "solnav.pipeline.obs.prompt",
    "solnav.pipeline.recorded",
)
"""Modules the local pool's fork server imports once for all workers."""


@dataclass
class ConvertConfig:
    """The ``[convert]`` table of a job manifest (see docs/convert.md for every key)."""

    episodes: Path
    """Dataset dir holding ``{split}/{split}.json.gz`` (R2R) or ``{split}/{split}_{role}.json.gz`` (RxR);
    ``lerobot``: the LeRobot dataset root(s) of each split under ``{split}/`` (or this dir, one split)."""
    out: Path
    scenes: Path | None = None
    """Scene root that episode ``scene_id`` paths are relative to (``data/scene_datasets``); not used by
    ``lerobot``, whose frames are recorded."""
    dataset: Literal["r2r", "rxr", "lerobot"] = "r2r"
    splits: list[str] = field(default_factory=lambda: ["train"])
    roles: list[str] = field(default_factory=lambda: ["guide"])
    """RxR only: which role files to read."""
    languages: list[str] = field(default_factory=list)
    """RxR: keep only these languages (empty: all)."""
    shards: int = 1
    """Shards per split (fewer if a split has fewer trajectories)."""
    actions: Literal["gt", "rederive"] = "gt"
    replay: Literal["pose", "simulate"] = "pose"
    """``actions = "gt"``: ``pose`` renders every step where the gt ``locations`` say habitat's agent was
    (``pipeline.sim.replay``; a trajectory without usable locations is simulated); ``simulate`` steps
    the gt actions in this backend's navigation, which can drift. Drift is reported either way."""
    write_prompt: bool = True
    resolutions: list[int] = field(default_factory=lambda: [6, 4, 2])
    share_paths: bool = True
    """Render a path shared by several instructions once (when their start pose and actions agree)."""
    limit: int = 0
    """Convert only the first N episodes of each split (0: all); the rest are recorded as skipped."""
    max_steps: int = 500
    follower_radius: float = 0.0
    """Re-derivation: waypoint radius of the greedy follower in metres (0: half a forward step)."""
    color_table: Path | None = None
    """A colour table TOML (docs/observation.md); default: the built-in table."""
    hash_scenes: bool = True
    """Identify scene files by content (sha256, cached by path / size / mtime); false: by size and mtime
    only, for scene sets too large to read even once. Either way a changed scene file is never "up to
    date"."""
    rederive_actions: ActionSpaceConfig = field(default_factory=ActionSpaceConfig)
    """``actions = "rederive"``: the action space to re-derive for (SOL-Nav: 0.25 m / 15 deg); it replaces
    the preset's (RxR-CE gt was recorded with 30 deg turns)."""
    sim: SimConfig = field(default_factory=SimConfig)
    prompt: PromptConfig = field(default_factory=PromptConfig)
    parquet: WriterOptions = field(default_factory=WriterOptions)
    lerobot: LeRobotConfig | None = None
    """``dataset = "lerobot"``: the ``[convert.lerobot]`` table (feature keys, actions, semantics)."""

    def __post_init__(self) -> None:
        if self.dataset == "lerobot" and self.lerobot is None:
            raise PipelineError("convert.lerobot: dataset 'lerobot' needs a [convert.lerobot] table")
        if self.dataset != "lerobot" and self.scenes is None:
            raise PipelineError(f"convert.scenes: required for dataset {self.dataset!r}")
        if self.dataset == "lerobot" and self.actions != "gt":
            raise PipelineError("convert.actions: dataset 'lerobot' plays the recorded actions; use 'gt'")
        if self.shards < 1:
            raise PipelineError(f"convert.shards: must be >= 1, got {self.shards}")
        if not self.splits:
            raise PipelineError("convert.splits: name at least one split")
        if len(set(self.splits)) != len(self.splits):
            raise PipelineError(f"convert.splits: duplicate split in {self.splits}")
        if self.max_steps < 1:
            raise PipelineError(f"convert.max_steps: must be >= 1, got {self.max_steps}")
        if self.limit < 0:
            raise PipelineError(f"convert.limit: must be >= 0, got {self.limit}")
        res = set(self.resolutions)
        if not res or len(res) != len(self.resolutions) or min(res) < 1:
            raise PipelineError(
                f"convert.resolutions: expected distinct positive integers, got {self.resolutions}"
            )
        missing = sorted(self.prompt.resolutions() - res)
        if self.write_prompt and missing:
            raise PipelineError(
                f"convert.resolutions: the prompt needs grid resolution(s) {missing}; "
                "add them or change convert.prompt"
            )
        # Resolve the camera preset here, so the config printed and stored is the one that runs.
        sim = resolve_sim(self.sim)
        if self.actions == "rederive":
            sim = replace(sim, actions=self.rederive_actions)
        self.sim = sim


# --- planning ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Trajectory:
    """One replay: a start pose and an action sequence (or waypoints to re-derive it), and the
    instructions (episodes) that share it."""

    split: str
    key: str
    scene: str
    scene_path: Path
    start_position: tuple[float, float, float]
    start_yaw: float
    actions: tuple[int, ...] | None
    waypoints: tuple[tuple[float, float, float], ...]
    episodes: tuple[Episode, ...]

    @property
    def frames_key(self) -> str:
        return f"{self.split}/{self.key}"


@dataclass(frozen=True)
class ShardTask:
    out: Path
    split: str
    index: int
    count: int
    trajectories: tuple[Trajectory, ...]
    cfg: ConvertConfig
    config_hash: str

    @property
    def shard_id(self) -> str:
        return shard_name(self.split, self.index, self.count).removesuffix(".parquet")

    @property
    def unit_id(self) -> str:
        return self.shard_id

    @property
    def size(self) -> int:
        """Episodes in the shard (the progress bar counts them)."""
        return sum(len(t.episodes) for t in self.trajectories)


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


# --- replay (runs in the workers) --------------------------------------------------------------------


class _TrajectoryProblem(Exception):
    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


_SIM_CACHE: dict[str, list[Any]] = {}
"""config hash -> [simulator, path of the scene it has open]."""


def _simulator(sim_cfg: SimConfig) -> Any:
    """One simulator per worker process, reused across its tasks (scenes are loaded once)."""
    key = config_hash(sim_cfg)
    if key not in _SIM_CACHE:
        from solnav.pipeline.sim import make_simulator

        for old, _ in _SIM_CACHE.values():
            old.close()
        _SIM_CACHE.clear()
        _SIM_CACHE[key] = [make_simulator(sim_cfg), None]
    return _SIM_CACHE[key]


def _derive_actions(sim: Any, traj: Trajectory, cfg: ConvertConfig) -> list[int]:
    """docs/formats.md "Re-deriving expert actions", with the follower the demo generator also uses."""
    from solnav.pipeline.sim.follow import follow_waypoints

    if not traj.waypoints:
        raise _TrajectoryProblem("no_reference_path", "no reference_path or goal to re-derive actions from")
    radius = cfg.follower_radius or cfg.sim.actions.forward_m / 2.0
    start = Pose(np.asarray(traj.start_position, dtype=np.float64), traj.start_yaw)
    actions, _, finished = follow_waypoints(sim, start, traj.waypoints, radius, cfg.max_steps)
    if not finished:
        raise _TrajectoryProblem(
            "rederive_failed", f"follower did not reach the goal within max_steps={cfg.max_steps}"
        )
    return [int(a) for a in actions]


def _start(sim: Any, traj: Trajectory) -> None:
    p = np.asarray(traj.start_position, dtype=np.float64)
    if not sim.is_navigable(p):
        raise _TrajectoryProblem(
            "start_not_navigable", f"start position {list(traj.start_position)} is off the navigable area"
        )
    try:
        sim.set_pose(Pose(p, traj.start_yaw))
    except PipelineError as exc:
        raise _TrajectoryProblem("start_not_navigable", str(exc)) from None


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
        raise _TrajectoryProblem("too_long", f"{len(actions)} actions exceed max_steps={cfg.max_steps}")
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


def _dedup(points: Sequence[np.ndarray]) -> np.ndarray:
    out = [points[0]]
    for p in points[1:]:
        if np.linalg.norm(p - out[-1]) > 1e-6:
            out.append(p)
    return np.asarray(out)


def drift(
    replayed: Sequence[np.ndarray], locations: Sequence[Sequence[float]] | None
) -> dict[str, Any] | None:
    """How far the replay strays from gt ``locations``: final-point distance and symmetric Hausdorff
    distance between the two polylines' points (robust to a different number of points)."""
    if not locations:
        return None
    q = _dedup(list(replayed))
    r = np.asarray(locations, dtype=np.float64)
    d = np.linalg.norm(q[:, None, :] - r[None, :, :], axis=-1)
    return {
        "final_m": round(float(np.linalg.norm(q[-1] - r[-1])), 4),
        "hausdorff_m": round(float(max(d.min(axis=1).max(), d.min(axis=0).max())), 4),
        "points": int(len(q)),
        "gt_points": int(len(r)),
    }


def _str_list(values: list[np.ndarray]) -> pa.Array:
    """list<string> from per-row object arrays of equal size (dictionary-encoded on disk)."""
    flat = np.concatenate([v.ravel() for v in values]) if values else np.array([], dtype=object)
    offsets = np.arange(len(values) + 1, dtype=np.int32) * (values[0].size if values else 0)
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(flat, pa.string()))


def _frames_table(traj: Trajectory, rep: Replay, cfg: ConvertConfig, schema: pa.Schema) -> pa.Table:
    n = len(rep.frames)
    cols: dict[str, Any] = {
        "frames_key": [traj.frames_key] * n,
        "dataset": [cfg.dataset] * n,
        "split": [traj.split] * n,
        "scene": [traj.scene] * n,
        "step": np.arange(n, dtype=np.int32),
        "position": pa.FixedSizeListArray.from_arrays(
            pa.array(np.stack([p for p, _ in rep.poses]).astype(np.float32).ravel()), 3
        ),
        "yaw": np.array([y for _, y in rep.poses], dtype=np.float32),
        "action": np.asarray(rep.actions, dtype=np.int8),
    }
    for r in cfg.resolutions:
        depth = np.stack([f[r].depth for f in rep.frames]).astype(np.float32).ravel()
        cols[f"depth_{r}"] = pa.FixedSizeListArray.from_arrays(pa.array(depth), r * r)
        cols[f"semantic_{r}"] = _str_list([f[r].semantic for f in rep.frames])
        cols[f"color_{r}"] = _str_list([f[r].color for f in rep.frames])
    return pa.table(cols).cast(schema)


def _samples_table(traj: Trajectory, rep: Replay, cfg: ConvertConfig) -> tuple[pa.Table, float]:
    """One row per (instruction, step); the observation part of a prompt is rendered once per step and
    shared by the instructions on this trajectory (the instruction is substituted verbatim)."""
    t0 = time.perf_counter()
    n = len(rep.frames)
    steps = [frame_steps(t, cfg.prompt) for t in range(n)]
    templates: list[PromptTemplate | None] = [None] * n
    if cfg.write_prompt:
        templates = [
            prompt_template(
                [rep.frames[s] for s in fs], cfg.prompt, previous_actions(rep.actions, t, cfg.prompt)
            )
            for t, fs in enumerate(steps)
        ]
    chunks = [action_chunk(rep.actions, t) for t in range(n)]
    cols: dict[str, list] = defaultdict(list)
    for ep in traj.episodes:
        for t in range(n):
            cols["sample_id"].append(f"{traj.split}/{ep.episode_id}/{t}")
            cols["episode_id"].append(ep.episode_id)
            cols["trajectory_id"].append(ep.trajectory_id)
            cols["instruction_id"].append(ep.instruction_id)
            cols["language"].append(ep.language)
            cols["instruction"].append(ep.instruction)
            tpl = templates[t]
            cols["prompt"].append(tpl.fill(ep.instruction) if tpl is not None else None)
    rows = len(cols["sample_id"])
    e = len(traj.episodes)
    table = pa.table(
        {
            "sample_id": cols["sample_id"],
            "dataset": [cfg.dataset] * rows,
            "split": [traj.split] * rows,
            "scene": [traj.scene] * rows,
            "episode_id": cols["episode_id"],
            "trajectory_id": cols["trajectory_id"],
            "instruction_id": cols["instruction_id"],
            "language": cols["language"],
            "instruction": cols["instruction"],
            "step": np.tile(np.arange(n, dtype=np.int32), e),
            "episode_length": np.full(rows, n, dtype=np.int32),
            "actions": pa.FixedSizeListArray.from_arrays(
                pa.array(np.array(chunks * e, dtype=np.int8).ravel()), CHUNK_SIZE
            ),
            "frames_key": [traj.frames_key] * rows,
            "frame_steps": pa.array(steps * e, pa.list_(pa.int32())),
            "prompt": pa.array(cols["prompt"], pa.string()),
            "prompt_style": [cfg.prompt.style] * rows,
        }
    )
    if cfg.dataset == "rxr":
        table = table.append_column("timed_instruction", _timed_column(traj, n))
    return table.cast(samples_schema(cfg)), time.perf_counter() - t0


def samples_schema(cfg: ConvertConfig) -> pa.Schema:
    """The samples shards' schema: RxR-CE corpora add the instructions' word timings."""
    return with_timed_instruction(SAMPLES_SCHEMA) if cfg.dataset == "rxr" else SAMPLES_SCHEMA


def _timed_column(traj: Trajectory, steps: int) -> pa.Array:
    """Each sample's ``timed_instruction`` (its episode's, repeated over the steps; null if none)."""
    rows: list[list[dict[str, Any]] | None] = []
    for ep in traj.episodes:
        words = None
        if ep.timed_instruction is not None:
            words = [{"word": w, "start_time": a, "end_time": b} for w, a, b in ep.timed_instruction]
        rows += [words] * steps
    return pa.array(rows, with_timed_instruction(SAMPLES_SCHEMA).field("timed_instruction").type)


def _color_table(cfg: ConvertConfig) -> Any:
    """The configured colour table (None: the default table of :mod:`pipeline.obs.colors`)."""
    if cfg.color_table is None:
        return None
    from solnav.pipeline.obs.colors import load_color_table

    return load_color_table(cfg.color_table)


def convert_shard(task: ShardTask, tick: Any) -> dict[str, Any]:
    """Replay one shard's trajectories and publish its frames + samples files, then its record."""
    cfg = task.cfg
    cpu0 = time.process_time()
    recorded = cfg.lerobot if cfg.dataset == "lerobot" else None
    entry = [None, None] if recorded else _simulator(cfg.sim)
    sim = entry[0]
    color_table = _color_table(cfg)
    name = shard_name(task.split, task.index, task.count)
    fw = ShardWriter(task.out, f"frames/{name}", frames_schema(cfg.resolutions), cfg.parquet)
    sw = ShardWriter(task.out, f"samples/{name}", samples_schema(cfg), cfg.parquet)
    timing: Counter[str] = Counter()
    accounting: list[dict[str, Any]] = []
    frames = 0
    try:
        for traj in task.trajectories:
            if not recorded and entry[1] != traj.scene_path:
                t0 = time.perf_counter()
                sim.open_scene(traj.scene_path)
                entry[1] = traj.scene_path
                timing["scene_load_s"] += time.perf_counter() - t0
            try:
                if recorded:
                    rep = play_back(
                        traj, recorded, cfg.sim.camera, cfg.resolutions, color_table, cfg.max_steps
                    )
                else:
                    rep = _replay(sim, traj, cfg, color_table)
            except (_TrajectoryProblem, EpisodeProblem) as exc:  # the trajectory's own fault only:
                reason = exc.reason  # anything else (a model, a library, the disk) stops the job
                for ep in traj.episodes:
                    accounting.append(_skip_entry(ep, reason, f"trajectory {traj.frames_key}: {exc}"))
                tick(len(traj.episodes))
                continue
            timing.update(rep.timing)
            t0 = time.perf_counter()
            fw.write(_frames_table(traj, rep, cfg, fw.schema))
            samples, prompt_s = _samples_table(traj, rep, cfg)
            sw.write(samples)
            timing["prompt_s"] += prompt_s
            timing["write_s"] += time.perf_counter() - t0 - prompt_s
            frames += len(rep.frames)
            replayed = [p for p, _ in rep.poses] + [rep.final_position]
            for ep in traj.episodes:
                accounting.append(
                    {
                        "split": ep.split,
                        "episode_id": ep.episode_id,
                        "status": "converted",
                        "shard": name,
                        "frames_key": traj.frames_key,
                        "steps": len(rep.actions),
                        "replay": rep.mode,
                        **({} if rep.disagreements is None else {"step_disagreements": rep.disagreements}),
                        "drift": drift(replayed, ep.gt_locations),
                    }
                )
            tick(len(traj.episodes))
        t0 = time.perf_counter()
        infos = [fw.close(), sw.close()]
        timing["write_s"] += time.perf_counter() - t0
    except BaseException:
        fw.abort()
        sw.abort()
        raise
    extra = {"frames": frames, "samples": infos[1].rows, "episodes": accounting}
    write_record(task.out, task.shard_id, task.config_hash, infos, extra)
    timing["cpu_s"] = time.process_time() - cpu0
    return {"shard": task.shard_id, "timing": dict(timing), "frames": frames, "samples": infos[1].rows}


def _skip_entry(ep: Episode | Skipped, reason: str, detail: str) -> dict[str, Any]:
    return {
        "split": ep.split,
        "episode_id": ep.episode_id,
        "status": "skipped",
        "reason": reason,
        "detail": detail,
    }


# --- the stage ---------------------------------------------------------------------------------------


def input_files(cfg: ConvertConfig, files: Sequence[Path], episodes: Sequence[Episode]) -> dict[Path, str]:
    """Every file convert reads, with its kind: episode and gt files, the scene files of every scene an
    episode uses, the colour table; recorded frames: metadata, data and video files, and a local
    segmentation model's files and label map."""
    if cfg.dataset == "lerobot":
        kinds = {
            p: "frames" if p.suffix in (".parquet", ".mp4") and "meta" not in p.parts else "meta"
            for p in files
        }
        assert cfg.lerobot is not None
        segment = cfg.lerobot.segment if not cfg.lerobot.semantic else None
        if segment is not None:  # the model's weights and label map decide every semantic cell
            kinds.update({p: "model" for p in local_files(segment.model)})
            if segment.label_map is not None:
                kinds[Path(segment.label_map)] = "label_map"
    else:
        kinds = {p: "gt" if p.name.endswith("_gt.json.gz") else "episodes" for p in files}
        for scene in sorted({ep.scene_path for ep in episodes}):
            kinds.update({p: "scene" for p in scene_inputs(scene)})
    if cfg.color_table is not None:
        kinds[Path(cfg.color_table)] = "color_table"
    return kinds


def _identity(cfg: ConvertConfig, kinds: dict[Path, str]) -> dict[str, str]:
    """``{path: sha256}`` of the inputs (with ``hash_scenes = false``, scene files by size and mtime)."""
    bulk = ("scene", "frames", "model")
    prints = fingerprints(p for p, k in kinds.items() if k not in bulk or cfg.hash_scenes)
    for p in kinds:
        if kinds[p] in bulk and not cfg.hash_scenes:
            st = p.stat()
            prints[str(p.absolute())] = f"stat:{st.st_size}:{st.st_mtime_ns}"
    return dict(sorted(prints.items()))


def _card(cfg: ConvertConfig, out: Path, splits: list[str], manifest: dict[str, Any]) -> str:
    """The dataset card: Hub metadata, what the corpus is, its spec, how it was made, sources, loading."""
    counts = manifest["counts"]
    schemas = shard_schemas(out, manifest["shards"])
    style = f"`{cfg.prompt.style}`" + ("" if cfg.write_prompt else ", not stored: render it from frames")
    source = "LeRobot-format recorded" if cfg.dataset == "lerobot" else f"{cfg.dataset.upper()}-CE"
    how = (
        "trajectories read from their recorded frames"
        if cfg.dataset == "lerobot"
        else "episodes replayed in a simulator"
    )
    body = f"""
Structured observation language (SOL-Nav) for vision-and-language navigation: {source}
{how}, each step's depth, semantic class and colour written as text grids,
paired with the instruction and the next four actions.

- `samples`: one row per (instruction, step): instruction, the next four SOL-Nav actions (0 stop,
  1 turn_left, 2 turn_right, 3 move_forward; padded with stop), the frame steps the prompt shows and the
  prompt text (style {style}).
- `frames`: one row per rendered step: pose, action, and the depth / semantic / colour grids at
  resolutions {", ".join(f"{r}x{r}" for r in cfg.resolutions)} (row-major; depth in metres,
  0 = no valid pixel).

Splits {", ".join(splits)}; {counts["converted"]} episodes converted, {counts["skipped"]} skipped (reasons
in `manifest.json`), {counts["frames"]} frames, {counts["samples"]} samples.

## How it was made

`pipeline run convert` of `solnav-pipeline` {manifest["package_version"]} (config hash
`{manifest["config_hash"][:16]}`, schema version {manifest["schema_version"]}): each trajectory replayed
once with the {cfg.sim.backend} backend ({cfg.sim.render} rendering), actions `{cfg.actions}`. The resolved
config, every input file (by dataset, split and kind, with its sha256) and every episode's outcome are in
`manifest.json`.

## Observation spec

What determines a frame and its prompt (`manifest.json` key `observation_spec`, version
{manifest["observation_spec"]["version"]}): readers, training and evaluation refuse a corpus or a setting
that differs from it.

{spec_markdown(ObservationSpec.from_dict(manifest["observation_spec"]))}

{sources_section(cfg.dataset)}

{usage_section(list(schemas), splits[0])}

{schema_section(schemas)}
"""
    meta = {
        **CARD_LICENSE,
        "task_categories": ["robotics", "text-classification"],
        "language": languages(out),
        "size_categories": [size_category(counts["samples"])],
        "pretty_name": f"SOL-Nav {source} corpus",
        "tags": ["vision-and-language-navigation", _source_tag(cfg.dataset), "matterport3d", "solnav"],
    }
    title = f"SOL-Nav corpus: {cfg.dataset} ({', '.join(splits)})"
    return dataset_card(title, _card_configs(splits), body, manifest["shards"], meta, schemas)


def _source_tag(dataset: str) -> str:
    return "lerobot" if dataset == "lerobot" else f"{dataset}-ce"


def _card_configs(splits: list[str]) -> dict[str, list[str]]:
    return {"samples": splits, "frames": splits}


def input_roots(cfg: ConvertConfig) -> dict[str, Path]:
    """The roots published files name convert's inputs by (``episodes/...``, ``scenes/...``)."""
    roots = {"episodes": Path(cfg.episodes)}
    if cfg.scenes is not None:
        roots["scenes"] = Path(cfg.scenes)
    if cfg.color_table is not None:
        roots["color_table"] = Path(cfg.color_table).parent
    segment = cfg.lerobot.segment if cfg.lerobot is not None and not cfg.lerobot.semantic else None
    if segment is not None and local_files(segment.model):
        roots["segment_model"] = Path(segment.model)
    if segment is not None and segment.label_map is not None:
        roots["label_map"] = Path(segment.label_map).parent
    return roots


def _read_split(cfg: ConvertConfig, split: str) -> Any:
    """One split's episodes: VLN-CE files (replayed in a simulator) or recorded LeRobot datasets."""
    if cfg.dataset == "lerobot":
        assert cfg.lerobot is not None
        return read_lerobot_split(cfg.episodes, split, cfg.splits, cfg.lerobot, cfg.sim.actions)
    return read_split(
        cfg.dataset,
        cfg.episodes,
        split,
        cfg.scenes,
        roles=cfg.roles,
        languages=cfg.languages or None,
        need_actions=cfg.actions == "gt",
        require_gt=cfg.actions == "gt",
        forward_m=cfg.sim.actions.forward_m if cfg.actions == "gt" else None,
    )


def _read_inputs(cfg: ConvertConfig) -> tuple[list[Episode], list[Skipped], dict[Path, str]]:
    """Every split's episodes (after ``limit``), the skipped ones with reasons, the files read (with
    their split)."""
    episodes: list[Episode] = []
    skipped: list[Skipped] = []
    files: dict[Path, str] = {}
    for split in cfg.splits:
        part = _read_split(cfg, split)
        kept = sorted(part.episodes, key=lambda e: natural_key(e.episode_id))
        if cfg.limit:
            for ep in kept[cfg.limit :]:
                skipped.append(Skipped(split, ep.episode_id, "limit", f"beyond convert.limit={cfg.limit}"))
            kept = kept[: cfg.limit]
        episodes += kept
        skipped += part.skipped
        files.update({Path(f): split for f in part.files})
    return episodes, skipped, files


class ConvertStage(BatchStage):
    """Units: the shards of every split (a fixed, sorted partition of the trajectories)."""

    name = STAGE
    unit_label = "episodes"
    unit_fn = convert_shard
    preload = PRELOAD

    def __init__(self, cfg: ConvertConfig) -> None:
        self.cfg = cfg
        stored = to_dict(cfg)
        # The output dir is not part of the job's identity; the shard schema version is.
        chash = identity_hash({**stored, "schema_version": SCHEMA_VERSION})
        self.episodes, self.skipped, files = _read_inputs(cfg)
        kinds = input_files(cfg, files, self.episodes)
        prints = _identity(cfg, kinds)
        roots = input_roots(cfg)
        self.input_entries = [
            {
                "path": portable_name(p, Path(cfg.out), roots),
                "kind": k,
                **({"dataset": cfg.dataset, "split": files[p]} if p in files else {}),
                "bytes": p.stat().st_size,
                "sha256": prints[str(p.absolute())],
            }
            for p, k in sorted(kinds.items())
        ]
        super().__init__(Path(cfg.out), stored, chash, digest_of(prints), prints, roots)

    def validate(self) -> None:
        """What every shard loads, loaded once before the out dir is touched: the colour table, the
        simulator backend, and for recorded frames the segmentation model and the video decoder. A job
        with nothing to convert is refused here too, naming why every episode was skipped."""
        _color_table(self.cfg)
        if self.cfg.dataset == "lerobot":
            assert self.cfg.lerobot is not None
            check_playback(self.cfg.lerobot, [Path(e.scene_path) for e in self.episodes])
        else:
            check_backend(self.cfg.sim)
        if not self.episodes:
            reasons = Counter(s.reason for s in self.skipped)
            why = ", ".join(f"{r} {n}" for r, n in sorted(reasons.items())) or "no episode read"
            raise PipelineError(
                f"convert: nothing to convert in {self.cfg.episodes}: every episode of splits "
                f"{self.cfg.splits} was skipped ({why}); nothing was written"
            )

    def plan(self) -> list[ShardTask]:
        self.trajs, self.notes = group_trajectories(self.episodes, self.cfg.actions, self.cfg.share_paths)
        plan: list[ShardTask] = []
        for split in self.cfg.splits:
            pieces = plan_shards(self.trajs, split, self.cfg.shards)
            for i, piece in enumerate(pieces):
                plan.append(ShardTask(self.out, split, i, len(pieces), tuple(piece), self.cfg, self.job_hash))
        return plan

    def nothing_made(self, plan: Sequence[ShardTask]) -> str | None:
        """Every trajectory of every shard skipped while replaying (``max_steps`` below every path, a
        navigation map the starts all miss): the job converted nothing, which is not a corpus."""
        records = [load_valid_record(self.out, t.shard_id, self.job_hash, verify_hash=False) for t in plan]
        if any(r is None or r["frames"] for r in records):
            return None
        skips = [s.reason for s in self.skipped] + [a["reason"] for r in records for a in r["episodes"]]
        why = ", ".join(f"{k} {n}" for k, n in sorted(Counter(skips).items()))
        return (
            f"convert: no episode of {self.cfg.episodes} was converted: all {len(skips)} were skipped "
            f"({why}); nothing was recorded as done"
        )

    def up_to_date(self, plan: Sequence[ShardTask]) -> dict[str, Any] | None:
        if not (self.out / "manifest.json").is_file():
            return None
        manifest = load_manifest_json(self.out)
        if manifest.get("config_hash") != self.job_hash or manifest.get("inputs_sha256") != self.inputs_hash:
            return None
        return _summary(
            self.out, manifest, written=0, reused=len(plan), status="up to date: nothing to do", timing={}
        )

    def finish(
        self, plan: Sequence[ShardTask], results: list[Any], *, written: int, reused: int, work_s: float
    ) -> dict[str, Any]:
        cfg = self.cfg
        timing: Counter[str] = Counter()
        for r in results:
            timing.update(r["timing"])
        identity = (self.stored, self.job_hash, self.input_entries, self.inputs_hash or "")
        manifest = _build_manifest(cfg, *identity, list(plan), self.skipped, self.notes)
        manifest = public({"schema_version": SCHEMA_VERSION, **manifest}, self.out, self.roots)
        splits = sorted({t.split for t in plan}, key=cfg.splits.index)
        # The card first, the manifest last: a manifest on disk means the whole job is done.
        write_text_atomic(self.out / "README.md", _card(cfg, self.out, splits, manifest))
        write_manifest(self.out, manifest)
        new_frames = sum(r["frames"] for r in results)
        timing_out = {k: round(v, 3) for k, v in sorted(timing.items())}
        timing_out["work_s"] = round(work_s, 3)
        timing_out["frames_per_s"] = round(new_frames / work_s, 1) if work_s > 0 and new_frames else 0.0
        status = "converted" if not reused else f"resumed ({reused} shards reused)"
        for split in manifest["empty_splits"] if self.progress else []:
            n = manifest["counts"]["splits"][split]["episodes"]
            console.print(
                f"[yellow]convert: split {split!r} has no converted episode[/] ({n} read, all skipped: "
                "reasons in manifest.json); it has no shards"
            )
        return _summary(self.out, manifest, written=written, reused=reused, status=status, timing=timing_out)


def run(
    cfg: ConvertConfig,
    *,
    progress: bool = True,
    jobs: int = 1,
    executor: str = "local",
    address: str | None = None,
    wait: bool = False,
) -> dict[str, Any]:
    """Convert (or finish converting) a job; returns a JSON-able summary."""
    return ConvertStage(cfg).run(progress=progress, executor=executor, jobs=jobs, address=address, wait=wait)


def _build_manifest(
    cfg: ConvertConfig,
    stored: dict[str, Any],
    chash: str,
    inputs: list[dict[str, Any]],
    inputs_hash: str,
    plan: list[ShardTask],
    skipped: list[Skipped],
    notes: dict[str, str],
) -> dict[str, Any]:
    shards: list[dict[str, Any]] = []
    accounting: list[dict[str, Any]] = [_skip_entry(s, s.reason, s.detail) for s in skipped]
    frames = samples = 0
    for t in plan:
        rec = load_valid_record(cfg.out, t.shard_id, chash, verify_hash=False)
        if rec is None:
            raise PipelineError(
                f"{cfg.out}: shard {t.shard_id} has no valid completion record after conversion"
            )
        for f in rec["files"]:
            shards.append({k: f[k] for k in ("path", "rows", "bytes", "sha256", "row_groups")})
        frames += rec["frames"]
        samples += rec["samples"]
        accounting += rec["episodes"]
    for a in accounting:
        if a["episode_id"] in notes:
            a["note"] = notes[a["episode_id"]]
    accounting.sort(key=lambda a: (cfg.splits.index(a["split"]), natural_key(a["episode_id"])))
    converted = sum(a["status"] == "converted" for a in accounting)
    per_split = {s: Counter(a["status"] for a in accounting if a["split"] == s) for s in cfg.splits}
    spec = observation_spec(cfg)
    reasons = Counter(a["reason"] for a in accounting if a["status"] == "skipped")
    drifts = [a["drift"]["final_m"] for a in accounting if a.get("drift")]
    modes = Counter(a["replay"] for a in accounting if a.get("replay"))
    return {
        "stage": STAGE,
        "package_version": package_version(),
        "config": stored,
        "config_hash": chash,
        "observation_spec": spec.to_dict(),
        "inputs_sha256": inputs_hash,
        "inputs": inputs,
        "shards": shards,
        "counts": {
            "episodes": len(accounting),
            "converted": converted,
            "skipped": len(accounting) - converted,
            "skipped_by_reason": dict(sorted(reasons.items())),
            "trajectories": len({a["frames_key"] for a in accounting if a["status"] == "converted"}),
            "frames": frames,
            "samples": samples,
            "splits": {
                s: {"episodes": sum(c.values()), "converted": c["converted"]} for s, c in per_split.items()
            },
        },
        "empty_splits": [s for s, c in per_split.items() if not c["converted"]],
        "drift": {
            "episodes": len(drifts),
            "final_m_mean": round(float(np.mean(drifts)), 4) if drifts else None,
            "final_m_max": round(float(np.max(drifts)), 4) if drifts else None,
            "replay": dict(sorted(modes.items())),
        },
        "episodes": accounting,
    }


def observation_spec(cfg: ConvertConfig) -> ObservationSpec:
    """The corpus's spec; recorded frames say so (render ``source``) and where depth and semantics
    came from."""
    spec = ObservationSpec.from_settings(cfg.sim, cfg.resolutions, _color_table(cfg), cfg.prompt)
    if cfg.lerobot is None or cfg.dataset != "lerobot":
        return spec
    return spec.with_changes(
        render="source",
        sparse_rays=None,
        sparse_refinement=None,
        backend="lerobot",
        semantic_source=cfg.lerobot.semantic_source,
        depth_source=cfg.lerobot.depth_source,
    )


def _summary(
    out: Path, manifest: dict[str, Any], *, written: int, reused: int, status: str, timing: dict
) -> dict[str, Any]:
    counts = manifest["counts"]
    frame_bytes = sum(s["bytes"] for s in manifest["shards"] if s["path"].startswith("frames/"))
    sample_bytes = sum(s["bytes"] for s in manifest["shards"] if s["path"].startswith("samples/"))
    n = max(counts["samples"], 1)
    return {
        "out": str(out),
        "status": status,
        "episodes": counts["episodes"],
        "converted": counts["converted"],
        "skipped": counts["skipped"],
        "skipped_by_reason": counts["skipped_by_reason"],
        "empty_splits": manifest.get("empty_splits", []),
        "trajectories": counts["trajectories"],
        "frames": counts["frames"],
        "samples": counts["samples"],
        "shards_written": written,
        "shards_reused": reused,
        "bytes_frames": frame_bytes,
        "bytes_samples": sample_bytes,
        "bytes_per_sample": round((frame_bytes + sample_bytes) / n, 1),
        "drift_final_m_mean": manifest["drift"]["final_m_mean"],
        "timing": timing,
        "config_hash": manifest["config_hash"],
        "manifest": str(out / "manifest.json"),
    }
