"""Benchmark: torque_cmd -> joint_state round trip over the Zenoh arm link on loopback.

The controller end sends a ``torque_cmd`` for frame k and waits for the
plant end's ``joint_state`` answering frame k (same ``time_usec``); the
script prints the median, p99 and max round-trip time in microseconds. By
default the plant end runs in a second process (spawned, so no Zenoh threads
are forked), as in SITL; ``--same-process`` runs it on a thread instead.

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


def echo_plant(*, endpoint: str, instance: int, idle_timeout_s: float = 2.0) -> None:
    """Plant end: answer every torque_cmd with a joint_state of the same frame time.

    Listens on ``endpoint``; returns once nothing arrived for ``idle_timeout_s`` [s].
    """
    with ArmLink.open(instance=instance, role=Role.PLANT, listen=[endpoint]) as link:
        link.wait_ready(_READY_TIMEOUT_S)
        seq = 0
        q_rad = np.linspace(-1.0, 1.0, 6)
        while (cmd := link.recv(timeout_s=idle_timeout_s)) is not None:
            link.send(JointState(seq=seq, t_us=cmd.t_us, q_rad=q_rad, dq_rad_s=np.zeros(6)))
            seq = next_seq(seq)


def ping(*, endpoint: str, instance: int, exchanges: int, warmup: int) -> np.ndarray:
    """Controller end: round-trip times [us] of ``exchanges`` exchanges after ``warmup``.

    Connects to ``endpoint``. Lost exchanges (no answer within 1 s) are NaN.
    """
    out = np.full(exchanges, np.nan)
    with ArmLink.open(instance=instance, role=Role.CONTROLLER, connect=[endpoint]) as link:
        if not link.wait_ready(_READY_TIMEOUT_S):
            raise RuntimeError(f"no plant subscribed on {endpoint} within {_READY_TIMEOUT_S} s")
        tau = np.zeros(6)
        clock = time.perf_counter_ns
        # The first torque_cmd may race the plant's own subscription: resend until answered.
        t_us, seq = 0, 0
        deadline = time.monotonic() + _READY_TIMEOUT_S
        while True:
            link.send(TorqueCmd(seq=seq, t_us=t_us, tau_arm_nm=tau))
            seq = next_seq(seq)
            if link.recv(timeout_s=0.05) is not None:
                break
            if time.monotonic() > deadline:
                raise RuntimeError("the plant end never answered")
        for k in range(warmup + exchanges):
            t_us += 1000  # a 1 kHz frame clock
            t0 = clock()
            link.send(TorqueCmd(seq=seq, t_us=t_us, tau_arm_nm=tau))
            seq = next_seq(seq)
            while (reply := link.recv(timeout_s=_REPLY_TIMEOUT_S)) is not None:
                if reply.t_us == t_us:  # skip a late answer to an earlier frame
                    break
            if reply is not None and k >= warmup:
                out[k - warmup] = (clock() - t0) * 1e-3
    return out


def run(*, exchanges: int = 1000, warmup: int = 100, same_process: bool = False) -> np.ndarray:
    """Run both ends on a free loopback port, print the figures, return the RTTs [us]."""
    instance = 0
    port = free_local_port()
    endpoint = default_endpoint(instance, base_port=port)
    if same_process:
        plant = threading.Thread(
            target=echo_plant, kwargs={"endpoint": endpoint, "instance": instance}, daemon=True
        )
    else:
        plant = multiprocessing.get_context("spawn").Process(
            target=echo_plant, kwargs={"endpoint": endpoint, "instance": instance}, daemon=True
        )
    plant.start()
    try:
        time.sleep(0.3)  # let the listener bind: the connecting side would retry anyway
        rtt_us = ping(endpoint=endpoint, instance=instance, exchanges=exchanges, warmup=warmup)
    finally:
        plant.join(timeout=5.0)
        if isinstance(plant, multiprocessing.process.BaseProcess) and plant.is_alive():
            plant.terminate()
    ok = rtt_us[np.isfinite(rtt_us)]
    print("plant config:     ", json.dumps(config_dict(listen=[endpoint])))
    print("controller config:", json.dumps(config_dict(connect=[endpoint])))
    where = "threads in one process" if same_process else "two processes"
    print(f"torque_cmd -> joint_state round trip over loopback, {where}")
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
    parser.add_argument("--same-process", action="store_true", help="plant end on a thread")
    args = parser.parse_args(argv)
    rtt_us = run(exchanges=args.exchanges, warmup=args.warmup, same_process=args.same_process)
    return 0 if np.all(np.isfinite(rtt_us)) else 1


if __name__ == "__main__":
    sys.exit(main())
