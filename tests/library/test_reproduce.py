"""`amsitl reproduce`: its files, its checks and its determinism (in-process, shortened)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from deploy.cli import main
from deploy.reproduce import assess
from deploy.scenario import Scenario, metrics, run_in_process

FIELDS_LAWS = ("adaptive", "model_based", "pid")
FIELDS = {
    "ee_pos_err_peak_after_20s_m",
    "ee_pos_err_rms_m",
    "ee_ori_err_peak_after_20s_rad",
    "lowlevel_rms",
    "thrust_min_n",
    "thrust_max_n",
    "torque_max_nm",
    "disturbance_peak_n",
}


@pytest.fixture(scope="module")
def reproduction(tmp_path_factory):
    """The whole 60 s case study for the three laws, default seed (~30 s on two cores)."""
    out = tmp_path_factory.mktemp("reproduce")
    code = main(["reproduce", "--out", str(out), "--jobs", "2"])
    return out, code


def test_writes_the_figures_and_the_results(reproduction):
    out, code = reproduction
    assert code in (0, 1)  # 1: a check failed, which results.md says
    doc = json.loads((out / "results.json").read_text())
    for law in ("adaptive", "model_based", "pid"):
        assert FIELDS <= set(doc[law]), law
        assert set(doc[law]["lowlevel_rms"]) == {
            "vehicle_position_m",
            "vehicle_attitude_rad",
            "joints_rad",
        }
    assert doc["paper"]["disturbance_peak_n"] == {"x": 5.8, "y": 5.8, "z": 1.6}
    assert code == (0 if all(c["passed"] for c in doc["checks"]) else 1)
    assert all((out / f"{law}.rrd").stat().st_size > 100_000 for law in doc if law in FIELDS_LAWS)
    md = (out / "results.md").read_text()
    assert "| figure | adaptive | model_based | pid | paper |" in md
    from matplotlib.image import imread

    for n in range(3, 9):
        (png,) = out.glob(f"fig{n}_*.png")
        image = imread(png)
        assert image.shape[0] > 200 and image.shape[1] > 400
        assert float(np.std(image[..., :3])) > 0.02, f"{png.name} looks blank"


def test_tracking_figures_of_the_three_laws(reproduction):
    """What the reproduction achieves on the default seed (docs/assumptions.md).

    Seed 0 gives 1.54 cm (1.48 cm before issue 14's distribution-tuned defaults: the wrist
    observer poles and the adaptive Q of the vehicle-position and wrist rows, 1.65 cm; then
    the payload estimate with the CLIK's joint load and posture, which carry 0.5 kg, 1.68 cm;
    then the tilt compensation on the commanded tilt, 1.68 cm again; then departure 15, the
    vehicle rows without the joint loop's rate feedback, 1.54 cm: over seeds 0-19 median
    1.47 / max 1.93 cm nominally: docs/campaigns/wrist_observer20.toml, adaptive_q.toml,
    payload_estimate.toml, tilt_reference.toml, vehicle_rows.toml). The issue's 1.5 cm is a
    distribution target (median 1.2 / max 1.5 cm over seeds 0-19), not met; this bound pins
    seed 0 with a 0.10 cm margin. Of the low-level
    RMS ordering the vehicle part is not met (the PID's stiffer position loop,
    docs/assumptions.md) and the joint part only by 2 % on this seed (a tie across seeds,
    so not pinned); these assertions pin what we do reach so that a regression shows.
    """
    doc = json.loads((reproduction[0] / "results.json").read_text())
    peak = {
        law: doc[law]["ee_pos_err_peak_after_20s_m"] for law in ("adaptive", "model_based", "pid")
    }
    assert peak["adaptive"] <= 0.0164  # measured 1.54 cm
    assert peak["adaptive"] < peak["model_based"] < peak["pid"]  # 1.54 < 1.97 < 8.80 cm
    assert peak["pid"] >= 2.0 * peak["adaptive"]  # the paper: ~4 cm vs ~1 cm
    rms = {law: doc[law]["lowlevel_rms"] for law in ("adaptive", "model_based", "pid")}
    assert rms["adaptive"]["vehicle_position_m"] < rms["model_based"]["vehicle_position_m"]
    assert rms["adaptive"]["joints_rad"] < rms["pid"]["joints_rad"]
    for law in ("adaptive", "model_based", "pid"):
        assert 0.0 <= doc[law]["thrust_min_n"] and doc[law]["thrust_max_n"] <= 12.31 + 1e-9
        assert doc[law]["ee_pos_err_max_m"] < 0.5  # nobody diverges
    d = doc["adaptive"]["disturbance_peak_n"]
    assert 5.0 < d["x"] < 6.5 and 5.0 < d["y"] < 6.5 and 0.9 < d["z"] < 1.8  # paper 5.8, 5.8, 1.6


def test_the_same_seed_gives_the_same_numbers_bit_for_bit():
    a = run_in_process("adaptive", Scenario(seed=3, duration_s=1.5)).arrays()
    b = run_in_process("adaptive", Scenario(seed=3, duration_s=1.5)).arrays()
    c = run_in_process("adaptive", Scenario(seed=4, duration_s=1.5)).arrays()
    for key in ("ee_pos_err_m", "rotor_forces_n", "joint_torques_nm"):
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(a["ee_pos_err_m"], c["ee_pos_err_m"])


def _result(peak, rms_p, rms_q, *, f_min=1.0, f_max=10.0, sat=0):
    return {
        "ee_pos_err_peak_after_20s_m": peak,
        "ee_pos_err_max_m": peak,
        "lowlevel_rms": {"vehicle_position_m": rms_p, "joints_rad": rms_q},
        "thrust_min_n": f_min,
        "thrust_max_n": f_max,
        "saturated_steps": sat,
    }


def test_checks_pass_on_the_papers_figures_and_fail_on_each_violation():
    paper_like = {
        "adaptive": _result(0.01, 0.01, 0.01),
        "model_based": _result(0.012, 0.02, 0.02),
        "pid": _result(0.04, 0.05, 0.05),
    }
    assert all(c.passed for c in assess(paper_like, max_force_n=12.31))
    cases = {
        "adaptive peak": {"adaptive": _result(0.02, 0.01, 0.01)},
        "PID peak": {"pid": _result(0.015, 0.05, 0.05)},
        "RMS vehicle_position_m": {"model_based": _result(0.012, 0.06, 0.02)},
        "RMS joints_rad": {"adaptive": _result(0.01, 0.01, 0.03)},
        "pid: rotor forces": {"pid": _result(0.04, 0.05, 0.05, f_max=13.0)},
        "pid flies": {"pid": _result(0.9, 0.05, 0.05)},
    }
    for name, change in cases.items():
        failed = [
            c.name for c in assess({**paper_like, **change}, max_force_n=12.31) if not c.passed
        ]
        assert any(name in f for f in failed), (name, failed)


def test_live_rerun_logging_changes_nothing_and_logs_every_step(tmp_path):
    from bridge import rerun_scene as scene
    from bridge.rerun_log import RunRecorder
    from bridge.robot_description import RobotDescription
    from tests.support.rerun_rows import rows_per_entity

    scenario = Scenario(seed=1, duration_s=1.0)
    plain = run_in_process("adaptive", scenario).arrays()
    path = tmp_path / "live.rrd"
    with RunRecorder(sink=f"save={path}", recording_id="t", desc=RobotDescription.load()) as rec:
        logged = run_in_process("adaptive", scenario, recorder=rec).arrays()
    for key, value in plain.items():
        np.testing.assert_array_equal(value, logged[key], err_msg=key)
    rows = rows_per_entity(path)
    for key in ("ee_pos_err_m", "rotor_forces_n", "delta_hat_norm"):
        assert rows[f"/{scene.SCALAR_SERIES[key][0]}"] == len(plain["t_s"]) == 200, key


def test_the_run_configuration_file_is_what_every_law_flies(tmp_path):
    # README, "The run configuration": the example file, the command line winning over it
    from pathlib import Path

    from deploy.scenario import case_study_start_pose
    from mission.trajectory import HelixTrajectory

    example = Path(__file__).resolve().parents[2] / "docs" / "run.example.toml"
    out = tmp_path / "out"
    argv = ["reproduce", "--run-config", str(example), "--out", str(out), "--seed", "4"]
    assert main([*argv, "--no-rerun", "--jobs", "2"]) in (0, 1)  # 1: the paper's checks
    doc = json.loads((out / "results.json").read_text())
    assert doc["scenario"] == {
        "seed": 4, "duration_s": None, "integrator": "implicit", "profile": "default",
        "payload_kg": 0.25,
        "payload_offset_m": [0.0, 0.0, 0.05], "helix.turns": 0.5, "helix.duration_s": 10.0,
        "helix.hover_s": 2.0,
    }  # fmt: skip
    # the same run built by hand, bit for bit: the file's payload and helix, the option's seed
    p0, R0 = case_study_start_pose()
    helix = HelixTrajectory(p0_W_m=p0, R0_WE=R0, turns=0.5, duration_s=10.0, hover_s=2.0)
    by_hand = Scenario(seed=4, payload_kg=0.25, payload_offset_m=(0.0, 0.0, 0.05), trajectory=helix)
    m = metrics(run_in_process("pid", by_hand))
    row = dict(doc["pid"])
    assert row.pop("lost_t_s") is None  # reproduce's own verdict: the run was not lost
    assert row == json.loads(json.dumps(m)) and m["control_steps"] == 2400  # 12 s
