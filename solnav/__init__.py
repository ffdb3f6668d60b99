"""solnav-pipeline: VLN-CE episodes to SOL-Nav structured observation language corpora, and the policy.

The public API, importable without loading torch until it is used::

    from solnav import Corpus, Policy, ObservationSpec

``Corpus`` opens a converted or augmented output directory (:mod:`solnav.pipeline.corpus`),
``ObservationSpec`` is the record of what determines a frame and a prompt (:mod:`solnav.pipeline.spec`),
``Policy`` loads a ``pipeline run train`` output directory (:mod:`solnav.pipeline.policy.checkpoint`).
Subpackages: ``solnav.pipeline`` (the core), ``solnav.stages`` (convert, augment), ``solnav.train``,
``solnav.eval``; this package itself holds the commands (CLI, inspect, doctor, predict, benchmarks).
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

from solnav.pipeline import __version__

_EXPORTS = {
    "Corpus": "solnav.pipeline.corpus",
    "ObservationSpec": "solnav.pipeline.spec",
    "Policy": "solnav.pipeline.policy.checkpoint",
}

__all__ = ["Corpus", "ObservationSpec", "Policy", "__version__"]


def __getattr__(name: str) -> Any:
    """Import the public classes on first use (``Policy`` pulls in torch and transformers)."""
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'solnav' has no attribute {name!r}")
