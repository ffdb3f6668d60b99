"""VLN-CE episode metrics (NE, SR, OS, SPL, PL, nDTW, SDTW), one registered class each, and their
summaries, intervals, paired differences and tables (formulas: docs/formats.md).

Every metric is a :class:`Metric` in :data:`METRICS` (:func:`register`); its class cites its definition.
The per-episode records, the summary means and ``ci95``, the paired differences, the tables and the
``episodes.parquet`` columns are all driven by that registry, so a metric cannot be missing from one of
them. Definitions follow habitat-lab v0.1.7 (``habitat/tasks/nav/nav.py``: Success, SPL, DistanceToGoal)
and VLN-CE (``habitat_extensions/measures.py``: PathLength, OracleSuccess, NDTW, SDTW) over positions
``p_0 .. p_T`` (``p_0`` the start, one per executed action, STOP included) and geodesic goal distances
``geo(p_t, g)`` from the simulator (``inf`` where the goal is unreachable).

Q starts at ``p_0``, as in current VLN-CE: its NDTW measure's ``reset_metric`` calls ``update_metric``,
which records the start position (an early VLN-CE commit's ``reset_metric`` only cleared the list, so Q
began after the first action; the two agree whenever the first action is a turn).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, ClassVar, Literal

import numba
import numpy as np
import pyarrow as pa
from scipy.spatial.distance import cdist

from solnav.pipeline.errors import PipelineError

SUCCESS_DISTANCE = 3.0
DtwMethod = Literal["exact", "fastdtw"]


def _as_points(points: Sequence[Sequence[float]] | np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3 or len(arr) == 0:
        raise PipelineError(f"{name}: expected a non-empty list of [x, y, z] points, got shape {arr.shape}")
    return arr


def dedupe_consecutive(points: Sequence[Sequence[float]] | np.ndarray) -> np.ndarray:
    """Drop points equal to their predecessor (turns and STOP add no location), as VLN-CE's gt does."""
    arr = _as_points(points, "positions")
    keep = np.ones(len(arr), dtype=bool)
    keep[1:] = np.any(arr[1:] != arr[:-1], axis=1)
    return arr[keep]


def path_length(points: Sequence[Sequence[float]] | np.ndarray) -> float:
    """Sum of Euclidean distances between consecutive positions (VLN-CE PathLength)."""
    arr = _as_points(points, "positions")
    return float(np.linalg.norm(np.diff(arr, axis=0), axis=1).sum())


@numba.njit(cache=True)
def _dtw_dp(cost: np.ndarray) -> float:  # pragma: no cover - compiled
    # Exact DTW over a precomputed cost matrix. Hand-written because the only DTW installed (fastdtw) is
    # pure Python and O(nm) Python steps per episode; this is the same recurrence, compiled.
    n, m = cost.shape
    acc = np.full((n + 1, m + 1), np.inf)
    acc[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            best = acc[i - 1, j]
            if acc[i, j - 1] < best:
                best = acc[i, j - 1]
            if acc[i - 1, j - 1] < best:
                best = acc[i - 1, j - 1]
            acc[i, j] = cost[i - 1, j - 1] + best
    return acc[n, m]


def dtw_distance(
    query: Sequence[Sequence[float]] | np.ndarray,
    reference: Sequence[Sequence[float]] | np.ndarray,
    method: DtwMethod = "exact",
) -> float:
    """DTW distance with Euclidean point cost: ``exact`` (default) or ``fastdtw`` (VLN-CE's approximation)."""
    q = _as_points(query, "query")
    r = _as_points(reference, "reference")
    if method == "exact":
        return float(_dtw_dp(cdist(q, r)))
    if method == "fastdtw":
        from fastdtw import fastdtw

        return float(fastdtw(q, r, dist=lambda a, b: float(np.linalg.norm(a - b)))[0])
    raise PipelineError(f"eval.dtw: expected 'exact' or 'fastdtw', got {method!r}")


def ndtw(
    query: Sequence[Sequence[float]] | np.ndarray,
    reference: Sequence[Sequence[float]] | np.ndarray,
    success_distance: float = SUCCESS_DISTANCE,
    method: DtwMethod = "exact",
) -> float:
    """Normalised DTW (Ilharco et al. 2019) of the agent path (deduplicated) against the gt locations."""
    q = dedupe_consecutive(query)
    r = _as_points(reference, "reference")
    return float(math.exp(-dtw_distance(q, r, method) / (len(r) * success_distance)))


class EpisodePath:
    """One episode as every metric reads it: positions ``p_0..p_T`` (one per executed action, STOP
    included), their geodesic goal distances, whether STOP was called, the gt ``locations`` (None: no gt
    file), the success radius, the DTW method and SPL's ``d0``. ``ep[key]`` is metric ``key``'s value,
    measured once, so a metric may read another (SPL reads success and path length)."""

    def __init__(
        self,
        positions: np.ndarray,
        goal_distances: np.ndarray,
        stop_called: bool,
        gt_locations: Sequence[Sequence[float]] | None,
        success_distance: float,
        dtw: DtwMethod,
        d0: float,
    ) -> None:
        self.positions, self.goal_distances, self.stop_called = positions, goal_distances, bool(stop_called)
        self.gt_locations = gt_locations if gt_locations is not None and len(gt_locations) > 0 else None
        self.success_distance, self.dtw, self.d0 = success_distance, dtw, d0
        self._values: dict[str, Any] = {}

    def __getitem__(self, key: str) -> Any:
        if key not in self._values:
            self._values[key] = METRICS[key].measure(self)
        return self._values[key]


Interval = Literal["wilson", "bootstrap"]


class Metric:
    """One per-episode metric, the one place that says how it is measured, summarised, given a 95%
    interval, printed and stored. Add one by subclassing, setting the class attributes, implementing
    :meth:`measure` and decorating the class with :func:`register`: the per-episode records, the summary
    means and ``ci95``, the paired differences, the metrics table and the ``episodes.parquet`` columns all
    follow the registry (in registration order, tables in ``table_rank`` / ``paired_rank`` order)."""

    key: ClassVar[str]
    """The record, summary and parquet column name."""
    header: ClassVar[str | None] = None
    """The table column name."""
    scale: ClassVar[float] = 1.0
    """Printed value = value * scale (100: a percentage)."""
    fmt: ClassVar[str] = "{:.2f}"
    table_rank: ClassVar[int | None] = None
    """Position in the metrics table (metrics.md, the CLI); None: not printed."""
    paired_rank: ClassVar[int | None] = None
    """Position in the paired-difference table; None: not printed there."""
    interval: ClassVar[Interval | None] = None
    """``wilson`` for a 0/1 rate, ``bootstrap`` for a real-valued mean; None: no interval and no paired
    difference."""
    summarized: ClassVar[bool] = True
    """Whether the summary has its mean."""
    arrow_type: ClassVar[pa.DataType] = pa.float64()
    """The ``episodes.parquet`` column type."""

    def measure(self, ep: EpisodePath) -> float | int | None:
        """The value of one episode (None: not defined for it)."""
        raise NotImplementedError

    def summary(self, values: Sequence[Any]) -> dict[str, Any]:
        """Summary entries over the episodes' values: the plain mean (VLN-CE's aggregation) of the defined
        ones."""
        vals = [v for v in values if v is not None]
        return {self.key: float(np.mean(vals)) if vals else None}

    def ci95(self, values: Sequence[Any], seed: int) -> list[float] | None:
        """The 95% interval of the summary mean: Wilson for rates, percentile bootstrap otherwise."""
        if self.interval == "wilson":
            return wilson(sum(float(v) for v in values), len(values))
        if self.interval == "bootstrap":
            return bootstrap_mean(values, seed)
        return None


METRICS: dict[str, Metric] = {}
"""The registry: metric key -> metric, in registration order (the record and parquet order)."""


def register(cls: type[Metric]) -> type[Metric]:
    """Class decorator: add a metric to :data:`METRICS` (a key registered twice is refused)."""
    if cls.key in METRICS:
        raise ValueError(f"metric {cls.key!r} is registered twice")
    METRICS[cls.key] = cls()
    return cls


@register
class NavigationError(Metric):
    """NE = ``geo(p_T, g)``, the geodesic distance from the final position to the goal (habitat-lab
    DistanceToGoal; VLN-CE, Krantz et al. 2020); ``inf`` where the goal is unreachable. Its summary mean is
    over the episodes that reach the goal at all, ``unreachable`` counts the others."""

    key, header, table_rank, paired_rank, interval = "ne", "NE", 10, 30, "bootstrap"

    def measure(self, ep: EpisodePath) -> float:
        return float(ep.goal_distances[-1])

    def summary(self, values: Sequence[Any]) -> dict[str, Any]:
        ne = np.array(values, dtype=np.float64)
        finite = np.isfinite(ne)
        return {
            "ne": float(ne[finite].mean()) if finite.any() else math.inf,
            "unreachable": int((~finite).sum()),
        }


@register
class Success(Metric):
    """SR: STOP called **and** NE ``<`` the success radius, 3 m (strict; a timeout never succeeds), as
    habitat-lab's Success and VLN-CE (Krantz et al. 2020)."""

    key, header, scale, fmt, table_rank, paired_rank = "success", "SR", 100.0, "{:.1f}", 30, 10
    interval = "wilson"

    def measure(self, ep: EpisodePath) -> float:
        return float(ep.stop_called and ep["ne"] < ep.success_distance)


@register
class OracleSuccess(Metric):
    """OS: any ``geo(p_t, g) <`` 3 m over t = 0..T, no STOP needed (VLN-CE OracleSuccess)."""

    key, header, scale, fmt, table_rank, paired_rank = "oracle_success", "OS", 100.0, "{:.1f}", 20, 20
    interval = "wilson"

    def measure(self, ep: EpisodePath) -> float:
        return float(np.any(ep.goal_distances < ep.success_distance))


@register
class SPL(Metric):
    """SPL = success * d0 / max(d0, PL) (Anderson et al. 2018, "On Evaluation of Embodied Navigation
    Agents"; habitat-lab SPL). With d0 and PL both zero (start inside the goal, STOP at once) habitat-lab
    would divide by zero; a perfect episode scores 1."""

    key, header, scale, fmt, table_rank, paired_rank = "spl", "SPL", 100.0, "{:.1f}", 40, 40
    interval = "bootstrap"

    def measure(self, ep: EpisodePath) -> float:
        if not ep["success"]:
            return 0.0
        longest = max(ep.d0, ep["path_length"])
        return float(ep.d0 / longest if longest > 0 else 1.0)


@register
class PathLength(Metric):
    """PL: the sum of Euclidean steps between consecutive positions (VLN-CE PathLength), in metres."""

    key, header, table_rank, interval = "path_length", "PL", 50, "bootstrap"

    def measure(self, ep: EpisodePath) -> float:
        return path_length(ep.positions)


@register
class NDTW(Metric):
    """nDTW = exp(-DTW(Q, R) / (len(R) * 3 m)) (Ilharco et al. 2019, "General Evaluation for Instruction
    Conditioned Navigation using Dynamic Time Warping"; VLN-CE NDTW): Q the positions with consecutive
    duplicates dropped, R the gt ``locations``; None without a gt file."""

    key, header, scale, fmt, table_rank, interval = "ndtw", "nDTW", 100.0, "{:.1f}", 60, "bootstrap"

    def measure(self, ep: EpisodePath) -> float | None:
        if ep.gt_locations is None:
            return None
        return ndtw(ep.positions, ep.gt_locations, ep.success_distance, ep.dtw)


@register
class SDTW(Metric):
    """SDTW = success * nDTW (Ilharco et al. 2019; VLN-CE SDTW); None without a gt file."""

    key, header, scale, fmt, table_rank, interval = "sdtw", "SDTW", 100.0, "{:.1f}", 70, "bootstrap"

    def measure(self, ep: EpisodePath) -> float | None:
        return None if ep["ndtw"] is None else ep["success"] * ep["ndtw"]


@register
class ShortestPath(Metric):
    """d0, SPL's shortest-path length: the episode's own ``info.geodesic_distance`` (habitat's, measured on
    its navmesh) when given, else ``geo(p_0, g)`` from this simulator. Stored per episode, not summarised."""

    key, summarized = "d0", False

    def measure(self, ep: EpisodePath) -> float:
        return ep.d0


@register
class Steps(Metric):
    """T, the number of executed actions (STOP counts)."""

    key, header, fmt, table_rank, arrow_type = "steps", "steps", "{:.1f}", 80, pa.int32()

    def measure(self, ep: EpisodePath) -> int:
        return len(ep.positions) - 1


def episode_metrics(
    positions: Sequence[Sequence[float]] | np.ndarray,
    goal_distances: Sequence[float],
    stop_called: bool,
    gt_locations: Sequence[Sequence[float]] | None,
    success_distance: float = SUCCESS_DISTANCE,
    dtw: DtwMethod = "exact",
    d0: float | None = None,
) -> dict[str, Any]:
    """Every registered metric of one episode from its positions ``p_0..p_T`` and their geodesic goal
    distances, plus ``d0_source``: ``episode`` when ``d0`` (SPL's shortest-path length) is the episode's
    own ``info.geodesic_distance``, ``simulator`` when it is ``geo(p_0, g)`` from this simulator."""
    pos = _as_points(positions, "positions")
    dist = np.asarray(goal_distances, dtype=np.float64)
    if dist.shape != (len(pos),):
        raise PipelineError(
            f"goal_distances: expected {len(pos)} values (one per position), got {dist.shape}"
        )
    source = "episode" if d0 is not None else "simulator"
    ep = EpisodePath(
        pos, dist, stop_called, gt_locations, success_distance, dtw, float(dist[0] if d0 is None else d0)
    )
    return {**{key: ep[key] for key in METRICS}, "d0_source": source}


def unscored_metrics(steps: int) -> dict[str, Any]:
    """The metrics of an episode without a goal (a test split): only ``steps`` is defined."""
    return {**{key: None for key in METRICS}, "d0_source": None, "steps": steps}


def metric_columns() -> list[tuple[str, pa.DataType]]:
    """The ``episodes.parquet`` columns of the registered metrics."""
    return [(m.key, m.arrow_type) for m in METRICS.values()]


def summarize(rows: Iterable[Mapping[str, Any]], seed: int = 0) -> dict[str, Any]:
    """Every summarised metric over the episodes that have one (:meth:`Metric.summary`), and ``ci95``: the
    95% intervals of the means (:func:`intervals`)."""
    rows = [r for r in rows if r.get("ne") is not None]
    out: dict[str, Any] = {"episodes": len(rows)}
    if not rows:
        return out
    for m in METRICS.values():
        if m.summarized:
            out.update(m.summary([r.get(m.key) for r in rows]))
    out["ci95"] = intervals(rows, seed)
    return out


# --- uncertainty -------------------------------------------------------------------------------------

BOOTSTRAP_RESAMPLES = 2000


def wilson(successes: float, n: int, z: float = 1.96) -> list[float] | None:
    """Wilson score interval of a proportion (Wilson 1927): unlike the normal approximation it stays
    inside [0, 1] and is not empty at 0 or n successes, which small eval splits hit."""
    if n <= 0:
        return None
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return [max(0.0, centre - half), min(1.0, centre + half)]


def bootstrap_mean(
    values: Sequence[float], seed: int = 0, resamples: int = BOOTSTRAP_RESAMPLES
) -> list[float] | None:
    """Percentile bootstrap 95% interval of the mean (episodes resampled with replacement, seeded)."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=np.float64)
    if len(v) == 0:
        return None
    idx = np.random.default_rng(seed).integers(0, len(v), size=(resamples, len(v)))
    means = v[idx].mean(axis=1)
    return [float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))]


def intervals(rows: Sequence[Mapping[str, Any]], seed: int = 0) -> dict[str, list[float] | None]:
    """95% intervals of every metric that has one (:attr:`Metric.interval`): Wilson for SR / OS,
    bootstrap for NE / SPL / PL / nDTW / SDTW (NE over the episodes that reach the goal at all, as its
    mean)."""
    return {m.key: m.ci95([r.get(m.key) for r in rows], seed) for m in METRICS.values() if m.interval}


def paired_difference(
    rows: Sequence[Mapping[str, Any]], baseline: Sequence[Mapping[str, Any]], seed: int = 0
) -> dict[str, Any]:
    """Mean difference (policy minus baseline) of each metric with an interval over the episodes both
    evaluated, with a paired bootstrap 95% interval (the same episodes resampled for both), so the two
    policies' shared episode difficulty cancels out."""
    base = {r["episode_id"]: r for r in baseline if r.get("ne") is not None}
    pairs = [(r, base[r["episode_id"]]) for r in rows if r.get("ne") is not None and r["episode_id"] in base]
    out: dict[str, Any] = {"episodes": len(pairs)}
    for key in (m.key for m in METRICS.values() if m.interval):
        d = [
            float(a[key]) - float(b[key])
            for a, b in pairs
            if a.get(key) is not None
            and b.get(key) is not None
            and math.isfinite(float(a[key]) - float(b[key]))
        ]
        out[key] = {"mean": float(np.mean(d)) if d else None, "ci95": bootstrap_mean(d, seed)}
    return out


def _ranked(rank: str) -> list[Metric]:
    """The metrics a table prints, in its order (``table_rank`` or ``paired_rank``)."""
    shown = [m for m in METRICS.values() if getattr(m, rank) is not None]
    return sorted(shown, key=lambda m: getattr(m, rank))


def paired_table(paired: Mapping[str, Mapping[str, Mapping[str, Any]]]) -> str:
    """Markdown table of :func:`paired_difference` results: one row per (policy, baseline)."""
    cols = _ranked("paired_rank")
    lines = [
        "| policy | minus | episodes | " + " | ".join(f"d{m.header} [95% CI]" for m in cols) + " |",
        "|---|---|---:|" + "|".join("---:" for _ in cols) + "|",
    ]
    for name, against in paired.items():
        for base, diff in against.items():
            cells = [
                _with_interval(diff[m.key]["mean"], diff[m.key]["ci95"], m.scale, m.fmt.replace("{:", "{:+"))
                for m in cols
            ]
            lines.append(f"| {name} | {base} | {diff['episodes']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _with_interval(value: float | None, ci: Sequence[float] | None, scale: float, fmt: str) -> str:
    if value is None:
        return "-"
    text = fmt.format(value * scale)
    if ci:
        plain = fmt.replace("+", "")
        text += f" [{plain.format(ci[0] * scale)}, {plain.format(ci[1] * scale)}]"
    return text


def metrics_rows(
    summaries: Mapping[str, Mapping[str, Any]], intervals: bool = False
) -> tuple[list[str], list[tuple[str, list[str]]]]:
    """Column names (the metrics by ``table_rank``, then ``episodes``) and, per policy, its formatted
    cells: NE / PL in metres, the rates in percent (as papers print); ``-`` where a metric is missing;
    with ``intervals``, each mean's 95% interval."""
    cols = [(m.header or m.key, m.key, m.scale, m.fmt) for m in _ranked("table_rank")]
    cols.append(("episodes", "episodes", 1.0, "{:.0f}"))
    rows = []
    for name, s in summaries.items():
        cells = []
        for _, key, scale, fmt in cols:
            ci = (s.get("ci95") or {}).get(key) if intervals else None
            cells.append(_with_interval(s.get(key), ci, scale, fmt))
        rows.append((name, cells))
    return [c[0] for c in cols], rows


def metrics_table(summaries: Mapping[str, Mapping[str, Any]], intervals: bool = True) -> str:
    """Markdown table, one row per policy (:func:`metrics_rows`), with 95% intervals."""
    head, rows = metrics_rows(summaries, intervals)
    lines = ["| policy | " + " | ".join(head) + " |", "|---|" + "|".join("---:" for _ in head) + "|"]
    lines += [f"| {name} | " + " | ".join(cells) + " |" for name, cells in rows]
    return "\n".join(lines) + "\n"
