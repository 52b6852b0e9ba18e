"""The vehicle endpoint's configuration: identity, links, link roles, signing and timing.

PX4 SITL's ports by default: the ground station on ``udpout:127.0.0.1:14550``, the
API/offboard link on ``udpout:127.0.0.1:14540 + instance`` (`VehicleEndpointConfig.
for_instance`); `bridge.vehicle.VehicleEndpoint` runs them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from bridge.frames import PX4_SITL_HOME, GeodeticOrigin
from bridge.signing import SigningMode
from bridge.vehicle_autopilot import LinkRole
from bridge.vehicle_link import VehicleConfigError

GCS_PORT = 14550
API_PORT = 14540


@dataclass(frozen=True, kw_only=True)
class VehicleEndpointConfig:
    """Identity, links and protocol timing of the endpoint.

    Attributes
    ----------
    system_id, component_id : our MAVLink address (MAVSDK takes component 1 as the
        autopilot).
    links : ``udpout:HOST:PORT`` (send to a listener) or ``udpin:HOST:PORT`` (listen).
    origin : geodetic position of the world origin (telemetry, takeoff altitude).
    state_timeout_s : a vehicle state older than this is no state [s].
    mission_item_timeout_s, mission_retries : mission upload re-request timing: PX4's
        (``mavlink_mission.h``: re-request after 250 ms, give up after 5 s). MAVSDK
        waits 5 x 0.5 s for the next request, so a lost request or item must be
        re-requested well within 2.5 s for uploads to survive a lossy link.
    max_mission_items : largest mission accepted.
    link_roles : ``"gcs"`` or ``"api"`` per link (which loss time applies); empty:
        the second link is the API link and every other one a ground station's
        (`for_instance` order; an extra link defaults to the longer GCS loss time,
        the safe side if it is a ground station such as MAVProxy).
    link_names : names for STATUSTEXT ("GCS link lost"); empty: from the roles.
    signing_key_file : the 32-byte signing key (`bridge.signing.parse_key`), or None.
    signing : ``"off"``, ``"optional"`` or ``"required"`` per link; empty: all off.
    signing_warn_interval_s : at most one STATUSTEXT per link about dropped frames
        in this time [s].
    ping_interval_s : PING probe period on links with a short loss time [s].
    """

    system_id: int = 1
    component_id: int = 1
    links: tuple[str, ...] = (f"udpout:127.0.0.1:{GCS_PORT}", f"udpout:127.0.0.1:{API_PORT}")
    origin: GeodeticOrigin = field(default_factory=lambda: PX4_SITL_HOME)
    state_timeout_s: float = 0.5
    mission_item_timeout_s: float = 0.25
    mission_retries: int = 20
    max_mission_items: int = 2000
    link_roles: tuple[str, ...] = ()
    link_names: tuple[str, ...] = ()
    signing_key_file: str | None = None
    signing: tuple[str, ...] = ()
    signing_warn_interval_s: float = 5.0
    ping_interval_s: float = 0.25

    def __post_init__(self) -> None:
        n = len(self.links)
        for name in ("link_roles", "link_names", "signing"):
            given = getattr(self, name)
            if given and len(given) != n:
                raise VehicleConfigError(f"{name} has {len(given)} entries for {n} links")
        try:
            self.roles()
            modes = self.signing_modes()
        except ValueError as exc:
            raise VehicleConfigError(str(exc)) from None
        if self.signing_key_file is None and any(m is not SigningMode.OFF for m in modes):
            raise VehicleConfigError("signing is on for a link but no signing_key_file is set")
        if not self.ping_interval_s > 0.0 or not self.signing_warn_interval_s >= 0.0:
            raise VehicleConfigError("ping_interval_s must be > 0, signing_warn_interval_s >= 0")

    def roles(self) -> tuple[LinkRole, ...]:
        """The role of each link."""
        if self.link_roles:
            return tuple(LinkRole(r) for r in self.link_roles)
        return tuple(LinkRole.API if i == 1 else LinkRole.GCS for i in range(len(self.links)))

    def names(self) -> tuple[str, ...]:
        """The name of each link: GCS, API, GCS2, ... unless given."""
        if self.link_names:
            return self.link_names
        seen: dict[LinkRole, int] = {}
        out = []
        for role in self.roles():
            seen[role] = seen.get(role, 0) + 1
            out.append(role.name + (str(seen[role]) if seen[role] > 1 else ""))
        return tuple(out)

    def signing_modes(self) -> tuple[SigningMode, ...]:
        """The signing mode of each link."""
        if self.signing:
            return tuple(SigningMode(m) for m in self.signing)
        return (SigningMode.OFF,) * len(self.links)

    @classmethod
    def for_instance(cls, instance: int = 0, **overrides) -> VehicleEndpointConfig:
        """PX4 SITL's ports: GCS 14550, API 14540 + instance, all on 127.0.0.1."""
        links = (f"udpout:127.0.0.1:{GCS_PORT}", f"udpout:127.0.0.1:{API_PORT + instance}")
        return cls(links=links, **overrides)
