"""``pipeline bench latency``: the per-step latency breakdown the paper reports (Table "Inference latency").

Per closed-loop step: ``render`` (the simulator's RGB + depth + semantic; on a robot this is the
segmentation model), ``sop`` (grid extraction + prompt rendering: the paper's Structured Observation
Preprocessor) and ``model`` (one forward of the checkpoint on that step's prompt, batch 1), median over
the steps of a gt replay in a small synthetic demo house, on whatever device the predictor picks.
Render and SOP are timed on exact full 256x256 frames (the R2R-CE preset, what convert and eval use by
default), in the sparse mode and on full 640x480 frames (the paper robot's camera).
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from solnav.eval.agents import OracleAgent
from solnav.eval.loop import run_episode
from solnav.pipeline.episodes import Episode, read_split
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.prompt import PromptConfig
from solnav.pipeline.sim.base import SimConfig, resolve_sim

MODES = (
    ("sparse", "r2r_ce", "sparse", 10**9),
    ("full", "r2r_ce", "full", 10**9),
    ("full_640", "r2r_ce_640", "full", 20),
)
"""(name, sim preset, render mode, step cap): the sparse sample, the default exact frames, and the paper
robot's 640x480 full frames (capped at 20 steps: 300k pixels a frame on a CPU is slow)."""

PAPER_RTX4090_MS = {"render": 3.0, "sop": 23.0, "model": 65.0}
"""The paper's RTX 4090 row (segmentation / SOP / Qwen3-Embedding), for comparison."""


def _device() -> str:
    try:
        import torch
    except ImportError:
        return "cpu (torch not installed)"
    if torch.cuda.is_available():
        return f"cuda: {torch.cuda.get_device_name(0)}"
    return "cpu"


def _longest_episode(root: Path) -> Episode:
    ds = root / "datasets" / "R2R_VLNCE_synthetic"
    eps: list[Episode] = []
    for split in sorted(p.name for p in ds.iterdir() if p.is_dir()):
        eps += read_split("r2r", ds, split, root / "scene_datasets").episodes
    if not eps:
        raise PipelineError(f"{ds}: the demo generator wrote no usable episode")
    return max(eps, key=lambda e: (len(e.gt_actions or ()), e.episode_id))


def _ms(values: list[float]) -> float | None:
    return float(np.median(values) * 1000.0) if values else None


def bench_latency(checkpoint: Path | None, *, steps: int = 60, seed: int = 0) -> dict[str, Any]:
    """Median per-step milliseconds of render / SOP / model; ``checkpoint=None`` times no model."""
    from solnav.pipeline.demo.generate import generate
    from solnav.pipeline.sim import make_simulator

    predictor = None
    prompt_cfg = PromptConfig()
    if checkpoint is not None:
        if not Path(checkpoint).exists():
            raise PipelineError(f"--checkpoint: {checkpoint}: not found (a train output dir)")
        from solnav.pipeline.policy.checkpoint import Policy

        predictor = Policy.from_pretrained(Path(checkpoint))
        prompt_cfg = predictor.prompt_config
    out: dict[str, Any] = {"device": _device(), "steps": 0, "median_ms": {}}
    with tempfile.TemporaryDirectory(prefix="solnav-bench-") as tmp:
        root = Path(tmp)
        generate(root, scenes=1, episodes_per_scene=3, seed=seed, fmt="r2r", progress=False)
        ep = _longest_episode(root)
        ep = replace(ep, gt_actions=tuple(ep.gt_actions[:steps]) if ep.gt_actions else None)
        prompts: list[str] = []
        for name, preset, mode, n in MODES:
            sim_cfg = resolve_sim(SimConfig(backend="mesh", preset=preset, render=mode))  # type: ignore[arg-type]
            sim = make_simulator(sim_cfg)
            try:
                sim.open_scene(ep.scene_path)
                trace = run_episode(sim, ep, OracleAgent(), prompt_cfg, max_steps=min(steps, n), record=True)
            finally:
                sim.close()
            cam = sim_cfg.camera
            out["median_ms"][f"render_{name}"] = _ms(trace.timings["render"])
            out["median_ms"][f"sop_{name}"] = _ms(trace.timings["sop"])
            out[f"camera_{name}"] = f"{cam.width}x{cam.height}, HFOV {cam.hfov_deg:g}, {mode}"
            if name == "sparse":
                prompts = list(trace.prompts or [])
                out["steps"] = len(prompts)
        if predictor is not None and prompts:
            predictor.predict(prompts[:1])  # warm-up (lazy init, kernel selection) is not a step
            times = []
            for p in prompts:
                t0 = time.perf_counter()
                predictor.predict([p])
                times.append(time.perf_counter() - t0)
            out["median_ms"]["model"] = _ms(times)
            out["checkpoint"] = str(checkpoint)
        else:
            out["median_ms"]["model"] = None
            out["note"] = "no --checkpoint: model forward not timed"
    m = out["median_ms"]
    total = [m["render_sparse"], m["sop_sparse"], m["model"]]
    m["total_sparse"] = float(sum(v for v in total if v is not None))
    out["paper_rtx4090_ms"] = PAPER_RTX4090_MS
    out["table"] = _table(out)
    return out


def _table(r: dict[str, Any]) -> str:
    m = r["median_ms"]

    def f(v: float | None) -> str:
        return "-" if v is None else f"{v:.1f}"

    lines = [
        "| part (median ms / step) | sparse (eval) | full 256x256 | full 640x480 | paper, RTX 4090 |",
        "|---|---:|---:|---:|---:|",
        f"| render (RGB+depth+semantic) | {f(m['render_sparse'])} | {f(m['render_full'])} | "
        f"{f(m['render_full_640'])} | 3 (segmentation) |",
        f"| SOP (grids + prompt) | {f(m['sop_sparse'])} | {f(m['sop_full'])} | {f(m['sop_full_640'])} | 23 |",
        f"| model forward (batch 1) | {f(m['model'])} | {f(m['model'])} | {f(m['model'])} | 65 |",
    ]
    return f"device: {r['device']}, {r['steps']} steps\n\n" + "\n".join(lines) + "\n"
