"""`amsitl campaign` on a real local Ray instance (one start for the module, two workers).

2 seeds x 2 laws x 2 payloads, 2 s each: every row equals the direct in-process run
bit for bit (payload 0: `amsitl reproduce`'s own `run_laws`), a second invocation runs
nothing, and an absurd disturbance gain is a ``diverged`` row in a campaign that finishes.
"""

from __future__ import annotations

import csv
import json
import math

import pyarrow.parquet as pq
import pytest

from deploy.campaign import flat_metrics, run_campaign, start_ray
from deploy.cli import main
from deploy.reproduce import run_laws
from deploy.scenario import Scenario, metrics, run_in_process

SPEC = """
[campaign]
name = "suite"
duration_s = 2.0

[factors]
seed = { range = [0, 2] }
law = ["adaptive", "pid"]
payload_kg = [0.0, 0.1]
"""
ABSURD = """
[campaign]
name = "absurd"
duration_s = 2.0
disturbance_gain = 1e6     # K_w of eq. (73) times a million, from t = 0
disturbance_start_s = 0.0
[factors]
law = ["adaptive"]
"""


@pytest.fixture(scope="module")
def ray_session():
    import ray

    start_ray(2, None)
    try:
        yield ray
    finally:
        ray.shutdown()


@pytest.fixture(scope="module")
def campaign(ray_session, tmp_path_factory):
    root = tmp_path_factory.mktemp("campaign")
    spec = root / "suite.toml"
    spec.write_text(SPEC)
    out = root / "out"
    code = run_campaign(spec, out, workers=2)
    return spec, out, code


def _rows(out):
    return pq.read_table(out / "runs.parquet").to_pylist()


def _direct(args: tuple[int, str, float]) -> tuple[str, float | None, dict]:
    """The in-process run of one (seed, law, payload): outcome kind, time, flat metrics."""
    seed, law, payload = args
    if payload == 0.0:  # exactly `amsitl reproduce --seed S --duration 2`'s computation
        results, _ = run_laws(Scenario(seed=seed, duration_s=2.0), laws=(law,))
        m = dict(results[law])
        m.pop("wall_time_s")
        m.pop("lost_t_s")  # reproduce's own (the campaign rows have ee max instead)
    else:
        m = metrics(run_in_process(law, Scenario(seed=seed, duration_s=2.0, payload_kg=payload)))
    outcome = m.pop("outcome")
    return outcome["kind"], outcome["t_s"], flat_metrics(m)


def test_every_row_is_the_direct_run_bit_for_bit(campaign):
    from concurrent.futures import ProcessPoolExecutor

    _, out, code = campaign
    assert code == 0
    rows = _rows(out)
    settings = [(r["seed"], r["law"], r["payload_kg"]) for r in rows]
    assert sorted(settings) == [
        (s, law, p) for s in (0, 1) for law in ("adaptive", "pid") for p in (0.0, 0.1)
    ]
    with ProcessPoolExecutor(max_workers=2) as pool:
        direct = list(pool.map(_direct, settings))
    for row, (kind, t_s, expected) in zip(rows, direct, strict=True):
        assert (row["outcome"], row["outcome_t_s"]) == (kind, t_s)
        assert {k: row[k] for k in expected} == expected, row["key"]
    # the CSV carries the same bits (repr of each float)
    with open(out / "runs.csv") as f:
        for row, text in zip(rows, csv.DictReader(f), strict=True):
            assert float(text["ee_pos_err_rms_m"]) == row["ee_pos_err_rms_m"]
            assert text["key"] == row["key"]


def test_outputs_and_a_second_invocation_runs_nothing(campaign, capsys):
    spec, out, _ = campaign
    md = (out / "summary.md").read_text()
    assert "| law=adaptive, payload_kg=0.1 | 2 |" in md
    assert (out / "errors_by_group.png").stat().st_size > 10_000
    assert (out / "vs_payload_kg.png").stat().st_size > 10_000
    before = {p.name: p.stat().st_mtime_ns for p in (out / "rows").glob("*.json")}
    assert len(before) == 8
    capsys.readouterr()
    import io

    log = io.StringIO()
    assert run_campaign(spec, out, workers=2, stream=log) == 0
    assert "8 already in" in log.getvalue() and "0 to run" in log.getvalue()
    assert "ran " not in log.getvalue()
    after = {p.name: p.stat().st_mtime_ns for p in (out / "rows").glob("*.json")}
    assert after == before


def test_an_absurd_disturbance_is_a_diverged_row_and_the_campaign_finishes(
    ray_session, tmp_path, capsys
):
    spec = tmp_path / "absurd.toml"
    spec.write_text(ABSURD)
    out = tmp_path / "out"
    argv = ["campaign", str(spec), "--out", str(out), "--workers", "2", "--record-worst", "1"]
    assert main(argv) == 0
    (row,) = _rows(out)
    assert row["outcome"] == "diverged"
    assert 0.0 < row["outcome_t_s"] < 2.0 and row["outcome_reason"]
    assert row["flown_s"] < 2.0
    assert math.isfinite(row["ee_pos_err_max_m"])
    (stored,) = (out / "rows").glob("*.json")
    assert json.loads(stored.read_text())["outcome"] == "diverged"
    md = (out / "summary.md").read_text()
    assert "| law=adaptive | 1 | 0 | 1 | 0 | 0 | 0 |" in md  # runs, ok, diverged, crashed, error
    # --record-worst: the diverged run again, with the Rerun recording on
    recording = out / "worst" / f"{row['key']}.rrd"
    assert recording.stat().st_size > 10_000
    assert "differs from its row" not in capsys.readouterr().err


def _die(*_args):
    import os

    os._exit(3)  # the worker process dies mid-run (a segfault, the OOM killer)


def test_a_worker_that_dies_is_an_error_row(ray_session, tmp_path):
    from deploy.campaign import Driver
    from deploy.campaign_runs import Inputs
    from deploy.campaign_spec import load_spec

    spec = tmp_path / "one.toml"
    spec.write_text('[campaign]\nduration_s = 0.1\n[factors]\nlaw = ["adaptive"]\n')
    campaign = load_spec(spec)
    driver = Driver(campaign, Inputs(tmp_path), workers=1, local=True)
    driver._run = ray_session.remote(num_cpus=1, max_retries=0)(_die)
    rows: list[dict] = []
    driver.run(list(campaign.runs), rows.append)
    (row,) = rows
    assert row["outcome"] == "error" and row["key"] == campaign.runs[0].key
    assert "Worker" in row["outcome_reason"] or "died" in row["outcome_reason"]
