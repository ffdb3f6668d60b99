"""Colour naming: RGB -> HSV -> a colour name through an ordered, replaceable rule table.

The SOL-Nav reference code ships no colour table, so this module defines one (``pipeline/data/
colors_default.toml``, documented in ``docs/observation.md``). A table is an ordered list of rules; each
rule names a colour and gives optional hue / saturation / value ranges; the first rule that contains a
pixel names it, and a pixel no rule matches gets the table's fallback name.

HSV convention (the classic hexcone, as :mod:`colorsys`): ``v = max/255``, ``s = (max-min)/max`` (0 when
max = 0), hue in degrees ``[0, 360)`` (0 for grey pixels). Ranges are ``[lo, hi)``; for s and v a ``hi``
of 1.0 includes 1.0; a hue range with ``lo > hi`` wraps through 0.

Two evaluation paths exist: :meth:`ColorTable.name_indices_reference` applies the rules to the pixels,
and :meth:`ColorTable.name_indices` looks pixels up in a 256^3 table built lazily by applying the *same*
rule function to every RGB value, so both give the same names by construction.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from solnav.pipeline.compat import tomllib
from solnav.pipeline.config import read_toml
from solnav.pipeline.errors import PipelineError
from solnav.pipeline.jsonio import read_json

DEFAULT_TABLE_FILE = "colors_default.toml"
RULE_FUNCTION_VERSION = 2
"""Bump when :func:`rgb_to_hsv`, :meth:`ColorTable.classify_hsv` or the LUT layout change (it keys the
LUT cache)."""


@dataclass(frozen=True)
class ColorRule:
    """One rule: ``name`` if h, s and v all lie in their ranges (``None``: any value)."""

    name: str
    h: tuple[float, float] | None = None
    s: tuple[float, float] | None = None
    v: tuple[float, float] | None = None


def _check_rgb(rgb: np.ndarray, what: str = "rgb") -> np.ndarray:
    if not isinstance(rgb, np.ndarray):
        raise PipelineError(f"{what}: expected a numpy uint8 array HxWx3, got {type(rgb).__name__}")
    if rgb.dtype != np.uint8:
        raise PipelineError(f"{what}: expected dtype uint8, got {rgb.dtype}")
    if rgb.ndim < 1 or rgb.shape[-1] != 3:
        raise PipelineError(f"{what}: expected shape (..., 3), got {rgb.shape}")
    return rgb


def rgb_to_hsv(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """uint8 (..., 3) -> (h degrees [0, 360), s [0, 1], v [0, 1]) as float64 arrays.

    Hand-written rather than ``matplotlib.colors.rgb_to_hsv`` so the exact float operations are fixed
    here (hue in degrees, hue 0 for grey) and the lookup table and the direct path can never disagree.
    """
    rgb = _check_rgb(rgb)
    c = rgb.astype(np.float64)
    r, g, b = c[..., 0], c[..., 1], c[..., 2]
    mx = np.maximum(np.maximum(r, g), b)
    mn = np.minimum(np.minimum(r, g), b)
    delta = mx - mn
    v = mx / 255.0
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(mx > 0, delta / mx, 0.0)
        safe = np.where(delta > 0, delta, 1.0)
        h = np.where(
            mx == r,
            60.0 * (g - b) / safe,
            np.where(mx == g, 60.0 * (b - r) / safe + 120.0, 60.0 * (r - g) / safe + 240.0),
        )
    h = np.where(delta > 0, h, 0.0)
    h = np.where(h < 0.0, h + 360.0, h)
    return h, s, v


def _in_range(x: np.ndarray, rng: tuple[float, float], top: float) -> np.ndarray:
    lo, hi = rng
    upper = x <= hi if hi >= top else x < hi
    return (x >= lo) & upper


def _in_hue(h: np.ndarray, rng: tuple[float, float]) -> np.ndarray:
    lo, hi = rng
    if lo <= hi:
        return (h >= lo) & (h < hi)
    return (h >= lo) | (h < hi)


@dataclass(frozen=True)
class ColorTable:
    """Ordered colour rules. ``names`` (first appearance order, then the fallback) is the tie order."""

    rules: tuple[ColorRule, ...]
    fallback: str = "gray"
    names: tuple[str, ...] = field(init=False)
    _lut: list[np.ndarray] = field(init=False, repr=False, compare=False, hash=False, default_factory=list)

    def __post_init__(self) -> None:
        if not self.rules:
            raise PipelineError("colour table: no rules")
        names: list[str] = []
        for r in self.rules:
            if r.name not in names:
                names.append(r.name)
        if self.fallback not in names:
            names.append(self.fallback)
        if len(names) > 255:
            raise PipelineError(f"colour table: {len(names)} names, at most 255 supported")
        object.__setattr__(self, "names", tuple(names))

    @property
    def digest(self) -> str:
        """Content hash (stored with outputs so a corpus records which table named its colours)."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]

    def to_dict(self) -> dict[str, Any]:
        rules = []
        for r in self.rules:
            d: dict[str, Any] = {"name": r.name}
            for key in ("h", "s", "v"):
                if getattr(r, key) is not None:
                    d[key] = list(getattr(r, key))
            rules.append(d)
        return {"fallback": self.fallback, "rule": rules}

    def classify_hsv(self, h: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The rule function: name index (uint8) of each (h, s, v); first matching rule wins."""
        index = {n: i for i, n in enumerate(self.names)}
        out = np.full(np.shape(h), index[self.fallback], dtype=np.uint8)
        todo = np.ones(np.shape(h), dtype=bool)
        for rule in self.rules:
            m = todo.copy()
            if rule.h is not None:
                m &= _in_hue(h, rule.h)
            if rule.s is not None:
                m &= _in_range(s, rule.s, 1.0)
            if rule.v is not None:
                m &= _in_range(v, rule.v, 1.0)
            out[m] = index[rule.name]
            todo &= ~m
        return out

    def name_indices_reference(self, rgb: np.ndarray) -> np.ndarray:
        """Name index per pixel, by applying the rules to the pixels' HSV directly."""
        return self.classify_hsv(*rgb_to_hsv(rgb))

    @property
    def lut(self) -> np.ndarray:
        """uint8 table indexed by ``r | g << 8 | b << 16`` (16 MiB), built on first use by applying
        :meth:`classify_hsv` to every colour, and kept in a disk cache keyed by the table's digest
        (``$SOLNAV_CACHE`` or ``~/.cache/solnav-pipeline``) so worker processes load it instead."""
        if not self._lut:
            path = _cache_dir() / f"color-lut-v{RULE_FUNCTION_VERSION}-{self.digest}.npy"
            lut = _load_lut(path)
            if lut is None:
                lut = self._build_lut()
                _save_lut(path, lut)
            self._lut.append(lut)
        return self._lut[0]

    def _build_lut(self) -> np.ndarray:
        rgb = np.empty((256, 256, 3), dtype=np.uint8)
        gg, rr = np.meshgrid(np.arange(256), np.arange(256), indexing="ij")
        rgb[..., 1], rgb[..., 0] = gg, rr
        lut = np.empty(256 * 256 * 256, dtype=np.uint8)
        for b in range(256):
            rgb[..., 2] = b
            lut[b << 16 : (b + 1) << 16] = self.name_indices_reference(rgb).ravel()
        return lut

    def name_indices(self, rgb: np.ndarray) -> np.ndarray:
        """Name index per pixel (uint8, shape ``rgb.shape[:-1]``) through the lookup table."""
        rgb = _check_rgb(rgb)
        key = rgb[..., 0] | (rgb[..., 1].astype(np.int32) << 8) | (rgb[..., 2].astype(np.int32) << 16)
        return self.lut[key]

    def name(self, rgb: tuple[int, int, int]) -> str:
        """Name of one colour (convenience for docs and tests)."""
        if len(rgb) != 3 or not all(isinstance(c, int | np.integer) and 0 <= c <= 255 for c in rgb):
            raise PipelineError(f"colour: expected (r, g, b) integers in [0, 255], got {rgb!r}")
        return self.names[int(self.name_indices_reference(np.array([rgb], dtype=np.uint8))[0])]


def _cache_dir() -> Path:
    return Path(os.environ.get("SOLNAV_CACHE") or Path.home() / ".cache" / "solnav-pipeline")


def _load_lut(path: Path) -> np.ndarray | None:
    try:
        lut = np.load(path, allow_pickle=False)
    except (OSError, ValueError):
        return None
    return lut if lut.dtype == np.uint8 and lut.shape == (1 << 24,) else None


def _save_lut(path: Path, lut: np.ndarray) -> None:
    """Atomic write (temp file + rename); a read-only cache directory only costs the rebuild."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path.parent, suffix=".npy", delete=False) as fh:
            np.save(fh, lut)
        os.chmod(fh.name, 0o644)
        os.replace(fh.name, path)
    except OSError:
        return


def _range(value: Any, where: str, top: float) -> tuple[float, float] | None:
    if value is None:
        return None
    if (
        not isinstance(value, list | tuple)
        or len(value) != 2
        or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in value)
    ):
        raise PipelineError(f"{where}: expected [lo, hi] numbers, got {value!r}")
    lo, hi = float(value[0]), float(value[1])
    if not (0.0 <= lo <= top and 0.0 <= hi <= top):
        raise PipelineError(f"{where}: bounds must lie in [0, {top:g}], got {value!r}")
    return lo, hi


def color_table_from_dict(doc: dict[str, Any], source: str = "colour table") -> ColorTable:
    """Build a table from ``{"fallback": str, "rule": [{"name", "h"?, "s"?, "v"?}, ...]}``."""
    if not isinstance(doc, dict):
        raise PipelineError(f"{source}: expected a table with keys 'fallback' and 'rule'")
    unknown = set(doc) - {"fallback", "rule"}
    if unknown:
        raise PipelineError(f"{source}: unknown key(s) {sorted(unknown)} (expected 'fallback', 'rule')")
    fallback = doc.get("fallback", "gray")
    if not isinstance(fallback, str) or not fallback:
        raise PipelineError(f"{source}: field 'fallback': expected a colour name")
    raw = doc.get("rule")
    if not isinstance(raw, list) or not raw:
        raise PipelineError(f"{source}: field 'rule': expected a non-empty list of rules")
    rules = []
    for i, r in enumerate(raw):
        where = f"{source}: rule {i}"
        if not isinstance(r, dict) or not isinstance(r.get("name"), str) or not r["name"]:
            raise PipelineError(f"{where}: expected a table with a 'name' string")
        extra = set(r) - {"name", "h", "s", "v"}
        if extra:
            raise PipelineError(f"{where}: unknown key(s) {sorted(extra)} (expected name, h, s, v)")
        rules.append(
            ColorRule(
                r["name"],
                _range(r.get("h"), f"{where}: field 'h'", 360.0),
                _range(r.get("s"), f"{where}: field 's'", 1.0),
                _range(r.get("v"), f"{where}: field 'v'", 1.0),
            )
        )
    return ColorTable(tuple(rules), fallback)


def load_color_table(path: str | Path) -> ColorTable:
    """Read a user's colour table (``.toml`` or ``.json``, same keys as the default file)."""
    p = Path(path)
    if not p.is_file():
        raise PipelineError(f"{p}: colour table not found")
    try:
        doc = read_json(p, "colour table") if p.suffix.lower() == ".json" else read_toml(p, "colour table")
    except PipelineError as exc:  # malformed, or nested too deeply
        raise PipelineError(f"{p}: cannot parse colour table: {str(exc).removeprefix(f'{p}: ')}") from None
    return color_table_from_dict(doc, str(p))


def _load_default() -> ColorTable:
    text = resources.files("solnav.pipeline").joinpath("data", DEFAULT_TABLE_FILE).read_text(encoding="utf-8")
    return color_table_from_dict(tomllib.loads(text), DEFAULT_TABLE_FILE)


DEFAULT_COLOR_TABLE: ColorTable = _load_default()
"""The shipped table (``pipeline/data/colors_default.toml``)."""
