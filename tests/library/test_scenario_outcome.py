"""The in-process run ends with an outcome: a diverged plant stops it, as in the plant process."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import deploy.reproduce
from deploy.reproduce import assess, reproduce, results_markdown
from deploy.scenario import (
    SERIES,
    Outcome,
    RunLog,
    Scenario,
    case_study_helix,
    final_rest_start,
    metrics,
    run_in_process,
)
from plant.disturbances import DisturbanceConfig

# Eq. (73) with a gain 1e4 x the paper's: the explicit aerodynamic force overshoots and
# the state blows up (measured: 2.9 km/s at 1.595 s, past the guard's 200 m/s; under RK4
# MuJoCo's own check and reset at 1.596 s).
LOST = DisturbanceConfig(force_gain=1e5, t_w_s=0.5)


@pytest.fixture(scope="module")
def lost_log(tmp_path_factory) -> RunLog:
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(tmp_path_factory.mktemp("mujoco_log"))  # MuJoCo writes MUJOCO_LOG.TXT here
        return run_in_process("adaptive", Scenario(seed=0, duration_s=3.0, disturbances=LOST))


def test_a_diverged_run_stops_with_the_guards_outcome_and_only_what_was_flown(lost_log):
    out = lost_log.outcome
    assert out.kind == "diverged"
    assert out.reason.startswith(("vehicle speed", "MuJoCo warning: a NaN, Inf or huge value"))
    assert 0.5 < out.t_s < 3.0
    a = lost_log.arrays()
    n = len(a["t_s"])
    # the series end before the frame that diverged: no sample of MuJoCo's reset state
    assert n == round(out.t_s / 0.005) - 1 and lost_log.flown_s == pytest.approx(out.t_s - 0.005)
    assert np.all(np.diff(a["t_s"]) > 0) and a["t_s"][-1] < out.t_s
    for key in SERIES:
        assert len(a[key]) == n and np.all(np.isfinite(a[key].astype(float))), key


def test_metrics_of_a_diverged_run_say_so_and_cover_what_was_flown(lost_log):
    m = metrics(lost_log)
    assert m["outcome"] == {
        "kind": "diverged",
        "t_s": lost_log.outcome.t_s,
        "reason": lost_log.outcome.reason,
    }
    assert m["flown_s"] == lost_log.flown_s
    assert m["ee_pos_err_peak_after_20s_m"] is None  # it never reached 20 s
    assert m["ee_ori_err_peak_after_20s_rad"] is None
    assert m["control_steps"] == len(lost_log.t_s)
    assert math.isfinite(m["ee_pos_err_rms_m"]) and math.isfinite(m["thrust_max_n"])
    json.dumps(m)  # results.json material


def test_a_crashed_run_stops_with_the_sitl_plants_crash_outcome():
    # The paper's Taylor differentiator on the default before departure 15: the vehicle
    # flips within a second (ablation item 2; with departure 15 it flies)
    from pathlib import Path

    from deploy.campaign_runs import Inputs

    law, scenario, config = Inputs(Path(".")).build(
        {"law": "adaptive", "seed": 0, "duration_s": 3.0,
         "gains.model_based.reference_filter": "taylor",
         "gains.model_based.joint_feedback_in_vehicle_rows": "full",
         "gains.model_based.clik.tilt_compensation_damping": 0.25}
    )  # fmt: skip
    log = run_in_process(law, scenario, config=config)
    out = log.outcome
    # measured: "tilted 91 deg (limit 90 deg)" at 0.495 s (plant.guards.CrashDetector's words)
    assert out.kind == "crashed" and out.reason.startswith(("tilted", "hit the floor")), out
    assert 0.1 < out.t_s < 1.0
    assert len(log.t_s) == round(out.t_s / 0.005) - 1 and log.arrays()["t_s"][-1] < out.t_s
    m = metrics(log)
    assert m["outcome"]["kind"] == "crashed" and m["flown_s"] == log.flown_s
    assert m["ee_pos_err_peak_after_20s_m"] is None


def test_metrics_of_an_empty_log_are_none_not_a_crash():
    m = metrics(RunLog(outcome=Outcome("diverged", t_s=0.005, reason="x"), flown_s=0.0))
    assert m["control_steps"] == 0 and m["flown_s"] == 0.0
    assert m["ee_pos_err_rms_m"] is None and m["thrust_min_n"] is None
    assert m["lowlevel_rms"]["joints_rad"] is None
    assert m["disturbance_peak_n"] == {"x": None, "y": None, "z": None}


def test_a_flown_run_is_ok_and_its_log_keeps_its_series_only():
    log = run_in_process("pid", Scenario(seed=0, duration_s=0.1))
    assert log.outcome == Outcome("ok") and log.flown_s == pytest.approx(0.1)
    assert set(log.arrays()) == set(log.row(0)) == set(SERIES)
    assert "outcome" not in SERIES and "flown_s" not in SERIES
    m = metrics(log)
    assert m["outcome"] == {"kind": "ok", "t_s": None, "reason": ""} and m["flown_s"] == 0.1


def test_reproduce_reports_a_diverged_law_by_name_time_and_reason(tmp_path, monkeypatch, capsys):
    # Given a reproduction whose PID run loses the plant (the others fly)
    real = deploy.reproduce.run_in_process

    def run(law, scenario, **kw):
        if law == "pid":
            scenario = Scenario(
                seed=scenario.seed, duration_s=scenario.duration_s, disturbances=LOST
            )
        return real(law, scenario, **kw)

    monkeypatch.setattr(deploy.reproduce, "run_in_process", run)
    monkeypatch.chdir(tmp_path)
    # When it runs
    code = reproduce(tmp_path / "out", duration_s=2.5, jobs=1, rerun=False)
    # Then it fails, and says which law diverged, when and why, in every output
    assert code == 1
    printed = capsys.readouterr().out
    (line,) = [x for x in printed.splitlines() if x.startswith("pid")]
    doc = json.loads((tmp_path / "out" / "results.json").read_text())
    reason = doc["pid"]["outcome"]["reason"]
    assert "DIVERGED: physics diverged at t = 1." in line and reason and reason in line
    assert doc["pid"]["outcome"]["kind"] == "diverged"
    assert doc["adaptive"]["outcome"]["kind"] == "ok"
    (flies,) = [c for c in doc["checks"] if c["name"].startswith("pid flies")]
    assert not flies["passed"] and "diverged at t = 1." in flies["detail"]
    md = (tmp_path / "out" / "results.md").read_text()
    assert "(diverged)" in md and "FAIL: pid flies the helix" in md


def test_assess_and_markdown_take_a_run_lost_at_once():
    lost = metrics(RunLog(outcome=Outcome("diverged", t_s=0.005, reason="why"), flown_s=0.0))
    checks = assess({"pid": lost}, max_force_n=12.31)
    assert [c.passed for c in checks] == [False, False]
    assert "diverged at t = 0.005 s: why" in checks[0].detail
    assert "n/a" in results_markdown({"pid": lost}, checks, Scenario())


def test_final_rest_starts_after_the_references_last_move():
    still = np.ones((4, 3))
    moving = np.arange(12.0).reshape(4, 3)
    assert final_rest_start(np.vstack([moving, still])) == 4
    assert final_rest_start(still) == 0  # a hover-only reference rests throughout
    assert final_rest_start(moving) is None  # cut while the reference still moves
    assert final_rest_start(np.vstack([moving, still[:1]])) is None  # one sample is no hover
    assert final_rest_start(still[:1]) is None


def test_the_final_hover_mean_is_over_the_helixs_own_hover():
    # Independent of the log: the trajectory's motion_end_s says where the hover starts
    from dataclasses import replace

    from bridge.robot_description import RobotDescription
    from controller.model import RobotModel

    helix = replace(
        case_study_helix(RobotModel(RobotDescription.load())),
        turns=0.1,
        duration_s=3.0,
        hover_s=1.0,
    )
    log = run_in_process("adaptive", Scenario(seed=0, trajectory=helix))
    a = log.arrays()
    hover = a["t_s"] >= helix.motion_end_s
    m = metrics(log)
    assert hover.sum() == 200 and log.outcome.kind == "ok"
    assert m["ee_pos_err_final_hover_mean_m"] == pytest.approx(
        float(np.mean(a["ee_pos_err_m"][hover])), rel=1e-12
    )
    assert 0.0 < m["ee_pos_err_final_hover_mean_m"] < 0.01
    cut = metrics(run_in_process("adaptive", Scenario(seed=0, trajectory=helix, duration_s=2.0)))
    assert cut["ee_pos_err_final_hover_mean_m"] is None  # stopped before the hover
