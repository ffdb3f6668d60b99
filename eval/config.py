"""The ``[eval]`` table (:class:`EvalConfig`) and which of its keys only select what is evaluated."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from solnav.eval.agents import POLICIES, split_policy_name
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.prompt import PromptConfig
from solnav.pipeline.obs.segment import SegmentConfig
from solnav.pipeline.sim.base import SimConfig


@dataclass
class EvalConfig:
    """The ``[eval]`` table."""

    dataset: Literal["r2r", "rxr"] = "r2r"
    episodes: Path = field(default_factory=lambda: Path("data/demo/datasets/R2R_VLNCE_synthetic"))
    scenes: Path = field(default_factory=lambda: Path("data/demo/scene_datasets"))
    split: str = "val_unseen"
    roles: list[str] = field(default_factory=lambda: ["guide"])
    """RxR only; evaluation uses the guide role."""
    languages: list[str] = field(default_factory=list)
    """RxR only; empty = all."""
    out: Path = field(default_factory=lambda: Path("out/demo/eval"))
    policies: list[str] = field(default_factory=lambda: ["checkpoint"])
    """Any of checkpoint, oracle, random, forward, stop, and the checkpoint's closed-loop ablations
    ``checkpoint:grids_swapped`` / ``checkpoint:grids_blank``; each gets its own directory and table row."""
    checkpoint: Path | None = None
    """A train output dir (policy ``checkpoint``)."""
    strategy: Literal["first", "chunk", "chain"] = "first"
    max_steps: int = 500
    success_distance: float = 3.0
    dtw: Literal["exact", "fastdtw"] = "exact"
    resolutions: list[int] | None = None
    """Grid resolutions extracted per step; None: the checkpoint's observation spec (else 6, 4, 2)."""
    color_table: Path | None = None
    """A colour table TOML; None: the one embedded in the checkpoint's spec (else the shipped table)."""
    sim: SimConfig | None = None
    """Simulator settings; None: the checkpoint's observation spec (else the defaults). Given (presets
    resolved as convert does): camera, action space and render mode must equal the spec's."""
    prompt: PromptConfig | None = None
    """None: the checkpoint's (or the default for the baselines). Given: must equal the checkpoint's."""
    segment: SegmentConfig | None = None
    """Semantics from a segmentation model run on each rendered RGB frame (a robot-style stream; needs
    ``sim.render = "full"``) instead of the simulator's labels; the spec's ``semantic_source``."""
    allow_spec_mismatch: list[str] = field(default_factory=list)
    """Observation spec keys (``actions.turn_deg``, or a section such as ``camera``) allowed to differ
    from the checkpoint's: a deliberate mismatch, recorded in the summary as ``spec_mismatches``."""
    seed: int = 0
    forward_steps: int = 37
    random_probs: list[float] = field(default_factory=lambda: [0.02, 0.15, 0.15, 0.68])
    limit: int = 0
    """Evaluate only the first N episodes of the split (0: all)."""
    episode_ids: list[str] = field(default_factory=list)
    """Evaluate only these episodes (empty: all)."""
    maps: int = 5
    """Draw top-down maps for the first N episodes."""
    map_episodes: list[str] = field(default_factory=list)
    """... and for these episode ids."""
    offline: Path | None = None
    """A convert output dir: also score the checkpoint teacher-forced on its samples of ``split``."""
    donors: Path | None = None
    """The corpus whose ``split`` samples ``checkpoint:grids_swapped`` takes grids from (None:
    ``offline``)."""
    offline_prompts: Literal["auto", "stored", "frames"] = "auto"
    offline_limit: int = 0
    reads_samples: int = 400
    """With ``offline``: also the reading report on that many seeded samples of the corpus split (step-0
    accuracy with each prompt part taken from another sample; 0: not measured)."""
    selection_episodes: Literal["exclude", "include"] = "exclude"
    """Episodes of ``split`` that picked the checkpoint (its ``train.selection`` held-out set, read from
    the checkpoint's metrics.json): left out of every policy's numbers, or ``include``d (optimistic)."""

    def __post_init__(self) -> None:
        if self.max_steps < 1:
            raise PipelineError(f"eval.max_steps: expected >= 1, got {self.max_steps}")
        if self.success_distance <= 0:
            raise PipelineError(f"eval.success_distance: expected > 0, got {self.success_distance}")
        if not self.policies:
            raise PipelineError("eval.policies: empty; name at least one of " + ", ".join(POLICIES))
        for p in self.policies:
            split_policy_name(p)
        if len(set(self.policies)) != len(self.policies):
            raise PipelineError(f"eval.policies: listed twice in {self.policies}")
        if self.limit < 0:
            raise PipelineError(f"eval.limit: expected >= 0, got {self.limit}")


# Keys that choose which episodes are scored or drawn; they do not change any episode's result, so a
# rerun with other values reuses the finished records.
SELECTION_KEYS = (
    "policies",
    "limit",
    "episode_ids",
    "maps",
    "map_episodes",
    "checkpoint",
    "offline",
    "offline_prompts",
    "offline_limit",
    "reads_samples",
    "selection_episodes",
)


def donor_corpus(cfg: EvalConfig) -> Path | None:
    """The corpus ``checkpoint:grids_swapped`` takes grids from."""
    return cfg.donors if cfg.donors is not None else cfg.offline
