"""The vehicle's state in Rerun (bridge/rerun_state.py), the recording merge and the view check."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from rerun.chunk import RrdReader

from bridge import rerun_state as state
from bridge.rerun_log import RunRecorder
from bridge.rerun_sink import RerunSinkError, merge_recordings
from bridge.vehicle_modes import FlightMode
from bridge.vehicle_state import CommanderStatus, MissionState, Note
from controller.tracking_errors import lowlevel_error_norms
from tests.support.rerun_rows import rows_per_entity, scalar_rows, text_rows
from tests.support.rerun_views import blueprint_views, empty_views


def _status(**kw) -> CommanderStatus:
    base = dict(
        armed=False, mode=FlightMode.HOLD, mission=None,
        mission_state=MissionState.NO_MISSION, home_W_m=None,
    )  # fmt: skip
    return CommanderStatus(**{**base, **kw})


# ----------------------------------------------------------------------- pure parts
def test_lowlevel_errors_split_xi_and_wrap_the_yaw() -> None:
    xi = np.zeros(12)
    xi_r = np.zeros(12)
    xi_r[0:3] = [3.0, 4.0, 0.0]  # |.| = 5 m
    xi_r[3] = 2 * math.pi - 0.3  # a yaw 0.3 rad the other way round
    xi_r[4] = 0.4  # pitch: attitude norm sqrt(0.3^2 + 0.4^2) = 0.5
    xi_r[6:12] = 0.1  # six joints: sqrt(6) * 0.1
    before = xi_r.copy()
    e_p, e_att, e_q = lowlevel_error_norms(xi_r, xi)
    assert (e_p, e_att) == pytest.approx((5.0, 0.5), abs=1e-12)
    assert e_q == pytest.approx(0.1 * math.sqrt(6), abs=1e-12)
    assert np.array_equal(xi_r, before)  # inputs untouched


@pytest.mark.parametrize(
    ("severity", "level"),
    [(0, "CRITICAL"), (2, "CRITICAL"), (3, "ERROR"), (4, "WARN"), (5, "INFO"), (6, "INFO"),
     (7, "DEBUG")],
)  # fmt: skip
def test_statustext_severities_map_to_rerun_levels(severity: int, level: str) -> None:
    assert state.level_of_severity(severity) == level


def test_process_lines_get_their_level_from_their_start() -> None:
    assert state.level_of_text("error: no plant on 127.0.0.1:4560") == "ERROR"
    assert state.level_of_text("warning: lockstep timeout at t=1.0 s") == "WARN"
    assert state.level_of_text("health sim=1.0s wall=2.0s") == "DEBUG"
    assert state.level_of_text("armed (command)") == "INFO"


def test_status_changes_say_what_changed_in_order() -> None:
    s0 = _status()
    assert state.status_changes(None, s0) == [("mode none -> HOLD", "INFO")]
    s1 = _status(armed=True, mode=FlightMode.MISSION, mission_state=MissionState.ACTIVE)
    assert state.status_changes(s0, s1, reached=(0, 2)) == [
        ("armed", "INFO"),
        ("mode HOLD -> MISSION", "INFO"),
        ("mission item 0 reached", "INFO"),
        ("mission item 1 reached", "INFO"),
        ("mission active", "INFO"),
    ]
    s2 = _status(armed=True, failsafe="GCS link lost", links_lost=("GCS",),
                 mission_state=MissionState.PAUSED)  # fmt: skip
    assert state.status_changes(s1, s2) == [
        ("mode MISSION -> HOLD", "INFO"),
        ("mission paused", "INFO"),
        ("failsafe: GCS link lost", "CRITICAL"),
        ("GCS link lost", "WARN"),
    ]
    s3 = _status(armed=False, mission_state=MissionState.PAUSED)
    assert state.status_changes(s2, s3) == [
        ("disarmed", "INFO"),
        ("failsafe over (GCS link lost)", "WARN"),
        ("GCS link regained", "INFO"),
    ]
    assert state.status_changes(s3, s3) == []


def test_mode_codes_follow_the_enum_with_zero_for_none() -> None:
    assert state.mode_code(None) == 0
    assert [state.mode_code(m) for m in FlightMode] == [1, 2, 3, 4]


# ----------------------------------------------------------------------- recordings
def test_probes_are_sampled_every_10_ms_of_sim_time_and_lines_land_at_their_time(
    tmp_path: Path,
) -> None:
    path = tmp_path / "state.rrd"
    counter = SimpleNamespace(n=0)
    with RunRecorder(sink=f"save={path}", recording_id="s", strict=True, flush_every=7) as rec:
        rec.state.add_probe("plots/health/test", ("n", "twice"), lambda: (counter.n, 2 * counter.n))
        for k in range(100):  # 200 Hz steps: 0.5 s
            counter.n = k // 20
            rec.log_step(t_s=k * 0.005, ee_pos_err_m=0.01)
            if k == 42:
                rec.log_text(k * 0.005, "events/test", "warning: something at 0.21 s")
        rec.log_text(0.3, "events/test", "a failsafe", "CRITICAL")
    t, v = scalar_rows(path, "/plots/health/test")
    # every other 5 ms step, and the last step's at close (the final values)
    assert np.allclose(t, [*np.arange(0.0, 0.5, 0.01), 0.495])
    assert np.array_equal(v[:, 0], np.floor(t / 0.1 + 1e-9))
    assert np.array_equal(v[:, 1], 2 * v[:, 0])
    assert text_rows(path)["/events/test"] == [
        (0.21, "warning: something at 0.21 s", "WARN"),
        (0.3, "a failsafe", "CRITICAL"),
    ]


def test_the_vehicle_watch_logs_changes_and_statustexts_at_the_sim_time_seen(
    tmp_path: Path,
) -> None:
    path = tmp_path / "watch.rrd"
    now = SimpleNamespace(status=_status(), reached=0)
    with RunRecorder(sink=f"save={path}", recording_id="w", strict=True) as rec:
        watch = state.VehicleWatch(
            rec.state, status=lambda: now.status, reached=lambda: now.reached
        )
        for k in range(60):  # 0.3 s at 200 Hz
            t = k * 0.005
            if k == 10:
                now.status = _status(
                    armed=True, mode=FlightMode.MISSION, mission_state=MissionState.ACTIVE
                )
                watch.on_note(Note("mission started", mavlink.MAV_SEVERITY_INFO))
            if k == 30:
                now.reached = 1
            if k == 40:
                watch.on_note(Note("failsafe: API link lost", mavlink.MAV_SEVERITY_CRITICAL))
            rec.tick(t) if k % 2 else rec.log_step(t_s=t, ee_pos_err_m=0.0)
    texts = text_rows(path)
    assert texts["/events/vehicle"] == [
        (0.0, "mode none -> HOLD", "INFO"),
        (0.05, "armed", "INFO"),
        (0.05, "mode HOLD -> MISSION", "INFO"),
        (0.05, "mission active", "INFO"),
        (0.15, "mission item 0 reached", "INFO"),
    ]
    assert texts["/events/statustext"] == [
        (0.05, "mission started", "INFO"),
        (0.2, "failsafe: API link lost", "CRITICAL"),
    ]
    t, v = scalar_rows(path, f"/{state.VEHICLE_STATE}")
    assert len(t) == 31  # every 10 ms, and the last step's at close
    at = dict(zip(np.round(t, 3), v.tolist(), strict=True))
    mission = state.mode_code(FlightMode.MISSION)
    assert at[0.04] == [0, state.mode_code(FlightMode.HOLD), MissionState.NO_MISSION, 0, 0]
    assert at[0.05] == [1, mission, MissionState.ACTIVE, 0, 0]
    assert at[0.29] == [1, mission, MissionState.ACTIVE, 1, 0]


def test_merged_shares_are_one_recording_with_every_row(tmp_path: Path) -> None:
    parts = [tmp_path / "run.plant.rrd", tmp_path / "run.controller.rrd"]
    for k, part in enumerate(parts):
        with RunRecorder(sink=f"save={part}", recording_id="one", strict=True) as rec:
            for i in range(50):
                rec.log_step(t_s=i * 0.005, rotor_forces_n=np.ones(8), ee_pos_err_m=0.1 * k)
            rec.log_text(0.1, f"events/part{k}", "hello")
    merged = tmp_path / "run.rrd"
    merge_recordings(parts, merged)
    reader = RrdReader(merged)
    assert [s.recording_id for s in reader.recordings()] == ["one"]
    rows = rows_per_entity(merged)
    assert rows["/plots/thrust_n"] == 100  # both shares
    assert rows["/plots/ee_error/position_m"] == 100
    assert rows["/events/part0"] == rows["/events/part1"] == 1
    assert all(p.exists() for p in parts)  # the caller removes them
    assert not list(tmp_path.glob(".*merging*"))


def test_a_failed_merge_raises_and_leaves_no_output(tmp_path: Path) -> None:
    bad = tmp_path / "not-a-recording.rrd"
    bad.write_bytes(b"garbage, not an rrd file")
    with pytest.raises(RerunSinkError, match=r"missing .*missing\.rrd"):
        merge_recordings([tmp_path / "missing.rrd"], tmp_path / "out.rrd")
    with pytest.raises(RerunSinkError, match="cannot merge 1 recordings"):
        merge_recordings([bad], tmp_path / "out.rrd")
    assert not (tmp_path / "out.rrd").exists()
    assert not list(tmp_path.glob(".*merging*"))
    assert bad.exists()


def test_the_view_check_names_each_empty_view(tmp_path: Path) -> None:
    path = tmp_path / "partial.rrd"
    with RunRecorder(
        sink=f"save={path}", recording_id="p", strict=True, vehicle_panels=True
    ) as rec:
        for i in range(10):
            rec.log_step(t_s=i * 0.005, rotor_forces_n=np.ones(8))
    views = blueprint_views(path)
    assert {v.kind for v in views} == {"3D", "TimeSeries", "TextLog"}
    assert "/plots/thrust_n" in {v.origin for v in views}
    assert "/world/ee_trail" in next(v for v in views if v.kind == "3D").overrides
    empty = "\n".join(empty_views(path))
    assert "Fig. 6" not in empty  # the one series logged
    for name in ("Fig. 3", "Fig. 4a", "Fig. 5: joints", "health counters", "vehicle events"):
        assert name in empty, name


def test_frames_without_steps_flush_their_samples_too(tmp_path: Path) -> None:
    # Given a process that only ticks (disarmed: no control steps), 10 steps a block
    path = tmp_path / "ticks.rrd"
    rec = RunRecorder(sink=f"save={path}", recording_id="t", strict=True, flush_every=10)
    rec.state.add_probe("plots/health/test", ("n",), lambda: (1,))
    for k in range(50):
        rec.tick(k * 0.01)
    # Then its samples go out block by block, not only at close
    assert rec.flushes == 5 and rec.state.pending == 0
    rec.close()
    assert rows_per_entity(path)["/plots/health/test"] == 51  # and the last values at close


def test_panels_are_laid_out_from_the_stored_blueprint_and_judged_each(tmp_path: Path) -> None:
    from tests.support.viewer_layout import empty_panels, inner_box, panel_boxes

    path = tmp_path / "layout.rrd"
    with RunRecorder(sink=f"save={path}", recording_id="l", vehicle_panels=True) as rec:
        rec.log_step(t_s=0.0)
    # Given a 1280 x 657 screenshot: viewport y 37..627 (590 px), the 3D view 2/5 of the
    # width, a 2-column grid on the rest, its rows 3:2:2:2 of the height (by hand)
    panels = {p.view.name: p for p in panel_boxes(path, (1280, 657))}
    assert len(panels) == 13
    assert panels["Fig. 3: end-effector path (desired blue, actual red)"].box == (0, 37, 512, 627)
    assert panels["Fig. 6: rotor thrusts [N]"].box == (512, 234, 896, 365)  # 37 + 590 * 3/9
    assert panels["Fig. 5: joints [rad]"].box == (896, 168, 1280, 234)  # third of 37..234
    assert panels["health counters"].box == (896, 561, 1280, 627)  # 37 + 590 (7/9 + 1/9)
    # When only the thrust panel has a line across it, and Fig. 7 only a legend's dots
    rgb = np.full((657, 1280, 3), 240.0)
    x0, y0, x1, y1 = inner_box(panels["Fig. 6: rotor thrusts [N]"])
    rgb[(y0 + y1) // 2, x0:x1] = (200, 40, 40)
    x0, y0, x1, y1 = inner_box(panels["Fig. 7: joint torques [N m]"])
    rgb[y0 + 5 : y0 + 40, x0 + 5 : x0 + 60] = (40, 40, 200)
    # Then every panel but the thrusts' is reported, Fig. 7 for the spread of its pixels
    empty = empty_panels(rgb, list(panels.values()))
    assert len(empty) == 12 and not any("Fig. 6" in line for line in empty)
    (fig7,) = [line for line in empty if "Fig. 7" in line]
    assert "0% of its right half" in fig7
