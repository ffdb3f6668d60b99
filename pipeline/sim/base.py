"""The Simulator protocol shared by convert and eval, and the camera / agent / action-space config.

Coordinates are the Habitat world frame: metres, y up, the agent looks along -z at yaw 0. Yaw is a
rotation about +y in radians (counter-clockwise seen from above, so TURN_LEFT adds to it). Angles are
degrees in user-facing config and radians in code.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal, Protocol, runtime_checkable

import numpy as np

from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.actions import Action


@dataclass(frozen=True)
class CameraConfig:
    """One pinhole camera used for RGB, depth and semantic alike (the VLN-CE sensors share a pose)."""

    width: int = 224
    height: int = 224
    hfov_deg: float = 90.0
    sensor_height: float = 1.25
    min_depth: float = 0.0
    max_depth: float = 10.0

    def __post_init__(self) -> None:
        if self.width < 1 or self.height < 1:
            raise PipelineError(f"camera: width/height must be >= 1, got {self.width}x{self.height}")
        if not 0 < self.hfov_deg < 180:
            raise PipelineError(f"camera.hfov_deg: must be in (0, 180), got {self.hfov_deg}")
        if not 0 <= self.min_depth < self.max_depth:
            raise PipelineError(
                f"camera: need 0 <= min_depth < max_depth, got {self.min_depth}, {self.max_depth}"
            )


def clip_depth(depth: np.ndarray, camera: CameraConfig) -> np.ndarray:
    """The depth rule of every frame source (both backends and recorded frames), so a frame means what
    the observation spec's camera says: a reading (> 0) is clipped to ``[min_depth, max_depth]`` like
    VLN-CE's depth sensor; no reading (0, a miss, negative, NaN) is 0. float32 metres (z-depth)."""
    d = np.asarray(depth, dtype=np.float32)
    return np.where(d > 0, np.clip(d, camera.min_depth, camera.max_depth), 0.0).astype(np.float32)


@dataclass(frozen=True)
class AgentConfig:
    height: float = 1.5
    radius: float = 0.1
    allow_sliding: bool = True


@dataclass(frozen=True)
class ActionSpaceConfig:
    forward_m: float = 0.25
    turn_deg: float = 15.0


@dataclass(frozen=True)
class Backend:
    """A simulator backend: its class, imported only when a simulator is made (so an optional library
    such as habitat-sim is imported by the jobs that use it alone), and the library it needs."""

    target: str
    """``module:Class``: the :class:`Simulator` implementation, constructed with a :class:`SimConfig`."""
    requires: str
    """The module the backend cannot run without (``pipeline doctor`` reports whether it imports)."""


BACKENDS: dict[str, Backend] = {
    "mesh": Backend("solnav.pipeline.sim.mesh:MeshSimulator", "embreex"),
    "habitat": Backend("solnav.pipeline.sim.habitat:HabitatSimulator", "habitat_sim"),
}
"""Every simulator backend, by the name ``sim.backend`` takes. Adding one: its module, and one entry here
(``docs/contracts.md``, "Adding a simulator backend")."""


@dataclass(frozen=True)
class SimConfig:
    """What a backend needs to open scenes; ``preset`` fills camera/agent/actions, explicit keys win."""

    backend: str = "mesh"
    """A name in :data:`BACKENDS`."""
    preset: str = "r2r_ce"
    camera: CameraConfig = field(default_factory=CameraConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    actions: ActionSpaceConfig = field(default_factory=ActionSpaceConfig)
    render: Literal["full", "sparse"] = "full"
    """``full``: every pixel (exact; the mesh backend rasterises); ``sparse``: the mesh backend's
    stratified sample image (per-cell statistics of the full frame; the printed two-decimal depth differs
    in about half the cells)."""
    sparse_rays: int = 10
    """Sparse mode: rays per side of each cell of the common grid refinement (10 -> 100 rays a cell, a
    120x120 sample image; meets 99% cell agreement with margin in ``pipeline bench render``)."""
    sparse_refinement: int = 12
    """Sparse mode: L, the common refinement of the grids (a multiple of every resolution; 12 for 6/4/2)."""
    depth_range: list[float] = field(default_factory=list)
    """``[min, max]`` depth clip in metres replacing the preset's (VLN-CE's sensor range: [0, 10] for
    R2R-CE, [0.5, 5] for RxR-CE), the rest of the preset's camera kept; [] keeps the preset's. The
    paper's own listing prints ``depth=11.21``, so its data was rendered with a wider range than
    VLN-CE's (docs/simulators.md, "Depth range")."""
    scene_dataset_config: Path | None = None
    """habitat only: an ``mp3d.scene_dataset_config.json`` for newer habitat-sim versions."""
    gpu_device_id: int = 0

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            choices = ", ".join(repr(b) for b in BACKENDS)
            raise PipelineError(f"sim.backend: expected one of {choices}, got {self.backend!r}")
        if self.depth_range and (
            len(self.depth_range) != 2 or not 0 <= self.depth_range[0] < self.depth_range[1]
        ):
            raise PipelineError(
                f"sim.depth_range: expected [] or [min, max] with 0 <= min < max, got {self.depth_range}"
            )


PRESETS: dict[str, dict[str, object]] = {
    # VLN-CE R2R task config (habitat-lab v0.1.7 vlnce_task.yaml): 224 RGB / 256 depth at HFOV 90. We
    # render all sensors at one resolution; 256x256 keeps the depth sensor's.
    "r2r_ce": {
        "camera": CameraConfig(256, 256, 90.0, 1.25, 0.0, 10.0),
        "agent": AgentConfig(1.5, 0.1, True),
        "actions": ActionSpaceConfig(0.25, 15.0),
    },
    "rxr_ce": {
        "camera": CameraConfig(640, 480, 79.0, 0.88, 0.5, 5.0),
        "agent": AgentConfig(0.88, 0.18, False),
        "actions": ActionSpaceConfig(0.25, 30.0),
    },
    # The RxR-CE sensor and body with SOL-Nav's 15 deg / 0.25 m action space: what an RxR-CE corpus
    # re-derived at 15 deg (manifests/rxr_ce.toml) is evaluated with.
    "rxr_ce_15": {
        "camera": CameraConfig(640, 480, 79.0, 0.88, 0.5, 5.0),
        "agent": AgentConfig(0.88, 0.18, False),
        "actions": ActionSpaceConfig(0.25, 15.0),
    },
    # StreamVLN / InternNav evaluation setting; also SOL-Nav's own 15 deg action space.
    "r2r_ce_640": {
        "camera": CameraConfig(640, 480, 79.0, 1.25, 0.0, 10.0),
        "agent": AgentConfig(1.5, 0.1, True),
        "actions": ActionSpaceConfig(0.25, 15.0),
    },
    # SOL-Nav's robot: RealSense D435i at 640x480 (depth HFOV about 87 deg, range 0.1-10 m), on a Go2.
    "realsense_d435i": {
        "camera": CameraConfig(640, 480, 87.0, 0.4, 0.1, 10.0),
        "agent": AgentConfig(0.4, 0.2, False),
        "actions": ActionSpaceConfig(0.25, 15.0),
    },
}


def resolve_preset(cfg: SimConfig, explicit: Sequence[str] = ()) -> SimConfig:
    """Apply ``cfg.preset``; sub-configs named in ``explicit`` (set in the manifest) are kept as given,
    and ``depth_range`` (when set) replaces the camera's clip range whichever camera that is."""
    if cfg.preset not in PRESETS:
        raise PipelineError(f"sim.preset: unknown preset {cfg.preset!r} (known: {', '.join(PRESETS)})")
    values = {k: v for k, v in PRESETS[cfg.preset].items() if k not in explicit}
    out = replace(cfg, **values)
    if cfg.depth_range:
        low, high = cfg.depth_range
        out = replace(out, camera=replace(out.camera, min_depth=float(low), max_depth=float(high)))
    return out


def resolve_sim(sim: SimConfig) -> SimConfig:
    """Apply the camera preset. A sub-table (camera / agent / actions) that differs from the built-in
    defaults was set in the manifest and wins over the preset; one left at the defaults takes the
    preset's values (the config loader does not tell "given" from "default")."""
    default = SimConfig()
    explicit = [n for n in ("camera", "agent", "actions") if getattr(sim, n) != getattr(default, n)]
    return resolve_preset(sim, explicit)


@dataclass(frozen=True)
class Pose:
    position: np.ndarray
    """(3,) float64, Habitat world frame."""
    yaw: float
    """Radians about +y; 0 looks along -z."""


def yaw_from_quaternion(q: Sequence[float]) -> float:
    """Yaw of a Habitat ``[x, y, z, w]`` quaternion (R2R-CE start rotations are yaw-only)."""
    x, y, z, w = (float(v) for v in q)
    return math.atan2(2.0 * (w * y + x * z), 1.0 - 2.0 * (y * y + x * x))


def quaternion_from_yaw(yaw: float) -> list[float]:
    """``[x, y, z, w]`` for a rotation of ``yaw`` radians about +y."""
    return [0.0, math.sin(yaw / 2.0), 0.0, math.cos(yaw / 2.0)]


@dataclass
class Observation:
    """One rendered step. In sparse mode the arrays are a (L*k)x(L*k) sample image whose kxk blocks lie
    inside the cells of the full frame's L x L common grid refinement, so the same grid extractor gives
    the same cell statistics as on the full frame (up to sampling)."""

    rgb: np.ndarray
    """uint8 HxWx3."""
    depth: np.ndarray
    """float32 HxW metres, z-depth, clipped to the camera range; 0 where nothing was hit."""
    semantic: np.ndarray
    """int32 HxW indices into ``semantic_table``."""
    semantic_table: Sequence[str]
    sparse: bool = False


@runtime_checkable
class Simulator(Protocol):
    """What convert and eval need from a simulator; both backends implement exactly this."""

    config: SimConfig

    def open_scene(self, scene_path: Path) -> None:
        """Load a scene (``.glb`` path; sidecar ``_semantic.ply`` / ``.house`` found beside it)."""

    def set_pose(self, pose: Pose) -> None:
        """Teleport the agent (raises PipelineError naming the pose if it is off the navigable area)."""

    def place(self, pose: Pose) -> None:
        """Teleport without the navigability check: pose replay puts the agent where habitat's was,
        on or off this backend's navigable area (``pipeline.sim.replay``)."""

    def get_pose(self) -> Pose: ...

    def render(self) -> Observation:
        """Render at the current pose (full frame or sparse sample, per ``config.render``)."""

    def step(self, action: Action) -> bool:
        """Apply one action with collision; returns True if the move collided. STOP does nothing."""

    def geodesic_distance(self, a: np.ndarray, b: np.ndarray) -> float:
        """Shortest navigable path length in metres; ``inf`` if unreachable."""

    def is_navigable(self, p: np.ndarray) -> bool: ...

    def greedy_action(self, goal: np.ndarray, goal_radius: float) -> Action:
        """Next action of a greedy geodesic follower toward ``goal`` for the configured action space;
        STOP once within ``goal_radius``."""

    def close(self) -> None: ...
