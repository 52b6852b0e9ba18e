"""The pose feed lost mid-helix, in-process: flown on the observer's prediction.

While the pose is NaN (the plant's pose feed OFF, `deploy.scenario.Scenario.pose_outage_s`)
the observer predicts only; the first pose after 0.1 s or more re-anchors the estimate
at it with the predicted rates kept (`controller.loop`, `controller.observer`). Measured
(adaptive, seed 0), peak end-effector position error over the 3 s after the return:

=============  ====  ====  =====  =====  =====
outage at      1 s   5 s   12 s   25 s   40 s
=============  ====  ====  =====  =====  =====
0.1 s          0.7   1.3   0.9    1.6    0.7  cm
0.25 s         2.0   2.9   1.2    2.6    1.4  cm
0.5 s          8.7   lost  2.6    lost   8.4  cm
=============  ====  ====  =====  =====  =====

Restarting the estimate at rest instead (what the node did until session 5) lost the
0.1 and 0.25 s outages at 12 and 25 s: zero rates are a velocity error of the vehicle's
whole speed. Longer outages are beyond this law (docs/assumptions.md).
"""

from __future__ import annotations

import numpy as np
import pytest

from deploy.scenario import Scenario, run_in_process


def _after_return_cm(t_off_s: float, length_s: float, flown_s: float = 3.0) -> float:
    t_ok = t_off_s + length_s
    log = run_in_process(
        "adaptive", Scenario(duration_s=t_ok + flown_s, pose_outage_s=(t_off_s, t_ok))
    )
    a = log.arrays()
    err = a["ee_pos_err_m"][a["t_s"] >= t_ok]
    return 100.0 * float(np.max(np.where(np.isfinite(err), err, np.inf)))


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # a lost run overflows on its way out
@pytest.mark.parametrize("t_off_s", [1.0, 5.0, 12.0, 25.0, 40.0])
def test_a_quarter_second_without_the_pose_is_flown_from_five_placements_on_the_helix(t_off_s):
    peak = _after_return_cm(t_off_s, 0.25)
    print(f"\npose feed off {t_off_s}-{t_off_s + 0.25} s: {peak:.2f} cm peak after the return")
    assert peak < 4.0
