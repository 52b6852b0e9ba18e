"""What the Rerun recording shows: entity paths, robot geometry, kinematics, blueprint.

Entity tree (world z-up, ENU, metres; the paper's Sigma)::

    world/vehicle              Transform3D of the body frame B (+ axes)
    world/vehicle/hub          box of the hub          (static, from the description)
    world/vehicle/booms        line strips to the rotor axes            (static)
    world/vehicle/rotors       8 discs: blue spins +z, red -z           (static)
    world/vehicle/thrust       8 arrows, length thrust_scale_m_per_n * f_i [N]
    world/arm                  6 capsules, link i from the origin of J_i to the next DH origin
    world/ee                   Transform3D of the end-effector frame E (+ axes)
    world/ee_trail             the actual end-effector position, every sample kept visible
    world/ee_desired           the current desired end-effector position
    world/ee_desired_path      the whole desired path                   (static)
    world/disturbance          the force on the vehicle, -d[0:3] of eq. (73), at its CoM
    plots/...                  time series, see `SCALAR_SERIES`

Arm link poses are computed here from the description's joint placements
(the same values MuJoCo and Pinocchio are built from), vectorised over the
buffered samples, so the per-step cost stays a copy of xi (12,) and the
Pinocchio data of the control law are never touched. Pure numpy + rerun.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from bridge import rerun_state as state

Array = np.ndarray

TIMELINE = "sim_time"

#: RunLog field -> (entity path, series names or None for a single series).
SCALAR_SERIES: dict[str, tuple[str, tuple[str, ...] | None]] = {
    "ee_pos_err_m": ("plots/ee_error/position_m", None),
    "ee_ori_err_rad": ("plots/ee_error/orientation_rad", None),
    "vehicle_pos_err_m": ("plots/lowlevel/vehicle_position_m", None),
    "vehicle_att_err_rad": ("plots/lowlevel/vehicle_attitude_rad", None),
    "joint_err_rad": ("plots/lowlevel/joints_rad", None),
    "rotor_forces_n": ("plots/thrust_n", tuple(f"f{i + 1}" for i in range(8))),
    "joint_torques_nm": ("plots/joint_torque_nm", tuple(f"tau{i + 1}" for i in range(6))),
    "disturbance_n": ("plots/disturbance_n", ("d_x", "d_y", "d_z")),
    "delta_hat_norm": ("plots/adaptive/delta_hat_norm", None),
    "status": ("plots/status/law_status", None),
    "saturated": ("plots/status/saturated", None),
}

VEHICLE = "world/vehicle"
THRUST = "world/vehicle/thrust"
EE = "world/ee"
EE_TRAIL = "world/ee_trail"
EE_DESIRED = "world/ee_desired"
EE_DESIRED_PATH = "world/ee_desired_path"
DISTURBANCE = "world/disturbance"
ARM = "world/arm"

_ORANGE = (204, 128, 26)
_RED = (230, 60, 50)
_BLUE = (40, 110, 230)
_GREY = (80, 80, 80)
_PURPLE = (150, 60, 200)


# --------------------------------------------------------------------- rotations
def rotations_from_ypr(ypr_rad: Array) -> Array:
    """R = Rz(psi) Ry(theta) Rx(phi) (eq. 1) for a stack of angles (N, 3) -> (N, 3, 3)."""
    cy, cp, cr = (np.cos(ypr_rad[:, k]) for k in range(3))
    sy, sp, sr = (np.sin(ypr_rad[:, k]) for k in range(3))
    R = np.empty((len(ypr_rad), 3, 3))
    R[:, 0, 0] = cy * cp
    R[:, 0, 1] = cy * sp * sr - sy * cr
    R[:, 0, 2] = cy * sp * cr + sy * sr
    R[:, 1, 0] = sy * cp
    R[:, 1, 1] = sy * sp * sr + cy * cr
    R[:, 1, 2] = sy * sp * cr - cy * sr
    R[:, 2, 0] = -sp
    R[:, 2, 1] = cp * sr
    R[:, 2, 2] = cp * cr
    return R


def quat_xyzw_from_rotations(R: Array) -> Array:
    """Unit quaternions [x, y, z, w] (Rerun's order) of rotations (N, 3, 3) -> (N, 4).

    Shepperd's method, vectorised: each row uses the branch with the largest
    pivot (trace or a diagonal entry), so no division by a small number.
    """
    R = np.asarray(R, dtype=float).reshape(-1, 3, 3)
    r00, r11, r22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    pivots = np.stack((r00 + r11 + r22, r00, r11, r22), axis=1)
    branch = np.argmax(pivots, axis=1)
    q = np.empty((len(R), 4))  # w, x, y, z
    d21, d02, d10 = R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]
    s01, s02, s12 = R[:, 0, 1] + R[:, 1, 0], R[:, 0, 2] + R[:, 2, 0], R[:, 1, 2] + R[:, 2, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = 2.0 * np.sqrt(np.maximum(1.0 + pivots[:, 0], 0.0))
        cand0 = np.stack((0.25 * s, d21 / s, d02 / s, d10 / s), axis=1)
        s = 2.0 * np.sqrt(np.maximum(1.0 + r00 - r11 - r22, 0.0))
        cand1 = np.stack((d21 / s, 0.25 * s, s01 / s, s02 / s), axis=1)
        s = 2.0 * np.sqrt(np.maximum(1.0 + r11 - r00 - r22, 0.0))
        cand2 = np.stack((d02 / s, s01 / s, 0.25 * s, s12 / s), axis=1)
        s = 2.0 * np.sqrt(np.maximum(1.0 + r22 - r00 - r11, 0.0))
        cand3 = np.stack((d10 / s, s02 / s, s12 / s, 0.25 * s), axis=1)
    for b, cand in enumerate((cand0, cand1, cand2, cand3)):
        q[branch == b] = cand[branch == b]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.concatenate((q[:, 1:], q[:, :1]), axis=1)


def _rz_stack(q_rad: Array) -> Array:
    """Homogeneous Rz(q) for angles (N,) -> (N, 4, 4)."""
    X = np.zeros((len(q_rad), 4, 4))
    c, s = np.cos(q_rad), np.sin(q_rad)
    X[:, 0, 0], X[:, 0, 1], X[:, 1, 0], X[:, 1, 1] = c, -s, s, c
    X[:, 2, 2] = X[:, 3, 3] = 1.0
    return X


# --------------------------------------------------------------------- kinematics
@dataclass(frozen=True)
class ArmKinematics:
    """Forward kinematics of vehicle + arm from a description's placements, vectorised.

    X_WJ1 = X_WB X_B0 Rz(q1), X_WJ(i+1) = X_WJi X_i Rz(q_i+1), X_WE = X_WJ6 X_6E,
    with X_B0, X_i, X_6E from `bridge.robot_description.RobotDescription`
    (``joint_placements()``, ``end_effector_placement()``, ``dh_link_transform``).
    Link i is drawn as a capsule from the origin of J_i to the next DH origin,
    the segment MuJoCo's collision capsule spans (`plant.mjcf._link_geom`).
    """

    placements: tuple[Array, ...]  # 6 x (4, 4): J_1 in B, then J_i+1 in J_i
    X_6E: Array  # (4, 4)
    link_lengths_m: Array  # (6,) capsule lengths (0: a sphere)
    R_JC: Array  # (6, 3, 3) capsule axes in J_i (Rerun capsules run along +z)

    @classmethod
    def from_description(cls, desc: Any) -> ArmKinematics:
        """Copy the placements out of a description (duck-typed, no plant import)."""
        segments = [np.asarray(desc.dh_link_transform(i))[:3, 3] for i in range(6)]
        return cls(
            placements=tuple(np.array(X, dtype=float) for X in desc.joint_placements()),
            X_6E=np.array(desc.end_effector_placement(), dtype=float),
            link_lengths_m=np.array([np.linalg.norm(v) for v in segments]),
            R_JC=np.stack([_rotation_z_to(v) for v in segments]),
        )

    def frames(self, xi: Array) -> tuple[Array, Array, Array]:
        """World poses of B, J_1..J_6 and E for configurations xi (N, 12).

        Returns
        -------
        X_WB (N, 4, 4), X_WJ (N, 6, 4, 4), X_WE (N, 4, 4).
        """
        xi = np.asarray(xi, dtype=float).reshape(-1, 12)
        X_WB = np.zeros((len(xi), 4, 4))
        X_WB[:, :3, :3] = rotations_from_ypr(xi[:, 3:6])
        X_WB[:, :3, 3] = xi[:, 0:3]
        X_WB[:, 3, 3] = 1.0
        X_WJ = np.empty((len(xi), 6, 4, 4))
        X = X_WB
        for i, P in enumerate(self.placements):
            X = X @ P @ _rz_stack(xi[:, 6 + i])
            X_WJ[:, i] = X
        return X_WB, X_WJ, X @ self.X_6E


def _rotation_z_to(v: Array) -> Array:
    """A rotation (3, 3) taking +z onto the direction of v (3,); identity for v = 0."""
    n = float(np.linalg.norm(v))
    if n < 1e-9:
        return np.eye(3)
    z = v / n
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.column_stack((x, np.cross(z, x), z))


# --------------------------------------------------------------------- static content
def log_robot(rec: rr.RecordingStream, desc: Any) -> None:
    """The robot's geometry, once, static (hub, booms, rotors, link capsules, axes).

    Parameters
    ----------
    rec : the recording.
    desc : `bridge.robot_description.RobotDescription` (duck-typed).
    """
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log(VEHICLE, rr.TransformAxes3D(0.25), static=True)
    rec.log(
        f"{VEHICLE}/hub",
        rr.Boxes3D(half_sizes=[desc.body_half_extents_m], colors=[_GREY], fill_mode="solid"),
        static=True,
    )
    p_rotors = np.array([r.p_B_m for r in desc.rotors])
    booms = [[[0.0, 0.0, 0.0], [p[0], p[1], 0.0]] for p in p_rotors[::2]]
    rec.log(f"{VEHICLE}/booms", rr.LineStrips3D(booms, radii=0.012, colors=_GREY), static=True)
    rec.log(
        f"{VEHICLE}/rotors",
        rr.Cylinders3D(
            lengths=np.full(len(p_rotors), 0.01),
            radii=np.full(len(p_rotors), desc.rotor_radius_m),
            centers=p_rotors,
            colors=[_BLUE if r.yaw_sign > 0 else _RED for r in desc.rotors],
        ),
        static=True,
    )
    # Origins static, vectors per sample: the two are separate components.
    rec.log(THRUST, rr.Arrows3D.from_fields(origins=p_rotors, colors=_ORANGE), static=True)
    rec.log(EE, rr.TransformAxes3D(0.1), static=True)
    kin = ArmKinematics.from_description(desc)
    # Sizes static, poses (translations, quaternions) per sample: separate components.
    rec.log(
        ARM,
        rr.Capsules3D.from_fields(
            lengths=kin.link_lengths_m,
            radii=np.full(6, desc.link_radius_m),
            colors=_ORANGE,
        ),
        static=True,
    )


def log_desired_path(rec: rr.RecordingStream, p_W_m: Array) -> None:
    """The desired end-effector path (N, 3) [m], once, static (Fig. 3's blue line)."""
    p = np.asarray(p_W_m, dtype=float).reshape(-1, 3)
    rec.log(EE_DESIRED_PATH, rr.LineStrips3D([p], radii=0.004, colors=_BLUE), static=True)


def log_series_styles(rec: rr.RecordingStream) -> None:
    """Names of the multi-series plots (f1..f8, tau1..6, d_x..d_z), static."""
    for entity, names in SCALAR_SERIES.values():
        if names is not None:
            rec.log(entity, rr.SeriesLines(names=list(names)), static=True)
    rec.log(EE_TRAIL, rr.Points3D.from_fields(colors=_RED, radii=0.006), static=True)
    rec.log(EE_DESIRED, rr.Points3D.from_fields(colors=_BLUE, radii=0.012), static=True)
    rec.log(DISTURBANCE, rr.Arrows3D.from_fields(colors=_PURPLE), static=True)


def paper_blueprint(*, vehicle: bool = False) -> rrb.Blueprint:
    """A layout after the paper's Figs 3-8: the 3D scene beside the time series.

    ``vehicle``: two more cells, the vehicle's events (text logs of ``events/``)
    and its state and health counters (``plots/vehicle``, ``plots/health``),
    which only the SITL processes log (`bridge.rerun_state`).
    """
    trail_history = rrb.VisibleTimeRanges(
        timeline=TIMELINE,
        start=rr.TimeRangeBoundary.infinite(),
        end=rr.TimeRangeBoundary.cursor_relative(),
    )

    def plot(origin: str, name: str) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(origin=origin, name=name)

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(
                origin="world",
                name="Fig. 3: end-effector path (desired blue, actual red)",
                overrides={EE_TRAIL: trail_history},
            ),
            rrb.Grid(
                rrb.Vertical(
                    plot("plots/ee_error/position_m", "Fig. 4a: |e_p| [m]"),
                    plot("plots/ee_error/orientation_rad", "Fig. 4b: |e_o| [rad]"),
                ),
                rrb.Vertical(
                    plot("plots/lowlevel/vehicle_position_m", "Fig. 5: vehicle position [m]"),
                    plot("plots/lowlevel/vehicle_attitude_rad", "Fig. 5: vehicle attitude [rad]"),
                    plot("plots/lowlevel/joints_rad", "Fig. 5: joints [rad]"),
                ),
                plot("plots/thrust_n", "Fig. 6: rotor thrusts [N]"),
                plot("plots/joint_torque_nm", "Fig. 7: joint torques [N m]"),
                plot("plots/disturbance_n", "Fig. 8: disturbance d [N]"),
                plot("plots/adaptive", "adaptive estimate |delta_hat|"),
                *(_vehicle_cells() if vehicle else ()),
                grid_columns=2,
                row_shares=[3, 2, 2, 2] if vehicle else [3, 2, 2],  # Figs 4-5 stack 2 and 3
            ),
            column_shares=[2, 3],
        ),
        # The figures need the room more than the blueprint/selection side panels;
        # the time panel stays as its one-line playback bar.
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=TIMELINE),
    )


def _vehicle_cells() -> tuple[rrb.View | rrb.Container, ...]:
    """The vehicle's panels: events beside its state and health counters."""
    return (
        rrb.TextLogView(origin="events", name="vehicle events, STATUSTEXT (sim time)"),
        rrb.Vertical(
            rrb.TimeSeriesView(
                origin=state.VEHICLE_STATE,
                name="vehicle: armed, mode, mission, items, failsafe",
            ),
            rrb.TimeSeriesView(origin="plots/health", name="health counters"),
        ),
    )
