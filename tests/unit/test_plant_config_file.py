"""`amsitl plant --config FILE`: option defaults and tables from TOML, the command line wins."""

from __future__ import annotations

import re

import pytest

import deploy.cli as cli
import plant.node


@pytest.fixture
def captured(monkeypatch) -> dict:
    """Run `amsitl plant` up to the point where it would serve; keep its config."""
    out: dict = {}

    def fake_run(config) -> int:
        out["config"] = config
        return 0

    monkeypatch.setattr(plant.node, "run_plant", fake_run)
    return out


def test_file_sets_defaults_and_the_command_line_wins(tmp_path, captured, capsys) -> None:
    path = tmp_path / "plant.toml"
    path.write_text(
        'lockstep = "px4"\nspeed-factor = 2.0\nstale-action = "limp"\nseed = 7\n'
        "[pose_noise]\nvehicle_position_m = 0.002\n"
        "[sensor_noise]\nbaro_pressure_std_pa = 3\n"
        "[disturbances]\naerodynamic_enabled = false\n"
    )
    assert cli.main(["plant", "--config", str(path), "--speed-factor", "3"]) == 0
    cfg = captured["config"]
    assert cfg.lockstep.mode.value == "px4" and cfg.lockstep.speed_factor == 3.0
    assert cfg.stale_action.value == "limp" and cfg.seed == 7
    assert cfg.noise.vehicle_position_m == 0.002 and cfg.noise.joint_rad == 5e-4
    assert cfg.sensors.noise.baro_pressure_std_pa == 3.0
    assert cfg.disturbances.aerodynamic_enabled is False


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("bogus-option = 1\n", "bogus-option: not an option"),
        ('timeout = "soon"\n', "timeout: expected a number"),
        ("instance = 1.5\n", "instance: expected an integer"),
        ("[pose_noise]\nfoo = 1\n", r"\[pose_noise\] foo: unknown"),
        ("[disturbances]\naerodynamic_enabled = 1\n", "expected true or false"),
        ("[sensor_noise]\nbaro_pressure_std_pa = -1\n", "must be finite and >= 0"),
        ("lockstep = \n", "plant.toml"),
        (
            "[motor]\nthrust_coefficient_n_s2 = -1e-6\n",
            r"\[motor\]: thrust_coefficient_n_s2 must be",
        ),
        ("[motor]\nmax_rpm = 9000\n", r"\[motor\] max_rpm: unknown"),
        ('[motor]\nmax_speed_rad_s = "fast"\n', r"\[motor\] max_speed_rad_s: expected a number"),
    ],
)
def test_bad_files_are_clear_errors(tmp_path, captured, capsys, text: str, match: str) -> None:
    path = tmp_path / "plant.toml"
    path.write_text(text)
    assert cli.main(["plant", "--config", str(path)]) == 2
    assert "config" not in captured
    assert re.search(match, capsys.readouterr().err)


def test_a_missing_file_is_a_clear_error(tmp_path, captured, capsys) -> None:
    assert cli.main(["plant", "--config", str(tmp_path / "nope.toml")]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_motor_table_gives_the_plant_its_own_curve(tmp_path, captured) -> None:
    """Only the keys given change; the rest are bridge/robot.toml's (what the controller uses)."""
    from bridge.robot_description import RobotDescription

    desc = RobotDescription.load()
    path = tmp_path / "plant.toml"
    path.write_text(f"[motor]\nthrust_coefficient_n_s2 = {0.95 * desc.thrust_coefficient_n_s2!r}\n")
    assert cli.main(["plant", "--config", str(path)]) == 0
    motor = captured["config"].motor
    assert motor.thrust_coefficient_n_s2 == 0.95 * desc.thrust_coefficient_n_s2
    assert motor.drag_coefficient_nm_s2 == desc.drag_coefficient_nm_s2
    assert motor.max_speed_rad_s == desc.max_speed_rad_s
    assert motor.max_thrust_n == pytest.approx(0.95 * desc.max_rotor_force_n, rel=1e-12)


def test_without_a_motor_table_the_plant_uses_the_description(tmp_path, captured) -> None:
    assert cli.main(["plant"]) == 0
    assert captured["config"].motor is None  # plant.motor.RotorMotors: the description's rotors
