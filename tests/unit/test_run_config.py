"""The run configuration: its file, its generated options and checks, and what it builds.

One definition (`deploy.run_config`) serves `amsitl sitl`, `reproduce` and `campaign`:
the tests pin its defaults to the modules that own them, its errors to the setting they
name, and what it builds to what each command built before it.
"""

from __future__ import annotations

import inspect
import math
from pathlib import Path

import pytest

from deploy.cli import build_parser, main
from deploy.run_config import (
    HelixSettings,
    RunConfig,
    RunConfigError,
    entries,
    load_run_config,
)
from deploy.run_options import run_config_of

EXAMPLE = Path(__file__).resolve().parents[2] / "docs" / "run.example.toml"


def _file(tmp_path, text: str, name: str = "run.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _args(*argv: str):
    return build_parser().parse_args(list(argv))


# ------------------------------------------------------------------ defaults


def test_the_defaults_are_the_owners_and_build_the_papers_scenario() -> None:
    from controller.laws import LAW_NAMES
    from deploy.scenario import Scenario
    from mission.trajectory import HelixTrajectory
    from plant.disturbances import AERO_ONSET_S
    from plant.mjcf import DEFAULT_INTEGRATOR

    run = RunConfig()
    assert run.plant.integrator == DEFAULT_INTEGRATOR
    assert run.plant.disturbance_start_s == AERO_ONSET_S
    assert run.controller.law == LAW_NAMES[0]
    assert run.scenario_of() == Scenario()  # what `amsitl reproduce` flew before
    assert run.mission.trajectory() is None  # the paper's helix
    # every helix setting is a HelixTrajectory parameter, and the client has a flag for it
    params = set(inspect.signature(HelixTrajectory).parameters) - {"p0_W_m", "R0_WE"}
    assert {e.path[-1] for e in entries() if e.path[:2] == ("mission", "helix")} == params
    assert set(HelixSettings().given()) == set()


def test_the_campaign_keys_are_the_settings_it_had() -> None:
    from deploy.campaign_runs import HELIX_PARAMETERS, SETTINGS

    assert set(SETTINGS) == {
        "seed", "law", "duration_s", "physics_rate_hz", "wire_float32", "true_velocities",
        "pose_outage_s", "payload_kg", "payload_offset_m", "disturbance_gain",
        "disturbance_start_s", "pose_noise_scale", "friction_gain", "waypoints", "integrator",
    }  # fmt: skip
    assert SETTINGS["payload_offset_m"].default == [0.0, 0.0, 0.0]
    assert SETTINGS["duration_s"].default is None and SETTINGS["duration_s"].nullable
    assert SETTINGS["seed"].check(-1) == "must be >= 0, got -1"
    assert set(HELIX_PARAMETERS) == set(HelixSettings().__dataclass_fields__)
    assert RunConfig().flat() == {k: s.default for k, s in SETTINGS.items()}


# ------------------------------------------------------------------ the file


def test_the_example_file_loads_and_the_command_line_wins(tmp_path) -> None:
    run = load_run_config(EXAMPLE)
    assert run.plant.payload_kg == 0.25 and run.plant.payload_offset_m == (0.0, 0.0, 0.05)
    assert run.scenario.seed == 3 and run.mission.helix.turns == 0.5
    assert run.mission.duration_s() == 12.0  # 10 s of motion, 2 s of hover
    args = _args("sitl", "--run-config", str(EXAMPLE), "--seed", "4", "--payload-kg", "0")
    over = run_config_of(args, "sitl")
    assert over.scenario.seed == 4 and over.plant.payload_kg == 0.0
    assert over.mission == run.mission and over.plant.payload_offset_m == (0.0, 0.0, 0.05)


BAD = [
    ("[plant]\npaylod_kg = 0.1\n", r"plant\.paylod_kg: unknown setting \(did you mean 'plant\.payload_kg'"),
    ("[plants]\npayload_kg = 0.1\n", r"plants: unknown table"),
    ('[plant]\npayload_kg = "heavy"\n', r"plant\.payload_kg: expected a finite number, got 'heavy'"),
    ("[plant]\npayload_kg = -0.1\n", r"plant\.payload_kg: must be >= 0, got -0\.1"),
    ("[plant]\npayload_offset_m = [0.0, 0.1]\n", r"plant\.payload_offset_m: expected a list of 3"),
    ('[plant]\nintegrator = "RK5"\n', r"plant\.integrator: integrator must be one of implicit"),
    ('[controller]\nlaw = "lqr"\n', r"controller\.law: must be one of adaptive, model_based, pid"),
    ("[scenario]\nseed = 0.5\n", r"scenario\.seed: expected an integer, got 0\.5"),
    ("[scenario]\nduration_s = 0\n", r"scenario\.duration_s: must be > 0"),
    ("[scenario]\npose_outage_s = [3.0, 1.0]\n", r"scenario\.pose_outage_s: must be \[start, end\]"),
    ('[mission]\nwaypoints = "w.csv"\n[mission.helix]\nturns = 1.0\n', r"mission\.waypoints: cannot be set together"),
    ("[scenario\n", r"not TOML"),
]  # fmt: skip


@pytest.mark.parametrize(("text", "message"), BAD, ids=[m.split(":")[0] for _, m in BAD])
def test_a_bad_file_names_its_key(tmp_path, text, message) -> None:
    with pytest.raises(RunConfigError, match=message):
        load_run_config(_file(tmp_path, text))


def test_a_missing_file_says_so(tmp_path) -> None:
    with pytest.raises(RunConfigError, match=r"nope\.toml: No such file"):
        load_run_config(tmp_path / "nope.toml")


def test_a_bad_option_names_its_flag_and_key() -> None:
    with pytest.raises(RunConfigError, match=r"--seed: scenario\.seed: must be >= 0, got -1"):
        run_config_of(_args("reproduce", "--out", "x", "--seed", "-1"), "reproduce")


@pytest.mark.parametrize("command", ["sitl", "reproduce", "campaign"])
def test_every_command_refuses_a_bad_file_and_starts_nothing(tmp_path, capsys, command) -> None:
    bad = _file(tmp_path, "[plant]\npayload_kg = -1.0\n")
    out = tmp_path / "out"
    spec = (
        _file(tmp_path, "[factors]\nseed = [0]\n", "spec.toml") if command == "campaign" else None
    )
    argv = [command, *([str(spec)] if spec else []), "--run-config", str(bad), "--out", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"amsitl {command}: error: " in err and "plant.payload_kg: must be >= 0" in err
    assert not out.exists()


def test_a_command_refuses_the_settings_it_does_not_take(tmp_path) -> None:
    # The processes take no in-process scaling; a campaign sets gains by gains.<table>.<name>
    scaled = load_run_config(_file(tmp_path, "[plant]\ndisturbance_gain = 2.0\n"))
    with pytest.raises(RunConfigError, match=r"plant\.disturbance_gain: amsitl sitl does not"):
        scaled.check_command("sitl")
    scaled.check_command("reproduce")
    scaled.check_command("campaign")
    gains = RunConfig().with_values({"controller.gains": "g.toml"})
    with pytest.raises(RunConfigError, match=r"controller\.gains: amsitl campaign does not"):
        gains.check_command("campaign")
    assert gains.refused_by("sitl") == []


# ------------------------------------------------------------------ what it builds


def test_the_mission_is_what_the_client_flies() -> None:
    # The helix settings as `amsitl mission fly helix` options, angles in degrees, and the
    # duration the launcher computes is the one of the items the client builds from them
    from deploy.cli_mission import mission_items
    from mission.decoding import decode

    run = RunConfig().with_values(
        {"helix.turns": 0.5, "helix.duration_s": 10.0, "helix.t_start_s": 1.5,
         "helix.yaw_change_rad": math.pi / 8}
    )  # fmt: skip
    args = run.mission.client_args()
    assert args == (
        "helix", "--turns", "0.5", "--duration", "10.0", "--delay", "1.5",
        "--yaw-change-deg", "22.5",
    )  # fmt: skip
    ns = _args("mission", "fly", *args)
    assert decode(mission_items(ns)).duration_s == run.mission.duration_s() == 16.5
    assert RunConfig().mission.duration_s() == 60.0
    assert RunConfig().with_values({"waypoints": "w.csv"}).mission.client_args() == ("w.csv",)


def test_the_sitl_flags_build_the_config_they_built() -> None:
    # bitcheck's and the README's commands: the same plant and controller command lines
    from deploy.sitl_config import SitlConfig

    args = _args(
        "sitl", "--no-mission", "--duration", "10", "--seed", "1", "--law", "pid",
        "--payload-kg", "0.25", "--no-rerun", "--instance", "160", "--out", "d",
    )  # fmt: skip
    run = run_config_of(args, "sitl")
    cfg = SitlConfig(run=run, mode="autostart", instance=160, rerun="")
    plant, ctrl = cfg.plant_command(), cfg.controller_command()
    assert (
        plant[plant.index("--seed") + 1] == "1" and plant[plant.index("--duration") + 1] == "10.0"
    )
    assert plant[plant.index("--payload-kg") + 1] == "0.25"
    assert ctrl[ctrl.index("--law") + 1] == "pid" and "--autostart" in ctrl
    turns = run_config_of(
        _args("sitl", "--turns", "0.5", "--helix-duration", "10", "--hover", "2"), "sitl"
    )
    assert SitlConfig(run=turns).mission_args == (
        "helix", "--turns", "0.5", "--duration", "10.0", "--hover", "2.0",
    )  # fmt: skip
    assert SitlConfig(run=turns).mission_window_s == 12.0
