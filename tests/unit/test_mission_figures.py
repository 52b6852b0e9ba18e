"""Unit tests of `mission.figures`: the tracking figures' STATUSTEXT, both ways."""

from __future__ import annotations

import math

import pytest

from mission.figures import TrackingFigures, figures_text, parse_figures


def test_figures_text_fits_a_statustext_and_parses_back() -> None:
    worst = TrackingFigures(9.9999, 9.9999, math.pi, math.pi)  # 10 m and pi rad, rounded
    assert len(figures_text(worst)) <= 50
    f = TrackingFigures(0.0293, 0.0099, 0.0499, 0.0169)
    text = figures_text(f)
    assert text == "EE pk 2.93cm rms 0.99cm ori pk 0.050 rms 0.017"
    back = parse_figures(text)
    assert back is not None
    assert (back.pos_peak_m, back.pos_rms_m) == pytest.approx((0.0293, 0.0099))
    assert (back.ori_peak_rad, back.ori_rms_rad) == (0.050, 0.017)
    assert parse_figures("mission complete") is None
