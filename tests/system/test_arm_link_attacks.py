"""What a clumsy or hostile local Zenoh peer can do to a running plant (issue 12, section 3).

Real ``amsitl plant`` (and, for the start, ``amsitl controller``) processes on
127.0.0.1, the fake autopilot of `tests.support.plant_rig`, and an
intruder: a Zenoh session in this process that connects to the plant's
listener with no credentials (the default configuration has no access
control; `tests.system.test_zenoh_security` shows what the shipped
configurations add). Every process is stopped by PID in a finally.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from bridge.arm_messages import TorqueCmd, encode, joint_state_key, torque_cmd_key
from bridge.robot_description import RobotDescription
from bridge.zenoh_link import REJECT_REASONS, default_endpoint, open_session
from controller.model import RobotModel
from deploy.sitl import free_instance
from deploy.sitl_results import merge_records
from tests.support.plant_rig import FakeAutopilot
from tests.support.polling import poll
from tests.support.processes import REPO

FRAME_US = 5000
U64_MAX = (1 << 64) - 1
T_ATTACK_US = 100_000  # the intruder publishes once the peer answered this far
T_TORQUES_END_US = 300_000  # the legitimate controller's torques stop here


def _poll(predicate: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    return poll(predicate, timeout_s)


def _record(path: Path) -> tuple[np.ndarray, np.ndarray, dict]:
    rec = np.load(path)
    return rec["t_us"], rec["applied"], json.loads(str(rec["health"]))


@contextlib.contextmanager
def _intruder(endpoint: str, key: str) -> Iterator[zenoh.Publisher]:
    """A publisher of an unauthenticated session on ``key``, matched by the plant.

    Opened before the attack: a strict plant waits for its peer meanwhile,
    and the set-up must not cost it a lockstep timeout.
    """
    session = open_session(connect=[endpoint])
    try:
        pub = session.declare_publisher(key)
        assert _poll(lambda: bool(pub.matching_status.matching)), "no subscriber on the key"
        yield pub
    finally:
        session.close()


# ------------------------------------------------------ a stamp from the far future


def test_a_torque_stamped_u64_max_is_refused_and_the_watchdog_still_trips(
    start_plant, peers, hover, tmp_path: Path
) -> None:
    """Before the fix: the intruder's torque froze the arm and the watchdog never tripped."""
    # Given a strict plant (arm torques applied as they come) flown with the hover controls
    record = tmp_path / "truth.npz"
    plant = start_plant(
        "--lockstep", "strict", "--no-arm-lockstep", "--stale-action", "limp",
        "--duration", "0.5", "--record", str(record),
    )  # fmt: skip
    peer = FakeAutopilot(plant, hover, torques_until_us=T_TORQUES_END_US)
    peers.append(peer)
    peer.connect()
    with _intruder(plant.zenoh, torque_cmd_key(plant.instance)) as pub:
        peer.run(frames=T_ATTACK_US // FRAME_US)
        # When an intruder publishes one torque_cmd stamped 2^64 - 1 (the next sequence number)
        forged = hover.tau_nm + 0.5
        pub.put(encode(TorqueCmd(seq=peer._tau_seq, t_us=U64_MAX, tau_arm_nm=forged)))
        # and the legitimate torques go on to 0.3 s, then stop, while the frames go on
        with pytest.raises(ConnectionError):
            peer.run(frames=1000)
    assert plant.proc.wait(timeout=10.0) == 0
    t_us, applied, health = _record(record)
    tau = applied[:, 8:]
    # Then the plant applied the legitimate torques, never the forged ones
    flown = (t_us > T_ATTACK_US) & (t_us <= T_TORQUES_END_US)
    np.testing.assert_allclose(tau[flown], np.tile(hover.tau_nm, (flown.sum(), 1)))
    # and the watchdog tripped 20 ms after the last command: limp, zero torque
    limp = t_us > T_TORQUES_END_US + 20_000 + FRAME_US
    assert limp.sum() > 20 and np.all(tau[limp] == 0.0)
    assert health["stale_arm"] == 1
    # and the refusal is counted by reason
    assert health["arm_link"]["rejected"]["future"] == 1


def test_strict_arm_lockstep_still_waits_for_the_arm_after_a_forged_stamp(
    start_plant, peers, hover
) -> None:
    """Before the fix: the forged stamp answered every later frame, so no stall was seen."""
    plant = start_plant("--lockstep", "strict", "--timeout", "1.0", "--duration", "5")
    peer = FakeAutopilot(plant, hover, torques_until_us=T_TORQUES_END_US)
    peers.append(peer)
    peer.connect()
    with _intruder(plant.zenoh, torque_cmd_key(plant.instance)) as pub:
        peer.run(frames=T_ATTACK_US // FRAME_US)
        pub.put(encode(TorqueCmd(seq=peer._tau_seq, t_us=U64_MAX, tau_arm_nm=hover.tau_nm)))
        # When the legitimate torques stop at 0.3 s (the actuator answers go on)
        with pytest.raises((ConnectionError, AssertionError)):
            peer.run(frames=1000)
    # Then the plant stalls on the missing arm torques of the next frame and exits 3
    assert plant.proc.wait(timeout=10.0) == 3
    err = plant.stderr()
    assert f"strict lockstep timeout: frame t={(T_TORQUES_END_US + FRAME_US) * 1e-6:.3f} s" in err
    assert "missing torques" in err
    assert "arm_future=1" in err  # the health line names the reason


# -------------------------------------------------------- a stray peer joins first


def _wait_listening(port: int, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.1):
                return
        except OSError:
            assert time.monotonic() < deadline, f"nothing listens on {port}"
            time.sleep(0.002)


def test_a_stray_subscriber_joining_first_does_not_make_the_run_fail_at_t0(
    tmp_path: Path,
) -> None:
    """Before the fix: the plant took the stray's subscription for the controller's.

    The controller starts first (its Zenoh connect retries in the background on
    Zenoh's own schedule); the stray connects the moment the plant listens, so
    it is the first subscriber the plant sees. The plant published frame 0's
    joint state to it alone, the controller waited for it in vain and the
    plant's strict lockstep timed out at t = 0 (exit 3), in 2 of 3 runs on
    this machine (a race; `test_zenoh_link` pins the cause deterministically).
    The records' counters are merged as ``amsitl sitl`` merges them.
    """
    n = free_instance()
    py, cwd = sys.executable, REPO
    common = ["--instance", str(n), "--duration", "0.5"]
    procs: list[subprocess.Popen] = []
    stray = None
    try:
        ctrl = subprocess.Popen(
            [py, "-m", "deploy.cli", "controller", *common, "--autostart", "--no-vehicle",
             "--connect-timeout", "30", "--log", str(tmp_path / "controller.npz")],
            cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        )  # fmt: skip
        procs.append(ctrl)
        time.sleep(3.0)  # the controller's Zenoh session is open and retrying
        plant = subprocess.Popen(
            [py, "-m", "deploy.cli", "plant", *common, "--record", str(tmp_path / "plant.npz")],
            cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        )  # fmt: skip
        procs.append(plant)
        _wait_listening(7447 + n)
        stray = open_session(connect=[default_endpoint(n)])
        for key in (joint_state_key(n), torque_cmd_key(n)):
            stray.declare_subscriber(key, lambda _sample: None)
        plant_code, ctrl_code = plant.wait(timeout=60.0), ctrl.wait(timeout=30.0)
        plant_err = plant.stderr.read().decode(errors="replace")
        ctrl_err = ctrl.stderr.read().decode(errors="replace")
        assert (plant_code, ctrl_code) == (0, 0), plant_err + ctrl_err
        assert "missing_joint_state=0" in ctrl_err
        assert "frames=101" in plant_err.splitlines()[-1]
        # and results.json's health has both ends' link counters, every reason, none refused
        _, health = merge_records(
            tmp_path / "plant.npz", tmp_path / "controller.npz", RobotModel(RobotDescription.load())
        )
        # (101 frames, 100 answered; the last one's joint state may come after the end)
        for end, taken in (("plant", {100}), ("controller", {100, 101})):
            link = health[end]["arm_link"]
            assert set(link["rejected"]) == set(REJECT_REASONS), end
            assert (link["peers"], link["rejected_total"]) == (1, 0), end
            assert link["accepted"] in taken, end
    finally:
        for p in procs:
            if p.poll() is None:
                os.kill(p.pid, signal.SIGKILL)
                p.wait(5.0)
        if stray is not None:
            stray.close()
