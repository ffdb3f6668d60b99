"""Shard I/O: deterministic bytes, row groups, encodings, atomic publishing, records, schema checks."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from solnav.pipeline.errors import PipelineError
from solnav.pipeline.shards import (
    ShardWriter,
    WriterOptions,
    dataset_card,
    frames_schema,
    validate_schema,
    write_shard,
)
from solnav.pipeline.stage import claim_out_dir, load_valid_record, remove_temporaries, write_record

RES = (6, 4, 2)


def _frames(key: str, n: int, seed: int) -> pa.Table:
    rng = np.random.default_rng(seed)
    names = np.array(["wall", "floor", "door", "chair"])
    d = {
        "frames_key": [f"train/{key}"] * n,
        "dataset": ["r2r"] * n,
        "split": ["train"] * n,
        "scene": ["s0"] * n,
        "step": list(range(n)),
        "position": rng.random((n, 3)).astype(np.float32).tolist(),
        "yaw": rng.random(n).astype(np.float32),
        "action": rng.integers(0, 4, n).astype(np.int8),
    }
    for r in RES:
        d[f"depth_{r}"] = rng.random((n, r * r)).astype(np.float32).tolist()
        d[f"semantic_{r}"] = names[rng.integers(0, 4, (n, r * r))].tolist()
        d[f"color_{r}"] = names[rng.integers(0, 2, (n, r * r))].tolist()
    return pa.table(d)


def test_same_rows_give_byte_identical_files(tmp_path: Path) -> None:
    groups = [_frames(str(i), 20 + i, i) for i in range(4)]
    a = write_shard(
        tmp_path / "a", "frames/train-00000-of-00001.parquet", groups, frames_schema(RES), WriterOptions()
    )
    b = write_shard(
        tmp_path / "b", "frames/train-00000-of-00001.parquet", groups, frames_schema(RES), WriterOptions()
    )
    assert a.sha256 == b.sha256 and a.bytes == b.bytes and a.rows == sum(g.num_rows for g in groups)
    raw = (tmp_path / "a" / a.path).read_bytes()
    assert raw == (tmp_path / "b" / b.path).read_bytes()


def test_row_groups_and_encodings(tmp_path: Path) -> None:
    groups = [_frames(str(i), 10, i) for i in range(5)]
    info = write_shard(tmp_path, "frames/x.parquet", groups, frames_schema(RES), WriterOptions())
    md = pq.ParquetFile(tmp_path / info.path).metadata
    assert md.num_row_groups == 5 == info.row_groups  # one per trajectory
    cols = {
        md.row_group(0).column(i).path_in_schema: md.row_group(0).column(i) for i in range(md.num_columns)
    }
    assert cols["semantic_6.list.element"].has_dictionary_page
    assert "BYTE_STREAM_SPLIT" in cols["depth_6.list.element"].encodings
    assert all(cols[c].compression == "ZSTD" for c in cols)
    capped = write_shard(
        tmp_path, "frames/y.parquet", groups, frames_schema(RES), WriterOptions(row_group_rows=25)
    )
    assert capped.row_groups == 2  # 10+10+10 rows, then 10+10: whole trajectories up to the cap
    back = pq.read_table(tmp_path / info.path)
    assert back.schema.field("semantic_6").type == pa.list_(pa.string())
    assert back.schema.field("scene").type == pa.dictionary(pa.int32(), pa.string())
    assert back.column("semantic_4").to_pylist() == pa.concat_tables(groups).column("semantic_4").to_pylist()


def test_writer_leaves_no_final_file_until_closed(tmp_path: Path) -> None:
    w = ShardWriter(tmp_path, "frames/z.parquet", frames_schema(RES), WriterOptions())
    w.write(_frames("a", 5, 0))
    assert not (tmp_path / "frames" / "z.parquet").exists()
    assert remove_temporaries(tmp_path) == 1  # what a killed run leaves behind
    w = ShardWriter(tmp_path, "frames/z.parquet", frames_schema(RES), WriterOptions())
    w.write(_frames("a", 5, 0))
    w.close()
    assert [p.name for p in (tmp_path / "frames").iterdir()] == ["z.parquet"]


def test_completion_record_validates_files(tmp_path: Path) -> None:
    info = write_shard(
        tmp_path, "frames/t.parquet", [_frames("a", 5, 0)], frames_schema(RES), WriterOptions()
    )
    write_record(tmp_path, "t", "h1", [info], {"frames": 5})
    assert load_valid_record(tmp_path, "t", "h1")["frames"] == 5
    assert load_valid_record(tmp_path, "t", "other-config") is None
    p = tmp_path / info.path
    data = bytearray(p.read_bytes())
    data[100] ^= 0xFF
    p.write_bytes(bytes(data))
    assert load_valid_record(tmp_path, "t", "h1") is None  # same size, wrong sha256
    p.unlink()
    assert load_valid_record(tmp_path, "t", "h1", verify_hash=False) is None


def test_validate_schema_names_missing_and_mistyped_columns() -> None:
    t = _frames("a", 3, 0)
    schema = frames_schema(RES)
    validate_schema(t, schema, "f.parquet")
    with pytest.raises(PipelineError, match=r"f\.parquet: missing column\(s\) depth_2"):
        validate_schema(t.drop_columns(["depth_2"]), schema, "f.parquet")
    bad = t.set_column(t.schema.get_field_index("step"), "step", pa.array(["x"] * 3))
    with pytest.raises(PipelineError, match="column 'step' has type string"):
        validate_schema(bad, schema, "f.parquet")


def test_claim_out_dir_refuses_another_config(tmp_path: Path) -> None:
    assert claim_out_dir(tmp_path, "convert", {"a": 1}, "hash-one") is False
    assert claim_out_dir(tmp_path, "convert", {"a": 1}, "hash-one") is True
    with pytest.raises(PipelineError, match="config hash hash-one, this config hashes to hash-two"):
        claim_out_dir(tmp_path, "convert", {"a": 2}, "hash-two")
    assert json.loads((tmp_path / "config.json").read_text())["config"] == {"a": 1}


def test_dataset_card_loads_with_datasets(tmp_path: Path) -> None:
    datasets = pytest.importorskip("datasets")
    for split in ("train", "val_seen"):
        write_shard(tmp_path, f"frames/{split}-00000-of-00001.parquet", [_frames(split, 4, 1)],
                    frames_schema(RES), WriterOptions())  # fmt: skip
    (tmp_path / "README.md").write_text(dataset_card("t", {"frames": ["train", "val_seen"]}, "body"))
    ds = datasets.load_dataset(str(tmp_path), "frames", cache_dir=str(tmp_path / ".cache"))
    assert ds["train"].num_rows == 4 and ds["val_seen"].num_rows == 4
    assert ds["train"][0]["semantic_2"] == _frames("train", 4, 1).column("semantic_2")[0].as_py()
    assert datasets.load_dataset(str(tmp_path), cache_dir=str(tmp_path / ".cache"))["val_seen"].num_rows == 4
