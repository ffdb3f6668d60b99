"""mpcat40, the 41-category (+ unlabeled) label set MP3D semantics map to; SOL-Nav prints these names."""

from __future__ import annotations

from collections.abc import Sequence

MPCAT40: tuple[str, ...] = (
    "void", "wall", "floor", "chair", "door", "table", "picture", "cabinet", "cushion", "window",
    "sofa", "bed", "curtain", "chest_of_drawers", "plant", "sink", "stairs", "ceiling", "toilet", "stool",
    "towel", "mirror", "tv_monitor", "shower", "column", "bathtub", "counter", "fireplace", "lighting",
    "beam", "railing", "shelving", "blinds", "gym_equipment", "seating", "board_panel", "furniture",
    "appliances", "clothes", "objects", "misc", "unlabeled",
)  # fmt: skip
"""Index = mpcat40 id (0 void ... 41 unlabeled), spelled with underscores as in SOL-Nav prompts."""

UNKNOWN_CATEGORY = "unknown"
"""Printed for a category id outside the id -> name table (never a crash)."""

MPCAT40_INDEX: dict[str, int] = {name: i for i, name in enumerate(MPCAT40)}


def normalize_category(name: str) -> str:
    """MP3D spells some mpcat40 names with spaces or slashes (``chest of drawers``, ``tv_monitor``)."""
    return name.strip().lower().replace(" ", "_").replace("/", "_").replace("-", "_")


def category_name(table: Sequence[str], idx: int) -> str:
    """Name of category ``idx`` in ``table``, or :data:`UNKNOWN_CATEGORY` if the id is not in it."""
    return table[idx] if 0 <= idx < len(table) else UNKNOWN_CATEGORY
