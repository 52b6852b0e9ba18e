"""The plant's ground-truth record of a run (``amsitl plant --record``), for the launcher."""

from __future__ import annotations

import json

import numpy as np

from bridge.npz_file import save_npz_atomically

#: Wall time between checkpoints of the truth record [s].
RECORD_CHECKPOINT_S = 1.0


class TruthRecord:
    """The ground truth of each simulated frame, for the launcher's results (no I/O but `save`).

    One row per frame advanced: the frame time [us], the true configuration xi
    (12,) at that time, the controls applied over the frame (14,: rotor thrusts
    [N] after MuJoCo's clipping, joint torques [N m]) and the aerodynamic force
    of eq. (73) (3,) [N] in the frame's last physics step. These are the plant
    side of `deploy.scenario.RunLog.record`; the controller logs the other side.
    """

    def __init__(self) -> None:
        self.t_us: list[int] = []
        self.xi: list[np.ndarray] = []
        self.applied: list[np.ndarray] = []
        self.disturbance_n: list[np.ndarray] = []

    def add(self, t_us: int, xi: np.ndarray, applied: np.ndarray, disturbance_n: np.ndarray):
        """Append one frame (arrays are copied by the caller)."""
        self.t_us.append(t_us)
        self.xi.append(xi)
        self.applied.append(applied)
        self.disturbance_n.append(disturbance_n)

    def save(self, path: str, health: dict) -> None:
        """Write the record and the health counters (JSON) to ``path`` (.npz), atomically."""
        n = len(self.t_us)
        save_npz_atomically(
            path,
            t_us=np.asarray(self.t_us, dtype=np.int64),
            xi=np.asarray(self.xi, dtype=float).reshape(n, 12),
            applied=np.asarray(self.applied, dtype=float).reshape(n, 14),
            disturbance_n=np.asarray(self.disturbance_n, dtype=float).reshape(n, 3),
            health=np.array(json.dumps(health)),
        )
