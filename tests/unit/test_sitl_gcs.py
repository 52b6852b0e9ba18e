"""``amsitl sitl --gcs``: the command lines it starts and what it reads back (no processes)."""

from __future__ import annotations

from pathlib import Path

import pytest

from deploy.cli import main
from deploy.run_config import RunConfig
from deploy.sitl_config import SitlConfig, SitlConfigError
from deploy.sitl_gcs import banner, missions_flown


def _value(cmd: list[str], flag: str) -> str | None:
    return cmd[cmd.index(flag) + 1] if flag in cmd else None


def test_gcs_mode_waits_for_the_operator_at_real_time_until_stopped() -> None:
    cfg = SitlConfig(mode="gcs", out_dir=Path("x"))
    plant, ctrl = cfg.plant_command(), cfg.controller_command()
    assert cfg.speed_factor == 1.0 and _value(plant, "--speed-factor") == "1.0"
    assert _value(plant, "--start-timeout") == "0.0"  # no limit at the start gate
    assert "--duration" not in plant and "--duration" not in ctrl  # until Ctrl-C
    assert "--autostart" not in ctrl  # disarmed, gated: the station arms and starts
    assert cfg.mission_command() is None
    assert _value(ctrl, "--gcs-link") is None  # the controller's default: udpout 14550


def test_gcs_mode_keeps_a_given_pace_port_and_duration() -> None:
    run = RunConfig().with_values({"duration_s": 30.0})
    cfg = SitlConfig(run=run, mode="gcs", speed_factor=4.0, gcs_port=24550)
    plant, ctrl = cfg.plant_command(), cfg.controller_command()
    assert _value(plant, "--speed-factor") == "4.0" and _value(plant, "--duration") == "30.0"
    assert _value(ctrl, "--gcs-link") == "udpout:127.0.0.1:24550"


def test_the_other_modes_bound_the_plants_start_wait() -> None:
    assert _value(SitlConfig().plant_command(), "--start-timeout") == "60.0"
    no_mission = SitlConfig(mode="autostart", lockstep_timeout_s=2.0).plant_command()
    assert _value(no_mission, "--start-timeout") == "2.0"  # --autostart answers at once


def test_gcs_mode_has_no_mission_client() -> None:
    turns = RunConfig().with_values({"helix.turns": 1.0})
    with pytest.raises(SitlConfigError, match="no mission client"):
        SitlConfig(run=turns, mode="gcs")
    assert SitlConfig(mode="gcs").mission_command() is None


def test_the_cli_refuses_a_mission_with_gcs(capsys) -> None:
    assert main(["sitl", "--gcs", "--turns", "1"]) == 2
    assert "--gcs flies what the ground station uploads" in capsys.readouterr().err


def test_missions_flown_are_read_back_from_the_controllers_lines() -> None:
    lines = [
        "amsitl controller[3]: mission accepted: helix, 5 items, 12.0 s",
        "amsitl controller[3]: start gate open at sim t=0.000 s",
        "amsitl controller[3]: mission complete at sim t=12.000 s: "
        "EE pk 0.73cm rms 0.27cm ori pk 0.009 rms 0.004",
        "amsitl controller[3]: mission accepted: waypoints, 4 items, 6.5 s",
    ]
    first, second = missions_flown(lines)
    assert first == {
        "kind": "helix",
        "items": 5,
        "duration_s": 12.0,
        "complete_sim_t_s": 12.0,
        "figures_from_vehicle": {
            "pos_peak_m": 0.0073,
            "pos_rms_m": 0.0027,
            "ori_peak_rad": 0.009,
            "ori_rms_rad": 0.004,
        },
    }
    assert second["kind"] == "waypoints" and second["complete_sim_t_s"] is None


def test_the_banner_names_the_ports_and_the_pace() -> None:
    text = "\n".join(banner(gcs_port=14550, api_port=14540, speed_factor=1.0))
    assert "UDP 127.0.0.1:14550" in text and "mavproxy.py --master=udpin:127.0.0.1:14550" in text
    assert "udpin://127.0.0.1:14540" in text and "1x real time" in text
