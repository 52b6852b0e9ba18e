"""The low-level tracking errors of the paper's Fig. 5, defined once.

`deploy.scenario.RunLog.record` (``amsitl reproduce``, the SITL results) takes them
against the plant's true configuration; the controller process logs them to Rerun
against its own estimate (`controller.viewer_log`). Pure numpy.
"""

from __future__ import annotations

import math

import numpy as np


def lowlevel_error_norms(xi_r: np.ndarray, xi: np.ndarray) -> tuple[float, float, float]:
    """Norms of e = xi_r - xi (12,), split as Fig. 5.

    Parameters
    ----------
    xi_r : (12,) the law's configuration reference [p_b (m), psi theta phi (rad), q (rad)].
    xi : (12,) the configuration it is compared with, same layout.

    Returns
    -------
    |e[0:3]| vehicle position [m], |e[3:6]| vehicle attitude [rad] with the yaw
    difference wrapped to (-pi, pi], |e[6:12]| joints [rad].
    """
    # Python floats: three numpy norms cost ~3x more, and this runs every control step.
    e = (np.asarray(xi_r, dtype=float) - xi).tolist()
    e[3] = math.remainder(e[3], 2 * math.pi)
    return math.hypot(*e[0:3]), math.hypot(*e[3:6]), math.hypot(*e[6:12])
