"""The main job's Rerun recording: `amsitl sitl --rerun save=PATH` flown as a user would.

One short helix mission (a quarter turn in 3 s, 0.5 s of hover) through the
whole chain (plant, controller, MAVSDK client) with a relative ``save=PATH``;
the file at PATH is then read with Rerun's own reader (every view of its
blueprint has data, the vehicle's state is on the timeline) and shown in
Rerun's web viewer in headless Chromium (each panel of the layout draws).
Every process is started in its own session and killed by process group.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bridge import rerun_scene as scene
from bridge import rerun_state as state
from deploy.sitl import free_instance
from tests.support.rerun_rows import rows_per_entity, scalar_rows, text_rows
from tests.support.rerun_views import assert_every_view_has_data

REPO = Path(__file__).resolve().parents[2]
MISSION = ("--turns", "0.25", "--helix-duration", "3", "--hover", "0.5")
SIM_S = 4.0  # the mission's 3.5 s and the launcher's 0.5 s tail
FRAMES = round(SIM_S / 0.005)


def _kill_group(proc: subprocess.Popen) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(10)


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> tuple[Path, str]:
    """Given a short mission flown with ``--rerun save=rec/flight.rrd`` from another
    directory: that directory, and the launcher's stderr."""
    cwd = tmp_path_factory.mktemp("flight")
    proc = subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", "sitl", "--out", "out", "--instance",
         str(free_instance()), "--rerun", "save=rec/flight.rrd", *MISSION],
        cwd=cwd, env={**os.environ, "PYTHONPATH": str(REPO)}, stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
    )  # fmt: skip
    try:
        _, err = proc.communicate(timeout=150)
    finally:
        _kill_group(proc)  # the launcher's children are its own groups, PDEATHSIG'd
    assert proc.returncode == 0, err.decode()[-3000:]
    return cwd, err.decode()


def test_save_path_gets_one_recording_of_both_processes(flight) -> None:
    cwd, err = flight
    path = cwd / "rec" / "flight.rrd"
    # Then PATH, relative to where the command ran, is the one file: the parts are gone
    assert sorted(p.name for p in (cwd / "rec").iterdir()) == ["flight.rrd"], err
    assert f"wrote {path} (Rerun: plant and controller, one recording)" in err
    assert not list(REPO.glob("**/flight*.rrd"))  # nothing where the children run
    from rerun.chunk import RrdReader

    assert len(RrdReader(path).recordings()) == 1
    rows = rows_per_entity(path)
    assert rows[f"/{scene.SCALAR_SERIES['rotor_forces_n'][0]}"] == FRAMES  # the plant's
    assert rows[f"/{scene.SCALAR_SERIES['ee_pos_err_m'][0]}"] == FRAMES  # the controller's


def test_every_view_of_the_blueprint_has_data(flight) -> None:
    path = flight[0] / "rec" / "flight.rrd"
    views = assert_every_view_has_data(path)
    assert {v.origin for v in views} >= {
        "/plots/lowlevel/vehicle_position_m", "/plots/lowlevel/vehicle_attitude_rad",
        "/plots/lowlevel/joints_rad", "/events", "/plots/health", f"/{state.VEHICLE_STATE}",
    }  # fmt: skip
    rows = rows_per_entity(path)
    for name in ("vehicle_pos_err_m", "vehicle_att_err_rad", "joint_err_rad"):
        assert rows[f"/{scene.SCALAR_SERIES[name][0]}"] == FRAMES, name  # every control step
    # The controller's Fig. 5 errors (against its estimate) are close to the truth's
    # (results.json, against the plant's record, over the mission's 3.5 s)
    truth = json.loads((flight[0] / "out" / "results.json").read_text())["adaptive"]
    for name, key in (("vehicle_pos_err_m", "vehicle_position_m"),
                      ("vehicle_att_err_rad", "vehicle_attitude_rad"),
                      ("joint_err_rad", "joints_rad")):  # fmt: skip
        t, e = scalar_rows(path, f"/{scene.SCALAR_SERIES[name][0]}")
        rms = float(np.sqrt(np.mean(np.square(e[t < 3.5]))))
        assert rms == pytest.approx(truth["lowlevel_rms"][key], rel=0.5), name


def test_the_vehicle_state_is_on_the_timeline(flight) -> None:
    path = flight[0] / "rec" / "flight.rrd"
    texts = text_rows(path)
    vehicle = [text for _, text, _ in texts[f"/{state.EVENTS_VEHICLE}"]]
    # (the endpoint's snapshot may still say HOLD, disarmed, at the first sample)
    first = vehicle.index("mission item 0 reached")
    assert "armed" in vehicle[:first], vehicle
    assert [v for v in vehicle[:first] if v.startswith("mode ")][-1].endswith("-> MISSION")
    items = [f"mission item {i} reached" for i in range(5)]
    assert [v for v in vehicle if v.endswith("reached")] == items
    assert "mission complete" in vehicle
    statustext = texts[f"/{state.EVENTS_STATUSTEXT}"]
    done = [t for t, text, _ in statustext if text == "mission complete"]
    # on sim time: when the controller saw it, after the endpoint's thread sent it
    assert done and 3.5 <= done[0] < 3.5 + 0.25
    assert any(text.startswith("EE pk ") for _, text, _ in statustext)  # the figures
    controller = [text for _, text, _ in texts[f"/{state.EVENTS_CONTROLLER}"]]
    assert any(line.startswith("armed (") for line in controller)
    assert any(line.startswith("mission started at sim t=0.000 s") for line in controller)
    assert any("stopping: duration reached" in text for _, text, _ in texts["/events/plant"])
    # the state and health series: every 10 ms of the 4 s, armed through the mission
    t, v = scalar_rows(path, f"/{state.VEHICLE_STATE}")
    assert len(t) >= SIM_S / state.SAMPLE_PERIOD_S
    flying = t < 3.4
    assert np.all(v[flying, 0] == 1.0)  # armed
    assert v[-1, 3] == 5.0  # items reached
    t, health = scalar_rows(path, f"/{state.HEALTH_PLANT}")
    assert health.shape[1] == 7 and len(t) >= SIM_S / state.SAMPLE_PERIOD_S
    assert np.all(health[:, :2] == 0.0)  # no brakes, no timeouts in strict lockstep


@pytest.mark.skipif(
    shutil.which("chromium") is None,
    reason="no headless Chromium here (.ci/run installs Debian's chromium)",
)
def test_the_web_viewer_draws_every_panel_of_the_recording(flight, tmp_path) -> None:
    from tests.support.viewer_layout import empty_panels, panel_boxes
    from tests.support.web_viewer import rgb_of, screenshot_of_file

    path = flight[0] / "rec" / "flight.rrd"
    png = screenshot_of_file(path, profile=tmp_path / "chromium")
    (tmp_path / "viewer.png").write_bytes(png)
    print(f"web viewer screenshot: {tmp_path / 'viewer.png'}")
    rgb = rgb_of(png)
    panels = panel_boxes(path, (rgb.shape[1], rgb.shape[0]))
    assert len(panels) == 13  # Figs 3-8, the adaptive norm, events, state, health
    empty = empty_panels(rgb, panels)
    assert not empty, f"see {tmp_path / 'viewer.png'}:\n" + "\n".join(empty)
