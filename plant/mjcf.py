"""Generate the MuJoCo model (MJCF) of the aerial manipulator from `RobotDescription`.

Bodies: ``vehicle`` (free joint ``root``, origin at the vehicle CoM), the welded
mounting flange ``arm_base`` (DH frame 0) and ``link1`` .. ``link6`` whose body
frames are the joint frames J_i (hinge about local z). Actuators, in this order:
``rotor0`` .. ``rotor7`` (thrust [N] along the rotor site's z plus the drag
torque ``yaw_sign * c * thrust`` about it, ctrl in [0, f_max], c and f_max of the
plant's `plant.motor.MotorCurve`) and ``joint1`` ..
``joint6`` (torque motors [N m]). Sites: ``imu`` (vehicle CoM), ``rotor*``,
``ee`` (DH frame 6). Robot geoms collide only with the floor (contype 0,
conaffinity 1 against a floor of contype 1, conaffinity 0), so the arm never
touches the vehicle. The ``hover`` keyframe holds the initial pose with the
controls that balance gravity, computed from the compiled model itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bridge.geometry import mujoco_qpos_from_xi, quat_wxyz_from_rotation
from bridge.robot_description import GRAVITY_M_S2, N_JOINTS, DescriptionError, RobotDescription
from plant.motor import MotorCurve

#: MuJoCo integrators the plant accepts; the first is the default (docs/assumptions.md,
#: "Integrator": implicit damping for eq. (74), and the Coriolis terms' derivative that
#: keeps a frictionless wrist at ~1000 rad/s stable, where implicitfast diverges).
INTEGRATORS = ("implicit", "implicitfast", "RK4", "Euler")
DEFAULT_INTEGRATOR = INTEGRATORS[0]

ROTOR_ACTUATORS = [f"rotor{i}" for i in range(8)]
JOINT_ACTUATORS = [f"joint{i + 1}" for i in range(N_JOINTS)]


@dataclass(frozen=True)
class Payload:
    """An unmodelled point mass fixed to the last link, in the plant only.

    ``offset_E_m`` (3,) [m] places it from the end-effector origin (DH frame 6) along
    the end-effector axes. The controller's model (`controller.model.RobotModel`, from
    the same `RobotDescription`) does not know it: that is the point of the setting.
    """

    mass_kg: float = 0.0
    offset_E_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        offset = tuple(float(x) for x in self.offset_E_m)
        if not (math.isfinite(self.mass_kg) and self.mass_kg >= 0.0):
            raise DescriptionError(
                f"payload mass must be a finite number >= 0 kg, got {self.mass_kg!r}"
            )
        if len(offset) != 3 or not all(math.isfinite(x) for x in offset):
            raise DescriptionError(
                f"payload offset must be 3 finite numbers [m], got {self.offset_E_m!r}"
            )
        object.__setattr__(self, "offset_E_m", offset)


def _payload_xml(desc: RobotDescription, payload: Payload | None) -> str:
    """A welded body of the payload's mass (zero inertia: a point) inside the last link."""
    if payload is None or payload.mass_kg == 0.0:
        return ""
    X = desc.end_effector_placement()
    p_J = X[:3, :3] @ np.asarray(payload.offset_E_m) + X[:3, 3]
    return (
        f'<body name="payload" pos="{_fmt(p_J)}">'
        f'<inertial pos="0 0 0" mass="{float(payload.mass_kg)!r}" diaginertia="0 0 0"/></body>'
    )


def _fmt(values) -> str:
    return " ".join(repr(float(v)) for v in np.ravel(values))


def _pose_attrs(X: np.ndarray) -> str:
    return f'pos="{_fmt(X[:3, 3])}" quat="{_fmt(quat_wxyz_from_rotation(X[:3, :3]))}"'


def _link_geom(i: int, p_next: np.ndarray, radius: float) -> str:
    """Capsule from the joint origin to the next DH origin; a sphere for zero-length links."""
    common = f'name="link{i + 1}_geom" contype="0" conaffinity="1" rgba="0.8 0.5 0.1 1"'
    if np.linalg.norm(p_next) < 1e-6:
        return f'<geom {common} type="sphere" size="{radius!r}"/>'
    return f'<geom {common} type="capsule" size="{radius!r}" fromto="0 0 0 {_fmt(p_next)}"/>'


def _body_xml(
    desc: RobotDescription,
    *,
    with_keyframe_ctrl: np.ndarray | None,
    payload: Payload | None = None,
    motor: MotorCurve,
) -> str:
    c = motor.drag_to_thrust_m
    f_max = motor.max_thrust_n
    ixx, iyy, izz = desc.vehicle_inertia_kg_m2
    hx, hy, hz = desc.body_half_extents_m
    r_link = desc.link_radius_m

    rotor_sites, rotor_geoms, arm_geoms = [], [], []
    for i, rotor in enumerate(desc.rotors):
        rotor_sites.append(f'<site name="rotor{i}" pos="{_fmt(rotor.p_B_m)}" size="0.01"/>')
        rotor_geoms.append(
            f'<geom name="prop{i}" type="cylinder" size="{desc.rotor_radius_m!r} 0.005" '
            f'pos="{_fmt(rotor.p_B_m)}" contype="0" conaffinity="1" '
            f'rgba="{"0.2 0.6 0.9 0.5" if rotor.yaw_sign > 0 else "0.9 0.3 0.3 0.5"}"/>'
        )
    for i in range(0, 8, 2):
        tip = desc.rotors[i].p_B_m.copy()
        tip[2] = 0.0
        arm_geoms.append(
            f'<geom name="boom{i // 2}" type="capsule" size="0.012" fromto="0 0 0 {_fmt(tip)}" '
            'contype="0" conaffinity="1" rgba="0.3 0.3 0.3 1"/>'
        )

    # Arm chain: arm_base (DH frame 0) -> link1 (J_1 = frame 0 at q1 = 0) -> ... -> ee site.
    placements = desc.joint_placements()
    inertials = desc.link_inertials()
    links = []
    for i in range(N_JOINTS):
        X_next = desc.dh_link_transform(i)
        inertial = inertials[i]
        I = inertial.inertia_J_kg_m2
        lo, hi = desc.joint_limit_rad[i]
        pose = 'pos="0 0 0"' if i == 0 else _pose_attrs(placements[i])
        ee_site = ""
        if i == N_JOINTS - 1:
            ee_site = f'<site name="ee" {_pose_attrs(desc.end_effector_placement())} size="0.015"/>'
            ee_site += _payload_xml(desc, payload)
        links.append(
            f'<body name="link{i + 1}" {pose}>'
            f'<joint name="joint{i + 1}" type="hinge" axis="0 0 1" range="{_fmt([lo, hi])}"/>'
            f'<inertial pos="{_fmt(inertial.com_J_m)}" mass="{inertial.mass_kg!r}" '
            f'fullinertia="{_fmt([I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]])}"/>'
            f"{_link_geom(i, X_next[:3, 3], r_link)}{ee_site}"
        )
    arm_xml = "".join(links) + "</body>" * N_JOINTS
    bi = desc.base_inertia_kg_m2

    rotor_act = "".join(
        f'<general name="rotor{i}" site="rotor{i}" gear="0 0 1 0 0 {_fmt([rotor.yaw_sign * c])}" '
        f'ctrllimited="true" ctrlrange="0 {f_max!r}"'
        + (
            f' dyntype="filter" dynprm="{desc.motor_time_constant_s!r}"'
            if desc.motor_time_constant_s > 0
            else ""
        )
        + "/>"
        for i, rotor in enumerate(desc.rotors)
    )
    joint_act = "".join(
        f'<motor name="joint{i + 1}" joint="joint{i + 1}" ctrllimited="true" '
        f'ctrlrange="{_fmt([-desc.max_torque_nm[i], desc.max_torque_nm[i]])}"/>'
        for i in range(N_JOINTS)
    )
    qpos0 = mujoco_qpos_from_xi(desc.initial_xi())
    keyframe = ""
    if with_keyframe_ctrl is not None:
        act = ""
        if desc.motor_time_constant_s > 0:
            act = f' act="{_fmt(with_keyframe_ctrl[:8])}"'
        keyframe = (
            f'<keyframe><key name="hover" qpos="{_fmt(qpos0)}" '
            f'ctrl="{_fmt(with_keyframe_ctrl)}"{act}/></keyframe>'
        )

    return f"""<mujoco model="amsitl_x8_arm">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <option timestep="{{timestep}}" integrator="{{integrator}}" gravity="0 0 {-GRAVITY_M_S2!r}"/>
  <visual><global offwidth="1280" offheight="720"/></visual>
  <worldbody>
    <light name="sun" pos="0 0 10" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" contype="1" conaffinity="0" rgba="0.9 0.9 0.9 1"/>
    <body name="vehicle" pos="{_fmt(qpos0[:3])}" quat="{_fmt(qpos0[3:7])}">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="{desc.vehicle_mass_kg!r}" diaginertia="{_fmt([ixx, iyy, izz])}"/>
      <geom name="hub" type="box" size="{_fmt([hx, hy, hz])}" contype="0" conaffinity="1" rgba="0.2 0.2 0.2 1"/>
      {"".join(arm_geoms)}{"".join(rotor_geoms)}
      <site name="imu" pos="0 0 0" size="0.01"/>
      {"".join(rotor_sites)}
      <body name="arm_base" {_pose_attrs(desc.X_B0)}>
        <inertial pos="0 0 0" mass="{desc.base_mass_kg!r}" diaginertia="{_fmt(np.diag(bi))}"/>
        <geom name="flange" type="cylinder" size="{desc.base_radius_m!r} 0.005" contype="0" conaffinity="1"/>
        {arm_xml}
      </body>
    </body>
  </worldbody>
  <actuator>{rotor_act}{joint_act}</actuator>
  <sensor>
    <accelerometer name="imu_accel" site="imu"/>
    <gyro name="imu_gyro" site="imu"/>
    <framepos name="ee_pos" objtype="site" objname="ee"/>
    <framequat name="ee_quat" objtype="site" objname="ee"/>
  </sensor>
  {keyframe}
</mujoco>
"""


def hover_controls(model, qpos: np.ndarray) -> np.ndarray:
    """Controls (14,) that balance gravity at rest in the configuration ``qpos`` (13,).

    Solves ``actuator_moment^T ctrl = qfrc_bias`` (gravity only, zero velocity) in
    the minimum-norm sense, which for the rotors is the pseudo-inverse allocation
    of eq. (35).
    """
    import mujoco

    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_forward(model, data)
    moment = np.zeros((model.nu, model.nv))
    mujoco.mju_sparse2dense(
        moment, data.actuator_moment, data.moment_rownnz, data.moment_rowadr, data.moment_colind
    )
    ctrl, *_ = np.linalg.lstsq(moment.T, data.qfrc_bias, rcond=None)
    return ctrl


class IntegratorError(ValueError):
    """An integrator MuJoCo does not have."""


def check_integrator(name: str) -> str:
    """``name`` if it is one of `INTEGRATORS`; `IntegratorError` otherwise."""
    if name not in INTEGRATORS:
        raise IntegratorError(f"integrator must be one of {', '.join(INTEGRATORS)}, got {name!r}")
    return name


def generate_mjcf(
    desc: RobotDescription,
    *,
    timestep_s: float = 0.001,
    integrator: str = DEFAULT_INTEGRATOR,
    payload: Payload | None = None,
    motor: MotorCurve | None = None,
) -> str:
    """MJCF text of the robot with the ``hover`` keyframe.

    Parameters
    ----------
    desc : the robot description.
    timestep_s : physics step [s] (1 ms: the paper's 1 kHz plant).
    integrator : MuJoCo integrator, one of `INTEGRATORS`. ``implicit`` (the
        default) and ``implicitfast`` integrate joint damping implicitly, which is
        how the plant makes eq. (74) unconditionally stable (`plant.physics.Plant`);
        ``RK4`` is the reference for runs without fast joints (it conserves energy
        to ~1e-9 over 1 s here, ``tests/unit/test_mjcf.py``, but treats damping
        explicitly). Measured side by side in docs/assumptions.md.
    payload : an unmodelled point mass on the last link (None or 0 kg: none); the
        ``hover`` keyframe's controls balance it too.
    motor : the rotors' curve (`plant.motor.MotorCurve`: f_max is the thrust actuators'
        ctrl range, c their drag gear); None: the description's rotor constants.
    """
    import mujoco

    check_integrator(integrator)
    motor = motor or MotorCurve.from_description(desc)

    def fill(xml: str) -> str:
        return xml.replace("{timestep}", repr(float(timestep_s))).replace(
            "{integrator}", integrator
        )

    draft = fill(_body_xml(desc, with_keyframe_ctrl=None, payload=payload, motor=motor))
    ctrl = hover_controls(
        mujoco.MjModel.from_xml_string(draft), mujoco_qpos_from_xi(desc.initial_xi())
    )
    return fill(_body_xml(desc, with_keyframe_ctrl=ctrl, payload=payload, motor=motor))


def load_model(desc: RobotDescription | None = None, **kwargs):
    """Compile the MJCF of ``desc`` (default: ``bridge/robot.toml``) into a ``mujoco.MjModel``."""
    import mujoco

    desc = desc or RobotDescription.load()
    return mujoco.MjModel.from_xml_string(generate_mjcf(desc, **kwargs))
