"""Simulators: one protocol (:mod:`pipeline.sim.base`), two backends (``mesh`` embedded, ``habitat``)."""

from __future__ import annotations

from solnav.pipeline.errors import PipelineError, SetupError
from solnav.pipeline.sim.base import SimConfig, Simulator


def make_simulator(cfg: SimConfig) -> Simulator:
    """The backend ``cfg.backend`` names, configured by ``cfg`` (presets already resolved by the caller)."""
    if cfg.backend == "mesh":
        from solnav.pipeline.sim.mesh import MeshSimulator

        return MeshSimulator(cfg)
    if cfg.backend == "habitat":
        from solnav.pipeline.sim.habitat import HabitatSimulator

        return HabitatSimulator(cfg)
    raise PipelineError(f"sim.backend: unknown backend {cfg.backend!r} (expected 'mesh' or 'habitat')")


def check_backend(cfg: SimConfig) -> None:
    """Build (and close) the backend once, so a backend or library that cannot load, or a setting it
    refuses, stops a job before anything is written rather than in every worker (no scene is loaded)."""
    try:
        sim = make_simulator(cfg)
    except ImportError as exc:
        raise SetupError(f"sim.backend {cfg.backend!r}: cannot import {exc.name or exc}: {exc}") from None
    sim.close()
