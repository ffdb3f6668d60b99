"""``pipeline bench convert``: end-to-end conversion throughput and on-disk size, with references.

Measured in one run on a freshly generated demo (mesh backend, the demo manifest's exact full frames):

- frames/s end to end (read + render + grids + prompts + write + manifest) at ``-j 1`` and ``-j 2``;
- the per-frame path (rasterised exact frame + one-pass ``extract_grids``) against the straightforward
  reference (one embree ray per pixel + ``extract_grids_reference``) on the same poses, and the sparse
  sample + one-pass grids beside them;
- prompt cost per sample from stored grids against re-extracting every history frame's grids for each
  sample (what "samples x history" would cost);
- bytes per sample on disk with and without the prompt, and the prompt column under plain writer
  settings (zstd level 3, 1 MiB pages) against the configured ones.
Numbers on the synthetic demo say nothing about R2R-CE accuracy, only about cost.
"""

from __future__ import annotations

import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from solnav.pipeline.config import load_stage_config
from solnav.pipeline.shards import SAMPLES_SCHEMA, WriterOptions, shard_files, write_shard

REPO = Path(__file__).resolve().parents[2]
DEMO_MANIFEST = REPO / "manifests" / "demo.toml"
"""The benchmark converts with the demo job's own settings: it runs from a repository checkout."""


def _config(root: Path, out: Path, **changes: Any) -> Any:
    from solnav.stages.convert import ConvertConfig

    overrides = [
        f'convert.episodes="{root / "datasets" / "R2R_VLNCE_synthetic"}"',
        f'convert.scenes="{root / "scene_datasets"}"',
        f'convert.out="{out}"',
        "convert.hash_scenes=false",
    ]
    cfg = load_stage_config(DEMO_MANIFEST, "convert", ConvertConfig, overrides)
    return replace(cfg, **changes)


def _timed_run(cfg: Any, jobs: int) -> dict[str, Any]:
    from solnav.stages.convert import run

    t0 = time.perf_counter()
    summary = run(cfg, progress=False, jobs=jobs)
    wall = time.perf_counter() - t0
    cpu = summary["timing"]["cpu_s"]  # CPU time inside the shard tasks (all workers, all threads)
    return {
        "jobs": jobs,
        "frames": summary["frames"],
        "samples": summary["samples"],
        "seconds": round(wall, 3),
        "frames_per_s": round(summary["frames"] / wall, 1),
        "cpu_ms_per_frame": round(1e3 * cpu / summary["frames"], 2),
        "timing": summary["timing"],
        "bytes_frames": summary["bytes_frames"],
        "bytes_samples": summary["bytes_samples"],
    }


def _warm_up(cfg: Any) -> None:
    """Import the backends, build the colour lookup table and load the compiled grid kernel once, so
    -j 1 measures conversion, not start-up (the -j 2 workers pay their own start-up: it is part of that
    number)."""
    from solnav.pipeline.obs.grids import extract_grids
    from solnav.pipeline.sim import make_simulator

    scene = next(iter(sorted(Path(cfg.scenes).rglob("*.glb"))))
    sim = make_simulator(cfg.sim)
    sim.open_scene(scene)
    obs = sim.render()
    extract_grids(obs.rgb, obs.depth, obs.semantic, obs.semantic_table, cfg.resolutions)
    sim.close()


def _gt_poses(cfg: Any, max_frames: int) -> list[tuple[Path, Any]]:
    """(scene, pose) of the first ``max_frames`` steps of the first split's gt trajectories."""
    from solnav.pipeline.episodes import read_split
    from solnav.pipeline.sim import make_simulator
    from solnav.pipeline.sim.base import Pose
    from solnav.stages.convert import group_trajectories

    eps = read_split(cfg.dataset, cfg.episodes, cfg.splits[0], cfg.scenes).episodes
    trajs, _ = group_trajectories(eps, "gt", True)
    poses: list[tuple[Path, Pose]] = []
    walker = make_simulator(cfg.sim)
    for tr in trajs:
        walker.open_scene(tr.scene_path)
        walker.set_pose(Pose(np.asarray(tr.start_position), tr.start_yaw))
        for a in tr.actions or ():
            poses.append((tr.scene_path, walker.get_pose()))
            walker.step(a)
        if len(poses) >= max_frames:
            break
    return poses[:max_frames]


def _per_frame_reference(cfg: Any, max_frames: int) -> dict[str, Any]:
    """Same poses, three per-frame paths: the exact frame rasterised + extract_grids (the default), the
    sparse sample + extract_grids, and one ray per pixel + extract_grids_reference (the reference)."""
    from solnav.pipeline.obs.grids import extract_grids, extract_grids_reference
    from solnav.pipeline.obs.prompt import frame_steps, render_prompt
    from solnav.pipeline.sim import make_simulator

    sim_cfg = cfg.sim  # presets already resolved by ConvertConfig
    poses = _gt_poses(cfg, max_frames)
    out: dict[str, Any] = {"frames": len(poses)}
    results = {}
    for name, render, extract in (
        ("full_onepass", "full", extract_grids),
        ("sparse_onepass", "sparse", extract_grids),
        ("raycast_reference", "raycast", extract_grids_reference),
    ):
        sim = make_simulator(replace(sim_cfg, render="sparse" if render == "sparse" else "full"))
        draw = sim.render_raycast if render == "raycast" else sim.render  # type: ignore[attr-defined]
        frames = []
        scene = None
        t_render = t_grids = 0.0
        for path, pose in poses:
            if path != scene:
                sim.open_scene(path)
                scene = path
            sim.set_pose(pose)
            t0 = time.perf_counter()
            obs = draw()
            t1 = time.perf_counter()
            frames.append(extract(obs.rgb, obs.depth, obs.semantic, obs.semantic_table, cfg.resolutions))
            t_grids += time.perf_counter() - t1
            t_render += t1 - t0
        total = t_render + t_grids
        results[name] = frames
        out[name] = {
            "render_ms": round(1e3 * t_render / len(poses), 3),
            "grids_ms": round(1e3 * t_grids / len(poses), 3),
            "frames_per_s": round(len(poses) / total, 1),
        }
    out["speedup"] = round(out["full_onepass"]["frames_per_s"] / out["raycast_reference"]["frames_per_s"], 1)
    # Prompts from stored grids (one extraction per frame) vs re-extracting each sample's history frames.
    frames = results["full_onepass"]
    sim = make_simulator(sim_cfg)
    obs_cache = []
    scene = None
    for path, pose in poses:
        if path != scene:
            sim.open_scene(path)
            scene = path
        sim.set_pose(pose)
        obs_cache.append(sim.render())
    t0 = time.perf_counter()
    for t in range(len(frames)):
        render_prompt([frames[s] for s in frame_steps(t, cfg.prompt)], "go", cfg.prompt)
    stored = (time.perf_counter() - t0) / len(frames)
    t0 = time.perf_counter()
    for t in range(len(frames)):
        hist = []
        for s in frame_steps(t, cfg.prompt):
            o = obs_cache[s]
            hist.append(extract_grids(o.rgb, o.depth, o.semantic, o.semantic_table, cfg.resolutions))
        render_prompt(hist, "go", cfg.prompt)
    naive = (time.perf_counter() - t0) / len(frames)
    out["prompt_ms_per_sample_from_stored_grids"] = round(1e3 * stored, 3)
    out["prompt_ms_per_sample_reextracting_history"] = round(1e3 * naive, 3)
    out["prompt_speedup"] = round(naive / stored, 1)
    return out


def _prompt_column_bytes(out: Path, options: WriterOptions, tmp: Path) -> int:
    """Bytes of the samples shards rewritten with ``options`` (same rows, same row groups)."""
    total = 0
    for f in shard_files(out, "samples"):
        pf = pq.ParquetFile(f)
        groups = [pf.read_row_group(i) for i in range(pf.num_row_groups)]
        total += write_shard(tmp, f"samples/{f.name}", groups, SAMPLES_SCHEMA, options).bytes
    return total


def bench_convert(scenes: int = 4, episodes_per_scene: int = 8, reference_frames: int = 60) -> dict[str, Any]:
    """Run the benchmark on a fresh demo in a temporary directory; returns the numbers."""
    from solnav.pipeline.demo.generate import generate

    with tempfile.TemporaryDirectory(prefix="bench-convert-") as d:
        root = Path(d) / "demo"
        generate(
            root, scenes=scenes, episodes_per_scene=episodes_per_scene, seed=0, fmt="r2r", progress=False
        )
        _warm_up(_config(root, Path(d) / "warm"))
        load_before = os.getloadavg()[0]
        j1 = _timed_run(_config(root, Path(d) / "j1"), 1)
        j2 = _timed_run(_config(root, Path(d) / "j2"), 2)
        nop = _timed_run(_config(root, Path(d) / "noprompt", write_prompt=False), 1)
        cfg = _config(root, Path(d) / "ref")
        ref = _per_frame_reference(cfg, reference_frames)
        plain = _prompt_column_bytes(Path(d) / "j1", WriterOptions(3, 1 << 20, 0), Path(d) / "plain")
        n = j1["samples"]
        result = {
            "backend": f"{cfg.sim.backend} ({cfg.sim.render})",
            "episodes": scenes * episodes_per_scene,
            "frames": j1["frames"],
            "samples": n,
            "frames_per_s_j1": j1["frames_per_s"],
            "frames_per_s_j2": j2["frames_per_s"],
            "cpu_ms_per_frame_j1": j1["cpu_ms_per_frame"],
            "cpu_ms_per_frame_j2": j2["cpu_ms_per_frame"],
            "load_average_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],
            "cores": os.cpu_count(),
            "j2_speedup": round(j2["frames_per_s"] / j1["frames_per_s"], 2),
            "bytes_per_sample_with_prompt": round((j1["bytes_frames"] + j1["bytes_samples"]) / n, 1),
            "bytes_per_sample_without_prompt": round((nop["bytes_frames"] + nop["bytes_samples"]) / n, 1),
            "samples_bytes_per_sample_with_prompt": round(j1["bytes_samples"] / n, 1),
            "samples_bytes_per_sample_plain_writer": round(plain / n, 1),
            "writer_ratio": round(plain / j1["bytes_samples"], 2),
            "per_frame": ref,
            "timing_j1": j1["timing"],
            "runs": {"j1": j1, "j2": j2, "no_prompt": nop},
        }
    result["table"] = _table(result)
    return result


def _table(r: dict[str, Any]) -> str:
    pf = r["per_frame"]
    rows = [
        ("end-to-end frames/s, -j 1", r["frames_per_s_j1"], f"{r['cpu_ms_per_frame_j1']} CPU ms/frame"),
        (
            "end-to-end frames/s, -j 2",
            r["frames_per_s_j2"],
            f"x{r['j2_speedup']} vs -j 1; {r['cpu_ms_per_frame_j2']} CPU ms/frame",
        ),
        (
            "per-frame path frames/s (exact frame rasterised + one-pass grids)",
            pf["full_onepass"]["frames_per_s"],
            f"x{pf['speedup']} vs a ray per pixel + reference grids "
            f"({pf['raycast_reference']['frames_per_s']}); "
            f"sparse sample + one-pass grids {pf['sparse_onepass']['frames_per_s']}",
        ),
        (
            "prompt ms/sample from stored grids",
            pf["prompt_ms_per_sample_from_stored_grids"],
            f"x{pf['prompt_speedup']} vs re-extracting history "
            f"({pf['prompt_ms_per_sample_reextracting_history']} ms)",
        ),
        ("bytes/sample on disk, with prompt", r["bytes_per_sample_with_prompt"], "frames + samples"),
        ("bytes/sample on disk, without prompt", r["bytes_per_sample_without_prompt"], "frames + samples"),
        (
            "samples bytes/sample, configured writer",
            r["samples_bytes_per_sample_with_prompt"],
            f"x{r['writer_ratio']} smaller than zstd-3 / 1 MiB pages "
            f"({r['samples_bytes_per_sample_plain_writer']})",
        ),
    ]
    lines = ["| measure | value | vs reference |", "|---|---:|---|"]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    return "\n".join(lines)
