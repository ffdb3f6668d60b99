"""``pipeline demo``: synthetic MP3D-format houses and R2R-CE / RxR-CE format episodes.

Layout (``docs/contracts.md``)::

    {out}/scene_datasets/synthetic/mp3d.scene_dataset_config.json       (habitat-sim's MP3D stage frame)
    {out}/scene_datasets/synthetic/{scene}/{scene}.glb | _semantic.ply | .house | .navmap.npz
    {out}/datasets/R2R_VLNCE_synthetic/{split}/{split}.json.gz | {split}_gt.json.gz          (fmt="r2r")
    {out}/datasets/RxR_VLNCE_synthetic/{split}/{split}_{role}.json.gz | ..._{role}_gt.json.gz  (fmt="rxr")

Scenes are stored z-up like MP3D, so reading them goes through the real loader's axis transform. Each
trajectory is a shortest path (visibility graph on the navigability map, eroded for the widest preset agent)
from a room to a room one or two doorways away, 5-15 m long; its gt actions come from the greedy follower of
the format's action space (R2R: 15 deg, RxR: 30 deg) stepping the mesh backend, so replaying them reproduces
``locations`` exactly. In a two-storey house (``generate(two_storey=...)``) every path goes between the floors
over the stairs: planned on the walkable surface (3D points; positions carry each floor's y and the treads'
heights) and measured with cross-floor geodesics. ``episodes_per_scene`` counts trajectories; each gets up to
three templated instructions (R2R) or one guide and one follower instruction (RxR). Everything is seeded:
the same arguments give byte-identical files.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from solnav.pipeline.demo.episode_files import R2R_DIR, RXR_DIR, SPLITS, r2r_files, rxr_files
from solnav.pipeline.demo.houses import House, build_house
from solnav.pipeline.demo.instructions import described, hindi_text, texts
from solnav.pipeline.demo.mp3d_scale import mp3d_scale_house
from solnav.pipeline.demo.scene_files import write_scene
from solnav.pipeline.demo.trajectories import (
    NAV_AGENT_HEIGHT,
    replay_deviation,
    scene_trajectories,
    sim_config,
)
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.semantics import MPCAT40_INDEX
from solnav.pipeline.sim.mesh import MeshSimulator, nav_file
from solnav.pipeline.sim.scene_io import write_dataset_config


class _Writer:
    """Scenes and episodes as :func:`generate` writes them: one house at a time, episode and trajectory
    ids counted in the order houses are added, so extra validation houses and paths added after the
    default ones leave the default episodes (and so the training data) as they were."""

    def __init__(self, out: Path, seed: int, fmt: str) -> None:
        self.out, self.seed, self.fmt = out, seed, fmt
        self.scene_root = out / "scene_datasets" / "synthetic"
        self.scene_root.mkdir(parents=True, exist_ok=True)
        write_dataset_config(self.scene_root)
        self.split_eps: dict[str, list[dict[str, Any]]] = {s: [] for s in SPLITS}
        self.scene_info: list[dict[str, Any]] = []
        self.categories: set[str] = set()
        self.episode_id = 1 if fmt == "r2r" else 0
        self.trajectory_id = 1
        self.max_dev, self.max_final = 0.0, 0.0
        self.replay_sim = MeshSimulator(sim_config(fmt))

    def name(self, i: int) -> str:
        return f"synth{self.seed % 1000:03d}_{i:02d}"

    def house(self, i: int, kind: str) -> tuple[House, Path, np.random.Generator, dict[str, Any]]:
        """Build and write house ``i`` (``plain``, ``two_storey`` or ``mp3d``-scale, its navigability map
        included): the house, its glb, the random generator that goes on to plan its paths, and its
        file statistics."""
        name = self.name(i)
        rng = np.random.default_rng([self.seed, i])
        if kind == "mp3d":
            house: House = mp3d_scale_house(name, rng)
        else:
            house = build_house(name, rng, two_storey=kind == "two_storey")
        scene_dir = self.scene_root / name
        stats = write_scene(house, scene_dir)
        self.categories.update(stats["categories"])
        glb = scene_dir / f"{name}.glb"
        nf = nav_file(glb)
        nf.unlink(missing_ok=True)
        nav_sim = MeshSimulator(sim_config("r2r"))
        nav_sim.open_scene(glb)
        nav_sim.navmap(0.0, NAV_AGENT_HEIGHT).save(nf)
        return house, glb, rng, {k: v for k, v in stats.items() if k != "categories"}

    def paths(self, house: House, glb: Path, n: int, rng: np.random.Generator, split_of: Any) -> int:
        """Plan ``n`` trajectories in a house and add their episodes; ``split_of(k, count)`` names the
        split of the k-th. Returns how many were planned."""
        trajs = scene_trajectories(house, glb, self.fmt, n, rng)
        self.replay_sim.open_scene(glb)
        for k, t in enumerate(trajs):
            dev, final = replay_deviation(self.replay_sim, t)
            self.max_dev, self.max_final = max(self.max_dev, dev), max(self.max_final, final)
            self._episodes(house, t, glb, rng, split_of(k, len(trajs)))
            self.trajectory_id += 1
        return len(trajs)

    def _episodes(
        self, house: House, t: dict[str, Any], glb: Path, rng: np.random.Generator, split: str
    ) -> None:
        scene_id = f"synthetic/{glb.stem}/{glb.name}"
        if self.fmt == "r2r":
            n_instr = 3 if rng.random() < 0.8 else 2
            for text in texts(house, t, rng, n_instr):
                self._add(split, {"text": text, "traj": t, "scene_id": scene_id})
            return
        langs = ["en-US", "en-IN", "hi-IN"]
        for role in ("guide", "follower"):
            lang = langs[int(rng.integers(len(langs)))]
            hindi = lang == "hi-IN"
            text = hindi_text(described(house, t), t["path"]) if hindi else texts(house, t, rng, 1)[0]
            extra = {"instruction_id": self.episode_id, "role": role, "language": lang}
            extra.update(annotator_id=int(rng.integers(100)), edit_distance=round(float(rng.random()), 3))
            self._add(split, {"text": text, "traj": t, "scene_id": scene_id, **extra})

    def _add(self, split: str, episode: dict[str, Any]) -> None:
        ids = {"episode_id": self.episode_id, "trajectory_id": self.trajectory_id}
        self.split_eps[split].append({**ids, **episode})
        self.episode_id += 1

    def summary(self, t0: float) -> dict[str, Any]:
        """Write the episode files; the JSON-able summary of everything written."""
        ds_root = self.out / "datasets" / (R2R_DIR if self.fmt == "r2r" else RXR_DIR)
        (r2r_files if self.fmt == "r2r" else rxr_files)(ds_root, self.split_eps)
        eps = self.split_eps
        return {
            "out": str(self.out),
            "format": self.fmt,
            "seed": self.seed,
            "scenes": self.scene_info,
            "episodes": {s: len(v) for s, v in eps.items()},
            "trajectories": {s: len({e["trajectory_id"] for e in v}) for s, v in eps.items()},
            "gt_steps": {
                s: int(sum(len(t["actions"]) for t in {id(e["traj"]): e["traj"] for e in v}.values()))
                for s, v in eps.items()
            },
            "categories": sorted(self.categories, key=lambda c: MPCAT40_INDEX[c]),
            "replay_max_location_deviation_m": self.max_dev,
            "replay_max_final_distance_m": self.max_final,
            "episodes_dir": str(ds_root),
            "scenes_dir": str(self.out / "scene_datasets"),
            "seconds": round(time.perf_counter() - t0, 2),
        }


def _seen_split(k: int, count: int) -> str:
    """Every 4th path of a seen scene is val_seen (the last one when a scene has 2-3 paths)."""
    held = k % 4 == 3 or (2 <= count < 4 and k == count - 1)
    return "val_seen" if held else "train"


def _unseen_split(k: int, count: int) -> str:
    return "val_unseen"


def _val_seen_split(k: int, count: int) -> str:
    return "val_seen"


def generate(
    out: Path,
    scenes: int,
    episodes_per_scene: int,
    seed: int,
    fmt: str,
    progress: bool = True,
    two_storey: int = 0,
    unseen_scenes: int = 0,
    val_seen_paths: int = 0,
    mp3d_scale: int = 0,
) -> dict[str, Any]:
    """Write the demo scenes and episodes under ``out``; returns a JSON-able summary. The last
    ``mp3d_scale`` scenes are Matterport-scale houses (:mod:`pipeline.demo.mp3d_scale`: 2-3 floors,
    18-27 rooms, 0.6-1M triangles; each path on one floor); the ``two_storey`` scenes before them are
    two-storey houses whose paths all take the stairs (the others, and so the default output, are as
    without either).

    Larger validation splits without more training data: ``unseen_scenes`` more houses whose
    ``episodes_per_scene`` paths are all val_unseen, and ``val_seen_paths`` more paths in every seen house,
    all val_seen. They are drawn from their own seeds after the default houses, so the training episodes
    and the default validation episodes keep their scenes, paths, texts and ids."""
    if fmt not in ("r2r", "rxr"):
        raise PipelineError(f"--format: expected 'r2r' or 'rxr', got {fmt!r}")
    if scenes < 1 or episodes_per_scene < 1:
        raise PipelineError(
            f"--scenes / --episodes-per-scene must be >= 1, got {scenes}, {episodes_per_scene}"
        )
    if not 0 <= two_storey <= scenes:
        raise PipelineError(f"--two-storey: expected 0..{scenes} (at most --scenes), got {two_storey}")
    if not 0 <= mp3d_scale <= scenes - two_storey:
        raise PipelineError(
            f"--mp3d-scale: expected 0..{scenes - two_storey} (--scenes minus --two-storey), got {mp3d_scale}"
        )
    if unseen_scenes < 0 or val_seen_paths < 0:
        raise PipelineError(
            f"--unseen-scenes / --val-seen-paths: expected >= 0, got {unseen_scenes}, {val_seen_paths}"
        )
    t0 = time.perf_counter()
    w = _Writer(Path(out), seed, fmt)
    n_unseen = scenes // 4 if scenes >= 4 else (1 if scenes >= 2 else 0)
    unseen = {int(i) for i in np.random.default_rng([seed, 7]).permutation(scenes)[:n_unseen]}
    from rich.progress import track

    total = scenes + unseen_scenes
    houses = track(range(total), description="demo scenes") if progress else range(total)
    seen: list[tuple[int, House, Path]] = []
    for i in houses:
        extra = i >= scenes
        kind = "mp3d" if not extra and i >= scenes - mp3d_scale else "plain"
        if not extra and scenes - mp3d_scale - two_storey <= i < scenes - mp3d_scale:
            kind = "two_storey"
        house, glb, rng, stats = w.house(i, kind)
        held = extra or i in unseen
        n = w.paths(house, glb, episodes_per_scene, rng, _unseen_split if held else _seen_split)
        info = {"scene": glb.stem, "split": "val_unseen" if held else "train/val_seen", "trajectories": n}
        w.scene_info.append({**info, **stats, **({"storeys": house.storeys} if house.storeys > 1 else {})})
        if not held:
            seen.append((i, house, glb))
        if i == scenes - 1 and val_seen_paths:  # after every default house, before the extra ones
            for j, h, g in seen:
                w.paths(h, g, val_seen_paths, np.random.default_rng([seed, j, 1]), _val_seen_split)
    return w.summary(t0)
