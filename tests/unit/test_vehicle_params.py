"""Unit tests of bridge/params.py and controller/autopilot/parameters.py: the table, bounds, refusals."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from bridge.params import ParamError, ParamSpec, ParamStore
from controller.autopilot.parameters import (
    apply_param,
    gain_param_specs,
    mission_limits,
    vehicle_param_store,
)
from controller.config import ControllerConfig, Param, group, param
from controller.gains_file import load_gains


@pytest.fixture(scope="module")
def config() -> ControllerConfig:
    return load_gains()


@pytest.fixture
def store(config) -> ParamStore:
    return vehicle_param_store(config)


def test_every_gain_of_tables_iii_and_iv_is_a_parameter_with_its_toml_value(config, store) -> None:
    specs = {s.name: s for s in store.specs}
    assert specs["MB_KPP_X"].default == 12.0 and specs["MB_KPP_X"].unit == "1/s^2"
    assert specs["MB_KTHE_P"].default == 400.0
    # CLIK K_v: gains.toml departs from Table III on purpose (docs/assumptions.md).
    assert specs["MB_CLIK_KV_4"].default == float(config.model_based.clik.K_v[3])
    assert specs["PID_KPP_Z"].default == 200.0
    assert specs["PID_KQP_6"].default == pytest.approx(0.2)
    assert specs["AD_Q_7"].default == 100.0 and specs["AD_Q_7"].min == 0.0
    # Every spec's path leads back to its value in the configuration.
    for s in gain_param_specs(config):
        obj = config
        for key in s.path:
            obj = obj[key] if isinstance(key, int) else getattr(obj, key)
        assert float(np.float32(obj)) == s.default, s.name
        assert len(s.name) <= 16 and s.min <= s.default <= s.max


def test_bounds_are_a_hundredth_to_ten_times_the_value(store) -> None:
    s = store.specs[store.index("MB_KPP_X")]
    assert (s.min, s.max) == (pytest.approx(0.12), 120.0)


@pytest.mark.parametrize(
    ("value", "reason"),
    [
        (math.nan, "MB_KPP_X nan refused: not a finite number"),
        (math.inf, "MB_KPP_X inf refused: not a finite number"),
        (1e9, "MB_KPP_X 1e+09 refused: outside [0.12, 120] 1/s^2"),
        (0.0, "MB_KPP_X 0 refused: outside [0.12, 120] 1/s^2"),
    ],
)
def test_refused_sets_keep_the_value_and_say_why(store, value, reason) -> None:
    result = store.set("MB_KPP_X", value)
    assert (result.accepted, result.value, result.reason) == (False, 12.0, reason)
    assert store.get("MB_KPP_X") == 12.0


def test_accepted_set_is_stored_as_float32(store) -> None:
    result = store.set("MB_KPP_X", 13.3)
    assert result.accepted and result.value == float(np.float32(13.3)) == store.get("MB_KPP_X")


def test_unknown_parameter_is_a_key_error(store) -> None:
    with pytest.raises(KeyError):
        store.set("NO_SUCH", 1.0)
    assert store.index("NO_SUCH") is None


def test_table_errors_are_raised_at_configuration_time() -> None:
    spec = ParamSpec(name="A", default=1.0, min=0.0, max=2.0, unit="", description="")
    with pytest.raises(ParamError, match="declared twice"):
        ParamStore([spec, spec])
    with pytest.raises(ParamError, match=r"1\.\.16 characters"):
        ParamStore([ParamSpec(name="X" * 17, default=1, min=0, max=2, unit="", description="")])
    with pytest.raises(ParamError, match="outside"):
        ParamStore([ParamSpec(name="B", default=3, min=0, max=2, unit="", description="")])


def test_apply_param_rebuilds_only_the_path(config) -> None:
    new = apply_param(config, ("model_based", "clik", "K_p", 2), 5.0)
    assert new.model_based.clik.K_p.tolist() == [9.0, 9.0, 5.0, 8.0, 8.0, 8.0]
    assert config.model_based.clik.K_p[2] == 9.0  # the old configuration is untouched
    assert new.pid is config.pid
    assert apply_param(config, ("adaptive", "beta"), 2.0).adaptive.beta == 2.0


def test_mission_limits_follow_the_mis_parameters(store) -> None:
    store.set("MIS_MAX_SPEED", 0.8)
    assert mission_limits(store).max_speed_m_s == pytest.approx(0.8)


def test_ca_failure_mode_takes_0_or_1_only(store) -> None:
    assert store.get("SYS_FAILURE_EN") == 0.0  # PX4's 0: injection refused until enabled
    assert store.get("CA_FAILURE_MODE") == 1.0  # PX4's 1: allocate around a failed motor
    refused = store.set("CA_FAILURE_MODE", 0.5)
    assert not refused.accepted and refused.value == 1.0 and "whole number" in refused.reason
    assert not store.set("CA_FAILURE_MODE", 2.0).accepted
    assert store.set("CA_FAILURE_MODE", 0.0).accepted and store.get("CA_FAILURE_MODE") == 0.0


def test_the_table_is_generated_from_the_field_metadata() -> None:
    # Given a configuration whose fields declare parameters (controller.config's metadata)
    @dataclass(frozen=True)
    class Inner:
        k: float = field(default=4.0, metadata=param("K", "1/s", "a gain"))

    @dataclass(frozen=True)
    class Shared:  # declares nothing itself: its section says what its fields are
        g: float = 0.5

    @dataclass(frozen=True)
    class Section:
        v: np.ndarray = field(
            default_factory=lambda: np.array([2.0, 0.0]),
            metadata=param("V_{}", "m", "a vector", ("A", "B"), allow_zero=True),
        )
        plain: float = 3.0  # no metadata: no parameter
        inner: Inner = field(default_factory=Inner, metadata=group("IN"))
        shared: Shared = field(
            default_factory=Shared, metadata=group("SH", {"g": Param("G", "", "shared gain")})
        )

    @dataclass(frozen=True)
    class Top:
        s: Section = field(default_factory=Section, metadata=group("S"))

    # When the table is generated, then each element is a parameter named, bounded and
    # located as declared: [v/100, 10 v], from 0 where 0 is allowed, [0, 1] for a 0
    got = [(s.name, s.default, s.min, s.max, s.unit, s.path) for s in gain_param_specs(Top())]
    assert got == [
        ("S_V_A", 2.0, 0.0, 20.0, "m", ("s", "v", 0)),
        ("S_V_B", 0.0, 0.0, 1.0, "m", ("s", "v", 1)),
        ("S_IN_K", 4.0, float(np.float32(0.04)), 40.0, "1/s", ("s", "inner", "k")),
        ("S_SH_G", 0.5, float(np.float32(0.005)), 5.0, "", ("s", "shared", "g")),
    ]
    assert gain_param_specs(Top())[0].description == "a vector[A]"


def test_every_gain_of_the_configuration_is_in_the_table_once(config) -> None:
    # Tables III-IV by hand: model-based 3+3+6+6+3+3 and its CLIK 6+6+1 = 37; adaptive
    # 1+12+1+12 = 26; PID 8 x 3 + 3 x 6 and its CLIK 13 = 55; then 14 settings.
    specs = gain_param_specs(config)
    assert len(specs) == 37 + 26 + 55
    assert len(vehicle_param_store(config)) == 37 + 26 + 55 + 14
    assert len({s.path for s in specs}) == len(specs)
