"""Grid extraction: per-cell depth, semantic category and colour name for n x n grids of a frame.

Rules (docs/observation.md): cell (i, j) of an n-grid covers rows ``[i*H//n, (i+1)*H//n)`` and columns
``[j*W//n, (j+1)*W//n)``.

- depth: mean of the valid pixels (finite and > 0), accumulated in float64 and rounded to float32;
  a cell without a valid pixel is ``0.0``.
- semantic: the category id with the largest pixel area; ids outside the id -> name table count as one
  ``unknown`` category that ranks after every table id; ties go to the lowest id.
- colour: every pixel is named through the colour table (RGB -> HSV -> name); the most frequent name
  wins; ties go to the name that comes first in the table's order.

:func:`extract_grids` computes all resolutions in one pass over the pixels: it histograms the pixels on
the L x L common refinement (L = lcm of the resolutions; the boundary ``i*H//n`` of every n-grid equals
the refinement boundary ``(i*L/n)*H//L``), then sums refinement cells into each grid.
:func:`extract_grids_reference` is the straightforward per-grid, per-cell version it is tested against.
"""

from __future__ import annotations

import functools
import math
import sys
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.colors import DEFAULT_COLOR_TABLE, ColorTable
from solnav.pipeline.obs.semantics import UNKNOWN_CATEGORY

DEFAULT_RESOLUTIONS = (6, 4, 2)


@dataclass
class Grid:
    """One n x n grid: ``depth`` float32, ``semantic`` and ``color`` object arrays of str."""

    depth: np.ndarray
    semantic: np.ndarray
    color: np.ndarray

    def __post_init__(self) -> None:
        self.depth = np.asarray(self.depth, dtype=np.float32)
        self.semantic = np.asarray(self.semantic, dtype=object)
        self.color = np.asarray(self.color, dtype=object)
        n = self.depth.shape[0] if self.depth.ndim == 2 else -1
        for name in ("depth", "semantic", "color"):
            arr = getattr(self, name)
            if arr.ndim != 2 or arr.shape != (n, n) or n < 1:
                raise PipelineError(
                    f"grid: field {name!r}: expected an n x n array matching depth, got shape {arr.shape}"
                )
        for name in ("semantic", "color"):
            for v in getattr(self, name).flat:
                if not isinstance(v, str):
                    raise PipelineError(f"grid: field {name!r}: expected strings, got {v!r}")

    @classmethod
    def _unchecked(cls, depth: np.ndarray, semantic: np.ndarray, color: np.ndarray) -> Grid:
        """A grid from arrays the extractor built itself (already the right shapes and types)."""
        grid = object.__new__(cls)
        grid.depth, grid.semantic, grid.color = depth, semantic, color
        return grid

    @property
    def n(self) -> int:
        return int(self.depth.shape[0])

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Grid):
            return NotImplemented
        return (
            self.depth.shape == other.depth.shape
            and bool(np.array_equal(self.depth, other.depth))
            and bool(np.array_equal(self.semantic, other.semantic))
            and bool(np.array_equal(self.color, other.color))
        )


Frame = dict[int, Grid]
"""One frame's grids, resolution -> grid."""


def _check_resolutions(resolutions: Sequence[int], h: int, w: int) -> tuple[int, ...]:
    try:
        res = tuple(int(n) for n in resolutions)
    except (TypeError, ValueError):
        raise PipelineError(f"resolutions: expected positive integers, got {resolutions!r}") from None
    if not res or any(n < 1 for n in res) or len(set(res)) != len(res):
        raise PipelineError(f"resolutions: expected distinct positive integers, got {resolutions!r}")
    if max(res) > min(h, w):
        raise PipelineError(f"resolutions: {max(res)} cells exceed the {h}x{w} frame (a cell would be empty)")
    return res


def _check_inputs(
    rgb: Any, depth: Any, semantic: Any, semantic_table: Any
) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[str, ...]]:
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise PipelineError(f"rgb: expected uint8 HxWx3, got {_describe(rgb)}")
    h, w = rgb.shape[:2]
    if h == 0 or w == 0:
        raise PipelineError(f"rgb: empty frame {rgb.shape}")
    if not isinstance(depth, np.ndarray) or depth.dtype != np.float32 or depth.shape != (h, w):
        raise PipelineError(f"depth: expected float32 {h}x{w} (metres), got {_describe(depth)}")
    if (
        not isinstance(semantic, np.ndarray)
        or semantic.dtype.kind not in "iu"  # signed / unsigned integers (np.issubdtype is 8x slower)
        or semantic.shape != (h, w)
    ):
        raise PipelineError(f"semantic: expected integer {h}x{w} category ids, got {_describe(semantic)}")
    if isinstance(semantic_table, np.ndarray) and semantic_table.ndim == 1:
        semantic_table = semantic_table.tolist()
    if isinstance(semantic_table, str | bytes) or not isinstance(semantic_table, Sequence):
        got = type(semantic_table).__name__
        raise PipelineError(f"semantic_table: expected a sequence of names, got {got}")
    table = tuple(semantic_table)
    if not all(isinstance(s, str) for s in table):
        raise PipelineError("semantic_table: every entry must be a str (the category name)")
    return rgb, depth, semantic, table


def _describe(x: Any) -> str:
    if isinstance(x, np.ndarray):
        return f"{x.dtype} array of shape {x.shape}"
    return type(x).__name__


def _semantic_codes(semantic: np.ndarray, k: int) -> np.ndarray:
    """Category ids with every id outside ``[0, k)`` mapped to ``k`` (the one ``unknown`` category)."""
    s = semantic.astype(np.int64)
    return np.where((s >= 0) & (s < k), s, k)


def _semantic_name(table: tuple[str, ...], code: int) -> str:
    return table[code] if code < len(table) else UNKNOWN_CATEGORY


def extract_grids_reference(
    rgb: np.ndarray,
    depth: np.ndarray,
    semantic: np.ndarray,
    semantic_table: Sequence[str],
    resolutions: Sequence[int] = DEFAULT_RESOLUTIONS,
    color_table: ColorTable | None = None,
) -> Frame:
    """The straightforward extractor: for each grid and each cell, compute the three fields directly."""
    rgb, depth, semantic, table = _check_inputs(rgb, depth, semantic, semantic_table)
    h, w = depth.shape
    res = _check_resolutions(resolutions, h, w)
    ct = color_table or DEFAULT_COLOR_TABLE
    k = len(table)
    frame: Frame = {}
    for n in res:
        d = np.zeros((n, n), dtype=np.float32)
        sem = np.empty((n, n), dtype=object)
        col = np.empty((n, n), dtype=object)
        for i in range(n):
            r0, r1 = i * h // n, (i + 1) * h // n
            for j in range(n):
                c0, c1 = j * w // n, (j + 1) * w // n
                cell = depth[r0:r1, c0:c1].astype(np.float64)
                valid = cell[np.isfinite(cell) & (cell > 0)]
                d[i, j] = np.float32(valid.sum() / valid.size) if valid.size else np.float32(0.0)
                codes = _semantic_codes(semantic[r0:r1, c0:c1], k).ravel()
                sem[i, j] = _semantic_name(table, int(np.argmax(np.bincount(codes, minlength=k + 1))))
                names = ct.name_indices_reference(rgb[r0:r1, c0:c1]).ravel()
                col[i, j] = ct.names[int(np.argmax(np.bincount(names, minlength=len(ct.names))))]
        frame[n] = Grid(d, sem, col)
    return frame


def extract_grids(
    rgb: np.ndarray,
    depth: np.ndarray,
    semantic: np.ndarray,
    semantic_table: Sequence[str],
    resolutions: Sequence[int] = DEFAULT_RESOLUTIONS,
    color_table: ColorTable | None = None,
) -> Frame:
    """All resolutions from one pass over the pixels (histograms on the common refinement)."""
    rgb, depth, semantic, table = _check_inputs(rgb, depth, semantic, semantic_table)
    h, w = depth.shape
    res = _check_resolutions(resolutions, h, w)
    ct = color_table or DEFAULT_COLOR_TABLE
    big, rowbin, colstart, res_arr = _plan(h, w, res)
    rgb, depth = np.ascontiguousarray(rgb), np.ascontiguousarray(depth)
    # Two kernel specialisations (int32, int64) instead of one per integer dtype and byte order.
    semantic = np.ascontiguousarray(semantic if semantic.dtype == np.int32 else semantic.astype(np.int64))
    total = int(sum(n * n for n in res))
    dmean = np.empty(total, dtype=np.float32)
    scode = np.empty(total, dtype=np.int64)
    ccode = np.empty(total, dtype=np.int64)
    from solnav.pipeline.obs import _kernels  # numba: compiled on first use, not on every import

    _kernels.one_pass(
        rgb, _words(rgb), depth, semantic, ct.lut, rowbin, colstart, big, len(table), len(ct.names),
        res_arr, dmean, scode, ccode,
    )  # fmt: skip
    # One fancy index per field; every grid gets non-overlapping views (scode == len(table) indexes the
    # trailing 'unknown' of the semantic names).
    sem, col = _name_arrays(table)[scode], _name_arrays(ct.names)[ccode]
    frame: Frame = {}
    o = 0
    for n in res:
        sl = slice(o, o + n * n)
        frame[n] = Grid._unchecked(dmean[sl].reshape(n, n), sem[sl].reshape(n, n), col[sl].reshape(n, n))
        o += n * n
    return frame


_NO_WORDS = np.empty(0, dtype=np.uint32)


def _words(rgb: np.ndarray) -> np.ndarray:
    """The RGB bytes as little-endian uint32 words for the kernel's 4-pixel path, or an empty array
    (byte path) when W is not a multiple of 4, the buffer is not 4-byte aligned or the host is big-endian."""
    if rgb.shape[1] % 4 or sys.byteorder != "little":
        return _NO_WORDS
    words = rgb.reshape(-1).view(np.uint32)
    return words if words.flags.aligned else _NO_WORDS  # (cheaper than reading rgb.ctypes.data)


@functools.lru_cache(maxsize=64)
def _name_arrays(names: tuple[str, ...]) -> np.ndarray:
    """Names as an object array plus a trailing ``unknown`` (code len(names)), for fancy indexing."""
    return np.array([*names, UNKNOWN_CATEGORY], dtype=object)


@functools.lru_cache(maxsize=64)
def _plan(h: int, w: int, res: tuple[int, ...]) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """The refinement for a frame size: L, refinement row of every pixel row, first column of every
    refinement column, the resolutions as an array (cached: convert sees one frame size)."""
    big = math.lcm(*res)  # may exceed h or w: the refinement then has empty rows / columns, still exact
    row_bounds = np.arange(big + 1) * h // big
    rowbin = (np.searchsorted(row_bounds, np.arange(h), side="right") - 1).astype(np.int64)
    colstart = (np.arange(big + 1) * w // big).astype(np.int64)
    return big, rowbin, colstart, np.array(res, dtype=np.int64)


def _majority(values: list[str]) -> str:
    """Most frequent value; ties go to the value seen first (row-major), as ``Counter.most_common``."""
    return Counter(values).most_common(1)[0][0]


def downsample_grid(grid: Grid, n: int) -> Grid:
    """The reference code's history path: an n-grid from a finer stored grid (e.g. 6x6 -> 2x2).

    Target cell d covers source cells ``[int(d*src/n), int((d+1)*src/n))`` on each axis; depth is the
    plain mean of those cells' depths, semantic and colour the majority vote (ties: first seen), as
    ``downsample_grid`` in DaojiePENG/sol-nav ``sol_nav/utils/text_builder.py`` does.
    """
    if not isinstance(grid, Grid):
        raise PipelineError(f"downsample_grid: expected a Grid, got {type(grid).__name__}")
    src = grid.n
    if not isinstance(n, int) or n < 1 or n > src:
        raise PipelineError(f"downsample_grid: target resolution {n!r} must be an int in [1, {src}]")
    if n == src:
        return Grid(grid.depth.copy(), grid.semantic.copy(), grid.color.copy())
    d = np.zeros((n, n), dtype=np.float32)
    sem = np.empty((n, n), dtype=object)
    col = np.empty((n, n), dtype=object)
    for i in range(n):
        r0, r1 = int(i * src / n), int((i + 1) * src / n)
        for j in range(n):
            c0, c1 = int(j * src / n), int((j + 1) * src / n)
            d[i, j] = np.float32(grid.depth[r0:r1, c0:c1].astype(np.float64).mean())
            sem[i, j] = _majority(list(grid.semantic[r0:r1, c0:c1].ravel()))
            col[i, j] = _majority(list(grid.color[r0:r1, c0:c1].ravel()))
    return Grid(d, sem, col)


def grid_to_json(grid: Grid) -> dict[str, list[list[Any]]]:
    """``{"depth": [[float]], "semantic": [[str]], "color": [[str]]}`` (float32 values, exactly)."""
    return {
        "depth": [[float(x) for x in row] for row in grid.depth],
        "semantic": [list(row) for row in grid.semantic],
        "color": [list(row) for row in grid.color],
    }


def grid_from_json(doc: Any, where: str = "grid") -> Grid:
    """Inverse of :func:`grid_to_json`, naming the field that is wrong."""
    if not isinstance(doc, Mapping):
        raise PipelineError(f"{where}: expected an object with depth / semantic / color")
    missing = [k for k in ("depth", "semantic", "color") if k not in doc]
    if missing:
        raise PipelineError(f"{where}: missing field(s) {missing}")
    try:
        depth = np.array(doc["depth"], dtype=np.float32)
    except (TypeError, ValueError):
        raise PipelineError(f"{where}: field 'depth': expected an n x n array of numbers") from None
    arrays = {}
    for key in ("semantic", "color"):
        rows = doc[key]
        if not isinstance(rows, list) or not all(isinstance(r, list) for r in rows):
            raise PipelineError(f"{where}: field {key!r}: expected an n x n array of strings")
        if len({len(r) for r in rows}) > 1:
            raise PipelineError(f"{where}: field {key!r}: rows of different lengths")
        arr = np.empty((len(rows), len(rows[0]) if rows else 0), dtype=object)
        for i, r in enumerate(rows):
            for j, v in enumerate(r):
                arr[i, j] = v
        arrays[key] = arr
    try:
        return Grid(depth, arrays["semantic"], arrays["color"])
    except PipelineError as exc:
        raise PipelineError(f"{where}: {exc}") from None


def frame_to_json(frame: Frame) -> dict[str, dict[str, list[list[Any]]]]:
    """``{"<n>": grid_to_json(grid)}`` (JSON object keys are strings)."""
    return {str(n): grid_to_json(g) for n, g in sorted(frame.items(), reverse=True)}


def frame_from_json(doc: Any, where: str = "frame") -> Frame:
    """Inverse of :func:`frame_to_json`; keys must be the resolutions as decimal strings."""
    if not isinstance(doc, Mapping) or not doc:
        raise PipelineError(f"{where}: expected a non-empty object resolution -> grid")
    frame: Frame = {}
    for key, value in doc.items():
        try:
            n = int(key)
        except (TypeError, ValueError):
            raise PipelineError(f"{where}: key {key!r} is not a resolution (an integer)") from None
        grid = grid_from_json(value, f"{where}: grid {key}")
        if grid.n != n:
            raise PipelineError(f"{where}: grid {key} is {grid.n}x{grid.n}, not {n}x{n}")
        frame[n] = grid
    return frame
