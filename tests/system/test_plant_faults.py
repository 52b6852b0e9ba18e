"""System tests of the plant's faults: failure injection, physics guards, a fuzzed stream.

A real ``amsitl plant`` process on 127.0.0.1 and the fake autopilot of
`tests.support.plant_rig`, extended to send MAV_CMD_INJECT_FAILURE
(COMMAND_LONG to system 1, component 200) in front of its answer to a chosen
frame, so the failure applies from that frame's controls on (strict lockstep:
deterministic), and to read the plant's COMMAND_ACKs. Effects are checked on
the wire (HIL_SENSOR bits, HIL_GPS, ODOMETRY) and in the plant's truth record
(the controls applied each frame). Every process is killed by PID in a finally.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from bridge.arm_messages import TorqueCmd
from bridge.hil import encode_hil_actuator_controls
from bridge.mavlink_stream import HilEncoder
from bridge.robot_description import RobotDescription
from tests.support.failure_codes import GARBAGE, GPS, GYRO, MOTOR, OFF, OK, SERVO, SLOW, STUCK, VIO
from tests.support.plant_rig import FakeAutopilot, PlantProcess, health_values, plant_processes
from tests.support.processes import REPO

FRAME_US = 5000
T_FAIL_US = 100_000  # failures are injected in front of the answer to this frame
T_OK_US = 300_000  # ... and restored here


def _inject(unit: int, kind: int, instance: int = 0, *, p1: float | None = None) -> bytes:
    """MAV_CMD_INJECT_FAILURE as the controller forwards it: COMMAND_LONG to 1:200."""
    msg = mavlink.MAVLink_command_long_message(
        1, 200, 420, 0, float(unit) if p1 is None else p1, float(kind), float(instance), 0, 0, 0, 0
    )
    return HilEncoder(component_id=1).pack(msg)


@dataclass
class FaultyPeer(FakeAutopilot):
    """The fake autopilot, keeping what it reads and answering with any motors."""

    motors_at: Callable[[int], np.ndarray] | None = None  # None: the hover commands
    commands_at: dict[int, bytes] = field(default_factory=dict)  # frame time -> bytes sent first
    sensors: list[tuple[int, int]] = field(default_factory=list)  # (time_usec, fields_updated)
    gps_times: list[int] = field(default_factory=list)
    odometry: list[tuple[int, np.ndarray, int]] = field(default_factory=list)  # (t, NED xyz, q)
    truth_ned: list[tuple[int, np.ndarray]] = field(default_factory=list)
    acks: list[tuple[int, int]] = field(default_factory=list)  # (command, result)

    def read(self, timeout_s: float = 1.0) -> list:
        msgs = super().read(timeout_s)
        for m in msgs:
            kind = m.get_type()
            if kind == "HIL_SENSOR":
                self.sensors.append((int(m.time_usec), int(m.fields_updated)))
            elif kind == "HIL_GPS":
                self.gps_times.append(int(m.time_usec))
            elif kind == "ODOMETRY":
                self.odometry.append((int(m.time_usec), np.array([m.x, m.y, m.z]), m.quality))
            elif kind == "HIL_STATE_QUATERNION":
                ned_m = np.array([m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3])
                self.truth_ned.append((int(m.time_usec), ned_m))
            elif kind == "COMMAND_ACK":
                self.acks.append((int(m.command), int(m.result)))
        return msgs

    def answer(self, t_us: int, *, extra: bytes = b"") -> None:
        motors = self.hover.motors if self.motors_at is None else self.motors_at(t_us)
        msg = encode_hil_actuator_controls(time_usec=t_us, motors=motors, armed=True)
        self.sock.sendall(self.commands_at.get(t_us, b"") + extra + self.encoder.pack(msg))
        if self.link is not None and t_us <= self.torques_until_us:
            self.link.send(TorqueCmd(seq=self._tau_seq, t_us=t_us, tau_arm_nm=self.hover.tau_nm))
            self._tau_seq += 1

    def fly_to_the_end(self) -> None:
        """Answer every frame until the plant closes the link (its --duration)."""
        with pytest.raises(ConnectionError):
            self.run(frames=100_000)


def _record(path: Path) -> dict:
    rec = np.load(path)
    return {
        **{k: rec[k] for k in rec.files if k != "health"},
        "health": json.loads(str(rec["health"])),
    }


def _wait(plant: PlantProcess, timeout_s: float = 10.0) -> int:
    return plant.proc.wait(timeout=timeout_s)


# --------------------------------------------------------------------- motors


def test_motor_off_applies_zero_thrust_and_ok_restores(start_plant, peers, hover, tmp_path):
    # Given a strict plant recording its truth for 0.4 s, flown with the hover commands
    record = tmp_path / "truth.npz"
    plant = start_plant(
        "--lockstep", "strict", "--no-arm-lockstep", "--duration", "0.4", "--record", str(record)
    )
    peer = FaultyPeer(plant, hover, arm=False)
    peers.append(peer)
    # When motor 3 (rotor 2) is switched off at 0.1 s and back on at 0.3 s, between two
    # commands the plant does not simulate (SLOW) and one for a ninth motor (no such rotor)
    peer.commands_at = {
        T_FAIL_US: _inject(MOTOR, OFF, 3) + _inject(MOTOR, SLOW, 1),
        T_OK_US: _inject(MOTOR, OK, 3) + _inject(MOTOR, OFF, 9),
    }
    peer.connect()
    peer.fly_to_the_end()
    assert _wait(plant) == 0
    # Then each command got its ACK: accepted, unsupported, accepted, denied
    assert peer.acks == [(420, 0), (420, 3), (420, 0), (420, 2)]
    # and rotor 2 produced no thrust from the frame of the injection to the frame of OK
    rec = _record(record)
    t, applied = rec["t_us"], rec["applied"]
    f_hover = RobotDescription.load().max_rotor_force_n * hover.motors**2
    off = (t >= T_FAIL_US) & (t < T_OK_US)
    assert np.all(applied[off, 2] == 0.0)
    np.testing.assert_allclose(applied[~off, 2], f_hover[2], rtol=1e-6)
    np.testing.assert_allclose(
        applied[:, [0, 1, 3, 4, 5, 6, 7]], np.tile(np.delete(f_hover, 2), (len(t), 1)), rtol=1e-6
    )
    assert rec["health"]["failure_commands"] == 4 and rec["health"]["failures_active"] == []
    err = plant.stderr()
    assert "SYSTEM_MOTOR OFF: rotor 2 -> ACCEPTED" in err and "-> UNSUPPORTED" in err


def test_motor_stuck_holds_its_thrust_whatever_the_command(start_plant, peers, hover, tmp_path):
    # Given a strict plant and a peer that throttles every rotor down to 90 % after 0.1 s
    record = tmp_path / "truth.npz"
    plant = start_plant(
        "--lockstep", "strict", "--no-arm-lockstep", "--duration", "0.25", "--record", str(record)
    )
    peer = FaultyPeer(
        plant, hover, arm=False, motors_at=lambda t: hover.motors * (0.9 if t >= T_FAIL_US else 1.0)
    )
    peers.append(peer)
    # When motor 1 (rotor 0) sticks at the frame the throttle changes
    peer.commands_at = {T_FAIL_US: _inject(MOTOR, STUCK, 1)}
    peer.connect()
    peer.fly_to_the_end()
    assert _wait(plant) == 0 and peer.acks == [(420, 0)]
    # Then rotor 0 keeps the thrust of the frame before, the others follow the command
    rec = _record(record)
    t, applied = rec["t_us"], rec["applied"]
    f_hover = RobotDescription.load().max_rotor_force_n * hover.motors**2
    after = t >= T_FAIL_US
    np.testing.assert_allclose(applied[after, 0], f_hover[0], rtol=1e-6)
    np.testing.assert_allclose(
        applied[after, 1:8], np.tile(0.81 * f_hover[1:], (after.sum(), 1)), rtol=1e-5
    )
    assert rec["health"]["failures_active"] == ["SYSTEM_MOTOR1:STUCK"]


# -------------------------------------------------------------------- sensors


def test_sensor_streams_off_and_back_while_lockstep_continues(start_plant, peers, hover) -> None:
    # Given a strict plant, 0.4 s
    plant = start_plant("--lockstep", "strict", "--no-arm-lockstep", "--duration", "0.4")
    peer = FaultyPeer(plant, hover, arm=False)
    peers.append(peer)
    # When the gyro and the GPS are switched off at 0.1 s and restored at 0.3 s
    peer.commands_at = {
        T_FAIL_US: _inject(GYRO, OFF, 0) + _inject(GPS, OFF, 1),
        T_OK_US: _inject(GYRO, OK) + _inject(GPS, OK),
    }
    peer.connect()
    peer.fly_to_the_end()
    assert _wait(plant) == 0 and peer.acks == [(420, 0)] * 4
    # Then frames kept coming in steady steps (HIL_SENSOR is PX4's clock: always sent) ...
    t = np.array([s[0] for s in peer.sensors])
    assert np.array_equal(t, np.arange(len(t)) * FRAME_US) and t[-1] >= 395_000
    # ... without the gyro bits (0x38) while it was off, with every bit otherwise
    fields = np.array([s[1] for s in peer.sensors])
    off = (t > T_FAIL_US) & (t <= T_OK_US)
    assert np.all(fields[off] == 0x1BFF & ~0x38) and np.all(fields[~off] == 0x1BFF)
    # ... and no HIL_GPS while the GPS was off (10 Hz otherwise)
    gps = np.array(peer.gps_times)
    assert not np.any((gps > T_FAIL_US) & (gps <= T_OK_US))
    assert np.any(gps > T_OK_US) and np.any(gps <= T_FAIL_US)


def test_pose_feed_off_then_garbage_then_ok(start_plant, peers, hover) -> None:
    # Given a strict plant, 0.4 s, and a pose feed that fails at 0.1 s (off), turns to
    # garbage at 0.2 s and is restored at 0.3 s
    plant = start_plant("--lockstep", "strict", "--no-arm-lockstep", "--duration", "0.4")
    peer = FaultyPeer(plant, hover, arm=False)
    peers.append(peer)
    peer.commands_at = {
        T_FAIL_US: _inject(VIO, OFF),
        200_000: _inject(VIO, GARBAGE),
        T_OK_US: _inject(VIO, OK),
    }
    peer.connect()
    peer.fly_to_the_end()
    assert _wait(plant) == 0 and peer.acks == [(420, 0)] * 3
    odo = {t: (xyz, q) for t, xyz, q in peer.odometry}
    ok = [t for t in odo if t <= T_FAIL_US or t > T_OK_US]
    off = [t for t in odo if T_FAIL_US < t <= 200_000]
    garbage = [t for t in odo if 200_000 < t <= T_OK_US]
    # Then ODOMETRY still came every frame (the controller's frame marker) ...
    assert len(odo) == len(peer.sensors)
    # ... with a NaN pose and quality -1 ("failed") while off
    assert all(np.all(np.isnan(odo[t][0])) and odo[t][1] == -1 for t in off)
    # ... with valid-CRC garbage metres away from the vehicle (it hovers at 2 m: NED z = -2)
    far = [np.linalg.norm(odo[t][0] - [0.0, 0.0, -2.0]) for t in garbage]
    assert len(far) == 20 and np.median(far) > 10.0 and all(odo[t][1] == 100 for t in garbage)
    # ... and the true pose (within mm) before and after
    assert all(np.linalg.norm(odo[t][0] - [0.0, 0.0, -2.0]) < 0.05 for t in ok)


# ------------------------------------------------------------------------ arm


def test_arm_torque_stream_stopped_by_injection_triggers_the_watchdog(
    start_plant, peers, hover, tmp_path
) -> None:
    # Given a strict plant that waits for the arm torques too, with a 20 ms watchdog
    record = tmp_path / "truth.npz"
    plant = start_plant(
        "--lockstep", "strict", "--stale-after-ms", "20", "--stale-action", "hold",
        "--duration", "0.4", "--record", str(record),
    )  # fmt: skip
    peer = FaultyPeer(plant, hover)
    peers.append(peer)
    # When the servos' stream is cut at 0.1 s and restored at 0.3 s (the peer keeps sending)
    peer.commands_at = {T_FAIL_US: _inject(SERVO, OFF), T_OK_US: _inject(SERVO, OK)}
    peer.connect()
    peer.fly_to_the_end()
    assert _wait(plant) == 0 and peer.acks == [(420, 0), (420, 0)]
    # Then lockstep went on (every frame answered, no timeout) ...
    rec = _record(record)
    health = rec["health"]
    assert len(rec["t_us"]) == 80 and health["timeouts"] == 0
    # ... the watchdog saw one stale episode and held the arm (not the commanded torques) ...
    assert health["stale_arm"] == 1 and health["dropped_torques"] >= 38
    t, tau = rec["t_us"], rec["applied"][:, 8:]
    held = (t > T_FAIL_US + 20_000) & (t < T_OK_US)
    assert np.all(np.max(np.abs(tau[held] - hover.tau_nm), axis=1) > 1e-3)
    # ... and the commanded torques apply again once restored
    np.testing.assert_allclose(
        tau[t > T_OK_US + FRAME_US], np.tile(hover.tau_nm, (sum(t > T_OK_US + FRAME_US), 1))
    )
    assert "arm torque command stale" in plant.stderr()


# -------------------------------------------------------------- physics guards


_SABOTAGE = """
import sys
import plant.physics as physics
from deploy.cli import main

_step = physics.Plant.step


def step(self, n=1):
    # What a solver blow-up looks like to MuJoCo: a huge velocity, once, at t >= 0.1 s
    if self.data.time >= 0.1 and not getattr(self, "_sabotaged", False):
        self._sabotaged = True
        self.data.qvel[6] = 1e12
    _step(self, n)


physics.Plant.step = step
sys.exit(main(sys.argv[1:]))
"""


@pytest.fixture
def start_sabotaged_plant(tmp_path) -> Iterator:
    """A real plant process whose physics the test blows up at t = 0.1 s."""
    with plant_processes(
        [sys.executable, "-c", _SABOTAGE, "plant"],
        cwd=tmp_path,  # MuJoCo writes MUJOCO_LOG.TXT into the working directory
        env={"PYTHONPATH": str(REPO)},
    ) as start:
        yield start


def test_divergence_exits_with_code_6_and_keeps_the_record(
    start_sabotaged_plant, peers, hover, tmp_path
) -> None:
    # Given a strict plant whose physics blows up at 0.1 s (MuJoCo then resets its data)
    record = tmp_path / "truth.npz"
    plant = start_sabotaged_plant(
        "--lockstep", "strict", "--no-arm-lockstep", "--record", str(record)
    )
    peer = FaultyPeer(plant, hover, arm=False)
    peers.append(peer)
    peer.connect()
    # When it is flown
    with pytest.raises(ConnectionError):
        peer.run(frames=1000)
    # Then it stops at once with exit code 6, saying why, instead of flying on from the reset
    assert _wait(plant) == 6
    err = plant.stderr()
    assert "physics diverged in the frame ending at t=0.105 s" in err and "QVEL at DOF 6" in err
    assert max(peer.sensor_times) <= 100_000
    # and the truth so far is saved, the last row the frame that diverged
    rec = _record(record)
    assert rec["t_us"][-1] == 100_000 and rec["health"]["stop_reason"] == "physics diverged"
    assert np.all(np.isfinite(rec["xi"]))


def test_a_fall_is_a_crash_and_exits_with_code_7(start_plant, peers, hover) -> None:
    # Given a plant told to exit on a crash, and a peer commanding zero thrust (armed)
    plant = start_plant("--lockstep", "strict", "--no-arm-lockstep", "--on-crash", "exit")
    peer = FaultyPeer(plant, hover, arm=False, motors_at=lambda t: np.zeros(8))
    peers.append(peer)
    peer.connect()
    # When the vehicle falls from its 2 m hover
    with pytest.raises(ConnectionError):
        peer.run(frames=1000)
    # Then the floor impact (about 5 m/s, above the 2 m/s limit) ends the run with code 7
    assert _wait(plant) == 7
    err = plant.stderr()
    assert "vehicle crashed at t=0.5" in err and "hit the floor at" in err and "crashed=1" in err


def test_a_flip_is_reported_and_the_run_continues(start_plant, peers, hover, tmp_path) -> None:
    # Given a plant that continues after a crash, with a 30 deg tilt limit, 0.16 s long, and a
    # peer with full thrust on the +x side (the limit and the duration end the run before the
    # tumbling arm reaches the joint speeds, ~10 rad/s at 0.2 s, where the explicit eq. 74
    # friction makes MuJoCo diverge: see the closing notes of this change)
    record = tmp_path / "truth.npz"
    plant = start_plant(
        "--lockstep", "strict", "--no-arm-lockstep", "--crash-tilt", "30",
        "--duration", "0.16", "--record", str(record),
    )  # fmt: skip
    one_side = np.zeros(8)
    one_side[[0, 1, 6, 7]] = 1.0  # rotors of the arms at 45 and 315 deg
    peer = FaultyPeer(plant, hover, arm=False, motors_at=lambda t: one_side)
    peers.append(peer)
    peer.connect()
    peer.fly_to_the_end()
    # Then the flip is reported once, as a tilt past the limit, and the run goes to its end
    assert _wait(plant) == 0
    err = plant.stderr()
    assert err.count("vehicle crashed") == 1 and "tilted" in err and "continuing" in err
    health = _record(record)["health"]
    assert health["crash"].startswith("tilted") and 0.08 < health["crash_t_s"] < 0.15
    assert health["stop_reason"] == "duration reached"


# ------------------------------------------------------------------ bad input


def _fuzzed_blob(rng: np.random.Generator, t_us: int) -> bytes:
    """Garbage of every kind the fuzz tests use, for one frame (deterministic from rng)."""
    enc = HilEncoder(component_id=1)
    nan_u = [0.5] * 16
    nan_u[int(rng.integers(8))] = float(rng.choice([math.nan, math.inf, -1.0, 7.0]))
    bad = [
        enc.pack(mavlink.MAVLink_hil_actuator_controls_message(t_us, nan_u, 129, 1)),
        enc.pack(mavlink.MAVLink_hil_actuator_controls_message(2**62, [0.9] * 16, 129, 1)),
        _inject(MOTOR, OFF, 0, p1=float(rng.choice([math.nan, 101.5, math.inf]))),
        bytes(rng.integers(0, 256, size=int(rng.integers(1, 200)), dtype=np.uint8)),
    ]
    frame = bytearray(enc.pack(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)))
    frame[-1] ^= 0x5A  # bad CRC
    unknown = bytearray(enc.pack(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)))
    unknown[7:10] = (60000).to_bytes(3, "little")
    truncated = enc.pack(mavlink.MAVLink_hil_sensor_message(0, *[0.0] * 13, 0, 0))[:17]
    bad += [bytes(frame), bytes(unknown), truncated]
    order = rng.permutation(len(bad))
    return b"".join(bad[i] for i in order)


def test_a_fuzzed_stream_then_a_valid_run_completes(start_plant, peers, hover, tmp_path) -> None:
    # Given a strict plant, 1 s, and a peer that puts garbage in front of its first 100 answers
    record = tmp_path / "truth.npz"
    plant = start_plant(
        "--lockstep", "strict", "--no-arm-lockstep", "--duration", "1.0", "--record", str(record)
    )
    peer = FaultyPeer(plant, hover, arm=False)
    peers.append(peer)
    rng = np.random.default_rng(7)
    sent = [0]

    def extra(t_us: int) -> bytes:
        if t_us >= 500_000:
            return b""
        blob = _fuzzed_blob(rng, t_us)
        sent[0] += len(blob)
        return blob

    peer.connect()
    with pytest.raises(ConnectionError):
        peer.run(frames=100_000, extra=extra)
    # Then the run completed: every frame in steady steps, exit 0
    assert _wait(plant) == 0
    t = np.array(peer.sensor_times)
    assert np.array_equal(t, np.arange(len(t)) * FRAME_US) and t[-1] >= 995_000
    # and nothing invalid reached the rotors: hover thrust every frame, the vehicle level
    rec = _record(record)
    f_hover = RobotDescription.load().max_rotor_force_n * hover.motors**2
    np.testing.assert_allclose(rec["applied"][:, :8], np.tile(f_hover, (200, 1)), rtol=1e-6)
    assert np.max(np.abs(rec["xi"][:, 2] - 2.0)) < 0.05
    # and every garbage kind was counted, every garbage command refused and ACKed
    health = rec["health"]
    assert health["rejected_actuators"] == 200 and health["future_actuators"] == 100
    assert health["failure_commands"] == 100 and health["failure_commands_refused"] == 100
    assert health["failures_active"] == [] and len(peer.acks) == 100
    assert all(result == 2 for _, result in peer.acks)
    err = plant.stderr()
    for key in ("bad_crc", "unknown_id", "garbage"):
        assert health_values(err, key)[-1] > 0, key
    print(f"fuzzed bytes sent to the plant: {sent[0]} in 100 frames")
