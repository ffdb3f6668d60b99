"""``pipeline bench render``: mesh-backend frames/s per core (exact full frames rasterised, the same
frames ray cast one embree ray per pixel, the sparse sample), the text-level agreement of the exact
frames with ray casting and of the sparse sample with the exact frames, and, where habitat-sim imports,
habitat vs mesh full vs mesh sparse (frames/s and grid agreement).

Frames per core: frames divided by the process CPU time (every thread counted; the best of two
passes, so other load on a shared machine distorts it less). Fidelity: the grid extractor on the sparse
sample image against the same extractor on the full 640x480 frame at the same pose, per grid cell:
semantic and colour agreement, absolute depth error. Poses are taken along the demo's gt trajectories
(every few steps)."""

from __future__ import annotations

import gzip
import importlib.util
import json
import math
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.actions import habitat_to_solnav
from solnav.pipeline.sim.base import CameraConfig, Pose, SimConfig, Simulator, yaw_from_quaternion
from solnav.pipeline.sim.mesh import MeshSimulator

RESOLUTIONS = (6, 4, 2)
CAMS = ("256x256", "640x480")


def _poses(root: Path, max_poses: int) -> list[tuple[Path, Pose]]:
    """Poses along the gt trajectories of the first split file found under ``root/datasets``."""
    files = sorted(p for p in (root / "datasets").rglob("*.json.gz") if not p.name.endswith("_gt.json.gz"))
    if not files:
        raise PipelineError(f"{root}: no episode files under datasets/ (run `pipeline demo --out {root}`)")
    sim = MeshSimulator(SimConfig())
    out: list[tuple[Path, Pose]] = []
    per_traj: list[list[tuple[Path, Pose]]] = []
    for f in files:
        gt_path = f.with_name(f.name.replace(".json.gz", "_gt.json.gz"))
        with gzip.open(f, "rt") as fh:
            episodes = json.load(fh)["episodes"]
        gt = {}
        if gt_path.is_file():
            with gzip.open(gt_path, "rt") as fh:
                gt = json.load(fh)
        seen = set()
        for e in episodes:
            tid = str(e.get("trajectory_id", e["episode_id"]))
            if tid in seen or str(e["episode_id"]) not in gt:
                continue
            seen.add(tid)
            glb = root / "scene_datasets" / e["scene_id"]
            sim.open_scene(glb)
            sim.set_pose(
                Pose(np.asarray(e["start_position"], float), yaw_from_quaternion(e["start_rotation"]))
            )
            poses = []
            for k, a in enumerate(habitat_to_solnav(gt[str(e["episode_id"])]["actions"])):
                if k % 5 == 0:
                    poses.append((glb, sim.get_pose()))
                sim.step(a)
            per_traj.append(poses)
    # Round-robin over trajectories so a small budget still spans every scene.
    k = 0
    while len(out) < max_poses and any(k < len(p) for p in per_traj):
        out.extend(p[k] for p in per_traj if k < len(p))
        k += 1
    return out[:max_poses]


def _time(
    sim: Simulator, poses: list[tuple[Path, Pose]], mode: str | None, repeats: int = 2
) -> tuple[float, float]:
    """(frames per CPU second, frames per wall second), the best of ``repeats`` passes over the poses
    (the best pass is the least disturbed by other load on the machine). CPU time counts every thread
    (habitat's llvmpipe renders on several). ``mode`` None: the simulator's configured ``render``."""
    poses = sorted(poses, key=lambda gp: str(gp[0]))  # scene by scene, as convert replays them
    for glb, _ in poses:
        sim.open_scene(glb)  # load every scene before timing
    if mode is None:
        render = sim.render
    else:
        assert isinstance(sim, MeshSimulator)
        render = {"sparse": sim.render_sparse, "full": sim.render_full, "raycast": sim.render_raycast}[mode]
    best_cpu = best_wall = math.inf
    for _ in range(repeats):
        wall0, cpu0 = time.perf_counter(), time.process_time()
        for glb, pose in poses:
            sim.open_scene(glb)
            sim.set_pose(pose)
            render()
        best_wall = min(best_wall, time.perf_counter() - wall0)
        best_cpu = min(best_cpu, time.process_time() - cpu0)
    return len(poses) / best_cpu, len(poses) / best_wall


def _depth_text(depth: np.ndarray) -> np.ndarray:
    """A grid's depths as the prompt prints them (two decimals)."""
    return np.char.mod("%.2f", np.asarray(depth, dtype=np.float64))


def _fidelity(
    poses: list[tuple[Path, Pose]], cfg: SimConfig, ks: list[int], exact: bool = False
) -> dict[str, Any]:
    """Per ``k`` (rays per refinement cell side) and grid resolution, sparse against full frames at
    ``cfg``'s camera (``exact``: the rasterised full frame against the ray-cast one instead, one row keyed
    ``"exact"``): semantic / colour agreement, depth errors, and text-level agreement (the depth as
    printed, two decimals; ``cell_text``: the whole cell's printed text, all three fields)."""
    from solnav.pipeline.obs.grids import extract_grids

    full_sim = MeshSimulator(cfg)
    keys: list[Any] = ["exact"] if exact else list(ks)
    stats: dict[Any, dict[str, list[float]]] = {k: {} for k in keys}
    for glb, pose in poses:
        full_sim.open_scene(glb)
        full_sim.set_pose(pose)
        o = full_sim.render_raycast() if exact else full_sim.render_full()
        ref = extract_grids(o.rgb, o.depth, o.semantic, o.semantic_table, RESOLUTIONS)
        for k in keys:
            if exact:
                s = full_sim.render_full()
            else:
                sim = MeshSimulator(replace(cfg, sparse_rays=k))
                sim.open_scene(glb)
                sim.set_pose(pose)
                s = sim.render_sparse()
            got = extract_grids(s.rgb, s.depth, s.semantic, s.semantic_table, RESOLUTIONS)
            for n in RESOLUTIONS:
                st = stats[k]
                st.setdefault(f"semantic_{n}", []).extend(
                    (got[n].semantic == ref[n].semantic).ravel().tolist()
                )
                st.setdefault(f"color_{n}", []).extend((got[n].color == ref[n].color).ravel().tolist())
                st.setdefault(f"depth_{n}", []).extend(np.abs(got[n].depth - ref[n].depth).ravel().tolist())
                same_text = _depth_text(got[n].depth) == _depth_text(ref[n].depth)
                st.setdefault(f"depth_text_{n}", []).extend(same_text.ravel().tolist())
                cell = same_text & (got[n].semantic == ref[n].semantic) & (got[n].color == ref[n].color)
                st.setdefault(f"cell_text_{n}", []).extend(cell.ravel().tolist())
    out: dict[str, Any] = {}
    for k in keys:
        st = stats[k]
        rays = cfg.camera.width * cfg.camera.height if exact else (cfg.sparse_refinement * k) ** 2
        row: dict[str, Any] = {"rays_per_frame": rays}
        for n in RESOLUTIONS:
            row[f"semantic_agreement_{n}"] = float(np.mean(st[f"semantic_{n}"]))
            row[f"color_agreement_{n}"] = float(np.mean(st[f"color_{n}"]))
            row[f"median_depth_error_m_{n}"] = float(np.median(st[f"depth_{n}"]))
            row[f"mean_depth_error_m_{n}"] = float(np.mean(st[f"depth_{n}"]))
            row[f"max_depth_error_m_{n}"] = float(np.max(st[f"depth_{n}"]))
            row[f"depth_text_agreement_{n}"] = float(np.mean(st[f"depth_text_{n}"]))
            row[f"cell_text_agreement_{n}"] = float(np.mean(st[f"cell_text_{n}"]))
        sem = np.concatenate([st[f"semantic_{n}"] for n in RESOLUTIONS])
        col = np.concatenate([st[f"color_{n}"] for n in RESOLUTIONS])
        dep = np.concatenate([st[f"depth_{n}"] for n in RESOLUTIONS])
        text = np.concatenate([st[f"depth_text_{n}"] for n in RESOLUTIONS])
        cells = np.concatenate([st[f"cell_text_{n}"] for n in RESOLUTIONS])
        row.update(
            semantic_agreement=float(sem.mean()),
            color_agreement=float(col.mean()),
            median_depth_error_m=float(np.median(dep)),
            depth_text_agreement=float(text.mean()),
            cell_text_agreement=float(cells.mean()),
        )
        out[str(k)] = row
    return out


def _habitat_compare(poses: list[tuple[Path, Pose]], cams: dict[str, CameraConfig]) -> dict[str, Any]:
    """habitat (full frames; software rendering on a CPU machine), mesh full and mesh sparse on the same
    poses: frames/s, and each mesh mode's grid agreement with habitat's full frame."""
    from solnav.bench.conformance import grid_agreement
    from solnav.pipeline.sim.habitat import HabitatSimulator

    out: dict[str, Any] = {}
    for name, cam in cams.items():
        cfg = SimConfig(camera=cam, render="full")
        hab = HabitatSimulator(replace(cfg, backend="habitat"))
        sims: dict[str, Simulator] = {
            "habitat": hab,
            "mesh_full": MeshSimulator(cfg),
            "mesh_sparse": MeshSimulator(replace(cfg, render="sparse")),
        }
        fps = {k: _time(s, poses, None) for k, s in sims.items()}
        agree = {k: grid_agreement(hab, sims[k], poses) for k in ("mesh_full", "mesh_sparse")}
        out[name] = {
            "fps_per_core": _rounded({k: v[0] for k, v in fps.items()}, 1),
            "fps_wall": _rounded({k: v[1] for k, v in fps.items()}, 1),
            **{f"agreement_{k}_vs_habitat": _rounded(v, 5) for k, v in agree.items()},
        }
        hab.close()
    return out


def _text_table(rows: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Per camera resolution and grid: the share of cells whose printed text agrees between two renders
    (the sparse sample and the exact frame, or the exact frame and ray casting), per field and whole cell."""
    return {
        cam: {
            f"{n}x{n}": {
                "depth": round(r[f"depth_text_agreement_{n}"], 4),
                "semantic": round(r[f"semantic_agreement_{n}"], 4),
                "color": round(r[f"color_agreement_{n}"], 4),
                "cell": round(r[f"cell_text_agreement_{n}"], 4),
                "mean_depth_error_m": round(r[f"mean_depth_error_m_{n}"], 4),
                "max_depth_error_m": round(r[f"max_depth_error_m_{n}"], 4),
            }
            for n in RESOLUTIONS
        }
        for cam, r in rows.items()
    }


def _rounded(d: dict[str, Any], digits: int) -> dict[str, Any]:
    return {k: round(v, digits) if isinstance(v, float) else v for k, v in d.items()}


def bench_render(
    scenes_root: Path | None = None,
    max_poses: int = 60,
    ks: tuple[int, ...] = (4, 8, 10, 12),
    habitat_poses: int = 30,
) -> dict[str, Any]:
    """Frames/s per core (exact full frames rasterised and ray cast at 256x256 HFOV 90 and 640x480 HFOV 79,
    sparse at 640x480), the exact frames' text agreement with ray casting, the sparse fidelity against
    the exact frames; with habitat-sim, habitat vs mesh full vs mesh sparse on ``habitat_poses`` poses."""
    tmp = None
    if scenes_root is None:
        from solnav.pipeline.demo.generate import generate

        tmp = tempfile.TemporaryDirectory(prefix="solnav-bench-")
        scenes_root = Path(tmp.name)
        generate(scenes_root, scenes=3, episodes_per_scene=4, seed=0, fmt="r2r", progress=False)
    try:
        poses = _poses(Path(scenes_root), max_poses)
        cam640 = CameraConfig(640, 480, 79.0, 1.25, 0.0, 10.0)
        base = SimConfig(camera=cam640)
        r2r = SimConfig(camera=CameraConfig(256, 256, 90.0, 1.25, 0.0, 10.0))  # the r2r_ce preset's camera
        modes = {
            "full_256x256": (r2r, "full"),
            "raycast_256x256": (r2r, "raycast"),
            "full_640x480": (base, "full"),
            "raycast_640x480": (base, "raycast"),
            **{f"sparse_k{k}": (replace(base, sparse_rays=k), "sparse") for k in ks},
        }
        per_core, wall = {}, {}
        for name, (cfg, mode) in modes.items():
            per_core[name], wall[name] = _time(MeshSimulator(cfg), poses, mode)
        full = per_core["full_640x480"]
        speedup = {f"sparse_k{k}": per_core[f"sparse_k{k}"] / full for k in ks}
        raster_speedup = {c: per_core[f"full_{c}"] / per_core[f"raycast_{c}"] for c in CAMS}
        fidelity = _fidelity(poses, base, list(ks))
        text = {
            "640x480": fidelity.get(str(base.sparse_rays))
            or _fidelity(poses, base, [base.sparse_rays])[str(base.sparse_rays)],
            "256x256": _fidelity(poses, r2r, [r2r.sparse_rays])[str(r2r.sparse_rays)],
        }
        exact = {"640x480": _fidelity(poses, base, [], exact=True)["exact"]}
        exact["256x256"] = _fidelity(poses, r2r, [], exact=True)["exact"]
        default_k = base.sparse_rays
        d = fidelity.get(str(default_k), {})
        target = {
            "sparse_rays": default_k,
            "speedup": speedup.get(f"sparse_k{default_k}", math.nan),
            "semantic_agreement": d.get("semantic_agreement", math.nan),
            "color_agreement": d.get("color_agreement", math.nan),
            "median_depth_error_m": d.get("median_depth_error_m", math.nan),
            "cell_text_agreement": d.get("cell_text_agreement", math.nan),
        }
        target["met"] = bool(target["cell_text_agreement"] >= 0.99)
        habitat: dict[str, Any] = {"skipped": "habitat-sim not importable"}
        if importlib.util.find_spec("habitat_sim") is not None:
            cams = {"224x224": CameraConfig(224, 224, 90.0, 1.25, 0.0, 10.0), "640x480": cam640}
            habitat = _habitat_compare(poses[:habitat_poses], cams)
        return {
            "scenes_root": str(scenes_root) if tmp is None else "(generated demo: 3 scenes, seed 0)",
            "poses": len(poses),
            "refinement": base.sparse_refinement,
            "fps_per_core": _rounded(per_core, 1),
            "fps_wall": _rounded(wall, 1),
            "speedup_vs_full_640x480": _rounded(speedup, 1),
            "full_speedup_vs_raycast": _rounded(raster_speedup, 2),
            "text_agreement_exact_vs_raycast": _text_table(exact),
            **{f"fidelity_k{k}": _rounded(fidelity[str(k)], 5) for k in ks},
            "target_sparse_default": _rounded(target, 5),
            "text_agreement_sparse_default": _text_table(text),
            "habitat_vs_mesh": habitat,
        }
    finally:
        if tmp is not None:
            tmp.cleanup()
