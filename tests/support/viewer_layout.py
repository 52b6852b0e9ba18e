"""Where each view of a recording's blueprint lands on a screenshot, and whether it shows data.

`panel_boxes` lays the blueprint stored in a .rrd out the way the viewer does
(Horizontal / Vertical containers split by their shares, equal by default; a
Grid in ``grid_columns`` columns of equal rows) over the viewport part of the
screenshot, between the viewer's top bar and its collapsed time panel.
`empty_panels` then looks inside each view, below its title bar and with a
margin for the separators, for the pixels data draws: coloured ones (series
lines, the 3D scene; the text log's level and time badges of its rows), which
the viewer's grey chrome, axes and an empty view do not have. A time series
must also run across the right half of its view (coloured pixels in
`MIN_SPREAD` of those pixel columns): Rerun draws the legend, whose coloured
dots alone must not pass for a plot, on the left.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tests.support.rerun_views import View, blueprint_entities, views_by_id

#: The viewer's chrome at the screenshot's scale [px] (rerun 0.4x web viewer).
TOP_BAR_PX = 37
TIME_PANEL_PX = 30
VIEW_TITLE_PX = 26
#: The text log's column header row below the title [px].
TEXT_LOG_HEADER_PX = 34
MARGIN_PX = 6
#: Share of a view's inner area that must be coloured for it to show data.
MIN_COLOURED = {"TextLog": 0.002}
DEFAULT_MIN_COLOURED = 0.003
#: Share of the pixel columns of a view's right half that must hold a coloured pixel.
MIN_SPREAD = {"TimeSeries": 0.2}  # a legend never reaches the right half: any plot there

_KINDS = {1: "tabs", 2: "horizontal", 3: "vertical", 4: "grid"}


@dataclass(frozen=True)
class Panel:
    """A view and its box on the screenshot: x0, y0, x1, y1 [px], x1/y1 exclusive."""

    view: View
    box: tuple[int, int, int, int]


def _shares(values: list | None, n: int) -> np.ndarray:
    w = np.asarray(values if values else [1.0] * n, dtype=float)[:n]
    return np.concatenate(([0.0], np.cumsum(w / w.sum())))


def layout(entities: dict[str, dict[str, list]], box: tuple[float, ...]) -> list[tuple]:
    """(view path, box) of every view of one blueprint (`blueprint_entities`) within ``box``."""
    containers = {e.strip("/"): c for e, c in entities.items() if e.startswith("/container/")}
    children = {x for c in containers.values() for x in (c.get("contents") or [])}
    roots = [k for k in containers if k not in children]
    if len(roots) != 1:
        raise ValueError(f"expected one root container, found {len(roots)}")
    out: list[tuple] = []

    def place(item: str, b: tuple[float, ...]) -> None:
        if item.startswith("view/"):
            out.append((item, b))
            return
        c = containers[item]
        kind = _KINDS.get(int(c["container_kind"][0]), "tabs")
        items = list(c.get("contents") or [])
        x0, y0, x1, y1 = b
        if kind == "tabs":  # only the active tab shows: the first
            items = items[:1]
            kind = "vertical"
        if kind == "horizontal":
            s = _shares(c.get("col_shares"), len(items))
            for i, it in enumerate(items):
                place(it, (x0 + s[i] * (x1 - x0), y0, x0 + s[i + 1] * (x1 - x0), y1))
        elif kind == "vertical":
            s = _shares(c.get("row_shares"), len(items))
            for i, it in enumerate(items):
                place(it, (x0, y0 + s[i] * (y1 - y0), x1, y0 + s[i + 1] * (y1 - y0)))
        else:
            cols = int((c.get("grid_columns") or [math.ceil(math.sqrt(len(items)))])[0])
            rows = math.ceil(len(items) / cols)
            sx, sy = _shares(c.get("col_shares"), cols), _shares(c.get("row_shares"), rows)
            for i, it in enumerate(items):
                r, k = divmod(i, cols)
                place(
                    it,
                    (x0 + sx[k] * (x1 - x0), y0 + sy[r] * (y1 - y0),
                     x0 + sx[k + 1] * (x1 - x0), y0 + sy[r + 1] * (y1 - y0)),
                )  # fmt: skip

    place(roots[0], box)
    return out


def panel_boxes(path: Path, size_px: tuple[int, int]) -> list[Panel]:
    """Each view of the first blueprint in ``path`` on a screenshot of ``size_px`` (w, h)."""
    entities = blueprint_entities(path)[0]
    views = views_by_id(entities)
    w, h = size_px
    viewport = (0.0, float(TOP_BAR_PX), float(w), float(h - TIME_PANEL_PX))
    return [
        Panel(views[item], tuple(round(float(v)) for v in b))
        for item, b in layout(entities, viewport)
    ]


def inner_box(panel: Panel) -> tuple[int, int, int, int]:
    """Where a view draws its data: below its title bar (and a text log's header), inset."""
    x0, y0, x1, y1 = panel.box
    top = VIEW_TITLE_PX + (TEXT_LOG_HEADER_PX if panel.view.kind == "TextLog" else 0)
    return x0 + MARGIN_PX, y0 + top + MARGIN_PX, x1 - MARGIN_PX, y1 - MARGIN_PX


def coloured_share(rgb: np.ndarray, box: tuple[int, int, int, int]) -> float:
    """Share of clearly coloured pixels (max - min channel > 60) of ``rgb`` (H, W, 3) in ``box``."""
    x0, y0, x1, y1 = box
    region = rgb[y0:y1, x0:x1]
    if region.size == 0:
        return 0.0
    return float(np.mean(region.max(axis=2) - region.min(axis=2) > 60))


def coloured_columns(rgb: np.ndarray, box: tuple[int, int, int, int]) -> float:
    """Share of the pixel columns of ``box`` holding at least one clearly coloured pixel."""
    x0, y0, x1, y1 = box
    region = rgb[y0:y1, x0:x1]
    if region.size == 0:
        return 0.0
    return float(np.mean(np.any(region.max(axis=2) - region.min(axis=2) > 60, axis=0)))


def empty_panels(rgb: np.ndarray, panels: list[Panel]) -> list[str]:
    """Each panel that shows no data (see the module docstring), as a line of text."""
    out = []
    for p in panels:
        box, kind = inner_box(p), p.view.kind
        need = MIN_COLOURED.get(kind, DEFAULT_MIN_COLOURED)
        share = coloured_share(rgb, box)
        right = ((box[0] + box[2]) // 2, *box[1:])
        spread, need_spread = coloured_columns(rgb, right), MIN_SPREAD.get(kind, 0.0)
        if share < need or spread < need_spread:
            out.append(
                f"{kind} view {p.view.name!r} at {p.box}: {share:.2%} coloured "
                f"(needs {need:.2%}), across {spread:.0%} of its right half (needs {need_spread:.0%})"
            )
    return out
