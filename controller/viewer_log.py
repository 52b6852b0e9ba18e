"""The controller process's share of the Rerun recording (``amsitl controller --rerun``).

Per control step, after the frame is answered (`controller.node`): the desired
end-effector point, the errors of Figs 4-5 from the controller's own estimate
(the same definitions as ``amsitl reproduce``'s, which take the plant's truth:
`deploy.scenario.RunLog.record`, `controller.tracking_errors`), the adaptive
norm, the law's status and saturation. Every 10 ms of simulated time
(`bridge.rerun_state`): the commander's state (armed, mode, mission state,
items reached, failsafe) and the process's counters; at once: every line the
process prints, each change of the commander's state in words, and every
STATUSTEXT the vehicle sends. The plant draws the robot and logs the truth.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from controller.tracking_errors import lowlevel_error_norms

_NAN3 = np.full(3, math.nan)
_NAN3.flags.writeable = False

#: The controller's counters as series (`controller.node.ControllerCounters` + the arm link).
HEALTH_NAMES = (
    "stale_frames",
    "missing_joint_state",
    "invalid_pose",
    "guard_steps",
    "reanchors",
    "arm_rejects",
)


class ControllerViewerLog:
    """Open the recorder for the controller's share and log to it.

    Parameters
    ----------
    spec : the ``--rerun`` sink spec of the run (`bridge.rerun_sink`); this process
        opens its own share of it (`bridge.rerun_sink.SinkSpec.for_process`).
    recording_id : the run's (None: a fresh one).
    counters : the process's `controller.node.ControllerCounters` (read, never written).
    link : () -> the arm link (`bridge.zenoh_link.ArmLink`) or None while there is none.
    """

    def __init__(
        self, spec: str, *, recording_id: str | None, counters, link: Callable[[], object]
    ) -> None:
        from bridge import rerun_state as state
        from bridge.rerun_log import RunRecorder, new_recording_id
        from bridge.rerun_sink import parse_sink

        self._state = state
        self.recorder = RunRecorder(
            sink=parse_sink(spec).for_process("controller"),
            recording_id=recording_id or new_recording_id(),
            desc=None,
            vehicle_panels=True,
        )
        self._counters, self._link = counters, link
        self.recorder.state.add_probe(state.HEALTH_CONTROLLER, HEALTH_NAMES, self._health)

    def _health(self) -> tuple[int, ...]:
        c, link = self._counters, self._link()
        rejects = link.stats().rejected_total if link is not None else 0
        return (*(getattr(c, name) for name in HEALTH_NAMES[:-1]), rejects)

    def watch_vehicle(self, vehicle) -> None:
        """Log the endpoint's state changes and STATUSTEXTs (`bridge.rerun_state.VehicleWatch`)."""
        watch = self._state.VehicleWatch(
            self.recorder.state, status=vehicle.status, reached=lambda: vehicle.commander.reached
        )
        vehicle.on_note = watch.on_note

    def path(self, trajectory, *, t0: float = 0.0) -> None:
        """The desired end-effector path from ``t0`` to the trajectory's end, static."""
        ts = np.linspace(t0, trajectory.total_duration_s, 600)
        self.recorder.log_desired_path(np.array([trajectory.at(float(s)).p_W_m for s in ts]))

    def step(self, t_s: float, out, xi: np.ndarray, ee_pos_err_m: float, ee_ori_err_rad: float):
        """One control step: ``out`` a `controller.loop.LoopOutput`, ``xi`` (12,) the estimate."""
        e_p, e_att, e_q = lowlevel_error_norms(out.xi_r, xi)
        self.recorder.log_step(
            t_s=t_s,
            p_e=_NAN3,  # the plant draws the end-effector; this row carries p_e_d
            p_e_d=out.ref.p_W_m,
            ee_pos_err_m=ee_pos_err_m,
            ee_ori_err_rad=ee_ori_err_rad,
            vehicle_pos_err_m=e_p,
            vehicle_att_err_rad=e_att,
            joint_err_rad=e_q,
            delta_hat_norm=out.delta_hat_norm,
            status=int(out.status),
            saturated=out.saturated,
        )

    def tick(self, t_s: float) -> None:
        """A frame without a control step (disarmed): the state series go on."""
        self.recorder.tick(t_s)

    def say(self, t_s: float, text: str) -> None:
        """A line the process printed, at simulated time ``t_s``."""
        self.recorder.log_text(t_s, self._state.EVENTS_CONTROLLER, text)

    def close(self) -> None:
        self.recorder.close()
