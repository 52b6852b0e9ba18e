"""What authentication, access control and TLS cost an arm-link round trip (a printed figure).

The four set-ups of the shipped configurations (deploy/zenoh/), open at once in this
process: loopback peers without and with user/password + ACL, a router over plain TCP
and with mutual TLS + ACL (`tests.support.zenoh_arm`).
"""

from __future__ import annotations

import shutil
import threading
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import pytest

from bridge.arm_messages import (
    JointState,
    TorqueCmd,
    next_seq,
)
from bridge.zenoh_link import (
    default_endpoint,
    free_local_port,
)
from tests.support.zenoh_arm import (
    INSTANCE,
    Q_RAD,
    Arm,
    closing_session,
    open_arm,
    peer_ends,
    router,
    router_client,
)

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl CLI")


# ---------------------------------------------------------------- the cost


class Pinger:
    """Round trips joint_state -> torque_cmd over one arm; the controller answers on a thread.

    As in a run: the plant sends a frame, the controller answers it. Sequence
    numbers and frame times carry on from the arm's exchanges and from call to
    call, so the inboxes and the plant's answer gate take every message.
    """

    def __init__(self, arm: Arm) -> None:
        self.arm = arm
        self._seq, self._t_us = arm.js_seq, 10_000_000  # past the frames exchanged before
        arm.plant.subscriber.inbox.drain()
        arm.controller.subscriber.inbox.drain()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._answer, args=(arm.tau_seq,), daemon=True)
        self._thread.start()

    def _answer(self, seq: int) -> None:
        tau = np.zeros(6)
        while not self._stop.is_set():
            js = self.arm.controller.recv(timeout_s=0.05)
            if js is not None:
                self.arm.controller.send(TorqueCmd(seq=seq, t_us=js.t_us, tau_arm_nm=tau))
                seq = next_seq(seq)

    def rtt_us(self, exchanges: int) -> np.ndarray:
        """``exchanges`` round trips [us]; NaN for one unanswered within 1 s."""
        out = np.full(exchanges, np.nan)
        for k in range(exchanges):
            self._t_us += 1000
            t0 = time.perf_counter_ns()
            self.arm.plant.send(JointState(seq=self._seq, t_us=self._t_us, q_rad=Q_RAD))
            self._seq = next_seq(self._seq)
            while (reply := self.arm.plant.recv(timeout_s=1.0)) is not None:
                if reply.t_us == self._t_us:  # the gate lets no other frame's answer in
                    break
            if reply is not None:
                out[k] = (time.perf_counter_ns() - t0) * 1e-3
        return out

    def close(self) -> None:
        """Stop the echo thread."""
        self._stop.set()
        self._thread.join(timeout=2.0)


def _cost_setup(stack: ExitStack, zdir: Path, name: str) -> dict[str, dict]:
    """Open what set-up ``name`` needs besides the two ends; return their keywords."""
    port = free_local_port()
    tcp = default_endpoint(INSTANCE, base_port=port)
    if name == "peer tcp":
        return {"plant": {"listen": [tcp]}, "controller": {"connect": [tcp]}}
    if name == "peer tcp + usrpwd + ACL":
        return peer_ends(zdir, tcp)
    if name == "router mTLS + ACL":
        router(stack, zdir, port)
        return {role: router_client(zdir, port, role) for role in ("plant", "controller")}
    # "router tcp": the same router and clients with TLS and ACL switched off,
    # to separate the cost of the extra hop from that of TLS and ACL.
    plain = {"transport/link/protocols": ["tcp"], "access_control/enabled": False}
    closing_session(
        stack, config_file=zdir / "router.json5", overrides={**plain, "listen/endpoints": [tcp]}
    )
    client = {"overrides": {**plain, "connect/endpoints": [tcp]}}
    return {role: {**router_client(zdir, port, role), **client} for role in ("plant", "controller")}


COST_SETUPS = ("peer tcp", "peer tcp + usrpwd + ACL", "router tcp", "router mTLS + ACL")


def test_round_trip_cost_of_authentication_acl_and_tls(zdir: Path) -> None:
    """Round trips of the four set-ups, measured in interleaved batches.

    All four links are open at once and take turns, 60 exchanges each, so
    that the load of a shared machine falls on all of them alike; the
    per-round difference to "peer tcp" is the figure to read. One process,
    plant echoing on a thread. Printed (run with ``-s``), not asserted beyond
    "every exchange answered": the figures depend on the machine.
    """
    rounds, batch = 6, 60
    with ExitStack() as stack:
        pingers = {}
        for name in COST_SETUPS:
            arm = open_arm(stack, **_cost_setup(stack, zdir, name))
            arm.exchange(1000)
            pingers[name] = Pinger(arm)
            stack.callback(pingers[name].close)
        for pinger in pingers.values():
            pinger.rtt_us(20)  # warm-up
        rtt = {name: np.empty((rounds, batch)) for name in COST_SETUPS}
        for r in range(rounds):
            for name, pinger in pingers.items():
                rtt[name][r] = pinger.rtt_us(batch)
    base = np.median(rtt["peer tcp"], axis=1)
    print("\njoint_state -> torque_cmd round trip over loopback, one process [us]")
    for name, values in rtt.items():
        assert np.all(np.isfinite(values)), f"{name}: {np.isnan(values).sum()} exchanges lost"
        diff = np.median(np.median(values, axis=1) - base)
        print(
            f"  {name:<24} median {np.median(values):7.1f}  p99 {np.percentile(values, 99):7.1f}"
            f"  vs peer tcp {diff:+7.1f}"
        )
