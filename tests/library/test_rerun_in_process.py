"""Rerun recordings of real in-process runs: `RunRecorder.log_run` and `amsitl reproduce`'s
recordings (`deploy.reproduce.write_recordings`) hold every step and fill every view."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bridge.rerun_log import RunRecorder, new_recording_id
from tests.support.rerun_rows import rows_per_entity


def test_log_run_writes_a_real_in_process_run(tmp_path: Path, desc) -> None:
    from deploy.scenario import Scenario, run_in_process

    log = run_in_process("adaptive", Scenario(seed=0, duration_s=1.0), desc=desc)
    before = log.arrays()
    path = tmp_path / "real.rrd"
    with RunRecorder(
        sink=f"save={path}", recording_id=new_recording_id(), desc=desc, strict=True
    ) as rec:
        rec.log_run(log)
    rows = rows_per_entity(path)
    assert rows["/plots/ee_error/position_m"] == len(log.t_s) == 200
    assert rows["/plots/thrust_n"] == len(log.t_s)
    assert rows["/world/ee_trail"] == len(log.t_s) // 4
    assert rows["/world/vehicle"] == len(log.t_s) // 4  # the RunLog keeps the true xi
    after = log.arrays()
    assert all(np.array_equal(before[k], after[k]) for k in before)


def test_reproduce_recordings_fill_every_view_of_their_blueprint(tmp_path: Path, desc) -> None:
    from deploy.reproduce import write_recordings
    from deploy.scenario import Scenario, run_in_process
    from tests.support.rerun_views import assert_every_view_has_data

    log = run_in_process("adaptive", Scenario(seed=0, duration_s=0.5), desc=desc)
    (path,) = write_recordings({"adaptive": log.arrays()}, tmp_path, seed=0)
    views = assert_every_view_has_data(path)
    assert len(views) == 10  # Figs 3-8 and the adaptive norm: no vehicle in-process
    assert all(v.kind != "TextLog" for v in views)
