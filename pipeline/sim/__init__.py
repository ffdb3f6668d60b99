"""Simulators: one protocol (:mod:`pipeline.sim.base`), the backends registered in
:data:`~pipeline.sim.base.BACKENDS` (``mesh`` embedded, ``habitat``)."""

from __future__ import annotations

import importlib

from solnav.pipeline.errors import SetupError
from solnav.pipeline.sim.base import BACKENDS, SimConfig, Simulator


def make_simulator(cfg: SimConfig) -> Simulator:
    """The backend ``cfg.backend`` names, configured by ``cfg`` (presets already resolved by the caller)."""
    module, _, name = BACKENDS[cfg.backend].target.partition(":")
    return getattr(importlib.import_module(module), name)(cfg)


def check_backend(cfg: SimConfig) -> None:
    """Build (and close) the backend once, so a backend or library that cannot load, or a setting it
    refuses, stops a job before anything is written rather than in every worker (no scene is loaded)."""
    try:
        sim = make_simulator(cfg)
    except ImportError as exc:
        raise SetupError(f"sim.backend {cfg.backend!r}: cannot import {exc.name or exc}: {exc}") from None
    sim.close()
