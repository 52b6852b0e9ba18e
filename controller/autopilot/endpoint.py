"""The vehicle MAVLink endpoint (`bridge.vehicle`) wired to this autopilot.

The endpoint moves MAVLink and knows no domain; here it gets the autopilot's
commander (`controller.autopilot.commander`), the parameter table generated from
the controller's configuration (`controller.autopilot.parameters`) and the
mission decoding and validation (`mission.validation`).
"""

from __future__ import annotations

import time
from collections.abc import Callable

from bridge.mission_items import Validator
from bridge.mission_protocol import remembered
from bridge.params import ParamStore
from bridge.vehicle import VehicleEndpoint
from bridge.vehicle_config import VehicleEndpointConfig
from controller.autopilot.commander import HOLD_TIME_PARAM, LOSS_TIME_PARAM, Commander
from controller.autopilot.parameters import mission_limits, vehicle_param_store
from controller.config import ControllerConfig


def vehicle_endpoint(
    config: VehicleEndpointConfig,
    *,
    params: ParamStore,
    validator: Validator,
    clock: Callable[[], float] = time.monotonic,
    wall_clock: Callable[[], float] = time.time,
) -> VehicleEndpoint:
    """An endpoint whose commander reads its settings from ``params``.

    A hand-made table without the ``COM_*`` values has no link-loss failsafe.

    Raises
    ------
    bridge.vehicle_link.VehicleConfigError
        For a bad link URL or an unreadable or malformed signing key file.
    """
    has_failsafe = all(
        params.index(n) is not None for n in (*LOSS_TIME_PARAM.values(), HOLD_TIME_PARAM)
    )
    commander = Commander(
        setting=params.get,
        origin_alt_msl_m=config.origin.alt_msl_m,
        state_timeout_s=config.state_timeout_s,
        link_roles=config.roles() if has_failsafe else (),
    )
    return VehicleEndpoint(
        config,
        params=params,
        validator=validator,
        commander=commander,
        clock=clock,
        wall_clock=wall_clock,
    )


def make_vehicle_endpoint(
    config: VehicleEndpointConfig,
    *,
    controller_config: ControllerConfig,
    desc=None,
    clock: Callable[[], float] = time.monotonic,
) -> VehicleEndpoint:
    """An endpoint with the vehicle's parameter table and the full mission validation.

    Parameters
    ----------
    config : identity, links, timing.
    controller_config : the configuration whose gains become parameters.
    desc : `bridge.robot_description.RobotDescription` for the CLIK reachability check
        (the endpoint builds its own `controller.model.RobotModel` from it: Pinocchio's
        data is not shared with the controller's thread); without it only the limits
        and the workspace are checked.
    clock : monotonic time [s].
    """
    from mission.validation import Reachability, mission_validator

    params = vehicle_param_store(controller_config)
    reach = None
    if desc is not None:
        from controller.model import RobotModel  # Pinocchio only where reachability is asked

        reach = Reachability(
            RobotModel(desc), joint_limits_rad=desc.joint_limit_rad, xi_nominal=desc.initial_xi()
        )

    def limits():
        if reach is not None:  # MIS_MIN_ALT applies from the next upload on
            reach.min_vehicle_altitude_m = params.get("MIS_MIN_ALT")
        return mission_limits(params)

    validator = remembered(
        mission_validator(limits=limits, reachability=reach),
        lambda: (mission_limits(params), params.get("MIS_MIN_ALT")),  # what a result depends on
    )
    return vehicle_endpoint(config, params=params, validator=validator, clock=clock)
