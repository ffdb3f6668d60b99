"""``pipeline bench conformance``: the ``habitat`` backend against the ``mesh`` backend on the demo.

The two backends read the same MP3D-format files, so on the demo houses they should agree wherever both
are right; where they do not, ``docs/simulators.md`` says which side is wrong. Measured here:

* grids: the same poses (along the gt trajectories) rendered as full frames by both backends, the grid
  extractor on each; per camera and resolution, the fraction of cells whose semantic and colour names
  agree and whose depth means agree within 2 cm;
* replay: habitat steps the gt actions (its navmesh collision and sliding); the largest distance of the
  resulting locations from the gt ``locations`` (made by the mesh backend) and at the end;
* geodesics: start -> goal and start -> every reference waypoint, habitat's pathfinder against the mesh
  backend's visibility graph, agreeing within 5% or 0.2 m;
* the greedy follower: habitat's ``GreedyGeodesicFollower`` re-deriving the reference paths;
* convert with ``backend = "habitat"`` read back by train's sample reader, its frames' grids against a
  mesh-backend conversion of the same episodes;
* eval's oracle policy (gt replay) scored in habitat.
"""

from __future__ import annotations

import json
import math
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from solnav.pipeline.corpus import MANIFEST
from solnav.pipeline.episodes import Episode, read_split
from solnav.pipeline.sim import make_simulator
from solnav.pipeline.sim.base import CameraConfig, Pose, SimConfig, Simulator, resolve_sim
from solnav.pipeline.sim.follow import follow_waypoints

RESOLUTIONS = (6, 4, 2)
DEPTH_TOLERANCE = 0.02
GEO_REL, GEO_ABS = 0.05, 0.2
LIFT_TOLERANCE = 0.02
CAMERAS = {
    "224x224": CameraConfig(224, 224, 90.0, 1.25, 0.0, 10.0),
    "640x480": CameraConfig(640, 480, 79.0, 1.25, 0.0, 10.0),
}
TARGETS = {"semantic": 0.99, "color": 0.99, "depth": 0.99, "drift_m": 0.1, "geodesic": 1.0, "oracle_sr": 0.95}
SPLITS = ("train", "val_seen", "val_unseen")


def demo_episodes(root: Path, splits: tuple[str, ...] = SPLITS) -> list[Episode]:
    """One episode per trajectory of the demo's R2R-format splits (through the project's reader)."""
    out, seen = [], set()
    for split in splits:
        eps = read_split("r2r", root / "datasets" / "R2R_VLNCE_synthetic", split, root / "scene_datasets")
        for e in eps.episodes:
            if e.trajectory_id not in seen:
                seen.add(e.trajectory_id)
                out.append(e)
    return out


def _start(e: Episode) -> Pose:
    return Pose(np.asarray(e.start_position, dtype=np.float64), e.start_yaw)


def _poses(sim: Simulator, episodes: list[Episode], every: int, max_poses: int) -> list[tuple[Path, Pose]]:
    """Poses every ``every`` gt steps, stepped by ``sim``, round-robin over the trajectories."""
    per: list[list[tuple[Path, Pose]]] = []
    for e in episodes:
        sim.open_scene(e.scene_path)
        sim.set_pose(_start(e))
        poses = []
        for k, a in enumerate(e.gt_actions or ()):
            if k % every == 0:
                poses.append((e.scene_path, sim.get_pose()))
            sim.step(a)
        per.append(poses)
    out: list[tuple[Path, Pose]] = []
    for k in range(max((len(p) for p in per), default=0)):
        out.extend(p[k] for p in per if k < len(p))
    return out[:max_poses]


def grid_agreement(hab: Simulator, mesh: Simulator, poses: list[tuple[Path, Pose]]) -> dict[str, float]:
    """Per resolution: cell agreement of semantic / colour names and depth means within 2 cm; for two
    full frames also the pixel agreement of semantics and of depth within 2 cm."""
    from solnav.pipeline.obs.grids import extract_grids

    st: dict[str, list[np.ndarray]] = {}
    for glb, pose in poses:
        frames = []
        for sim in (hab, mesh):
            sim.open_scene(glb)
            sim.set_pose(pose)
            frames.append(sim.render())
        a, b = frames
        if a.semantic.shape == b.semantic.shape:  # not for a sparse sample against a full frame
            st.setdefault("pixel_semantic", []).append((a.semantic == b.semantic).ravel())
            st.setdefault("pixel_depth_2cm", []).append(
                (np.abs(a.depth - b.depth) <= DEPTH_TOLERANCE).ravel()
            )
        ga, gb = (extract_grids(o.rgb, o.depth, o.semantic, o.semantic_table, RESOLUTIONS) for o in frames)
        for n in RESOLUTIONS:
            st.setdefault(f"semantic_{n}", []).append((ga[n].semantic == gb[n].semantic).ravel())
            st.setdefault(f"color_{n}", []).append((ga[n].color == gb[n].color).ravel())
            st.setdefault(f"depth_{n}", []).append(
                (np.abs(ga[n].depth - gb[n].depth) <= DEPTH_TOLERANCE).ravel()
            )
    return {k: float(np.concatenate(v).mean()) for k, v in st.items()}


def _dedup(start: np.ndarray, positions: list[np.ndarray], tol: float) -> np.ndarray:
    """gt-style ``locations`` where a move of at most ``tol`` is no move."""
    out = [np.asarray(start, dtype=np.float64)]
    for p in positions:
        if np.linalg.norm(p - out[-1]) > tol:
            out.append(np.asarray(p, dtype=np.float64))
    return np.asarray(out)


def replay_drift(sim: Simulator, episodes: list[Episode]) -> dict[str, Any]:
    """gt actions stepped in ``sim`` against the gt ``locations``: the largest deviation (locations
    compared in order; a count mismatch compares the common prefix and is counted) and at the end.
    Moves under :data:`LIFT_TOLERANCE` are not new locations: habitat lifts a start pose onto its navmesh
    (1 cm above the demo's floor) at the first action, a turn included."""
    worst, finals, mismatched = 0.0, [], 0
    for e in episodes:
        sim.open_scene(e.scene_path)
        start = _start(e)
        sim.set_pose(start)
        positions = []
        for a in e.gt_actions or ():
            sim.step(a)
            positions.append(sim.get_pose().position)
        locs = _dedup(start.position, positions, LIFT_TOLERANCE)
        gt = np.asarray(e.gt_locations or (), dtype=np.float64)
        n = min(len(locs), len(gt))
        mismatched += int(len(locs) != len(gt))
        worst = max(worst, float(np.linalg.norm(locs[:n] - gt[:n], axis=1).max()))
        finals.append(float(np.linalg.norm(locs[-1] - gt[-1])))
    return {
        "trajectories": len(episodes),
        "max_location_drift_m": worst,
        "max_final_drift_m": max(finals, default=math.nan),
        "location_count_mismatches": mismatched,
    }


def geodesic_agreement(hab: Simulator, mesh: Simulator, episodes: list[Episode]) -> dict[str, Any]:
    """Start -> goal and start -> each reference waypoint in both backends."""
    rel, diffs, ok = [], [], []
    for e in episodes:
        for sim in (hab, mesh):
            sim.open_scene(e.scene_path)
        a = np.asarray(e.start_position, dtype=np.float64)
        for b in (*e.reference_path[1:], *e.goals):
            b = np.asarray(b, dtype=np.float64)
            gh, gm = hab.geodesic_distance(a, b), mesh.geodesic_distance(a, b)
            d = abs(gh - gm)
            diffs.append(d)
            rel.append(d / max(gm, 1e-9))
            ok.append(d <= max(GEO_REL * gm, GEO_ABS))
    return {
        "pairs": len(ok),
        "agreement": float(np.mean(ok)) if ok else math.nan,
        "max_abs_diff_m": max(diffs, default=math.nan),
        "median_abs_diff_m": float(np.median(diffs)) if diffs else math.nan,
        "max_rel_diff": max(rel, default=math.nan),
    }


def follower_check(sim: Simulator, episodes: list[Episode], goal_radius: float) -> dict[str, Any]:
    """The backend's greedy follower re-deriving each reference path: reached, final distance, steps."""
    finals, reached, steps = [], 0, []
    for e in episodes:
        sim.open_scene(e.scene_path)
        actions, positions, done = follow_waypoints(sim, _start(e), e.reference_path[1:], goal_radius)
        final = float(np.linalg.norm(positions[-1] - np.asarray(e.reference_path[-1])))
        finals.append(final)
        reached += int(done and final <= 0.5)
        steps.append(len(actions) / max(len(e.gt_actions or ()), 1))
    return {
        "reached": reached / max(len(episodes), 1),
        "max_final_distance_m": max(finals, default=math.nan),
        "median_steps_vs_gt": float(np.median(steps)) if steps else math.nan,
    }


def _obstacles(glb: Path, floor_y: float, climb: float, height: float) -> np.ndarray:
    """(T, 3, 2) x-z projections of the scene triangles that reach into the agent's body slab."""
    from solnav.pipeline.sim.scene_io import read_glb

    m = read_glb(glb)
    tri = m.vertices[m.faces]
    y = tri[:, :, 1] - floor_y
    keep = (y.max(axis=1) > climb + 1e-6) & (y.min(axis=1) < height)
    return tri[keep][:, :, [0, 2]]


def _clearance(tris: np.ndarray, pts: np.ndarray) -> float:
    """Smallest x-z distance from any of ``pts`` (P, 2) to the projected triangles (0 inside one)."""
    p = pts[:, None, :]
    best = np.full((len(pts), len(tris)), np.inf)
    for i in range(3):
        a, b = tris[None, :, i], tris[None, :, (i + 1) % 3]
        ab = b - a
        t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(p - (a + t[..., None] * ab), axis=-1))
    cross = []
    for i in range(3):
        e, q = tris[None, :, (i + 1) % 3] - tris[None, :, i], p - tris[None, :, i]
        cross.append(e[..., 0] * q[..., 1] - e[..., 1] * q[..., 0])
    inside = np.all(np.stack(cross) > 1e-9, axis=0) | np.all(np.stack(cross) < -1e-9, axis=0)
    return float(np.where(inside, 0.0, best).min())


def contact_check(
    sims: dict[str, Simulator], episodes: list[Episode], steps: int = 100, seed: int = 0
) -> dict[str, Any]:
    """Seeded random walks from each start (70% forward), the same actions in every backend, each move
    judged against the scene geometry: ``penetrations`` end a move closer than the radius - 1 cm to an
    obstacle, ``spurious_collisions`` report a collision although the whole step had radius + 1 cm of
    clearance. ``first_divergence`` is the median step at which the backends part by more than 5 cm."""
    from solnav.pipeline.obs.actions import Action

    cfg = next(iter(sims.values())).config
    r, fwd = cfg.agent.radius, cfg.actions.forward_m
    stats = {k: {"forward_steps": 0, "collisions": 0, "spurious_collisions": 0, "penetrations": 0,
                 "min_clearance_m": math.inf} for k in sims}  # fmt: skip
    rng = np.random.default_rng(seed)
    diverged = []
    for e in episodes:
        tris = _obstacles(e.scene_path, float(e.start_position[1]), 0.2, cfg.agent.height)
        for sim in sims.values():
            sim.open_scene(e.scene_path)
            sim.set_pose(_start(e))
        acts = rng.choice(
            [Action.MOVE_FORWARD, Action.TURN_LEFT, Action.TURN_RIGHT], steps, p=[0.7, 0.15, 0.15]
        )
        first = steps
        for k, a in enumerate(acts):
            ends = []
            for name, sim in sims.items():
                p0 = sim.get_pose()
                collided = sim.step(Action(int(a)))
                p1 = sim.get_pose().position
                ends.append(p1[[0, 2]])
                if a != Action.MOVE_FORWARD:
                    continue
                st = stats[name]
                xz0 = p0.position[[0, 2]]
                full = xz0 + fwd * np.array([-math.sin(p0.yaw), -math.cos(p0.yaw)])
                moved = _clearance(tris, xz0 + np.linspace(0, 1, 11)[:, None] * (p1[[0, 2]] - xz0))
                st["forward_steps"] += 1
                st["collisions"] += int(collided)
                st["min_clearance_m"] = min(st["min_clearance_m"], moved)
                st["penetrations"] += int(moved < r - 0.01)
                if collided:
                    clear = _clearance(tris, xz0 + np.linspace(0, 1, 11)[:, None] * (full - xz0))
                    st["spurious_collisions"] += int(clear >= r + 0.01)
            if first == steps and np.linalg.norm(ends[0] - ends[-1]) > 0.05:
                first = k
        diverged.append(first)
    return {
        "radius_m": r,
        "walks": len(episodes),
        "steps": steps,
        "first_divergence_median": float(np.median(diverged)),
        **stats,
    }


def _frames(out: Path) -> dict[tuple[str, int], dict[str, Any]]:
    import pyarrow.parquet as pq

    rows: dict[tuple[str, int], dict[str, Any]] = {}
    for f in sorted((out / "frames").glob("*.parquet")):
        for r in pq.read_table(f).to_pylist():
            rows[(r["frames_key"], r["step"])] = r
    return rows


def convert_check(root: Path, work: Path, splits: list[str], limit: int) -> dict[str, Any]:
    """Convert with each backend (sparse mode, the demo manifest's settings), read both with train's
    readers, and compare the habitat corpus's frame grids with the mesh corpus's cell by cell."""
    from solnav.pipeline.corpus import Corpus
    from solnav.stages.convert import ConvertConfig, run
    from solnav.train.data import labels_of, load_samples

    outs, result = {}, {}
    for backend in ("mesh", "habitat"):
        cfg = ConvertConfig(
            episodes=root / "datasets" / "R2R_VLNCE_synthetic", scenes=root / "scene_datasets",
            out=work / f"convert-{backend}", splits=splits, limit=limit, hash_scenes=False,
            sim=SimConfig(backend=backend, preset="r2r_ce", render="sparse"),  # type: ignore[arg-type]
        )  # fmt: skip
        run(cfg, progress=False)
        manifest = json.loads((cfg.out / MANIFEST).read_text())
        outs[backend] = cfg.out
        corpus = Corpus.open(cfg.out)
        labels = np.concatenate([labels_of(load_samples([corpus], s)) for s in splits])
        corpus.frames(list(RESOLUTIONS), splits)
        result[backend] = {
            "spec_backend": corpus.spec.backend if corpus.spec is not None else None,
            "samples": int(len(labels)),
            "converted": manifest["counts"]["converted"],
            "skipped": manifest["counts"]["skipped"],
            "frames": manifest["counts"]["frames"],
            "final_drift_m_max": manifest["drift"]["final_m_max"],
        }
    fm, fh = _frames(outs["mesh"]), _frames(outs["habitat"])
    keys = sorted(set(fm) & set(fh))
    result["frames_compared"] = len(keys)
    result["same_frame_keys"] = len(keys) == len(fm) == len(fh)
    for n in RESOLUTIONS:
        for name in ("semantic", "color", "depth"):
            a = np.concatenate([np.asarray(fm[k][f"{name}_{n}"]) for k in keys])
            b = np.concatenate([np.asarray(fh[k][f"{name}_{n}"]) for k in keys])
            same = np.abs(a - b) <= DEPTH_TOLERANCE if name == "depth" else a == b
            result[f"frames_{name}_{n}"] = float(np.mean(same))
    return result


def oracle_eval(root: Path, work: Path, split: str, limit: int) -> dict[str, Any]:
    """eval's oracle policy (gt replay, stop at the end) scored in habitat."""
    from solnav.eval.run import EvalConfig, run

    cfg = EvalConfig(
        episodes=root / "datasets" / "R2R_VLNCE_synthetic", scenes=root / "scene_datasets", split=split,
        out=work / "eval-habitat", policies=["oracle"], limit=limit, maps=0,
        sim=SimConfig(backend="habitat", preset="r2r_ce", render="sparse"),  # type: ignore[arg-type]
    )  # fmt: skip
    metrics = run(cfg, progress=False)["policies"]["oracle"]["metrics"] or {}
    return {k: metrics.get(k) for k in ("episodes", "success", "spl", "ne", "ndtw")}


def bench_conformance(
    root: Path | None = None,
    max_poses: int = 30,
    convert: bool = True,
    oracle: bool = True,
    contact_presets: tuple[str, ...] = ("r2r_ce", "rxr_ce"),
) -> dict[str, Any]:
    """Every check above on the demo at ``root`` (default: a generated 2-scene demo, seed 0); random-walk
    contact for ``contact_presets`` (r2r_ce always)."""
    from solnav.pipeline.sim.habitat import import_habitat_sim

    import_habitat_sim()
    with tempfile.TemporaryDirectory(prefix="solnav-conformance-") as tmp:
        work = Path(tmp)
        if root is None:
            from solnav.pipeline.demo.generate import generate

            root = work / "demo"
            generate(root, scenes=2, episodes_per_scene=4, seed=0, fmt="r2r", progress=False)
        episodes = demo_episodes(Path(root))
        out: dict[str, Any] = {"trajectories": len(episodes), "grids": {}}
        for name, cam in CAMERAS.items():
            base = SimConfig(render="full", camera=cam)
            hab, mesh = make_simulator(replace(base, backend="habitat")), make_simulator(base)
            poses = _poses(mesh, episodes, 5, max_poses)
            out["grids"][name] = {"poses": len(poses), **grid_agreement(hab, mesh, poses)}
            hab.close()
        cfg = resolve_sim(SimConfig(preset="r2r_ce", render="full"))
        hab, mesh = make_simulator(replace(cfg, backend="habitat")), make_simulator(cfg)
        out["replay_habitat"] = replay_drift(hab, episodes)
        out["geodesic"] = geodesic_agreement(hab, mesh, episodes)
        out["contact"] = {"r2r_ce": contact_check({"habitat": hab, "mesh": mesh}, episodes)}
        radius = cfg.actions.forward_m / 2
        out["follower"] = {
            "habitat": follower_check(hab, episodes, radius),
            "mesh": follower_check(mesh, episodes, radius),
        }
        hab.close()
        for preset in contact_presets:
            if preset not in out["contact"]:
                c = resolve_sim(SimConfig(preset=preset, render="full"))
                sims = {"habitat": make_simulator(replace(c, backend="habitat")), "mesh": make_simulator(c)}
                out["contact"][preset] = contact_check(sims, episodes)
                sims["habitat"].close()
        if convert:
            out["convert"] = convert_check(Path(root), work, ["val_unseen"], limit=0)
        if oracle:
            out["oracle_eval_habitat"] = oracle_eval(Path(root), work, "val_unseen", limit=0)
    out["targets"] = _targets(out)
    return out


def _targets(r: dict[str, Any]) -> dict[str, bool]:
    """The issue's targets, each met or not."""
    grids = r["grids"].values()
    met = {
        f"{f}_cells>={TARGETS[f]}": all(g[f"{f}_{n}"] >= TARGETS[f] for g in grids for n in RESOLUTIONS)
        for f in ("semantic", "color", "depth")
    }
    met["replay_drift<=0.1m"] = r["replay_habitat"]["max_location_drift_m"] <= TARGETS["drift_m"]
    met["geodesic_within_5%_or_0.2m"] = r["geodesic"]["agreement"] >= TARGETS["geodesic"]
    if "oracle_eval_habitat" in r:
        met["oracle_sr>=0.95"] = (r["oracle_eval_habitat"]["success"] or 0.0) >= TARGETS["oracle_sr"]
    return met
