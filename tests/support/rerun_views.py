"""Does every view of a recording's own blueprint have data? (Rerun's reader, any .rrd).

`empty_views(path)` reads the blueprint(s) stored in the file (what the viewer
lays out: each view's class, name, origin and overridden entities) and the
recording's temporal rows, and returns the views that would draw nothing.
It knows nothing of how the file was made, so it checks `amsitl sitl`'s merged
``run.rrd``, ``amsitl reproduce``'s ``<law>.rrd`` and any other RunRecorder file
(e.g. a campaign's recordings) alike::

    from tests.support.rerun_views import assert_every_view_has_data
    assert_every_view_has_data(path)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from rerun.chunk import RrdReader

from tests.support.rerun_rows import rows_per_entity

#: Temporal rows a view needs to draw something: a line needs two points.
MIN_ROWS = {"TimeSeries": 2}


@dataclass(frozen=True)
class View:
    """One view of a stored blueprint."""

    kind: str  # Rerun's class identifier: "3D", "TimeSeries", "TextLog", ...
    name: str
    origin: str  # entity path, with a leading "/"
    overrides: tuple[str, ...] = ()  # entities with per-view overrides, leading "/"


def _first(value: list | None) -> str:
    return str(value[0]) if value else ""


def blueprint_entities(path: Path) -> list[dict[str, dict[str, list]]]:
    """Each blueprint stored in ``path`` as {entity path: {component: its last value}}."""
    reader = RrdReader(path)
    out = []
    for store in reader.blueprints():
        entities: dict[str, dict[str, list]] = {}
        for chunk in reader.stream(store=store):
            batch = chunk.to_record_batch()
            cols = entities.setdefault(chunk.entity_path, {})
            for name in batch.schema.names:
                if ":" in name:
                    cols[name.split(":", 1)[1]] = batch.column(name).to_pylist()[-1]
        out.append(entities)
    return out


def views_by_id(entities: dict[str, dict[str, list]]) -> dict[str, View]:
    """The views of one blueprint (`blueprint_entities`), by their entity path ``view/<id>``."""
    overrides: dict[str, set[str]] = {}
    for e in entities:
        parts = e.strip("/").split("/")
        if parts[0] == "view" and parts[2:4] == ["ViewContents", "overrides"]:
            # .../overrides/<entity path>/<what>: the entity is all but the last part
            overrides.setdefault(parts[1], set()).add("/" + "/".join(parts[4:-1]))
    views = {}
    for e, cols in entities.items():
        parts = e.strip("/").split("/")
        if parts[0] == "view" and len(parts) == 2:
            views[f"view/{parts[1]}"] = View(
                kind=_first(cols.get("class_identifier")),
                name=_first(cols.get("display_name")),
                origin="/" + _first(cols.get("space_origin")).strip("/"),
                overrides=tuple(sorted(overrides.get(parts[1], ()))),
            )
    return views


def blueprint_views(path: Path) -> list[View]:
    """The views of every blueprint stored in ``path``.

    The processes of a run may each store the same blueprint: each view is listed once.
    """
    views = [v for bp in blueprint_entities(path) for v in views_by_id(bp).values()]
    return list(dict.fromkeys(views))


def rows_under(rows: dict[str, int], entity: str) -> int:
    """Temporal rows of ``entity`` and its descendants (``rows``: `rows_per_entity`)."""
    if entity == "/":
        return sum(rows.values())
    return sum(n for e, n in rows.items() if e == entity or e.startswith(entity + "/"))


def empty_views(path: Path) -> list[str]:
    """Each view of the file's blueprint(s) that would draw nothing, as a line of text.

    A view is empty when its origin (and everything below it) has fewer temporal
    rows than `MIN_ROWS` asks for its kind (default 1), or when an entity it
    overrides has none. A file without a blueprint is reported too.
    """
    views = blueprint_views(path)
    if not views:
        return [f"{path}: no blueprint with views"]
    rows = rows_per_entity(path)
    out = []
    for v in views:
        need = MIN_ROWS.get(v.kind, 1)
        have = rows_under(rows, v.origin)
        if have < need:
            out.append(f"{v.kind} view {v.name!r}: {have} rows under {v.origin} (needs {need})")
        for entity in v.overrides:
            if rows_under(rows, entity) == 0:
                out.append(f"{v.kind} view {v.name!r}: no rows for its override {entity}")
    return out


def assert_every_view_has_data(path: Path) -> list[View]:
    """Assert `empty_views` is empty; the views, for further checks."""
    empty = empty_views(path)
    assert not empty, f"{path}: views without data:\n" + "\n".join(empty)
    return blueprint_views(path)
