"""System test: MAVSDK through a lossy link (5 % of frames dropped each way).

The endpoint (its own thread, one API link, PX4's mission timing: re-request after
0.25 s) talks to MAVSDK (in-process C++ core, ``udpin://``) through
`bridge.link_proxy.LinkProxy`, which drops each MAVLink frame with a seeded
probability per direction, in the spirit of MAVSDK's lossy mission-transfer test.
The same MAVSDK connection runs the same work twice, first with no loss, then
with 5 % each way: upload the paper's helix and a 100-waypoint pose mission,
download both and compare them item by item, set and read back parameters.
Everything must succeed through the protocols' retries, within bounded time.

Why the outcome is deterministic. Which frames an i.i.d. 5 % loss hits depends on
how telemetry interleaves with each exchange, i.e. on thread timing, so under load
every run drops different frames, and a long enough run of bad luck on one
exchange (or one lost final MISSION_ACK) fails it: it did once in a loaded
``make test`` (upload TIMEOUT). So the proxy's loss is bounded
(``max_drops_per_content=1``): each distinct frame content is dropped at most
once per direction, whatever the timing, and MISSION_ACK is never dropped. Then
every exchange of the work below loses at most its request once and its answer
once, so it completes by its third try, within every retry budget involved:

* upload, per item: MAVSDK sends an item at most 5 times (first + 4 answers to
  re-requests, ``MavlinkMissionTransferClient::UploadWorkItem``); the vehicle
  re-requests after 0.25 s, 20 times. Worst case 3 sends, leaving 2 for
  re-requests a loaded machine makes spurious (an answer later than 0.25 s; a late
  duplicate is ignored, `bridge.mission_protocol`, so one costs one send only);
* upload start: MAVSDK resends MISSION_COUNT after its timeout, 5 times; each one
  restarts the vehicle's request for item 0;
* download, per item: MAVSDK re-requests after its timeout, 5 times;
* parameters: MAVSDK resends PARAM_SET / PARAM_REQUEST_READ after its timeout,
  3 times.

MISSION_ACK is spared because no retry covers the final one of an upload: MAVSDK
4.1.0 never resends the last item on its own (its timeout only counts), so a lost
ACK is a TIMEOUT for MAVSDK although the vehicle stored the mission; that is the
client's limit, not the link's.

What the upload waits on under load, besides the link: the vehicle decodes and
validates the whole mission before its final MISSION_ACK (`bridge.
mission_protocol`), and MAVSDK waits for that ACK 5 x its timeout (0.5 s by
default: 2.5 s) after its last item. Measured here at load 14 on 2 cores: 0.1 s of
CPU became 0.84-2.3 s of wall time (the helix), one upload took 2.45 s of its
2.5 s. So this client runs with MAVSDK's timeout at 1 s (`tests.support.vehicle_rig.
mavsdk_ground_station`): a 5 s window for the ACK, twice the worst wall time
measured, and 1 s per retry of the transfers above (within ``LOSSY_BOUND_S``); and
the vehicle answers a repeated upload of the same items from its memory
(`bridge.mission_protocol.remembered`), so the lossy phase waits on no validation.
Then, still lossy, the helix flies (the fake controller runs its clock 20 times
faster): the API link's 1 s link-loss failsafe must not fire, because the PING
answers keep the link alive through the loss. Measured times are printed and
recorded as test properties.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import numpy as np
import pytest
from mavsdk import LogLevel, log_subscribe, log_unsubscribe
from mavsdk.plugins.action import Action
from mavsdk.plugins.mission_raw import MissionRaw
from mavsdk.plugins.param import Param
from pymavlink.dialects.v20 import common as mavlink

from bridge.link_proxy import LinkProxy
from bridge.vehicle_config import VehicleEndpointConfig
from bridge.vehicle_state import HoldEvent, LandEvent
from controller.autopilot.endpoint import make_vehicle_endpoint
from controller.gains_file import load_gains
from mission.client import from_mavsdk, to_mavsdk
from mission.encoding import encode
from mission.trajectory import HelixTrajectory, PoseWaypointTrajectory
from tests.support.ports import free_udp_ports
from tests.support.vehicle_rig import (
    TIMEOUT_S,
    FakeController,
    mavsdk_ground_station,
    wait_until,
)

DROP = 0.05
SEED = 7
#: Bound on one transfer under loss [s]. Each frame dropped costs a download one
#: client timeout (1 s): ~10 of the ~200 frames of the 100-item download, 10.2 s
#: measured at load 14; more than 30 drops is a 6-sigma event (binomial, n 202,
#: p 0.05). 30 s of retries plus 15 s for a loaded machine.
LOSSY_BOUND_S = 45.0


@pytest.fixture(scope="module")
def lossy(robot, desc) -> Iterator[tuple]:
    vehicle_port, client_port = free_udp_ports(2, start=14860)
    config = VehicleEndpointConfig(links=(f"udpout:127.0.0.1:{vehicle_port}",), link_roles=("api",))
    endpoint = make_vehicle_endpoint(config, controller_config=load_gains())
    p_e, R_e = robot.end_effector_pose(desc.initial_xi())
    fake = FakeController(endpoint=endpoint, p_WE_W_m=p_e, R_WE=R_e)
    proxy = LinkProxy(
        vehicle_port=vehicle_port,
        client_port=client_port,
        seed=SEED,
        max_drops_per_content=1,  # the bound of the module notes
        spare_ids=frozenset({mavlink.MAVLINK_MSG_ID_MISSION_ACK}),
    )
    log: list[str] = []

    def keep(level, message, _file, _line) -> bool:
        if level >= LogLevel.WARN:
            log.append(message)
        return True

    log_subscribe(keep)
    core = None
    try:
        proxy.start()
        endpoint.start()
        fake.start()
        core = mavsdk_ground_station(f"udpin://127.0.0.1:{client_port}")
        system = core.first_autopilot(TIMEOUT_S)
        assert system is not None, "MAVSDK found no autopilot through the proxy"
        yield endpoint, proxy, system, p_e, R_e, log, fake
    finally:
        if core is not None:
            core.destroy()
        log_unsubscribe()
        fake.stop()
        endpoint.stop()
        proxy.stop()
        assert endpoint.counters["errors"] == 0, endpoint.last_error


def missions(p_e: np.ndarray, R_e: np.ndarray) -> dict[str, tuple]:
    ypr = np.array([math.pi, -0.0292, -math.pi])
    waypoints = [
        (0.5 * k, p_e + 0.1 * np.array([math.cos(k / 10), math.sin(k / 10), k / 100]), ypr)
        for k in range(100)
    ]
    return {
        "helix": encode(HelixTrajectory(p0_W_m=p_e, R0_WE=R_e)),
        "waypoints_100": encode(PoseWaypointTrajectory(waypoints)),
    }


def timed(fn):
    t0 = time.monotonic()
    out = fn()
    return out, time.monotonic() - t0


def run_work(system, p_e, R_e) -> dict[str, float]:
    """Upload + download both missions and set parameters; times [s] by step."""
    mission, param = MissionRaw(system), Param(system)
    times: dict[str, float] = {}
    for name, items in missions(p_e, R_e).items():
        _, times[f"{name}_upload_s"] = timed(
            lambda items=items: mission.upload_mission(to_mavsdk(items))
        )
        back, times[f"{name}_download_s"] = timed(mission.download_mission)
        back = from_mavsdk(back)
        assert len(back) == len(items), name
        assert all(a.same_as(b) for a, b in zip(back, items, strict=True)), name
    t0 = time.monotonic()
    for value in (13.0, 11.5, 12.0):
        param.set_param_float("MB_KPP_X", value)
        assert param.get_param_float("MB_KPP_X") == value
    times["params_3_set_get_s"] = time.monotonic() - t0
    return times


def test_mission_transfer_and_params_survive_5_percent_loss_each_way(
    lossy, record_property
) -> None:
    endpoint, proxy, system, p_e, R_e, mavsdk_log, _ = lossy
    clean = run_work(system, p_e, R_e)
    assert proxy.to_client.dropped == proxy.to_vehicle.dropped == 0
    frames = (proxy.to_client.frames, proxy.to_vehicle.frames)
    proxy.drop[True] = proxy.drop[False] = DROP  # both directions, from now on
    lost = run_work(system, p_e, R_e)
    sent = (proxy.to_client.frames - frames[0], proxy.to_vehicle.frames - frames[1])
    dropped = (proxy.to_client.dropped, proxy.to_vehicle.dropped)
    for name in clean:
        record_property(f"clean_{name}", round(clean[name], 3))
        record_property(f"lossy_{name}", round(lost[name], 3))
        print(f"{name:28s} no loss {clean[name]:6.2f} s   5 % loss {lost[name]:6.2f} s")
    print(
        f"frames under loss: to MAVSDK {sent[0]} ({dropped[0]} dropped, "
        f"{proxy.to_client.spared} spared), to vehicle {sent[1]} ({dropped[1]} dropped, "
        f"{proxy.to_vehicle.spared} spared)"
    )
    record_property("lossy_frames_to_client", sent[0])
    record_property("lossy_dropped_to_client", dropped[0])
    record_property("lossy_frames_to_vehicle", sent[1])
    record_property("lossy_dropped_to_vehicle", dropped[1])
    # The loss really happened in both directions, drawn at its rate (the bound
    # spares the repeats of a content dropped once, e.g. identical heartbeats).
    spared = (proxy.to_client.spared, proxy.to_vehicle.spared)
    for n, d, s in zip(sent, dropped, spared, strict=True):
        assert d > 0 and abs((d + s) / n - DROP) < 0.03, (n, d, s)
    assert all(t < LOSSY_BOUND_S for t in lost.values()), lost
    # The API link (1 s loss time) stayed alive: PING answers got through the loss.
    assert endpoint.commander.link_losses == 0
    print(f"MAVSDK warnings under loss: {len(mavsdk_log)}", *mavsdk_log[:10], sep="\n  ")


def test_helix_flies_under_loss_without_a_link_loss_failsafe(lossy, record_property) -> None:
    endpoint, proxy, system, p_e, R_e, _, fake = lossy
    proxy.drop[True] = proxy.drop[False] = DROP
    items = missions(p_e, R_e)["helix"]
    MissionRaw(system).upload_mission(to_mavsdk(items))
    action = Action(system)
    action.arm()
    t0 = time.monotonic()
    MissionRaw(system).start_mission()
    assert wait_until(lambda: endpoint.commander.reached == len(items), timeout_s=20.0)
    flight_s = time.monotonic() - t0
    record_property("lossy_helix_flight_s", round(flight_s, 2))
    print(f"helix flown under 5 % loss in {flight_s:.1f} s (mission clock x20)")
    assert endpoint.commander.link_losses == 0
    assert not [e for e in fake.events if isinstance(e, HoldEvent | LandEvent) and e.reason]
    action.kill()  # forced disarm: the fake vehicle hovers
