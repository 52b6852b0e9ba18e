"""Unit tests of bridge/signing.py: key files, the signature check, replays, signing.

Frames are made by pymavlink's own signing code (an independent implementation
of the same specification), so the checker is tested against it, and the
frames our encoder signs are verified by pymavlink's checker.
"""

from __future__ import annotations

import hashlib
import math

import pytest
from pymavlink.dialects.v20 import common as mavlink

from bridge.link_proxy import split_frames
from bridge.signing import (
    NEW_STREAM_WINDOW_TICKS,
    SIGNING_EPOCH_UNIX_S,
    LinkEncoder,
    SignatureChecker,
    SigningGate,
    SigningKeyError,
    SigningMode,
    Verdict,
    is_signed,
    load_key,
    parse_key,
    save_key,
    timestamp_from_unix,
)

KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(101, 133))
NOW = 300_000 * 100_000  # some wall-clock time in ticks (2015 + 300000 s)


def frame(
    *, key: bytes | None = KEY, ts: int = NOW, link_id: int = 0, src: tuple = (255, 190)
) -> bytes:
    """A COMMAND_LONG (arm) frame from ``src``, signed by pymavlink with ``key``/``ts``."""
    mav = mavlink.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = link_id
        mav.signing.timestamp = ts
    return mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav)


# ------------------------------------------------------------------ key files


def test_key_is_32_raw_bytes_or_64_hex_characters(tmp_path) -> None:
    assert parse_key(KEY) == KEY
    assert parse_key(KEY.hex().encode()) == KEY
    assert parse_key(KEY.hex().upper().encode() + b"\n") == KEY
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    assert load_key(raw) == KEY


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (b"\x01" * 31, "32 raw bytes or 64 hex"),
        (b"\x01" * 33, "32 raw bytes or 64 hex"),
        (b"zz" * 32, "hexadecimal"),
        (bytes(32), "all-zero"),
        (b"00" * 32, "all-zero"),
    ],
)
def test_malformed_keys_are_refused(data, match) -> None:
    with pytest.raises(SigningKeyError, match=match):
        parse_key(data)


def test_missing_key_file_is_a_key_error(tmp_path) -> None:
    with pytest.raises(SigningKeyError, match="cannot read"):
        load_key(tmp_path / "absent.key")


def test_saved_key_is_hex_owner_only_and_loads_back(tmp_path) -> None:
    path = tmp_path / "vehicle.key"
    path.write_bytes(OTHER_KEY)
    save_key(path, KEY)
    assert path.read_text() == KEY.hex() + "\n"
    assert path.stat().st_mode & 0o777 == 0o600
    assert load_key(path) == KEY
    assert [p.name for p in tmp_path.iterdir()] == ["vehicle.key"]  # no temporary left


def test_passphrase_digest_is_a_valid_key() -> None:
    # MAVProxy's `signing setup PASSPHRASE` key: SHA-256 of the passphrase.
    digest = hashlib.sha256(b"correct horse").hexdigest()
    assert parse_key(digest.encode() + b"\n") == bytes.fromhex(digest)


def test_timestamp_counts_10_us_since_2015() -> None:
    assert timestamp_from_unix(SIGNING_EPOCH_UNIX_S) == 0
    assert timestamp_from_unix(SIGNING_EPOCH_UNIX_S + 1.5) == 150_000
    assert timestamp_from_unix(0.0) == 0  # a clock before 2015 does not go negative


# --------------------------------------------------------------------- checks


def test_good_signature_is_accepted_and_advances_our_timestamp() -> None:
    c = SignatureChecker(KEY)
    assert c.check(frame(), now_ticks=NOW) is Verdict.GOOD
    assert c.timestamp == NOW


def test_unsigned_and_mavlink1_frames_are_unsigned() -> None:
    c = SignatureChecker(KEY)
    assert c.check(frame(key=None), now_ticks=NOW) is Verdict.UNSIGNED
    v1 = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(
        mavlink.MAVLink(None, 255, 190), force_mavlink1=True
    )
    assert v1[0] == mavlink.PROTOCOL_MARKER_V1 and not is_signed(v1)
    assert c.check(v1, now_ticks=NOW) is Verdict.UNSIGNED


def test_wrong_key_and_tampered_frames_are_bad_signatures() -> None:
    c = SignatureChecker(KEY)
    assert c.check(frame(key=OTHER_KEY), now_ticks=NOW) is Verdict.BAD_SIGNATURE
    good = bytearray(frame())
    for at in (12, len(good) - 1, len(good) - 8):  # payload, signature, timestamp
        bad = bytearray(good)
        bad[at] ^= 0x01
        assert c.check(bad, now_ticks=NOW) is Verdict.BAD_SIGNATURE, at


def test_the_same_frame_twice_is_a_replay() -> None:
    c = SignatureChecker(KEY)
    f = frame()
    assert c.check(f, now_ticks=NOW) is Verdict.GOOD
    assert c.check(f, now_ticks=NOW) is Verdict.REPLAY
    assert c.check(frame(ts=NOW - 1), now_ticks=NOW) is Verdict.REPLAY  # older, same stream
    assert c.check(frame(ts=NOW + 1), now_ticks=NOW) is Verdict.GOOD


def test_streams_are_link_id_system_and_component() -> None:
    c = SignatureChecker(KEY)
    assert c.check(frame(ts=NOW), now_ticks=NOW) is Verdict.GOOD
    # Same timestamp, other stream: each is its own sequence.
    assert c.check(frame(ts=NOW, link_id=1), now_ticks=NOW) is Verdict.GOOD
    assert c.check(frame(ts=NOW, src=(254, 190)), now_ticks=NOW) is Verdict.GOOD
    assert c.check(frame(ts=NOW, src=(255, 191)), now_ticks=NOW) is Verdict.GOOD


def test_a_new_stream_more_than_a_minute_old_is_a_replay() -> None:
    c = SignatureChecker(KEY)
    old = NOW - NEW_STREAM_WINDOW_TICKS - 1
    assert c.check(frame(ts=old), now_ticks=NOW) is Verdict.REPLAY
    assert c.check(frame(ts=NOW - NEW_STREAM_WINDOW_TICKS), now_ticks=NOW) is Verdict.GOOD


def test_a_forged_frame_does_not_poison_its_stream() -> None:
    # pymavlink stores the timestamp before checking the signature; we must not.
    c = SignatureChecker(KEY)
    forged = frame(key=OTHER_KEY, ts=NOW + 10**9)
    assert c.check(forged, now_ticks=NOW) is Verdict.BAD_SIGNATURE
    assert c.timestamp == 0
    assert c.check(frame(ts=NOW), now_ticks=NOW) is Verdict.GOOD


def test_rekey_accepts_the_new_key_only_and_keeps_streams() -> None:
    c = SignatureChecker(KEY)
    assert c.check(frame(ts=NOW), now_ticks=NOW) is Verdict.GOOD
    c.rekey(OTHER_KEY, initial_timestamp=NOW + 5)
    assert c.timestamp == NOW + 5
    assert c.check(frame(ts=NOW + 10), now_ticks=NOW) is Verdict.BAD_SIGNATURE
    assert c.check(frame(key=OTHER_KEY, ts=NOW), now_ticks=NOW) is Verdict.REPLAY
    assert c.check(frame(key=OTHER_KEY, ts=NOW + 10), now_ticks=NOW) is Verdict.GOOD


# -------------------------------------------------------------------- signing


def pymavlink_reader(key: bytes) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None)
    mav.signing.secret_key = key
    return mav


def test_encoder_frames_verify_with_pymavlink_and_follow_the_wall_clock() -> None:
    enc = LinkEncoder(system_id=1, component_id=1, key=KEY, link_id=3)
    hb = mavlink.MAVLink_heartbeat_message(13, 12, 0, 0, 3, 3)
    f1 = enc.pack(hb, now_ticks=NOW)
    f2 = enc.pack(hb, now_ticks=NOW - 500)  # a wall clock stepping back: still increasing
    f3 = enc.pack(hb, now_ticks=NOW + 10**6)
    reader = pymavlink_reader(KEY)
    stamps = []
    for f in (f1, f2, f3):
        msg = reader.decode(bytearray(f))
        assert msg._signed and msg._link_id == 3
        stamps.append(int.from_bytes(f[-12:-6], "little"))
    assert stamps == [NOW, NOW + 1, NOW + 10**6]
    assert [f[4] for f in (f1, f2, f3)] == [0, 1, 2]  # sequence numbers


def test_encoder_without_key_sends_unsigned_and_can_start_signing() -> None:
    enc = LinkEncoder(system_id=1, component_id=1)
    hb = mavlink.MAVLink_heartbeat_message(13, 12, 0, 0, 3, 3)
    assert not enc.signs and not is_signed(enc.pack(hb))
    enc.set_key(KEY)
    signed = enc.pack(hb, now_ticks=NOW)
    assert enc.signs and SignatureChecker(KEY).check(signed, now_ticks=NOW) is Verdict.GOOD


def test_wrong_key_reader_rejects_our_frames() -> None:
    enc = LinkEncoder(system_id=1, component_id=1, key=KEY)
    f = enc.pack(mavlink.MAVLink_heartbeat_message(13, 12, 0, 0, 3, 3), now_ticks=NOW)
    with pytest.raises(mavlink.MAVError, match="Invalid signature"):
        pymavlink_reader(OTHER_KEY).decode(bytearray(f))


# ------------------------------------------------------------- the policy

OFF, OPT, REQ = SigningMode.OFF, SigningMode.OPTIONAL, SigningMode.REQUIRED


@pytest.mark.parametrize(
    ("mode", "kind", "accepted", "verdict"),
    [
        # Every mode against every kind of frame (the space is small: all of it).
        (OFF, "unsigned", True, None),
        (OFF, "good", True, None),
        (OFF, "wrong key", True, None),  # off checks nothing
        (OPT, "unsigned", True, Verdict.UNSIGNED),
        (OPT, "good", True, Verdict.GOOD),
        (OPT, "wrong key", False, Verdict.BAD_SIGNATURE),
        (OPT, "replay", False, Verdict.REPLAY),
        (REQ, "unsigned", False, Verdict.UNSIGNED),
        (REQ, "good", True, Verdict.GOOD),
        (REQ, "wrong key", False, Verdict.BAD_SIGNATURE),
        (REQ, "replay", False, Verdict.REPLAY),
    ],
)
def test_gate_admits_by_mode_and_counts_drops(mode, kind, accepted, verdict) -> None:
    gate = SigningGate(KEY, [mode])
    f = {"unsigned": frame(key=None), "wrong key": frame(key=OTHER_KEY)}.get(kind, frame())
    if kind == "replay":
        assert gate.admit(f, 0, now_ticks=NOW).accepted
    admission = gate.admit(f, 0, now_ticks=NOW)
    assert (admission.accepted, admission.verdict) == (accepted, verdict)
    dropped = gate.take_dropped(0)
    assert dropped == ({} if accepted else {verdict: 1})
    assert gate.take_dropped(0) == {}  # taken once
    assert gate.signs(0) is (mode is not OFF)


def test_gate_needs_a_key_for_signing_links() -> None:
    with pytest.raises(SigningKeyError, match="no key"):
        SigningGate(None, [OFF, REQ])
    gate = SigningGate(None, [OFF])
    assert gate.admit(frame(key=None), 0, now_ticks=NOW).accepted and not gate.signs(0)


@pytest.mark.parametrize(
    ("verdict", "armed", "new_key", "why"),
    [
        (Verdict.GOOD, False, OTHER_KEY, ""),
        (Verdict.GOOD, True, OTHER_KEY, "armed"),
        (Verdict.UNSIGNED, False, OTHER_KEY, "not signed with the current key (unsigned)"),
        (Verdict.GOOD, False, bytes(32), "an all-zero key turns signing off"),
    ],
)
def test_setup_signing_policy(verdict, armed, new_key, why) -> None:
    gate = SigningGate(KEY, [OPT])
    refusal = gate.setup_refusal(b"", verdict, new_key=new_key, armed=armed, now_ticks=NOW)
    assert refusal.startswith(why) and bool(refusal) is bool(why)


def test_setup_signing_on_an_off_link_is_checked_on_arrival() -> None:
    gate = SigningGate(KEY, [OFF])
    args = dict(new_key=OTHER_KEY, armed=False, now_ticks=NOW)
    assert gate.setup_refusal(frame(), None, **args) == ""
    assert "replayed" in gate.setup_refusal(frame(), None, **args)  # the same bytes again
    assert "bad signature" in gate.setup_refusal(frame(key=OTHER_KEY, ts=NOW + 9), None, **args)
    assert "no key" in SigningGate(None, [OFF]).setup_refusal(frame(), None, **args)


# --------------------------------------------------------- proxy frame split


def test_split_frames_finds_every_frame_of_a_batched_datagram() -> None:
    enc = LinkEncoder(system_id=1, component_id=1, key=KEY)
    plain = LinkEncoder(system_id=1, component_id=1)
    v1 = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(
        mavlink.MAVLink(None, 255, 190), force_mavlink1=True
    )
    frames = [
        enc.pack(mavlink.MAVLink_heartbeat_message(13, 12, 0, 0, 3, 3), now_ticks=NOW),
        plain.pack(mavlink.MAVLink_param_value_message(b"MB_KPP_X", 12.0, 9, 100, 3)),
        v1,
    ]
    assert split_frames(b"".join(frames)) == frames
    assert split_frames(b"".join(frames) + b"\x00garbage") == [*frames, b"\x00garbage"]
    assert split_frames(b"") == []


def test_ticks_are_integers_for_fractional_times() -> None:
    assert isinstance(timestamp_from_unix(SIGNING_EPOCH_UNIX_S + math.pi), int)


# ------------------------------------------------ the --signing options


def test_link_modes_one_for_all_or_one_per_link() -> None:
    from bridge.signing import link_modes

    assert link_modes("required", 3) == ("required",) * 3
    assert link_modes("off, required", 2) == ("off", "required")
    with pytest.raises(ValueError, match="'sometimes'"):
        link_modes("off,sometimes", 2)
    with pytest.raises(ValueError, match="2 modes for 3 links"):
        link_modes("off,required", 3)


def test_controller_signing_options_are_checked_and_reach_the_endpoint(tmp_path) -> None:
    from controller.node_config import ControllerConfigError, ControllerNodeConfig
    from deploy.cli import main

    key = tmp_path / "vehicle.key"
    key.write_text(bytes(range(1, 33)).hex())
    cfg = ControllerNodeConfig(signing_key_file=str(key), signing=("off", "required"))
    assert [m.value for m in cfg.endpoint_config().signing_modes()] == ["off", "required"]
    with pytest.raises(ControllerConfigError, match="no signing_key_file"):
        ControllerNodeConfig(signing=("required", "required"))
    bad = tmp_path / "bad.key"
    bad.write_text("short")
    with pytest.raises(ControllerConfigError, match="32 raw bytes"):
        ControllerNodeConfig(signing_key_file=str(bad), signing=("off", "required"))
    # the command line refuses a bad mode with exit 2 before connecting to anything
    assert main(["controller", "--signing-key", str(key), "--signing", "maybe"]) == 2


def test_sitl_passes_signing_to_the_controller_and_proxies_a_required_api_link(tmp_path) -> None:
    from deploy.sitl_config import SitlConfig, SitlConfigError

    key = tmp_path / "vehicle.key"
    key.write_text(bytes(range(1, 33)).hex())
    cfg = SitlConfig(signing_key_file=str(key), signing=("off", "required"))
    cmd = cfg.controller_command()
    assert cmd[cmd.index("--signing-key") + 1] == str(key)
    assert cmd[cmd.index("--signing") + 1] == "off,required"
    assert cfg.proxied and cfg.mission_command(client_port=23456)[-1] == "udpin://127.0.0.1:23456"
    optional = SitlConfig(signing_key_file=str(key), signing=("off", "optional"))
    assert not optional.proxied and optional.mission_command()[-1].endswith(":14540")
    assert "--failure-injection" in SitlConfig(failure_injection=True).controller_command()
    assert "--failure-injection" not in SitlConfig().controller_command()
    with pytest.raises(SitlConfigError, match="key file"):
        SitlConfig(signing=("off", "required"))
