"""The paper's Figs. 3-8 as PNG files, from the in-process runs' logs (matplotlib, headless).

Each function takes the logs as ``{law: RunLog.arrays()}`` and writes one file;
colours follow the paper's legend where it gives one.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: no display on CI or servers
import matplotlib.pyplot as plt
import numpy as np

LABELS = {"adaptive": "model-based adaptive", "model_based": "model-based", "pid": "PID"}
COLOURS = {"adaptive": "tab:blue", "model_based": "tab:red", "pid": "goldenrod"}
DPI = 110


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _error_panels(logs: dict, keys: list[tuple[str, str]], path: Path, title: str) -> Path:
    fig, axes = plt.subplots(len(keys), 1, figsize=(7, 2.4 * len(keys)), sharex=True)
    for ax, (key, ylabel) in zip(np.atleast_1d(axes), keys, strict=True):
        for law, a in logs.items():
            ax.plot(a["t_s"], a[key], color=COLOURS[law], lw=0.9, label=LABELS[law])
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes = np.atleast_1d(axes)
    axes[0].set_title(title)
    axes[0].legend(loc="upper left", fontsize=8)
    axes[-1].set_xlabel("time [s]")
    return _save(fig, path)


def fig3_paths(logs: dict, path: Path) -> Path:
    """Fig. 3: desired and actual end-effector paths in 3D [m]."""
    fig = plt.figure(figsize=(6, 5.5))
    ax = fig.add_subplot(projection="3d")
    first = next(iter(logs.values()))
    d = first["p_e_d"]
    ax.plot(d[:, 0], d[:, 1], d[:, 2], color="k", lw=1.2, ls="--", label="desired")
    for law, a in logs.items():
        p = a["p_e"]
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color=COLOURS[law], lw=0.8, label=LABELS[law])
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title("Fig. 3: end-effector path")
    ax.legend(fontsize=8)
    return _save(fig, path)


def fig4_ee_errors(logs: dict, path: Path) -> Path:
    """Fig. 4: end-effector position [m] and orientation (quaternion vector part) error norms."""
    keys = [("ee_pos_err_m", "|e_P| [m]"), ("ee_ori_err_rad", "|e_O| [-]")]
    return _error_panels(logs, keys, path, "Fig. 4: end-effector pose error norms")


def fig5_lowlevel_errors(logs: dict, path: Path) -> Path:
    """Fig. 5: low-level error norms: vehicle position [m], attitude [rad], joints [rad]."""
    keys = [
        ("vehicle_pos_err_m", "vehicle position [m]"),
        ("vehicle_att_err_rad", "vehicle attitude [rad]"),
        ("joint_err_rad", "joints [rad]"),
    ]
    return _error_panels(logs, keys, path, "Fig. 5: low-level motion control error norms")


def _per_channel(logs: dict, key: str, laws: list[str], ylabel: str, path: Path, title: str):
    laws = [law for law in laws if law in logs]
    fig, axes = plt.subplots(len(laws), 1, figsize=(7, 2.8 * len(laws)), sharex=True)
    for ax, law in zip(np.atleast_1d(axes), laws, strict=True):
        a = logs[law]
        series = a[key]
        for i in range(series.shape[1]):
            ax.plot(a["t_s"], series[:, i], lw=0.7, label=f"{i + 1}")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{title} ({LABELS[law]})", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(ncol=series.shape[1], fontsize=7, loc="upper right")
    np.atleast_1d(axes)[-1].set_xlabel("time [s]")
    return _save(fig, path)


def fig6_thrusts(logs: dict, path: Path) -> Path:
    """Fig. 6: the eight rotor thrusts [N], adaptive and PID."""
    return _per_channel(
        logs, "rotor_forces_n", ["adaptive", "pid"], "thrust [N]", path, "Fig. 6: rotor thrusts"
    )


def fig7_torques(logs: dict, path: Path) -> Path:
    """Fig. 7: the six joint torques [N m], adaptive."""
    return _per_channel(
        logs, "joint_torques_nm", ["adaptive"], "torque [N m]", path, "Fig. 7: joint torques"
    )


def fig8_disturbance(logs: dict, path: Path) -> Path:
    """Fig. 8: the aerodynamic force of eq. (73) on the vehicle [N] (world axes), adaptive run."""
    law = "adaptive" if "adaptive" in logs else next(iter(logs))
    a = logs[law]
    fig, ax = plt.subplots(figsize=(7, 3))
    for i, axis in enumerate("xyz"):
        ax.plot(a["t_s"], a["disturbance_n"][:, i], lw=0.9, label=axis)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("force [N]")
    ax.set_title(f"Fig. 8: aerodynamic disturbance ({LABELS[law]})")
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(fig, path)


FIGURES = {
    "fig3_ee_path.png": fig3_paths,
    "fig4_ee_errors.png": fig4_ee_errors,
    "fig5_lowlevel_errors.png": fig5_lowlevel_errors,
    "fig6_rotor_thrusts.png": fig6_thrusts,
    "fig7_joint_torques.png": fig7_torques,
    "fig8_disturbance.png": fig8_disturbance,
}


def write_figures(logs: dict, out_dir: Path) -> list[Path]:
    """Write every figure into ``out_dir``; returns their paths."""
    return [fn(logs, out_dir / name) for name, fn in FIGURES.items()]
