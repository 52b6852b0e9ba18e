"""`mission.export`: QGC WPL 110 files that the stations turn back into our items bit for bit."""

from __future__ import annotations

import struct
import types

import numpy as np
import pytest
from pymavlink import mavutil, mavwp
from pymavlink.dialects.v20 import common as mavlink

from bridge.mission_items import MissionItem
from deploy.scenario import case_study_start_pose
from mission.encoding import MAV_FRAME_MISSION, encode
from mission.export import ExportError, station_value, waypoint_lines, write_waypoints
from mission.trajectory import HelixTrajectory, PoseWaypointTrajectory


def _f32(v: float) -> float:
    return struct.unpack("<f", struct.pack("<f", v))[0]


def _helix_items():
    p0, R0 = case_study_start_pose()
    return encode(HelixTrajectory(p0_W_m=p0, R0_WE=R0, turns=0.5, duration_s=8.0, hover_s=2.0))


def _waypoint_items():
    p0, _ = case_study_start_pose()
    step = np.array([0.1, -0.05, 0.02])
    rows = [(2.0 * k, p0 + k * step, [0.1 * k, 0.0, -0.1]) for k in range(4)]
    return encode(PoseWaypointTrajectory(rows))


@pytest.fixture
def mavlink2(monkeypatch):
    """pymavlink's global dialect as MAVProxy runs it (MAVLink 2), restored afterwards."""
    saved = (mavutil.mavlink, mavutil.current_dialect)
    monkeypatch.setenv("MAVLINK20", "1")
    mavutil.set_dialect("common")
    try:
        yield
    finally:
        mavutil.mavlink, mavutil.current_dialect = saved


def _mavproxy_upload(path) -> list[MissionItem]:
    """What MAVProxy's ``wp load`` sends: pymavlink's loader, then its MISSION_ITEM_INT rule."""
    from MAVProxy.modules.lib.mission_item_protocol import MissionItemProtocolModule as M

    loader = mavwp.MAVWPLoader(target_system=1, target_component=1)
    loader.load(str(path))
    module = types.SimpleNamespace(has_location=lambda cmd: M.has_location(None, cmd))
    sent = []
    for i in range(loader.count()):
        m = M.wp_to_mission_item_int(module, loader.wp(i))
        wire = mavlink.MAVLink(None).decode(bytearray(m.pack(mavutil.mavlink.MAVLink(None))))
        sent.append(
            MissionItem(
                seq=wire.seq, command=wire.command, frame=wire.frame,
                param1=wire.param1, param2=wire.param2, param3=wire.param3, param4=wire.param4,
                x=wire.x, y=wire.y, z=wire.z, current=wire.current,
                autocontinue=wire.autocontinue, mission_type=wire.mission_type,
            )
        )  # fmt: skip
    return sent


def _qgc_upload(lines: list[str]) -> list[MissionItem]:
    """QGC's import as its source reads: tab split, line 1 = planned home (not sent),
    param5/6 * 1e7 truncated unless the frame is MAV_FRAME_MISSION, params as float32."""
    assert lines[0].split(" ") == ["QGC", "WPL", "110"]
    out = []
    for seq, line in enumerate(lines[2:]):
        f = line.split("\t")
        assert len(f) == 12
        frame = int(f[2])
        p5, p6 = float(f[8]), float(f[9])
        x, y = (int(p5), int(p6)) if frame == MAV_FRAME_MISSION else (int(p5 * 1e7), int(p6 * 1e7))
        out.append(
            MissionItem(
                seq=seq, command=int(f[3]), frame=frame,
                param1=_f32(float(f[4])), param2=_f32(float(f[5])),
                param3=_f32(float(f[6])), param4=_f32(float(f[7])),
                x=x, y=y, z=_f32(float(f[10])), current=int(seq == 0),
                autocontinue=int(f[11]),
            )
        )  # fmt: skip
    return out


def test_station_value_turns_back_into_every_int32_by_truncation() -> None:
    rng = np.random.default_rng(0)
    edge = [0, 1, -1, 7, -7, 12345, -12345, 2**31 - 1, -(2**31), 999_999_999, 35_000]
    for x in edge + [int(v) for v in rng.integers(-(2**31), 2**31, 20_000)]:
        assert int(station_value(x) * 1e7) == x, x


@pytest.mark.parametrize("items", [_helix_items(), _waypoint_items()], ids=["helix", "waypoints"])
def test_mavproxy_wp_load_uploads_our_items_bit_for_bit(items, tmp_path, mavlink2) -> None:
    path = write_waypoints(items, tmp_path / "plan.waypoints")
    sent = _mavproxy_upload(path)
    assert len(sent) == len(items)
    for a, b in zip(sent, items, strict=True):
        assert a.same_as(b), (a, b)


@pytest.mark.parametrize("items", [_helix_items(), _waypoint_items()], ids=["helix", "waypoints"])
def test_qgc_flavour_starts_with_the_planned_home_and_uploads_our_items(items) -> None:
    lines = waypoint_lines(items, station="qgc")
    home = lines[1].split("\t")
    assert home[:4] == ["0", "0", "0", "16"] and float(home[8]) == pytest.approx(47.397742)
    sent = _qgc_upload(lines)
    for a, b in zip(sent, items, strict=True):
        assert a.same_as(b), (a, b)


def test_the_file_is_tab_separated_with_the_110_header(tmp_path) -> None:
    text = write_waypoints(_helix_items(), tmp_path / "h.waypoints").read_text()
    lines = text.splitlines()
    assert lines[0] == "QGC WPL 110" and len(lines) == 1 + 5
    assert all(len(line.split("\t")) == 12 for line in lines[1:])
    assert lines[1].split("\t")[:4] == ["0", "1", "2", "31014"]  # item 0 current, EE_MISSION


def test_an_unknown_station_is_refused() -> None:
    with pytest.raises(ExportError, match="station"):
        waypoint_lines(_helix_items(), station="missionplanner")


def test_the_cli_exports_for_either_station(tmp_path, capsys) -> None:
    from deploy.cli import main

    args = ["mission", "export", "helix", "--turns", "0.5", "--duration", "8", "--hover", "2"]
    assert main([*args, "--out", str(tmp_path / "m.waypoints")]) == 0
    assert "wrote 5 items (helix, 10.0 s)" in capsys.readouterr().out
    assert main([*args, "--station", "qgc", "--out", str(tmp_path / "q.waypoints")]) == 0
    m = (tmp_path / "m.waypoints").read_text().splitlines()
    q = (tmp_path / "q.waypoints").read_text().splitlines()
    assert len(q) == len(m) + 1 and q[1].split("\t")[3] == "16"  # the planned-home line
    assert main([*args, "--turns", "-1", "--out", str(tmp_path / "bad.waypoints")]) == 2
    assert not (tmp_path / "bad.waypoints").exists()
