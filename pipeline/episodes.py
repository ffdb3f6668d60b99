"""R2R-CE and RxR-CE episode + ground-truth readers (layouts and fields in ``docs/formats.md``).

Whole-file problems (a truncated gzip, malformed JSON, a wrong top-level shape, a duplicate id) raise
:class:`~pipeline.errors.PipelineError` naming the file. Per-episode problems (a missing or mistyped
field, no gt entry, an unknown scene, an action id out of range, an empty instruction, a language not
asked for) skip that episode with a reason, so the manifest accounts for every input episode.
"""

from __future__ import annotations

import gzip
import math
import os
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from solnav.pipeline.errors import PipelineError, where
from solnav.pipeline.jsonio import loads
from solnav.pipeline.obs.actions import habitat_to_solnav
from solnav.pipeline.sim.base import yaw_from_quaternion
from solnav.pipeline.sim.replay import location_problem

DatasetKind = Literal["r2r", "rxr"]
Vec3 = tuple[float, float, float]
Timed = tuple[str, float | None, float | None]

SCENE_PREFIX = "data/scene_datasets/"
"""Some episode files give ``scene_id`` relative to the repository root; strip it (VLN-CE does too)."""


@dataclass(frozen=True)
class Episode:
    """One instruction on one path, ids as strings, actions already in SOL-Nav ids."""

    dataset: str
    split: str
    episode_id: str
    trajectory_id: str
    scene: str
    scene_path: Path
    start_position: Vec3
    start_yaw: float
    goals: tuple[Vec3, ...]
    goal_radius: float | None
    geodesic_distance: float | None
    """``info.geodesic_distance``: habitat's start-to-goal geodesic on its navmesh (SPL's d0)."""
    reference_path: tuple[Vec3, ...]
    instruction: str
    instruction_id: str
    language: str
    role: str
    gt_actions: tuple[int, ...] | None
    gt_locations: tuple[Vec3, ...] | None
    source: str
    timed_instruction: tuple[Timed, ...] | None = None
    """RxR's ``instruction.timed_instruction``: (word, start, end) per word, times in seconds or None."""


@dataclass(frozen=True)
class Skipped:
    """An input episode that is not converted, and why (``reason`` is a short code, ``detail`` the text)."""

    split: str
    episode_id: str
    reason: str
    detail: str


@dataclass
class SplitEpisodes:
    episodes: list[Episode] = field(default_factory=list)
    skipped: list[Skipped] = field(default_factory=list)
    files: list[Path] = field(default_factory=list)


class _EpisodeProblem(Exception):
    """Internal: one episode is unusable; carries the reason code and the field."""

    def __init__(self, reason: str, field_name: str | None, message: str) -> None:
        super().__init__(message)
        self.reason = reason
        self.field_name = field_name


def load_json_gz(path: Path) -> Any:
    """Read a gzip'd (or plain ``.json``) file; a truncated or corrupt file raises naming the file."""
    try:
        if path.suffix == ".gz":
            with gzip.open(path, "rb") as fh:
                data = fh.read()
        else:
            data = path.read_bytes()
    except FileNotFoundError:
        raise PipelineError(f"{path}: file not found") from None
    except (EOFError, gzip.BadGzipFile, zlib.error) as exc:
        raise PipelineError(f"{path}: corrupt or truncated gzip file ({exc})") from None
    return loads(data, path)


def episode_files(
    dataset: DatasetKind, root: Path, split: str, roles: Sequence[str]
) -> list[tuple[str, Path, Path]]:
    """``(role, episodes file, gt file)`` for a split: R2R has one pair, RxR one per role."""
    d = Path(root) / split
    if dataset == "r2r":
        return [("", d / f"{split}.json.gz", d / f"{split}_gt.json.gz")]
    if dataset == "rxr":
        return [(r, d / f"{split}_{r}.json.gz", d / f"{split}_{r}_gt.json.gz") for r in roles]
    raise PipelineError(f"dataset: unknown dataset kind {dataset!r} (expected 'r2r' or 'rxr')")


def _vec3(value: Any, name: str) -> Vec3:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise _EpisodeProblem("bad_field", name, f"expected [x, y, z], got {value!r}")
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise _EpisodeProblem("bad_field", name, f"expected numbers, got {value!r}") from None
    if not all(math.isfinite(v) for v in out):
        raise _EpisodeProblem("bad_field", name, f"non-finite coordinate in {value!r}")
    return out  # type: ignore[return-value]


def _number(value: Any, name: str, *, positive: bool = False) -> float:
    """A finite JSON number (not a bool or a numeric string); ``positive``: also > 0."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise _EpisodeProblem("bad_field", name, f"expected a finite number, got {value!r}")
    if positive and value <= 0:
        raise _EpisodeProblem("bad_field", name, f"expected a number > 0, got {value!r}")
    return float(value)


UNIT_TOLERANCE = 1e-3
"""How far a start rotation's norm may be from 1 (R2R-CE / RxR-CE store them normalised to ~1e-7)."""


def _yaw(rot: Any) -> float:
    """Yaw of a unit ``[x, y, z, w]`` start rotation; NaN, a non-number or a non-unit (e.g. all-zero)
    quaternion is refused, not read as some yaw."""
    name = "start_rotation"
    if not isinstance(rot, (list, tuple)) or len(rot) != 4:
        raise _EpisodeProblem("bad_field", name, f"expected [x, y, z, w], got {rot!r}")
    q = [_number(v, f"{name}[{i}]") for i, v in enumerate(rot)]
    norm = math.sqrt(sum(v * v for v in q))
    if abs(norm - 1.0) > UNIT_TOLERANCE:
        raise _EpisodeProblem("bad_field", name, f"not a unit quaternion (norm {norm:.6g}): {rot!r}")
    return yaw_from_quaternion(q)


def _path(value: Any, name: str) -> tuple[Vec3, ...]:
    if not isinstance(value, list):
        raise _EpisodeProblem("bad_field", name, f"expected a list of [x, y, z], got {type(value).__name__}")
    return tuple(_vec3(p, f"{name}[{i}]") for i, p in enumerate(value))


def _timed(value: Any) -> tuple[Timed, ...] | None:
    """RxR's ``timed_instruction``: a list of ``{word, start_time, end_time}``. A time that is missing or
    not a finite number (RxR has a few) is None; a malformed list or word is a bad field."""
    if value is None:
        return None
    name = "instruction.timed_instruction"
    if not isinstance(value, list):
        raise _EpisodeProblem("bad_field", name, f"expected a list, got {type(value).__name__}")
    out = []
    for i, w in enumerate(value):
        if not isinstance(w, dict) or not isinstance(w.get("word"), str):
            raise _EpisodeProblem(
                "bad_field", f"{name}[{i}]", f"expected {{word, start_time, end_time}}, got {w!r}"
            )
        times = []
        for key in ("start_time", "end_time"):
            t = w.get(key)
            ok = isinstance(t, (int, float)) and not isinstance(t, bool) and math.isfinite(t)
            times.append(float(t) if ok else None)
        out.append((utf8(w["word"], f"{name}[{i}].word"), times[0], times[1]))
    return tuple(out)


def _require(rec: dict[str, Any], key: str) -> Any:
    if key not in rec or rec[key] is None:
        raise _EpisodeProblem("missing_field", key, "required field is missing")
    return rec[key]


def _id(value: Any, name: str) -> str:
    if isinstance(value, bool) or not isinstance(value, (int, str)) or str(value) == "":
        raise _EpisodeProblem("bad_field", name, f"expected an int or str id, got {value!r}")
    return utf8(str(value), name)


def text_problem(text: str) -> str | None:
    """Why ``text`` cannot be written as UTF-8 (a lone surrogate, which JSON's ``\\ud800`` escapes can
    produce), else None."""
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as exc:
        return f"not valid text: {exc.reason} at position {exc.start} ({text[exc.start]!r})"
    return None


def utf8(text: str, name: str) -> str:
    """``text`` if it can be written (Parquet stores UTF-8), else the episode is skipped (``bad_text``)."""
    problem = text_problem(text)
    if problem is not None:
        raise _EpisodeProblem("bad_text", name, problem)
    return text


def inside(path: Path, root: Path) -> bool:
    """Whether ``path`` lies under ``root`` once ``..`` and absolute components are applied. Lexical on
    purpose: a symlink inside the root (``data/scene_datasets/mp3d`` on another disk) is the root's."""
    top = os.path.normpath(os.path.abspath(root))
    return os.path.normpath(os.path.abspath(path)).startswith(top.rstrip(os.sep) + os.sep)


class _SceneResolver:
    """Maps ``scene_id`` to a file under the scene root, checking existence once per scene."""

    def __init__(self, scenes_root: Path) -> None:
        self.root = Path(scenes_root)
        self._cache: dict[str, Path | None] = {}

    def __call__(self, scene_id: str) -> Path:
        if scene_id not in self._cache:
            rel = scene_id[len(SCENE_PREFIX) :] if scene_id.startswith(SCENE_PREFIX) else scene_id
            p = self.root / rel
            if not inside(p, self.root):
                raise _EpisodeProblem(
                    "scene_outside_root", "scene_id", f"scene {scene_id!r} resolves outside {self.root}"
                )
            self._cache[scene_id] = p if p.is_file() else None
        p = self._cache[scene_id]
        if p is None:
            raise _EpisodeProblem(
                "unknown_scene", "scene_id", f"scene {scene_id!r} not found under {self.root}"
            )
        return p


def _ground_truth(
    entry: Any, start: Vec3, need_actions: bool, forward_m: float | None
) -> tuple[tuple[int, ...] | None, tuple[Vec3, ...] | None]:
    """An episode's gt ``(actions in SOL-Nav ids or None, locations or None)``; with ``forward_m``,
    locations the actions cannot have walked are refused (``bad_locations``)."""
    if entry is None:
        raise _EpisodeProblem("missing_gt", None, "episode has no entry in the gt file")
    if not isinstance(entry, dict):
        raise _EpisodeProblem("bad_gt", None, "gt entry is not an object")
    actions = locations = None
    if need_actions:
        raw = entry.get("actions")
        if not isinstance(raw, list) or not raw:
            raise _EpisodeProblem("bad_gt", "actions", f"expected a non-empty list, got {raw!r}")
        try:
            actions = tuple(int(a) for a in habitat_to_solnav(raw))
        except PipelineError as exc:
            raise _EpisodeProblem("action_out_of_range", "actions", str(exc)) from None
    if entry.get("locations") is not None:
        locations = _path(entry["locations"], "locations")
    if forward_m and actions is not None and locations:
        problem = location_problem(start, locations, actions, forward_m)
        if problem is not None:
            raise _EpisodeProblem("bad_locations", "locations", problem)
    return actions, locations


def _parse_episode(
    rec: dict[str, Any],
    gt: dict[str, Any] | None,
    *,
    dataset: str,
    split: str,
    role: str,
    source: str,
    scenes: _SceneResolver,
    need_actions: bool,
    forward_m: float | None = None,
) -> Episode:
    eid = _id(rec.get("episode_id"), "episode_id")
    tid = _id(rec["trajectory_id"], "trajectory_id") if rec.get("trajectory_id") is not None else eid
    scene_id = _require(rec, "scene_id")
    if not isinstance(scene_id, str) or not scene_id:
        raise _EpisodeProblem("bad_field", "scene_id", f"expected a scene path, got {scene_id!r}")
    start = _vec3(_require(rec, "start_position"), "start_position")
    yaw = _yaw(_require(rec, "start_rotation"))
    goals_raw = rec.get("goals") or []
    if not isinstance(goals_raw, list):
        raise _EpisodeProblem("bad_field", "goals", f"expected a list, got {type(goals_raw).__name__}")
    goals = []
    radius = None
    for i, g in enumerate(goals_raw):
        if not isinstance(g, dict):
            raise _EpisodeProblem("bad_field", f"goals[{i}]", "expected an object with 'position'")
        goals.append(_vec3(g.get("position"), f"goals[{i}].position"))
        if i == 0 and g.get("radius") is not None:
            radius = _number(g["radius"], "goals[0].radius", positive=True)
    ref = _path(rec.get("reference_path") or [], "reference_path")
    info = rec.get("info")
    geodesic = None
    if isinstance(info, dict) and info.get("geodesic_distance") is not None:
        geodesic = _number(info["geodesic_distance"], "info.geodesic_distance")
    instr = _require(rec, "instruction")
    if not isinstance(instr, dict):
        raise _EpisodeProblem("bad_field", "instruction", "expected an object with 'instruction_text'")
    text = instr.get("instruction_text")
    if not isinstance(text, str):
        raise _EpisodeProblem("missing_field", "instruction.instruction_text", f"expected text, got {text!r}")
    if not text.strip():  # whitespace around the text is kept: R2R-CE's and the authors' prompts have it
        raise _EpisodeProblem("empty_instruction", "instruction.instruction_text", "empty instruction")
    utf8(text, "instruction.instruction_text")
    language = utf8(str(instr.get("language") or "en-US"), "instruction.language")
    iid = str(instr["instruction_id"]) if instr.get("instruction_id") is not None else eid
    utf8(iid, "instruction.instruction_id")
    timed = _timed(instr.get("timed_instruction"))
    scene_path = scenes(utf8(scene_id, "scene_id"))

    actions = locations = None
    if gt is not None:
        actions, locations = _ground_truth(gt.get(eid), start, need_actions, forward_m)
    elif need_actions:
        raise _EpisodeProblem("missing_gt", None, "no gt file, and actions = 'gt' needs one")

    return Episode(
        dataset=dataset,
        split=split,
        episode_id=eid,
        trajectory_id=tid,
        scene=Path(scene_id).stem,
        scene_path=scene_path,
        start_position=start,
        start_yaw=yaw,
        goals=tuple(goals),
        goal_radius=radius,
        geodesic_distance=geodesic,
        reference_path=ref,
        instruction=text,
        instruction_id=iid,
        language=language,
        role=role,
        gt_actions=actions,
        gt_locations=locations,
        source=source,
        timed_instruction=timed,
    )


def _load_episode_list(path: Path) -> list[Any]:
    doc = load_json_gz(path)
    if not isinstance(doc, dict) or not isinstance(doc.get("episodes"), list):
        raise PipelineError(f"{path}: expected a JSON object with an 'episodes' list")
    return doc["episodes"]


def _load_gt(path: Path) -> dict[str, Any]:
    doc = load_json_gz(path)
    if not isinstance(doc, dict):
        raise PipelineError(f"{path}: expected a JSON object keyed by episode id")
    return {str(k): v for k, v in doc.items()}


def read_split(
    dataset: DatasetKind,
    root: Path,
    split: str,
    scenes_root: Path,
    *,
    roles: Sequence[str] = ("guide",),
    languages: Sequence[str] | None = None,
    need_actions: bool = True,
    require_gt: bool = True,
    forward_m: float | None = None,
) -> SplitEpisodes:
    """Read one split's episodes (+ gt), skipping unusable episodes with a reason.

    ``need_actions``: the gt actions are replayed (``actions = "gt"``), so each must be a valid id.
    ``require_gt``: a missing gt file is an error; otherwise episodes carry no gt (drift is not measured).
    ``forward_m``: the gt's forward step; gt ``locations`` that the gt actions cannot have walked
    (:func:`~solnav.pipeline.sim.replay.location_problem`) skip the episode (``bad_locations``).
    """
    out = SplitEpisodes()
    scenes = _SceneResolver(scenes_root)
    langs = set(languages) if languages else None
    seen: set[str] = set()
    for role, ep_file, gt_file in episode_files(dataset, root, split, roles):
        if not ep_file.is_file():
            raise PipelineError(f"{ep_file}: episode file not found (dataset {dataset!r}, split {split!r})")
        records = _load_episode_list(ep_file)
        out.files.append(ep_file)
        gt = None
        if gt_file.is_file():
            gt = _load_gt(gt_file)
            out.files.append(gt_file)
        elif require_gt:
            raise PipelineError(f"{gt_file}: gt file not found (test splits have no ground truth)")
        for i, rec in enumerate(records):
            if not isinstance(rec, dict) or "episode_id" not in rec:
                raise PipelineError(
                    f"{where(ep_file.name, None, f'episodes[{i}]')}: record has no 'episode_id'"
                )
            eid = str(rec["episode_id"])
            if eid in seen:
                raise PipelineError(f"{where(ep_file.name, eid)}: duplicate episode id")
            seen.add(eid)
            try:
                ep = _parse_episode(
                    rec,
                    gt,
                    dataset=dataset,
                    split=split,
                    role=role,
                    source=ep_file.name,
                    scenes=scenes,
                    need_actions=need_actions,
                    forward_m=forward_m,
                )
            except _EpisodeProblem as exc:
                detail = f"{where(ep_file.name, eid, exc.field_name)}: {exc}"
                out.skipped.append(Skipped(split, eid, exc.reason, detail))
                continue
            if langs is not None and ep.language not in langs:
                detail = f"language {ep.language!r} not in languages {sorted(langs)}"
                out.skipped.append(Skipped(split, eid, "language_filtered", detail))
                continue
            out.episodes.append(ep)
    return out
