"""The sections every dataset card of the pipeline shares: sources and their terms, how to load the
shards with ``datasets``, DuckDB and polars, the join keys, the schema. Every path in them is relative to
the corpus directory (or a hub repo id), so the card reads the same wherever the corpus is."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import pyarrow as pa

from solnav.pipeline.shards import MP3D_TERMS, read_table, shard_files

COLUMN_NOTES = {
    "frames_key": "trajectory id; with `step` the key of a frame",
    "step": "step index in the trajectory (0-based)",
    "actions": "the next four SOL-Nav actions (0 stop, 1 left, 2 right, 3 forward), stop-padded",
    "frame_steps": "the trajectory steps the prompt's history panels show (oldest first)",
    "prompt": "the prompt text (empty where not stored: render it from frames)",
    "position": "agent position (x, y, z) in metres, habitat coordinates",
    "yaw": "agent heading in radians",
    "action": "the action taken at this step (SOL-Nav id)",
}


def languages(out: Path) -> list[str]:
    """The samples' languages as ISO 639-1 codes for the card's ``language`` key (``en-IN`` -> ``en``),
    sorted; ``en`` if none is recorded."""
    codes = {str(c) for p in shard_files(out, "samples") for c in read_table(p, columns=["language"])[0]}
    found = sorted({c.split("-")[0].lower() for c in codes if c and c != "None"})
    return found or ["en"]


def sources_section(name: str, link: str = "") -> str:
    """Where the episodes came from (an input format's ``citation``) and the terms that apply."""
    where = f" ({link})" if link else ""
    return f"""## Sources and their terms

- Episodes and instructions: {name}{where}; their own terms apply to the instruction text.
- Scenes: Matterport3D (MP3D) in habitat's format. Frames and grids rendered from MP3D scenes are
  derived from MP3D data, so the Matterport3D terms of use apply to this corpus ({MP3D_TERMS}); hence
  `license: other`. A corpus rendered from `pipeline demo`'s synthetic houses contains no MP3D data."""


def usage_section(configs: Sequence[str], split: str) -> str:
    """How to load the corpus with ``datasets``, DuckDB and polars (paths relative to the corpus dir)."""
    text = f"""## Load

Run from the corpus directory (the paths below are relative to it):

```python
from pathlib import Path
import datasets
corpus = str(Path(".").resolve())  # this directory; or the hub repo id after `pipeline push`
samples = datasets.load_dataset(corpus, "samples", split="{split}")
```
"""
    if "frames" not in configs:
        return text
    return (
        text
        + f"""
```python
import duckdb
duckdb.sql(\"\"\"
    SELECT s.sample_id, s.instruction, s.actions, f.depth_6, f.semantic_6
    FROM 'samples/{split}-*.parquet' s
    JOIN 'frames/{split}-*.parquet' f ON f.frames_key = s.frames_key AND f.step = s.step
    LIMIT 5\"\"\").show()
```

```python
import polars as pl
samples = pl.scan_parquet("samples/{split}-*.parquet")
frames = pl.scan_parquet("frames/{split}-*.parquet").select("frames_key", "step", "depth_6")
current = samples.join(frames, on=["frames_key", "step"]).head(5).collect()
```

## Join keys

A sample's current frame is the `frames` row with the same `(frames_key, step)`; its history frames are
the rows `(frames_key, frame_steps[i])`. Each frame is stored once and shared by every sample (and
every instruction) that shows it.
"""
    )


def schema_section(schemas: dict[str, pa.Schema]) -> str:
    """One table per config: column, Arrow type, meaning."""
    parts = ["## Schema"]
    for name, schema in schemas.items():
        rows = [f"`{name}`:", "", "| column | type | notes |", "|---|---|---|"]
        for f in schema:
            note = COLUMN_NOTES.get(f.name, "")
            if f.name.startswith(("depth_", "semantic_", "color_")):
                n = f.name.split("_")[1]
                unit = " (metres, 0: no valid pixel)" if f.name.startswith("depth") else ""
                note = f"{n}x{n} grid, row-major{unit}"
            rows.append(f"| `{f.name}` | `{_type_text(f.type)}` | {note} |")
        parts.append("\n".join(rows))
    return "\n\n".join(parts)


def _type_text(t: pa.DataType) -> str:
    """An Arrow type in a short readable form: ``string (dictionary)``, ``list<float32>[36]``."""
    if pa.types.is_dictionary(t):
        return f"{_type_text(t.value_type)} (dictionary)"
    if pa.types.is_fixed_size_list(t):
        return f"list<{_type_text(t.value_type)}>[{t.list_size}]"
    if pa.types.is_list(t) or pa.types.is_large_list(t):
        return f"list<{_type_text(t.value_type)}>"
    if pa.types.is_floating(t):
        return f"float{t.bit_width}"
    return str(t)
