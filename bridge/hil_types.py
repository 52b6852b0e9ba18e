"""What the simulator link carries, as the plant produces it: project frames, SI units.

The true vehicle state of HIL_STATE_QUATERNION and the fix of HIL_GPS, built
by the plant's models (`plant.sensors`) and packed, or read back, by the codec
(`bridge.hil`). Plain numpy dataclasses, no pymavlink: the plant's pure models
produce them without loading the wire.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

Array = np.ndarray


@dataclass(frozen=True)
class GpsFix:
    """A GPS fix (what HIL_GPS carries): WGS84 degrees, metres MSL, world velocity (3,) [m/s].

    ``course_over_ground_deg`` is in [0, 360) from north, clockwise, or NaN when
    unknown (too slow to tell); ``eph_m``, ``epv_m`` the 1-sigma accuracies, NaN unknown.
    """

    lat_deg: float
    lon_deg: float
    alt_msl_m: float
    v_W_m_s: Array
    course_over_ground_deg: float
    eph_m: float
    epv_m: float
    fix_type: int = 3
    satellites_visible: int = 10
    gps_id: int = 0


@dataclass(frozen=True)
class VehicleTruth:
    """True kinematics of the vehicle body (what HIL_STATE_QUATERNION carries), project frames.

    Attributes
    ----------
    p_WB_W_m : (3,) position of the body origin, world.
    R_WB : (3, 3) body FLU -> world rotation.
    v_WB_W_m_s : (3,) velocity, world.
    omega_B_rad_s : (3,) angular velocity, body.
    a_WB_W_m_s2 : (3,) kinematic acceleration of the body origin, world (free fall:
        (0, 0, -g)), not the specific force.
    """

    p_WB_W_m: Array
    R_WB: Array
    v_WB_W_m_s: Array
    omega_B_rad_s: Array
    a_WB_W_m_s2: Array
