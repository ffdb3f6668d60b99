"""Matterport-scale demo houses: size, floors, detail where the triangles go, and episodes on every floor."""

from __future__ import annotations

import gzip
import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from solnav.pipeline.demo.houses import STOREY
from solnav.pipeline.demo.mp3d_scale import MeshPart, mp3d_scale_house
from solnav.pipeline.errors import PipelineError


@pytest.mark.parametrize("seed", [0, 3])
def test_mp3d_scale_house_is_matterport_sized(seed: int) -> None:
    """At least 500k triangles, 15 rooms, 2-3 floors; most triangles in furniture, inside its boxes."""
    house = mp3d_scale_house("big", np.random.default_rng([seed, 5]))
    verts, faces, colors, oids = house.mesh()
    assert len(faces) >= 500_000 and len(house.rooms) >= 15 and house.storeys in (2, 3)
    assert len(verts) == len(colors) and len(faces) == len(oids) and faces.max() < len(verts)
    per = Counter()
    for o in house.objects:
        for p in o.parts:
            per[o.category] += len(p.faces) if isinstance(p, MeshPart) else 12
            if isinstance(p, MeshPart):
                assert (p.vertices >= p.lo - 1e-9).all() and (p.vertices <= p.hi + 1e-9).all()
    shell = sum(per[c] for c in ("wall", "floor", "ceiling", "door", "window", "stairs"))
    assert shell < 0.02 * len(faces)
    assert verts[:, 1].max() > (house.storeys - 1) * STOREY + 2.0  # the top floor has its ceiling
    view = house.storey_view(1)
    assert [r.index for r in view.rooms] == list(range(len(view.rooms))) and {
        r.level for r in view.rooms
    } == {0}


def test_option_is_checked(tmp_path: Path) -> None:
    from solnav.pipeline.demo.generate import generate

    with pytest.raises(PipelineError, match="--mp3d-scale"):
        generate(tmp_path, scenes=2, episodes_per_scene=1, seed=0, fmt="r2r", two_storey=1, mp3d_scale=2)


@pytest.mark.slow
def test_generate_writes_a_matterport_scale_house_with_paths_on_its_floors(tmp_path: Path) -> None:
    from solnav.pipeline.demo.generate import generate

    summary = generate(
        tmp_path, scenes=1, episodes_per_scene=4, seed=1, fmt="r2r", progress=False, mp3d_scale=1
    )
    scene = summary["scenes"][0]
    assert scene["faces"] >= 500_000 and scene["storeys"] in (2, 3)
    assert summary["replay_max_location_deviation_m"] == 0.0
    eps = []
    for split in ("train", "val_seen"):
        with gzip.open(
            tmp_path / "datasets" / "R2R_VLNCE_synthetic" / split / f"{split}.json.gz", "rt"
        ) as fh:
            eps += json.load(fh)["episodes"]
    assert eps
    for e in eps:  # each path on one floor, at that floor's height
        ys = {round(p[1], 6) for p in e["reference_path"]}
        assert len(ys) == 1 and next(iter(ys)) % STOREY == pytest.approx(0.0, abs=1e-9)
    root = tmp_path / "scene_datasets" / "synthetic" / scene["scene"]
    assert {p.suffix for p in root.iterdir()} >= {".glb", ".ply", ".house", ".npz"}
