"""Parquet shards that survive crashes, atomic JSON and text files, and the dataset card.

Every file under a final name is complete: shards and JSON are written to a temporary name in the same
directory, flushed, fsynced and renamed (``os.replace`` is atomic on POSIX). A shard's completion record is
written after its files (:mod:`solnav.pipeline.stage`), so a record that validates (sizes and sha256 match)
proves the shard is done.
Writer options are fixed and no timestamp goes into any file, so the same rows give byte-identical files.
The corpus format (layout names, the writer every corpus stage uses) is :mod:`solnav.pipeline.corpus`.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from solnav.pipeline.errors import PipelineError, naming
from solnav.pipeline.obs.actions import CHUNK_SIZE

SCHEMA_VERSION = 1
TMP_MARK = ".tmp-"

_DICT = {b"solnav.encoding": b"dictionary"}
"""Field metadata marking a column for Parquet dictionary encoding. The grid name columns are plain
``list<string>`` in Arrow (pyarrow cannot read a nested dictionary column whose dictionaries differ
between row groups in one call) but dictionary-encoded on disk like the top-level dictionary columns."""


def frames_schema(resolutions: Sequence[int]) -> pa.Schema:
    """frames/ (version 1): one row per rendered step; grids row-major, one column triple per resolution."""
    fields = [
        pa.field("frames_key", pa.string(), nullable=False),
        pa.field("dataset", pa.dictionary(pa.int32(), pa.string())),
        pa.field("split", pa.dictionary(pa.int32(), pa.string())),
        pa.field("scene", pa.dictionary(pa.int32(), pa.string())),
        pa.field("step", pa.int32(), nullable=False),
        pa.field("position", pa.list_(pa.float32(), 3)),
        pa.field("yaw", pa.float32()),
        pa.field("action", pa.int8()),
    ]
    for n in resolutions:
        fields += [
            pa.field(f"depth_{n}", pa.list_(pa.float32(), n * n)),
            pa.field(f"semantic_{n}", pa.list_(pa.string()), metadata=_DICT),
            pa.field(f"color_{n}", pa.list_(pa.string()), metadata=_DICT),
        ]
    return pa.schema(
        fields, metadata={"solnav.schema": "frames", "solnav.schema_version": str(SCHEMA_VERSION)}
    )


SAMPLES_SCHEMA = pa.schema(
    [
        pa.field("sample_id", pa.string(), nullable=False),
        pa.field("dataset", pa.dictionary(pa.int32(), pa.string())),
        pa.field("split", pa.dictionary(pa.int32(), pa.string())),
        pa.field("scene", pa.dictionary(pa.int32(), pa.string())),
        pa.field("episode_id", pa.string()),
        pa.field("trajectory_id", pa.string()),
        pa.field("instruction_id", pa.string()),
        pa.field("language", pa.dictionary(pa.int32(), pa.string())),
        pa.field("instruction", pa.string()),
        pa.field("step", pa.int32(), nullable=False),
        pa.field("episode_length", pa.int32()),
        pa.field("actions", pa.list_(pa.int8(), CHUNK_SIZE)),
        pa.field("frames_key", pa.string()),
        pa.field("frame_steps", pa.list_(pa.int32())),
        pa.field("prompt", pa.string()),
        pa.field("prompt_style", pa.dictionary(pa.int32(), pa.string())),
    ],
    metadata={"solnav.schema": "samples", "solnav.schema_version": str(SCHEMA_VERSION)},
)


TIMED_INSTRUCTION = pa.field(
    "timed_instruction",
    pa.list_(
        pa.struct(
            [
                pa.field("word", pa.string()),
                pa.field("start_time", pa.float64()),
                pa.field("end_time", pa.float64()),
            ]
        )
    ),
)
"""RxR-CE's word timings of a sample's instruction (seconds into the guide's narration; null where the
source has none): an extra ``samples/`` column of RxR-CE corpora, for sub-instruction alignment."""


def with_timed_instruction(schema: pa.Schema) -> pa.Schema:
    """``schema`` plus the :data:`TIMED_INSTRUCTION` column (its metadata kept)."""
    return schema.append(TIMED_INSTRUCTION).with_metadata(schema.metadata)


@dataclass(frozen=True)
class WriterOptions:
    """Fixed Parquet writer settings (part of the job config, so they key resumability).

    A large data page lets zstd see many neighbouring prompts at once: consecutive steps repeat 17 of
    their 18 history blocks, which is where most of the compression comes from.
    """

    compression_level: int = 12
    data_page_size: int = 8 << 20
    row_group_rows: int = 0
    """0: one row group per trajectory; N > 0: whole trajectories packed up to about N rows."""


def shard_name(split: str, index: int, count: int) -> str:
    """HF-style shard file name: ``train-00000-of-00004.parquet``."""
    return f"{split}-{index:05d}-of-{count:05d}.parquet"


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with Path(path).open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _tmp_path(path: Path) -> Path:
    return path.with_name(f".{path.name}{TMP_MARK}{os.getpid()}")


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _publish(tmp: Path, path: Path) -> None:
    with tmp.open("rb+") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write JSON (sorted keys, stable formatting) to ``path`` via a temporary name."""
    write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary name; a failed write (a full disk) names ``path`` and
    leaves no temporary behind."""
    path = Path(path)
    tmp = _tmp_path(path)
    with naming(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            tmp.write_text(text, encoding="utf-8")
            _publish(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise


@dataclass(frozen=True)
class ShardInfo:
    path: str
    """Relative to the output dir."""
    rows: int
    bytes: int
    sha256: str
    row_groups: int


def _dictionary_columns(schema: pa.Schema) -> list[str]:
    def is_dict(f: pa.Field) -> bool:
        return pa.types.is_dictionary(f.type) or (f.metadata or {}).get(b"solnav.encoding") == b"dictionary"

    return [_leaf(f) for f in schema if is_dict(f)]


def _leaf(f: pa.Field) -> str:
    """Parquet column path of a field (writer options name leaves: ``depth_6.list.element``)."""
    nested = pa.types.is_list(f.type) or pa.types.is_fixed_size_list(f.type)
    return f"{f.name}.list.element" if nested else f.name


def _float_columns(schema: pa.Schema) -> list[str]:
    def is_float(t: pa.DataType) -> bool:
        inner = t.value_type if pa.types.is_list(t) or pa.types.is_fixed_size_list(t) else t
        return pa.types.is_floating(inner)

    return [_leaf(f) for f in schema if is_float(f.type)]


class ShardWriter:
    """Stream tables (one per trajectory, in order) into one Parquet file published atomically on close.

    Row groups follow ``options.row_group_rows``. Dictionary encoding is on for the dictionary columns
    only and byte-stream-split for the float columns (depth compresses better that way).
    """

    def __init__(self, out_dir: Path, rel: str, schema: pa.Schema, options: WriterOptions) -> None:
        self.path = Path(out_dir) / rel
        self.rel = rel
        self.schema = schema
        self.options = options
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = _tmp_path(self.path)
        self.rows = 0
        self.row_groups = 0
        self._pending: list[pa.Table] = []
        self._pending_rows = 0
        with naming(self.path):
            self._writer = pq.ParquetWriter(
                self.tmp,
                schema,
                compression="zstd",
                compression_level=options.compression_level,
                use_dictionary=_dictionary_columns(schema),
                use_byte_stream_split=_float_columns(schema),
                data_page_size=options.data_page_size,
                write_statistics=False,
                store_schema=True,
            )

    def write(self, table: pa.Table) -> None:
        table = validate_schema(table, self.schema, self.rel, cast=True)
        if table.num_rows == 0:
            return
        self.rows += table.num_rows
        self._pending.append(table)
        self._pending_rows += table.num_rows
        if self.options.row_group_rows <= 0 or self._pending_rows >= self.options.row_group_rows:
            self._flush()

    def _flush(self) -> None:
        if self._pending:
            table = pa.concat_tables(self._pending)
            with naming(self.path):
                self._writer.write_table(table, row_group_size=table.num_rows)
            self.row_groups += 1
        self._pending, self._pending_rows = [], 0

    def close(self) -> ShardInfo:
        """Finish the file, fsync it and move it to its final name."""
        self._flush()
        with naming(self.path):
            self._writer.close()
            size = self.tmp.stat().st_size
            digest = sha256_file(self.tmp)
            _publish(self.tmp, self.path)
        return ShardInfo(self.rel, self.rows, size, digest, self.row_groups)

    def abort(self) -> None:
        """Drop the temporary file; the error that stopped the shard is the one reported."""
        with contextlib.suppress(OSError, pa.ArrowException):  # the disk that failed the write fails it too
            self._writer.close()
        self.tmp.unlink(missing_ok=True)


def write_shard(
    out_dir: Path, rel: str, groups: Iterable[pa.Table], schema: pa.Schema, options: WriterOptions
) -> ShardInfo:
    """Write ``groups`` (one table per trajectory) as one Parquet file under ``out_dir/rel``."""
    w = ShardWriter(out_dir, rel, schema, options)
    try:
        for g in groups:
            w.write(g)
    except BaseException:
        w.abort()
        raise
    return w.close()


def validate_schema(
    table: pa.Table | pa.Schema, expected: pa.Schema, file: object, *, cast: bool = False
) -> Any:
    """Check that ``table`` has every column of ``expected`` with a compatible type; name what is wrong.

    Extra columns are allowed (augment adds some). With ``cast``, the table is returned cast to
    ``expected`` (column order and dictionary types as written).
    """
    schema = table if isinstance(table, pa.Schema) else table.schema
    missing = [f.name for f in expected if f.name not in schema.names]
    if missing:
        raise PipelineError(f"{file}: missing column(s) {', '.join(missing)}")
    for f in expected:
        got = schema.field(f.name).type
        if not _compatible(got, f.type):
            raise PipelineError(f"{file}: column {f.name!r} has type {got}, expected {f.type}")
    if cast and isinstance(table, pa.Table):
        return table.select(expected.names).cast(expected)
    return table


def _strip_dict(t: pa.DataType) -> pa.DataType:
    if pa.types.is_dictionary(t):
        return _strip_dict(t.value_type)
    if pa.types.is_large_string(t):
        return pa.string()
    if pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t):
        return pa.list_(_strip_dict(t.value_type))
    return t


def _compatible(got: pa.DataType, want: pa.DataType) -> bool:
    """Same logical type, ignoring dictionary encoding, list flavour and string width (other writers)."""
    g, w = _strip_dict(got), _strip_dict(want)
    if g == w:
        return True
    if pa.types.is_list(g) and pa.types.is_list(w):
        return _compatible(g.value_type, w.value_type)
    if pa.types.is_integer(g) and pa.types.is_integer(w):
        return True
    return pa.types.is_floating(g) and pa.types.is_floating(w)


def open_shard(path: Path, expected: pa.Schema | None = None) -> pq.ParquetFile:
    """Open a shard, naming the file if it is not Parquet, and validate its schema at the door."""
    try:
        pf = pq.ParquetFile(path)
    except (OSError, pa.ArrowInvalid) as exc:
        raise PipelineError(f"{path}: not a readable Parquet file ({exc})") from None
    if expected is not None:
        validate_schema(pf.schema_arrow, expected, path)
    return pf


def read_table(
    path: Path, expected: pa.Schema | None = None, columns: Sequence[str] | None = None, **options: Any
) -> pa.Table:
    """Read a shard (``options``: ``pq.read_table``'s, e.g. ``filters``), validating its schema at the
    door and naming the file if it is not a readable Parquet file."""
    pf = open_shard(path, expected)
    with naming(path, "read"):
        if options:
            return pq.read_table(path, columns=list(columns) if columns else None, **options)
        return pf.read(columns=list(columns) if columns else None)


def num_rows(path: Path) -> int:
    """Rows of a shard, from its footer."""
    return open_shard(path).metadata.num_rows


def shard_files(out_dir: Path, kind: str, split: str | None = None) -> list[Path]:
    """The final (non-temporary) shard files of ``kind`` (``frames`` / ``samples``), sorted."""
    pattern = f"{split}-*.parquet" if split else "*.parquet"
    return sorted(p for p in (Path(out_dir) / kind).glob(pattern) if not p.name.startswith("."))


# --- dataset card --------------------------------------------------------------------------------


MP3D_TERMS = "https://kaldir.vc.in.tum.de/matterport/MP_TOS.pdf"
"""The Matterport3D terms of use: they govern anything rendered from MP3D scenes."""

CARD_LICENSE = {"license": "other", "license_name": "matterport3d-terms-of-use", "license_link": MP3D_TERMS}
"""The Hub's ``license: other`` form: a corpus rendered from MP3D scenes carries MP3D's terms."""


def size_category(n: int) -> str:
    """The Hub's ``size_categories`` bucket for ``n`` rows (``1K<n<10K``)."""
    names = ["1K", "10K", "100K", "1M", "10M", "100M", "1B", "10B", "100B", "1T"]
    if n < 1000:
        return "n<1K"
    for lo, hi in zip(names, names[1:], strict=False):
        if n < 1000 * 10 ** (names.index(hi)):
            return f"{lo}<n<{hi}"
    return "n>1T"


def _hf_dtype(t: pa.DataType) -> str:
    """An Arrow leaf type as a ``datasets`` feature dtype (dictionary columns read as strings)."""
    if pa.types.is_dictionary(t):
        return _hf_dtype(t.value_type)
    if pa.types.is_string(t) or pa.types.is_large_string(t):
        return "string"
    if pa.types.is_floating(t):
        return f"float{t.bit_width}"
    return str(t)


def feature_lines(schema: pa.Schema) -> list[str]:
    """A schema as the card's ``dataset_info.features`` YAML (the list form ``datasets`` writes)."""
    lines: list[str] = []
    for f in schema:
        lines.append(f"  - name: {f.name}")
        t = f.type
        if pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t):
            lines.append(f"    list: {_hf_dtype(t.value_type)}")
            if pa.types.is_fixed_size_list(t):
                lines.append(f"    length: {t.list_size}")
        else:
            lines.append(f"    dtype: {_hf_dtype(t)}")
    return lines


def _yaml_scalar(value: Any) -> str:
    return "'" + str(value).replace("'", "''") + "'"


def dataset_card(
    title: str,
    configs: dict[str, Sequence[str]],
    body: str,
    shards: Sequence[dict[str, Any]] = (),
    meta: dict[str, Any] | None = None,
    schemas: dict[str, pa.Schema] | None = None,
) -> str:
    """README.md with the YAML front matter the Hub and ``datasets.load_dataset(dir, name)`` read.

    ``meta``: the card's top keys (``license``, ``task_categories``, ``language``, ``size_categories``,
    ``pretty_name``, ``tags``; scalars or lists). ``configs`` maps a config name (``samples``,
    ``frames``) to its splits; files follow the shard naming. The first config is the default
    (``load_dataset(dir)`` without a name). ``shards`` (the manifest's ``path`` / ``rows`` / ``bytes`` /
    ``sha256`` entries) add a ``dataset_info`` block: ``features`` (from ``schemas``), rows and Parquet
    bytes per split, and the content digest of each config's shards as its description. ``datasets``
    keys its cache of a local folder by the folder's name and this YAML, so the digest is what makes two
    corpora in folders of the same name, or a rewritten corpus, load as themselves.
    """
    lines = ["---"]
    for key, value in (meta or {}).items():
        if isinstance(value, list | tuple):
            lines += [f"{key}:"] + [f"- {_yaml_scalar(v)}" for v in value]
        else:
            lines.append(f"{key}: {_yaml_scalar(value)}")
    lines.append("configs:")
    for i, (name, splits) in enumerate(configs.items()):
        lines += [f"- config_name: {name}"] + (["  default: true"] if i == 0 else []) + ["  data_files:"]
        for split in splits:
            lines += [f"  - split: {split}", f"    path: {name}/{split}-*.parquet"]
    if shards:
        lines.append("dataset_info:")
        for name, splits in configs.items():
            mine = sorted((s for s in shards if s["path"].startswith(f"{name}/")), key=lambda s: s["path"])
            digest = hashlib.sha256("".join(s["sha256"] for s in mine).encode()).hexdigest()
            lines += [f"- config_name: {name}", f"  description: 'solnav shards sha256 {digest}'"]
            if schemas and name in schemas:
                lines += ["  features:"] + feature_lines(schemas[name])
            lines.append("  splits:")
            for split in splits:
                part = [s for s in mine if s["path"].startswith(f"{name}/{split}-")]
                rows, size = sum(s["rows"] for s in part), sum(s["bytes"] for s in part)
                lines += [f"  - name: {split}", f"    num_bytes: {size}", f"    num_examples: {rows}"]
    lines += ["---", "", f"# {title}", "", body.strip(), ""]
    return "\n".join(lines)


def shard_schemas(out_dir: Path, shards: Sequence[dict[str, Any]]) -> dict[str, pa.Schema]:
    """The Arrow schema of each config's first shard (``samples``, ``frames``), for the card."""
    found: dict[str, pa.Schema] = {}
    for s in sorted(shards, key=lambda s: s["path"]):
        name = s["path"].split("/", 1)[0]
        if name not in found:
            found[name] = open_shard(Path(out_dir) / s["path"]).schema_arrow
    return found


def read_rows(
    path: Path, expected: pa.Schema | None = None, columns: Sequence[str] | None = None
) -> list[dict]:
    """A shard's rows as dicts, read one row group at a time: pyarrow cannot read a whole multi-group file
    with ``list<dictionary<string>>`` columns into one table ("Nested data conversions not implemented
    for chunked array outputs"), which is how other writers may store grid labels."""
    pf = open_shard(path, expected)
    rows: list[dict[str, Any]] = []
    with naming(path, "read"):
        for i in range(pf.metadata.num_row_groups):
            rows += pf.read_row_group(i, columns=list(columns) if columns else None).to_pylist()
    return rows
