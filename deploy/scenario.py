"""The paper's case study (Sec. 6) as a typed scenario, and its in-process run.

Plant at 1 kHz, controller at 200 Hz with zero-order hold, measurement noise on
the pose feed, rates from the configured estimator (controller/observer.py), the
helix reference. The control logic is `controller.loop.ControlLoop`, the same
object the controller process runs; with ``wire_float32`` (default) the run
also models the MAVLink wire, so `amsitl sitl` in strict lockstep gives the
same series for the same seed (tests/system/test_sitl.py).
Everything runs in one process, deterministically for a seed.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

import controller.loop
from bridge.geometry import orientation_error, rotation_from_ypr, ypr_from_rotation
from bridge.robot_description import RobotDescription
from controller.gains_file import load_gains
from controller.loop import ControlLoop
from controller.model import RobotModel
from controller.tracking_errors import lowlevel_error_norms
from mission.trajectory import EndEffectorTrajectory, HelixTrajectory
from plant.disturbances import DisturbanceConfig
from plant.guards import CrashDetector, physics_fault
from plant.mjcf import DEFAULT_INTEGRATOR, Payload, check_integrator
from plant.physics import MeasurementNoise, Plant, PoseFeedNoise


def case_study_helix(robot: RobotModel) -> HelixTrajectory:
    """The paper's helix (Sec. 6) from the end-effector pose at the initial hover."""
    p0, R0 = robot.end_effector_pose(robot.desc.initial_xi())
    return HelixTrajectory(p0_W_m=p0, R0_WE=R0)


@dataclass(frozen=True)
class Scenario:
    """Scenario settings; defaults are the paper's Sec. 6 (see docs/assumptions.md)."""

    seed: int = 0
    duration_s: float | None = None  # None: the trajectory's (60 s)
    physics_rate_hz: float = 1000.0
    control_rate_hz: float = 200.0
    noise: MeasurementNoise | None = field(default_factory=MeasurementNoise)
    disturbances: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    true_velocities: bool = False  # feed the law the true dxi instead of the filtered one (tests)
    # Model the MAVLink wire of the processes: the pose through ODOMETRY's float32
    # fields and the motor commands u as float32 (what `amsitl sitl` does exactly).
    wire_float32: bool = True
    rotor_failure: RotorFailure | None = None  # a motor failure (tests of issue 7); None: none
    # The pose feed off over [start, end) [s]: position and attitude NaN, as the plant's
    # pose feed (unit 6) OFF sends them; the joints stay measured. None: never.
    pose_outage_s: tuple[float, float] | None = None
    # MuJoCo's integrator (plant.mjcf.INTEGRATORS): the default integrates eq. (74)
    # implicitly; "RK4" for reference runs (docs/assumptions.md, "Integrator").
    integrator: str = DEFAULT_INTEGRATOR
    # An unmodelled point mass on the last link, in the plant only (`plant.mjcf.Payload`):
    # mass [kg], offset from the end-effector origin along the end-effector axes [m].
    payload_kg: float = 0.0
    payload_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # The end-effector reference (`mission.trajectory`); None: the paper's helix.
    trajectory: EndEffectorTrajectory | None = None

    def __post_init__(self) -> None:
        check_integrator(self.integrator)


@dataclass(frozen=True)
class RotorFailure:
    """One rotor failed from ``t_s`` [s] on (the plant's MAV_CMD_INJECT_FAILURE motor OFF or STUCK).

    ``stuck_n``: None, the rotor is off (thrusts 0 N); a thrust [N], it is stuck
    there, whatever it is told. ``known``: the controller is told at once (the
    thrust too) and allocates around the rotor (``CA_FAILURE_MODE`` 1,
    `controller.loop.ControlLoop.set_failed_rotors`); False: it goes on commanding it
    (``CA_FAILURE_MODE`` 0).
    """

    t_s: float
    rotor: int  # 0-7
    known: bool = True
    stuck_n: float | None = None

    @property
    def thrust_n(self) -> float:
        """What the rotor thrusts from ``t_s`` on [N]."""
        return 0.0 if self.stuck_n is None else self.stuck_n


@dataclass(frozen=True)
class Outcome:
    """How a run ended.

    ``kind``: "ok" (flown to the end), "diverged" (the physics guard,
    `plant.guards.physics_fault`, tripped: a MuJoCo warning or reset, a
    non-finite or physically absurd state) or "crashed" (`plant.guards.CrashDetector`,
    the SITL plant's own: the vehicle hit the floor faster than 2 m/s or tilted past
    90 deg; what flies on after that is a wreck, not a figure). ``t_s``: the simulated
    time the run stopped at [s] (the end of the control period the fault was seen in;
    None when ok). ``reason``: the guard's words.
    """

    kind: str  # "ok" | "diverged" | "crashed"
    t_s: float | None = None
    reason: str = ""


OUTCOME_OK = Outcome("ok")


@dataclass
class RunLog:
    """Per-control-step time series (N samples at the control rate), and how the run ended.

    ``outcome`` and ``flown_s`` are not series: ``arrays()`` and ``row()`` leave
    them out. A diverged run's series stop before the frame it diverged in, so
    they hold only what was flown; ``flown_s`` is the simulated time they cover
    (None: not known, `metrics` infers it from the samples).
    """

    t_s: list = field(default_factory=list)
    xi: list = field(default_factory=list)  # true configuration (12,)
    p_e: list = field(default_factory=list)
    p_e_d: list = field(default_factory=list)
    ee_pos_err_m: list = field(default_factory=list)
    ee_ori_err_rad: list = field(default_factory=list)
    vehicle_pos_err_m: list = field(default_factory=list)
    vehicle_att_err_rad: list = field(default_factory=list)
    joint_err_rad: list = field(default_factory=list)
    rotor_forces_n: list = field(default_factory=list)
    joint_torques_nm: list = field(default_factory=list)
    disturbance_n: list = field(default_factory=list)
    delta_hat_norm: list = field(default_factory=list)
    status: list = field(default_factory=list)
    saturated: list = field(default_factory=list)
    outcome: Outcome = OUTCOME_OK
    flown_s: float | None = None
    # The estimator's payload-mass estimate at the last step logged [kg] (`controller.payload`;
    # 0 without the estimate); None when no step was logged, or a SITL controller's log
    # predates it.
    payload_estimate_kg: float | None = None

    def record(
        self,
        robot: RobotModel,
        *,
        t_s: float,
        ref_p_W_m: np.ndarray,
        ref_R_WE: np.ndarray,
        xi_r: np.ndarray,
        delta_hat_norm: float,
        status: int,
        saturated: bool,
        xi_true: np.ndarray,
        applied: np.ndarray,
        disturbance_n: np.ndarray,
    ) -> None:
        """Append one control step: the controller's side and the plant's truth over it.

        The in-process run and `deploy.sitl_results.merge_records` both build the log
        with this, so the two logs are computed alike.

        Parameters
        ----------
        robot : the model giving the true end-effector pose of ``xi_true``.
        t_s : time of the step [s].
        ref_p_W_m, ref_R_WE : (3,), (3, 3) the end-effector reference at t_s.
        xi_r : (12,) the law's configuration reference.
        delta_hat_norm, status, saturated : the law's adaptive norm, status, saturation flag.
        xi_true : (12,) true configuration at t_s.
        applied : (14,) controls the plant applied over the step (rotors [N], joints [N m]).
        disturbance_n : (3,) aerodynamic force of eq. (73) in the step's last physics step [N].
        """
        p_e, R_e = robot.end_effector_pose(xi_true)
        self.t_s.append(t_s)
        self.xi.append(xi_true.copy())
        self.p_e.append(p_e)
        self.p_e_d.append(ref_p_W_m)
        self.ee_pos_err_m.append(float(np.linalg.norm(ref_p_W_m - p_e)))
        self.ee_ori_err_rad.append(float(np.linalg.norm(orientation_error(R_e, ref_R_WE))))
        e_p, e_att, e_q = lowlevel_error_norms(xi_r, xi_true)
        self.vehicle_pos_err_m.append(e_p)
        self.vehicle_att_err_rad.append(e_att)
        self.joint_err_rad.append(e_q)
        self.rotor_forces_n.append(applied[:8])
        self.joint_torques_nm.append(applied[8:])
        self.disturbance_n.append(disturbance_n)
        self.delta_hat_norm.append(delta_hat_norm)
        self.status.append(int(status))
        self.saturated.append(saturated)

    def row(self, i: int) -> dict:
        """Step i as keyword arguments of `bridge.rerun_log.RunRecorder.log_step`."""
        return {k: getattr(self, k)[i] for k in SERIES}

    def arrays(self) -> dict[str, np.ndarray]:
        """The series as numpy arrays (``outcome`` and ``flown_s`` are not series)."""
        return {k: np.asarray(getattr(self, k)) for k in SERIES}


#: The per-step series of a `RunLog`, in order.
SERIES = tuple(
    f.name for f in fields(RunLog) if f.name not in ("outcome", "flown_s", "payload_estimate_kg")
)


class PoseWire:
    """The pose feed through the MAVLink link, as the processes carry it.

    The plant encodes ODOMETRY (`plant.node.pose_feed_message`: float32 NED
    position and FRD->NED quaternion), the bytes are packed and parsed with the
    link's own codec, and the controller decodes them
    (`controller.node.xi_from_pose_message`). The joint positions travel as
    float64 on Zenoh and are exact.

    Calling it applies only the wire's float32 rounding
    (`bridge.hil.odometry_pose_round_trip`), which gives the same bits as
    `through_codec`, the processes' whole chain, at a quarter of the cost.
    """

    def __init__(self, noise: MeasurementNoise | None) -> None:
        # Imported here: a run without the wire does not load pymavlink (bridge.hil does).
        from bridge.pose_feed import odometry_pose_round_trip

        self.noise = noise
        self._round_trip = odometry_pose_round_trip

    def __call__(self, t_us: int, xi_meas: np.ndarray) -> np.ndarray:
        """What the controller reads (12,) of the plant's noisy pose xi_meas (12,).

        ``t_us`` is the frame time the message carries; it does not change the pose.
        """
        p_W, R_WB = self._round_trip(xi_meas[0:3], rotation_from_ypr(xi_meas[3:6]))
        xi = xi_meas.copy()
        xi[0:3] = p_W
        xi[3:6] = ypr_from_rotation(R_WB)
        return xi

    def through_codec(self, t_us: int, xi_meas: np.ndarray) -> np.ndarray:
        """`__call__` the processes' way: the message built, packed, parsed and decoded."""
        # The two process shells' codecs.
        from bridge.mavlink_stream import HilDecoder, HilEncoder
        from bridge.pose_feed import pose_feed_message, xi_from_pose_message

        data = HilEncoder().pack(pose_feed_message(t_us, xi_meas, self.noise))
        (msg,) = HilDecoder().feed(data)
        return xi_from_pose_message(msg, xi_meas[6:12])


def case_study_start_pose(desc: RobotDescription | None = None) -> tuple[np.ndarray, np.ndarray]:
    """End-effector pose (p (3,) [m], R (3, 3)) at the case study's initial hover.

    The configuration is ``desc.initial_xi()`` (``bridge/robot.toml``), the pose its
    forward kinematics (eq. 2, 4): where the paper's helix and ``mission fly helix`` start.
    """
    desc = desc or RobotDescription.load()
    return RobotModel(desc).end_effector_pose(desc.initial_xi())


def control_steps(duration_s: float, period_us: int) -> int:
    """Control steps of a run: frames the plant advances before t >= duration (ceil)."""
    return -(-round(duration_s * 1e6) // period_us)


def run_in_process(
    law_name: str, scenario: Scenario = Scenario(), *, desc=None, config=None, recorder=None
) -> RunLog:
    """Fly the helix with one law, plant and controller in this process.

    Step k happens at t_k = k * control period (t_us integer, as the frames'
    time_usec): the true state is sampled, the pose feed's noise added
    (`plant.physics.PoseFeedNoise`, the plant process's draws), the loop run,
    its commands held over the next ``physics_rate / control_rate`` physics steps.
    ``recorder`` (a `bridge.rerun_log.RunRecorder`) gets every logged step live;
    it only reads copies, so the results are the same with or without it.

    After every control step the plant process's physics guard
    (`plant.failures.physics_fault`) judges the state; if it trips, the run
    stops there: ``log.outcome`` is ``diverged`` with the time and the reason,
    and the series end before the step that diverged (what was flown).
    """
    desc = desc or RobotDescription.load()
    config = config or load_gains()
    if scenario.control_rate_hz != config.control_rate_hz:
        raise ValueError(
            f"scenario control rate {scenario.control_rate_hz} Hz differs from the gains' "
            f"{config.control_rate_hz} Hz"
        )
    robot = RobotModel(desc)
    payload = (
        Payload(scenario.payload_kg, scenario.payload_offset_m) if scenario.payload_kg else None
    )
    plant = Plant(
        desc,
        disturbances=scenario.disturbances,
        timestep_s=1.0 / scenario.physics_rate_hz,
        integrator=scenario.integrator,
        payload=payload,
    )
    steps_per_control = round(scenario.physics_rate_hz / scenario.control_rate_hz)
    loop = ControlLoop(
        law_name,
        robot=robot,
        config=config,
        trajectory=scenario.trajectory or case_study_helix(robot),
        float32_motor_commands=scenario.wire_float32,
    )
    duration = (
        loop.trajectory.total_duration_s if scenario.duration_s is None else scenario.duration_s
    )
    noise = PoseFeedNoise(scenario.noise, scenario.seed)
    wire = PoseWire(scenario.noise) if scenario.wire_float32 else None
    outage = scenario.pose_outage_s
    log = RunLog()
    crash = CrashDetector(plant.model)
    steps = control_steps(duration, loop.period_us)
    period_s = controller.loop.sim_time_s(loop.period_us)  # flown_s = steps x this, as metrics'
    for k in range(steps):
        t_us = k * loop.period_us
        t = controller.loop.sim_time_s(t_us)
        xi_true = plant.xi()
        xi_meas = noise.sample(xi_true)
        if wire is not None:
            xi_meas = wire(t_us, xi_meas)
        if outage is not None and outage[0] <= t < outage[1]:
            xi_meas = xi_meas.copy()  # after the draws: the noise stream stays aligned
            xi_meas[0:6] = np.nan
        true_rates = plant.xi_dot() if scenario.true_velocities else None
        fault = scenario.rotor_failure
        failed = fault is not None and t >= fault.t_s
        if failed and fault.known and not loop.allocation.failed_rotors:
            loop.set_failed_rotors({fault.rotor: fault.thrust_n})
        out = loop.step(t, xi_meas, true_rates=true_rates)
        if out is not None and out.applied:
            forces = out.rotor_forces_n
            if failed:  # the failed rotor thrusts what it is stuck at, whatever it is told
                forces = forces.copy()
                forces[fault.rotor] = fault.thrust_n
            plant.set_controls(forces, out.joint_torques_nm)
        applied = plant.applied_controls()
        plant.step(steps_per_control)
        why = physics_fault(plant.data)
        kind = "diverged"
        if why is None and (wreck := crash.update(plant.data, t_us + loop.period_us)) is not None:
            why, kind = wreck.reason, "crashed"
        if why is not None:
            t_end = controller.loop.sim_time_s(t_us + loop.period_us)
            log.outcome = Outcome(kind, t_s=t_end, reason=why)
            log.flown_s = k * period_s
            return log
        if out is not None:
            log.record(
                robot,
                t_s=t,
                ref_p_W_m=out.ref.p_W_m,
                ref_R_WE=out.ref.R_WE,
                xi_r=out.xi_r,
                delta_hat_norm=out.delta_hat_norm,
                status=int(out.status),
                saturated=out.saturated,
                xi_true=xi_true,
                applied=applied,
                disturbance_n=plant.disturbance_W[0:3].copy(),
            )
            log.payload_estimate_kg = out.payload_estimate_kg
            if recorder is not None:
                recorder.log_step(**log.row(-1))
    log.flown_s = steps * period_s
    return log


def _flown_s(log: RunLog, t_s: np.ndarray) -> float:
    """Simulated time a log covers [s]: its own ``flown_s``, else samples x their spacing."""
    if log.flown_s is not None:
        return float(log.flown_s)
    return float(len(t_s) * (t_s[1] - t_s[0])) if len(t_s) >= 2 else 0.0


def final_rest_start(p_ref_W_m: np.ndarray) -> int | None:
    """Index of the first sample of the final hover: the first after the reference
    position's last change (N, 3) -> int; None if the reference still moves at the end."""
    p = np.asarray(p_ref_W_m)
    if len(p) < 2:
        return None
    moving = np.flatnonzero(np.any(p[1:] != p[:-1], axis=1))
    start = int(moving[-1]) + 1 if moving.size else 0
    return start if start < len(p) - 1 else None


def metrics(log: RunLog, *, t_w_s: float = 20.0) -> dict:
    """The figures of `amsitl reproduce` (results.json) from one run's log.

    Defined on any log, also a short or empty one (a run that diverged early):
    a figure over no samples is None (e.g. the peaks after ``t_w_s`` of a run
    that ended before it). ``outcome`` says how the run ended, ``flown_s`` what
    simulated time the figures cover. ``ee_pos_err_final_hover_mean_m`` is the mean
    end-effector error once the reference has come to rest for good (`final_rest_start`:
    the paper's last 5 s), what an unmodelled payload leaves when nothing learns it; None
    unless the run flew to its end and its reference rests there. ``payload_estimate_kg``
    is the estimator's payload mass at the end (`controller.payload`).
    """
    a = log.arrays()
    rest = final_rest_start(a["p_e_d"]) if log.outcome.kind == "ok" else None
    after = a["t_s"] >= t_w_s
    n = len(a["t_s"])

    def rms(x):
        return float(np.sqrt(np.mean(np.square(x)))) if n else None

    def peak(x, where=None):
        x = x if where is None else x[where]
        return float(np.max(x)) if len(x) else None

    return {
        "outcome": {
            "kind": log.outcome.kind,
            "t_s": log.outcome.t_s,
            "reason": log.outcome.reason,
        },
        "flown_s": _flown_s(log, a["t_s"]),
        "ee_pos_err_peak_after_20s_m": peak(a["ee_pos_err_m"], after),
        "ee_pos_err_rms_m": rms(a["ee_pos_err_m"]),
        "ee_ori_err_peak_after_20s_rad": peak(a["ee_ori_err_rad"], after),
        "ee_ori_err_rms_rad": rms(a["ee_ori_err_rad"]),
        "lowlevel_rms": {
            "vehicle_position_m": rms(a["vehicle_pos_err_m"]),
            "vehicle_attitude_rad": rms(a["vehicle_att_err_rad"]),
            "joints_rad": rms(a["joint_err_rad"]),
        },
        "thrust_min_n": float(np.min(a["rotor_forces_n"])) if n else None,
        "thrust_max_n": peak(a["rotor_forces_n"]),
        "torque_max_nm": peak(np.abs(a["joint_torques_nm"])),
        "disturbance_peak_n": dict(
            zip("xyz", np.max(np.abs(a["disturbance_n"]), axis=0).tolist(), strict=True)
        )
        if n
        else {"x": None, "y": None, "z": None},
        "saturated_steps": int(np.sum(a["saturated"])),
        "guard_steps": int(np.sum(a["status"] != 0)),
        "control_steps": n,
        "ee_pos_err_max_m": peak(a["ee_pos_err_m"]),
        "ee_pos_err_final_hover_mean_m": (
            None if rest is None else float(np.mean(a["ee_pos_err_m"][rest:]))
        ),
        "payload_estimate_kg": log.payload_estimate_kg,
    }
