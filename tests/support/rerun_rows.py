"""Reading a saved Rerun recording back with Rerun's own reader (for assertions)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rerun.chunk import RrdReader


def rows_per_entity(path: Path) -> dict[str, int]:
    """Temporal rows per entity path of a .rrd file (static chunks not counted)."""
    counts: dict[str, int] = {}
    for chunk in RrdReader(path).stream():
        if not chunk.is_static:
            counts[chunk.entity_path] = counts.get(chunk.entity_path, 0) + chunk.num_rows
    return counts


def text_rows(path: Path) -> dict[str, list[tuple[float, str, str]]]:
    """(sim time [s], text, level) per TextLog entity of a .rrd file, in time order."""
    out: dict[str, list] = {}
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        if chunk.is_static or "TextLog:text" not in batch.schema.names:
            continue
        t = [d.total_seconds() for d in batch.column("sim_time").to_pylist()]
        text = [v[0] for v in batch.column("TextLog:text").to_pylist()]
        level = [v[0] for v in batch.column("TextLog:level").to_pylist()]
        out.setdefault(chunk.entity_path, []).extend(zip(t, text, level, strict=True))
    return {k: sorted(v, key=lambda row: row[0]) for k, v in out.items()}  # stable


def scalar_rows(path: Path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """Times (N,) [s] on ``sim_time`` and values (N, k) of a Scalars entity, in time order."""
    ts, vs = [], []
    for chunk in RrdReader(path).stream():
        if chunk.entity_path != entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        ts += [d.total_seconds() for d in batch.column("sim_time").to_pylist()]
        vs += batch.column("Scalars:scalars").to_pylist()
    order = np.argsort(ts, kind="stable")
    return np.asarray(ts)[order], np.asarray(vs, dtype=float).reshape(len(ts), -1)[order]
