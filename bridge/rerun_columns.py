"""Column buffers and column sends behind `bridge.rerun_log.RunRecorder`.

`Rows` holds one flush block as a time column plus a wide NaN-filled table
(one row per step); `send_scalars` and `send_scene` turn a block into one
``send_columns`` per entity. Split from `bridge.rerun_log` to keep each file short.
"""

from __future__ import annotations

import numpy as np
import rerun as rr

from bridge import rerun_scene as scene

Array = np.ndarray
TIMELINE = scene.TIMELINE
#: Arrow length per newton: a hover thrust of ~6.4 N draws ~0.13 m.
THRUST_SCALE_M_PER_N = 0.02
#: Disturbance arrow length per newton: the paper's 5.8 N peak draws ~0.58 m.
DISTURBANCE_SCALE_M_PER_N = 0.1


def _layout(widths: dict[str, int]) -> dict[str, slice]:
    """Consecutive column slices of a wide row, one per series, in the given order."""
    stops = np.cumsum(list(widths.values()))
    return {k: slice(int(b - w), int(b)) for (k, w), b in zip(widths.items(), stops, strict=True)}


class Rows:
    """Preallocated rows of one flush block: a time column and a wide NaN-filled table.

    Each series owns a column slice; a series missing at a step stays NaN there
    and that row is left out when the series is sent. One wide row per step
    keeps `bridge.rerun_log.RunRecorder.log_step` to a handful of numpy slice copies.
    """

    def __init__(self, capacity: int, widths: dict[str, int]) -> None:
        self.slices = _layout(widths)
        self.t = np.empty(capacity)
        self.v = np.full((capacity, sum(widths.values())), np.nan)
        self.n = 0

    def column(self, name: str) -> tuple[Array, Array]:
        """Times (M,) and values (M, width) of the rows where ``name`` is all finite."""
        v = self.v[: self.n, self.slices[name]]
        ok = np.all(np.isfinite(v), axis=1)
        return self.t[: self.n][ok], v[ok]

    def clear(self) -> None:
        self.v[: self.n] = np.nan
        self.n = 0


# Row layouts. The scalar norms are consecutive so that log_step writes them all
# with one tuple assignment.
SCALAR_WIDTHS = {
    "rotor_forces_n": 8,
    "joint_torques_nm": 6,
    "disturbance_n": 3,
    "ee_pos_err_m": 1,
    "ee_ori_err_rad": 1,
    "vehicle_pos_err_m": 1,
    "vehicle_att_err_rad": 1,
    "joint_err_rad": 1,
    "delta_hat_norm": 1,
    "status": 1,
    "saturated": 1,
}
SCENE_WIDTHS = {"xi": 12, "p_e": 3, "R_e": 9, "p_e_d": 3, "rotor_forces_n": 8, "disturbance_n": 3}
SCALAR_COLUMNS = _layout(SCALAR_WIDTHS)
SCENE_COLUMNS = _layout(SCENE_WIDTHS)


def send_scalars(rec: rr.RecordingStream, name: str, t: Array, values: Array) -> None:
    """Send one scalar series: times (M,) [s] and values (M,) or (M, k)."""
    entity, _ = scene.SCALAR_SERIES[name]
    v = values.reshape(len(t), -1)
    rec.send_columns(
        entity,
        indexes=[rr.TimeColumn(TIMELINE, duration=t)],
        columns=rr.Scalars.columns(scalars=v if v.shape[1] > 1 else v[:, 0]),
    )


def send_scene(
    rec: rr.RecordingStream,
    kin: scene.ArmKinematics | None,
    *,
    t: Array,
    xi: Array,
    p_e: Array,
    R_e: Array,
    p_e_d: Array,
    rotor_forces_n: Array,
    disturbance_n: Array,
) -> None:
    """Send a block of 3D samples (M rows); rows with NaN are left out per entity.

    Parameters
    ----------
    rec : the recording. kin : the arm model, or None (then no arm, E from p_e/R_e).
    t : (M,) [s]. xi : (M, 12). p_e : (M, 3) [m]. R_e : (M, 9) row-major.
    p_e_d : (M, 3) [m]. rotor_forces_n : (M, 8) [N]. disturbance_n : (M, 3) [N].
    """
    send = rec.send_columns
    have_xi = np.all(np.isfinite(xi), axis=1)
    if have_xi.any():
        ti, xs = t[have_xi], xi[have_xi]
        idx = [rr.TimeColumn(TIMELINE, duration=ti)]
        if kin is not None:
            X_WB, X_WJ, X_WE = kin.frames(xs)
            m = len(xs)
            # One quaternion conversion for all frames of the block: the per-call
            # numpy overhead, not the row count, dominates at these sizes.
            R_all = np.concatenate(
                (
                    X_WB[:, :3, :3],
                    X_WE[:, :3, :3],
                    (X_WJ[:, :, :3, :3] @ kin.R_JC).reshape(-1, 3, 3),
                )
            )
            quats = scene.quat_xyzw_from_rotations(R_all)
            send(
                scene.VEHICLE,
                indexes=idx,
                columns=rr.Transform3D.columns(translation=xs[:, 0:3], quaternion=quats[:m]),
            )
            send(
                scene.EE,
                indexes=idx,
                columns=rr.Transform3D.columns(
                    translation=X_WE[:, :3, 3], quaternion=quats[m : 2 * m]
                ),
            )
            send(
                scene.ARM,
                indexes=idx,
                columns=rr.Capsules3D.columns(
                    translations=X_WJ[:, :, :3, 3].reshape(-1, 3), quaternions=quats[2 * m :]
                ).partition([6] * m),
            )
            p_e = p_e.copy()
            p_e[have_xi] = X_WE[:, :3, 3]  # FK: the trail matches the drawn arm
        else:
            X_WB = np.zeros((len(xs), 4, 4))
            X_WB[:, :3, :3] = scene.rotations_from_ypr(xs[:, 3:6])
            X_WB[:, :3, 3] = xs[:, 0:3]
            send(scene.VEHICLE, indexes=idx, columns=transform_columns(X_WB))
        d = disturbance_n[have_xi]
        ok = np.all(np.isfinite(d), axis=1)
        if ok.any():
            send(
                scene.DISTURBANCE,
                indexes=[rr.TimeColumn(TIMELINE, duration=ti[ok])],
                columns=rr.Arrows3D.columns(
                    origins=xs[ok, 0:3], vectors=-DISTURBANCE_SCALE_M_PER_N * d[ok]
                ),
            )
    ok = np.all(np.isfinite(p_e), axis=1)
    if ok.any():
        idx = [rr.TimeColumn(TIMELINE, duration=t[ok])]
        send(scene.EE_TRAIL, indexes=idx, columns=rr.Points3D.columns(positions=p_e[ok]))
        # With the arm model, E came from FK above; otherwise use the given pose.
        ee_only = ok & ~have_xi if kin is not None else ok
        has_R = ee_only & np.all(np.isfinite(R_e), axis=1)
        if has_R.any():
            X = np.zeros((int(has_R.sum()), 4, 4))
            X[:, :3, :3] = R_e[has_R].reshape(-1, 3, 3)
            X[:, :3, 3] = p_e[has_R]
            send(
                scene.EE,
                indexes=[rr.TimeColumn(TIMELINE, duration=t[has_R])],
                columns=transform_columns(X),
            )
        pos_only = ee_only & ~has_R
        if pos_only.any():
            send(
                scene.EE,
                indexes=[rr.TimeColumn(TIMELINE, duration=t[pos_only])],
                columns=rr.Transform3D.columns(translation=p_e[pos_only]),
            )
    ok = np.all(np.isfinite(p_e_d), axis=1)
    if ok.any():
        send(
            scene.EE_DESIRED,
            indexes=[rr.TimeColumn(TIMELINE, duration=t[ok])],
            columns=rr.Points3D.columns(positions=p_e_d[ok]),
        )
    ok = np.all(np.isfinite(rotor_forces_n), axis=1)
    if ok.any():
        f = rotor_forces_n[ok]
        vectors = np.zeros((f.size, 3))
        vectors[:, 2] = THRUST_SCALE_M_PER_N * f.ravel()  # thrust along +z_B (rotor axis)
        send(
            scene.THRUST,
            indexes=[rr.TimeColumn(TIMELINE, duration=t[ok])],
            columns=rr.Arrows3D.columns(vectors=vectors).partition([f.shape[1]] * len(f)),
        )


def transform_columns(X: Array) -> rr.ComponentColumnList:
    """Transform3D columns (translation + quaternion) of poses (N, 4, 4)."""
    return rr.Transform3D.columns(
        translation=X[:, :3, 3], quaternion=scene.quat_xyzw_from_rotations(X[:, :3, :3])
    )
