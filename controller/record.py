"""The controller process's record of each control step and its counters.

The record is written as .npz (atomically: a reader, or a run whose controller was
SIGKILLed, finds the last complete checkpoint) and read back by `deploy.sitl`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from bridge.npz_file import save_npz_atomically
from controller.loop import LoopOutput


@dataclass
class ControllerRecord:
    """The controller's side of each control step (see `deploy.scenario.RunLog.record`)."""

    t_us: list[int] = field(default_factory=list)
    ref_p_W_m: list[np.ndarray] = field(default_factory=list)
    ref_R_WE: list[np.ndarray] = field(default_factory=list)
    xi_r: list[np.ndarray] = field(default_factory=list)
    delta_hat_norm: list[float] = field(default_factory=list)
    status: list[int] = field(default_factory=list)
    saturated: list[bool] = field(default_factory=list)
    payload_estimate_kg: list[float] = field(default_factory=list)

    def add(self, t_us: int, out: LoopOutput) -> None:
        """Append one step."""
        self.t_us.append(t_us)
        self.ref_p_W_m.append(out.ref.p_W_m)
        self.ref_R_WE.append(out.ref.R_WE)
        self.xi_r.append(out.xi_r)
        self.delta_hat_norm.append(out.delta_hat_norm)
        self.status.append(int(out.status))
        self.saturated.append(out.saturated)
        self.payload_estimate_kg.append(out.payload_estimate_kg)

    def save(self, path: str, counters: dict) -> None:
        """Write the record and the counters (JSON) to ``path`` (.npz), atomically."""
        n = len(self.t_us)
        save_npz_atomically(
            path,
            t_us=np.asarray(self.t_us, dtype=np.int64),
            ref_p_W_m=np.asarray(self.ref_p_W_m, dtype=float).reshape(n, 3),
            ref_R_WE=np.asarray(self.ref_R_WE, dtype=float).reshape(n, 3, 3),
            xi_r=np.asarray(self.xi_r, dtype=float).reshape(n, 12),
            delta_hat_norm=np.asarray(self.delta_hat_norm, dtype=float),
            status=np.asarray(self.status, dtype=np.int64),
            saturated=np.asarray(self.saturated, dtype=bool),
            payload_estimate_kg=np.asarray(self.payload_estimate_kg, dtype=float),
            counters=np.array(json.dumps(counters)),
        )


@dataclass
class ControllerCounters:
    """Counters of the controller process (monotonic)."""

    frames: int = 0  # ODOMETRY frames taken
    control_steps: int = 0
    answers: int = 0
    invalid_pose: int = 0  # rejected or non-finite ODOMETRY
    missing_joint_state: int = 0
    stale_frames: int = 0  # time_usec not after the previous frame's
    guard_steps: int = 0  # law status other than OK
    reanchors: int = 0  # estimate restarted from the pose after an outage
