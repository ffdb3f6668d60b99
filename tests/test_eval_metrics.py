"""Metric functions against hand-computed trajectories (docs/formats.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from solnav.eval.metrics import (
    dedupe_consecutive,
    dtw_distance,
    episode_metrics,
    metrics_table,
    ndtw,
    path_length,
    summarize,
)
from solnav.pipeline.errors import PipelineError


def straight_dtw(q: list[list[float]], r: list[list[float]]) -> float:
    """The textbook O(nm) recurrence, written as plainly as possible."""
    n, m = len(q), len(r)
    acc = [[math.inf] * (m + 1) for _ in range(n + 1)]
    acc[0][0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            d = math.dist(q[i - 1], r[j - 1])
            acc[i][j] = d + min(acc[i - 1][j], acc[i][j - 1], acc[i - 1][j - 1])
    return acc[n][m]


def line(xs: list[float]) -> list[list[float]]:
    return [[x, 0.0, 0.0] for x in xs]


def test_success_needs_stop() -> None:
    pos = line([0.0, 1.0, 2.0])
    dist = [2.5, 1.5, 0.5]
    stopped = episode_metrics(pos + [pos[-1]], dist + [0.5], True, None)
    timeout = episode_metrics(pos, dist, False, None)
    assert stopped["success"] == 1.0 and stopped["steps"] == 3
    assert timeout["success"] == 0.0 and timeout["spl"] == 0.0
    assert timeout["oracle_success"] == 1.0  # OS needs no STOP
    assert timeout["ne"] == 0.5


def test_exactly_three_metres_is_a_failure() -> None:
    m = episode_metrics(line([0.0, 1.0]), [4.0, 3.0], True, None)
    assert m["success"] == 0.0 and m["oracle_success"] == 0.0 and m["spl"] == 0.0
    just_inside = episode_metrics(line([0.0, 1.0]), [4.0, math.nextafter(3.0, 0.0)], True, None)
    assert just_inside["success"] == 1.0


def test_unreachable_goal() -> None:
    m = episode_metrics(line([0.0, 0.25, 0.5]), [math.inf] * 3, True, line([0.0, 5.0]))
    assert m["ne"] == math.inf
    assert m["success"] == 0.0 and m["oracle_success"] == 0.0 and m["spl"] == 0.0 and m["sdtw"] == 0.0
    s = summarize([m, episode_metrics(line([0.0, 1.0]), [2.0, 1.0], True, None)])
    assert s["unreachable"] == 1 and s["ne"] == 1.0 and s["success"] == 0.5


def test_spl_and_path_length_of_a_loop() -> None:
    # Out 2 m, back 2 m, out again 3 m along x, then STOP: PL is Euclidean = 7 m, d0 (geodesic) = 3 m.
    xs = [0.0, 1.0, 2.0, 1.0, 0.0, 1.0, 2.0, 3.0, 3.0]
    pos = line(xs)
    dist = [abs(3.5 - x) for x in xs]
    m = episode_metrics(pos, dist, True, line([0.0, 1.0, 2.0, 3.0]))
    assert m["path_length"] == pytest.approx(7.0)
    assert m["d0"] == 3.5 and m["ne"] == 0.5 and m["success"] == 1.0
    assert m["spl"] == pytest.approx(3.5 / 7.0)
    # Q (duplicates dropped) = 0 1 2 1 0 1 2 3 against R = 0 1 2 3: the loop 2 1 0 1 warps onto R's 1
    # at cost 1 + 0 + 1 + 0, everything else matches exactly: DTW = 2.
    assert m["ndtw"] == pytest.approx(math.exp(-2.0 / (4 * 3.0)))
    assert m["sdtw"] == pytest.approx(m["ndtw"])


def test_spl_uses_shortest_of_d0_and_pl() -> None:
    # A path shorter than the geodesic start distance (a shortcut through the goal radius) caps at 1.
    m = episode_metrics(line([0.0, 1.0, 1.0]), [5.0, 2.0, 2.0], True, None)
    assert m["spl"] == 1.0
    zero = episode_metrics(line([0.0, 0.0]), [1.0, 1.0], True, None)
    assert zero["spl"] == 1.0 and zero["path_length"] == 0.0


def test_dedupe_consecutive_keeps_revisits() -> None:
    pts = line([0, 0, 1, 1, 1, 0, 0])
    assert dedupe_consecutive(pts)[:, 0].tolist() == [0, 1, 0]


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.tuples(*[st.floats(-20, 20)] * 3), min_size=1, max_size=25),
    st.lists(st.tuples(*[st.floats(-20, 20)] * 3), min_size=1, max_size=25),
)
def test_exact_dtw_equals_straightforward(q: list, r: list) -> None:
    q = [list(p) for p in q]
    r = [list(p) for p in r]
    assert dtw_distance(q, r) == pytest.approx(straight_dtw(q, r), rel=1e-9, abs=1e-9)


def test_ndtw_identical_paths_is_one_and_fastdtw_option() -> None:
    rng = np.random.default_rng(0)
    path = np.cumsum(rng.normal(size=(40, 3)), axis=0)
    assert ndtw(path, path) == pytest.approx(1.0)
    exact = dtw_distance(path, path[::2])
    fast = dtw_distance(path, path[::2], method="fastdtw")
    assert fast >= exact - 1e-9  # fastdtw is an approximation from above
    with pytest.raises(PipelineError, match="eval.dtw"):
        dtw_distance(path, path, method="bogus")  # type: ignore[arg-type]


def test_path_length_and_bad_input() -> None:
    assert path_length([[0, 0, 0], [3, 0, 4]]) == 5.0
    with pytest.raises(PipelineError, match="positions"):
        path_length([[0, 0]])
    with pytest.raises(PipelineError, match="goal_distances"):
        episode_metrics(line([0, 1]), [1.0], True, None)


def test_table_prints_percentages() -> None:
    rows = [episode_metrics(line([0.0, 1.0, 1.0]), [2.0, 1.0, 1.0], True, line([0.0, 1.0]))]
    text = metrics_table({"oracle": summarize(rows)})
    assert "| oracle |" in text and "100.0" in text and "1.00" in text


def test_spl_uses_the_episodes_own_geodesic_distance_when_given() -> None:
    pos = [[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 0.0, -2.0]]
    dist = [2.5, 1.5, 0.5]
    ours = episode_metrics(pos, dist, True, None)
    theirs = episode_metrics(pos, dist, True, None, d0=1.0)
    assert ours["d0_source"] == "simulator" and ours["d0"] == 2.5 and ours["spl"] == 1.0
    assert theirs["d0_source"] == "episode" and theirs["spl"] == 0.5  # d0 / max(d0, PL) = 1 / 2


def test_wilson_interval_covers_the_rate_and_stays_in_bounds() -> None:
    from solnav.eval.metrics import wilson

    lo, hi = wilson(5, 21)
    assert lo < 5 / 21 < hi and (round(lo, 4), round(hi, 4)) == (0.1063, 0.4509)  # by hand: 0.2786 -+ 0.1723
    assert wilson(0, 10)[0] == 0.0 and wilson(0, 10)[1] > 0.2 and wilson(10, 10)[1] == 1.0
    assert wilson(0, 0) is None


def test_bootstrap_and_paired_differences_are_seeded_and_paired() -> None:
    from solnav.eval.metrics import bootstrap_mean, paired_difference

    vals = [1.0, 2.0, 3.0, 4.0, 10.0]
    lo, hi = bootstrap_mean(vals, seed=0)
    assert lo < 4.0 < hi and bootstrap_mean(vals, seed=0) == [lo, hi]
    assert bootstrap_mean([float("inf"), 2.0]) == [2.0, 2.0]  # unreachable episodes are left out, like NE
    base = [{"episode_id": str(i), "ne": 5.0 + i, "success": 0.0, "oracle_success": 0.0, "spl": 0.0,
             "path_length": 0.0, "ndtw": 0.2, "sdtw": 0.0} for i in range(6)]  # fmt: skip
    mine = [{**r, "ne": r["ne"] - 1.5, "success": 1.0} for r in base][:5]
    d = paired_difference(mine, base)
    assert d["episodes"] == 5 and d["ne"]["mean"] == pytest.approx(-1.5) and d["ne"]["ci95"] == [-1.5, -1.5]
    assert d["success"]["mean"] == 1.0 and d["ndtw"]["mean"] == 0.0


def test_summary_intervals_and_table_cells() -> None:
    rows = [
        episode_metrics(line([0.0, 1.0]), [4.0, d], d < 3.0, line([0.0, 1.0])) for d in (1.0, 2.0, 5.0, 6.0)
    ]
    s = summarize(rows)
    assert s["ci95"]["success"] == pytest.approx([0.15, 0.85], abs=0.01)
    text = metrics_table({"p": s})
    assert "50.0 [15.0, 85.0]" in text and "3.50 [" in text
