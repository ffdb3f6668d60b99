"""Convert's input formats: one module each, registered by name (``convert.dataset``).

``vlnce`` (R2R-CE, RxR-CE episodes replayed in a simulator) and ``lerobot`` (recorded RGB-D trajectories)
are the shipped ones; the protocol and the registry are in :mod:`.base`.
"""

from solnav.stages.sources import lerobot, vlnce  # noqa: F401  (their @register_source)
from solnav.stages.sources.base import (
    EpisodeSource,
    Player,
    Trajectory,
    TrajectoryProblem,
    get_source,
    register_source,
    source_names,
)

__all__ = [
    "EpisodeSource",
    "Player",
    "Trajectory",
    "TrajectoryProblem",
    "get_source",
    "register_source",
    "source_names",
]
