"""The backend registry (one entry per backend: config validation, ``make_simulator``, the spec and
``pipeline doctor`` read it) and the one depth rule every frame source applies."""

from __future__ import annotations

import math

import numpy as np
import pytest

from solnav.doctor import backend_status
from solnav.pipeline.config import from_dict
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.sim import base, make_simulator
from solnav.pipeline.sim.base import BACKENDS, Backend, CameraConfig, SimConfig, clip_depth


class FakeSimulator:
    """A backend registered by a test: only what ``make_simulator`` touches."""

    def __init__(self, config: SimConfig):
        self.config = config

    def close(self) -> None:
        pass


def test_an_unknown_backend_is_refused_naming_the_registered_ones() -> None:
    with pytest.raises(PipelineError, match=r"sim\.backend: expected one of 'mesh', 'habitat', got 'ogre'"):
        from_dict(SimConfig, {"backend": "ogre"}, "convert.sim")


def test_one_registration_adds_a_backend(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(base.BACKENDS, "fake", Backend(f"{__name__}:FakeSimulator", "math"))
    cfg = from_dict(SimConfig, {"backend": "fake"}, "convert.sim")
    sim = make_simulator(cfg)
    assert isinstance(sim, FakeSimulator) and sim.config is cfg
    assert backend_status()["fake"] == "ok"


def test_doctor_lists_every_registered_backend() -> None:
    assert set(backend_status()) == set(BACKENDS)


def test_clip_depth_clips_readings_and_keeps_no_reading_zero() -> None:
    cam = CameraConfig(min_depth=0.5, max_depth=5.0)
    raw = np.array([[0.0, 0.2, 1.25, 7.0], [-1.0, math.nan, math.inf, 5.0]], dtype=np.float64)
    got = clip_depth(raw, cam)
    assert got.dtype == np.float32
    assert got.tolist() == [[0.0, 0.5, 1.25, 5.0], [0.0, 0.0, 5.0, 5.0]]
