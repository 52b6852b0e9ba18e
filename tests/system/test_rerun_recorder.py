"""`bridge.rerun_log.RunRecorder` seen from outside its process: what a killed or an
unclosed recorder left on disk (a real child process), and the scene drawn by Rerun's
web viewer in headless Chromium (its server on loopback ports)."""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from bridge.rerun_log import RunRecorder
from bridge.zenoh_link import free_local_port
from tests.support.rerun_rows import rows_per_entity
from tests.support.rerun_steps import synthetic_step

N_STEPS = 400


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_a_killed_process_leaves_what_it_flushed(tmp_path: Path) -> None:
    path = tmp_path / "killed.rrd"
    script = textwrap.dedent(
        f"""
        import os, signal, time
        from bridge.rerun_log import RunRecorder
        rec = RunRecorder(sink="save={path}", recording_id="k", flush_every=50)
        for k in range(120):
            rec.log_step(t_s=k * 0.005, ee_pos_err_m=0.1)
        time.sleep(0.3)  # Rerun's writer thread: its batches are due within ~10 ms
        os.kill(os.getpid(), signal.SIGKILL)
        """
    )
    proc = subprocess.run(
        [sys.executable, "-c", script], cwd=Path(__file__).parents[2], timeout=60, check=False
    )
    assert proc.returncode == -signal.SIGKILL
    assert rows_per_entity(path)["/plots/ee_error/position_m"] == 100  # two flushes of 50


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_an_exit_without_close_still_writes_the_last_block(tmp_path: Path) -> None:
    path = tmp_path / "exit.rrd"
    script = textwrap.dedent(
        f"""
        from bridge.rerun_log import RunRecorder
        rec = RunRecorder(sink="save={path}", recording_id="e")
        for k in range(120):
            rec.log_step(t_s=k * 0.005, ee_pos_err_m=0.1)
        """
    )
    subprocess.run(
        [sys.executable, "-c", script], cwd=Path(__file__).parents[2], timeout=60, check=True
    )
    assert rows_per_entity(path)["/plots/ee_error/position_m"] == 120


# ----------------------------------------------------------------------- web viewer
@pytest.mark.skipif(
    shutil.which("chromium") is None,
    reason="no headless Chromium here (.ci/run installs Debian's chromium)",
)
def test_the_web_viewer_draws_the_scene(tmp_path: Path, desc) -> None:
    from tests.support.web_viewer import colourful_fraction, screenshot_when_drawn

    web_port, grpc_port = free_local_port(), free_local_port()
    rec = RunRecorder(sink=f"web={web_port}:{grpc_port}", recording_id="web", desc=desc)
    try:
        xi0 = desc.initial_xi()
        for k in range(N_STEPS):
            rec.log_step(**synthetic_step(k, xi0))
        rec.flush()
        assert rec.address is not None
        png = screenshot_when_drawn(rec.address, profile=tmp_path, timeout_s=60)
        (tmp_path / "viewer.png").write_bytes(png)
        frac = colourful_fraction(png)
        assert frac > 0.02, f"viewer looks blank ({frac:.1%} coloured), see {tmp_path}/viewer.png"
    finally:
        rec.close()
