"""The MP3D-format files of one demo house: ``.glb`` (render mesh), ``_semantic.ply`` (object ids) and
``.house`` (regions, objects, categories), written z-up like MP3D so reading them goes through the real
loader's axis transform."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from solnav.pipeline.demo.houses import CEILING, REGION_CODE, STOREY, House
from solnav.pipeline.obs.semantics import MPCAT40_INDEX
from solnav.pipeline.sim.scene_io import (
    HouseCategory,
    HouseObject,
    HouseRegion,
    world_to_mp3d,
    write_glb,
    write_house,
    write_semantic_ply,
)


def write_scene(house: House, scene_dir: Path) -> dict[str, Any]:
    """The MP3D-format files of one house; returns mesh statistics."""
    scene_dir.mkdir(parents=True, exist_ok=True)
    verts, faces, colors, oids = house.mesh()
    file_verts = world_to_mp3d(verts)
    name = house.name
    write_glb(scene_dir / f"{name}.glb", file_verts, faces, colors)
    write_semantic_ply(scene_dir / f"{name}_semantic.ply", file_verts, faces, oids)
    used = sorted({o.category for o in house.objects}, key=lambda c: MPCAT40_INDEX[c])
    cat_index = {c: i for i, c in enumerate(used)}
    categories = [
        HouseCategory(i, i + 1, c.replace("_", " "), MPCAT40_INDEX[c], c) for c, i in cat_index.items()
    ]
    regions = []
    for r in house.rooms:
        c = world_to_mp3d(np.array([[r.center[0], r.y + 1.3, r.center[1]]]))[0]
        regions.append(HouseRegion(r.index, r.level, REGION_CODE[r.kind], (c[0], c[1], c[2])))
    objects = []
    for o in house.objects:
        c = world_to_mp3d(o.center[None])[0]
        objects.append(HouseObject(o.index, o.room, cat_index[o.category], (c[0], c[1], c[2])))
    lo = world_to_mp3d(np.array([[verts[:, 0].min(), -0.05, verts[:, 2].max()]]))[0]
    top = CEILING + 0.05 + (house.storeys - 1) * STOREY
    hi = world_to_mp3d(np.array([[verts[:, 0].max(), top, verts[:, 2].min()]]))[0]
    write_house(scene_dir / f"{name}.house", name, categories, regions, objects, (lo, hi))
    return {"faces": int(len(faces)), "objects": len(house.objects), "categories": used}
