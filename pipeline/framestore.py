"""Frames by ``(frames_key, step)``: the decoded side of a corpus's ``frames/`` shards (the corpus
reader, :mod:`solnav.pipeline.corpus`, hands them out; training and augment read grids through it)."""

from __future__ import annotations

import re
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from solnav.pipeline.errors import PipelineError, naming
from solnav.pipeline.obs.grids import Frame, Grid
from solnav.pipeline.shards import frames_schema, open_shard, read_table, validate_schema


def frame_resolutions(schema: pa.Schema) -> list[int]:
    """The grid resolutions a frames shard holds (its ``depth_{n}`` columns)."""
    return sorted(int(c.split("_")[1]) for c in schema.names if re.fullmatch(r"depth_\d+", c))


@dataclass
class _Shard:
    """One decoded frames shard: row index by (frames_key, step), grids as arrays, labels as codes."""

    index: dict[tuple[str, int], int]
    depth: dict[int, np.ndarray]
    codes: dict[tuple[str, int], np.ndarray]
    action: np.ndarray


class FrameStore:
    """Frames by ``(frames_key, step)`` over some frames shards, decoded a shard at a time.

    An index ``frames_key -> shard`` (one column per shard) is read up front, so samples whose trajectories
    live in another tool's differently cut frames shards are still found. Decoded shards keep labels as
    integer codes into one vocabulary; ``max_shards`` bounds how many stay decoded (0: all, what training
    wants; augment keeps two)."""

    def __init__(self, files: Sequence[Path], resolutions: Sequence[int], max_shards: int = 0) -> None:
        self.files = list(files)
        self.resolutions = sorted(set(resolutions))
        self.max_shards = max_shards
        self.key_file: dict[str, int] = {}
        for i, f in enumerate(self.files):
            pf = open_shard(f)
            have = frame_resolutions(pf.schema_arrow)
            missing = [n for n in self.resolutions if n not in have]
            if missing:
                n = missing[0]
                raise PipelineError(
                    f"{f}: the requested prompt needs {n}x{n} grids (columns depth_{n}, semantic_{n}, "
                    f"color_{n}); these frames have resolutions {have}"
                )
            validate_schema(pf.schema_arrow, frames_schema(self.resolutions), f)
            keys = read_table(f, columns=["frames_key"]).column("frames_key").unique().to_pylist()
            for k in keys:
                self.key_file.setdefault(k, i)
        self._lookup: dict[str, int] = {}
        self._vocab = np.asarray([], dtype=object)
        self._shards: OrderedDict[int, _Shard] = OrderedDict()

    def _shard(self, key: str) -> tuple[_Shard, int]:
        i = self.key_file.get(key)
        if i is None:
            raise PipelineError(f"frames: frames_key {key!r} is in no frames shard")
        if i not in self._shards:
            self._shards[i] = self._decode(self.files[i])
            while self.max_shards and len(self._shards) > self.max_shards:
                self._shards.popitem(last=False)
        self._shards.move_to_end(i)
        return self._shards[i], i

    def _decode(self, path: Path) -> _Shard:
        cols = ["frames_key", "step", "action"] + [
            f"{k}_{n}" for n in self.resolutions for k in ("depth", "semantic", "color")
        ]
        pf = open_shard(path)
        index: dict[tuple[str, int], int] = {}
        depth: dict[int, list[np.ndarray]] = {n: [] for n in self.resolutions}
        codes: dict[tuple[str, int], list[np.ndarray]] = {}
        taken: list[np.ndarray] = []
        rows = 0
        # Row group by row group: pyarrow cannot read a whole multi-group file whose grids are stored as
        # list<dictionary<string>> (another writer's choice) into one table.
        for g in range(pf.metadata.num_row_groups):
            with naming(path, "read"):
                table = pf.read_row_group(g, columns=cols)
            for r, (k, s) in enumerate(
                zip(table.column("frames_key").to_pylist(), table.column("step").to_pylist(), strict=True)
            ):
                index[(k, int(s))] = rows + r
            taken.append(table.column("action").to_numpy(zero_copy_only=False).astype(np.int64))
            for n in self.resolutions:
                depth[n].append(self._depth(table, n, path))
                for kind in ("semantic", "color"):
                    codes.setdefault((kind, n), []).append(self._codes(table, kind, n, path))
            rows += table.num_rows
        return _Shard(
            index,
            {n: np.concatenate(v) if v else np.zeros((0, n, n), np.float32) for n, v in depth.items()},
            {k: np.concatenate(v) for k, v in codes.items()},
            np.concatenate(taken) if taken else np.zeros(0, np.int64),
        )

    @staticmethod
    def _depth(table: pa.Table, n: int, path: Path) -> np.ndarray:
        d = pc.list_flatten(table.column(f"depth_{n}")).to_numpy(zero_copy_only=False)
        if d.size != table.num_rows * n * n:
            raise PipelineError(f"{path}: column 'depth_{n}': expected {n * n} values per frame")
        return d.astype(np.float32).reshape(-1, n, n)

    def _codes(self, table: pa.Table, kind: str, n: int, path: Path) -> np.ndarray:
        flat = pc.list_flatten(table.column(f"{kind}_{n}")).combine_chunks()
        if pa.types.is_dictionary(flat.type):
            flat = flat.cast(pa.string())
        if flat.null_count:
            raise PipelineError(f"{path}: column '{kind}_{n}': null label")
        enc = pc.dictionary_encode(flat)
        local = [self._code(v) for v in enc.dictionary.to_pylist()]
        idx = np.asarray(local, dtype=np.int32)[enc.indices.to_numpy(zero_copy_only=False)]
        if idx.size != table.num_rows * n * n:
            raise PipelineError(f"{path}: column '{kind}_{n}': expected {n * n} values per frame")
        return idx.reshape(-1, n, n)

    def _code(self, label: str) -> int:
        code = self._lookup.get(label)
        if code is None:
            code = self._lookup[label] = len(self._lookup)
            self._vocab = np.asarray(list(self._lookup), dtype=object)
        return code

    def _row(self, key: str, step: int) -> tuple[_Shard, int]:
        shard, i = self._shard(key)
        try:
            return shard, shard.index[(key, int(step))]
        except KeyError:
            raise PipelineError(f"{self.files[i]}: no frame for frames_key {key!r} step {step}") from None

    def frame(self, key: str, step: int) -> Frame:
        """The grids of one frame, as the prompt renderer takes them."""
        shard, row = self._row(key, step)
        return {
            n: Grid(
                shard.depth[n][row],
                self._vocab[shard.codes[("semantic", n)][row]],
                self._vocab[shard.codes[("color", n)][row]],
            )
            for n in self.resolutions
        }

    def actions(self, key: str, steps: Sequence[int]) -> list[int]:
        """The SOL-Nav actions taken at ``steps`` of trajectory ``key``."""
        out = []
        for s in steps:
            shard, row = self._row(key, s)
            out.append(int(shard.action[row]))
        return out
