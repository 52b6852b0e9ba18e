"""bridge/hil.py, pose_feed.py, mavlink_stream.py: HIL messages, units, actuator validation,
the pose feed's ODOMETRY and the stream parser."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from bridge import frames, hil, hil_types, pose_feed
from bridge import mavlink_stream as mav_stream
from bridge.geometry import rotation_from_ypr

G = 9.81
HOME = frames.PX4_SITL_HOME
F32 = {"rtol": 1e-6, "atol": 1e-6}  # HIL floats travel as float32


def _through_bytes(msg: mavlink.MAVLink_message) -> mavlink.MAVLink_message:
    """Pack with the simulator's identity and parse back: exactly one message."""
    out = mav_stream.HilDecoder().feed(mav_stream.HilEncoder().pack(msg))
    assert len(out) == 1
    return out[0]


def _sensor(**overrides) -> mavlink.MAVLink_hil_sensor_message:
    kwargs = {
        "time_usec": 4000,
        "accel_B_m_s2": np.array([0.0, 0.0, G]),
        "gyro_B_rad_s": np.array([0.1, 0.2, 0.3]),
        "mag_B_gauss": np.array([0.0113, 0.2151, -0.4301]),
        "abs_pressure_hpa": 955.97,
        "pressure_alt_m": 488.0,
        "temperature_degc": 11.83,
    }
    kwargs.update(overrides)
    return hil.encode_hil_sensor(**kwargs)


# ------------------------------------------------------------------ HIL_SENSOR


def test_fields_updated_bits() -> None:
    assert hil.HIL_SENSOR_ACCEL == 0x7
    assert hil.HIL_SENSOR_GYRO == 0x38
    assert hil.HIL_SENSOR_MAG == 0x1C0
    assert hil.HIL_SENSOR_BARO == 0x1A00  # abs pressure 0x200 | pressure alt 0x800 | temp 0x1000
    assert hil.HIL_SENSOR_ALL == 0x1BFF  # diff pressure (0x400) stays clear: no pitot
    assert _sensor().fields_updated == 0x1BFF
    assert _sensor(fields_updated=hil.HIL_SENSOR_ACCEL | hil.HIL_SENSOR_GYRO).fields_updated == 0x3F


def test_hil_sensor_units_and_frames() -> None:
    m = _through_bytes(_sensor())
    assert m.get_type() == "HIL_SENSOR" and m.id == 0 and m.time_usec == 4000
    np.testing.assert_allclose([m.xacc, m.yacc, m.zacc], [0.0, 0.0, -G], **F32)  # FRD at rest
    np.testing.assert_allclose([m.xgyro, m.ygyro, m.zgyro], [0.1, -0.2, -0.3], **F32)
    np.testing.assert_allclose([m.xmag, m.ymag, m.zmag], [0.0113, -0.2151, 0.4301], **F32)
    assert m.abs_pressure == pytest.approx(955.97, rel=1e-6)  # hPa
    assert m.diff_pressure == 0.0


def test_hil_sensor_round_trip() -> None:
    data = hil.decode_hil_sensor(_through_bytes(_sensor()))
    np.testing.assert_allclose(data.accel_B_m_s2, [0.0, 0.0, G], **F32)
    np.testing.assert_allclose(data.gyro_B_rad_s, [0.1, 0.2, 0.3], **F32)
    again = hil.decode_hil_sensor(_through_bytes(hil.encode_hil_sensor(**vars(data))))
    np.testing.assert_array_equal(again.mag_B_gauss, data.mag_B_gauss)
    assert (again.fields_updated, again.sensor_id) == (0x1BFF, 0)


def test_frames_carry_the_simulator_identity_and_sequence() -> None:
    encoder = mav_stream.HilEncoder()
    frames_ = [encoder.pack(_sensor()) for _ in range(3)]
    out = mav_stream.HilDecoder().feed(b"".join(frames_))
    assert all(f[0] == 0xFD for f in frames_)  # MAVLink 2
    assert [(m.get_srcSystem(), m.get_srcComponent()) for m in out] == [(1, 200)] * 3
    assert [m.get_seq() for m in out] == [0, 1, 2]


def test_heartbeat() -> None:
    m = _through_bytes(hil.encode_heartbeat())
    assert (m.type, m.autopilot, m.system_status) == (
        mavlink.MAV_TYPE_GENERIC,
        mavlink.MAV_AUTOPILOT_INVALID,
        mavlink.MAV_STATE_ACTIVE,
    )


# --------------------------------------------------------------------- HIL_GPS


def _gps(**overrides) -> mavlink.MAVLink_hil_gps_message:
    lat, lon, alt = frames.geodetic_from_world(np.array([0.0, 10.0, 2.0]))  # 10 m N, 2 m up
    kwargs = {
        "time_usec": 200_000,
        "lat_deg": lat,
        "lon_deg": lon,
        "alt_msl_m": alt,
        "v_W_m_s": np.array([3.0, 0.0, 1.0]),  # 3 m/s East, climbing 1 m/s
        "course_over_ground_deg": 90.0,
        "eph_m": 1.0,
        "epv_m": 1.5,
    }
    kwargs.update(overrides)
    return hil.encode_hil_gps(**kwargs)


def test_hil_gps_units() -> None:
    m = _through_bytes(_gps())
    assert m.lat == round((HOME.lat_deg + math.degrees(10.0 / frames.EARTH_RADIUS_M)) * 1e7)
    assert m.lon == round(HOME.lon_deg * 1e7)
    assert m.alt == 490_000  # mm MSL
    assert (m.vn, m.ve, m.vd, m.vel) == (0, 300, -100, 300)  # cm/s NED, ground speed
    assert (m.cog, m.eph, m.epv) == (9000, 100, 150)  # cdeg, cm, cm
    assert (m.fix_type, m.satellites_visible, m.yaw) == (3, 10, 0)


def test_hil_gps_unknowns_and_saturation() -> None:
    m = _through_bytes(
        _gps(course_over_ground_deg=math.nan, eph_m=math.nan, v_W_m_s=np.array([0.0, 400.0, 0.0]))
    )
    assert (m.cog, m.eph) == (hil.UINT16_UNKNOWN, hil.UINT16_UNKNOWN)
    assert m.vn == 32767  # int16 saturates instead of wrapping
    assert _gps(course_over_ground_deg=-90.0).cog == 27000
    assert _gps(course_over_ground_deg=359.999).cog == 0


def test_hil_gps_round_trip() -> None:
    m = _through_bytes(_gps())
    t_us, fix = hil.decode_hil_gps(m)
    assert t_us == 200_000
    np.testing.assert_allclose(
        frames.world_from_geodetic(fix.lat_deg, fix.lon_deg, fix.alt_msl_m),
        [0.0, 10.0, 2.0],
        atol=0.02,
    )
    np.testing.assert_allclose(fix.v_W_m_s, [3.0, 0.0, 1.0])
    assert (fix.course_over_ground_deg, fix.eph_m, fix.epv_m) == (90.0, 1.0, 1.5)
    # the decoded fix re-encodes to the very same fields
    assert hil.encode_hil_gps(time_usec=t_us, **vars(fix)).to_dict() == m.to_dict()


# ------------------------------------------------------------ HIL_STATE_QUATERNION


def _truth(**overrides) -> hil_types.VehicleTruth:
    kwargs = {
        "p_WB_W_m": np.array([0.0, 0.0, 1.0]),
        "R_WB": np.eye(3),
        "v_WB_W_m_s": np.array([1.0, 2.0, -0.5]),
        "omega_B_rad_s": np.array([0.1, 0.2, 0.3]),
        "a_WB_W_m_s2": np.array([0.0, 0.0, -G]),  # free fall
    }
    kwargs.update(overrides)
    return hil_types.VehicleTruth(**kwargs)


def test_hil_state_quaternion_units() -> None:
    m = _through_bytes(hil.encode_hil_state_quaternion(time_usec=5000, truth=_truth()))
    s = math.sqrt(0.5)
    np.testing.assert_allclose(m.attitude_quaternion, [s, 0.0, 0.0, s], **F32)  # yaw +90
    np.testing.assert_allclose([m.rollspeed, m.pitchspeed, m.yawspeed], [0.1, -0.2, -0.3], **F32)
    assert (m.lat, m.lon, m.alt) == (round(HOME.lat_deg * 1e7), round(HOME.lon_deg * 1e7), 489_000)
    assert (m.vx, m.vy, m.vz) == (200, 100, 50)  # cm/s NED: 2 N, 1 E, 0.5 down
    assert (m.xacc, m.yacc, m.zacc) == (0, 0, 9810)  # mm/s² NED, what PX4 divides by 1000
    assert m.true_airspeed == m.ind_airspeed == round(100 * math.sqrt(1 + 4 + 0.25))


def test_hil_state_quaternion_round_trip() -> None:
    truth = _truth(
        p_WB_W_m=np.array([12.0, -7.0, 3.0]),
        R_WB=rotation_from_ypr(np.array([0.4, -0.3, 0.2])),
        a_WB_W_m_s2=np.array([1.0, -2.0, 0.5]),
    )
    t_us, back = hil.decode_hil_state_quaternion(
        _through_bytes(hil.encode_hil_state_quaternion(time_usec=7, truth=truth))
    )
    assert t_us == 7
    np.testing.assert_allclose(back.p_WB_W_m, truth.p_WB_W_m, atol=0.01)  # degE7 ~ 1 cm
    np.testing.assert_allclose(back.R_WB, truth.R_WB, atol=1e-6)
    np.testing.assert_allclose(back.v_WB_W_m_s, truth.v_WB_W_m_s, atol=0.005)
    np.testing.assert_allclose(back.omega_B_rad_s, truth.omega_B_rad_s, **F32)
    np.testing.assert_allclose(back.a_WB_W_m_s2, truth.a_WB_W_m_s2, atol=0.0005)


# ---------------------------------------------------------------------- ODOMETRY


def test_odometry_frames_and_covariance() -> None:
    pose = pose_feed.PoseFeed(
        p_WB_W_m=np.array([1.0, 2.0, 3.0]),
        R_WB=np.eye(3),  # nose East
        v_WB_W_m_s=np.array([1.0, 0.0, 0.0]),  # moving East = forward
        omega_B_rad_s=np.array([0.1, 0.2, 0.3]),
        position_std_m=1e-3,
        orientation_std_rad=5e-3,
        velocity_std_m_s=0.01,
        angular_rate_std_rad_s=0.02,
    )
    m = _through_bytes(pose_feed.encode_odometry(time_usec=9, pose=pose))
    assert (m.frame_id, m.child_frame_id) == (
        mavlink.MAV_FRAME_LOCAL_NED,
        mavlink.MAV_FRAME_BODY_FRD,
    )
    assert m.estimator_type == mavlink.MAV_ESTIMATOR_TYPE_VISION
    np.testing.assert_allclose([m.x, m.y, m.z], [2.0, 1.0, -3.0], **F32)
    np.testing.assert_allclose([m.vx, m.vy, m.vz], [1.0, 0.0, 0.0], **F32)  # body FRD
    np.testing.assert_allclose([m.rollspeed, m.pitchspeed, m.yawspeed], [0.1, -0.2, -0.3], **F32)
    cov = np.array(m.pose_covariance)
    diag = [0, 6, 11, 15, 18, 20]
    np.testing.assert_allclose(cov[diag], [1e-6] * 3 + [2.5e-5] * 3, rtol=1e-6)
    assert np.count_nonzero(np.delete(cov, diag)) == 0

    t_us, back = pose_feed.decode_odometry(m)
    assert t_us == 9
    np.testing.assert_allclose(back.p_WB_W_m, pose.p_WB_W_m, **F32)
    np.testing.assert_allclose(back.v_WB_W_m_s, pose.v_WB_W_m_s, **F32)
    np.testing.assert_allclose(back.R_WB, np.eye(3), atol=1e-7)
    assert back.position_std_m == pytest.approx(1e-3, rel=1e-6)
    assert back.angular_rate_std_rad_s == pytest.approx(0.02, rel=1e-6)


def test_odometry_unknown_covariance_and_unsupported_frame() -> None:
    pose = pose_feed.PoseFeed(
        p_WB_W_m=np.zeros(3), R_WB=np.eye(3), v_WB_W_m_s=np.zeros(3), omega_B_rad_s=np.zeros(3)
    )
    m = _through_bytes(pose_feed.encode_odometry(time_usec=1, pose=pose))
    assert math.isnan(m.pose_covariance[0]) and math.isnan(m.velocity_covariance[0])
    m.frame_id = mavlink.MAV_FRAME_LOCAL_FRD
    rejected = pose_feed.decode_odometry(m)
    assert isinstance(rejected, hil.Rejection) and "frame_id" in rejected.reason


_angles = st.floats(-math.pi, math.pi)
_edge_angles = st.sampled_from([0.0, -0.0, math.pi, -math.pi, math.pi / 2, -math.pi / 2])


@settings(max_examples=500, deadline=None, derandomize=True)
@given(
    p=st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3),
    ypr=st.lists(st.one_of(_angles, _edge_angles), min_size=3, max_size=3),
)
def test_odometry_pose_round_trip_gives_the_codecs_bits(p, ypr) -> None:
    """The in-process wire model (float32 cast) equals building, packing, parsing, decoding."""
    p_W, R_WB = np.array(p), rotation_from_ypr(np.array(ypr))
    nan3 = np.full(3, math.nan)
    pose = pose_feed.PoseFeed(p_WB_W_m=p_W, R_WB=R_WB, v_WB_W_m_s=nan3, omega_B_rad_s=nan3)
    _, back = pose_feed.decode_odometry(
        _through_bytes(pose_feed.encode_odometry(time_usec=0, pose=pose))
    )
    p_fast, R_fast = pose_feed.odometry_pose_round_trip(p_W, R_WB)
    assert p_fast.tobytes() == back.p_WB_W_m.tobytes()  # bits, signed zeros included
    assert R_fast.tobytes() == back.R_WB.tobytes()


def test_pose_feed_message_and_xi_from_pose_message_invert_each_other() -> None:
    """The plant's ODOMETRY of xi and the controller's xi of it: float32 pose, exact joints."""
    from plant.physics import MeasurementNoise

    xi = np.array([0.3, -1.2, 2.0, 0.4, -0.2, 0.1, 0.1, 0.8, -0.3, 0.2, 0.8, -0.5])
    noise = MeasurementNoise()
    m = _through_bytes(pose_feed.pose_feed_message(5000, xi, noise))
    assert (m.time_usec, m.quality) == (5000, pose_feed.ODOMETRY_QUALITY_OK)
    assert np.isnan([m.vx, m.vy, m.vz, m.rollspeed]).all()  # velocities not measured
    np.testing.assert_allclose(m.pose_covariance[0], noise.vehicle_position_m**2, rtol=1e-6)
    np.testing.assert_allclose(m.pose_covariance[15], noise.vehicle_orientation_rad**2, rtol=1e-6)
    back = pose_feed.xi_from_pose_message(m, xi[6:12])
    np.testing.assert_allclose(back[0:6], xi[0:6], rtol=0, atol=2e-7)  # float32 on the wire
    assert back[6:12].tobytes() == xi[6:12].tobytes()  # joints travel on Zenoh, not here
    # No noise model: zero covariance; a failed feed: NaN pose, covariance unknown.
    assert _through_bytes(pose_feed.pose_feed_message(0, xi, None)).pose_covariance[0] == 0.0
    failed = xi.copy()
    failed[0:6] = math.nan
    f = _through_bytes(
        pose_feed.pose_feed_message(0, failed, noise, quality=pose_feed.ODOMETRY_QUALITY_FAILED)
    )
    assert f.quality == -1 and math.isnan(f.pose_covariance[0])
    assert np.isnan(pose_feed.xi_from_pose_message(f, xi[6:12])[0:6]).all()
    # A message the codec rejects gives NaN, with the joints kept.
    m.frame_id = mavlink.MAV_FRAME_LOCAL_FRD
    rejected = pose_feed.xi_from_pose_message(m, xi[6:12])
    assert np.isnan(rejected[0:6]).all() and rejected[6:12].tobytes() == xi[6:12].tobytes()


# ------------------------------------------------------------ HIL_ACTUATOR_CONTROLS


MOTORS = np.linspace(0.0, 0.7, 8)


def test_actuator_controls_round_trip() -> None:
    msg = hil.encode_hil_actuator_controls(time_usec=123, motors=MOTORS, armed=True)
    assert msg.mode == 129 and msg.flags == 1  # custom-mode | armed, lockstep (PX4's values)
    cmd = hil.decode_hil_actuator_controls(_through_bytes(msg))
    assert isinstance(cmd, hil.ActuatorCommand)
    assert (cmd.time_usec, cmd.armed, cmd.lockstep) == (123, True, True)
    np.testing.assert_allclose(cmd.motors, MOTORS, **F32)

    cmd = hil.decode_hil_actuator_controls(
        hil.encode_hil_actuator_controls(
            time_usec=1, motors=np.zeros(8), armed=False, lockstep=False
        )
    )
    assert (cmd.armed, cmd.lockstep) == (False, False)


@pytest.mark.parametrize(
    ("bad", "reason"),
    [
        (math.nan, "not finite"),
        (math.inf, "not finite"),
        (-math.inf, "not finite"),
        (1.5, r"outside \[0, 1\]"),
        (-0.1, r"outside \[0, 1\]"),
    ],
)
def test_invalid_motor_commands_are_rejected(bad, reason) -> None:
    motors = MOTORS.copy()
    motors[2] = bad
    decoder = mav_stream.HilDecoder()
    msg = _through_bytes(hil.encode_hil_actuator_controls(time_usec=1, motors=motors, armed=True))
    result = decoder.decode_actuator_controls(msg)
    assert isinstance(result, hil.Rejection)
    assert "motor 2" in result.reason
    assert re.search(reason, result.reason)
    assert decoder.stats.actuator_rejected == 1 and decoder.stats.last_rejection == result.reason


def test_motor_float_slack_is_clipped_and_foreign_channels_ignored() -> None:
    msg = hil.encode_hil_actuator_controls(time_usec=1, motors=MOTORS, armed=True)
    msg.controls[0] = 1.0 + 1e-7
    msg.controls[12] = math.nan  # not a rotor channel: PX4 may leave it at anything
    cmd = hil.decode_hil_actuator_controls(msg)
    assert isinstance(cmd, hil.ActuatorCommand) and cmd.motors[0] == 1.0


# ---------------------------------------------------------------------- parser


def _unknown_id_frame(msg_id: int = 0xABCDE, payload: bytes = b"\x01\x02\x03\x04") -> bytes:
    """A well-framed MAVLink 2 message with an id no dialect knows (CRC cannot be checked)."""
    assert msg_id not in mavlink.mavlink_map
    header = bytes(
        [0xFD, len(payload), 0, 0, 7, 1, 1, msg_id & 0xFF, msg_id >> 8 & 0xFF, msg_id >> 16]
    )
    return header + payload + b"\x55\xaa"


def _px4_connect_frames() -> list[bytes]:
    """What PX4's SimulatorMavlink sends on connect: HEARTBEAT and SET_MESSAGE_INTERVAL."""
    px4 = mav_stream.HilEncoder(system_id=1, component_id=1)
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, 12, 0, 0, 0, 3)
    cmd = mavlink.MAVLink_command_long_message(
        0, 0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 115, 5000, 0, 0, 0, 0, 0
    )
    return [px4.pack(hb), px4.pack(cmd)]


def test_parser_recovers_framing_from_a_hostile_stream() -> None:
    enc = mav_stream.HilEncoder(system_id=1, component_id=1)
    good = [
        enc.pack(hil.encode_hil_actuator_controls(time_usec=t, motors=MOTORS, armed=True))
        for t in range(4)
    ]
    corrupted = bytearray(good[1])
    corrupted[20] ^= 0x40  # payload bit flip: CRC fails
    stream = b"".join(
        [
            b"\x00\x11garbage",
            good[0],
            bytes(corrupted),
            good[2][:17],  # truncated: its header claims bytes that belong to what follows
            _unknown_id_frame(),
            b"\xfd\xfe\xfd",  # false start markers
            good[2],
            *_px4_connect_frames(),
            good[3],
        ]
    )
    decoder = mav_stream.HilDecoder()
    out = decoder.feed(stream)
    assert [m.get_type() for m in out] == [
        "HIL_ACTUATOR_CONTROLS",
        "HIL_ACTUATOR_CONTROLS",
        "HEARTBEAT",
        "COMMAND_LONG",
        "HIL_ACTUATOR_CONTROLS",
    ]
    assert [m.time_usec for m in out if m.get_type() == "HIL_ACTUATOR_CONTROLS"] == [0, 2, 3]
    assert out[3].command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and out[3].param1 == 115
    s = decoder.stats
    assert s.frames == 5 and s.unknown_id == 1 and s.bad_crc >= 2 and s.garbage_bytes > 0
    assert s.bytes_in == len(stream)

    # Byte-by-byte delivery (TCP may split anywhere) gives the same messages.
    one_by_one = mav_stream.HilDecoder()
    trickled = [m for i in range(len(stream)) for m in one_by_one.feed(stream[i : i + 1])]
    assert [bytes(m.get_msgbuf()) for m in trickled] == [bytes(m.get_msgbuf()) for m in out]


def test_parser_accepts_mavlink1_and_signed_frames() -> None:
    v1 = hil.encode_heartbeat().pack(mavlink.MAVLink(None, 1, 200), force_mavlink1=True)
    signer = mavlink.MAVLink(None, 1, 200)
    signer.signing.secret_key = bytes(32)
    signer.signing.sign_outgoing = True
    signer.signing.timestamp = 1
    signed = hil.encode_heartbeat().pack(signer)
    assert v1[0] == 0xFE and signed[2] & mavlink.MAVLINK_IFLAG_SIGNED
    out = mav_stream.HilDecoder().feed(v1 + signed)
    assert [m.get_type() for m in out] == ["HEARTBEAT", "HEARTBEAT"]


def test_parser_holds_at_most_one_partial_frame() -> None:
    decoder = mav_stream.HilDecoder()
    frame = mav_stream.HilEncoder().pack(_sensor())
    assert decoder.feed(frame[:-1]) == []
    assert len(decoder.feed(frame[-1:] + bytes(range(0x10, 0x60)))) == 1
    assert decoder.feed(b"") == []
    assert len(decoder._buf) == 0  # garbage without start markers is dropped at once


# Segments of a stream: valid frames (v2 or v1), marker-free garbage, truncated and
# corrupted frames (which carry real start markers and headers).
_messages = st.one_of(
    st.builds(
        lambda t, u, armed: hil.encode_hil_actuator_controls(time_usec=t, motors=u, armed=armed),
        st.integers(0, 2**63 - 1),
        st.lists(st.floats(0.0, 1.0, width=32), min_size=8, max_size=8),
        st.booleans(),
    ),
    st.just(hil.encode_heartbeat()),
    st.builds(
        lambda t, z: _sensor(time_usec=t, accel_B_m_s2=np.array([0.0, 0.0, z])),
        st.integers(0, 2**40),
        st.floats(-100.0, 100.0, width=32),
    ),
)
_segments = st.lists(
    st.one_of(
        st.tuples(st.just("valid"), _messages, st.booleans()),
        st.tuples(
            st.just("garbage"),
            st.binary(max_size=40).map(lambda b: bytes(x for x in b if x not in (0xFD, 0xFE))),
        ),
        st.tuples(st.just("truncated"), _messages, st.integers(1, 10_000)),
        st.tuples(st.just("corrupt"), _messages, st.integers(0, 10_000), st.integers(1, 255)),
    ),
    max_size=12,
)


@settings(max_examples=120, deadline=None, derandomize=True)
@given(segments=_segments, cuts=st.lists(st.integers(1, 64), max_size=20))
def test_parser_property_valid_frames_survive_any_interleaving(segments, cuts) -> None:
    # Given valid frames interleaved with garbage, truncated and corrupted frames
    mav = mavlink.MAVLink(None, 1, 200)
    stream, expected = bytearray(), []
    for kind, *args in segments:
        if kind == "valid":
            msg, as_v1 = args
            frame = msg.pack(mav, force_mavlink1=as_v1)
            expected.append(bytes(frame))
            stream += frame
        elif kind == "garbage":
            stream += args[0]
        elif kind == "truncated":
            frame = args[0].pack(mav)
            stream += frame[: 1 + args[1] % (len(frame) - 1)]
        else:
            frame = bytearray(args[0].pack(mav))
            frame[args[1] % len(frame)] ^= args[2]
            stream += frame
    padding = b"".join(hil.encode_heartbeat().pack(mav) for _ in range(16))  # > one max frame
    data = bytes(stream) + padding

    # When it arrives in arbitrary chunks
    decoder, out, pos = mav_stream.HilDecoder(), [], 0
    for n in cuts:
        out += decoder.feed(data[pos : pos + n])
        pos += n
    out += decoder.feed(data[pos:])

    # Then every valid frame comes out, in order, before the padding
    got = [bytes(m.get_msgbuf()) for m in out]
    assert got[: len(expected)] == expected
    assert all(m.get_type() == "HEARTBEAT" for m in out[len(expected) :])
    assert decoder.stats.bytes_in == len(data)


# ------------------------------------- HilEncoder frames are pymavlink's, byte for byte


def _random_messages(rng: np.random.Generator, n: int):
    """Random messages of every type the plant sends (zero tails too: MAVLink 2 trims them)."""

    def f(k: int = 1) -> list[float]:
        v = rng.normal(size=k) * 10.0 ** rng.uniform(-3, 3)
        v[rng.random(k) < 0.3] = 0.0
        return [float(x) for x in v]

    def i(hi: int) -> int:
        return 0 if rng.random() < 0.3 else int(rng.integers(hi))

    for _ in range(n):
        yield mavlink.MAVLink_hil_sensor_message(i(2**63), *f(13), i(2**32), i(256))
        yield mavlink.MAVLink_hil_state_quaternion_message(
            i(2**63), f(4), *f(3), i(2**31), i(2**31), i(2**31),
            *(i(2**15) for _ in range(3)), i(2**16), i(2**16), *(i(2**15) for _ in range(3))
        )  # fmt: skip
        yield mavlink.MAVLink_odometry_message(
            i(2**63), i(256), i(256), *f(3), f(4), *f(6), f(21), f(21), i(256), i(256), i(128)
        )
        yield mavlink.MAVLink_hil_gps_message(
            i(2**63), i(256), i(2**31), i(2**31), i(2**31), i(2**16), i(2**16), i(2**16),
            i(2**15), i(2**15), i(2**15), i(2**16), i(256), i(256), i(2**16)
        )  # fmt: skip
        yield mavlink.MAVLink_hil_actuator_controls_message(i(2**63), f(16), i(256), i(2**63))
        yield mavlink.MAVLink_command_ack_message(
            i(2**16), i(256), i(256), i(2**31), i(256), i(256)
        )
        yield hil.encode_heartbeat()


def test_encoder_frames_equal_pymavlinks_own_packing():
    """Over random field values and 2000+ sequence numbers (wrapping at 256)."""
    ours = mav_stream.HilEncoder()
    theirs = mavlink.MAVLink(None, srcSystem=hil.SIM_SYSTEM_ID, srcComponent=hil.SIM_COMPONENT_ID)
    for msg in _random_messages(np.random.default_rng(11), 300):
        expected = msg.pack(theirs)
        theirs.seq = (theirs.seq + 1) % 256
        assert ours.pack(msg) == expected, msg.get_type()


def test_encoder_packs_messages_with_text_through_pymavlink():
    msg = mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_INFO, b"plant up", 0, 0)
    theirs = mavlink.MAVLink(None, srcSystem=hil.SIM_SYSTEM_ID, srcComponent=hil.SIM_COMPONENT_ID)
    assert mav_stream.HilEncoder().pack(msg) == msg.pack(theirs)


def test_actuator_motors_are_numpys_clip_at_the_tolerance_edges():
    edges = [0.0, -0.0, 1.0, 0.5, -1e-7, 1.0 + 1e-7, -hil.MOTOR_RANGE_TOLERANCE, 1e-300]
    for u in edges:
        msg = _through_bytes(
            hil.encode_hil_actuator_controls(time_usec=1, motors=[u] * 8, armed=True)
        )
        expected = np.clip(np.array(msg.controls[:8], dtype=float), 0.0, 1.0)
        assert hil.decode_hil_actuator_controls(msg).motors.tobytes() == expected.tobytes()
