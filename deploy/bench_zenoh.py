"""Benchmark: joint_state -> torque_cmd round trip over the Zenoh arm link on loopback.

As in a run: the plant end sends a ``joint_state`` for frame k and waits for
the controller end's ``torque_cmd`` answering frame k (same ``time_usec``),
through the plant's answer gate and both inboxes; the script prints the
median, p99 and max round-trip time in microseconds. The two ends first run
the readiness handshake (`bridge.arm_handshake`), outside the figures. By
default the controller end runs in a second process (spawned, so no Zenoh
threads are forked), as in SITL; ``--same-process`` runs it on a thread.

    .venv/bin/python -m deploy.bench_zenoh [--exchanges 1000] [--same-process]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import threading
import time

import numpy as np

from bridge.arm_messages import JointState, TorqueCmd, next_seq
from bridge.zenoh_link import ArmLink, Role, config_dict, default_endpoint, free_local_port

_REPLY_TIMEOUT_S = 1.0  # an exchange that takes longer is counted as lost
_READY_TIMEOUT_S = 5.0


def answer_controller(*, endpoint: str, instance: int, idle_timeout_s: float = 2.0) -> None:
    """Controller end: answer every joint_state with a torque_cmd of the same frame time.

    Connects to ``endpoint``; returns once nothing arrived for ``idle_timeout_s`` [s].
    """
    with ArmLink.open(instance=instance, role=Role.CONTROLLER, connect=[endpoint]) as link:
        link.wait_ready(_READY_TIMEOUT_S)
        seq = 0
        tau = np.zeros(6)
        while (js := link.recv(timeout_s=idle_timeout_s)) is not None:
            link.send(TorqueCmd(seq=seq, t_us=js.t_us, tau_arm_nm=tau))
            seq = next_seq(seq)


def ping(*, endpoint: str, instance: int, exchanges: int, warmup: int) -> np.ndarray:
    """Plant end: round-trip times [us] of ``exchanges`` exchanges after ``warmup``.

    Listens on ``endpoint``. Lost exchanges (no answer within 1 s) are NaN.
    """
    out = np.full(exchanges, np.nan)
    with ArmLink.open(instance=instance, role=Role.PLANT, listen=[endpoint]) as link:
        if not link.wait_ready(_READY_TIMEOUT_S):
            raise RuntimeError(f"no controller answered the handshake within {_READY_TIMEOUT_S} s")
        q_rad = np.linspace(-1.0, 1.0, 6)
        dq_rad_s = np.zeros(6)
        clock = time.perf_counter_ns
        for k in range(warmup + exchanges):
            t_us = 1000 * k  # a 1 kHz frame clock
            t0 = clock()
            link.send(JointState(seq=k, t_us=t_us, q_rad=q_rad, dq_rad_s=dq_rad_s))
            reply = link.recv(timeout_s=_REPLY_TIMEOUT_S)  # the gate admits frame k's only
            if reply is not None and k >= warmup:
                out[k - warmup] = (clock() - t0) * 1e-3
    return out


def run(*, exchanges: int = 1000, warmup: int = 100, same_process: bool = False) -> np.ndarray:
    """Run both ends on a free loopback port, print the figures, return the RTTs [us]."""
    instance = 0
    port = free_local_port()
    endpoint = default_endpoint(instance, base_port=port)
    kwargs = {"endpoint": endpoint, "instance": instance}
    if same_process:
        ctrl = threading.Thread(target=answer_controller, kwargs=kwargs, daemon=True)
    else:
        ctrl = multiprocessing.get_context("spawn").Process(
            target=answer_controller, kwargs=kwargs, daemon=True
        )
    ctrl.start()  # it connects; its Zenoh session retries until the plant end listens
    try:
        rtt_us = ping(endpoint=endpoint, instance=instance, exchanges=exchanges, warmup=warmup)
    finally:
        ctrl.join(timeout=5.0)
        if isinstance(ctrl, multiprocessing.process.BaseProcess) and ctrl.is_alive():
            ctrl.terminate()
    ok = rtt_us[np.isfinite(rtt_us)]
    print("plant config:     ", json.dumps(config_dict(listen=[endpoint])))
    print("controller config:", json.dumps(config_dict(connect=[endpoint])))
    where = "threads in one process" if same_process else "two processes"
    print(f"joint_state -> torque_cmd round trip over loopback, {where}")
    print(f"exchanges {exchanges} (after {warmup} warm-up), lost {exchanges - ok.size}")
    if ok.size:
        print(
            f"rtt_us  min {ok.min():.1f}  median {np.median(ok):.1f}  "
            f"p99 {np.percentile(ok, 99):.1f}  max {ok.max():.1f}"
        )
    return rtt_us


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--exchanges", type=int, default=1000)
    parser.add_argument("--warmup", type=int, default=100)
    parser.add_argument("--same-process", action="store_true", help="controller end on a thread")
    args = parser.parse_args(argv)
    rtt_us = run(exchanges=args.exchanges, warmup=args.warmup, same_process=args.same_process)
    return 0 if np.all(np.isfinite(rtt_us)) else 1


if __name__ == "__main__":
    sys.exit(main())
