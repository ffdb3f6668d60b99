"""Preset settings that change frames: the depth range (VLN-CE's by default, wider on request) and the
RxR-CE eval table's 15 deg action space."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from solnav.eval.run import EvalConfig, resolve_observing
from solnav.pipeline.config import config_hash, load_manifest, load_stage_config
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.prompt import PromptConfig
from solnav.pipeline.sim.base import Pose, SimConfig, resolve_sim
from solnav.pipeline.spec import ObservationSpec
from solnav.stages.convert import ConvertConfig

MANIFESTS = Path(__file__).resolve().parent.parent / "manifests"


def test_depth_range_replaces_only_the_presets_clip():
    default = resolve_sim(SimConfig(preset="r2r_ce"))
    assert (default.camera.min_depth, default.camera.max_depth) == (0.0, 10.0)
    wide = resolve_sim(SimConfig(preset="r2r_ce", depth_range=[0.0, 20.0]))
    assert (wide.camera.min_depth, wide.camera.max_depth) == (0.0, 20.0)
    assert (wide.camera.width, wide.camera.hfov_deg) == (default.camera.width, default.camera.hfov_deg)
    rxr = resolve_sim(SimConfig(preset="rxr_ce", depth_range=[0.1, 8]))
    assert (rxr.camera.width, rxr.camera.max_depth) == (640, 8.0)
    assert resolve_sim(wide) == wide  # resolving twice (convert stores the resolved config) changes nothing
    for bad in ([5.0], [3.0, 2.0], [-1.0, 2.0]):
        with pytest.raises(PipelineError, match="sim.depth_range"):
            SimConfig(depth_range=bad)


def test_depth_range_is_part_of_the_spec_and_the_convert_identity(tmp_path):
    base = ["convert.episodes='e'", "convert.scenes='s'", f"convert.out='{tmp_path}'"]
    old = load_stage_config(MANIFESTS / "r2r_ce.toml", "convert", ConvertConfig, base)
    new = load_stage_config(
        MANIFESTS / "r2r_ce.toml", "convert", ConvertConfig, [*base, "convert.sim.depth_range=[0, 20]"]
    )
    assert old.sim.camera.max_depth == 10.0 and new.sim.camera.max_depth == 20.0
    assert config_hash(old) != config_hash(new)
    spec = lambda c: ObservationSpec.from_settings(c.sim, c.resolutions, None, PromptConfig())  # noqa: E731
    assert ("camera.max_depth", 10.0, 20.0) in spec(old).differences(spec(new))


def test_the_mesh_backend_clips_at_the_set_range(demo_root):
    from solnav.pipeline.episodes import read_split
    from solnav.pipeline.sim import make_simulator

    ep = read_split(
        "r2r", demo_root / "datasets" / "R2R_VLNCE_synthetic", "train", demo_root / "scene_datasets"
    ).episodes[0]
    depths = {}
    for far in (10.0, 2.0):
        sim = make_simulator(resolve_sim(SimConfig(render="full", depth_range=[0.0, far])))
        sim.open_scene(ep.scene_path)
        sim.set_pose(Pose(np.asarray(ep.start_position, dtype=np.float64), ep.start_yaw))
        depths[far] = sim.render().depth
        sim.close()
    assert depths[10.0].max() > 2.0 and depths[2.0].max() <= 2.0
    near = (depths[10.0] > 0) & (depths[10.0] <= 2.0)
    assert np.array_equal(depths[2.0][near], depths[10.0][near])


def _rxr_checkpoint() -> SimpleNamespace:
    """A stand-in for a checkpoint trained on manifests/rxr_ce.toml's corpus: its observation spec."""
    sets = ["convert.episodes='e'", "convert.scenes='s'", "convert.out='o'"]
    convert = load_stage_config(MANIFESTS / "rxr_ce.toml", "convert", ConvertConfig, sets)
    spec = ObservationSpec.from_settings(convert.sim, convert.resolutions, None, convert.prompt)
    return SimpleNamespace(policy=SimpleNamespace(spec=spec), prompt_config=convert.prompt)


def test_the_rxr_eval_table_turns_15_degrees_as_its_corpus_was_derived():
    cp = _rxr_checkpoint()
    assert cp.policy.spec.actions.turn_deg == 15.0
    doc = load_manifest(MANIFESTS / "rxr_ce.toml")
    shipped = load_stage_config(doc, "eval", EvalConfig)
    for checkpoint in (cp, None):  # with the checkpoint, and for the baselines alone
        obs, _ = resolve_observing(shipped, checkpoint)  # type: ignore[arg-type]
        assert obs.sim.actions.turn_deg == 15.0 and obs.sim.camera.width == 640 and not obs.mismatches
    doc["eval"].pop("sim")
    obs, _ = resolve_observing(load_stage_config(doc, "eval", EvalConfig), cp)  # type: ignore[arg-type]
    assert obs.sim.actions.turn_deg == 15.0 and obs.sim.camera.max_depth == 5.0
    doc["eval"]["sim"] = {"preset": "rxr_ce"}  # the plain preset turns 30 deg: refused, naming the key
    with pytest.raises(PipelineError, match="turn_deg"):
        resolve_observing(load_stage_config(doc, "eval", EvalConfig), cp)  # type: ignore[arg-type]
