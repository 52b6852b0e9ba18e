"""The typed interfaces of the control loop's parts, and what a law step returns.

`controller.loop.ControlLoop` and the shells drive a law and an estimator through
these protocols only (`typing.Protocol`: structural, nothing to inherit), as PX4's
``mc_pos_control`` drives ``PositionControl``: configure with setters, then every
step set the state and the reference, ``update(dt)`` (a status, never an
exception), read the output. What the law flies is anything with ``at(t_s)``
giving the end-effector reference fields below (`mission.trajectory`'s classes
are such trajectories; the loop does not know them).

A step's outcome is a `Status` and a `LawOutput`. Implementations:
`controller.laws.ModelBasedLaw` (with or without the adaptive term) and
`controller.laws.PidLaw`; `controller.observer.ModelObserver` and
`controller.observer.FilteredDifferentiatorEstimator`.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:  # annotations only
    from controller.allocation import Allocation
    from controller.config import ControllerConfig

Array = np.ndarray


class Status(enum.IntEnum):
    """Outcome of one control step (0 is success)."""

    OK = 0
    NONFINITE_INPUT = 1  # state or reference not finite: outputs held from the last good step
    THRUST_TOO_LOW = 2  # Remark 3.2: ||u_f|| (or u_f,z) below the guard; thrust floored
    TILT_LIMITED = 3  # Remark 3.2: roll/pitch reference clamped inside (-pi/2, pi/2)
    NO_STATE = 4  # update() before set_state()/set_reference()
    NONFINITE_REFERENCE = 5  # the CLIK's references diverged: restarted at the measured pose
    NUMERICAL_FAILURE = 6  # singular matrix or non-finite output: law restarted, outputs held


@dataclass
class LawOutput:
    """What a law produces each step (and what is logged)."""

    rotor_forces_n: np.ndarray = field(default_factory=lambda: np.zeros(8))
    joint_torques_nm: np.ndarray = field(default_factory=lambda: np.zeros(6))
    thrust_n: float = 0.0
    mu_B_nm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    xi_r: np.ndarray = field(default_factory=lambda: np.zeros(12))  # [zeta_r with sigma_r inserted]
    xi_r_dot: np.ndarray = field(default_factory=lambda: np.zeros(12))
    alpha: np.ndarray = field(default_factory=lambda: np.zeros(12))  # eq. (22) auxiliary input
    u_f_W_n: np.ndarray = field(
        default_factory=lambda: np.zeros(3)
    )  # commanded force, eq. (26)/(37)
    ee_error: np.ndarray = field(default_factory=lambda: np.zeros(6))  # e of eq. (18)
    delta_hat_norm: float = 0.0
    chi_hat_norm: float = 0.0
    saturated: bool = False  # some rotor force was clipped to [0, f_max]
    status: Status = Status.NO_STATE


class EndEffectorReference(Protocol):
    """Desired end-effector motion at one instant, world axes (Sec. 3, eq. 19's inputs).

    Attributes
    ----------
    p_W_m : (3,) position p_e,d [m].
    R_WE : (3, 3) orientation R_e,d (end-effector to world axes).
    v_W_m_s : (3,) linear velocity [m/s].
    omega_W_rad_s : (3,) angular velocity [rad/s].
    a_W_m_s2 : (3,) linear acceleration [m/s^2].
    alpha_W_rad_s2 : (3,) angular acceleration [rad/s^2].
    """

    @property
    def p_W_m(self) -> Array: ...
    @property
    def R_WE(self) -> Array: ...
    @property
    def v_W_m_s(self) -> Array: ...
    @property
    def omega_W_rad_s(self) -> Array: ...
    @property
    def a_W_m_s2(self) -> Array: ...
    @property
    def alpha_W_rad_s2(self) -> Array: ...


class ReferenceTrajectory(Protocol):
    """What the loop flies: the end-effector reference at each time."""

    def at(self, t_s: float) -> EndEffectorReference:
        """Reference at time ``t_s`` [s]."""
        ...


class Law(Protocol):
    """A control law of the paper: CLIK (eq. 19) over a bottom layer, rotor forces out.

    Per step: `set_state` -> `set_reference` -> `update` -> read `output`.

    Attributes
    ----------
    output : what the last step produced (rotor forces, joint torques, references).
    allocation : the rotor allocation it writes through (eq. 35); the loop shares it.
    """

    output: LawOutput
    allocation: Allocation

    def set_state(
        self,
        xi: Array,
        xi_dot: Array,
        unmodelled_acc: Array | None = None,
        payload_kg: float = 0.0,
    ) -> None:
        """Estimated configuration xi (12,), its rates dxi (12,) and, when the estimator has
        them, its unmodelled-acceleration estimate (12,) [m/s^2, rad/s^2] and its
        payload-mass estimate [kg]."""
        ...

    def set_reference(self, ref: EndEffectorReference) -> None:
        """End-effector reference of this step."""
        ...

    def update(self, dt_s: float) -> Status:
        """One control step of ``dt_s`` [s]; never raises (the status says what happened)."""
        ...

    def reset(self, xi0: Array) -> None:
        """Restart at rest in xi0 (12,): references at its pose, integrators settled."""
        ...

    def set_gains(self, config: ControllerConfig) -> None:
        """Use the gains of ``config`` from the next step on, keeping the law's state.

        The sections the law does not read are stored only (used if it is rebuilt).
        Each implementation documents which settings are live and how its state
        (integrators, the adaptive estimate) carries over.
        """
        ...


class Estimator(Protocol):
    """The state estimate the law runs on: xi and dxi from pose samples (and the input).

    Attributes
    ----------
    unmodelled : the acceleration (12,) [m/s^2, rad/s^2] the estimator's model does not
        explain after the last update (the observer's third state), or None when it has no
        model (the paper's filter); the adaptive law's composite term reads it.
    payload_kg : the end-effector payload mass [kg] its model carries (`controller.payload`;
        0 when it estimates none); the model-based laws' model carries it too.
    """

    unmodelled: Array | None
    payload_kg: float

    def reset(self, xi0: Array, u0: Array) -> None:
        """Start at rest at xi0 (12,) with the generalised input u0 (12,) applied."""
        ...

    def reanchor(self, xi_meas: Array) -> None:
        """Take the sample xi_meas (12,) as the configuration after an outage."""
        ...

    def set_input(self, u: Array) -> None:
        """The generalised input u (12,) of eq. (12) applied until the next sample."""
        ...

    def update(self, xi_meas: Array) -> tuple[Array, Array]:
        """One sample xi_meas (12,), NaN where missing -> the law's (xi, dxi) (12,) each."""
        ...

    def reported_state(self) -> tuple[Array, Array]:
        """The (xi, dxi) (12,) each that telemetry and logs report after the last update."""
        ...
