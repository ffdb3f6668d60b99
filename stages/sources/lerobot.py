"""LeRobot-format recorded RGB-D trajectories (InternNav's VLN-CE export, robot logs): the frames are
decoded, not rendered, and semantics come from the dataset or a segmentation model (docs/convert.md)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from solnav.pipeline.episodes import Episode, SplitEpisodes
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.hashing import local_files
from solnav.pipeline.recorded import (
    EpisodeProblem,
    LeRobotConfig,
    check_playback,
    play_back,
    read_lerobot_split,
)
from solnav.pipeline.sim.replay import Replay
from solnav.pipeline.spec import ObservationSpec
from solnav.stages.sources.base import EpisodeSource, Player, Trajectory, TrajectoryProblem, register_source

if TYPE_CHECKING:
    from solnav.stages.convert import ConvertConfig


def _table(cfg: ConvertConfig) -> LeRobotConfig:
    assert cfg.lerobot is not None  # checked when the config was read
    return cfg.lerobot


@register_source
class LeRobot(EpisodeSource):
    name = "lerobot"
    title = "LeRobot-format recorded"
    tag = "lerobot"
    citation = ("LeRobot-format recorded trajectories", "https://github.com/huggingface/lerobot")
    how = "trajectories read from their recorded frames"
    recorded = True

    def check(self, cfg: ConvertConfig) -> None:
        if cfg.lerobot is None:
            raise PipelineError("convert.lerobot: dataset 'lerobot' needs a [convert.lerobot] table")
        if cfg.actions != "gt":
            raise PipelineError("convert.actions: dataset 'lerobot' plays the recorded actions; use 'gt'")

    def read_split(self, cfg: ConvertConfig, split: str) -> SplitEpisodes:
        return read_lerobot_split(cfg.episodes, split, cfg.splits, _table(cfg), cfg.sim.actions)

    def input_files(
        self, cfg: ConvertConfig, files: Sequence[Path], episodes: Sequence[Episode]
    ) -> dict[Path, str]:
        """Metadata, data and video files, and a local segmentation model's files and label map (its
        weights and labels decide every semantic cell)."""
        kinds = {
            p: "frames" if p.suffix in (".parquet", ".mp4") and "meta" not in p.parts else "meta"
            for p in files
        }
        segment = _table(cfg).segment if not _table(cfg).semantic else None
        if segment is not None:
            kinds.update({p: "model" for p in local_files(segment.model)})
            if segment.label_map is not None:
                kinds[Path(segment.label_map)] = "label_map"
        return kinds

    def roots(self, cfg: ConvertConfig) -> dict[str, Path]:
        roots: dict[str, Path] = {}
        segment = cfg.lerobot.segment if cfg.lerobot is not None and not cfg.lerobot.semantic else None
        if segment is not None and local_files(segment.model):
            roots["segment_model"] = Path(segment.model)
        if segment is not None and segment.label_map is not None:
            roots["label_map"] = Path(segment.label_map).parent
        return roots

    def validate(self, cfg: ConvertConfig, episodes: Sequence[Episode]) -> None:
        check_playback(_table(cfg), [Path(e.scene_path) for e in episodes])

    def player(self, cfg: ConvertConfig, color_table: Any) -> Player:
        table = _table(cfg)

        def play(traj: Trajectory) -> Replay:
            try:
                return play_back(traj, table, cfg.sim.camera, cfg.resolutions, color_table, cfg.max_steps)
            except EpisodeProblem as exc:
                raise TrajectoryProblem(exc.reason, str(exc)) from None

        return play

    def spec(self, cfg: ConvertConfig, spec: ObservationSpec) -> ObservationSpec:
        """Recorded frames say so (render ``source``), and where depth and semantics came from."""
        return spec.with_changes(
            render="source",
            sparse_rays=None,
            sparse_refinement=None,
            backend="lerobot",
            semantic_source=_table(cfg).semantic_source,
            depth_source=_table(cfg).depth_source,
        )
