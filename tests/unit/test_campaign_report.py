"""What a campaign writes, from rows made by hand; a run that raises is an error row."""

from __future__ import annotations

import csv
import io
from types import SimpleNamespace

import numpy as np
import pyarrow.parquet as pq

from controller.gains_file import load_gains
from deploy.campaign import Progress, RowStore, run_row
from deploy.campaign_report import columns, summary_markdown, worst_rows, write_tables
from deploy.campaign_spec import Run
from deploy.scenario import Scenario


def _row(i, law, payload, outcome="ok", peak=0.01, t=None):
    return {
        "index": i,
        "key": f"k{i}",
        "law": law,
        "payload_kg": payload,
        "seed": i,
        "payload_offset_m": [0.0, 0.0, 0.0],
        "outcome": outcome,
        "outcome_t_s": t,
        "outcome_reason": "" if outcome == "ok" else "why",
        "ee_pos_err_peak_after_20s_m": peak,
        "ee_pos_err_rms_m": peak / 3 if peak is not None else None,
        "ee_pos_err_max_m": 2 * peak if peak is not None else 1.0,
        "lowlevel_rms.vehicle_position_m": 0.001,
        "saturated_steps": 0,
        "wall_s": 1.0,
    }


CAMPAIGN = SimpleNamespace(
    name="t", runs=[None] * 6, factors=("seed", "law", "payload_kg"), sampled=()
)


def test_summary_groups_counts_and_statistics():
    peaks = [0.01, 0.02, 0.04]
    rows = [_row(i, "adaptive", 0.0, peak=p) for i, p in enumerate(peaks)]
    rows += [_row(3, "pid", 0.0), _row(4, "pid", 0.0, "diverged", None, 1.5)]
    rows += [_row(5, "pid", 0.0, "error", None)]
    md = summary_markdown(CAMPAIGN, rows)
    far = summary_markdown(CAMPAIGN, [_row(0, "pid", 0.0, peak=0.3)])  # ee max 60 cm
    assert "| law=pid, payload_kg=0.0 | 1 | 1 | 0 | 0 | 0 | 1 |" in far
    p95 = np.percentile(np.array(peaks) * 100, 95)
    line = next(x for x in md.splitlines() if x.startswith("| law=adaptive, payload_kg=0.0 |"))
    assert line.startswith("| law=adaptive, payload_kg=0.0 | 3 | 3 | 0 | 0 | 0 | 0 | ")
    assert f"2 / {p95:.3g} / 4 |" in line  # median / p95 / max of the peak [cm]
    pid = next(x for x in md.splitlines() if x.startswith("| law=pid"))
    assert pid.startswith("| law=pid, payload_kg=0.0 | 3 | 1 | 1 | 0 | 1 | 0 | 1 / 1 / 1 |")
    assert "6 of 6 runs done" in md and "k5 (" in md  # the error listed with its reason


def test_worst_runs_lost_first_then_by_peak():
    rows = [
        _row(0, "a", 0.0, peak=0.01),
        _row(1, "a", 0.0, "diverged", None, 3.0),
        _row(2, "a", 0.0, peak=0.05),
        _row(3, "a", 0.0, "crashed", None, 9.0),
        _row(4, "a", 0.0, "diverged", None, 1.0),
        _row(5, "a", 0.0, "error", None),
    ]
    assert [r["key"] for r in worst_rows(rows, 10)] == ["k3", "k4", "k1", "k2", "k0"]
    assert [r["key"] for r in worst_rows(rows, 2)] == ["k3", "k4"]


def test_tables_keep_every_bit(tmp_path):
    rows = [_row(0, "adaptive", 0.1, peak=0.1 + 0.2), _row(1, "pid", 0.0, "error", None)]
    cols = columns(rows, ["law", "payload_kg", "payload_offset_m", "seed"])
    assert cols[:6] == ["index", "key", "law", "payload_kg", "payload_offset_m", "seed"]
    write_tables(rows, cols, tmp_path)
    back = pq.read_table(tmp_path / "runs.parquet").to_pylist()
    assert back[0]["ee_pos_err_peak_after_20s_m"] == 0.1 + 0.2
    assert back[0]["payload_offset_m"] == "[0.0, 0.0, 0.0]"
    assert back[1]["ee_pos_err_peak_after_20s_m"] is None
    with open(tmp_path / "runs.csv") as f:
        text = list(csv.DictReader(f))
    assert float(text[0]["ee_pos_err_peak_after_20s_m"]) == 0.1 + 0.2
    assert text[1]["ee_pos_err_peak_after_20s_m"] == "" and text[1]["outcome"] == "error"


def test_a_run_that_raises_is_an_error_row_with_its_reason():
    run = Run(0, "k", {"law": "nonsense"})
    row = run_row(run, "nonsense", Scenario(duration_s=0.1), load_gains())
    assert row["outcome"] == "error" and row["key"] == "k"
    assert "nonsense" in row["outcome_reason"]
    assert row["wall_s"] >= 0.0


def test_rows_are_stored_one_file_per_key_and_progress_counts(tmp_path):
    store = RowStore(tmp_path)
    store.save({"key": "a", "outcome": "ok", "x": 0.1 + 0.2})
    (store.dir / "torn.json").write_text('{"key": ')
    assert store.load() == {"a": {"key": "a", "outcome": "ok", "x": 0.1 + 0.2}}
    out = io.StringIO()
    p = Progress(5, 1, out)
    for kind in ("ok", "diverged", "crashed", "error"):
        p.update({"outcome": kind})
    assert out.getvalue().splitlines()[-1].startswith("[")
    assert "5/5  ok 1  diverged 1  crashed 1  failed 1  ETA 0m00s" in out.getvalue()
