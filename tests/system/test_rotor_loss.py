"""One rotor of eight lost in flight, in-process: allocating around it or not.

The plant's rotor 0 (upper rotor of arm 0) thrusts nothing from ``t_s`` on
(`deploy.scenario.RotorOff`). ``known``: the controller allocates around it
from the same step (``CA_FAILURE_MODE`` 1, `controller.allocation`), as it does
in SITL when the injection it forwarded is accepted; otherwise it goes on
commanding the dead rotor. Measured (seed 0, end-effector position error from
the truth):

======================  ===============  ==================================
law, failure at         allocated around  not
======================  ===============  ==================================
PID, t = 1 s (3 s on)   1.2 cm peak      60 cm and diverging
adaptive, t = 40 s      0.5 cm peak      lost (metres)
======================  ===============  ==================================

The model-based laws do not survive the loss earlier in the helix even with the
reallocation (1, 10 and 25 s tried): their rotor commands swing about 1.6 N (one
standard deviation) frame to frame with the measurement noise, and the partner
rotor, at 9.6 N of 12.3 N for the hover alone, saturates in about half the steps
(docs/assumptions.md).
"""

from __future__ import annotations

import numpy as np
import pytest

from deploy.scenario import RotorOff, Scenario, run_in_process


def _peak_after_cm(law: str, t_fail_s: float, known: bool, flown_s: float) -> float:
    log = run_in_process(
        law, Scenario(duration_s=t_fail_s + flown_s, rotor_off=RotorOff(t_fail_s, 0, known))
    )
    a = log.arrays()
    after = a["t_s"] >= t_fail_s
    assert np.all(a["rotor_forces_n"][after, 0] == 0.0)  # the plant's rotor 0 is dead
    err = a["ee_pos_err_m"][after]
    return 100.0 * float(np.max(np.where(np.isfinite(err), err, np.inf)))


@pytest.mark.parametrize(
    ("law", "t_fail_s", "flown_s", "bound_cm"),
    [("pid", 1.0, 3.0, 3.0), ("adaptive", 40.0, 3.0, 2.0)],
)
def test_allocating_around_a_dead_rotor_keeps_the_end_effector_on_track(
    law, t_fail_s, flown_s, bound_cm
):
    known = _peak_after_cm(law, t_fail_s, True, flown_s)
    unknown = _peak_after_cm(law, t_fail_s, False, flown_s)
    print(f"\n{law}, rotor 0 off at {t_fail_s} s: {known:.2f} cm allocated around, "
          f"{unknown:.1f} cm not")  # fmt: skip
    assert known < bound_cm
    assert unknown > 20.0  # the same loss, the controller unaware: control lost
