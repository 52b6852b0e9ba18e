"""The autopilot: what PX4's commander, navigator and parameters do for this vehicle.

`commander` (arming, modes, mission progress, link-loss failsafes), `navigator`
(the trajectory flown and the mission clock), `parameters` (the parameter table,
generated from `controller.config`), `failures` (MAV_CMD_INJECT_FAILURE forwarded
to the plant) and `endpoint` (the MAVLink endpoint of `bridge.vehicle` wired to them).
"""
