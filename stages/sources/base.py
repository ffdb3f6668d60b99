"""The protocol every input format of convert implements, and its registry.

A source reads a split's episodes (with the files it read), names every input file by kind, checks the
environment once before the job writes anything, and plays a trajectory back as frames: a simulator
replay for VLN-CE episodes, a decode of recorded frames for LeRobot datasets. Convert asks the source
registered under ``convert.dataset`` and knows no format itself, so adding a format is one module with
a subclass and ``@register_source``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import pyarrow as pa

from solnav.pipeline.episodes import Episode, SplitEpisodes
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.sim.replay import Replay
from solnav.pipeline.spec import ObservationSpec

if TYPE_CHECKING:
    from solnav.stages.convert import ConvertConfig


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


class TrajectoryProblem(Exception):
    """The trajectory's own fault (off the map, too long, a broken recorded frame): its episodes are
    skipped with ``reason``. Anything else (a model, a library, the disk) stops the job."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


Player = Callable[[Trajectory], Replay]
"""Plays one trajectory back as frames (raises :class:`TrajectoryProblem` for its own faults)."""


class EpisodeSource:
    """One input format. Subclasses set the class attributes and implement :meth:`read_split` and
    :meth:`player`; the rest has defaults."""

    name: ClassVar[str]
    """The ``convert.dataset`` value that selects it."""
    title: ClassVar[str]
    """How the dataset card names the corpus (``R2R-CE``)."""
    citation: ClassVar[tuple[str, str]]
    """The card's source line: the dataset's name and where it is published."""
    tag: ClassVar[str]
    """The card's Hub tag (``r2r-ce``)."""
    how: ClassVar[str] = "episodes replayed in a simulator"
    """How the card says the frames were made."""
    recorded: ClassVar[bool] = False
    """Frames come from the source itself (no scenes, no simulator, the recorded actions)."""

    def check(self, cfg: ConvertConfig) -> None:
        """Settings this format needs or refuses (raised while the config is read)."""
        if cfg.scenes is None:
            raise PipelineError(f"convert.scenes: required for dataset {self.name!r}")

    def read_split(self, cfg: ConvertConfig, split: str) -> SplitEpisodes:
        raise NotImplementedError

    def input_files(
        self, cfg: ConvertConfig, files: Sequence[Path], episodes: Sequence[Episode]
    ) -> dict[Path, str]:
        """Every file the job reads, with its kind (``episodes``, ``gt``, ``scene``, ``frames``, ...)."""
        raise NotImplementedError

    def roots(self, cfg: ConvertConfig) -> dict[str, Path]:
        """Extra roots published files name inputs by, beside ``episodes`` and ``scenes``."""
        return {}

    def validate(self, cfg: ConvertConfig, episodes: Sequence[Episode]) -> None:
        """Load what playing back needs (a backend, a model, decoders) once, before anything is written."""

    def player(self, cfg: ConvertConfig, color_table: Any) -> Player:
        raise NotImplementedError

    def spec(self, cfg: ConvertConfig, spec: ObservationSpec) -> ObservationSpec:
        """The corpus's observation spec from the simulator settings' one."""
        return spec

    def samples_schema(self, schema: pa.Schema) -> pa.Schema:
        """The samples shards' schema (a format may add columns)."""
        return schema

    def extra_columns(self, traj: Trajectory, steps: int) -> dict[str, pa.Array]:
        """Values of the added columns for a trajectory's samples (every instruction x step)."""
        return {}


_SOURCES: dict[str, type[EpisodeSource]] = {}


def register_source(cls: type[EpisodeSource]) -> type[EpisodeSource]:
    """Class decorator: make ``cls`` the source of ``convert.dataset = cls.name``."""
    if cls.name in _SOURCES:
        raise ValueError(f"input format {cls.name!r} is already registered")
    _SOURCES[cls.name] = cls
    return cls


def source_names() -> tuple[str, ...]:
    return tuple(_SOURCES)


def get_source(name: str) -> EpisodeSource:
    cls = _SOURCES.get(name)
    if cls is None:
        raise PipelineError(f"convert.dataset: expected one of {', '.join(_SOURCES)}, got {name!r}")
    return cls()
