"""System tests of the plant process: ``amsitl plant`` as a subprocess on 127.0.0.1.

A fake autopilot written here (socket + `bridge.hil` codec + an `ArmLink`
CONTROLLER) connects to the plant, reads its frames and answers them with the
hover controls (the MJCF ``hover`` keyframe: rotor thrusts as commands
u = sqrt(f / f_max), arm gravity torques). Every loop is bounded by a wall
deadline and every process is killed by PID in a fixture's finally.
"""

from __future__ import annotations

import json
import math
import signal
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from bridge.mavlink_stream import HilEncoder
from bridge.robot_description import RobotDescription
from tests.support.plant_rig import FakeAutopilot, Hover, health_values

# ------------------------------------------------------------------- strict


def test_strict_frames_flow_and_the_vehicle_hovers(start_plant, peers, hover) -> None:
    # Given a strict plant and a peer answering every frame with the hover controls
    plant = start_plant("--lockstep", "strict", "--health-period", "0.5")
    peer = FakeAutopilot(plant, hover)
    peers.append(peer)
    peer.connect()
    # When 1 s of simulated time (200 frames) is exchanged
    peer.run(frames=201)
    # Then time_usec advances in steady 5 ms steps from 0
    t = np.array(peer.sensor_times[:201])
    assert t[0] == 0 and np.all(np.diff(t) == 5000)
    # and every frame carries its companions (GPS at 10 Hz, heartbeat at 1 Hz)
    assert peer.counts["HIL_STATE_QUATERNION"] == peer.counts["HIL_SENSOR"]
    assert peer.counts["ODOMETRY"] == peer.counts["HIL_SENSOR"]
    assert 10 <= peer.counts["HIL_GPS"] <= 12 and 1 <= peer.counts["HEARTBEAT"] <= 2
    # and the vehicle stays near its hover height
    z = np.array(peer.truth_z_m)
    assert np.max(np.abs(z - z[0])) < 0.05, np.max(np.abs(z - z[0]))
    err = plant.stderr()
    assert "timeouts=0" in err.splitlines()[-1] or "final health" in err
    assert health_values(err, "brakes")[-1] == 0
    assert health_values(err, "crashed")[-1] == 0 and "diverged" not in err


def test_strict_survives_garbage_unknown_ids_and_bad_crc(start_plant, peers, hover) -> None:
    plant = start_plant("--lockstep", "strict")
    peer = FakeAutopilot(plant, hover)
    peers.append(peer)
    peer.connect()
    enc = HilEncoder(component_id=1)
    good = enc.pack(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3))
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    unknown = bytearray(good)
    unknown[7:10] = (60000).to_bytes(3, "little")  # an id not in common.xml
    junk = [b"\x00\xfd\xfe garbage \xfd", bytes(bad_crc), bytes(unknown), b"\xfe\x09"]

    def extra(t_us: int) -> bytes:
        return junk[(t_us // 5000) % len(junk)]

    peer.run(frames=200, extra=extra)
    assert np.all(np.diff(peer.sensor_times) == 5000)
    err = plant.stderr()
    assert health_values(err, "bad_crc")[-1] > 0
    assert health_values(err, "unknown_id")[-1] > 0
    assert health_values(err, "garbage")[-1] > 0


def test_strict_timeout_when_the_peer_stops(start_plant, peers, hover) -> None:
    # Given a strict plant with a 1 s timeout and a peer that answers 20 frames, then stops
    plant = start_plant("--lockstep", "strict", "--timeout", "1.0")
    peer = FakeAutopilot(plant, hover)
    peers.append(peer)
    peer.connect()
    peer.run(frames=20)
    t_stop = time.monotonic()
    # When the peer answers nothing more (still connected)
    # Then the plant exits non-zero within the timeout plus a margin, saying why
    code = plant.proc.wait(timeout=1.0 + 3.0)
    assert code == 3
    assert time.monotonic() - t_stop < 4.0
    err = plant.proc.stderr.read().decode()
    assert "strict lockstep timeout" in err


def test_strict_plant_measures_its_ratio(start_plant, peers, hover) -> None:
    plant = start_plant("--lockstep", "strict", "--duration", "2.0")
    peer = FakeAutopilot(plant, hover)
    peers.append(peer)
    peer.connect()
    with pytest.raises(ConnectionError):
        peer.run(frames=10_000)  # the plant closes at the end of its duration
    assert plant.proc.wait(timeout=10.0) == 0
    err = plant.proc.stderr.read().decode()
    assert "duration reached" in err
    ratio = health_values(err, "ratio")[-1]
    print(f"strict sim/wall ratio against the fake peer: {ratio:.1f}x")
    assert ratio > 1.0


# ---------------------------------------------------------------------- px4


def test_px4_silent_peer_does_not_deadlock_and_no_brake(start_plant, peers, hover) -> None:
    # Given a px4-mode plant at real time, and a peer silent for the first 0.25 s (the vehicle
    # falls meanwhile: 0.3 m, 2.5 m/s; longer and it would hit the floor, a crash). The brake
    # threshold, 20 unanswered frames, is below the >= 25 of the silence, so an armed brake
    # would fire there; with 2 it also fired whenever this Python peer answered ~10 ms late
    # once in its second of answers (CI: brakes 1 on an idle machine), which is not the claim.
    plant = start_plant(
        "--lockstep", "px4", "--max-unanswered", "20", "--health-period", "0.5",
        "--no-arm-lockstep",
    )  # fmt: skip
    # ... that then answers with 1.3 x the hover commands (1.7 x its weight), to stop the fall
    climb = Hover(motors=np.minimum(1.3 * hover.motors, 1.0), tau_nm=hover.tau_nm)
    peer = FakeAutopilot(plant, climb, arm=False)
    peers.append(peer)
    peer.connect()
    t0 = time.monotonic()
    deadline = t0 + 0.25
    while time.monotonic() < deadline:
        peer.read(0.05)
    silent_frames = len(peer.sensor_times)
    # Then frames kept coming while it was silent (paced by the wall clock)
    assert 25 <= silent_frames <= 75, silent_frames
    # When it then answers every frame for 1 s
    peer.run(frames=200)
    err = plant.stderr()
    # Then the brake never fired, nothing timed out, and the vehicle never touched the floor
    assert health_values(err, "brakes")[-1] == 0
    assert health_values(err, "timeouts")[-1] == 0
    assert health_values(err, "crashed")[-1] == 0 and "diverged" not in err
    ratio = health_values(err, "ratio")[-1]
    assert 0.7 < ratio < 1.3, ratio


def test_px4_accepts_a_reconnect(start_plant, peers, hover) -> None:
    plant = start_plant("--lockstep", "px4", "--no-arm-lockstep")
    first = FakeAutopilot(plant, hover, arm=False)
    peers.append(first)
    first.connect()
    first.run(frames=20)
    first.close()
    second = FakeAutopilot(plant, hover, arm=False)
    peers.append(second)
    second.connect()
    try:
        second.run(frames=20)
    except ConnectionError as exc:
        raise AssertionError(plant.stderr()) from exc
    assert second.sensor_times[-1] > first.sensor_times[-1]
    assert not math.isnan(second.truth_z_m[-1])
    err = plant.stderr()
    assert health_values(err, "connections")[-1] == 2


# ------------------------------------------------------------ arm and signals


def test_stale_arm_torques_trigger_the_watchdog(start_plant, peers, hover) -> None:
    # Given a plant that does not wait for torques, and a peer whose torques stop at 0.1 s
    plant = start_plant(
        "--lockstep",
        "strict",
        "--no-arm-lockstep",
        "--stale-after-ms",
        "20",
        "--stale-action",
        "hold",
    )
    peer = FakeAutopilot(plant, hover, torques_until_us=100_000)
    peers.append(peer)
    peer.connect()
    # When 1 s of frames is answered (rotors only after 0.1 s)
    peer.run(frames=200)
    # Then one stale episode is counted and the vehicle still flies (hold keeps the arm)
    err = plant.stderr()
    assert health_values(err, "stale_arm")[-1] == 1
    z = np.array(peer.truth_z_m)
    assert np.max(np.abs(z - z[0])) < 0.1


def test_sigterm_stops_the_plant_cleanly(start_plant, peers, hover) -> None:
    plant = start_plant("--lockstep", "strict")
    peer = FakeAutopilot(plant, hover)
    peers.append(peer)
    peer.connect()
    peer.run(frames=10)
    plant.proc.send_signal(signal.SIGTERM)
    assert plant.proc.wait(timeout=3.0) == 0
    err = plant.proc.stderr.read().decode()
    assert "stopping: SIGTERM" in err and "final health" in err


def test_strict_records_the_truth_in_px4s_frame_order(start_plant, peers, hover, tmp_path):
    # Given a strict plant that records its truth, 0.5 s long
    record = tmp_path / "truth.npz"
    plant = start_plant("--lockstep", "strict", "--duration", "0.5", "--record", str(record))
    peer = FakeAutopilot(plant, hover)
    peers.append(peer)
    peer.connect()
    order: list[str] = []
    original = peer.decoder.feed

    def feed(data: bytes) -> list:
        msgs = original(data)
        order.extend(m.get_type() for m in msgs)
        return msgs

    peer.decoder.feed = feed
    # When it is flown to its end with the hover controls
    with pytest.raises(ConnectionError):
        peer.run(frames=10_000)
    assert plant.proc.wait(timeout=10.0) == 0
    # Then each frame's HIL_SENSOR (PX4's clock) comes before its pose feed
    firsts = [t for t in order if t in ("ODOMETRY", "HIL_SENSOR")]
    assert firsts[:4] == ["HIL_SENSOR", "ODOMETRY"] * 2
    # and the record holds one row per simulated frame: time, truth, applied controls
    rec = np.load(record)
    assert np.array_equal(rec["t_us"], np.arange(100) * 5000)
    assert rec["xi"].shape == (100, 12) and rec["disturbance_n"].shape == (100, 3)
    desc = RobotDescription.load()
    np.testing.assert_allclose(rec["xi"][0], desc.initial_xi(), atol=1e-12)
    f_hover = desc.max_rotor_force_n * hover.motors**2  # to float32 rounding of u on the wire
    np.testing.assert_allclose(rec["applied"][:, :8], np.tile(f_hover, (100, 1)), rtol=1e-6)
    health = json.loads(str(rec["health"]))
    assert health["frames"] == 101 and health["timeouts"] == 0


def test_plant_saves_its_share_of_the_run_to_rerun(start_plant, peers, hover, tmp_path):
    # Given a strict plant saving its Rerun share, 0.5 s long (100 frames simulated)
    from bridge import rerun_scene as scene
    from tests.support.rerun_rows import rows_per_entity

    rrd = tmp_path / "run.rrd"
    plant = start_plant(
        "--lockstep", "strict", "--duration", "0.5",
        "--rerun", f"save={rrd}", "--recording-id", "test-run-1",
    )  # fmt: skip
    peer = FakeAutopilot(plant, hover)
    peers.append(peer)
    peer.connect()
    with pytest.raises(ConnectionError):
        peer.run(frames=10_000)
    assert plant.proc.wait(timeout=10.0) == 0
    # Then its file (named for the process) holds one sample per frame of each plant series
    (path,) = tmp_path.glob("run.plant*.rrd")
    rows = rows_per_entity(path)
    for key in ("rotor_forces_n", "joint_torques_nm", "disturbance_n"):
        entity, _ = scene.SCALAR_SERIES[key]
        assert rows[f"/{entity}"] == 100, (key, rows)
    assert rows[f"/{scene.VEHICLE}"] == 25  # 3D decimated by 4
    assert "test-run-1" in path.read_bytes().decode("latin-1")


def test_bad_rerun_spec_is_a_clear_error(start_plant) -> None:
    plant = start_plant("--rerun", "bogus=1")
    assert plant.proc.wait(timeout=30.0) == 2
    assert "--rerun" in plant.stderr()
