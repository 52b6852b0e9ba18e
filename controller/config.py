"""Typed controller configuration (Tables III-IV): the gains and their validation.

The laws import these types; reading a file is `controller.gains_file`'s (so that the laws
and the control loop import no file I/O: the import-linter contract ``laws-no-files``).

Every gain a vehicle parameter exposes says so in its field's metadata (`Param`:
the PX4-style name, the unit, the bounds, a description); a nested section says
its name prefix (`ParamGroup`). `controller.autopilot.parameters` generates the
parameter table from these, so a gain is declared once, here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from controller.clik import ClikGains
from controller.payload import PayloadEstimateGains

#: Metadata keys of a field exposed as parameters (`Param`) or holding a section (`ParamGroup`).
PARAM = "param"
PARAM_GROUP = "param_group"
_XYZ = ("X", "Y", "Z")
_YPR = ("PSI", "THE", "PHI")
_SIX = tuple(str(i) for i in range(1, 7))
_TWELVE = tuple(str(i) for i in range(1, 13))


@dataclass(frozen=True)
class Param:
    """How a configuration value becomes vehicle parameters (a float each).

    Attributes
    ----------
    name : the name after the section's prefix; ``{}`` stands for the element's
        suffix when the value is an array (``"KPP_{}"`` -> ``MB_KPP_X`` ...).
    unit : unit of the value ("" for dimensionless).
    description : one line (an array element's gets ``[suffix]`` appended).
    suffixes : one parameter per element, named with these; () for a scalar.
    below, above : bounds [value / below, value * above] (``below`` inf: from 0); a
        value of 0 gets [0, 1]. The sanity envelope of a gain; the configuration's
        own checks (`ControllerConfig.from_dict`) are stricter where they need to be.
    """

    name: str
    unit: str
    description: str
    suffixes: tuple[str, ...] = ()
    below: float = 100.0
    above: float = 10.0


@dataclass(frozen=True)
class ParamGroup:
    """A nested section whose parameters are named ``<prefix>_<name>``.

    ``fields``: the `Param` of each field of the section's class when that class
    declares none itself (`controller.clik.ClikGains`, shared by both laws).
    """

    prefix: str
    fields: Mapping[str, Param] = field(default_factory=dict)


def param(
    name: str,
    unit: str,
    description: str,
    suffixes: tuple[str, ...] = (),
    *,
    allow_zero: bool = False,
) -> dict:
    """Field metadata of a gain exposed as parameters (``allow_zero``: bounds from 0)."""
    below = math.inf if allow_zero else 100.0
    return {PARAM: Param(name, unit, description, suffixes, below=below)}


def group(prefix: str, fields: Mapping[str, Param] | None = None) -> dict:
    """Field metadata of a nested section whose parameters are prefixed ``prefix``."""
    return {PARAM_GROUP: ParamGroup(prefix, dict(fields or {}))}


#: The CLIK gains of eq. (19) each law has (`controller.clik.ClikGains` fields).
CLIK_PARAMS = {
    "K_p": Param("KP_{}", "1/s^2", "CLIK K_p (eq. 19)", _SIX),
    "K_v": Param("KV_{}", "1/s", "CLIK K_v (eq. 19)", _SIX),
    "k_N": Param("KN", "1/s", "CLIK null-space damping k_N (eq. 19)"),
}


class GainsError(ValueError):
    """A gains file is missing a value or holds an invalid one."""


def _diag(raw: dict, key: str, n: int, *, allow_zero: bool = False) -> np.ndarray:
    a = np.asarray(raw[key], dtype=float)
    if (
        a.shape != (n,)
        or not np.all(np.isfinite(a))
        or np.any(a < 0)
        or (not allow_zero and np.any(a == 0))
    ):
        raise GainsError(
            f"{key} must be {n} finite {'non-negative' if allow_zero else 'positive'} numbers, got {raw[key]!r}"
        )
    return a


def _scalar(raw: dict, key: str, *, allow_zero: bool = False) -> float:
    v = float(raw[key])
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise GainsError(
            f"{key} must be a {'non-negative' if allow_zero else 'positive'} number, got {raw[key]!r}"
        )
    return v


def _flag(raw: dict, key: str, default: bool | None = None) -> bool:
    """raw[key] (or ``default`` if absent and given), which must be a TOML boolean."""
    value = raw[key] if default is None else raw.get(key, default)
    if not isinstance(value, bool):
        raise GainsError(f"{key} must be true or false, got {value!r}")
    return value


def _clik(raw: dict) -> ClikGains:
    return ClikGains(
        K_p=_diag(raw, "K_p", 6),
        K_v=_diag(raw, "K_v", 6),
        k_N=_scalar(raw, "k_N"),
        damping=_scalar(raw, "damping", allow_zero=True),
        attitude_feedthrough=_flag(raw, "attitude_feedthrough"),
        rates_from_reference=_flag(raw, "rates_from_reference", False),
        tilt_compensation_damping=(
            _scalar(raw, "tilt_compensation_damping", allow_zero=True)
            if "tilt_compensation_damping" in raw
            else 0.0
        ),
        vehicle_error_compensation=_flag(raw, "vehicle_error_compensation", False),
        tilt_from_reference=_flag(raw, "tilt_from_reference", False),
        posture_gain=(
            _scalar(raw, "posture_gain", allow_zero=True) if "posture_gain" in raw else 0.0
        ),
        joint_load_gain=(
            _scalar(raw, "joint_load_gain", allow_zero=True) if "joint_load_gain" in raw else 0.0
        ),
        posture_deadband_rad=(
            _scalar(raw, "posture_deadband_rad", allow_zero=True)
            if "posture_deadband_rad" in raw
            else 0.0
        ),
        joint_load_threshold=(
            _scalar(raw, "joint_load_threshold", allow_zero=True)
            if "joint_load_threshold" in raw
            else 0.0
        ),
    )


@dataclass(frozen=True)
class ModelBasedGains:
    """Table III inner/outer-loop gains (eq. 23-25, 31-32) and the Remark 3.2 guards."""

    K_pP: np.ndarray = field(metadata=param("KPP_{}", "1/s^2", "position K_p,P (eq. 23)", _XYZ))
    K_pV: np.ndarray = field(metadata=param("KPV_{}", "1/s", "position K_p,V (eq. 23)", _XYZ))
    K_qP: np.ndarray = field(metadata=param("KQP_{}", "1/s^2", "joint K_q,P (eq. 25)", _SIX))
    K_qV: np.ndarray = field(metadata=param("KQV_{}", "1/s", "joint K_q,V (eq. 25)", _SIX))
    # [k_psi,P, k_theta,P, k_phi,P]
    K_phiP: np.ndarray = field(metadata=param("K{}_P", "1/s^2", "attitude k_P (eq. 24, 31)", _YPR))
    K_phiV: np.ndarray = field(metadata=param("K{}_V", "1/s", "attitude k_V (eq. 24, 32)", _YPR))
    compensate_coriolis: bool
    min_thrust_fraction: float
    max_tilt_rad: float
    differentiator_window: int
    differentiator_order: int
    clik: ClikGains = field(metadata=group("CLIK", CLIK_PARAMS))
    reference_filter: str = "taylor"  # "taylor" (ref. [36]) | "command" (2nd-order command filter)
    command_filter_omega_rad_s: float = 30.0
    allocation: str = "clip"  # "clip" | "yaw_last" (keep thrust, then roll/pitch, then yaw)
    # > 0: the observer's unmodelled acceleration of the vehicle position, low-passed with this
    # time constant [s], fed forward into eq. (26) (a disturbance observer); 0: off.
    disturbance_feedforward_tau_s: float = 0.0
    # "full": eq. (26) and (33) as printed, the vehicle rows of M alpha with the joint rows'
    # whole alpha; "position": without the joint loop's rate feedback; "none": their
    # reference acceleration only (departure 15).
    joint_feedback_in_vehicle_rows: str = "full"


@dataclass(frozen=True)
class AdaptiveGains:
    """Eq. (47)/(56) and the RBF network of eq. (44)."""

    beta: float = field(metadata=param("BETA", "", "adaptation gain beta (eq. 47)"))
    # (12,) diagonal of the velocity block of Q
    Q_velocity: np.ndarray = field(
        metadata=param("Q_{}", "", "velocity block of Q (eq. 47)", _TWELVE, allow_zero=True)
    )
    input_indices: np.ndarray
    grid_min: np.ndarray
    grid_max: np.ndarray
    grid_count: np.ndarray
    width: float
    include_bias: bool
    rho: float = field(metadata=param("RHO", "", "projection radius rho (eq. 56)"))
    # (12,) diagonal of the cross block Q12 = Q21 of Q (eq. 47, 52); 0 = Table III's Q.
    Q_cross: np.ndarray = field(
        default_factory=lambda: np.zeros(12),
        metadata=param("QC_{}", "", "cross block Q12 of Q (eq. 47, 52)", _TWELVE, allow_zero=True),
    )
    # (12,) diagonal of the composite prediction-error weight Gamma_p (controller/adaptive.py);
    # 0 = eq. (47) alone.
    prediction_gain: np.ndarray = field(default_factory=lambda: np.zeros(12))


@dataclass(frozen=True)
class PidGains:
    """Table IV: eq. (37)-(40) and the PID's CLIK."""

    K_pP: np.ndarray = field(metadata=param("KPP_{}", "N/m", "position K_p,P (eq. 37)", _XYZ))
    K_pD: np.ndarray = field(metadata=param("KPD_{}", "N s/m", "position K_p,D (eq. 37)", _XYZ))
    K_pI: np.ndarray = field(metadata=param("KPI_{}", "N/(m s)", "position K_p,I (eq. 37)", _XYZ))
    K_phiP_PI: np.ndarray = field(
        metadata=param("ATT_PPI_{}", "1/s", "attitude PI K_phi,P (eq. 38)", _YPR)
    )
    K_phiI_PI: np.ndarray = field(
        metadata=param("ATT_IPI_{}", "1/s^2", "attitude PI K_phi,I (eq. 38)", _YPR)
    )
    K_phiP_PID: np.ndarray = field(
        metadata=param("ATT_P_{}", "N m/rad", "attitude PID K_phi,P (eq. 39)", _YPR)
    )
    K_phiD_PID: np.ndarray = field(
        metadata=param("ATT_D_{}", "N m s/rad", "attitude PID K_phi,D (eq. 39)", _YPR)
    )
    K_phiI_PID: np.ndarray = field(
        metadata=param("ATT_I_{}", "N m/(rad s)", "attitude PID K_phi,I (eq. 39)", _YPR)
    )
    K_qP: np.ndarray = field(metadata=param("KQP_{}", "N m/rad", "joint K_q,P (eq. 40)", _SIX))
    K_qD: np.ndarray = field(metadata=param("KQD_{}", "N m s/rad", "joint K_q,D (eq. 40)", _SIX))
    K_qI: np.ndarray = field(metadata=param("KQI_{}", "N m/(rad s)", "joint K_q,I (eq. 40)", _SIX))
    clik: ClikGains = field(metadata=group("CLIK", CLIK_PARAMS))
    # First-order low-pass on the attitude rates the loop of eq. (39) uses [s]; 0: none
    # (Table IV). Not in the paper: docs/assumptions.md, "PID baseline".
    rate_filter_tau_s: float = 0.0
    # Where the PID's joint rates come from: "estimator" (the [measurement] estimator's, as
    # the other laws) or "first_order" (the paper's filter on the measured joint angles,
    # model-free: the observer's nominal arm model turns an unmodelled payload into a
    # joint-rate bias; docs/assumptions.md, "PID baseline").
    joint_rates: str = "estimator"
    # Conditional integration: an integrator of eq. (37)-(40) holds while its channel is
    # saturated and its error would push further into the saturation. False: Table IV's PID.
    anti_windup: bool = False


@dataclass(frozen=True)
class ControllerConfig:
    """Everything a law needs besides the robot model."""

    velocity_filter_tau_s: float
    control_rate_hz: float
    estimator: str  # "first_order" (the paper's filter) | "observer" (controller/observer.py)
    observer_bandwidth_rad_s: float
    model_based: ModelBasedGains = field(metadata=group("MB"))
    adaptive: AdaptiveGains = field(metadata=group("AD"))
    pid: PidGains = field(metadata=group("PID"))
    # (6,) the observer's pole magnitudes on the joint coordinates [rad/s]; None = the
    # vehicle's (issue 14: the nominal arm model under an unmodelled payload).
    observer_joint_bandwidth_rad_s: np.ndarray | None = None
    # The observer's on-line payload-mass estimate (controller/payload.py); rate 0 = none.
    payload_estimate: PayloadEstimateGains = field(default_factory=PayloadEstimateGains)

    @property
    def dt_s(self) -> float:
        """Control period [s]."""
        return 1.0 / self.control_rate_hz

    @classmethod
    def from_dict(cls, raw: dict, *, source: str = "gains") -> ControllerConfig:
        """Validate the tables of a gains file already parsed (``raw``: its TOML as a dict)."""
        try:
            mb, ad, pid = raw["model_based"], raw["adaptive"], raw["pid"]
            meas = raw["measurement"]
            model_based = ModelBasedGains(
                K_pP=_diag(mb, "K_pP", 3),
                K_pV=_diag(mb, "K_pV", 3),
                K_qP=_diag(mb, "K_qP", 6),
                K_qV=_diag(mb, "K_qV", 6),
                K_phiP=np.array([_scalar(mb, k) for k in ("k_psiP", "k_thetaP", "k_phiP")]),
                K_phiV=np.array([_scalar(mb, k) for k in ("k_psiV", "k_thetaV", "k_phiV")]),
                compensate_coriolis=_flag(mb, "compensate_coriolis"),
                min_thrust_fraction=_scalar(mb, "min_thrust_fraction"),
                max_tilt_rad=_scalar(mb, "max_tilt_rad"),
                differentiator_window=int(mb["reference_differentiator_window"]),
                differentiator_order=int(mb["reference_differentiator_order"]),
                clik=_clik(mb["clik"]),
                reference_filter=str(mb.get("reference_filter", "taylor")),
                command_filter_omega_rad_s=float(mb.get("command_filter_omega_rad_s", 30.0)),
                allocation=str(mb.get("allocation", "clip")),
                disturbance_feedforward_tau_s=(
                    _scalar(mb, "disturbance_feedforward_tau_s", allow_zero=True)
                    if "disturbance_feedforward_tau_s" in mb
                    else 0.0
                ),
                joint_feedback_in_vehicle_rows=str(
                    mb.get("joint_feedback_in_vehicle_rows", "full")
                ),
            )
            if model_based.reference_filter not in ("taylor", "command"):
                raise GainsError("reference_filter must be 'taylor' or 'command'")
            if model_based.allocation not in ("clip", "yaw_last"):
                raise GainsError("allocation must be 'clip' or 'yaw_last'")
            if model_based.joint_feedback_in_vehicle_rows not in ("full", "position", "none"):
                raise GainsError(
                    "joint_feedback_in_vehicle_rows must be 'full', 'position' or 'none'"
                )
            if not model_based.max_tilt_rad < np.pi / 2:
                raise GainsError("max_tilt_rad must be below pi/2 (Remark 3.2)")
            adaptive = AdaptiveGains(
                beta=_scalar(ad, "beta"),
                Q_velocity=_diag(ad, "Q_velocity", 12, allow_zero=True),
                input_indices=np.asarray(ad["input_indices"], dtype=int),
                grid_min=np.asarray(ad["grid_min"], dtype=float),
                grid_max=np.asarray(ad["grid_max"], dtype=float),
                grid_count=np.asarray(ad["grid_count"], dtype=int),
                width=_scalar(ad, "width"),
                include_bias=_flag(ad, "include_bias"),
                rho=_scalar(ad, "rho"),
                Q_cross=(
                    _diag(ad, "Q_cross", 12, allow_zero=True) if "Q_cross" in ad else np.zeros(12)
                ),
                prediction_gain=(
                    _diag(ad, "prediction_gain", 12, allow_zero=True)
                    if "prediction_gain" in ad
                    else np.zeros(12)
                ),
            )
            K_V = np.concatenate((model_based.K_pV, model_based.K_phiV, model_based.K_qV))
            qc, q22 = adaptive.Q_cross, adaptive.Q_velocity
            if np.any((qc > 0) & (qc >= q22 * K_V)):
                raise GainsError(
                    "adaptive Q_cross must lie in [0, Q_velocity * K_V) per coordinate "
                    "(P_z > 0 in eq. 52)"
                )
            pid_gains = PidGains(
                **{
                    k: _diag(pid, k, 3)
                    for k in (
                        "K_pP",
                        "K_pD",
                        "K_pI",
                        "K_phiP_PI",
                        "K_phiI_PI",
                        "K_phiP_PID",
                        "K_phiD_PID",
                        "K_phiI_PID",
                    )
                },
                **{k: _diag(pid, k, 6) for k in ("K_qP", "K_qD", "K_qI")},
                clik=_clik(pid["clik"]),
                rate_filter_tau_s=(
                    _scalar(pid, "rate_filter_tau_s", allow_zero=True)
                    if "rate_filter_tau_s" in pid
                    else 0.0
                ),
                anti_windup=_flag(pid, "anti_windup", False),
                joint_rates=str(pid.get("joint_rates", "estimator")),
            )
            if pid_gains.joint_rates not in ("estimator", "first_order"):
                raise GainsError(
                    f"pid.joint_rates must be estimator or first_order, got {pid_gains.joint_rates!r}"
                )
            estimator = str(meas["estimator"])
            if estimator not in ("first_order", "observer"):
                raise GainsError(f"estimator must be first_order or observer, got {estimator!r}")
            return cls(
                velocity_filter_tau_s=_scalar(meas, "velocity_filter_tau_s"),
                control_rate_hz=_scalar(meas, "control_rate_hz"),
                estimator=estimator,
                observer_bandwidth_rad_s=_scalar(meas, "observer_bandwidth_rad_s"),
                observer_joint_bandwidth_rad_s=(
                    _diag(meas, "observer_joint_bandwidth_rad_s", 6)
                    if "observer_joint_bandwidth_rad_s" in meas
                    else None
                ),
                model_based=model_based,
                adaptive=adaptive,
                pid=pid_gains,
                payload_estimate=PayloadEstimateGains(
                    rate_per_s=(
                        _scalar(meas, "payload_estimate_rate_per_s", allow_zero=True)
                        if "payload_estimate_rate_per_s" in meas
                        else 0.0
                    ),
                    max_kg=(
                        _scalar(meas, "payload_estimate_max_kg")
                        if "payload_estimate_max_kg" in meas
                        else PayloadEstimateGains.max_kg
                    ),
                ),
            )
        except (KeyError, TypeError) as exc:
            raise GainsError(f"{source}: missing or malformed value: {exc}") from exc
