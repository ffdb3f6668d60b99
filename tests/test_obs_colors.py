"""Colour naming: the HSV conversion, the default table's rules, user tables, the lookup table."""

from __future__ import annotations

import colorsys
import json
from pathlib import Path

import numpy as np
import pytest

from solnav.pipeline.errors import PipelineError
from solnav.pipeline.obs.colors import (
    DEFAULT_COLOR_TABLE,
    ColorRule,
    ColorTable,
    color_table_from_dict,
    load_color_table,
    rgb_to_hsv,
)
from solnav.pipeline.obs.grids import extract_grids, extract_grids_reference

REFERENCE_NAMES = (
    "light_gray", "gray", "white", "black", "brown", "light_brown", "beige", "orange", "dark_orange",
    "yellow", "dark_yellow", "yellow_green", "blue", "blue_purple", "rose_red", "light_blue",
)  # fmt: skip
"""Every colour name seen in the SOL-Nav authors' published prompts (DaojiePENG/sol-nav), and light_blue."""
BASIC_HUES = ("red", "green", "cyan", "purple", "pink", "magenta")


def test_hsv_matches_colorsys() -> None:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, size=(2000, 3), dtype=np.uint8)
    rgb[:3] = [(0, 0, 0), (255, 255, 255), (10, 10, 10)]
    h, s, v = rgb_to_hsv(rgb)
    for (r, g, b), hh, ss, vv in zip(rgb.tolist(), h, s, v, strict=True):
        eh, es, ev = colorsys.rgb_to_hsv(r / 255, g / 255, b / 255)
        assert abs(hh - eh * 360.0) < 1e-9 and abs(ss - es) < 1e-12 and abs(vv - ev) < 1e-12
        assert 0.0 <= hh < 360.0


def test_default_table_covers_reference_names() -> None:
    assert set(REFERENCE_NAMES) | set(BASIC_HUES) <= set(DEFAULT_COLOR_TABLE.names)
    assert DEFAULT_COLOR_TABLE.names[:4] == ("black", "white", "light_gray", "gray")


@pytest.mark.parametrize(
    ("rgb", "name"),
    [
        ((0, 0, 0), "black"),
        ((255, 255, 255), "white"),
        ((180, 180, 180), "light_gray"),
        ((170, 200, 235), "light_blue"),
        ((40, 80, 200), "blue"),
        ((110, 112, 108), "gray"),
        ((110, 70, 35), "brown"),
        ((235, 220, 190), "beige"),
        ((200, 160, 120), "light_brown"),
        ((180, 90, 10), "dark_orange"),
        ((255, 140, 0), "orange"),
        ((140, 130, 20), "dark_yellow"),
        ((250, 230, 30), "yellow"),
        ((150, 200, 50), "yellow_green"),
        ((30, 180, 40), "green"),
        ((20, 200, 200), "cyan"),
        ((20, 60, 230), "blue"),
        ((100, 50, 240), "blue_purple"),
        ((150, 20, 210), "purple"),
        ((250, 180, 200), "pink"),
        ((230, 20, 230), "magenta"),
        ((220, 20, 90), "rose_red"),
        ((230, 20, 20), "red"),
        ((230, 20, 35), "red"),  # hue 356: the red range wraps through 0
    ],
)
def test_default_table_names(rgb: tuple[int, int, int], name: str) -> None:
    assert DEFAULT_COLOR_TABLE.name(rgb) == name


def test_lookup_table_equals_rule_function() -> None:
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, size=(500, 600, 3), dtype=np.uint8)
    ramp = np.arange(256, dtype=np.uint8)
    rgb[0, :256] = ramp[:, None]  # the grey axis
    rgb[1, :256, 0], rgb[1, :256, 1], rgb[1, :256, 2] = 255, ramp, 0  # a hue sweep through red..yellow
    fast = DEFAULT_COLOR_TABLE.name_indices(rgb)
    assert fast.shape == (500, 600) and fast.dtype == np.uint8
    np.testing.assert_array_equal(fast, DEFAULT_COLOR_TABLE.name_indices_reference(rgb))


def test_range_semantics_first_match_fallback_and_order() -> None:
    table = ColorTable(
        (
            ColorRule("dark", v=(0.0, 0.5)),
            ColorRule("warm", h=(300.0, 60.0)),  # wraps
            ColorRule("full", s=(1.0, 1.0)),  # hi = 1.0 includes 1.0
        ),
        fallback="other",
    )
    assert table.names == ("dark", "warm", "full", "other")
    assert table.name((100, 0, 0)) == "dark"  # first match wins over warm
    assert table.name((255, 0, 0)) == "warm" and table.name((255, 0, 200)) == "warm"
    assert table.name((0, 0, 255)) == "full" and table.name((200, 220, 255)) == "other"


def test_user_table_from_toml_and_json(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SOLNAV_CACHE", str(tmp_path / "cache"))
    doc = {
        "fallback": "dull",
        "rule": [{"name": "bright", "v": [0.8, 1.0]}, {"name": "mid", "v": [0.4, 0.8]}],
    }
    (tmp_path / "t.json").write_text(json.dumps(doc))
    (tmp_path / "t.toml").write_text(
        'fallback = "dull"\n[[rule]]\nname = "bright"\nv = [0.8, 1.0]\n'
        '[[rule]]\nname = "mid"\nv = [0.4, 0.8]\n'
    )
    a, b = load_color_table(tmp_path / "t.json"), load_color_table(tmp_path / "t.toml")
    assert a == b and a.names == ("bright", "mid", "dull") and a.digest == b.digest
    rng = np.random.default_rng(2)
    rgb = rng.integers(0, 256, size=(36, 48, 3), dtype=np.uint8)
    depth = np.ones((36, 48), dtype=np.float32)
    sem = np.zeros((36, 48), dtype=np.int32)
    fast = extract_grids(rgb, depth, sem, ["wall"], color_table=a)
    ref = extract_grids_reference(rgb, depth, sem, ["wall"], color_table=a)
    assert fast == ref and set(fast[6].color.ravel()) <= {"bright", "mid", "dull"}
    assert color_table_from_dict(DEFAULT_COLOR_TABLE.to_dict()) == DEFAULT_COLOR_TABLE


def test_lookup_table_disk_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SOLNAV_CACHE", str(tmp_path))
    table = ColorTable((ColorRule("hi", v=(0.5, 1.0)),), fallback="lo")
    lut = table.lut
    files = list(tmp_path.glob("color-lut-*.npy"))
    assert len(files) == 1 and table.digest in files[0].name
    again = ColorTable((ColorRule("hi", v=(0.5, 1.0)),), fallback="lo")
    np.testing.assert_array_equal(again.lut, lut)
    assert int(lut[(255 << 16) | (255 << 8) | 255]) == 0 and int(lut[0]) == 1
    assert int(lut[255]) == 0 and int(lut[1 << 16]) == 1  # index r | g << 8 | b << 16: (255,0,0), (0,0,1)
    np.testing.assert_array_equal(table.name_indices(np.array([[[0, 0, 255]]], dtype=np.uint8)), [[0]])


@pytest.mark.parametrize(
    ("text", "msg"),
    [
        ('fallback = "x"\n', "field 'rule'"),
        ('rule = [{name = "a", h = [0, 400]}]\n', "rule 0: field 'h': bounds"),
        ('rule = [{name = "a", s = [0.5]}]\n', "rule 0: field 's': expected"),
        ('rule = [{name = "a", hue = [0, 1]}]\n', "unknown key"),
        ('colour = 1\nrule = [{name = "a"}]\n', "unknown key"),
        ("rule = [{}]\n", "rule 0: expected a table with a 'name'"),
        ("rule = [", "cannot parse"),
    ],
)
def test_bad_tables_name_file_and_field(tmp_path: Path, text: str, msg: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(PipelineError, match=msg) as info:
        load_color_table(path)
    assert "bad.toml" in str(info.value)


def test_bad_inputs() -> None:
    with pytest.raises(PipelineError, match="not found"):
        load_color_table("/nonexistent/table.toml")
    with pytest.raises(PipelineError, match="uint8"):
        DEFAULT_COLOR_TABLE.name_indices(np.zeros((2, 2, 3), dtype=np.float64))
    with pytest.raises(PipelineError, match=r"shape \(\.\.\., 3\)"):
        DEFAULT_COLOR_TABLE.name_indices(np.zeros((2, 2, 4), dtype=np.uint8))
    with pytest.raises(PipelineError, match=r"\(r, g, b\)"):
        DEFAULT_COLOR_TABLE.name((300, 0, 0))
    with pytest.raises(PipelineError, match="no rules"):
        ColorTable(())
