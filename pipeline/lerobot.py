"""The LeRobot dataset format on disk (codebase versions v2.1 and v3.0), read and written in one place.

Layouts (from huggingface/lerobot ``datasets/utils.py``; docs/convert.md "LeRobot-format input"):

- both: ``meta/info.json`` with ``codebase_version``, ``fps``, ``chunks_size``, ``features`` and the path
  templates ``data_path`` and ``video_path``; every data row carries ``episode_index``, ``frame_index``,
  ``timestamp``, ``index`` and ``task_index``. An ``image`` feature is a Parquet struct
  ``{bytes, path}`` (PNG / JPEG / TIFF bytes, or a path relative to the root); a ``video`` feature lives
  in MP4 files; any other dtype is a (nested) list column of its ``shape``.
- v2.1: one Parquet file per episode (``data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}
  .parquet``), ``meta/episodes.jsonl`` (``episode_index``, ``tasks``, ``length``), ``meta/tasks.jsonl``
  (``task_index``, ``task``), one MP4 per episode and camera.
- v3.0: many episodes per ``data/chunk-XXX/file-XXX.parquet``; episode rows in
  ``meta/episodes/chunk-XXX/file-XXX.parquet`` (``episode_index``, ``tasks``, ``length``,
  ``data/chunk_index``, ``data/file_index``, ``videos/{key}/chunk_index | file_index | from_timestamp |
  to_timestamp``); ``meta/tasks.parquet`` indexed by the task string with a ``task_index`` column;
  episodes concatenated per MP4 file.

Statistics files (``episodes_stats.jsonl``, ``stats.json``) are neither read nor needed: InternNav's
converter writes per-pixel image stats that stock LeRobot refuses. :func:`write_dataset` writes the same
layouts (what the tests and the demo export use); it writes no statistics.
"""

from __future__ import annotations

import importlib
import json
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from solnav.pipeline.errors import PipelineError, SetupError
from solnav.pipeline.jsonio import loads, read_json

VERSIONS = ("v2.1", "v3.0")
INFO_PATH = "meta/info.json"
V21_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
V30_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V30_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
V30_EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
Decoder = Literal["auto", "opencv", "pyav"]


@dataclass(frozen=True)
class VideoRef:
    """Where an episode's frames of one camera are: a file and the episode's start time in it."""

    path: Path
    from_s: float = 0.0


@dataclass(frozen=True)
class EpisodeRef:
    """One episode of a dataset: its rows' file, its tasks and its video segments."""

    index: int
    length: int | None
    """Frames the metadata records (``length``), None where it records none."""
    tasks: tuple[str, ...]
    data_file: Path
    videos: dict[str, VideoRef] = field(default_factory=dict)


@dataclass(frozen=True)
class Dataset:
    """A LeRobot dataset root, read from its metadata (no frame is decoded here)."""

    root: Path
    version: str
    fps: float
    features: dict[str, dict[str, Any]]
    tasks: dict[int, str]
    episodes: tuple[EpisodeRef, ...]

    def dtype(self, key: str) -> str | None:
        ft = self.features.get(key)
        return None if ft is None else str(ft.get("dtype"))


def _json(path: Path) -> Any:
    return read_json(path)


def _jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        raise PipelineError(f"{path}: file not found")
    rows = []
    for i, line in enumerate(path.read_bytes().splitlines()):
        if not line.strip():
            continue
        row = loads(line, f"{path}: line {i + 1}")
        if not isinstance(row, dict):
            raise PipelineError(f"{path}: line {i + 1}: expected a JSON object")
        rows.append(row)
    return rows


def _count(value: Any, where: str, required: bool = False) -> int | None:
    """A metadata count or index (``episode_index``, ``length``): an integer >= 0; None if absent."""
    if value is None and not required:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise PipelineError(f"{where}: expected an integer >= 0, got {value!r}")
    return value


def _parquet(path: Path, columns: Sequence[str] | None = None) -> pa.Table:
    try:
        return pq.read_table(path, columns=list(columns) if columns is not None else None)
    except FileNotFoundError:
        raise PipelineError(f"{path}: file not found") from None
    except (pa.ArrowInvalid, OSError) as exc:
        raise PipelineError(f"{path}: not a readable Parquet file ({exc})") from None


def find_datasets(top: Path) -> list[Path]:
    """Every dataset root (a directory with ``meta/info.json``) at or under ``top``, sorted by path; a
    root's own folders are not searched (InternNav writes one root per trajectory, nested by scene)."""
    top = Path(top)
    if not top.is_dir():
        raise PipelineError(f"{top}: LeRobot dataset directory not found")
    roots = []
    for dirpath, dirnames, _ in os.walk(top):
        if (Path(dirpath) / INFO_PATH).is_file():
            roots.append(Path(dirpath))
            dirnames.clear()
        else:
            dirnames.sort()
    return sorted(roots)


def _info(root: Path) -> dict[str, Any]:
    path = root / INFO_PATH
    info = _json(path)
    if not isinstance(info, dict):
        raise PipelineError(f"{path}: expected a JSON object")
    version = info.get("codebase_version")
    if version not in VERSIONS:
        raise PipelineError(
            f"{path}: field 'codebase_version': {version!r} is not supported (reads {', '.join(VERSIONS)})"
        )
    if not isinstance(info.get("features"), dict):
        raise PipelineError(f"{path}: field 'features': expected an object")
    fps = info.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or fps <= 0:
        raise PipelineError(f"{path}: field 'fps': expected a number > 0, got {fps!r}")
    return info


def _v21_tasks(root: Path) -> dict[int, str]:
    path = root / "meta" / "tasks.jsonl"
    out: dict[int, str] = {}
    for i, row in enumerate(_jsonl(path)):
        index = _count(row.get("task_index"), f"{path}: line {i + 1}: field 'task_index'", required=True)
        if not isinstance(row.get("task"), str):
            raise PipelineError(
                f"{path}: line {i + 1}: field 'task': expected a string, got {row.get('task')!r}"
            )
        out[int(index or 0)] = row["task"]
    return out


def _v30_tasks(root: Path) -> dict[int, str]:
    """``meta/tasks.parquet``: the task string is the pandas index (named ``task`` or unnamed)."""
    path = root / "meta" / "tasks.parquet"
    table = _parquet(path)
    names = [n for n in ("task", "__index_level_0__") if n in table.column_names]
    if "task_index" not in table.column_names or not names:
        raise PipelineError(f"{path}: expected a 'task_index' column and the task strings as index")
    idx, text = table.column("task_index").to_pylist(), table.column(names[0]).to_pylist()
    return {int(i): str(t) for i, t in zip(idx, text)}


def _video_keys(info: Mapping[str, Any]) -> list[str]:
    return [k for k, ft in info["features"].items() if isinstance(ft, dict) and ft.get("dtype") == "video"]


def _v21_episodes(root: Path, info: Mapping[str, Any]) -> list[EpisodeRef]:
    chunks = int(info.get("chunks_size") or 1000)
    data_t = info.get("data_path") or V21_DATA_PATH
    video_t = info.get("video_path") or V21_VIDEO_PATH
    out = []
    path = root / "meta" / "episodes.jsonl"
    for i, row in enumerate(_jsonl(path)):
        where = f"{path}: line {i + 1}: field"
        ep = _count(row.get("episode_index"), f"{where} 'episode_index'", required=True)
        assert ep is not None
        fmt = {"episode_chunk": ep // chunks, "episode_index": ep}
        videos = {k: VideoRef(root / video_t.format(video_key=k, **fmt)) for k in _video_keys(info)}
        tasks = tuple(str(t) for t in _tasks(row.get("tasks"), f"{where} 'tasks'"))
        length = _count(row.get("length"), f"{where} 'length'")
        out.append(EpisodeRef(ep, length, tasks, root / data_t.format(**fmt), videos))
    return out


def _tasks(value: Any, where: str) -> list[Any]:
    if value is None:
        return []
    if not isinstance(value, list):
        raise PipelineError(f"{where}: expected a list of task strings, got {value!r}")
    return value


def _v30_episodes(root: Path, info: Mapping[str, Any]) -> list[EpisodeRef]:
    data_t = info.get("data_path") or V30_DATA_PATH
    video_t = info.get("video_path") or V30_VIDEO_PATH
    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise PipelineError(
            f"{root / 'meta' / 'episodes'}: no episode metadata files (chunk-*/file-*.parquet)"
        )
    out = []
    for path in files:
        cols = [c for c in _parquet(path).column_names if not c.startswith("stats/")]
        for row in _parquet(path, cols).to_pylist():
            try:
                data = data_t.format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
                videos = {
                    k: VideoRef(
                        root
                        / video_t.format(
                            video_key=k,
                            chunk_index=row[f"videos/{k}/chunk_index"],
                            file_index=row[f"videos/{k}/file_index"],
                        ),
                        float(row[f"videos/{k}/from_timestamp"]),
                    )
                    for k in _video_keys(info)
                }
                ep = int(row["episode_index"])
            except (KeyError, TypeError, ValueError) as exc:
                raise PipelineError(
                    f"{path}: episode row {row.get('episode_index')!r}: field {exc}"
                ) from None
            tasks = tuple(str(t) for t in row.get("tasks") or ())
            length = _count(row.get("length"), f"{path}: episode {ep}: field 'length'")
            out.append(EpisodeRef(ep, length, tasks, root / data, videos))
    return out


def open_dataset(root: Path) -> Dataset:
    """Read a dataset root's metadata; a malformed metadata file raises naming the file and field."""
    root = Path(root)
    info = _info(root)
    v21 = info["codebase_version"] == "v2.1"
    episodes = _v21_episodes(root, info) if v21 else _v30_episodes(root, info)
    tasks = _v21_tasks(root) if v21 else _v30_tasks(root)
    episodes.sort(key=lambda e: e.index)
    twice = sorted({a.index for a, b in zip(episodes, episodes[1:]) if a.index == b.index})
    if twice:
        raise PipelineError(
            f"{root / 'meta'}: episode_index {twice[0]} is listed twice in the episode metadata"
        )
    return Dataset(
        root, info["codebase_version"], float(info["fps"]), info["features"], tasks, tuple(episodes)
    )


def metadata_files(ds: Dataset) -> list[Path]:
    """The metadata files a reader of ``ds`` depends on (for input checksums)."""
    meta = ds.root / "meta"
    if ds.version == "v2.1":
        return [ds.root / INFO_PATH, meta / "episodes.jsonl", meta / "tasks.jsonl"]
    return [
        ds.root / INFO_PATH,
        meta / "tasks.parquet",
        *sorted((meta / "episodes").glob("chunk-*/file-*.parquet")),
    ]


def episode_rows(ds: Dataset, ep: EpisodeRef, columns: Sequence[str]) -> pa.Table:
    """The episode's rows (``columns`` plus ``frame_index``), in frame order."""
    want = list(dict.fromkeys([*columns, "episode_index", "frame_index"]))
    table = _parquet(ep.data_file, want)
    table = table.filter(pc.equal(table.column("episode_index"), ep.index))
    return table.take(pc.sort_indices(table.column("frame_index")))


def array_column(col: pa.ChunkedArray, shape: Sequence[int]) -> np.ndarray:
    """A (nested) list column as a ``(rows, *shape)`` array."""
    arr = col.combine_chunks()
    while (
        pa.types.is_list(arr.type)
        or pa.types.is_fixed_size_list(arr.type)
        or pa.types.is_large_list(arr.type)
    ):
        arr = arr.flatten()
    values = arr.to_numpy(zero_copy_only=False)
    try:
        return values.reshape((len(col), *[int(s) for s in shape]))
    except ValueError:
        raise PipelineError(
            f"expected rows of shape {list(shape)}, got {values.size} values in {len(col)} rows"
        ) from None


def _import(module: str, what: str) -> Any:
    """A decoding library, or a :class:`SetupError` (the environment's fault, never an episode's)."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise SetupError(f"lerobot: {what} needs {module}, which does not import here ({exc})") from None


def check_decoders(kinds: set[str], decoder: Decoder) -> None:
    """Refuse up front a decoder the frames need but this environment lacks: ``image`` features need
    OpenCV; ``video`` features OpenCV (``opencv``), PyAV (``pyav``) or either (``auto``)."""
    if "image" in kinds:
        _import("cv2", "decoding image features")
    if "video" not in kinds:
        return
    if decoder == "auto":
        try:
            _import("cv2", "decoding video")
        except SetupError:
            _import("av", "decoding video (lerobot.decoder 'auto': OpenCV or PyAV)")
    else:
        _import("cv2" if decoder == "opencv" else "av", f"lerobot.decoder {decoder!r}")


def decode_image(data: bytes) -> np.ndarray:
    """PNG / JPEG / TIFF bytes as an array (RGB for colour, the stored depth for 8/16-bit grey)."""
    cv2 = _import("cv2", "decoding image features")

    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise PipelineError("image bytes are not a decodable PNG / JPEG / TIFF")
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[:, :, :3]
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 else img


def image_column(ds: Dataset, col: pa.ChunkedArray) -> Iterator[np.ndarray]:
    """Decode an ``image`` feature's ``{bytes, path}`` structs row by row."""
    for i, cell in enumerate(col.to_pylist()):
        if not isinstance(cell, dict) or not (cell.get("bytes") or cell.get("path")):
            raise PipelineError(f"row {i}: image cell has neither bytes nor a path")
        data = cell.get("bytes")
        if not data:
            path = ds.root / str(cell["path"])
            if not path.is_file():
                raise PipelineError(f"row {i}: image file {path} not found")
            data = path.read_bytes()
        try:
            image = decode_image(data)
        except PipelineError as exc:
            raise PipelineError(f"row {i}: {exc}") from None
        yield image


def _opencv_frames(path: Path, start: int) -> Iterator[np.ndarray] | None:
    """Frames from ``start`` on through OpenCV, or None when OpenCV cannot open or read the file."""
    cv2 = _import("cv2", "decoding video")

    cap = cv2.VideoCapture(str(path))
    for _ in range(start if cap.isOpened() else 0):
        cap.grab()
    ok, frame = cap.read() if cap.isOpened() else (False, None)
    if not ok:
        cap.release()
        return None

    def frames() -> Iterator[np.ndarray]:
        nonlocal ok, frame
        try:
            while ok:
                yield cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
                ok, frame = cap.read()
        finally:
            cap.release()

    return frames()


def _pyav_frames(path: Path, start: int) -> Iterator[np.ndarray]:
    av = _import("av", "decoding video")

    with av.open(str(path)) as container:
        for i, frame in enumerate(container.decode(video=0)):
            if i >= start:
                yield frame.to_ndarray(format="rgb24")


def video_frames(ref: VideoRef, fps: float, count: int, decoder: Decoder = "auto") -> Iterator[np.ndarray]:
    """``count`` RGB frames of an episode from its video segment, one at a time: decoded in order from
    the file start, frame ``round(from_s * fps)`` first (no seeking: exact for every codec and container).

    ``auto`` uses OpenCV and falls back to PyAV when OpenCV cannot open or read the file (docs/convert.md
    says which codecs each decodes here)."""
    if not ref.path.is_file():
        raise PipelineError(f"{ref.path}: video file not found")
    start = int(round(ref.from_s * fps))
    stream = _opencv_frames(ref.path, start) if decoder in ("auto", "opencv") else None
    if stream is None and decoder == "opencv":
        raise PipelineError(f"{ref.path}: OpenCV cannot read this video from frame {start}")
    if stream is None:
        stream = _pyav_frames(ref.path, start)
    n = 0
    for frame in stream:
        if n == count:
            break
        yield frame
        n += 1
    if n < count:
        raise PipelineError(f"{ref.path}: {n} frames decoded from frame {start}, expected {count}")


# --- writing -----------------------------------------------------------------------------------------


@dataclass
class EpisodeData:
    """One episode to write: per-feature arrays with one row per frame, and its task string."""

    task: str
    columns: dict[str, np.ndarray]


def encode_image(img: np.ndarray, ext: str = ".png") -> bytes:
    """RGB uint8 or single-channel uint8 / uint16 as PNG (lossless) or another cv2 format."""
    import cv2

    data = cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if img.ndim == 3 else img
    ok, buf = cv2.imencode(ext, data)
    if not ok:
        raise PipelineError(f"cannot encode a {img.dtype} {img.shape} image as {ext}")
    return buf.tobytes()


def write_video(path: Path, frames: np.ndarray, fps: float, fourcc: str = "mp4v") -> None:
    """RGB frames as an MP4 through OpenCV's writer (``mp4v``: the codec every OpenCV build encodes)."""
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames.shape[1:3]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (w, h))
    if not writer.isOpened():
        raise PipelineError(f"{path}: OpenCV cannot write {fourcc} video")
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()


def _feature_entry(arr: np.ndarray, kind: str, fps: float) -> dict[str, Any]:
    shape = list(arr.shape[1:]) or [1]
    dtype = kind if kind in ("image", "video") else str(arr.dtype)
    entry: dict[str, Any] = {"dtype": dtype, "shape": shape, "names": None}
    if kind == "video":
        entry["info"] = {"video.fps": fps, "video.codec": "mp4v"}
    return entry


def _column(arr: np.ndarray, kind: str) -> pa.Array:
    if kind == "image":
        struct = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
        return pa.array([{"bytes": encode_image(a), "path": None} for a in arr], struct)
    if arr.ndim == 1:
        return pa.array(arr)
    flat = pa.array(arr.reshape(len(arr), -1).ravel())
    return pa.FixedSizeListArray.from_arrays(flat, int(np.prod(arr.shape[1:])))


def _rows(
    ep: EpisodeData, index: int, first: int, task_index: int, kinds: Mapping[str, str], fps: float
) -> pa.Table:
    n = len(next(iter(ep.columns.values())))
    cols = {k: _column(v, kinds[k]) for k, v in ep.columns.items() if kinds[k] != "video"}
    cols.update(
        timestamp=pa.array(np.arange(n, dtype=np.float32) / np.float32(fps)),
        frame_index=pa.array(np.arange(n, dtype=np.int64)),
        episode_index=pa.array(np.full(n, index, dtype=np.int64)),
        index=pa.array(np.arange(first, first + n, dtype=np.int64)),
        task_index=pa.array(np.full(n, task_index, dtype=np.int64)),
    )
    return pa.table(cols)


def write_dataset(
    root: Path,
    episodes: Sequence[EpisodeData],
    *,
    version: str = "v3.0",
    fps: float = 30.0,
    kinds: Mapping[str, str] | None = None,
    episodes_per_file: int = 0,
) -> Path:
    """Write ``episodes`` as a LeRobot dataset root; ``kinds`` names each column's storage (``image``,
    ``video`` or ``array``, the default). v3.0 packs ``episodes_per_file`` episodes per data / video file
    (0: all in one)."""
    if version not in VERSIONS:
        raise PipelineError(f"version: expected one of {VERSIONS}, got {version!r}")
    root = Path(root)
    keys = list(episodes[0].columns) if episodes else []
    kinds = {k: (kinds or {}).get(k, "array") for k in keys}
    tasks = list(dict.fromkeys(ep.task for ep in episodes))
    features = {k: _feature_entry(episodes[0].columns[k], kinds[k], fps) for k in keys}
    for name in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        features[name] = {"dtype": "float32" if name == "timestamp" else "int64", "shape": [1], "names": None}
    writer = _write_v21 if version == "v2.1" else _write_v30
    total = writer(root, episodes, tasks, kinds, fps, episodes_per_file or max(len(episodes), 1))
    info = {
        "codebase_version": version,
        "robot_type": "unknown",
        "total_episodes": len(episodes),
        "total_frames": total,
        "total_tasks": len(tasks),
        "chunks_size": 1000,
        "fps": fps,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": V21_DATA_PATH if version == "v2.1" else V30_DATA_PATH,
        "video_path": (V21_VIDEO_PATH if version == "v2.1" else V30_VIDEO_PATH)
        if "video" in kinds.values()
        else None,
        "features": features,
    }
    (root / "meta").mkdir(parents=True, exist_ok=True)
    (root / INFO_PATH).write_text(json.dumps(info, indent=4), encoding="utf-8")
    return root


def _write_v21(
    root: Path,
    episodes: Sequence[EpisodeData],
    tasks: list[str],
    kinds: Mapping[str, str],
    fps: float,
    _: int,
) -> int:
    first = 0
    meta = root / "meta"
    meta.mkdir(parents=True, exist_ok=True)
    lines = []
    for i, ep in enumerate(episodes):
        fmt = {"episode_chunk": i // 1000, "episode_index": i}
        path = root / V21_DATA_PATH.format(**fmt)
        path.parent.mkdir(parents=True, exist_ok=True)
        table = _rows(ep, i, first, tasks.index(ep.task), kinds, fps)
        pq.write_table(table, path)
        for k in (k for k, v in kinds.items() if v == "video"):
            write_video(root / V21_VIDEO_PATH.format(video_key=k, **fmt), ep.columns[k], fps)
        lines.append(json.dumps({"episode_index": i, "tasks": [ep.task], "length": table.num_rows}))
        first += table.num_rows
    (meta / "episodes.jsonl").write_text("\n".join(lines) + "\n", encoding="utf-8")
    tasks_lines = [json.dumps({"task_index": t, "task": task}) for t, task in enumerate(tasks)]
    (meta / "tasks.jsonl").write_text("\n".join(tasks_lines) + "\n", encoding="utf-8")
    return first


_TASKS_PANDAS = {
    "index_columns": ["task"],
    "column_indexes": [],
    "columns": [
        {
            "name": "task_index",
            "field_name": "task_index",
            "pandas_type": "int64",
            "numpy_type": "int64",
            "metadata": None,
        },
        {
            "name": "task",
            "field_name": "task",
            "pandas_type": "unicode",
            "numpy_type": "object",
            "metadata": None,
        },
    ],
    "creator": {"library": "pyarrow"},
    "pandas_version": "2.0.0",
}
"""``meta/tasks.parquet`` as LeRobot's ``pandas.DataFrame({"task_index": ...}, index=pd.Index(tasks,
name="task"))`` writes it: pandas readers get the task strings back as the index."""


def _write_v30(
    root: Path,
    episodes: Sequence[EpisodeData],
    tasks: list[str],
    kinds: Mapping[str, str],
    fps: float,
    per_file: int,
) -> int:
    first = 0
    rows: list[dict[str, Any]] = []
    videos = [k for k, v in kinds.items() if v == "video"]
    for f in range(0, len(episodes), per_file):
        group = list(enumerate(episodes))[f : f + per_file]
        fidx = f // per_file
        tables, offsets = [], {k: 0 for k in videos}
        for i, ep in group:
            table = _rows(ep, i, first, tasks.index(ep.task), kinds, fps)
            tables.append(table)
            row: dict[str, Any] = {"episode_index": i, "tasks": [ep.task], "length": table.num_rows}
            row.update({"data/chunk_index": 0, "data/file_index": fidx})
            row.update({"dataset_from_index": first, "dataset_to_index": first + table.num_rows})
            for k in videos:
                row.update({f"videos/{k}/chunk_index": 0, f"videos/{k}/file_index": fidx})
                row[f"videos/{k}/from_timestamp"] = offsets[k] / fps
                offsets[k] += table.num_rows
                row[f"videos/{k}/to_timestamp"] = offsets[k] / fps
            rows.append(row)
            first += table.num_rows
        path = root / V30_DATA_PATH.format(chunk_index=0, file_index=fidx)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.concat_tables(tables), path)
        for k in videos:
            frames = np.concatenate([ep.columns[k] for _, ep in group])
            write_video(
                root / V30_VIDEO_PATH.format(video_key=k, chunk_index=0, file_index=fidx), frames, fps
            )
    meta = root / V30_EPISODES_PATH.format(chunk_index=0, file_index=0)
    meta.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), meta)
    tasks_table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": tasks})
    pq.write_table(
        tasks_table.replace_schema_metadata({"pandas": json.dumps(_TASKS_PANDAS)}),
        root / "meta" / "tasks.parquet",
    )
    return first
