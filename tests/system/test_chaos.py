"""Chaos: SIGKILL one process of an ``amsitl sitl`` run at a random (seeded) point.

Four cases, the victim and the moment drawn from ``random.Random(SEED)``:

* the plant or the controller of a ``--no-mission`` run (the controller
  ``--autostart``s), killed 0.2-1.5 s after they connected;
* the mission client of a mission run (a short helix), killed 0.5-4 s after
  launch: while it connects, uploads, arms, or flies;
* the plant of a mission run, 0.2-1.5 s after the mission started.

Each time: the launcher notices, names the dead child and its signal, exits 1
within a few seconds; every PID of the run (launcher and children) is gone;
and what was written so far is readable: the controller's log and the plant's
truth record are checkpointed as the run goes (every second, `controller.node`,
`plant.node`), so they exist even when their writer is the victim (it loses at
most its last second); the survivors write theirs on the launcher's SIGTERM.
When both hold flown steps, ``results.json`` covers them, marked incomplete and
naming the victim. The table of what happened is printed at the end.
"""

from __future__ import annotations

import json
import os
import random
import re
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from deploy.sitl import free_instance
from deploy.sitl_config import CONTROLLER_LOG, PLANT_RECORD
from tests.support.ports import free_udp_ports, random_port_base
from tests.support.processes import Lines, alive

SEED = 20240611
_rng = random.Random(SEED)
CASES = [
    ("plant", None, round(_rng.uniform(0.2, 1.5), 2)),
    ("controller", None, round(_rng.uniform(0.2, 1.5), 2)),
    ("mission client", "mission", round(_rng.uniform(0.5, 4.0), 2)),
    ("plant", "flying mission", round(_rng.uniform(0.2, 1.5), 2)),
]
TABLE: list[str] = []


@pytest.fixture(scope="module", autouse=True)
def _print_table() -> Iterator[None]:
    yield
    if TABLE:
        print(f"\nchaos (seed {SEED}): victim, kill point, detection, exit, records")
        for row in TABLE:
            print("  " + row)


def _readable(path: Path) -> int | None:
    """Rows in an .npz record (its ``t_us``), or None when there is no file."""
    if not path.exists():
        return None
    with np.load(path) as f:
        return len(f["t_us"])


@pytest.mark.parametrize(("victim", "kind", "delay_s"), CASES)
def test_a_sigkilled_process_stops_the_run_cleanly(procs, tmp_path, victim, kind, delay_s):
    # Given an `amsitl sitl` run
    n = free_instance()
    (gcs_port,) = free_udp_ports(1, start=random_port_base())
    args = ["sitl", "--instance", str(n), "--gcs-port", str(gcs_port), "--out", str(tmp_path)]
    args += ["--no-rerun"]
    if kind is None:
        args += ["--no-mission", "--duration", "30"]
    else:
        args += ["--turns", "0.5", "--helix-duration", "10", "--hover", "2"]
    t_launch = time.monotonic()
    launcher = procs.start(*args)
    lines = Lines(launcher)
    m = lines.wait_for(
        r"started the plant \(pid (\d+)\) and the controller \(pid (\d+)\)"
        r"(?: and the mission client \(pid (\d+)\))?"
    )
    pids = {"plant": int(m.group(1)), "controller": int(m.group(2))}
    if m.group(3):
        pids["mission client"] = int(m.group(3))
    procs.pids += list(pids.values())
    # When the victim is SIGKILLed at the drawn point
    if kind is None:
        lines.wait_for(r"plant and controller connected", timeout_s=30.0)
        time.sleep(delay_s)
    elif kind == "flying mission":
        lines.wait_for(r"start gate open", timeout_s=40.0)
        time.sleep(delay_s)
    else:
        time.sleep(max(0.0, t_launch + delay_s - time.monotonic()))
    flew = kind is None or "start gate open" in lines.text()
    phase = "flying" if flew else "before flight"
    t_kill = time.monotonic()
    try:
        os.kill(pids[victim], signal.SIGKILL)
    except ProcessLookupError:
        pytest.fail(f"the {victim} ended before it was killed:\n{lines.text()}")
    # Then the launcher exits 1 within a few seconds, naming the victim and its signal
    code = launcher.wait(timeout=15.0)
    detect_s = time.monotonic() - t_kill
    text = lines.text()
    assert code == 1, text
    assert detect_s < 5.0, (detect_s, text)
    assert re.search(rf"the {victim} \(pid {pids[victim]}\) exited with code -9 "
                     r"\(killed by SIGKILL\)", text), text  # fmt: skip
    # and no process of the run is left (each PID checked)
    deadline = time.monotonic() + 5.0
    while any(alive(p) for p in pids.values()) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not [name for name, p in pids.items() if alive(p)], text
    assert not alive(launcher.pid)
    # and what was written so far is readable
    ctrl_rows = _readable(tmp_path / CONTROLLER_LOG)
    plant_rows = _readable(tmp_path / PLANT_RECORD)
    lost = []
    if re.search(r"amsitl controller\[\d+\]: connected to", text):
        # (a controller stopped while still importing has no log: it never started)
        assert ctrl_rows is not None, "the controller's log must exist (checkpointed as it goes)"
        assert ctrl_rows > 0 or not flew
    if victim == "plant":
        if plant_rows is None:
            lost.append("plant truth record (killed before its first checkpoint)")
    elif re.search(r"amsitl plant\[\d+\]: listening", text):
        # (a plant stopped while still importing has no record: it never started)
        assert plant_rows is not None, "a plant stopped by SIGTERM writes its record"
    results = tmp_path / "results.json"
    flown_s = None
    if ctrl_rows and plant_rows and flew:
        run = json.loads(results.read_text())["run"]
        assert run["complete"] is False and f"the {victim} (pid" in run["error"], run
        flown_s = run["flown_s"]
    elif results.exists():
        assert json.loads(results.read_text())["run"]["complete"] is False
    TABLE.append(
        f"{victim:14s} {kind or 'no-mission':10s} +{delay_s:.2f} s ({phase}): detected in "
        f"{detect_s:.2f} s, exit {code}; controller log {ctrl_rows} steps, plant record "
        f"{'lost' if plant_rows is None else f'{plant_rows} frames'}; results.json "
        f"{'none' if flown_s is None else f'over {flown_s:.2f} s flown'}"
        + (f"; lost: {', '.join(lost)}" if lost else "")
    )


@pytest.mark.parametrize(
    ("victim", "witness", "says"),
    [
        ("plant", "controller", r"no data from the plant for 1\.0 s"),
        ("controller", "plant", r"lockstep timeout"),
    ],
)
def test_a_stalled_process_is_reported_by_the_other_within_the_lockstep_timeout(
    procs, tmp_path, victim, witness, says
):
    # Given a flying `amsitl sitl --no-mission` run (lockstep timeout 1 s)
    n = free_instance()
    (gcs_port,) = free_udp_ports(1, start=random_port_base())
    launcher = procs.start(
        "sitl", "--instance", str(n), "--gcs-port", str(gcs_port), "--out", str(tmp_path),
        "--no-rerun", "--no-mission", "--duration", "30",
    )  # fmt: skip
    lines = Lines(launcher)
    m = lines.wait_for(r"started the plant \(pid (\d+)\) and the controller \(pid (\d+)\)")
    pids = {"plant": int(m.group(1)), "controller": int(m.group(2))}
    procs.pids += list(pids.values())
    lines.wait_for(r"plant and controller connected", timeout_s=30.0)
    time.sleep(2.5)  # past the records' second checkpoint (a stopped process writes none)
    # When the victim stops (SIGSTOP: alive, connected, silent)
    t_stop = time.monotonic()
    os.kill(pids[victim], signal.SIGSTOP)
    # Then the other side reports it within the timeout and the launcher exits 1 naming it
    lines.wait_for(rf"amsitl {witness}\[\d+\]: error: .*{says}", timeout_s=10.0)
    detect_s = time.monotonic() - t_stop
    code = launcher.wait(timeout=15.0)
    text = lines.text()
    assert code == 1, text
    assert detect_s < 2.5, (detect_s, text)  # 1 s timeout + a poll slice + the message's way
    assert re.search(rf"error: the {witness} \(pid {pids[witness]}\) exited with code", text)
    # and the stopped victim is gone too (the launcher's SIGKILL reaches a stopped process)
    deadline = time.monotonic() + 5.0
    while any(alive(p) for p in pids.values()) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not [name for name, p in pids.items() if alive(p)], text
    run = json.loads((tmp_path / "results.json").read_text())["run"]
    assert run["complete"] is False and run["flown_s"] > 0.0, run
    TABLE.append(
        f"{victim:14s} SIGSTOP    +2.50 s (flying): the {witness} reported it after "
        f"{detect_s:.2f} s, exit {code}; results.json over {run['flown_s']:.2f} s flown"
    )
