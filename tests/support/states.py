"""Random robot states for property tests of the model, the CLIK and the observer."""

from __future__ import annotations

import numpy as np


def random_state(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A random configuration xi (|pitch| < 1.2 rad, clear of T's singularity) and rates.

    Returns
    -------
    xi : (12,) array
        [p_b [m], psi, theta, phi [rad], q [rad]].
    dxi : (12,) array
        Its rates, standard normal [m/s, rad/s].
    """
    xi = np.concatenate(
        (
            rng.uniform(-2.0, 2.0, 3),
            [rng.uniform(-np.pi, np.pi), rng.uniform(-1.2, 1.2), rng.uniform(-np.pi, np.pi)],
            rng.uniform(-2.0, 2.0, 6),
        )
    )
    return xi, rng.normal(scale=1.0, size=12)
