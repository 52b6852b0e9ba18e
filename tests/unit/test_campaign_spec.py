"""Campaign specs: the grid, the draws, the keys, the settings each run builds, and every
bad spec refused with its key named before anything starts."""

from __future__ import annotations

import numpy as np
import pytest

from deploy.campaign_runs import Inputs
from deploy.campaign_spec import SpecError, load_spec
from deploy.cli import main
from deploy.scenario import Scenario
from mission.trajectory import HelixTrajectory, PoseWaypointTrajectory
from plant.disturbances import DisturbanceConfig
from plant.physics import MeasurementNoise


def _spec(tmp_path, text: str, name: str = "spec.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def _build(tmp_path, campaign, run):
    return Inputs(tmp_path).build(campaign.runs[run].settings)


def test_the_grid_in_order_with_ranges_and_lists(tmp_path):
    c = load_spec(
        _spec(
            tmp_path,
            '[campaign]\nname = "g"\nduration_s = 2.0\n'
            '[factors]\nseed = { range = [0, 3] }\nlaw = ["adaptive", "pid"]\n',
        )
    )
    assert c.name == "g" and c.factors == ("seed", "law")
    assert [(r.settings["seed"], r.settings["law"]) for r in c.runs] == [
        (0, "adaptive"), (0, "pid"), (1, "adaptive"), (1, "pid"), (2, "adaptive"), (2, "pid"),
    ]  # fmt: skip
    assert [r.index for r in c.runs] == list(range(6))
    assert len({r.key for r in c.runs}) == 6


def test_a_default_run_is_the_reproduce_scenario(tmp_path):
    c = load_spec(_spec(tmp_path, "[campaign]\nduration_s = 2.0\n[factors]\nseed = [3]\n"))
    law, scenario, config = _build(tmp_path, c, 0)
    assert law == "adaptive"
    assert scenario == Scenario(seed=3, duration_s=2.0)  # what `amsitl reproduce --seed 3` flies
    assert config.control_rate_hz == 200.0


def test_factors_map_to_the_scenario(tmp_path):
    c = load_spec(
        _spec(
            tmp_path,
            "[campaign]\npayload_offset_m = [0.0, 0.0, 0.05]\ndisturbance_start_s = 5.0\n"
            "[factors]\npayload_kg = [0.25]\ndisturbance_gain = [2.0]\n"
            'pose_noise_scale = [0.5]\nfriction_gain = [3.0]\nintegrator = ["RK4"]\n',
        )
    )
    _, s, _ = _build(tmp_path, c, 0)
    assert s.integrator == "RK4"
    assert s.payload_kg == 0.25 and s.payload_offset_m == (0.0, 0.0, 0.05)
    assert s.disturbances == DisturbanceConfig(
        force_gain=20.0, torque_gain=2.0, t_w_s=5.0, joint_friction_gain=0.06
    )
    assert s.noise == MeasurementNoise(
        vehicle_position_m=0.5e-3, vehicle_orientation_rad=2.5e-3, joint_rad=2.5e-4
    )


def test_gains_by_dotted_name_quoted_or_as_tables(tmp_path):
    c = load_spec(
        _spec(
            tmp_path,
            '[campaign]\n"gains.model_based.K_pP" = 10.0\n'
            "[campaign.gains.adaptive]\nrho = 50.0\n"
            "[factors]\ngains.adaptive.beta = [2.0, 7.5]\n",
        )
    )
    assert [r.settings["gains.adaptive.beta"] for r in c.runs] == [2.0, 7.5]
    configs = [_build(tmp_path, c, i)[2] for i in range(2)]
    assert [cfg.adaptive.beta for cfg in configs] == [2.0, 7.5]
    assert np.array_equal(configs[0].model_based.K_pP, [10.0, 10.0, 10.0])  # one number: all
    assert configs[1].adaptive.rho == 50.0
    assert c.factors == ("gains.adaptive.beta",)


def test_draws_on_top_of_the_grid_are_seeded_and_shared(tmp_path):
    text = (
        '[factors]\nlaw = ["adaptive", "pid"]\n'
        "[sample]\nn = 5\nseed = 7\ndisturbance_gain = { uniform = [0.5, 1.5] }\n"
        "pose_noise_scale = { normal = [1.0, 0.1] }\n"
    )
    c = load_spec(_spec(tmp_path, text))
    assert len(c.runs) == 10 and c.sampled == ("disturbance_gain", "pose_noise_scale")
    gains = [r.settings["disturbance_gain"] for r in c.runs]
    assert gains[:5] == gains[5:]  # every law flies the same draws
    assert all(0.5 <= g <= 1.5 for g in gains) and len(set(gains)) == 5
    rng = np.random.default_rng(7)
    first = rng.uniform(0.5, 1.5)
    assert gains[0] == first
    again = load_spec(_spec(tmp_path, text, "again.toml"))
    assert [r.key for r in again.runs] == [r.key for r in c.runs]


def test_keys_hash_the_full_settings(tmp_path):
    plain = load_spec(_spec(tmp_path, "[factors]\nseed = [0, 1]\n", "a.toml"))
    explicit = load_spec(
        _spec(tmp_path, "[campaign]\npayload_kg = 0.0\n[factors]\nseed = [0, 1]\n", "b.toml")
    )
    other = load_spec(
        _spec(tmp_path, "[campaign]\npayload_kg = 0.1\n[factors]\nseed = [0, 1]\n", "c.toml")
    )
    assert [r.key for r in plain.runs] == [r.key for r in explicit.runs]  # defaults filled in
    assert not {r.key for r in plain.runs} & {r.key for r in other.runs}


def test_helix_parameters_and_waypoint_files(tmp_path):
    c = load_spec(_spec(tmp_path, "[factors]\nhelix.turns = [1.0, 2.0]\n", "h.toml"))
    traj = _build(tmp_path, c, 0)[1].trajectory
    assert isinstance(traj, HelixTrajectory) and traj.turns == 1.0
    assert traj.total_duration_s == 60.0
    (tmp_path / "wp.csv").write_text(
        "t_s,x_m,y_m,z_m,yaw_deg,pitch_deg,roll_deg\n0,1.25,0,1.5,180,0,180\n5,1.25,0.2,1.5,180,0,180\n"
    )
    w = load_spec(_spec(tmp_path, '[campaign]\nwaypoints = "wp.csv"\n', "w.toml"))
    assert isinstance(_build(tmp_path, w, 0)[1].trajectory, PoseWaypointTrajectory)
    key = w.runs[0].key
    (tmp_path / "wp.csv").write_text(
        "t_s,x_m,y_m,z_m,yaw_deg,pitch_deg,roll_deg\n0,1.25,0,1.5,180,0,180\n6,1.25,0.2,1.5,180,0,180\n"
    )
    assert load_spec(tmp_path / "w.toml").runs[0].key != key  # the file's contents are keyed


def test_variants_are_named_bundles_flown_with_every_factor_level(tmp_path):
    c = load_spec(
        _spec(
            tmp_path,
            '[campaign]\nduration_s = 2.0\n[factors]\nlaw = ["adaptive", "model_based"]\n'
            "seed = [0, 1]\n"
            "[variants.none]\n"
            '[variants.clip]\n"gains.model_based.allocation" = "clip"\nduration_s = 1.0\n'
            '[variants.q]\nlaw = "adaptive"\n"gains.adaptive.Q_cross" = 0.0\n'
            '[variants.two]\nseed = [5, 6, 7]\nlaw = ["pid"]\n'
            '"gains.adaptive.Q_velocity" = [150.0, 150.0, 150.0, 150.0, 150.0, 150.0, 150.0, 150.0, 150.0, 150.0, 150.0, 150.0]\n',
        )
    )
    assert c.factors == ("variant", "law", "seed")
    got = [(r.settings["variant"], r.settings["law"], r.settings["seed"]) for r in c.runs]
    assert got == [
        ("none", "adaptive", 0), ("none", "adaptive", 1), ("none", "model_based", 0),
        ("none", "model_based", 1), ("clip", "adaptive", 0), ("clip", "adaptive", 1),
        ("clip", "model_based", 0), ("clip", "model_based", 1), ("q", "adaptive", 0),
        ("q", "adaptive", 1), ("two", "pid", 5), ("two", "pid", 6), ("two", "pid", 7),
    ]  # fmt: skip
    by = {(r.settings["variant"], r.settings["law"], r.settings["seed"]): r for r in c.runs}
    # a variant's setting beats [campaign]'s and reaches what the run builds; the others keep theirs
    clip, plain = by["clip", "model_based", 0], by["none", "model_based", 0]
    assert clip.settings["duration_s"] == 1.0 and plain.settings["duration_s"] == 2.0
    assert Inputs(tmp_path).build(clip.settings)[2].model_based.allocation == "clip"
    assert Inputs(tmp_path).build(plain.settings)[2].model_based.allocation != "clip"
    assert Inputs(tmp_path).build(plain.settings)[1].duration_s == 2.0
    assert "gains.model_based.allocation" not in plain.settings
    q = Inputs(tmp_path).build(by["q", "adaptive", 0].settings)[2].adaptive
    assert np.all(np.asarray(q.Q_cross) == 0.0)
    # a list-valued gain given as one list is one value, not levels
    two = by["two", "pid", 5].settings["gains.adaptive.Q_velocity"]
    assert two == [150.0] * 12
    # the variant is in the key: the same bundle under two names is two runs
    assert len({r.key for r in c.runs}) == len(c.runs)


def test_a_variant_gives_a_factor_levels_in_the_factors_own_forms(tmp_path):
    c = load_spec(
        _spec(
            tmp_path,
            "[factors]\nseed = [0]\npose_outage_s = [[1.0, 2.0], [3.0, 4.0]]\n"
            "[variants.a]\nseed = { range = [3, 5] }\npose_outage_s = [5.0, 6.0]\n"
            "[variants.b]\npose_outage_s = [[7.0, 8.0]]\n",
        )
    )
    got = [(r.settings["variant"], r.settings["seed"], r.settings["pose_outage_s"]) for r in c.runs]
    assert got == [
        ("a", 3, [5.0, 6.0]), ("a", 4, [5.0, 6.0]),  # one pair is one level
        ("b", 0, [7.0, 8.0]),  # a list of pairs is levels
    ]  # fmt: skip


BAD = [
    ("[factors]\npaylod_kg = [0.1]\n", r"factors\.paylod_kg: unknown key \(did you mean 'payload_kg'"),
    ('[factors]\npayload_kg = ["heavy"]\n', r"factors\.payload_kg: expected a finite number, got 'heavy'"),
    ("[factors]\nseed = [0.5]\n", r"factors\.seed: expected an integer"),
    ("[factors]\nlaw = []\n", r"factors\.law: empty list: no run"),
    ("[factors]\nseed = { range = [5, 5] }\n", r"factors\.seed: range \[5, 5\] makes no run"),
    ('[factors]\nlaw = ["lqr"]\n', r"factors\.law: must be one of adaptive, model_based, pid"),
    ("[factors]\npayload_kg = [-0.1]\n", r"factors\.payload_kg: must be >= 0"),
    ('[factors]\nintegrator = ["RK5"]\n', r"factors\.integrator: integrator must be one of implicit"),
    ("[campaign]\nduration = 2.0\n", r"campaign\.duration: unknown key \(did you mean 'duration_s'"),
    ("[factor]\nseed = [1]\n", r"factor: unknown table"),
    ("[factors]\n\"gains.adaptive.betta\" = [1.0]\n", r"factors\.gains\.adaptive\.betta: no such value"),
    ("[factors]\n\"gains.model_based.K_pP\" = [[1.0, 2.0]]\n", r"factors\.gains\.model_based\.K_pP: expected 3 numbers"),
    ("[campaign]\n\"gains.adaptive.beta\" = -1.0\n", r"gains\.adaptive\.beta: .*beta must be a positive number"),
    ("[campaign]\nhelix.radius_m = -1.0\n", r"helix: radius_m"),
    ("[campaign]\nseed = 1\n[factors]\nseed = [2]\n", r"factors\.seed: already set in \[campaign\]"),
    ("[sample]\ndisturbance_gain = { uniform = [0.5, 1.5] }\n", r"sample\.n: expected an integer >= 1"),
    ("[sample]\nn = 3\npose_noise_scale = { normal = [0.0, 1.0] }\n", r"sample\.pose_noise_scale: must be >= 0"),
    ("[sample]\nn = 3\nfriction_gain = { gauss = [1, 2] }\n", r"sample\.friction_gain: expected one of"),
    ('[campaign]\nwaypoints = "missing.csv"\n', r"waypoints: .*missing\.csv"),
    ("[factors\n", r"not TOML"),
    ("[variants]\nnone = 1\n", r"variants\.none: expected a table of settings"),
    ("[variants.a]\nduraton_s = 1.0\n", r"variants\.a\.duraton_s: unknown key \(did you mean 'duration_s'"),
    ("[variants.a]\nvariant = \"b\"\n", r"variants\.a\.variant: unknown key"),
    ('[variants.a]\nlaw = ["lqr"]\n[factors]\nlaw = ["pid"]\n', r"variants\.a\.law: must be one of"),
    ("[variants.a]\npayload_kg = -1.0\n", r"variants\.a\.payload_kg: must be >= 0"),
    ("[sample]\nn = 2\nfriction_gain = { uniform = [0.5, 1.5] }\n[variants.a]\nfriction_gain = 1.0\n",
     r"variants\.a\.friction_gain: also a \[sample\] key"),
    ('[variants.a]\n"gains.adaptive.beta" = -1.0\n', r"run 0 \(variant='a'.*beta must be a positive"),
    ('[factors]\nlaw = ["pid"]\n[variants.a]\nlaw = []\n', r"variants\.a\.law: empty list"),
]  # fmt: skip


@pytest.mark.parametrize(("text", "message"), BAD, ids=[m.split(":")[0] for _, m in BAD])
def test_a_bad_spec_names_its_key(tmp_path, text, message):
    with pytest.raises(SpecError, match=message):
        load_spec(_spec(tmp_path, text))


def test_the_command_refuses_a_bad_spec_and_starts_nothing(tmp_path, capsys):
    spec = _spec(tmp_path, "[factors]\nlaw = []\n")
    out = tmp_path / "out"
    assert main(["campaign", str(spec), "--out", str(out)]) == 2
    assert "amsitl campaign: error: factors.law: empty list: no run" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize(("name", "count"), [("robustness.toml", 20 * 3 * 4), ("bench40.toml", 40)])
def test_the_committed_specs_validate(name, count):
    from pathlib import Path

    c = load_spec(Path(__file__).resolve().parents[2] / "docs" / "campaigns" / name)
    assert len(c.runs) == count and c.factors == ("seed", "law", "payload_kg")


def test_a_run_configuration_is_where_every_run_starts(tmp_path):
    # amsitl campaign SPEC --run-config FILE: the file's settings, the spec's over them
    from pathlib import Path

    from deploy.run_config import load_run_config

    example = Path(__file__).resolve().parents[2] / "docs" / "run.example.toml"
    spec = _spec(tmp_path, "[factors]\nseed = [0, 1]\n")
    c = load_spec(spec, base=load_run_config(example))
    s = c.runs[1].settings
    assert (s["seed"], s["payload_kg"], s["helix.turns"], s["helix.hover_s"]) == (1, 0.25, 0.5, 2.0)
    traj = _build(tmp_path, c, 1)[1].trajectory
    assert isinstance(traj, HelixTrajectory) and traj.total_duration_s == 12.0
    plain = load_spec(spec)  # without it, the defaults: other settings, other keys
    assert plain.runs[1].settings["payload_kg"] == 0.0 and plain.runs[1].key != c.runs[1].key
