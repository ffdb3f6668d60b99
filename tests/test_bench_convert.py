"""``pipeline bench convert`` end to end on a tiny demo (a smoke run of the real measurement)."""

from __future__ import annotations

import pytest

from solnav.bench.convert import bench_convert


@pytest.mark.slow
def test_bench_convert_reports_the_default_exact_path() -> None:
    r = bench_convert(scenes=1, episodes_per_scene=2, reference_frames=6)
    assert r["backend"] == "mesh (full)"  # the demo manifest's default: exact frames
    assert r["frames"] > 0 and r["frames_per_s_j1"] > 0 and r["frames_per_s_j2"] > 0
    pf = r["per_frame"]
    assert pf["frames"] == 6
    for path in ("full_onepass", "sparse_onepass", "raycast_reference"):
        assert pf[path]["frames_per_s"] > 0, path
    assert "a ray per pixel" in r["table"]
