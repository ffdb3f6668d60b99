"""Trajectories another tool recorded (LeRobot-format RGB-D datasets) as convert's episodes, and their
playback: the recorded frames through the same grid extraction a simulator replay uses.

Reading (in the planning process) turns every episode of every dataset root under a split's directory
into :class:`~solnav.pipeline.episodes.Episode` records (one per instruction), with the recorded actions
mapped to SOL-Nav ids through the ``action_map`` table, or re-derived from recorded poses; a problem
with one episode skips it with a reason. Playback (in the workers) decodes the frames, takes semantics
from the dataset or a segmentation model, extracts the grids and returns what convert's simulator replay
returns: actions, grids per frame, poses (recorded, else zeros) and timings.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow as pa

from solnav.pipeline import lerobot
from solnav.pipeline.episodes import Episode, Skipped, SplitEpisodes, text_problem
from solnav.pipeline.errors import PipelineError, SetupError
from solnav.pipeline.jsonio import loads
from solnav.pipeline.obs.actions import ACTION_NAMES, Action
from solnav.pipeline.obs.segment import SegmentConfig, model_source
from solnav.pipeline.obs.semantics import MPCAT40
from solnav.pipeline.sim.base import ActionSpaceConfig, CameraConfig, clip_depth
from solnav.pipeline.sim.replay import Replay

HABITAT_ACTIONS = {"0": "stop", "1": "move_forward", "2": "turn_left", "3": "turn_right"}
"""VLN-CE / Habitat action ids (what InternNav's converter records), as SOL-Nav action names."""


@dataclass
class LeRobotConfig:
    """The ``[convert.lerobot]`` table: which features hold what, and how to read them (docs/convert.md)."""

    rgb: str = "observation.images.rgb"
    depth: str = ""
    """Depth feature (float array, 16-bit PNG / TIFF image, or grey video); empty: none (depth cells 0)."""
    depth_scale: float = 1000.0
    """Stored depth units per metre (1000: millimetres; 1 for float metres)."""
    semantic: str = ""
    """Feature of per-pixel semantic ids (array or 8/16-bit PNG); empty: from ``segment.model``."""
    semantic_names: list[str] = field(default_factory=list)
    """Names of the semantic ids (index = id); empty: mpcat40 ids."""
    action: str = "action"
    action_map: dict[str, str] = field(default_factory=lambda: dict(HABITAT_ACTIONS))
    """Recorded action value -> SOL-Nav action name (stop, turn_left, turn_right, move_forward)."""
    action_alignment: Literal["taken", "arrived"] = "taken"
    """``taken``: row t holds the action taken at frame t. ``arrived``: row t holds the action that led
    to frame t (InternNav: row 0 is -1), so frame t takes row t+1's and the last frame stops."""
    actions_from: Literal["action", "poses"] = "action"
    """``poses``: re-derive actions from the ``position`` / ``yaw`` features (the action space's steps)."""
    position: str = ""
    """Feature of the agent position [x, y, z] in metres (optional; recorded in frames)."""
    yaw: str = ""
    """Feature of the heading in radians, [1] (optional)."""
    instruction_field: str = "instruction"
    """Task strings that are JSON objects (InternNav): the field holding the instruction."""
    instruction_sep: str = ""
    """Split a task string into several instructions on this separator (InternData-N1:
    ``<INSTRUCTION_SEP>``); each becomes its own episode on the shared trajectory."""
    language: str = "en-US"
    """Language code of every instruction (LeRobot tasks carry none)."""
    decoder: lerobot.Decoder = "auto"
    segment: SegmentConfig = field(default_factory=SegmentConfig)

    def __post_init__(self) -> None:
        if not self.semantic and not self.segment.model:
            raise PipelineError(
                "lerobot: no semantic feature and no segment.model; name one (semantics come from the "
                "dataset or from a segmentation model)"
            )
        if self.depth_scale <= 0:
            raise PipelineError(f"lerobot.depth_scale: must be > 0, got {self.depth_scale}")
        bad = sorted(v for v in self.action_map.values() if v not in ACTION_NAMES)
        if bad:
            raise PipelineError(f"lerobot.action_map: {bad[0]!r} is not one of {', '.join(ACTION_NAMES)}")
        if self.actions_from == "poses" and not (self.position and self.yaw):
            raise PipelineError("lerobot.actions_from: 'poses' needs the position and yaw features")

    @property
    def semantic_source(self) -> str:
        """``dataset``, or ``model:<hub id>`` (a local model directory by its name: published files
        hold no local path)."""
        return "dataset" if self.semantic else model_source(self.segment.model)

    @property
    def depth_source(self) -> str:
        return f"dataset:{self.depth}/{self.depth_scale:g}" if self.depth else "none"


class EpisodeProblem(PipelineError):
    """One recorded episode is unusable; ``reason`` is the manifest's skip code."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


# --- reading (plan time) -----------------------------------------------------------------------------


def split_dir(top: Path, split: str, splits: Sequence[str]) -> Path:
    """A split's datasets live in ``top/<split>``; a single split may also be ``top`` itself."""
    d = Path(top) / split
    if d.is_dir() or len(splits) > 1:
        return d
    return Path(top)


def instructions(task: str, cfg: LeRobotConfig) -> list[str]:
    """The instruction(s) of a task string: a JSON object's ``instruction_field`` or the text itself,
    split on ``instruction_sep``. A task that opens as a JSON object is one: if it does not parse, or
    has no text under ``instruction_field``, the episode is skipped (``bad_task``), never trained on as
    raw JSON; text that cannot be written as UTF-8 is skipped too (``bad_text``)."""
    text = task
    if task.lstrip().startswith("{"):
        try:
            doc = loads(task, "task")
        except PipelineError as exc:
            raise EpisodeProblem("bad_task", f"task string is not valid JSON: {exc}") from None
        value = doc.get(cfg.instruction_field) if isinstance(doc, dict) else None
        if not isinstance(value, str):
            raise EpisodeProblem(
                "bad_task",
                f"task string is a JSON object without a text field {cfg.instruction_field!r} "
                "(lerobot.instruction_field)",
            )
        text = value
    problem = text_problem(text)
    if problem is not None:
        raise EpisodeProblem("bad_text", f"task string: {problem}")
    parts = text.split(cfg.instruction_sep) if cfg.instruction_sep else [text]
    return [p.strip() for p in parts if p.strip()]


def map_actions(raw: Sequence[Any], cfg: LeRobotConfig) -> list[int]:
    """Recorded values -> SOL-Nav ids, one per frame (``arrived``: shifted left, the last frame stops)."""
    values = list(raw[1:]) if cfg.action_alignment == "arrived" else list(raw)
    out = []
    for t, v in enumerate(values):
        key = (
            str(int(v))
            if isinstance(v, (int, np.integer)) or (isinstance(v, float) and v.is_integer())
            else str(v)
        )
        if key not in cfg.action_map:
            row = t + 1 if cfg.action_alignment == "arrived" else t
            raise EpisodeProblem(
                "action_out_of_range", f"field {cfg.action!r}: row {row}: value {v!r} is not in action_map"
            )
        out.append(ACTION_NAMES.index(cfg.action_map[key]))
    if cfg.action_alignment == "arrived":
        out.append(int(Action.STOP))
    return out


def actions_from_poses(positions: np.ndarray, yaws: np.ndarray, space: ActionSpaceConfig) -> list[int]:
    """One action per frame from successive poses: a heading change of at least half a turn step is a
    turn (left = yaw increasing, as in the simulators), else a move of at least half a forward step is a
    forward, and the last frame stops. Two frames with the same pose have no action between them (a
    recording glitch or a pause): refused, not guessed."""
    out = []
    for t in range(len(positions) - 1):
        dyaw = math.remainder(float(yaws[t + 1] - yaws[t]), math.tau)
        step = float(np.linalg.norm(positions[t + 1] - positions[t]))
        if abs(dyaw) >= math.radians(space.turn_deg) / 2:
            out.append(int(Action.TURN_LEFT if dyaw > 0 else Action.TURN_RIGHT))
        elif step >= space.forward_m / 2:
            out.append(int(Action.MOVE_FORWARD))
        else:
            raise EpisodeProblem("pose_no_motion", f"frames {t} and {t + 1}: the pose does not change")
    return out + [int(Action.STOP)]


def _pose_arrays(table: pa.Table, cfg: LeRobotConfig, n: int) -> tuple[np.ndarray, np.ndarray]:
    pos = lerobot.array_column(table.column(cfg.position), [3]) if cfg.position else np.zeros((n, 3))
    yaw = lerobot.array_column(table.column(cfg.yaw), [1])[:, 0] if cfg.yaw else np.zeros(n)
    return pos.astype(np.float64), yaw.astype(np.float64)


def _columns(cfg: LeRobotConfig) -> list[str]:
    cols = [cfg.position, cfg.yaw] if cfg.actions_from == "poses" else [cfg.action, cfg.position, cfg.yaw]
    return [c for c in cols if c] + ["task_index"]


def _check_features(ds: lerobot.Dataset, cfg: LeRobotConfig) -> None:
    keys = [cfg.rgb, cfg.depth, cfg.semantic, cfg.position, cfg.yaw]
    keys += [cfg.action] if cfg.actions_from == "action" else []
    for key in (k for k in keys if k):
        if key not in ds.features:
            raise EpisodeProblem("missing_feature", f"{ds.root / lerobot.INFO_PATH}: no feature {key!r}")


def _episode_actions(table: pa.Table, cfg: LeRobotConfig, space: ActionSpaceConfig) -> list[int]:
    if cfg.actions_from == "poses":
        return actions_from_poses(*_pose_arrays(table, cfg, table.num_rows), space)
    raw = lerobot.array_column(table.column(cfg.action), [1])[:, 0].tolist()
    return map_actions(raw, cfg)


def _rows(ds: lerobot.Dataset, ep: lerobot.EpisodeRef, cfg: LeRobotConfig) -> pa.Table:
    """The episode's rows: a missing or unreadable data file, no rows, or a row count other than the
    episode's recorded ``length`` skip the episode."""
    if not ep.data_file.is_file():
        raise EpisodeProblem("missing_file", f"{ep.data_file}: data file not found")
    try:
        table = lerobot.episode_rows(ds, ep, _columns(cfg))
    except PipelineError as exc:  # a truncated or corrupt data file: its episodes, not the job
        raise EpisodeProblem("bad_file", str(exc)) from None
    if table.num_rows == 0:
        raise EpisodeProblem("empty_episode", f"{ep.data_file}: episode {ep.index} has no rows")
    if ep.length is not None and table.num_rows != ep.length:
        raise EpisodeProblem(
            "length_mismatch",
            f"{ep.data_file}: episode {ep.index} has {table.num_rows} rows, its metadata says length "
            f"{ep.length}",
        )
    return table


def _episodes_of(
    ds: lerobot.Dataset,
    ep: lerobot.EpisodeRef,
    rel: str,
    split: str,
    cfg: LeRobotConfig,
    space: ActionSpaceConfig,
) -> list[Episode]:
    table = _rows(ds, ep, cfg)
    task_index = int(table.column("task_index")[0].as_py())
    task = ds.tasks.get(task_index, ep.tasks[0] if ep.tasks else "")
    texts = instructions(task, cfg)
    if not texts:
        raise EpisodeProblem("empty_instruction", f"task {task_index}: no instruction in {task!r}")
    actions = _episode_actions(table, cfg, space)
    pos, yaw = _pose_arrays(table, cfg, table.num_rows)
    base = f"{rel}/{ep.index}" if rel else str(ep.index)
    parts = Path(rel).parts
    scene = parts[-2] if len(parts) >= 2 else (parts[0] if parts else ds.root.name)
    return [
        Episode(
            dataset="lerobot", split=split, episode_id=base if len(texts) == 1 else f"{base}:{j}",
            trajectory_id=base, scene=scene, scene_path=ds.root,
            start_position=tuple(float(v) for v in pos[0]), start_yaw=float(yaw[0]), goals=(),
            goal_radius=None, geodesic_distance=None, reference_path=(), instruction=text,
            instruction_id=f"{base}:{j}", language=cfg.language, role="", gt_actions=tuple(actions),
            gt_locations=None, source=str(ds.root / lerobot.INFO_PATH),
        )
        for j, text in enumerate(texts)
    ]  # fmt: skip


def _relative(text: str, base: Path) -> str:
    """A message with paths under ``base`` relative to it (published files hold no local path)."""
    return text.replace(f"{base}/", "").replace(str(base), ".")


def episode_index(trajectory_id: str) -> int:
    """The LeRobot ``episode_index`` of a trajectory id built by :func:`read_lerobot_split`."""
    return int(trajectory_id.rsplit("/", 1)[-1])


def read_lerobot_split(
    top: Path, split: str, splits: Sequence[str], cfg: LeRobotConfig, space: ActionSpaceConfig
) -> SplitEpisodes:
    """Every episode of every dataset root under the split's directory; unusable ones skipped with a
    reason. ``files`` lists the metadata, data and video files read."""
    out = SplitEpisodes()
    base = split_dir(top, split, splits)
    for root in lerobot.find_datasets(base):
        ds = lerobot.open_dataset(root)
        rel = root.relative_to(base).as_posix()
        rel = "" if rel == "." else rel
        out.files += lerobot.metadata_files(ds)
        for ep in ds.episodes:
            eid = f"{rel}/{ep.index}" if rel else str(ep.index)
            try:
                _check_features(ds, cfg)
                out.episodes += _episodes_of(ds, ep, rel, split, cfg, space)
            except EpisodeProblem as exc:
                detail = _relative(str(exc), base)
                out.skipped.append(Skipped(split, eid, exc.reason, f"{eid}: {detail}"))
                continue
            out.files += [ep.data_file, *(v.path for v in ep.videos.values())]
    out.files = sorted(set(out.files))
    return out


# --- playback (workers) ------------------------------------------------------------------------------


_DATASETS: dict[Path, lerobot.Dataset] = {}


def _dataset(root: Path) -> lerobot.Dataset:
    if root not in _DATASETS:
        if len(_DATASETS) > 64:
            _DATASETS.clear()
        _DATASETS[root] = lerobot.open_dataset(root)
    return _DATASETS[root]


def _feature(
    ds: lerobot.Dataset, ep: lerobot.EpisodeRef, table: pa.Table, key: str, cfg: LeRobotConfig
) -> Iterator[np.ndarray]:
    kind = ds.dtype(key)
    if kind == "video":
        return lerobot.video_frames(ep.videos[key], ds.fps, table.num_rows, cfg.decoder)
    if kind == "image":
        return lerobot.image_column(ds, table.column(key))
    return iter(lerobot.array_column(table.column(key), ds.features[key]["shape"]))


def _depth(
    raw: np.ndarray | None, shape: tuple[int, int], cfg: LeRobotConfig, camera: CameraConfig
) -> np.ndarray:
    """Stored depth in metres, clipped to the camera's range like a simulator's frames (every cell 0
    without a depth feature)."""
    if raw is None:
        return np.zeros(shape, dtype=np.float32)
    d = raw[..., 0] if raw.ndim == 3 else raw
    return clip_depth((d.astype(np.float64) / cfg.depth_scale).astype(np.float32), camera)


def _check_frame(t: int, rgb: np.ndarray, camera: CameraConfig) -> None:
    want = (camera.height, camera.width, 3)
    if rgb.shape != want or rgb.dtype != np.uint8:
        raise EpisodeProblem(
            "frame_size",
            f"frame {t}: rgb is {rgb.dtype} {rgb.shape}, the camera (sim.camera) is uint8 {want}",
        )


def _pixels(
    ds: lerobot.Dataset, ep: lerobot.EpisodeRef, table: pa.Table, cfg: LeRobotConfig
) -> Iterator[tuple]:
    """(rgb, depth or None, semantic or None) per frame."""
    rgb = _feature(ds, ep, table, cfg.rgb, cfg)
    depth = _feature(ds, ep, table, cfg.depth, cfg) if cfg.depth else iter(lambda: None, 0)
    sem = _feature(ds, ep, table, cfg.semantic, cfg) if cfg.semantic else iter(lambda: None, 0)
    return zip(rgb, depth, sem)


def check_playback(cfg: LeRobotConfig, roots: Sequence[Path]) -> None:
    """What playback loads, loaded once before a job writes anything: the segmentation model (semantics
    from a model) and the decoders the datasets' image and video features need (``roots``: the
    datasets the episodes come from). Raises :class:`SetupError`."""
    from solnav.pipeline.obs.segment import cached_segmenter

    kinds = {
        _dataset(r).dtype(k) for r in dict.fromkeys(roots) for k in (cfg.rgb, cfg.depth, cfg.semantic) if k
    }
    lerobot.check_decoders({k for k in kinds if k}, cfg.decoder)
    if not cfg.semantic:
        cached_segmenter(cfg.segment)


def play_back(
    traj: Any,
    cfg: LeRobotConfig,
    camera: CameraConfig,
    resolutions: Sequence[int],
    color_table: Any,
    max_steps: int,
) -> Replay:
    """Decode a recorded trajectory's frames and extract their grids (semantics from the dataset, or
    from the segmentation model in batches); frame problems raise :class:`EpisodeProblem`."""
    from solnav.pipeline.obs.grids import extract_grids
    from solnav.pipeline.obs.segment import cached_segmenter

    actions = list(traj.actions)
    if len(actions) > max_steps:
        raise EpisodeProblem("too_long", f"{len(actions)} actions exceed max_steps={max_steps}")
    ds = _dataset(Path(traj.scene_path))
    index = episode_index(traj.key.split("~", 1)[0])
    ep = next((e for e in ds.episodes if e.index == index), None)
    if ep is None:
        raise EpisodeProblem("missing_episode", f"{ds.root}: no episode {index}")
    cols = [c for c in (cfg.rgb, cfg.depth, cfg.semantic) if c and ds.dtype(c) != "video"]
    table = lerobot.episode_rows(ds, ep, cols + [c for c in (cfg.position, cfg.yaw) if c])
    seg = None if cfg.semantic else cached_segmenter(cfg.segment)
    names = tuple(cfg.semantic_names) or MPCAT40
    timing = {"decode_s": 0.0, "segment_s": 0.0, "grids_s": 0.0}
    frames: list[dict] = []
    batch: list[tuple] = []

    def flush() -> None:
        sems = [b[2] for b in batch]
        t1 = time.perf_counter()
        if seg is not None:
            sems = seg([b[0] for b in batch])
            timing["segment_s"] += time.perf_counter() - t1
            t1 = time.perf_counter()
        for (rgb, depth, _), sem in zip(batch, sems):
            frames.append(extract_grids(rgb, depth, np.asarray(sem), names, resolutions, color_table))
        timing["grids_s"] += time.perf_counter() - t1
        batch.clear()

    t0 = time.perf_counter()
    try:
        for t, (rgb, depth, sem) in enumerate(_pixels(ds, ep, table, cfg)):
            _check_frame(t, rgb, camera)
            batch.append((rgb, _depth(depth, rgb.shape[:2], cfg, camera), sem))
            timing["decode_s"] += time.perf_counter() - t0
            if len(batch) == (cfg.segment.batch_size if seg is not None else 1):
                flush()
            t0 = time.perf_counter()
        if batch:
            flush()
    except EpisodeProblem as exc:
        raise EpisodeProblem(exc.reason, _relative(str(exc), ds.root)) from None
    except SetupError:  # a decoder or model that cannot run: the job's fault, never this episode's
        raise
    except PipelineError as exc:
        raise EpisodeProblem("bad_frame", _relative(str(exc), ds.root)) from None
    if len(frames) != len(actions):
        raise EpisodeProblem("frame_count", f"{len(frames)} frames for {len(actions)} actions")
    pos, yaw = _pose_arrays(table, cfg, table.num_rows)
    poses = [(pos[t].copy(), float(yaw[t])) for t in range(len(frames))]
    return Replay(actions, frames, poses, pos[-1].copy(), timing, "recorded")
