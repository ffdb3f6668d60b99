"""What a policy's eval directory holds besides the records: ``episodes.parquet`` (its metric columns
from the metric registry), ``summary.json`` and the leaderboard predictions."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pyarrow as pa

from solnav.eval.config import EvalConfig
from solnav.eval.metrics import metric_columns
from solnav.pipeline.shards import WriterOptions, write_json_atomic, write_shard, write_text_atomic

_ROW_FIELDS: list[tuple[str, pa.DataType]] = [
    ("episode_id", pa.string()),
    ("trajectory_id", pa.string()),
    ("instruction_id", pa.string()),
    ("scene", pa.dictionary(pa.int32(), pa.string())),
    ("split", pa.dictionary(pa.int32(), pa.string())),
    ("language", pa.dictionary(pa.int32(), pa.string())),
    ("policy", pa.dictionary(pa.int32(), pa.string())),
    ("strategy", pa.dictionary(pa.int32(), pa.string())),
    *metric_columns(),
    ("stop_called", pa.bool_()),
    ("collisions", pa.int32()),
    ("queries", pa.int32()),
    ("t_render", pa.float64()),
    ("t_sop", pa.float64()),
    ("t_model", pa.float64()),
    ("actions", pa.list_(pa.int8())),
    ("positions", pa.list_(pa.list_(pa.float32(), 3))),
    ("headings", pa.list_(pa.float32())),
]
EPISODES_SCHEMA = pa.schema(
    [pa.field(n, t) for n, t in _ROW_FIELDS], metadata={"solnav.schema": "eval_episodes"}
)


def write_outputs(
    out: Path, cfg: EvalConfig, policy: str, records: list[dict[str, Any]], summary: dict[str, Any]
) -> None:
    table = pa.Table.from_pylist(
        [{n: r.get(n) for n, _ in _ROW_FIELDS} for r in records], schema=EPISODES_SCHEMA
    )
    write_shard(out, "episodes.parquet", [table], EPISODES_SCHEMA, WriterOptions())
    write_json_atomic(out / "summary.json", summary)
    if cfg.dataset == "r2r":
        preds = {
            r["episode_id"]: [
                {"position": p, "heading": h, "stop": bool(r["stop_called"]) and i == len(r["positions"]) - 1}
                for i, (p, h) in enumerate(zip(r["positions"], r["headings"], strict=True))
            ]
            for r in records
        }
        write_json_atomic(out / "predictions_r2r.json", preds)
    else:
        lines = []
        for r in records:
            path = [r["positions"][0]]
            for p in r["positions"][1:]:
                if p != path[-1]:
                    path.append(p)
            iid = int(r["instruction_id"]) if r["instruction_id"].isdigit() else r["instruction_id"]
            lines.append({"instruction_id": iid, "path": path})
        lines.sort(key=lambda x: (isinstance(x["instruction_id"], str), x["instruction_id"]))
        write_text_atomic(out / "predictions_rxr.jsonl", "".join(json.dumps(x) + "\n" for x in lines))


def finite(x: Any) -> Any:
    """JSON has no inf: write unreachable distances as null-safe strings."""
    if isinstance(x, float) and not math.isfinite(x):
        return "inf" if x > 0 else "-inf"
    if isinstance(x, dict):
        return {k: finite(v) for k, v in x.items()}
    return x
