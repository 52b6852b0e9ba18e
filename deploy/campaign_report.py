"""What `amsitl campaign` writes: ``runs.parquet``, ``runs.csv``, ``summary.md`` and PNG plots.

Pure functions of the rows (dicts, one per run: settings, outcome, metrics, wall
time, `deploy.campaign.run_row`). List-valued settings are written as JSON text in
both tables. Statistics are over the ``ok`` runs of a group (diverged, crashed and
error runs are counted, and listed among the worst; so are ok runs whose end-effector
strayed beyond `LOST_CM`, since ``ok`` only says that the physics held).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

#: (column, heading, scale) of the metrics the summary and the plots show.
MAIN_METRICS = (
    ("ee_pos_err_peak_after_20s_m", "ee peak after 20 s [cm]", 100.0),
    ("ee_pos_err_rms_m", "ee RMS [cm]", 100.0),
    ("ee_pos_err_max_m", "ee max [cm]", 100.0),
    ("ee_pos_err_final_hover_mean_m", "ee final hover mean [mm]", 1000.0),
    ("ee_ori_err_peak_after_20s_rad", "ori peak after 20 s [rad]", 1.0),
    ("lowlevel_rms.vehicle_position_m", "vehicle RMS [cm]", 100.0),
    ("saturated_steps", "saturated steps", 1.0),
    ("payload_estimate_kg", "payload estimate [kg]", 1.0),
)
FIRST = ("index", "key")
OUTCOME = ("outcome", "outcome_t_s", "outcome_reason")
LAST = ("wall_s", "host", "code_commit", "code_root")
#: An ok run (the physics held) whose end-effector strayed this far flew off the task
#: (`deploy.reproduce.DIVERGED_EE_ERROR_M`): counted apart in the summary.
LOST_CM = 50.0
#: Order of the worst runs: lost runs first, then the largest peak.
SEVERITY = {"crashed": 0, "diverged": 1, "ok": 2}


def columns(rows: list[dict], setting_keys: list[str]) -> list[str]:
    """Column order: index, key, the settings, the outcome, the metrics, wall time, provenance."""
    fixed = {*FIRST, *setting_keys, *OUTCOME, *LAST}
    metrics: list[str] = []
    for row in rows:
        metrics += [c for c in row if c not in fixed and c not in metrics]
    return [*FIRST, *setting_keys, *OUTCOME, *metrics, *LAST]


def _cell(v):
    return json.dumps(v) if isinstance(v, (list, dict)) else v


def write_tables(rows: list[dict], cols: list[str], out: Path) -> list[Path]:
    """``runs.parquet`` (pyarrow) and ``runs.csv``: one row per run, in run order."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    data = {c: [_cell(r.get(c)) for r in rows] for c in cols}
    table = pa.table({c: pa.array(v, from_pandas=False) for c, v in data.items()})
    pq.write_table(table, out / "runs.parquet")
    with open(out / "runs.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for i in range(len(rows)):
            w.writerow(["" if data[c][i] is None else data[c][i] for c in cols])  # repr: exact
    return [out / "runs.parquet", out / "runs.csv"]


def group_keys(campaign) -> list[str]:
    """The grid factors a summary groups by (all but ``seed``, whose runs are pooled)."""
    return [k for k in campaign.factors if k != "seed"]


def _label(row: dict, keys: list[str]) -> str:
    return ", ".join(f"{k}={_cell(row[k])}" for k in keys) or "all runs"


def _finite(rows: list[dict], col: str) -> np.ndarray:
    v = [r.get(col) for r in rows if r["outcome"] == "ok"]
    return np.array([x for x in v if isinstance(x, (int, float)) and math.isfinite(x)], float)


def worst_rows(rows: list[dict], k: int) -> list[dict]:
    """The ``k`` worst runs that flew: crashed, then diverged (earliest first), then by peak."""

    def rank(r: dict):
        peak = r.get("ee_pos_err_peak_after_20s_m")
        peak = r.get("ee_pos_err_max_m") if peak is None else peak
        t = r.get("outcome_t_s")
        return (SEVERITY[r["outcome"]], math.inf if t is None else t, -(peak or 0.0))

    flown = [r for r in rows if r["outcome"] in SEVERITY]
    return sorted(flown, key=rank)[:k]


def _fmt(x: float) -> str:
    return f"{x:.3g}" if math.isfinite(x) else "n/a"


def summary_markdown(campaign, rows: list[dict], *, worst: int = 10) -> str:
    """``summary.md``: per group, count, outcomes, median / p95 / max; the worst runs; errors."""
    keys = group_keys(campaign)
    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(_label(r, keys), []).append(r)
    kinds = ("ok", "diverged", "crashed", "error")
    lines = [
        f"# Campaign {campaign.name}",
        "",
        f"{len(rows)} of {len(campaign.runs)} runs done. Groups: {', '.join(keys) or 'none'}"
        + (f"; pooled over {', '.join(k for k in ('seed', *campaign.sampled) if k in campaign.factors or k in campaign.sampled)}" if rows else "")
        + ". Median / p95 / max over the ok runs of each group. Written by `amsitl campaign`.",
        "",
        "| group | runs | " + " | ".join(kinds) + f" | ok, ee max > {LOST_CM:g} cm | "
        + " | ".join(h for _, h, _ in MAIN_METRICS) + " |",
        "|---|" + "---:|" * (2 + len(kinds) + len(MAIN_METRICS)),
    ]  # fmt: skip
    for label, members in groups.items():
        counts = [str(sum(r["outcome"] == k for r in members)) for k in kinds]
        far = _finite(members, "ee_pos_err_max_m") > 0.01 * LOST_CM
        counts.append(str(int(np.count_nonzero(far))))
        stats = []
        for col, _, scale in MAIN_METRICS:
            v = scale * _finite(members, col)
            stats.append(
                " / ".join(_fmt(x) for x in (np.median(v), np.percentile(v, 95), v.max()))
                if v.size
                else "n/a"
            )
        lines.append(f"| {label} | {len(members)} | " + " | ".join(counts + stats) + " |")
    shown = [
        k for k in (*keys, "seed", *campaign.sampled) if k in (*campaign.factors, *campaign.sampled)
    ]
    bad = worst_rows(rows, worst)
    lines += ["", f"## The {len(bad)} worst runs", ""]
    lines += [
        "| key | "
        + " | ".join(shown)
        + " | outcome | t [s] | ee peak after 20 s [cm] | ee max [cm] | reason |"
    ]
    lines += ["|---|" + "---|" * (len(shown) + 5)]
    for r in bad:
        peak, top = r.get("ee_pos_err_peak_after_20s_m"), r.get("ee_pos_err_max_m")
        lines.append(
            f"| {r['key']} | " + " | ".join(str(_cell(r[k])) for k in shown)
            + f" | {r['outcome']} | {'' if r.get('outcome_t_s') is None else _fmt(r['outcome_t_s'])}"
            + f" | {'n/a' if peak is None else _fmt(100 * peak)} | {'n/a' if top is None else _fmt(100 * top)}"
            + f" | {r.get('outcome_reason', '')} |"
        )  # fmt: skip
    errors = [r for r in rows if r["outcome"] == "error"]
    if errors:
        lines += ["", f"## {len(errors)} runs in error (run again on the next invocation)", ""]
        lines += [f"- {r['key']} ({_label(r, shown)}): {r['outcome_reason']}" for r in errors]
    return "\n".join(lines) + "\n"


def write_plots(campaign, rows: list[dict], out: Path) -> list[Path]:
    """``errors_by_group.png`` (box plots per group, law first) and ``vs_<factor>.png``
    (each main metric against each numeric factor but the seed, ok runs, colour = law)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in rows if r["outcome"] == "ok"]
    if not ok:
        return []
    keys = group_keys(campaign)
    keys = sorted(keys, key=lambda k: k != "law")
    labels = sorted({_label(r, keys) for r in ok})
    paths = []
    fig, axes = plt.subplots(2, 1, figsize=(max(6, 1.0 * len(labels) + 2), 8), squeeze=False)
    for ax, (col, head, scale) in zip(axes[:, 0], MAIN_METRICS[:2], strict=True):
        data = [scale * _finite([r for r in ok if _label(r, keys) == lab], col) for lab in labels]
        ax.boxplot(data, showfliers=True)
        ax.set_xticks(
            range(1, len(labels) + 1), [lab.replace(", ", "\n") for lab in labels], fontsize=7
        )
        ax.set_ylabel(head)
        ax.grid(axis="y", alpha=0.3)
        _log_if_spread(ax, np.concatenate(data))
    axes[0, 0].set_title(f"{campaign.name}: end-effector error per group (ok runs)")
    fig.tight_layout()
    paths.append(out / "errors_by_group.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    numeric = [
        k for k in (*campaign.factors, *campaign.sampled)
        if k != "seed" and all(isinstance(r.get(k), (int, float)) and not isinstance(r.get(k), bool) for r in ok)
    ]  # fmt: skip
    laws = sorted({r["law"] for r in ok})
    for k in numeric:
        cols = math.ceil(len(MAIN_METRICS) / 2)
        fig, axes = plt.subplots(2, cols, figsize=(4.3 * cols, 7), squeeze=False)
        for ax in axes.ravel()[len(MAIN_METRICS) :]:
            ax.set_visible(False)
        for ax, (col, head, scale) in zip(axes.ravel(), MAIN_METRICS, strict=False):
            ys = []
            for law in laws:
                pts = [(r[k], r.get(col)) for r in ok if r["law"] == law and r.get(col) is not None]
                if pts:
                    x, y = np.array(pts, float).T
                    ax.plot(x, scale * y, "o", ms=3, alpha=0.6, label=law)
                    ys.append(scale * y)
            _log_if_spread(ax, np.concatenate(ys) if ys else np.array([]))
            ax.set_xlabel(k)
            ax.set_ylabel(head)
            ax.grid(alpha=0.3)
        handles = max(
            (ax.get_legend_handles_labels() for ax in axes.ravel()), key=lambda h: len(h[0])
        )
        if handles[0]:
            fig.legend(*handles, loc="upper right", fontsize=8)
        fig.suptitle(f"{campaign.name}: metrics against {k} (ok runs)")
        fig.tight_layout()
        paths.append(out / f"vs_{k}.png")
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths


def _log_if_spread(ax, values: np.ndarray) -> None:
    """A log axis when positive values span more than a decade (lost runs sit far above)."""
    if values.size and values.min() > 0 and values.max() > 10 * values.min():
        ax.set_yscale("log")


def write_all(campaign, rows: list[dict], out: Path) -> list[Path]:
    """Tables, summary and plots of the rows done so far (in run order)."""
    from deploy.campaign_runs import SETTINGS

    setting_keys = sorted({*SETTINGS, *(k for r in campaign.runs for k in r.settings)})
    files = write_tables(rows, columns(rows, setting_keys), out)
    (out / "summary.md").write_text(summary_markdown(campaign, rows))
    files.append(out / "summary.md")
    return files + write_plots(campaign, rows, out)
