"""What the controller does under each injected failure: real processes, real clients.

MAV_CMD_INJECT_FAILURE (420) goes from a client to the vehicle endpoint of
``amsitl controller``, which forwards it to ``amsitl plant`` on the HIL TCP link
before the frame's answer and relays the plant's COMMAND_ACK
(`controller.autopilot.failures`). Each scenario runs a fresh plant (strict lockstep,
paced at real time by ``--speed-factor 1`` so that a wall-clock delay is a
simulated one, seed 0, truth record) and a controller (adaptive law,
``--autostart``: the paper's helix from t = 0, per-step log), injects at about
1 s of simulated time, and measures the end-effector error from the truth
(`deploy.sitl_results.merge_records`) against the same run before the failure:

============================  ===================================================
failure                       the behaviour asserted (figures printed at the end)
============================  ===================================================
rotor 0 OFF                   the controller, told by the plant's ACK, allocates
                              around it (CA_FAILURE_MODE 1): the PID and the
                              adaptive law fly on (< 3 cm)
rotor 0 STUCK (MAVSDK)        survived: error stays < 6 cm
pose feed OFF 0.25 s, then OK prediction only: every sample of the outage counted
                              invalid, error grows < 3 cm, kicked < 6 cm on the
                              return, recovers (0.5 s: see docs/assumptions.md)
arm torque stream OFF 1 s     the plant's watchdog holds the arm: error grows
                              (the helix moves on) < 10 cm, recovers after OK
============================  ===================================================

The forwarder's own cases (DENIED when disabled, FAILED after 1 s without an
ACK, retries, late ACKs) are tested without processes in
`tests/unit/test_failure_forwarder.py`. Every process
is killed by PID (process group) in a finally; every wait is bounded.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from bridge.robot_description import RobotDescription
from controller.model import RobotModel
from deploy.sitl import free_instance
from deploy.sitl_results import merge_records
from tests.support.failure_codes import MOTOR, OFF, OK, SERVO, STUCK, VIO
from tests.support.ports import free_udp_ports
from tests.support.processes import Lines, Procs

T_FAIL_S = 1.0  # wall (= simulated, paced) time after connection of the first injection
FIGURES: list[tuple[str, str]] = []  # (scenario, figures) printed at the end of the module


@pytest.fixture(scope="module", autouse=True)
def _print_figures() -> Iterator[None]:
    yield
    if FIGURES:
        print("\nfailure injection, measured (truth, end-effector position error):")
        for name, text in FIGURES:
            print(f"  {name}: {text}")


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel(RobotDescription.load())


@dataclass
class Run:
    """What one scenario produced."""

    plant_code: int | None
    controller_code: int | None
    plant_text: str
    controller_text: str
    acks: list[int]  # COMMAND_ACK results of 420, in order
    texts: list[str]  # STATUSTEXTs received
    inject_t_s: list[float]  # simulated times the controller forwarded each command
    t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    err_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    applied: np.ndarray = field(default_factory=lambda: np.zeros((0, 14)))  # plant, per frame
    plant_t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    counters: dict = field(default_factory=dict)

    def peak_cm(self, t0: float, t1: float) -> float:
        """Peak error over [t0, t1) [cm]."""
        window = (self.t_s >= t0) & (self.t_s < t1)
        return 100.0 * float(np.max(self.err_m[window])) if np.any(window) else math.nan


def _ack(gcs, timeout_s: float = 5.0) -> int:
    """The next COMMAND_ACK of command 420 on the ground station; fails on timeout."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.1)
        if m is not None and m.command == 420:
            return int(m.result)
    pytest.fail(f"no COMMAND_ACK of 420 within {timeout_s} s")


def run_scenario(
    procs: Procs,
    tmp_path: Path,
    robot: RobotModel,
    *,
    duration_s: float,
    schedule: list[tuple[float, int, int, int]],
    extra: Callable[[int], Callable[[int, int, int], int]] | None = None,
    law: str = "adaptive",
    plant_args: tuple[str, ...] = (),
) -> Run:
    """Fly the helix from t = 0 and inject ``schedule`` = [(t after connect [s], unit, type, inst)].

    With ``extra`` (api port -> inject function) the commands go through that client
    (MAVSDK) instead of the raw ground station; its return values are the results.
    ``plant_args``: more ``amsitl plant`` options.
    """
    n = free_instance()
    gcs_port, api_port = free_udp_ports(2, start=20000 + (n * 7) % 20000)
    plant = procs.start(
        "plant", "--instance", str(n), "--lockstep", "strict", "--duration", repr(duration_s),
        "--seed", "0", "--timeout", "10", "--speed-factor", "1", "--health-period", "0.5",
        "--record", str(tmp_path / "plant.npz"), *plant_args,
    )  # fmt: skip
    controller = procs.start(
        "controller", "--instance", str(n), "--autostart", "--duration", repr(duration_s),
        "--law", law,
        "--gcs-link", f"udpout:127.0.0.1:{gcs_port}", "--api-link", f"udpout:127.0.0.1:{api_port}",
        "--log", str(tmp_path / "controller.npz"), "--joint-timeout", "10",
        "--failure-injection",  # SYS_FAILURE_EN = 1: off by default, as in PX4
    )  # fmt: skip
    plant_lines, ctrl_lines = Lines(plant), Lines(controller)
    gcs = mavutil.mavlink_connection(
        f"udpin:127.0.0.1:{gcs_port}", source_system=255, source_component=190, dialect="common"
    )
    texts: list[str] = []
    acks: list[int] = []
    try:
        inject = extra(api_port) if extra is not None else None
        assert gcs.wait_heartbeat(timeout=20.0) is not None
        plant_lines.wait_for(r"autopilot connected", timeout_s=30.0)
        t0 = time.monotonic()
        for at_s, unit, kind, instance in schedule:
            time.sleep(max(0.0, t0 + at_s - time.monotonic()))
            if inject is not None:
                acks.append(inject(unit, kind, instance))
            else:
                gcs.mav.command_long_send(1, 1, 420, 0, unit, kind, instance, 0, 0, 0, 0)
                acks.append(_ack(gcs))
        deadline = time.monotonic() + duration_s + 15.0
        while (plant.poll() is None or controller.poll() is None) and time.monotonic() < deadline:
            m = gcs.recv_match(type="STATUSTEXT", blocking=True, timeout=0.1)
            if m is not None:
                texts.append(m.text)
        plant_code, ctrl_code = plant.wait(5.0), controller.wait(5.0)
        while (m := gcs.recv_match(type="STATUSTEXT", blocking=False)) is not None:
            texts.append(m.text)
    finally:
        gcs.close()
    ctrl_text = ctrl_lines.text()
    run = Run(
        plant_code=plant_code,
        controller_code=ctrl_code,
        plant_text=plant_lines.text(),
        controller_text=ctrl_text,
        acks=acks,
        texts=texts,
        inject_t_s=[float(t) for t in re.findall(r"forwarded at sim t=(\d+\.\d+) s", ctrl_text)],
    )
    log, health = merge_records(tmp_path / "plant.npz", tmp_path / "controller.npz", robot)
    a = log.arrays()
    run.t_s, run.err_m = a["t_s"], a["ee_pos_err_m"]
    with np.load(tmp_path / "plant.npz") as f:
        run.applied, run.plant_t_s = f["applied"], f["t_us"] * 1e-6
    run.counters = {**health["controller"], **{f"plant_{k}": v for k, v in health["plant"].items()}}
    return run


# ------------------------------------------------------------------ scenarios


@pytest.mark.parametrize("law", ["pid", "adaptive"])
def test_one_rotor_off_mid_helix_is_allocated_around(procs, tmp_path, robot, law):
    # Given a law flying the helix
    # When rotor 0 (the upper rotor of arm 0) is switched off at about 1 s
    run = run_scenario(
        procs, tmp_path, robot, duration_s=3.0, schedule=[(T_FAIL_S, MOTOR, OFF, 1)], law=law
    )
    # Then the plant accepted it through the controller, and said so to the client
    assert run.acks == [mavlink.MAV_RESULT_ACCEPTED], run.controller_text
    assert "unit 101 type 1 instance 1: ACCEPTED" in "".join(run.texts), run.texts  # 2 chunks
    (t_fail,) = run.inject_t_s
    # and rotor 0 produced no thrust from the frame the command preceded
    after = run.plant_t_s >= t_fail + 0.005
    assert np.all(run.applied[after, 0] == 0.0)
    # (before it rotor 0 thrusts, the hover's 6.4 N on average; the PID's saturated
    # allocation sets it to 0 in about one step of ten)
    assert np.mean(run.applied[(run.plant_t_s < t_fail) & (run.plant_t_s > 0.1), 0]) > 3.0
    # and the controller, told by the ACK, allocates around it (CA_FAILURE_MODE 1)
    assert "allocation: rotors out: motor 1" in run.controller_text
    assert any("allocation: rotors out: motor 1" in t for t in run.texts), run.texts
    # and flies on: the error stays near what it was (in-process 1.1 cm for the PID,
    # 0.6 cm for the adaptive law after a loss at 1 s)
    before = run.peak_cm(0.1, t_fail)
    peak = run.peak_cm(t_fail, 99)
    end = float(run.plant_t_s[-1])
    assert before < 1.0 and peak < 3.0, (before, peak)
    assert run.plant_code == 0 and run.controller_code == 0 and end >= 2.99
    FIGURES.append(
        (f"rotor 0 OFF, {law}", f"before {before:.2f} cm; after {peak:.1f} cm peak; injected "
         f"t={t_fail:.2f} s, plant exit {run.plant_code} at t={end:.2f} s")
    )  # fmt: skip


def test_one_rotor_stuck_through_mavsdk_is_survived(procs, tmp_path, robot):
    # Given MAVSDK's failure plugin on the API link
    from mavsdk import ComponentType, Configuration, Mavsdk, log_subscribe
    from mavsdk.plugins.failure import Failure, FailureError

    log_subscribe(lambda *_: True)
    cores = []

    def client(api_port: int):
        core = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        cores.append(core)
        core.add_any_connection(f"udpin://127.0.0.1:{api_port}")
        system = core.first_autopilot(20.0)
        assert system is not None, "MAVSDK found no autopilot"
        failure = Failure(system)

        def inject(unit: int, kind: int, instance: int) -> int:
            try:
                failure.inject(unit, kind, instance)
            except FailureError as exc:
                return -int(exc.result)
            return mavlink.MAV_RESULT_ACCEPTED

        return inject

    # When it sticks rotor 0 at about 1 s
    try:
        run = run_scenario(
            procs, tmp_path, robot, duration_s=3.0, schedule=[(T_FAIL_S, MOTOR, STUCK, 1)],
            extra=client,
        )  # fmt: skip
    finally:
        for core in cores:  # explicitly: the C++ core must not go down in the collector
            core.destroy()
    # Then MAVSDK got SUCCESS (the plant's ACCEPTED, relayed)
    assert run.acks == [mavlink.MAV_RESULT_ACCEPTED], run.controller_text
    (t_fail,) = run.inject_t_s
    # and rotor 0 held one thrust from then on, whatever was commanded
    after = run.plant_t_s >= t_fail + 0.005
    held = run.applied[after, 0]
    assert np.all(held == held[0]) and held[0] > 0.0
    # and the controller, told by the ACK, allocates around it at the thrust of the controls
    # it had sent last (those the plant's STUCK holds; to the float32 of the motor command)
    stuck = float(held[0])
    assert f"allocation: rotors out: motor 1 (stuck at {stuck:.2f} N)" in run.controller_text
    # and flies on as before: in-process 0.42 cm (adaptive) / 0.85 cm (PID) peak, the same
    # for any thrust from 0 to 12.3 N; unaware of it, 13 cm at 0 N and diverged above 8 N
    before, peak = run.peak_cm(0.1, t_fail), run.peak_cm(t_fail, 99.0)
    assert run.plant_code == 0 and run.controller_code == 0, run.plant_text
    assert before < 1.0 and peak < 2.0, (before, peak, stuck)
    FIGURES.append(
        ("rotor 0 STUCK", f"before {before:.2f} cm; after {peak:.2f} cm peak; stuck at "
         f"{held[0]:.2f} N from t={t_fail:.2f} s")
    )  # fmt: skip


def test_pose_feed_off_for_a_quarter_second_is_flown_on_prediction(procs, tmp_path, robot):
    # When the pose feed (unit 6) is off from about 1 s to 1.25 s (0.25 s: flown from each of
    # 5 placements in-process, tests/system/test_pose_outage.py; 0.5 s is lost from 2 of 5,
    # docs/assumptions.md "A pose-feed outage")
    run = run_scenario(
        procs, tmp_path, robot, duration_s=3.0,
        schedule=[(T_FAIL_S, VIO, OFF, 0), (T_FAIL_S + 0.25, VIO, OK, 0)],
    )  # fmt: skip
    assert run.acks == [mavlink.MAV_RESULT_ACCEPTED] * 2, run.controller_text
    t_off, t_ok = run.inject_t_s
    assert run.plant_code == 0 and run.controller_code == 0, run.controller_text
    # Then every control step of the outage saw an invalid pose (prediction only)
    steps = round((t_ok - t_off) / 0.005)
    assert abs(run.counters["invalid_pose"] - steps) <= 2, (run.counters, steps)
    # and the estimate was re-anchored once when the feed came back
    assert run.counters["reanchors"] == 1 and "estimate re-anchored" in run.controller_text
    # and the error grows over the outage, the return kicks it (1.2-2.9 cm in-process: the
    # law answering the drift it could not see) and it settles
    before = run.peak_cm(0.1, t_off)
    outage = run.peak_cm(t_off, t_ok)
    during = run.peak_cm(t_off, t_ok + 1.0)
    last = run.peak_cm(t_ok + 1.0, 99.0)
    # (the injection lands on a wall-clock frame, so the figures move between runs):
    # bounded, and the tail smaller than the kick
    assert outage < 3.0 and during < 6.0 and last < min(4.0, during), (
        before,
        outage,
        during,
        last,
    )
    FIGURES.append(
        ("pose feed OFF", f"{t_ok - t_off:.2f} s outage: before {before:.2f} cm, outage "
         f"{outage:.2f} cm, 1 s after OK {during:.2f} cm peak, later {last:.2f} cm; invalid samples "
         f"{run.counters['invalid_pose']}")
    )  # fmt: skip


def test_arm_torque_stream_off_is_held_by_the_watchdog(procs, tmp_path, robot):
    # When the arm torque stream (unit 102) is off from about 1 s to 2 s
    run = run_scenario(
        procs, tmp_path, robot, duration_s=3.5,
        schedule=[(T_FAIL_S, SERVO, OFF, 0), (T_FAIL_S + 1.0, SERVO, OK, 0)],
    )  # fmt: skip
    assert run.acks == [mavlink.MAV_RESULT_ACCEPTED] * 2, run.controller_text
    t_off, t_ok = run.inject_t_s
    assert run.plant_code == 0 and run.controller_code == 0, run.plant_text
    # Then the plant's watchdog went stale once and held the arm
    assert run.counters["plant_stale_arm"] >= 1
    assert "arm torque command stale" in run.plant_text
    # and the error grows while the arm is held (the helix moves on), < 10 cm, then recovers
    before = run.peak_cm(0.1, t_off)
    during = run.peak_cm(t_off, t_ok + 0.1)
    last = run.peak_cm(t_ok + 1.0, 99.0)
    assert during < 10.0 and last < 4.0, (before, during, last)
    FIGURES.append(
        ("arm stream OFF", f"{t_ok - t_off:.2f} s: before {before:.2f} cm, during "
         f"{during:.2f} cm peak, 1 s after OK {last:.2f} cm; stale episodes "
         f"{run.counters['plant_stale_arm']}")
    )  # fmt: skip


def test_arm_torque_stream_off_for_2_s_with_the_limp_action_does_not_diverge(
    procs, tmp_path, robot
):
    """Zero joint torques (limp) for 2 s: explicit eq. (74) diverged after ~1.2 s of this."""
    # When the arm torque stream goes off at about 1 s (simulated time lags the wall's
    # under load, never leads it) and stays off to the end, the watchdog going limp
    duration_s = 3.5
    run = run_scenario(
        procs, tmp_path, robot, duration_s=duration_s, plant_args=("--stale-action", "limp"),
        schedule=[(T_FAIL_S, SERVO, OFF, 0)],
    )  # fmt: skip
    assert run.acks == [mavlink.MAV_RESULT_ACCEPTED], run.controller_text
    (t_off,) = run.inject_t_s
    assert duration_s - t_off >= 2.0, t_off
    # Then the plant ran to the end (no exit 6) and its watchdog went limp
    assert run.plant_code == 0 and run.controller_code == 0, run.plant_text
    assert "physics diverged" not in run.plant_text
    assert re.search(
        r"arm torque command stale at t=\S+ s \(older than \d+ us\): limp", run.plant_text
    )
    # with zero joint torques applied from the stale age on and a finite state throughout
    limp = run.plant_t_s > t_off + 0.05
    assert limp.sum() >= 390 and np.all(run.applied[limp, 8:] == 0.0)
    assert np.all(np.isfinite(run.err_m)) and np.all(np.isfinite(run.applied))
    FIGURES.append(
        ("arm stream OFF, limp", f"{duration_s - t_off:.2f} s limp to the end: peak error "
         f"{run.peak_cm(t_off, 99.0):.1f} cm")
    )  # fmt: skip
