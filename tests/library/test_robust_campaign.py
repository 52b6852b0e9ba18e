"""The short robustness campaign (issue 14): no divergence, adaptive at most model-based.

`docs/campaigns/robust_suite.toml` (2 seeds x 2 laws x payload 0 / 0.25 kg, 22 s: the
helix and the onset of eq. 73's disturbance at 20 s), each
run exactly the row `amsitl campaign` would write (`deploy.campaign.run_row`), flown on
two local processes rather than Ray (a Ray start costs more than the runs). The long
tables (seeds 0-9, 60 s) are figures in docs/assumptions.md, from the committed specs.
"""

from __future__ import annotations

import statistics
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import pytest

from deploy.campaign import run_row
from deploy.campaign_runs import Inputs
from deploy.campaign_spec import load_spec

SPEC = Path(__file__).resolve().parents[2] / "docs" / "campaigns" / "robust_suite.toml"


def _fly(run):
    law, scenario, config = Inputs(SPEC.parent).build(run.settings)
    return run_row(run, law, scenario, config)


def test_short_campaign_no_divergence_and_adaptive_at_most_model_based():
    campaign = load_spec(SPEC)
    assert len(campaign.runs) == 8
    with ProcessPoolExecutor(max_workers=2) as pool:
        rows = list(pool.map(_fly, campaign.runs))
    for r in rows:
        assert r["outcome"] == "ok", r
        assert r["ee_pos_err_max_m"] < 0.5, r  # flew the task, not only held the physics
    # Measured (seeds 0-1): peak after 20 s 0.94-0.99 / 1.26-1.30 cm nominal, 1.31-1.49 /
    # 1.74-1.79 cm with 0.25 kg; RMS 2.8 / 3.3 mm and 12.2 / 13.9 mm.
    for payload in (0.0, 0.25):
        for metric in ("ee_pos_err_peak_after_20s_m", "ee_pos_err_rms_m"):
            median = {
                law: statistics.median(
                    r[metric] for r in rows if r["law"] == law and r["payload_kg"] == payload
                )
                for law in ("adaptive", "model_based")
            }
            assert median["adaptive"] <= median["model_based"], (payload, metric, median)


ISSUE_14_SPECS = [
    ("ablation.toml", 280),
    ("ablation_pid.toml", 160),
    ("clik_kp12.toml", 40),
    ("disturbance_feedforward.toml", 40),
    ("position_force.toml", 200),
    ("adaptive_payload.toml", 160),
    ("adaptive_q.toml", 60),
    ("adaptive_rows.toml", 18),
    ("adaptive_short.toml", 18),
    ("adaptive_wrist_observer.toml", 36),
    ("payload_estimate.toml", 360),
    ("payload_estimate_parts.toml", 150),
    ("pid_baseline.toml", 20),
    ("posture.toml", 40),
    ("posture60.toml", 20),
    ("posture60_nominal.toml", 20),
    ("robust_suite.toml", 8),
    ("tilt_reference.toml", 120),
    ("tilt_reference_parts.toml", 72),
    ("tilt_reference_heavy.toml", 12),
    ("vehicle_rows.toml", 120),
    ("wrist_observer20.toml", 160),
]


@pytest.mark.parametrize(("name", "count"), ISSUE_14_SPECS)
def test_the_issue_14_specs_validate(name, count):
    assert len(load_spec(SPEC.parent / name).runs) == count


def test_every_committed_spec_is_validated_somewhere():
    # the issue-14 list above, and the two tests/unit/test_campaign_spec.py checks
    checked = {name for name, _ in ISSUE_14_SPECS} | {"robustness.toml", "bench40.toml"}
    assert {p.name for p in SPEC.parent.glob("*.toml")} == checked
