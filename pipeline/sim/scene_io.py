"""MP3D scene files: the textured ``.glb``, the ``_semantic.ply`` instance mesh and the ``.house`` file.

Axis convention. MP3D meshes are stored z-up. habitat-sim treats every ``.glb`` stage as an MP3D mesh
with file up = +Z and file front = +Y (``src/esp/metadata/managers/StageAttributesManager.cpp``,
``StageAttributesManager::setDefaultAssetNameBasedAttributes``: ``up2{0, 0, 1}``, ``fwd2{0, 1, 0}`` for
names ending in ``.glb``) and loads the ``_semantic.ply`` with the same frame (``ResourceManager.cpp``,
``createStageAssetInfosFromAttributes``), mapping them onto its world up = +Y, front = -Z. That rotation
sends file (x, y, z) to world (x, z, -y); :func:`mp3d_to_world` applies it here.

The ``.house`` reader follows habitat-sim's ``SemanticScene::buildMp3dHouse``
(``src/esp/scene/SemanticScene.cpp``): header ``ASCII 1.1``; ``C category_index mapping_index
mapping_name mpcat40_index mpcat40_name ...`` (``#`` stands for a space in mapping names; categories are
addressed by their position in the file); ``O object_index region_index category_index px py pz ...``
(category_index < 0: no category); ``R region_index level_index 0 0 label px py pz ...``. An object's
category name is its mpcat40 name (``Mp3dObjectCategory::name("")`` returns ``mpcat40Name_``).
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from plyfile import PlyData, PlyElement

from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.semantics import MPCAT40, MPCAT40_INDEX, normalize_category

HOUSE_HEADER = "ASCII 1.1"
UNLABELED = MPCAT40_INDEX["unlabeled"]
VOID = MPCAT40_INDEX["void"]

# world (x, y, z) = file (x, z, -y): a proper rotation (det +1), so triangle winding is kept.
MP3D_TO_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def mp3d_to_world(points: np.ndarray) -> np.ndarray:
    """File (z-up) coordinates -> habitat world (y-up)."""
    return np.asarray(points, dtype=np.float64) @ MP3D_TO_WORLD.T


def world_to_mp3d(points: np.ndarray) -> np.ndarray:
    """Habitat world (y-up) -> file (z-up) coordinates (the inverse rotation is the transpose)."""
    return np.asarray(points, dtype=np.float64) @ MP3D_TO_WORLD


def scene_files(glb: Path) -> tuple[Path, Path, Path]:
    """The sidecar paths habitat-sim derives from a stage ``.glb``: ``.house`` and ``_semantic.ply``."""
    stem = glb.with_suffix("")
    return glb, Path(f"{stem}_semantic.ply"), stem.with_suffix(".house")


def scene_inputs(glb: Path) -> list[Path]:
    """Every file a backend may read for a scene (mesh, semantic mesh, house, navmesh, navigability
    map) that exists: what a stage's input identity covers."""
    stem = glb.with_suffix("")
    candidates = [*scene_files(glb), stem.with_suffix(".navmesh"), stem.with_suffix(".navmap.npz")]
    return [p for p in candidates if p.is_file()]


# ---------------------------------------------------------------------------------------------- house


@dataclass(frozen=True)
class HouseCategory:
    index: int
    mapping_index: int
    mapping_name: str
    mpcat40_index: int
    mpcat40_name: str


@dataclass(frozen=True)
class HouseObject:
    index: int
    region: int
    category: int
    """Position in the file's C lines; < 0 for no category."""
    center: tuple[float, float, float]
    """File (z-up) coordinates, as stored."""


@dataclass(frozen=True)
class HouseRegion:
    index: int
    level: int
    label: str
    center: tuple[float, float, float]


@dataclass
class House:
    path: Path
    categories: list[HouseCategory] = field(default_factory=list)
    objects: dict[int, HouseObject] = field(default_factory=dict)
    regions: list[HouseRegion] = field(default_factory=list)

    def object_mpcat40(self, object_id: int) -> int:
        """mpcat40 index of an object (its C line's mpcat40 name); unknown objects are ``unlabeled``."""
        obj = self.objects.get(int(object_id))
        if obj is None or obj.category < 0:
            return UNLABELED
        cat = self.categories[obj.category]
        return MPCAT40_INDEX.get(normalize_category(cat.mpcat40_name), UNLABELED)

    def object_category_table(self, n: int) -> np.ndarray:
        """int array: object id (0..n-1) -> mpcat40 index, for vectorised per-face lookups."""
        table = np.full(max(n, 1), UNLABELED, dtype=np.int32)
        for oid in self.objects:
            if 0 <= oid < n:
                table[oid] = self.object_mpcat40(oid)
        return table


def _ints(path: Path, lineno: int, tokens: list[str], idx: list[int]) -> list[int]:
    try:
        return [int(tokens[i]) for i in idx]
    except (IndexError, ValueError):
        raise PipelineError(f"{path}: line {lineno}: malformed {tokens[0]} line") from None


def _vec(path: Path, lineno: int, tokens: list[str], at: int) -> tuple[float, float, float]:
    try:
        return (float(tokens[at]), float(tokens[at + 1]), float(tokens[at + 2]))
    except (IndexError, ValueError):
        raise PipelineError(f"{path}: line {lineno}: malformed {tokens[0]} line (position)") from None


def read_house(path: Path) -> House:
    """Parse the C / O / R lines of an MP3D ``.house`` file the way habitat-sim does."""
    path = Path(path)
    if not path.is_file():
        raise PipelineError(f"{path}: .house file not found")
    lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    if not lines or lines[0].strip() != HOUSE_HEADER:
        raise PipelineError(f"{path}: line 1: expected header {HOUSE_HEADER!r}")
    house = House(path)
    pending: list[tuple[int, HouseObject]] = []
    for lineno, line in enumerate(lines[1:], start=2):
        tokens = line.split()
        if not tokens:
            continue
        kind = tokens[0]
        if kind == "C":
            index, mapping_index, mpcat40_index = _ints(path, lineno, tokens, [1, 2, 4])
            if len(tokens) < 6:
                raise PipelineError(f"{path}: line {lineno}: malformed C line")
            if not 0 <= mpcat40_index < len(MPCAT40):
                raise PipelineError(
                    f"{path}: line {lineno}: mpcat40 index {mpcat40_index} outside 0..{len(MPCAT40) - 1}"
                )
            name = tokens[3].replace("#", " ")
            house.categories.append(HouseCategory(index, mapping_index, name, mpcat40_index, tokens[5]))
        elif kind == "O":
            index, region, category = _ints(path, lineno, tokens, [1, 2, 3])
            pending.append((lineno, HouseObject(index, region, category, _vec(path, lineno, tokens, 4))))
        elif kind == "R":
            index, level = _ints(path, lineno, tokens, [1, 2])
            if len(tokens) < 9:
                raise PipelineError(f"{path}: line {lineno}: malformed R line")
            house.regions.append(HouseRegion(index, level, tokens[5], _vec(path, lineno, tokens, 6)))
    for lineno, obj in pending:
        if obj.category >= len(house.categories):
            raise PipelineError(
                f"{path}: line {lineno}: object {obj.index} has category index {obj.category}, but the file "
                f"has {len(house.categories)} C lines"
            )
        house.objects[obj.index] = obj
    return house


def write_house(
    path: Path,
    name: str,
    categories: list[HouseCategory],
    regions: list[HouseRegion],
    objects: list[HouseObject],
    bbox: tuple[np.ndarray, np.ndarray],
) -> None:
    """Write an MP3D-format ``.house`` (H, L, R, C, O lines; file z-up coordinates). One L line per level
    the regions name (habitat-sim's parser indexes levels by the R lines' level, so each must exist);
    level 0 sits at the box's floor, a level above at its lowest region centre less 1.3 m (the demo puts
    region centres 1.3 m above their floor)."""
    lo, hi = (np.asarray(v, dtype=float) for v in bbox)
    f = "{:.6f}".format
    box = " ".join(f(v) for v in (*lo, *hi))
    out = [HOUSE_HEADER]
    levels = sorted({r.level for r in regions} | {0})
    counts = f"0 0 0 0 0 {len(objects)} {len(categories)} {len(regions)} 0 {len(levels)}"  # images ... levels
    out.append(f"H {name} house {counts}  0 0 0 0 0  {box}  0 0 0 0 0")
    centre = (lo + hi) / 2
    for lv in levels:
        members = [r for r in regions if r.level == lv]
        z = lo[2] if lv == 0 else min(r.center[2] for r in members) - 1.3
        out.append(f"L {lv} {len(members)} -  {f(centre[0])} {f(centre[1])} {f(z)}  {box}  0 0 0 0 0")
    for r in regions:
        c = " ".join(f(v) for v in r.center)
        out.append(f"R {r.index} {r.level} 0 0 {r.label}  {c}  {box}  {f(hi[2] - lo[2])}  0 0 0 0")
    for c in categories:
        out.append(
            f"C {c.index} {c.mapping_index} {c.mapping_name.replace(' ', '#')} {c.mpcat40_index} "
            f"{c.mpcat40_name} 0 0 0 0 0"
        )
    for o in objects:
        c = " ".join(f(v) for v in o.center)
        out.append(f"O {o.index} {o.region} {o.category}  {c}  1 0 0  0 1 0  0.5 0.5 0.5  0 0 0 0 0 0 0 0")
    path.write_text("\n".join(out) + "\n", encoding="utf-8")


# ------------------------------------------------------------------------------------------ semantic ply


@dataclass
class SemanticMesh:
    vertices: np.ndarray
    """(V, 3) float64, world frame."""
    faces: np.ndarray
    """(F, 3) int64."""
    object_ids: np.ndarray
    """(F,) int64: ``.house`` object index of each face."""


def read_semantic_ply(path: Path) -> SemanticMesh:
    """Read a binary ``_semantic.ply`` (per-face ``object_id``) into the world frame."""
    path = Path(path)
    if not path.is_file():
        raise PipelineError(f"{path}: semantic mesh not found")
    try:
        ply = PlyData.read(str(path))
        vert = ply["vertex"]
        face = ply["face"]
    except Exception as exc:  # plyfile raises several types for a corrupt file
        raise PipelineError(f"{path}: not a readable PLY file: {exc}") from exc
    names = {p.name for p in face.properties}
    if "object_id" not in names:
        raise PipelineError(f"{path}: face element has no 'object_id' property (found: {sorted(names)})")
    key = "vertex_indices" if "vertex_indices" in names else "vertex_index"
    try:
        faces = np.asarray(face[key].tolist(), dtype=np.int64).reshape(-1, 3)
    except ValueError:
        raise PipelineError(f"{path}: faces must be triangles") from None
    xyz = np.stack([vert["x"], vert["y"], vert["z"]], axis=1)
    return SemanticMesh(mp3d_to_world(xyz), faces, np.asarray(face["object_id"], dtype=np.int64))


def object_colors(object_ids: np.ndarray) -> np.ndarray:
    """A distinct uint8 RGB per object id (golden-ratio hue walk), like MP3D's per-object vertex colours."""
    ids = np.asarray(object_ids, dtype=np.int64)
    hue = (ids * 0.618033988749895) % 1.0
    k = (np.arange(3)[None, :] / 3.0 + hue[:, None]) % 1.0
    rgb = 0.5 + 0.5 * np.cos(2 * np.pi * k)
    return np.clip(np.rint(40 + 215 * rgb), 0, 255).astype(np.uint8)


def write_semantic_ply(
    path: Path, vertices_file: np.ndarray, faces: np.ndarray, object_ids: np.ndarray
) -> None:
    """Binary little-endian PLY with per-vertex position and colour and per-face ``object_id`` (file
    frame). habitat-sim refuses a semantic PLY without 8-bit vertex colours (real MP3D ones carry
    them); each vertex takes its object's colour (the demo's objects share no vertices)."""
    v = np.zeros(
        len(vertices_file),
        dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")],
    )
    v["x"], v["y"], v["z"] = vertices_file.T
    vert_obj = np.zeros(len(vertices_file), dtype=np.int64)
    vert_obj[np.asarray(faces).ravel()] = np.repeat(np.asarray(object_ids, dtype=np.int64), 3)
    v["red"], v["green"], v["blue"] = object_colors(vert_obj).T
    fdt = [("vertex_indices", "i4", (3,)), ("object_id", "i4")]
    fa = np.zeros(len(faces), dtype=fdt)
    fa["vertex_indices"] = faces
    fa["object_id"] = object_ids
    PlyData([PlyElement.describe(v, "vertex"), PlyElement.describe(fa, "face")], byte_order="<").write(
        str(path)
    )


MP3D_DATASET_CONFIG = "mp3d.scene_dataset_config.json"
"""The scene dataset config's file name at the dataset root (habitat-lab ships one for MP3D)."""


def mp3d_dataset_config() -> dict[str, Any]:
    """The stage attributes of habitat's MP3D scene dataset config: z-up ``.glb`` stages (front +y),
    a y-up semantic PLY (front -z) and the sidecars beside each ``.glb``. Without it habitat-sim 0.3.3
    rotates the semantic mesh twice and it misses the RGB geometry."""
    name = "%%CONFIG_NAME_AS_ASSET_FILENAME%%"
    return {
        "stages": {
            "paths": {".glb": ["*/*.glb"]},
            "default_attributes": {
                "shader_type": "flat",
                "nav_asset": f"{name}.navmesh",
                "semantic_asset": f"{name}_semantic.ply",
                "semantic_descriptor_filename": f"{name}.house",
                "up": [0, 0, 1],
                "front": [0, 1, 0],
                "semantic_up": [0, 1, 0],
                "semantic_front": [0, 0, -1],
                "origin": [0, 0, 0],
            },
        },
        "objects": {},
        "light_setups": {},
        "scene_instances": {"default_attributes": {"default_lighting": "no_lights"}},
    }


def write_dataset_config(root: Path) -> Path:
    """Write :func:`mp3d_dataset_config` at a scene dataset root (scenes in ``root/{scene}/{scene}.glb``)."""
    path = Path(root) / MP3D_DATASET_CONFIG
    path.write_text(json.dumps(mp3d_dataset_config(), indent=2) + "\n", encoding="utf-8")
    return path


def find_dataset_config(glb: Path, levels: int = 3) -> Path | None:
    """The nearest ``*.scene_dataset_config.json`` in the scene's folder or up to ``levels`` above it."""
    d = Path(glb).resolve().parent
    for _ in range(levels + 1):
        found = sorted(d.glob("*.scene_dataset_config.json"))
        if found:
            return found[0]
        d = d.parent
    return None


# ----------------------------------------------------------------------------------------------- glb


@dataclass
class RenderMesh:
    """A stage mesh flattened for ray casting, with what is needed to colour a hit unlit."""

    vertices: np.ndarray
    """(V, 3) float64, world frame."""
    faces: np.ndarray
    """(F, 3) int64."""
    vertex_colors: np.ndarray
    """(V, 3) float32 in [0, 255]: vertex colour times material base colour."""
    uv: np.ndarray
    """(V, 2) float32 (trimesh's convention: origin bottom-left)."""
    face_texture: np.ndarray
    """(F,) int32 index into ``textures``, -1 for an untextured face."""
    textures: list[np.ndarray]
    """uint8 HxWx3 images."""

    @cached_property
    def flat_faces(self) -> tuple[np.ndarray, np.ndarray]:
        """(bool (F,): untextured with one colour at all three corners, that colour uint8 (F, 3))."""
        c = self.vertex_colors[self.faces]
        flat = (self.face_texture < 0) & (np.ptp(c, axis=1).max(axis=1) == 0)
        return flat, np.clip(np.rint(c[:, 0]), 0, 255).astype(np.uint8)

    def color_at(self, face: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Unlit colour at barycentrics (u, v) of ``face`` (embree's convention): uint8 (n, 3)."""
        flat, flat_rgb = self.flat_faces
        is_flat = flat[face]
        if is_flat.all():
            return flat_rgb[face]
        out = flat_rgb[face]
        rest = np.flatnonzero(~is_flat)
        out[rest] = self.shade(face[rest], u[rest], v[rest])
        return out

    def shade(self, face: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Colour interpolated from the vertices (times the texel) at barycentrics (u, v) of ``face``."""
        tri = self.faces[face]
        w = np.stack([1.0 - u - v, u, v], axis=1).astype(np.float32)[:, :, None]
        col = (self.vertex_colors[tri] * w).sum(axis=1)
        tex = self.face_texture[face]
        for t in np.unique(tex[tex >= 0]):
            sel = np.flatnonzero(tex == t)
            uv = (self.uv[tri[sel]] * w[sel]).sum(axis=1)
            img = self.textures[t]
            h, wd = img.shape[:2]
            # Same nearest-texel rule as trimesh.visual.color.uv_to_color, on a pre-converted array
            # (that function converts the PIL image on every call).
            x = np.round((uv[:, 0] * (wd - 1)) % wd).astype(np.int64) % wd
            y = np.round(((1 - uv[:, 1]) * (h - 1)) % h).astype(np.int64) % h
            col[sel] = col[sel] * img[y, x] / 255.0
        return np.clip(np.rint(col), 0, 255).astype(np.uint8)


def _visual_arrays(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(vertex colours float (V,3), uv (V,2), texture image or None) of one trimesh geometry."""
    n = len(mesh.vertices)
    colors = np.full((n, 3), 255.0, dtype=np.float32)
    uv = np.zeros((n, 2), dtype=np.float32)
    image = None
    vis = mesh.visual
    if isinstance(vis, trimesh.visual.ColorVisuals):
        if vis.kind == "vertex":
            colors = np.asarray(vis.vertex_colors[:, :3], dtype=np.float32)
        elif vis.kind == "face":
            colors = np.asarray(vis.face_colors[:, :3], dtype=np.float32)[mesh.vertex_faces[:, 0]]
    elif isinstance(vis, trimesh.visual.TextureVisuals):
        mat = vis.material
        factor = getattr(mat, "baseColorFactor", None)
        if factor is not None:
            f = np.asarray(factor, dtype=np.float32)[:3]
            colors = np.broadcast_to(f * (255.0 if f.max() <= 1.0 else 1.0), (n, 3)).copy()
        vcol = getattr(vis, "vertex_attributes", {}).get("color")
        if vcol is not None and len(vcol) == n:  # glTF: base colour x COLOR_0 (x texture)
            colors = colors * np.asarray(vcol, dtype=np.float32)[:, :3] / 255.0
        tex = getattr(mat, "baseColorTexture", None)
        if tex is None:
            tex = getattr(mat, "image", None)
        if tex is not None and vis.uv is not None:
            image = np.asarray(tex.convert("RGB"), dtype=np.uint8)
            uv = np.asarray(vis.uv, dtype=np.float32)
    return colors, uv, image


def read_glb(path: Path) -> RenderMesh:
    """Load a stage ``.glb`` (every node's transform applied) into the world frame."""
    path = Path(path)
    if not path.is_file():
        raise PipelineError(f"{path}: scene mesh not found")
    try:
        scene = trimesh.load(str(path), force="scene", process=False)
    except Exception as exc:  # trimesh raises many types for a bad file
        raise PipelineError(f"{path}: cannot load glb: {exc}") from exc
    verts, faces, colors, uvs, ftex, textures = [], [], [], [], [], []
    offset = 0
    for node in scene.graph.nodes_geometry:
        transform, geom_name = scene.graph[node]
        mesh = scene.geometry[geom_name]
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            continue
        col, uv, image = _visual_arrays(mesh)
        v = trimesh.transform_points(np.asarray(mesh.vertices, dtype=np.float64), transform)
        verts.append(v)
        faces.append(np.asarray(mesh.faces, dtype=np.int64) + offset)
        colors.append(col)
        uvs.append(uv)
        if image is not None:
            textures.append(image)
        ftex.append(np.full(len(mesh.faces), len(textures) - 1 if image is not None else -1, dtype=np.int32))
        offset += len(v)
    if not verts:
        raise PipelineError(f"{path}: glb has no triangle geometry")
    return RenderMesh(
        vertices=mp3d_to_world(np.concatenate(verts)),
        faces=np.concatenate(faces),
        vertex_colors=np.concatenate(colors),
        uv=np.concatenate(uvs),
        face_texture=np.concatenate(ftex),
        textures=textures,
    )


def _with_unlit_white_material(glb: bytes) -> bytes:
    """The glb with one white ``KHR_materials_unlit`` material on every primitive. habitat-sim 0.3.3
    renders a primitive without a material darker and tinted (not its vertex colours); with a white
    base colour it shows the vertex colours exactly, as the glTF rule (base colour x COLOR_0) says."""
    (json_len,) = struct.unpack_from("<I", glb, 12)
    doc = json.loads(glb[20 : 20 + json_len])
    rest = glb[20 + json_len :]
    pbr = {"baseColorFactor": [1, 1, 1, 1], "metallicFactor": 0, "roughnessFactor": 1}
    doc["materials"] = [{"pbrMetallicRoughness": pbr, "extensions": {"KHR_materials_unlit": {}}}]
    doc["extensionsUsed"] = ["KHR_materials_unlit"]
    for mesh in doc["meshes"]:
        for prim in mesh["primitives"]:
            prim["material"] = 0
    chunk = json.dumps(doc, separators=(",", ":")).encode()
    chunk += b" " * (-len(chunk) % 4)
    header = struct.pack("<4sII", b"glTF", 2, 20 + len(chunk) + len(rest))
    return header + struct.pack("<I4s", len(chunk), b"JSON") + chunk + rest


def write_glb(path: Path, vertices_file: np.ndarray, faces: np.ndarray, vertex_colors: np.ndarray) -> None:
    """A vertex-coloured ``.glb`` in the file frame (no axis change: trimesh writes vertices as given)."""
    colors = np.concatenate([vertex_colors, np.full((len(vertex_colors), 1), 255, np.uint8)], axis=1)
    mesh = trimesh.Trimesh(vertices_file, faces, vertex_colors=colors, process=False)
    glb = trimesh.exchange.gltf.export_glb(trimesh.Scene(mesh), include_normals=False)
    path.write_bytes(_with_unlit_white_material(glb))
