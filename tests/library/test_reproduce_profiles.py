"""`amsitl reproduce --profile` and `--seeds` (issue 14): the paper's law as printed, and
the statistics over several noise seeds (in-process, shortened)."""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest

from controller.gains_file import load_gains
from controller.laws import LAW_NAMES
from deploy.cli import main
from deploy.reproduce import DIVERGED_EE_ERROR_M, lost_at, seed_statistics
from deploy.reproduce_inputs import ProfileError, SeedsError, parse_seeds, profile_path


def test_seeds_are_ranges_or_lists_in_order_once_each():
    assert parse_seeds("0-9") == tuple(range(10))
    assert parse_seeds("0,3,5") == (0, 3, 5)
    assert parse_seeds("4-6, 2,5") == (4, 5, 6, 2)
    assert parse_seeds("7") == (7,)
    for bad in ("", "a", "3-1", "-1", "1-", "0,,2", "1.5"):
        with pytest.raises(SeedsError):
            parse_seeds(bad)


def test_a_bad_profile_or_seed_list_is_a_clear_error_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "rep"
    assert main(["reproduce", "--profile", "nope", "--out", str(out)]) == 2
    assert "no profile 'nope'; profiles are default, paper" in capsys.readouterr().err
    assert main(["reproduce", "--seeds", "3-1", "--out", str(out)]) == 2
    assert "'3-1' is an empty range" in capsys.readouterr().err
    assert not out.exists()
    with pytest.raises(ProfileError):
        profile_path("../gains")


def test_the_paper_profile_is_tables_iii_and_iv_as_printed():
    """Transcribed again here from Tables III-IV and Sec. 6 (not copied from the file)."""
    path = profile_path("paper")
    c = load_gains(path)
    mb, clik, ad, pid = c.model_based, c.model_based.clik, c.adaptive, c.pid
    eq = np.testing.assert_array_equal
    assert (c.estimator, c.velocity_filter_tau_s, c.control_rate_hz) == ("first_order", 0.03, 200)
    assert c.payload_estimate.rate_per_s == 0.0
    eq(mb.K_pP, [12] * 3), eq(mb.K_pV, [8] * 3), eq(mb.K_qP, [150] * 6), eq(mb.K_qV, [50] * 6)
    eq(mb.K_phiP, [6.4, 5, 5]), eq(mb.K_phiV, [3, 5, 5])
    assert not mb.compensate_coriolis and mb.reference_filter == "taylor"
    eq(clik.K_p, [9, 9, 9, 8, 8, 8]), eq(clik.K_v, [8, 8, 8, 7, 7, 7])
    for g in (clik, pid.clik):
        assert g.k_N == 0.6 and g.damping == 0.0 and g.attitude_feedthrough
        assert not g.rates_from_reference and not g.vehicle_error_compensation
        assert g.tilt_compensation_damping == 0.0 and g.posture_gain == 0.0
        assert g.joint_load_gain == 0.0
    assert ad.beta == 5.0
    eq(ad.Q_velocity, [25] * 3 + [8] * 3 + [100] * 6), eq(ad.Q_cross, np.zeros(12))
    eq(pid.K_pP, [150, 150, 200]), eq(pid.K_pD, [30] * 3), eq(pid.K_pI, [1.5] * 3)
    eq(pid.K_phiP_PID, [30] * 3), eq(pid.K_phiD_PID, [5] * 3), eq(pid.K_phiI_PID, [1.2] * 3)
    eq(pid.K_phiP_PI, [15] * 3), eq(pid.K_phiI_PI, [0.75] * 3)
    eq(pid.K_qP, [1.1, 0.9, 0.6, 0.4, 0.5, 0.2]), eq(pid.K_qD, [0.05] * 6), eq(pid.K_qI, [0.05] * 6)
    eq(pid.clik.K_p, [0.9] * 3 + [1.6] * 3), eq(pid.clik.K_v, [0.8] * 3 + [1.1] * 3)
    assert pid.rate_filter_tau_s == 0.0 and not pid.anti_windup and pid.joint_rates == "estimator"
    # Same schema as controller/gains.toml, and every value says where it comes from.
    with open(path, "rb") as f:
        paper = tomllib.load(f)
    with open(profile_path("default"), "rb") as f:
        default = tomllib.load(f)

    def keys(d, p=""):
        return {
            k2
            for k, v in d.items()
            for k2 in (keys(v, f"{p}{k}.") if isinstance(v, dict) else {p + k})
        }

    assert keys(default) <= keys(paper)  # the paper profile also spells out two defaults
    values = [ln for ln in path.read_text().splitlines() if "=" in ln.split("#")[0]]
    assert values and all("#" in ln for ln in values), [ln for ln in values if "#" not in ln]


def test_the_papers_law_is_lost_within_two_seconds_on_every_law(tmp_path, capsys):
    """The vehicle flips: the crash detector (tilt past 90 deg) ends every run. Measured
    (seeds 0-1): 0.620, 0.705 s (adaptive), 0.515, 0.735 s (model-based), 1.400, 1.995 s
    (PID). Before the in-process crash detector the runs went on, the end effector leaving
    50 cm at 0.70-0.875 / 0.695-0.985 / 1.195-1.755 s (seeds 0-9), the vehicle on the floor."""
    out = tmp_path / "paper"
    args = ["reproduce", "--profile", "paper", "--seeds", "0,1", "--duration", "3"]
    assert main([*args, "--no-rerun", "--jobs", "1", "--out", str(out)]) == 1
    doc = json.loads((out / "results.json").read_text())
    assert doc["scenario"]["profile"] == "paper" and doc["scenario"]["seed"] == 0
    window = {"adaptive": (0.3, 1.5), "model_based": (0.3, 1.5), "pid": (0.8, 2.5)}
    for law in LAW_NAMES:
        st = doc["seeds"][law]
        counts = (st["runs"], st["finished"], st["diverged"], st["crashed"], st["lost"])
        assert counts == (2, 0, 0, 2, 0), law
        assert st["ee_pos_err_rms_m"] == {"median": None, "max": None}
        lo, hi = window[law]
        for s in ("0", "1"):
            fate = st["per_seed"][s]["fate"]
            assert fate.startswith("crashed at t = ") and "tilted" in fate, (law, s)
            assert lo <= float(fate.split("t = ")[1].split(" s")[0]) <= hi, (law, s)
        assert doc[law]["outcome"]["kind"] == "crashed"
        assert lo <= doc[law]["outcome"]["t_s"] <= hi
    md = (out / "results.md").read_text()
    assert "profile `paper` (controller/profiles/paper.toml)" in md
    assert "| outcome | crashed at t = 0." in md
    assert "adaptive     CRASHED: crashed at t = 0." in capsys.readouterr().out


def test_seeds_give_the_first_seeds_report_and_median_max_over_all(tmp_path, capsys):
    out = tmp_path / "seeds"
    args = ["reproduce", "--seeds", "2,0", "--duration", "1.5", "--no-rerun", "--jobs", "2"]
    assert main([*args, "--out", str(out)]) in (0, 1)
    doc = json.loads((out / "results.json").read_text())
    assert doc["scenario"]["seed"] == 2 and doc["scenario"]["profile"] == "default"
    for law in LAW_NAMES:
        st = doc["seeds"][law]
        assert st["seeds"] == [2, 0] and (st["runs"], st["finished"]) == (2, 2)
        rms = [st["per_seed"][s]["ee_pos_err_rms_m"] for s in ("2", "0")]
        assert rms[0] == doc[law]["ee_pos_err_rms_m"]  # the report is the first seed's
        assert rms[0] != rms[1]
        assert st["ee_pos_err_rms_m"] == {"median": float(np.median(rms)), "max": max(rms)}
    assert "## Over seeds 2, 0" in (out / "results.md").read_text()
    assert "seeds 2,0 adaptive     finished 2/2 (diverged 0, crashed 0, lost 0)" in (
        capsys.readouterr().out
    )


def _m(peak, rms, *, kind="ok", lost=None):
    return {
        "outcome": {"kind": kind, "t_s": 1.0 if kind != "ok" else None, "reason": "r"},
        "flown_s": 60.0,
        "lost_t_s": lost,
        "ee_pos_err_peak_after_20s_m": peak,
        "ee_pos_err_rms_m": rms,
        "ee_pos_err_max_m": 0.1 if lost is None else 2.0,
    }


def test_seed_statistics_count_lost_runs_and_leave_them_out_of_the_figures():
    per_seed = {
        0: {"adaptive": _m(0.01, 0.004)},
        1: {"adaptive": _m(0.03, 0.002)},
        2: {"adaptive": _m(0.02, 0.003)},
        3: {"adaptive": _m(None, 0.5, kind="diverged")},
        4: {"adaptive": _m(5.0, 3.0, lost=0.7)},
        5: {"adaptive": _m(None, 0.6, kind="crashed", lost=0.9)},
    }
    st = seed_statistics(per_seed)["adaptive"]
    counts = (st["runs"], st["finished"], st["diverged"], st["crashed"], st["lost"])
    assert counts == (6, 3, 1, 1, 1)  # a crash that strayed first is a crash, not lost
    assert st["ee_pos_err_peak_after_20s_m"] == {"median": 0.02, "max": 0.03}
    assert st["ee_pos_err_rms_m"] == {"median": 0.003, "max": 0.004}


def test_lost_at_is_the_first_sample_beyond_the_bound():
    t = np.arange(5) * 0.005
    assert lost_at(t, [0.1, 0.2, DIVERGED_EE_ERROR_M, 0.6, 0.1]) == pytest.approx(0.015)
    assert lost_at(t, [0.1] * 5) is None
