"""Reading a saved Rerun recording back with Rerun's own reader (for assertions)."""

from __future__ import annotations

from pathlib import Path

from rerun.chunk import RrdReader


def rows_per_entity(path: Path) -> dict[str, int]:
    """Temporal rows per entity path of a .rrd file (static chunks not counted)."""
    counts: dict[str, int] = {}
    for chunk in RrdReader(path).stream():
        if not chunk.is_static:
            counts[chunk.entity_path] = counts.get(chunk.entity_path, 0) + chunk.num_rows
    return counts
