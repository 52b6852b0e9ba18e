"""An unmodelled end-effector payload: its dynamics and an on-line estimate of its mass.

Not in the paper (issue 14). A point mass m at the end-effector origin adds to the
dynamics of eq. (14) the generalised force

    Delta_u = m J_p^T (J_p ddxi + dJ_p dxi + g0 e_z) = Delta_M ddxi + Delta_b      (i)

with J_p the position rows of J_xi (eq. 7-8), g0 e_z gravity (world z up),
Delta_M = m J_p^T J_p and Delta_b = m J_p^T (dJ_p dxi + g0 e_z).

A model that carries an estimate m_hat in place of m (M' = M + m_hat J_p^T J_p) mispredicts
the acceleration by

    ddxi - M'^-1 (u - g - Delta_b(m_hat)) = -(m - m_hat) y,   y = M'^-1 J_p^T a_p,   (ii)
    a_p = J_p ddxi + dJ_p dxi + g0 e_z

(subtract the model from eq. (14) with (i)): the model observer's unmodelled acceleration
w (`controller.observer.ModelObserver`) is that error plus what else the model lacks. On
the joint rows, where the aerodynamic disturbance of eq. (73) does not act, m_hat follows
the normalised gradient of 1/2 |w_q + (m - m_hat) y_q|^2,

    dm_hat/dt = -k y_q^T w_q / (y_q^T y_q + epsilon),                           (iii)

so that m - m_hat decays at the rate k [1/s] while the observer's w_q, much faster,
carries the rest; m_hat is clipped to [0, m_max].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

GRAVITY_M_S2 = 9.81
_G_E_Z = np.array([0.0, 0.0, GRAVITY_M_S2])
_G_E_Z.flags.writeable = False
# epsilon of (iii) [(rad/s^2 / kg)^2]: |y_q|^2 is 1e1-1e3 in the helix's configurations,
# 0 only where no joint moves the end effector's position.
_Y_SQUARED_FLOOR = 1e-6


class PayloadConfigError(ValueError):
    """A payload-estimate rate or bound that cannot work; the message says which."""


def payload_model(terms, mass_kg: float) -> tuple[np.ndarray, np.ndarray]:
    """(Delta_M (12, 12), Delta_b (12,)) of (i) for a point mass ``mass_kg`` [kg].

    ``terms`` is a `controller.model.ModelTerms` (J, J_dot_xi_dot at the state).
    Delta_M [kg, kg m, kg m^2] = m J_p^T J_p; Delta_b [N, N m] = m J_p^T (dJ_p dxi + g0 e_z).
    """
    Jp = terms.J[0:3]
    return (mass_kg * Jp.T).dot(Jp), Jp.T.dot(terms.J_dot_xi_dot[0:3] + _G_E_Z) * mass_kg


def payload_regressor(terms, M: np.ndarray, xi_ddot: np.ndarray) -> np.ndarray:
    """y (12,) of (ii) [m/s^2 or rad/s^2 per kg]: M^-1 J_p^T (J_p ddxi + dJ_p dxi + g0 e_z).

    ``M`` (12, 12) is the model's inertia (with the payload estimate in it),
    ``xi_ddot`` (12,) the acceleration estimate [m/s^2, rad/s^2].
    """
    Jp = terms.J[0:3]
    a_p = Jp.dot(xi_ddot) + terms.J_dot_xi_dot[0:3] + _G_E_Z
    return np.linalg.solve(M, Jp.T.dot(a_p))


@dataclass(frozen=True)
class PayloadEstimateGains:
    """(iii)'s rate k [1/s] (0: no estimate, m_hat = 0) and bound m_max [kg]."""

    rate_per_s: float = 0.0
    max_kg: float = 2.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_per_s) and self.rate_per_s >= 0.0):
            raise PayloadConfigError(
                f"payload estimate rate must be finite and >= 0 1/s, got {self.rate_per_s!r}"
            )
        if not (math.isfinite(self.max_kg) and self.max_kg > 0.0):
            raise PayloadConfigError(
                f"payload estimate bound must be finite and > 0 kg, got {self.max_kg!r}"
            )

    @property
    def enabled(self) -> bool:
        return self.rate_per_s > 0.0


class PayloadMassEstimator:
    """m_hat [kg] by (iii): an explicit Euler step per sample, then the clip to [0, m_max].

    Pure: no clock, no I/O.
    """

    def __init__(self, gains: PayloadEstimateGains) -> None:
        self.gains = gains
        self.mass_kg = 0.0

    def reset(self) -> None:
        """Back to the nominal model (m_hat = 0)."""
        self.mass_kg = 0.0

    def update(self, y_q: np.ndarray, unmodelled_q: np.ndarray, dt_s: float) -> float:
        """One step of (iii) from y_q (6,) of (ii) and w_q (6,) [rad/s^2]; returns m_hat [kg].

        A non-finite step is skipped (the estimate is kept).
        """
        k = self.gains.rate_per_s
        step = -k * dt_s * float(y_q.dot(unmodelled_q)) / (float(y_q.dot(y_q)) + _Y_SQUARED_FLOOR)
        if math.isfinite(step):
            self.mass_kg = min(max(self.mass_kg + step, 0.0), self.gains.max_kg)
        return self.mass_kg
