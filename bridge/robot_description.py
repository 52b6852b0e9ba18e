"""The robot description: one source of truth for MuJoCo and Pinocchio.

`RobotDescription.load()` reads ``bridge/robot.toml`` (or another file) into typed,
validated, immutable values. Everything geometric that both engines need — the
arm's joint placements from the DH table of the paper (Table I), the link
inertials in the joint frames (Table II), the rotor layout of the X8 — is
computed here once, so the MJCF generator (`plant.mjcf`) and the Pinocchio
builder (`controller.model`) cannot disagree.

Frames. The vehicle body frame B (z up, x forward) has its origin at the
vehicle's centre of mass (paper Sec. 2.1). DH frame 0 is fixed to B by the
mount transform. Joint frame J_i is DH frame i-1 turned by q_i about its z axis,
so it moves with link i; DH frame i is J_i composed with the constant transform
X_i = Rz(offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i). Pure numpy, no engine imports.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bridge.geometry import rot_x, rot_y, rot_z

DEFAULT_PATH = Path(__file__).with_name("robot.toml")
GRAVITY_M_S2 = 9.81
N_JOINTS = 6
N_ROTORS = 8


class DescriptionError(ValueError):
    """The robot description file is missing a value or holds an invalid one."""


def homogeneous(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform from a rotation (3, 3) and a translation (3,)."""
    X = np.eye(4)
    X[:3, :3] = R
    X[:3, 3] = p
    return X


def dh_transform(*, theta_rad: float, d_m: float, a_m: float, alpha_rad: float) -> np.ndarray:
    """Standard DH transform Rz(theta) Tz(d) Tx(a) Rx(alpha), (4, 4)."""
    return homogeneous(rot_z(theta_rad), np.array([0.0, 0.0, d_m])) @ homogeneous(
        rot_x(alpha_rad), np.array([a_m, 0.0, 0.0])
    )


def _inertia_tensor(row: list[float]) -> np.ndarray:
    ixx, iyy, izz, ixy, ixz, iyz = row
    return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


@dataclass(frozen=True)
class Rotor:
    """One rotor: position in B [m], spin sign (+1: drag torque on the body along +z_B)."""

    p_B_m: np.ndarray
    yaw_sign: int


@dataclass(frozen=True)
class LinkInertial:
    """Mass [kg], CoM (3,) [m] and inertia about the CoM (3, 3) [kg m^2], in joint frame J_i."""

    mass_kg: float
    com_J_m: np.ndarray
    inertia_J_kg_m2: np.ndarray


@dataclass(frozen=True)
class RobotDescription:
    """Validated robot parameters (paper Sec. 6 plus the documented assumptions)."""

    vehicle_mass_kg: float
    vehicle_inertia_kg_m2: np.ndarray  # (3,) diagonal, body axes
    body_half_extents_m: np.ndarray
    rotors: tuple[Rotor, ...]
    thrust_coefficient_n_s2: float
    drag_coefficient_nm_s2: float
    max_speed_rad_s: float
    motor_time_constant_s: float
    rotor_radius_m: float
    dh_d_m: np.ndarray
    dh_a_m: np.ndarray
    dh_alpha_rad: np.ndarray
    dh_theta_offset_rad: np.ndarray
    base_mass_kg: float
    base_radius_m: float
    link_mass_kg: np.ndarray
    link_inertia_dh_kg_m2: tuple[np.ndarray, ...]  # about the CoM, DH frame i axes
    link_com_dh_m: tuple[np.ndarray, ...]  # in DH frame i
    X_B0: np.ndarray  # (4, 4) DH frame 0 in the body frame
    joint_limit_rad: np.ndarray  # (6, 2)
    max_torque_nm: np.ndarray  # (6,)
    link_radius_m: float
    initial_position_m: np.ndarray
    initial_ypr_rad: np.ndarray
    initial_joint_rad: np.ndarray

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(cls, path: str | Path = DEFAULT_PATH) -> RobotDescription:
        """Read and validate a robot TOML file (see ``bridge/robot.toml``)."""
        try:
            with open(path, "rb") as f:
                raw = tomllib.load(f)
            return cls._from_dict(raw)
        except (KeyError, TypeError) as exc:
            raise DescriptionError(f"{path}: missing or malformed value: {exc}") from exc

    @classmethod
    def _from_dict(cls, raw: dict) -> RobotDescription:
        veh, rot, arm, ini = raw["vehicle"], raw["rotors"], raw["arm"], raw["initial"]

        def vec(x, n: int, name: str) -> np.ndarray:
            a = np.asarray(x, dtype=float)
            if a.shape != (n,) or not np.all(np.isfinite(a)):
                raise DescriptionError(f"{name} must be {n} finite numbers, got {x!r}")
            return a

        def positive(x, name: str) -> float:
            v = float(x)
            if not (math.isfinite(v) and v > 0.0):
                raise DescriptionError(f"{name} must be a positive number, got {x!r}")
            return v

        angles = vec(rot["arm_angles_deg"], 4, "rotors.arm_angles_deg")
        signs = [int(s) for s in rot["upper_yaw_sign"]]
        if len(signs) != 4 or any(s not in (-1, 1) for s in signs):
            raise DescriptionError("rotors.upper_yaw_sign must be four values of +1 or -1")
        arm_l = positive(rot["arm_length_m"], "rotors.arm_length_m")
        gap = float(rot["coaxial_half_gap_m"])
        rotors = []
        for ang_deg, sign in zip(angles, signs, strict=True):
            c, s = math.cos(math.radians(ang_deg)), math.sin(math.radians(ang_deg))
            rotors.append(Rotor(np.array([arm_l * c, arm_l * s, gap]), sign))
            rotors.append(Rotor(np.array([arm_l * c, arm_l * s, -gap]), -sign))

        d = vec(arm["d_m"], N_JOINTS, "arm.d_m")
        a = vec(arm["a_m"], N_JOINTS, "arm.a_m")
        alpha = vec(arm["alpha_rad"], N_JOINTS, "arm.alpha_rad")
        mass = vec(arm["link_mass_kg"], N_JOINTS, "arm.link_mass_kg")
        if np.any(mass <= 0):
            raise DescriptionError("arm.link_mass_kg must be positive")
        inertias = tuple(_inertia_tensor(list(r)) for r in arm["link_inertia_kg_m2"])
        if len(inertias) != N_JOINTS:
            raise DescriptionError("arm.link_inertia_kg_m2 needs 6 rows")
        for i, inertia in enumerate(inertias):
            ev = np.linalg.eigvalsh(inertia)
            if ev[0] <= 0 or ev[2] > ev[0] + ev[1] + 1e-12:
                raise DescriptionError(f"link {i + 1} inertia is not physical: eigenvalues {ev}")
        if arm["link_com_m"] == "auto":
            # Midpoint of the segment from DH origin i-1 to DH origin i, in frame i:
            # origin i-1 sits at -(a, d sin(alpha), d cos(alpha)) there.
            coms = tuple(
                0.5 * np.array([-a[i], -d[i] * math.sin(alpha[i]), -d[i] * math.cos(alpha[i])])
                for i in range(N_JOINTS)
            )
        else:
            coms = tuple(vec(c, 3, "arm.link_com_m row") for c in arm["link_com_m"])
        rpy = vec(arm["mount_rpy_rad"], 3, "arm.mount_rpy_rad")
        R_B0 = rot_z(rpy[2]) @ rot_y(rpy[1]) @ rot_x(rpy[0])
        limits = np.asarray(arm["joint_limit_rad"], dtype=float)
        if limits.shape != (N_JOINTS, 2) or np.any(limits[:, 0] >= limits[:, 1]):
            raise DescriptionError("arm.joint_limit_rad must be 6 [lower, upper] pairs")
        tau_motor = float(rot["motor_time_constant_s"])
        if not (math.isfinite(tau_motor) and tau_motor >= 0):
            raise DescriptionError("rotors.motor_time_constant_s must be >= 0")
        return cls(
            vehicle_mass_kg=positive(veh["mass_kg"], "vehicle.mass_kg"),
            vehicle_inertia_kg_m2=vec(veh["inertia_diag_kg_m2"], 3, "vehicle.inertia_diag_kg_m2"),
            body_half_extents_m=vec(veh["body_half_extents_m"], 3, "vehicle.body_half_extents_m"),
            rotors=tuple(rotors),
            thrust_coefficient_n_s2=positive(rot["thrust_coefficient_n_s2"], "thrust_coefficient"),
            drag_coefficient_nm_s2=positive(rot["drag_coefficient_nm_s2"], "drag_coefficient"),
            max_speed_rad_s=positive(rot["max_speed_rad_s"], "rotors.max_speed_rad_s"),
            motor_time_constant_s=tau_motor,
            rotor_radius_m=positive(rot["rotor_radius_m"], "rotors.rotor_radius_m"),
            dh_d_m=d,
            dh_a_m=a,
            dh_alpha_rad=alpha,
            dh_theta_offset_rad=vec(arm["theta_offset_rad"], N_JOINTS, "arm.theta_offset_rad"),
            base_mass_kg=positive(arm["base_mass_kg"], "arm.base_mass_kg"),
            base_radius_m=positive(arm["base_radius_m"], "arm.base_radius_m"),
            link_mass_kg=mass,
            link_inertia_dh_kg_m2=inertias,
            link_com_dh_m=coms,
            X_B0=homogeneous(R_B0, vec(arm["mount_position_m"], 3, "arm.mount_position_m")),
            joint_limit_rad=limits,
            max_torque_nm=vec(arm["max_torque_nm"], N_JOINTS, "arm.max_torque_nm"),
            link_radius_m=positive(arm["link_radius_m"], "arm.link_radius_m"),
            initial_position_m=vec(ini["position_m"], 3, "initial.position_m"),
            initial_ypr_rad=vec(ini["ypr_rad"], 3, "initial.ypr_rad"),
            initial_joint_rad=vec(ini["joint_rad"], N_JOINTS, "initial.joint_rad"),
        )

    # --------------------------------------------------------------- derived values
    @property
    def total_mass_kg(self) -> float:
        """Vehicle + mounting flange + links [kg] (5.243 kg for the paper's robot)."""
        return self.vehicle_mass_kg + self.base_mass_kg + float(self.link_mass_kg.sum())

    @property
    def drag_to_thrust_m(self) -> float:
        """c = gamma_d / gamma_t of eq. (13) [m]."""
        return self.drag_coefficient_nm_s2 / self.thrust_coefficient_n_s2

    @property
    def max_rotor_force_n(self) -> float:
        """f_max = gamma_t omega_max^2 [N]."""
        return self.thrust_coefficient_n_s2 * self.max_speed_rad_s**2

    @property
    def base_inertia_kg_m2(self) -> np.ndarray:
        """Flange as a thin disc of ``base_radius_m`` about its centre (DH frame 0 axes)."""
        m, r = self.base_mass_kg, self.base_radius_m
        return np.diag([m * r * r / 4, m * r * r / 4, m * r * r / 2])

    def dh_link_transform(self, i: int) -> np.ndarray:
        """X_i = Rz(offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i): DH frame i in joint frame J_i, (4, 4)."""
        return dh_transform(
            theta_rad=self.dh_theta_offset_rad[i],
            d_m=self.dh_d_m[i],
            a_m=self.dh_a_m[i],
            alpha_rad=self.dh_alpha_rad[i],
        )

    def joint_placements(self) -> list[np.ndarray]:
        """Placement of joint frame J_i in its parent (B for i = 0, J_{i-1} otherwise), 6 x (4, 4)."""
        return [self.X_B0] + [self.dh_link_transform(i) for i in range(N_JOINTS - 1)]

    def end_effector_placement(self) -> np.ndarray:
        """DH frame 6 (the end-effector frame E) in joint frame J_6, (4, 4)."""
        return self.dh_link_transform(N_JOINTS - 1)

    def link_inertials(self) -> list[LinkInertial]:
        """Each link's mass, CoM and CoM inertia re-expressed in its joint frame J_i."""
        out = []
        for i in range(N_JOINTS):
            X = self.dh_link_transform(i)
            R = X[:3, :3]
            out.append(
                LinkInertial(
                    mass_kg=float(self.link_mass_kg[i]),
                    com_J_m=R @ self.link_com_dh_m[i] + X[:3, 3],
                    inertia_J_kg_m2=R @ self.link_inertia_dh_kg_m2[i] @ R.T,
                )
            )
        return out

    def initial_xi(self) -> np.ndarray:
        """Initial configuration xi = [p_b, phi_b, q] (12,)."""
        return np.concatenate(
            (self.initial_position_m, self.initial_ypr_rad, self.initial_joint_rad)
        )
