"""The rows convert writes for one played-back trajectory: its ``frames/`` rows (pose, action, grids) and
the ``samples/`` rows of every instruction on it (the observation part of each prompt rendered once per
step), and how far a replay strayed from the gt locations."""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa

from solnav.pipeline.obs.actions import CHUNK_SIZE, action_chunk
from solnav.pipeline.obs.prompt import (
    PromptTemplate,
    frame_steps,
    previous_actions,
    prompt_template,
)
from solnav.pipeline.shards import (
    SAMPLES_SCHEMA,
)
from solnav.pipeline.sim.replay import Replay
from solnav.stages.sources import Trajectory, get_source

if TYPE_CHECKING:
    from solnav.stages.convert import ConvertConfig


def _dedup(points: Sequence[np.ndarray]) -> np.ndarray:
    out = [points[0]]
    for p in points[1:]:
        if np.linalg.norm(p - out[-1]) > 1e-6:
            out.append(p)
    return np.asarray(out)


def drift(
    replayed: Sequence[np.ndarray], locations: Sequence[Sequence[float]] | None
) -> dict[str, Any] | None:
    """How far the replay strays from gt ``locations``: final-point distance and symmetric Hausdorff
    distance between the two polylines' points (robust to a different number of points)."""
    if not locations:
        return None
    q = _dedup(list(replayed))
    r = np.asarray(locations, dtype=np.float64)
    d = np.linalg.norm(q[:, None, :] - r[None, :, :], axis=-1)
    return {
        "final_m": round(float(np.linalg.norm(q[-1] - r[-1])), 4),
        "hausdorff_m": round(float(max(d.min(axis=1).max(), d.min(axis=0).max())), 4),
        "points": int(len(q)),
        "gt_points": int(len(r)),
    }


def _str_list(values: list[np.ndarray]) -> pa.Array:
    """list<string> from per-row object arrays of equal size (dictionary-encoded on disk)."""
    flat = np.concatenate([v.ravel() for v in values]) if values else np.array([], dtype=object)
    offsets = np.arange(len(values) + 1, dtype=np.int32) * (values[0].size if values else 0)
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(flat, pa.string()))


def frames_table(traj: Trajectory, rep: Replay, cfg: ConvertConfig, schema: pa.Schema) -> pa.Table:
    n = len(rep.frames)
    cols: dict[str, Any] = {
        "frames_key": [traj.frames_key] * n,
        "dataset": [cfg.dataset] * n,
        "split": [traj.split] * n,
        "scene": [traj.scene] * n,
        "step": np.arange(n, dtype=np.int32),
        "position": pa.FixedSizeListArray.from_arrays(
            pa.array(np.stack([p for p, _ in rep.poses]).astype(np.float32).ravel()), 3
        ),
        "yaw": np.array([y for _, y in rep.poses], dtype=np.float32),
        "action": np.asarray(rep.actions, dtype=np.int8),
    }
    for r in cfg.resolutions:
        depth = np.stack([f[r].depth for f in rep.frames]).astype(np.float32).ravel()
        cols[f"depth_{r}"] = pa.FixedSizeListArray.from_arrays(pa.array(depth), r * r)
        cols[f"semantic_{r}"] = _str_list([f[r].semantic for f in rep.frames])
        cols[f"color_{r}"] = _str_list([f[r].color for f in rep.frames])
    return pa.table(cols).cast(schema)


def samples_table(
    traj: Trajectory, rep: Replay, cfg: ConvertConfig, labels: Sequence[Sequence[int]] | None = None
) -> tuple[pa.Table, float]:
    """One row per (instruction, step); the observation part of a prompt is rendered once per step and
    shared by the instructions on this trajectory (the instruction is substituted verbatim). ``labels``:
    each step's chunk (default: the replayed actions from that step on, STOP-padded; DAgger gives the
    expert's chunk from the state the agent was in)."""
    t0 = time.perf_counter()
    n = len(rep.frames)
    steps = [frame_steps(t, cfg.prompt) for t in range(n)]
    templates: list[PromptTemplate | None] = [None] * n
    if cfg.write_prompt:
        templates = [
            prompt_template(
                [rep.frames[s] for s in fs], cfg.prompt, previous_actions(rep.actions, t, cfg.prompt)
            )
            for t, fs in enumerate(steps)
        ]
    chunks = (
        [list(c) for c in labels] if labels is not None else [action_chunk(rep.actions, t) for t in range(n)]
    )
    cols: dict[str, list] = defaultdict(list)
    for ep in traj.episodes:
        for t in range(n):
            cols["sample_id"].append(f"{traj.split}/{ep.episode_id}/{t}")
            cols["episode_id"].append(ep.episode_id)
            cols["trajectory_id"].append(ep.trajectory_id)
            cols["instruction_id"].append(ep.instruction_id)
            cols["language"].append(ep.language)
            cols["instruction"].append(ep.instruction)
            tpl = templates[t]
            cols["prompt"].append(tpl.fill(ep.instruction) if tpl is not None else None)
    rows = len(cols["sample_id"])
    e = len(traj.episodes)
    table = pa.table(
        {
            "sample_id": cols["sample_id"],
            "dataset": [cfg.dataset] * rows,
            "split": [traj.split] * rows,
            "scene": [traj.scene] * rows,
            "episode_id": cols["episode_id"],
            "trajectory_id": cols["trajectory_id"],
            "instruction_id": cols["instruction_id"],
            "language": cols["language"],
            "instruction": cols["instruction"],
            "step": np.tile(np.arange(n, dtype=np.int32), e),
            "episode_length": np.full(rows, n, dtype=np.int32),
            "actions": pa.FixedSizeListArray.from_arrays(
                pa.array(np.array(chunks * e, dtype=np.int8).ravel()), CHUNK_SIZE
            ),
            "frames_key": [traj.frames_key] * rows,
            "frame_steps": pa.array(steps * e, pa.list_(pa.int32())),
            "prompt": pa.array(cols["prompt"], pa.string()),
            "prompt_style": [cfg.prompt.style] * rows,
        }
    )
    for name, column in get_source(cfg.dataset).extra_columns(traj, n).items():
        table = table.append_column(name, column)
    return table.cast(samples_schema(cfg)), time.perf_counter() - t0


def samples_schema(cfg: ConvertConfig) -> pa.Schema:
    """The samples shards' schema (a format may add columns: RxR-CE the instructions' word timings)."""
    return get_source(cfg.dataset).samples_schema(SAMPLES_SCHEMA)
