"""``pipeline bench render`` on the demo fixture (few poses: a smoke run of the real measurement)."""

from __future__ import annotations

from pathlib import Path

import pytest

from solnav.bench.render import bench_render


@pytest.mark.slow
def test_bench_render_reports_speed_and_fidelity(demo_root: Path) -> None:
    r = bench_render(demo_root, max_poses=6, ks=(8,))
    assert {"full_256x256", "raycast_256x256", "full_640x480", "sparse_k8"} <= r["fps_per_core"].keys()
    assert r["full_speedup_vs_raycast"].keys() == {"256x256", "640x480"}
    exact = r["text_agreement_exact_vs_raycast"]  # the default exact frames against one ray per pixel
    for grid in exact["256x256"].values():
        assert grid["cell"] >= 0.98 and grid["semantic"] >= 0.99 and grid["max_depth_error_m"] < 1e-3
    assert r["speedup_vs_full_640x480"]["sparse_k8"] > 3
    f = r["fidelity_k8"]
    assert f["rays_per_frame"] == 96 * 96
    assert f["semantic_agreement"] > 0.9 and f["color_agreement"] > 0.9
    assert f["median_depth_error_m"] < 0.05
    assert 0 <= f["cell_text_agreement_6"] <= f["depth_text_agreement_6"] <= 1
    text = r["text_agreement_sparse_default"]  # the default sparse mode, text as the prompt prints it
    assert text.keys() == {"640x480", "256x256"} and text["256x256"].keys() == {"6x6", "4x4", "2x2"}
    for cell in text["256x256"].values():
        assert cell["cell"] <= min(cell["depth"], cell["semantic"], cell["color"])
        assert cell["mean_depth_error_m"] <= cell["max_depth_error_m"]
    h = r["habitat_vs_mesh"]
    if "skipped" not in h:  # habitat-sim installed: habitat vs mesh full vs mesh sparse, same poses
        for cam in ("224x224", "640x480"):
            assert h[cam]["fps_per_core"].keys() == {"habitat", "mesh_full", "mesh_sparse"}
            assert h[cam]["agreement_mesh_full_vs_habitat"]["semantic_2"] >= 0.99
            assert h[cam]["agreement_mesh_sparse_vs_habitat"]["semantic_2"] >= 0.9
