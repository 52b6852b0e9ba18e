"""One rotor of eight lost in flight, in-process: allocating around it or not.

The plant's rotor 0 (upper rotor of arm 0) thrusts nothing from ``t_s`` on
(`deploy.scenario.RotorFailure`). ``known``: the controller allocates around it
from the same step (``CA_FAILURE_MODE`` 1, `controller.allocation`), as it does
in SITL when the injection it forwarded is accepted; otherwise it goes on
commanding the dead rotor. Measured (seed 0, end-effector position error from
the truth):

========================  ===============  ==================================
law, failure at           allocated around  not
========================  ===============  ==================================
PID, t = 1 s (3 s on)     0.73 cm peak     17.8 cm (Table IV's PID: 1.1 / 60 cm, diverging)
adaptive, t = 1 s         0.6 cm peak
adaptive, t = 10 s        0.4 cm peak
adaptive, t = 25 s        1.5 cm peak
adaptive, t = 40 s        0.5 cm peak      9.7 cm peak, back to 0.6 cm by 49 s
========================  ===============  ==================================

The adaptive law's rotor commands swing about 1.6 N (one standard deviation) frame
to frame with the measurement noise, and three rotors sit at 9.6 N of 12.3 N for the
hover alone: the allocation saturates in a quarter to half of the steps after the
loss. It survives because the saturated allocation uses the null space of the
seven rotors (`controller.allocation.Allocation.forces_yaw_last`); scaling fixed
eq. (35) directions, it diverged at 1, 10 and 25 s, and was lost unaware of the
loss at 40 s (docs/assumptions.md); now its adaptive term takes the dead rotor for a
disturbance and wins it back.
"""

from __future__ import annotations

import numpy as np
import pytest

from deploy.scenario import RotorFailure, Scenario, run_in_process


def _peak_after_cm(
    law: str, t_fail_s: float, known: bool, flown_s: float, stuck_n: float | None = None
) -> float:
    fault = RotorFailure(t_fail_s, 0, known, stuck_n)
    log = run_in_process(law, Scenario(duration_s=t_fail_s + flown_s, rotor_failure=fault))
    a = log.arrays()
    after = a["t_s"] >= t_fail_s
    assert np.all(a["rotor_forces_n"][after, 0] == fault.thrust_n)  # the failure took effect
    err = a["ee_pos_err_m"][after]
    return 100.0 * float(np.max(np.where(np.isfinite(err), err, np.inf)))


@pytest.mark.parametrize(
    ("law", "t_fail_s", "flown_s", "bound_cm", "unknown_min_cm"),
    [("pid", 1.0, 3.0, 3.0, 10.0), ("adaptive", 40.0, 3.0, 2.0, 5.0)],
)
def test_allocating_around_a_dead_rotor_keeps_the_end_effector_on_track(
    law, t_fail_s, flown_s, bound_cm, unknown_min_cm
):
    known = _peak_after_cm(law, t_fail_s, True, flown_s)
    unknown = _peak_after_cm(law, t_fail_s, False, flown_s)
    print(f"\n{law}, rotor 0 off at {t_fail_s} s: {known:.2f} cm allocated around, "
          f"{unknown:.1f} cm not")  # fmt: skip
    assert known < bound_cm
    assert unknown > unknown_min_cm  # the same loss, the controller unaware: far worse


@pytest.mark.parametrize("t_fail_s", [1.0, 10.0, 25.0])
def test_the_adaptive_law_flies_on_after_an_early_loss(t_fail_s):
    # Diverged within 1-3 s with the fixed-direction allocation (docs/assumptions.md).
    assert _peak_after_cm("adaptive", t_fail_s, True, 4.0) < 3.0


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the unaware run diverges at 12.3 N
@pytest.mark.parametrize("stuck_n", [1.0, 6.4, 12.3])
def test_a_rotor_stuck_at_a_known_thrust_is_flown_around(stuck_n):
    # Measured, adaptive at 1 s: 0.41-0.42 cm for every thrust from 0 to 12.3 N (hover 6.4 N);
    # unaware of it, 13 cm at 0 N, 1.5 cm near hover, diverged from 9 N on.
    known = _peak_after_cm("adaptive", 1.0, True, 2.0, stuck_n)
    unknown = _peak_after_cm("adaptive", 1.0, False, 2.0, stuck_n)
    print(f"\nrotor 0 stuck at {stuck_n} N: {known:.2f} cm allocated around, {unknown:.1f} cm not")
    assert known < 1.0
    if stuck_n != 6.4:  # near the hover's share, unaware costs little
        assert unknown > 5.0
