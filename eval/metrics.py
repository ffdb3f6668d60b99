"""VLN-CE episode metrics: NE, SR, OS, SPL, path length, nDTW, SDTW (``docs/formats.md``).

Definitions follow habitat-lab v0.1.7 (``habitat/tasks/nav/nav.py``: Success, SPL, DistanceToGoal) and
VLN-CE (``habitat_extensions/measures.py``: PathLength, OracleSuccess, NDTW, SDTW):

- positions ``p_0 .. p_T`` (``p_0`` the start, one per executed action, STOP included), goal distances
  ``geo(p_t, g)`` from the simulator (``inf`` where the goal is unreachable);
- NE = ``geo(p_T, g)``; success = STOP called **and** NE ``< 3.0`` (strict; a timeout never succeeds);
- OS = any ``geo(p_t, g) < 3.0`` over t = 0..T, no STOP needed;
- PL = sum of Euclidean steps; SPL = success * d0 / max(d0, PL) with d0 = ``geo(p_0, g)``;
- nDTW = exp(-DTW(Q, R) / (len(R) * 3.0)), Q = positions with consecutive duplicates dropped, R = the gt
  ``locations``; SDTW = success * nDTW.

Q starts at ``p_0``, as in current VLN-CE: its NDTW measure's ``reset_metric`` calls ``update_metric``,
which records the start position (an early VLN-CE commit's ``reset_metric`` only cleared the list, so Q
began after the first action; the two agree whenever the first action is a turn).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, Literal

import numba
import numpy as np
from scipy.spatial.distance import cdist

from solnav.pipeline.errors import PipelineError

SUCCESS_DISTANCE = 3.0
DtwMethod = Literal["exact", "fastdtw"]

METRIC_KEYS = ("ne", "success", "oracle_success", "spl", "path_length", "ndtw", "sdtw", "steps")
"""Per-episode metric columns, in the order the tables print them."""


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


def episode_metrics(
    positions: Sequence[Sequence[float]] | np.ndarray,
    goal_distances: Sequence[float],
    stop_called: bool,
    gt_locations: Sequence[Sequence[float]] | None,
    success_distance: float = SUCCESS_DISTANCE,
    dtw: DtwMethod = "exact",
    d0: float | None = None,
) -> dict[str, Any]:
    """All metrics of one episode from its positions ``p_0..p_T`` and their geodesic goal distances.

    ``steps`` is T, the number of executed actions (STOP counts). ``ndtw`` / ``sdtw`` are ``None``
    without gt locations. ``d0``: SPL's shortest-path length; the episode's own
    ``info.geodesic_distance`` (habitat's, measured on its navmesh) when given, else ``geo(p_0, g)`` from
    this simulator; ``d0_source`` records which.
    """
    pos = _as_points(positions, "positions")
    dist = np.asarray(goal_distances, dtype=np.float64)
    if dist.shape != (len(pos),):
        raise PipelineError(
            f"goal_distances: expected {len(pos)} values (one per position), got {dist.shape}"
        )
    ne = float(dist[-1])
    d0_source = "episode" if d0 is not None else "simulator"
    d0 = float(dist[0]) if d0 is None else float(d0)
    success = bool(stop_called) and ne < success_distance
    oracle_success = bool(np.any(dist < success_distance))
    pl = path_length(pos)
    # habitat-lab divides by max(d0, PL); with both zero (start inside the goal, STOP at once) it would
    # divide by zero, and a perfect episode scores 1.
    spl = (d0 / max(d0, pl) if max(d0, pl) > 0 else 1.0) if success else 0.0
    out: dict[str, Any] = {
        "ne": ne,
        "success": float(success),
        "oracle_success": float(oracle_success),
        "spl": float(spl),
        "path_length": pl,
        "ndtw": None,
        "sdtw": None,
        "steps": len(pos) - 1,
        "d0": d0,
        "d0_source": d0_source,
    }
    if gt_locations is not None and len(gt_locations) > 0:
        value = ndtw(pos, gt_locations, success_distance, dtw)
        out["ndtw"] = value
        out["sdtw"] = float(success) * value
    return out


def summarize(rows: Iterable[Mapping[str, Any]], seed: int = 0) -> dict[str, Any]:
    """Plain means over episodes (VLN-CE's aggregation). NE is averaged over episodes whose final
    position reaches the goal at all; ``unreachable`` counts the others (their NE is ``inf``).
    ``ci95``: 95% intervals of the means (:func:`intervals`)."""
    rows = [r for r in rows if r.get("ne") is not None]
    out: dict[str, Any] = {"episodes": len(rows)}
    if not rows:
        return out
    ne = np.array([r["ne"] for r in rows], dtype=np.float64)
    finite = np.isfinite(ne)
    out["ne"] = float(ne[finite].mean()) if finite.any() else math.inf
    out["unreachable"] = int((~finite).sum())
    for key in ("success", "oracle_success", "spl", "path_length", "steps"):
        out[key] = float(np.mean([r[key] for r in rows]))
    for key in ("ndtw", "sdtw"):
        vals = [r[key] for r in rows if r.get(key) is not None]
        out[key] = float(np.mean(vals)) if vals else None
    out["ci95"] = intervals(rows, seed)
    return out


# --- uncertainty -------------------------------------------------------------------------------------

BOOTSTRAP_RESAMPLES = 2000
RATE_KEYS = ("success", "oracle_success")
"""Per-episode 0/1 metrics: Wilson score intervals."""
MEAN_KEYS = ("ne", "spl", "path_length", "ndtw", "sdtw")
"""Per-episode real-valued metrics: percentile bootstrap intervals of the mean."""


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
    """95% intervals of every summarised metric: Wilson for SR / OS, bootstrap for NE / SPL / PL / nDTW /
    SDTW (NE over the episodes that reach the goal at all, as its mean)."""
    out: dict[str, list[float] | None] = {}
    for key in RATE_KEYS:
        out[key] = wilson(sum(float(r[key]) for r in rows), len(rows))
    for key in MEAN_KEYS:
        out[key] = bootstrap_mean([r.get(key) for r in rows], seed)
    return out


def paired_difference(
    rows: Sequence[Mapping[str, Any]], baseline: Sequence[Mapping[str, Any]], seed: int = 0
) -> dict[str, Any]:
    """Mean difference (policy minus baseline) of each metric over the episodes both evaluated, with a
    paired bootstrap 95% interval (the same episodes resampled for both), so the two policies' shared
    episode difficulty cancels out."""
    base = {r["episode_id"]: r for r in baseline if r.get("ne") is not None}
    pairs = [(r, base[r["episode_id"]]) for r in rows if r.get("ne") is not None and r["episode_id"] in base]
    out: dict[str, Any] = {"episodes": len(pairs)}
    for key in (*RATE_KEYS, *MEAN_KEYS):
        d = [
            float(a[key]) - float(b[key])
            for a, b in pairs
            if a.get(key) is not None
            and b.get(key) is not None
            and math.isfinite(float(a[key]) - float(b[key]))
        ]
        out[key] = {"mean": float(np.mean(d)) if d else None, "ci95": bootstrap_mean(d, seed)}
    return out


def paired_table(paired: Mapping[str, Mapping[str, Mapping[str, Any]]]) -> str:
    """Markdown table of :func:`paired_difference` results: one row per (policy, baseline)."""
    cols = (
        ("SR", "success", 100.0),
        ("OS", "oracle_success", 100.0),
        ("NE", "ne", 1.0),
        ("SPL", "spl", 100.0),
    )
    lines = [
        "| policy | minus | episodes | " + " | ".join(f"d{c} [95% CI]" for c, _, _ in cols) + " |",
        "|---|---|---:|" + "|".join("---:" for _ in cols) + "|",
    ]
    for name, against in paired.items():
        for base, diff in against.items():
            cells = [
                _with_interval(diff[k]["mean"], diff[k]["ci95"], scale, "{:+.1f}" if scale > 1 else "{:+.2f}")
                for _, k, scale in cols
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


LONG_RUN = 50
"""A run of at least this many identical actions in one episode is reported (a policy stuck turning)."""


def longest_run(actions: Sequence[int]) -> int:
    """Length of the longest run of one repeated action."""
    best = run = 0
    for i, a in enumerate(actions):
        run = run + 1 if i and a == actions[i - 1] else 1
        best = max(best, run)
    return best


def behaviour(rows: Iterable[Mapping[str, Any]], long_run: int = LONG_RUN) -> dict[str, Any]:
    """What a policy does, beside how well: the action histogram over all executed actions, the share of
    episodes that call STOP, episodes that never move (path length 0), episodes with a run of at least
    ``long_run`` identical actions, and the mean number of steps of the episodes that time out."""
    from solnav.pipeline.obs.actions import ACTION_NAMES

    rows = list(rows)
    out: dict[str, Any] = {"episodes": len(rows)}
    if not rows:
        return out
    counts = np.zeros(len(ACTION_NAMES), dtype=np.int64)
    for r in rows:
        counts += np.bincount(np.asarray(r["actions"], dtype=np.int64), minlength=len(ACTION_NAMES))
    total = max(int(counts.sum()), 1)
    timeouts = [r["steps"] for r in rows if not r["stop_called"]]
    out.update(
        actions={name: int(c) for name, c in zip(ACTION_NAMES, counts, strict=True)},
        action_share={name: round(float(c) / total, 4) for name, c in zip(ACTION_NAMES, counts, strict=True)},
        stop_rate=float(np.mean([bool(r["stop_called"]) for r in rows])),
        path_length_zero=int(sum(float(r["path_length"] or 0.0) == 0.0 for r in rows)),
        long_runs=int(sum(longest_run(r["actions"]) >= long_run for r in rows)),
        long_run_threshold=long_run,
        timeouts=len(timeouts),
        timeout_mean_steps=float(np.mean(timeouts)) if timeouts else None,
    )
    return out


def behaviour_table(summaries: Mapping[str, Mapping[str, Any]]) -> str:
    """Markdown table, one row per policy: STOP rate, episodes without motion or with long runs, the
    action mix and the timeouts."""
    head = f"| policy | STOP called | PL = 0 | run >= {LONG_RUN} | stop / left / right / forward | "
    lines = [head + "timeouts (mean steps) |", "|---|---:|---:|---:|---|---:|"]
    for name, b in summaries.items():
        if not b or not b.get("episodes"):
            continue
        mix = " / ".join(f"{100 * v:.0f}%" for v in b["action_share"].values())
        mean = "-" if b["timeout_mean_steps"] is None else f"{b['timeout_mean_steps']:.0f}"
        lines.append(
            f"| {name} | {100 * b['stop_rate']:.0f}% | {b['path_length_zero']} | {b['long_runs']} | {mix} | "
            f"{b['timeouts']} ({mean}) |"
        )
    return "\n".join(lines) + "\n"


_TABLE_COLUMNS = (
    ("NE", "ne", 1.0, "{:.2f}"),
    ("OS", "oracle_success", 100.0, "{:.1f}"),
    ("SR", "success", 100.0, "{:.1f}"),
    ("SPL", "spl", 100.0, "{:.1f}"),
    ("PL", "path_length", 1.0, "{:.2f}"),
    ("nDTW", "ndtw", 100.0, "{:.1f}"),
    ("SDTW", "sdtw", 100.0, "{:.1f}"),
    ("steps", "steps", 1.0, "{:.1f}"),
    ("episodes", "episodes", 1.0, "{:.0f}"),
)


def metrics_rows(
    summaries: Mapping[str, Mapping[str, Any]], intervals: bool = False
) -> tuple[list[str], list[tuple[str, list[str]]]]:
    """Column names and, per policy, its formatted cells: NE / PL in metres, the rates in percent (as
    papers print); ``-`` where a metric is missing; with ``intervals``, each mean's 95% interval."""
    rows = []
    for name, s in summaries.items():
        cells = []
        for _, key, scale, fmt in _TABLE_COLUMNS:
            v = s.get(key)
            ci = (s.get("ci95") or {}).get(key) if intervals else None
            cells.append(_with_interval(v, ci, scale, fmt))
        rows.append((name, cells))
    return [c[0] for c in _TABLE_COLUMNS], rows


def metrics_table(summaries: Mapping[str, Mapping[str, Any]], intervals: bool = True) -> str:
    """Markdown table, one row per policy (:func:`metrics_rows`), with 95% intervals."""
    head, rows = metrics_rows(summaries, intervals)
    lines = ["| policy | " + " | ".join(head) + " |", "|---|" + "|".join("---:" for _ in head) + "|"]
    lines += [f"| {name} | " + " | ".join(cells) + " |" for name, cells in rows]
    return "\n".join(lines) + "\n"
