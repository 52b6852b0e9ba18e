"""The system tests' rigs. Every wait a rig makes is bounded; whatever it starts is stopped
(processes by PID / process group) in a finally, even when a test fails.

* ``procs``: the processes one test starts (`tests.support.processes.Procs`);
* ``start_plant``, ``peers``, ``hover``: ``amsitl plant`` processes, the fake autopilots
  that fly them, the hover controls (`tests.support.plant_rig`);
* ``rig``: a vehicle and its clients, MAVSDK (its C++ core in this process) and a raw
  pymavlink ground station, on one of two rigs named by the test's indirect parameter:
  ``"endpoint"``, the vehicle endpoint in a thread driven by a fake controller (no
  physics, the mission clock 20 times faster than wall time), or ``"processes"``,
  ``amsitl plant`` and ``amsitl controller`` at the controller's start gate. A module
  shares each rig: its tests run in file order, one rig after the other;
* ``zdir``, ``foreign``: the shipped Zenoh security files beside the secrets they name,
  and another trust domain's secrets (`tests.support.zenoh_arm`).
"""

from __future__ import annotations

import contextlib
import shutil
import subprocess
import sys
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest
from mavsdk import ComponentType, Configuration, LogLevel, Mavsdk, log_subscribe, log_unsubscribe
from mavsdk.plugins.action import Action
from mavsdk.plugins.mission_raw import MissionRaw
from mavsdk.plugins.param import Param
from mavsdk.plugins.telemetry import Telemetry
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from bridge.mission_items import MissionItem
from bridge.robot_description import RobotDescription
from bridge.vehicle import VehicleEndpoint
from bridge.vehicle_config import VehicleEndpointConfig
from bridge.vehicle_state import ParamEvent
from controller.autopilot.endpoint import make_vehicle_endpoint
from controller.gains_file import load_gains
from controller.model import RobotModel
from deploy.scenario import case_study_start_pose
from deploy.sitl import free_instance
from mission.client import from_mavsdk
from mission.encoding import encode
from mission.trajectory import HelixTrajectory
from tests.support.plant_rig import FakeAutopilot, Hover, plant_processes
from tests.support.ports import free_udp_ports, random_port_base
from tests.support.processes import REPO, Lines, Procs, start_cli, stop
from tests.support.vehicle_rig import MISSION_S, TIMEOUT_S, FakeController, mavsdk_ground_station
from tests.support.zenoh_arm import SHIPPED, make_secrets


@pytest.fixture
def procs() -> Iterator[Procs]:
    """`Procs` for one test: whatever it started (and the PIDs it reported) is killed after."""
    p = Procs()
    try:
        yield p
    finally:
        p.cleanup()


@pytest.fixture(scope="module")
def hover() -> Hover:
    """The hover controls of the MJCF ``hover`` keyframe, as the fake autopilot sends them."""
    from plant.mjcf import load_model

    desc = RobotDescription.load()
    ctrl = load_model(desc).key("hover").ctrl
    return Hover(motors=np.sqrt(ctrl[:8] / desc.max_rotor_force_n), tau_nm=ctrl[8:14].copy())


@pytest.fixture
def start_plant() -> Iterator:
    """``start_plant(*args)``: an ``amsitl plant`` on a free instance, SIGKILLed after the test."""
    with plant_processes([sys.executable, "-m", "deploy.cli", "plant"], cwd=REPO) as start:
        yield start


@pytest.fixture
def peers() -> Iterator[list[FakeAutopilot]]:
    """A list the test appends its fake autopilots to; each is closed after the test."""
    made: list[FakeAutopilot] = []
    try:
        yield made
    finally:
        for p in made:
            p.close()


# ------------------------------------------------------------ a vehicle and its clients

MISSION_SPEEDUP = 20.0  # the endpoint rig's fake flies the paper's 60 s helix in 3 s
ITEM_TIMEOUT_S = 0.3  # the endpoint rig re-requests a missing item after this, twice, then gives up
#: The processes rig's reference: the in-process run of the same law and seed, with the
#: vehicle's figures of the same definition (the estimate's), printed as JSON.
REFERENCE = """
import json
import numpy as np
import deploy.scenario as sc
from bridge.geometry import orientation_error
from controller.model import RobotModel
from controller.autopilot.navigator import TrackingAccumulator
from mission.figures import figures_text

class Loop(sc.ControlLoop):
    # The vehicle's figures come from the estimate: the same accumulation, in-process.
    acc = TrackingAccumulator()

    def step(self, t_s, xi_meas, **kw):
        out = super().step(t_s, xi_meas, **kw)
        if out is not None and t_s < 60.0:
            if not hasattr(self, "tel"):
                self.tel = RobotModel(self.robot.desc)
            p, R = self.tel.end_effector_pose(self.estimator.xi)
            e_o = float(np.linalg.norm(orientation_error(R, out.ref.R_WE)))
            self.acc.add(t_s, float(np.linalg.norm(out.ref.p_W_m - p)), e_o)
        return out

sc.ControlLoop = Loop
m = sc.metrics(sc.run_in_process("adaptive", sc.Scenario(seed=0)))
print(json.dumps({"truth": m, "estimate": figures_text(Loop.acc.figures())}))
"""


@dataclass
class ClientRig:
    """A vehicle's clients: a raw ground station and MAVSDK's plugins; the helix it flies."""

    #: How long the vehicle takes to give up an upload its ground station left half-way [s].
    cancel_timeout_s: ClassVar[float]
    gcs: mavutil.mavfile
    mission: MissionRaw
    action: Action
    param: Param
    telemetry: Telemetry
    p0_WE_W_m: np.ndarray  # where the end-effector starts (the helix too) [m]
    helix_items: tuple[MissionItem, ...]

    def stored(self) -> tuple[MissionItem, ...]:
        """The mission the vehicle holds."""
        return tuple(from_mavsdk(self.mission.download_mission()))

    def law_log(self) -> list[str]:
        """What reached the controller's law, one line each, in order (parameters, ...)."""
        raise NotImplementedError


@dataclass
class EndpointRig(ClientRig):
    """The vehicle endpoint in a thread, the fake controller and MAVSDK's warnings."""

    cancel_timeout_s: ClassVar[float] = 5 * ITEM_TIMEOUT_S + 2.0
    endpoint: VehicleEndpoint
    fake: FakeController
    mavsdk_log: list[str]

    def stored(self) -> tuple[MissionItem, ...]:
        return self.endpoint.missions.items

    def law_log(self) -> list[str]:
        return [repr(e) for e in self.fake.events if isinstance(e, ParamEvent)]


@dataclass
class ProcessRig(ClientRig):
    """``amsitl plant`` and ``amsitl controller``, their stderr, the reference run."""

    cancel_timeout_s: ClassVar[float] = 10.0  # the controller re-requests after 1 s, 5 times
    plant: subprocess.Popen
    controller: subprocess.Popen
    controller_lines: Lines
    plant_lines: Lines
    reference: subprocess.Popen
    texts: list[str]
    mavproxy_port: int
    client_port: int
    record: Path

    def law_log(self) -> list[str]:
        return list(self.controller_lines.lines)


@contextlib.contextmanager
def endpoint_rig() -> Iterator[EndpointRig]:
    """The endpoint on an API and a GCS link, its fake controller, MAVSDK on the API link."""
    desc = RobotDescription.load()
    p_e, R_e = RobotModel(desc).end_effector_pose(desc.initial_xi())
    api_port, gcs_port = free_udp_ports(2)
    config = VehicleEndpointConfig(
        links=(f"udpout:127.0.0.1:{api_port}", f"udpout:127.0.0.1:{gcs_port}"),
        link_roles=("api", "gcs"),
        mission_item_timeout_s=ITEM_TIMEOUT_S,
        mission_retries=2,
    )
    endpoint = make_vehicle_endpoint(config, controller_config=load_gains(), desc=desc)
    # Link-loss defaults: the raw ground station below sends no HEARTBEAT, so its link
    # is never watched; MAVSDK's API link (1 s) is, and answering the endpoint's PING
    # probes keeps it alive through the flights (the endpoint rig's last test).
    fake = FakeController(endpoint=endpoint, p_WE_W_m=p_e, R_WE=R_e, speedup=MISSION_SPEEDUP)
    log: list[str] = []

    def keep_log(level, message, _file, _line) -> bool:
        if level >= LogLevel.WARN:
            log.append(message)
        return True  # keep the test output clean; warnings are in rig.mavsdk_log

    log_subscribe(keep_log)
    gcs = core = None
    try:
        endpoint.start()
        fake.start()
        gcs = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{gcs_port}", source_system=255, source_component=190, dialect="common"
        )
        assert gcs.wait_heartbeat(timeout=TIMEOUT_S) is not None, "no heartbeat on the GCS link"
        core = mavsdk_ground_station(f"udpin://127.0.0.1:{api_port}")
        system = core.first_autopilot(TIMEOUT_S)
        assert system is not None, "MAVSDK found no autopilot"
        helix = HelixTrajectory(p0_W_m=p_e, R0_WE=R_e)
        yield EndpointRig(
            endpoint=endpoint,
            fake=fake,
            gcs=gcs,
            mission=MissionRaw(system),
            action=Action(system),
            param=Param(system),
            telemetry=Telemetry(system),
            p0_WE_W_m=p_e,
            helix_items=encode(helix),
            mavsdk_log=log,
        )
    finally:
        if core is not None:
            core.destroy()
        log_unsubscribe()
        if gcs is not None:
            gcs.close()
        fake.stop()
        endpoint.stop()
        assert endpoint.counters["errors"] == 0, endpoint.last_error


def _heartbeats(gcs: mavutil.mavfile, stop_beating: threading.Event) -> None:
    while not stop_beating.wait(0.5):
        gcs.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)


@contextlib.contextmanager
def process_rig(out: Path) -> Iterator[ProcessRig]:
    """``amsitl plant`` (strict lockstep, seed 0, truth record) and ``amsitl controller``
    (adaptive law, vehicle endpoint on four UDP links: the raw ground station, MAVSDK,
    MAVProxy and the ``amsitl mission fly`` client), held at t = 0 by the start gate;
    the in-process reference run (`REFERENCE`) started beside them."""
    n = free_instance()
    gcs_port, api_port, mavproxy_port, client_port = free_udp_ports(4, start=random_port_base())
    record = out / "plant_record.npz"
    duration = repr(MISSION_S + 0.5)
    procs: list[subprocess.Popen] = []
    # The reference runs beside the rig (the lockstep pair keeps about one core busy).
    reference = subprocess.Popen(
        [sys.executable, "-c", REFERENCE],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    procs.append(reference)
    plant = start_cli(
        "plant", "--instance", str(n), "--timeout", "120", "--duration", duration,
        "--seed", "0", "--record", str(record),
    )  # fmt: skip
    procs.append(plant)
    controller = start_cli(
        "controller", "--instance", str(n), "--duration", duration,
        "--gcs-link", f"udpout:127.0.0.1:{gcs_port}",
        "--api-link", f"udpout:127.0.0.1:{api_port}",
        "--extra-link", f"udpout:127.0.0.1:{mavproxy_port}",
        "--extra-link", f"udpout:127.0.0.1:{client_port}",
        "--log", str(out / "controller_log.npz"),
    )  # fmt: skip
    procs.append(controller)
    lines = Lines(controller)
    plant_lines = Lines(plant)
    log_subscribe(lambda *_: True)  # keep MAVSDK's console output out of the test log
    gcs = core = beats = None
    try:
        lines.wait_for("holding the plant at its first frame", timeout_s=30.0)
        gcs = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{gcs_port}", source_system=255, source_component=190, dialect="common"
        )
        assert gcs.wait_heartbeat(timeout=TIMEOUT_S) is not None
        # A ground station sends its heartbeat: a silent one is a lost GCS link, and losing
        # it mid-mission is the vehicle's HOLD-then-LAND failsafe (COM_DL_LOSS_T).
        beating = threading.Event()
        beats = threading.Thread(target=_heartbeats, args=(gcs, beating), daemon=True)
        beats.start()
        core = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        core.add_any_connection(f"udpin://127.0.0.1:{api_port}")
        system = core.first_autopilot(TIMEOUT_S)
        assert system is not None, "MAVSDK found no autopilot"
        p0, R0 = case_study_start_pose()
        # The API link's loss time is PX4's 1 s; with other suites on the same 2 cores a 1 s
        # stall of this process is no lost link, and would land the vehicle mid-helix.
        param = Param(system)
        param.set_param_float("COM_OF_LOSS_T", 5.0)
        texts: list[str] = []
        telemetry = Telemetry(system)
        telemetry.subscribe_status_text(lambda st, _ud=None: texts.append(st.text))
        yield ProcessRig(
            plant=plant,
            controller=controller,
            controller_lines=lines,
            plant_lines=plant_lines,
            reference=reference,
            gcs=gcs,
            mission=MissionRaw(system),
            action=Action(system),
            param=param,
            telemetry=telemetry,
            texts=texts,
            p0_WE_W_m=p0,
            helix_items=encode(HelixTrajectory(p0_W_m=p0, R0_WE=R0)),
            mavproxy_port=mavproxy_port,
            client_port=client_port,
            record=record,
        )
    finally:
        if beats is not None:
            beating.set()
            beats.join(2.0)
        if core is not None:
            core.destroy()
        log_unsubscribe()
        if gcs is not None:
            gcs.close()
        for p in procs:
            stop(p)


@pytest.fixture(scope="module")
def rig(request, tmp_path_factory) -> Iterator[ClientRig]:
    """The rig the test names by indirect parametrisation: "endpoint" or "processes"."""
    kind = getattr(request, "param", None)
    if kind == "endpoint":
        rig_cm = endpoint_rig()
    elif kind == "processes":
        rig_cm = process_rig(tmp_path_factory.mktemp("process_rig"))
    else:
        raise pytest.UsageError(f"{request.node.name}: parametrize rig with endpoint/processes")
    with rig_cm as made:
        yield made


# ------------------------------------------------ the shipped Zenoh security files


@pytest.fixture(scope="session")
def zdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The shipped configurations, unchanged, with their ``secrets/`` generated."""
    d = tmp_path_factory.mktemp("zenoh")
    for f in SHIPPED.glob("*.json5"):
        shutil.copy(f, d)
    make_secrets(d / "secrets")
    return d


@pytest.fixture(scope="session")
def foreign(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Secrets of another trust domain: same role names, another CA."""
    d = tmp_path_factory.mktemp("foreign")
    make_secrets(d)
    return d
