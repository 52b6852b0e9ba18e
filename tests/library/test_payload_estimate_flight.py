"""The payload-mass estimate in closed loop: the controller's observer learns a mass that only
MuJoCo carries (controller/payload.py; in-process, the paper's noise, the helix's start)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from controller.gains_file import load_gains
from controller.payload import PayloadEstimateGains
from deploy.scenario import Scenario, metrics, run_in_process

SECONDS = 10.0  # five time constants of k = 0.5 1/s
PAYLOAD_KG = 0.5


def _fly(payload_kg: float, rate_per_s: float, seconds: float = SECONDS):
    config = dataclasses.replace(
        load_gains(), payload_estimate=PayloadEstimateGains(rate_per_s=rate_per_s)
    )
    log = run_in_process(
        "adaptive",
        Scenario(seed=3, duration_s=seconds, payload_kg=payload_kg),
        config=config,
    )
    return log, metrics(log)


@pytest.fixture(scope="module")
def flights():
    return {(m, k): _fly(m, k) for m, k in ((PAYLOAD_KG, 0.5), (PAYLOAD_KG, 0.0), (0.0, 0.5))}


def test_the_observer_learns_the_plants_payload(flights):
    _, m = flights[(PAYLOAD_KG, 0.5)]
    assert m["outcome"]["kind"] == "ok"
    # m - m_hat ~ exp(-k t): 0.5 exp(-5) = 3 g left at 10 s (measured at 8 s: 18 g, 9 g by
    # the exponential: the observer lags the helix start). Seed 3 (any: the run is deterministic).
    assert m["payload_estimate_kg"] == pytest.approx(PAYLOAD_KG, abs=0.015)


def test_without_the_estimate_nothing_is_learnt_and_the_end_effector_tracks_worse(flights):
    (learnt, _), (blind, blind_metrics) = flights[(PAYLOAD_KG, 0.5)], flights[(PAYLOAD_KG, 0.0)]
    assert blind_metrics["payload_estimate_kg"] == 0.0

    # Mean end-effector error over the last 2 s, measured: 1.63 mm learnt, 1.93 mm blind.
    # Before departure 14 the blind arm sagged (12.7 mm); since departures 14-15 the blind
    # model's arm holds the height over these 10 s, and what the estimate buys shows later:
    # the next test.
    def late_error_m(log):
        a = log.arrays()
        return float(np.mean(a["ee_pos_err_m"][a["t_s"] >= SECONDS - 2.0]))

    assert late_error_m(learnt) < late_error_m(blind)


def test_without_the_estimate_the_payload_flight_is_lost():
    # Seed 3, 0.5 kg, no estimate: lost at 37.4 s (measured; over seeds 0-19 with the
    # estimate none of 20 is lost: docs/campaigns/vehicle_rows.toml).
    _, m = _fly(PAYLOAD_KG, 0.0, seconds=40.0)
    assert m["outcome"]["kind"] in ("diverged", "crashed"), m["outcome"]
    assert 30.0 < m["outcome"]["t_s"] < 40.0


def test_with_no_payload_the_estimate_stays_near_zero(flights):
    _, m = flights[(0.0, 0.5)]
    assert m["outcome"]["kind"] == "ok"
    assert 0.0 <= m["payload_estimate_kg"] < 0.01
