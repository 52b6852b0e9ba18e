"""A synthetic control step: every series `bridge.rerun_log.RunRecorder.log_step` logs."""

from __future__ import annotations

import numpy as np

DT_S = 0.005  # the control period [s]


def synthetic_step(k: int, xi0: np.ndarray) -> dict:
    """A plausible control step at t = k * DT_S: a slow drift plus every series."""
    t = k * DT_S
    xi = xi0 + 0.1 * np.sin(t + np.arange(12))
    return dict(
        t_s=t,
        xi=xi,
        p_e_d=np.array([np.cos(t), np.sin(t), 1.5]),
        rotor_forces_n=np.full(8, 6.4) + 0.1 * np.sin(t + np.arange(8)),
        joint_torques_nm=0.2 * np.cos(t + np.arange(6)),
        disturbance_n=np.array([5.8 * np.sin(t), 5.8 * np.cos(t), 1.6, 0.1, 0.1, 0.1]),
        ee_pos_err_m=0.01 * t,
        ee_ori_err_rad=0.02,
        vehicle_pos_err_m=0.03,
        vehicle_att_err_rad=0.04,
        joint_err_rad=0.05,
        delta_hat_norm=float(k),
        status=0,
        saturated=k % 2 == 0,
    )
