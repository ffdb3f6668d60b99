"""MP3D file readers: axis transform, .house parsing (habitat-sim's rules), and bad scenes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from plyfile import PlyData, PlyElement

from solnav.pipeline.demo.houses import House, Obj, Part
from solnav.pipeline.demo.scene_files import write_scene
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.sim import make_simulator
from solnav.pipeline.sim.base import SimConfig
from solnav.pipeline.sim.mesh import MeshSimulator
from solnav.pipeline.sim.scene_io import mp3d_to_world, read_house, read_semantic_ply, world_to_mp3d


def _scene(tmp: Path) -> Path:
    o = Obj(0, "floor", 0, "floor")
    o.parts.append(Part(np.array([-2.0, -0.05, -2.0]), np.array([2.0, 0.0, 2.0]), (120, 120, 120)))
    c = Obj(1, "chest_of_drawers", 0, "dresser")
    c.parts.append(Part(np.array([1.0, 0.0, 1.0]), np.array([1.5, 0.9, 1.5]), (110, 70, 40)))
    write_scene(House("tiny", [], [], [o, c]), tmp / "tiny")
    return tmp / "tiny" / "tiny.glb"


def test_axis_transform_is_habitats() -> None:
    # file up +Z -> world up +Y; file front +Y -> world front -Z.
    np.testing.assert_allclose(mp3d_to_world(np.array([[0, 0, 1.0]])), [[0, 1, 0]])
    np.testing.assert_allclose(mp3d_to_world(np.array([[0, 1.0, 0]])), [[0, 0, -1]])
    p = np.random.default_rng(0).normal(size=(5, 3))
    np.testing.assert_allclose(world_to_mp3d(mp3d_to_world(p)), p)


def test_files_are_stored_z_up(tmp_path: Path) -> None:
    glb = _scene(tmp_path)
    ply = PlyData.read(str(glb.with_name("tiny_semantic.ply")))
    z = np.asarray(ply["vertex"]["z"])
    assert z.max() == pytest.approx(0.9, abs=1e-6)  # the dresser's top, height along file z
    sem = read_semantic_ply(glb.with_name("tiny_semantic.ply"))
    assert sem.vertices[:, 1].max() == pytest.approx(0.9, abs=1e-6)
    assert set(sem.object_ids.tolist()) == {0, 1}


def test_house_parses_like_habitat(tmp_path: Path) -> None:
    glb = _scene(tmp_path)
    house = read_house(glb.with_suffix(".house"))
    assert [c.mpcat40_name for c in house.categories] == ["floor", "chest_of_drawers"]
    assert house.categories[1].mapping_name == "chest of drawers"  # '#' in the file
    assert house.object_mpcat40(1) == 13 and house.object_mpcat40(0) == 2
    assert house.object_mpcat40(99) == 41  # unknown object -> unlabeled
    text = glb.with_suffix(".house").read_text()
    assert "chest#of#drawers" in text and text.startswith("ASCII 1.1\n")


def test_missing_files_are_named(tmp_path: Path) -> None:
    glb = _scene(tmp_path)
    sim = make_simulator(SimConfig())
    with pytest.raises(PipelineError, match="nothere.glb: scene mesh not found"):
        sim.open_scene(tmp_path / "nothere.glb")
    glb.with_name("tiny_semantic.ply").unlink()
    with pytest.raises(PipelineError, match="tiny_semantic.ply: semantic mesh not found"):
        MeshSimulator(SimConfig()).open_scene(glb)


def test_ply_without_object_id(tmp_path: Path) -> None:
    glb = _scene(tmp_path)
    ply = glb.with_name("tiny_semantic.ply")
    v = np.zeros(3, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    f = np.zeros(1, dtype=[("vertex_indices", "i4", (3,))])
    f["vertex_indices"] = [0, 1, 2]
    PlyData([PlyElement.describe(v, "vertex"), PlyElement.describe(f, "face")]).write(str(ply))
    with pytest.raises(PipelineError, match=r"tiny_semantic.ply: face element has no 'object_id'"):
        MeshSimulator(SimConfig()).open_scene(glb)


def test_house_with_unknown_category_index(tmp_path: Path) -> None:
    glb = _scene(tmp_path)
    house = glb.with_suffix(".house")
    lines = house.read_text().splitlines()
    lines = [ln.replace("O 1 0 1 ", "O 1 0 7 ", 1) if ln.startswith("O 1 ") else ln for ln in lines]
    house.write_text("\n".join(lines) + "\n")
    with pytest.raises(PipelineError, match=r"tiny.house: line \d+: object 1 has category index 7"):
        MeshSimulator(SimConfig()).open_scene(glb)


def test_house_with_bad_header_or_mpcat40(tmp_path: Path) -> None:
    glb = _scene(tmp_path)
    house = glb.with_suffix(".house")
    text = house.read_text()
    house.write_text(text.replace("ASCII 1.1", "ASCII 9"))
    with pytest.raises(PipelineError, match="line 1: expected header"):
        read_house(house)
    house.write_text(text.replace(" 13 chest_of_drawers", " 77 chest_of_drawers"))
    with pytest.raises(PipelineError, match="mpcat40 index 77"):
        read_house(house)
