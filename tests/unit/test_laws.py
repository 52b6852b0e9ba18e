"""Bottom layer, eq. (22)-(40), against hand-derived values and the model (eq. 41).

Also the laws' gain setters (live parameters) and the `Law` / `Estimator` protocols.
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
import tomllib
from typing import Protocol

import mujoco
import numpy as np
import pytest

from bridge import geometry as co
from bridge.robot_description import GRAVITY_M_S2
from controller.adaptive import lyapunov_q
from controller.autopilot.parameters import apply_param
from controller.config import ControllerConfig, GainsError
from controller.gains_file import DEFAULT_PATH, load_gains
from controller.hierarchical_law import (
    body_torque_from_u_mu,
    force_from_thrust_and_attitude,
    thrust_and_attitude_reference,
)
from controller.interfaces import Estimator, Law, Status
from controller.laws import LAW_NAMES, make_law
from controller.loop import ControlLoop
from controller.observer import make_estimator
from controller.payload import PayloadEstimateGains
from mission.trajectory import HelixTrajectory
from plant.disturbances import DisturbanceConfig
from plant.physics import Plant


@pytest.fixture(scope="module")
def config() -> ControllerConfig:
    return load_gains()


def make_trajectory(robot, xi0) -> HelixTrajectory:
    """The paper's helix from the end-effector pose of xi0 (what the runners fly)."""
    p0, R0 = robot.end_effector_pose(xi0)
    return HelixTrajectory(p0_W_m=p0, R0_WE=R0)


@pytest.mark.parametrize("seed", range(10))
def test_eq28_30_invert_eq27_exactly(seed):
    rng = np.random.default_rng(seed)
    f_z, psi = rng.uniform(5, 80), rng.uniform(-3, 3)
    theta, phi = rng.uniform(-1.4, 1.4), rng.uniform(-1.4, 1.4)
    u_f = force_from_thrust_and_attitude(f_z, psi, theta, phi)
    f_z2, theta2, phi2 = thrust_and_attitude_reference(u_f, psi)
    assert f_z2 == pytest.approx(f_z, rel=1e-14)
    assert theta2 == pytest.approx(theta, abs=1e-12)
    assert phi2 == pytest.approx(phi, abs=1e-12)


def test_eq34_inverts_eq12():
    ypr = np.array([0.4, -0.3, 0.2])
    mu_B = np.array([0.3, -0.2, 0.05])
    u_mu = co.euler_rate_matrix(ypr).T @ co.rotation_from_ypr(ypr) @ mu_B
    np.testing.assert_allclose(body_torque_from_u_mu(ypr, u_mu), mu_B, atol=1e-15)


@pytest.mark.parametrize("law_name", LAW_NAMES)
def test_at_hover_every_law_commands_the_hover_keyframe(robot, mj_model, desc, config, law_name):
    law = make_law(law_name, robot=robot, config=config)
    xi0 = desc.initial_xi()
    traj = make_trajectory(robot, xi0)
    law.reset(xi0)
    law.set_state(xi0, np.zeros(12))
    law.set_reference(traj.at(0.0))
    assert law.update(0.005) == Status.OK
    key = mj_model.key("hover").ctrl
    np.testing.assert_allclose(law.output.rotor_forces_n, key[:8], atol=1e-9)
    np.testing.assert_allclose(law.output.joint_torques_nm, key[8:], atol=1e-9)
    assert not law.output.saturated


@pytest.mark.parametrize("law_name", ["model_based", "adaptive"])
def test_at_hover_the_model_based_laws_carry_the_payload_estimate(robot, desc, config, law_name):
    # controller/payload.py (i) at rest: the rotors lift the estimate's weight too, and the
    # joints hold its moment, m_hat J_p,q^T g0 e_z, on top of the hover keyframe.
    m_hat = 0.3
    xi0 = desc.initial_xi()
    ref = make_trajectory(robot, xi0).at(0.0)
    out = {}
    for m in (0.0, m_hat):
        law = make_law(law_name, robot=robot, config=config)
        law.reset(xi0)
        law.set_state(xi0, np.zeros(12), None, m)
        law.set_reference(ref)
        assert law.update(0.005) == Status.OK
        out[m] = law.output
    weight = m_hat * GRAVITY_M_S2
    assert out[m_hat].thrust_n - out[0.0].thrust_n == pytest.approx(weight, rel=1e-9)
    J_p = robot.terms(xi0, np.zeros(12)).J[0:3]
    np.testing.assert_allclose(
        out[m_hat].joint_torques_nm - out[0.0].joint_torques_nm,
        J_p[:, 6:12].T @ [0.0, 0.0, weight],
        atol=1e-9,
    )


def test_payload_estimate_and_joint_load_settings_are_read_and_validated():
    raw = tomllib.load(open(DEFAULT_PATH, "rb"))
    for key in ("payload_estimate_rate_per_s", "payload_estimate_max_kg"):
        del raw["measurement"][key]
    for key in ("joint_load_gain", "joint_load_threshold", "posture_deadband_rad"):
        del raw["model_based"]["clik"][key]
    del raw["model_based"]["clik"]["tilt_from_reference"]
    del raw["model_based"]["disturbance_feedforward_tau_s"]
    del raw["model_based"]["joint_feedback_in_vehicle_rows"]
    base = ControllerConfig.from_dict(raw)  # a gains file without them: all off
    assert base.model_based.disturbance_feedforward_tau_s == 0.0
    assert base.model_based.joint_feedback_in_vehicle_rows == "full"  # eq. (26) as printed
    assert base.payload_estimate == PayloadEstimateGains(rate_per_s=0.0, max_kg=2.0)
    clik = base.model_based.clik
    assert clik.joint_load_gain == clik.joint_load_threshold == clik.posture_deadband_rad == 0.0
    assert clik.tilt_from_reference is False
    raw["measurement"]["payload_estimate_rate_per_s"] = 0.5
    raw["measurement"]["payload_estimate_max_kg"] = 1.5
    raw["model_based"]["clik"]["joint_load_gain"] = 1.0
    raw["model_based"]["clik"]["joint_load_threshold"] = 0.6
    raw["model_based"]["clik"]["posture_deadband_rad"] = 0.2
    c = ControllerConfig.from_dict(raw)
    assert (c.payload_estimate.rate_per_s, c.payload_estimate.max_kg) == (0.5, 1.5)
    clik = c.model_based.clik
    assert (clik.joint_load_gain, clik.joint_load_threshold, clik.posture_deadband_rad) == (
        1.0,
        0.6,
        0.2,
    )
    for table, key, value in (
        ("measurement", "payload_estimate_rate_per_s", -0.5),
        ("measurement", "payload_estimate_max_kg", 0.0),
        ("model_based.clik", "joint_load_gain", float("nan")),
        ("model_based.clik", "joint_load_threshold", -0.1),
        ("pid.clik", "posture_deadband_rad", float("inf")),
        ("model_based.clik", "tilt_from_reference", "false"),  # a string, not a boolean
        ("pid.clik", "attitude_feedthrough", 0),
        ("pid", "anti_windup", "yes"),
        ("adaptive", "include_bias", 1),
        ("model_based", "disturbance_feedforward_tau_s", -0.25),
        ("model_based", "joint_feedback_in_vehicle_rows", "rates"),
    ):
        bad = tomllib.load(open(DEFAULT_PATH, "rb"))
        section = bad
        for name in table.split("."):
            section = section[name]
        section[key] = value
        with pytest.raises(GainsError, match=key):
            ControllerConfig.from_dict(bad)


def test_non_finite_input_returns_a_status_and_keeps_the_last_output(robot, desc, config):
    law = make_law("adaptive", robot=robot, config=config)
    xi0 = desc.initial_xi()
    ref = make_trajectory(robot, xi0).at(0.0)
    law.reset(xi0)
    law.set_state(xi0, np.zeros(12))
    law.set_reference(ref)
    law.update(0.005)
    before = law.output.rotor_forces_n.copy()
    bad = xi0.copy()
    bad[2] = math.nan
    law.set_state(bad, np.zeros(12))
    assert law.update(0.005) == Status.NONFINITE_INPUT
    np.testing.assert_array_equal(law.output.rotor_forces_n, before)
    assert make_law("pid", robot=robot, config=config).update(0.005) == Status.NO_STATE


def test_thrust_guard_of_remark_3_2(robot, config):
    law = make_law("model_based", robot=robot, config=config)
    status, f_z, theta, _phi = law._attitude_reference(np.array([1.0, 0.0, -5.0]), 0.0)
    assert status == Status.THRUST_TOO_LOW and f_z > 0 and abs(theta) < math.pi / 2
    status, _, theta, _ = law._attitude_reference(np.array([100.0, 0.0, 10.0]), 0.0)
    assert status == Status.TILT_LIMITED and theta == pytest.approx(config.model_based.max_tilt_rad)


def test_gains_file_errors_are_clear(tmp_path):
    text = DEFAULT_PATH.read_text()
    bad = tmp_path / "gains.toml"
    bad.write_text(text.replace("beta = 5.0", "beta = nan"))
    with pytest.raises(GainsError, match="beta"):
        load_gains(bad)
    bad.write_text(text.replace("K_pP = [12.0, 12.0, 12.0]", "K_pP = [12.0, 12.0]"))
    with pytest.raises(GainsError, match="K_pP"):
        load_gains(bad)


def test_law_and_model_agree_eq41(robot, desc, config):
    """No noise, disturbance or friction, C compensated, no adaptation, true velocities.

    At each control instant MuJoCo's acceleration under the new input equals
    eq. (41) with d = r = 0, ddxi = alpha - M^-1 Delta_M alpha, once the one term
    an underactuated vehicle cannot realise is accounted for: the law asks for
    the force u_f (eq. 26) but the rotors give R_b e_z ||u_f|| along the current
    body axis; that difference enters the position rows only. Eq. (26) and (33) as
    printed: the vehicle rows with the whole alpha (departure 15 off, its own test below).
    """
    mb = dataclasses.replace(
        config.model_based,
        compensate_coriolis=True,
        joint_feedback_in_vehicle_rows="full",
        clik=dataclasses.replace(config.model_based.clik, attitude_feedthrough=False),
    )
    cfg = dataclasses.replace(config, model_based=mb)
    plant = Plant(
        desc,
        disturbances=DisturbanceConfig(aerodynamic_enabled=False, joint_friction_enabled=False),
    )
    law = make_law("model_based", robot=robot, config=cfg)
    xi0 = plant.xi()
    traj = make_trajectory(robot, xi0)
    law.reset(xi0)
    worst = 0.0
    for k in range(400):  # 2 s of the helix
        xi, xi_dot = plant.xi(), plant.xi_dot()
        law.set_state(xi, xi_dot)
        law.set_reference(traj.at(k * 0.005))
        assert law.update(0.005) == Status.OK
        out = law.output
        assert not out.saturated
        plant.set_controls(out.rotor_forces_n, out.joint_torques_nm)
        mujoco.mj_forward(plant.model, plant.data)
        xi_ddot = co.xi_ddot_from_mujoco(xi, xi_dot, plant.data.qacc)
        M = robot.terms(xi, xi_dot).M
        delta_M = np.zeros((12, 12))
        delta_M[0:3, 4:6] = M[0:3, 4:6]  # M - M_bar, eq. (21)
        du_f = np.zeros(12)
        du_f[0:3] = co.rotation_from_ypr(xi[3:6])[:, 2] * out.thrust_n - out.u_f_W_n
        predicted = out.alpha - np.linalg.solve(M, delta_M @ out.alpha - du_f)
        worst = max(worst, float(np.max(np.abs(xi_ddot - predicted))))
        plant.step(5)
    assert worst < 1e-9


def _running_law(robot, desc, config, name="adaptive"):
    law = make_law(name, robot=robot, config=config)
    xi0 = desc.initial_xi()
    law.reset(xi0)
    law.set_state(xi0, np.zeros(12))
    law.set_reference(make_trajectory(robot, xi0).at(0.0))
    assert law.update(0.005) == Status.OK
    return law, xi0


def _with_clik(config, table: str, **clik):
    """config with ``table``'s (``model_based`` | ``pid``) CLIK gains replaced by ``clik``."""
    gains = getattr(config, table)
    return dataclasses.replace(
        config, **{table: dataclasses.replace(gains, clik=dataclasses.replace(gains.clik, **clik))}
    )


def _joint_refs_after_a_tilt(robot, desc, config, name, d_sigma):
    """(q_r (6,) of the second step, measured with roll/pitch xi0 + d_sigma, and that xi)."""
    law, xi0 = _running_law(robot, desc, config, name)
    xi = xi0.copy()
    xi[co.SIGMA_IDX] += d_sigma
    law.set_state(xi, np.zeros(12))
    assert law.update(0.005) == Status.OK
    return law.output.xi_r[6:12].copy(), xi


def test_tilt_compensation_cancels_the_commanded_tilt_with_tilt_from_reference(robot, desc, config):
    """Departure 14: the arm's references cancel the roll/pitch the attitude loop was
    commanded at the last step, so a measured tilt moves them only without the setting,
    by A d_sigma (A = -P J_sigma, test_clik); the CLIK's own zeta_r of the step is that
    of the last one, the same in every run here."""
    from controller.clik import arm_inverse

    d_sigma = np.array([2e-3, -1e-3])
    measured = _with_clik(config, "model_based", tilt_from_reference=False)
    commanded = _with_clik(config, "model_based", tilt_from_reference=True)
    q_level, _ = _joint_refs_after_a_tilt(robot, desc, measured, "model_based", 0.0)
    q_tilted, xi = _joint_refs_after_a_tilt(robot, desc, measured, "model_based", d_sigma)
    J = robot.terms(xi, np.zeros(12)).J
    A = -arm_inverse(J, measured.model_based.clik.tilt_compensation_damping) @ J[:, co.SIGMA_IDX]
    shift = A @ d_sigma
    assert np.linalg.norm(shift) > 1e-3  # the measured tilt moves the joints by mrad
    np.testing.assert_allclose(q_tilted - q_level, shift, atol=1e-12)
    q_level, _ = _joint_refs_after_a_tilt(robot, desc, commanded, "model_based", 0.0)
    q_tilted, _ = _joint_refs_after_a_tilt(robot, desc, commanded, "model_based", d_sigma)
    assert np.linalg.norm(q_tilted - q_level) < 1e-12


def test_tilt_from_reference_takes_the_measured_tilt_until_a_reference_exists(robot, desc, config):
    """The first step after a reset has no commanded tilt yet, and the PID has none at all
    (eq. 37-38 give no filtered roll/pitch reference): both use the measured one."""
    d_sigma = np.array([2e-3, -1e-3])
    for name, table in (("model_based", "model_based"), ("pid", "pid")):
        on = _with_clik(config, table, tilt_from_reference=True)
        off = _with_clik(config, table, tilt_from_reference=False)
        law_on, law_off = (make_law(name, robot=robot, config=c) for c in (on, off))
        xi = desc.initial_xi()
        xi[co.SIGMA_IDX] += d_sigma
        ref = make_trajectory(robot, desc.initial_xi()).at(0.0)
        for law in (law_on, law_off):
            law.reset(xi)
            law.set_reference(ref)
        steps = 1 if name == "model_based" else 3
        for _ in range(steps):
            for law in (law_on, law_off):
                law.set_state(xi, np.zeros(12))
                assert law.update(0.005) == Status.OK
            np.testing.assert_array_equal(law_on.output.xi_r, law_off.output.xi_r)


def test_diverged_clik_reference_is_restarted_and_never_reaches_the_bottom_layer(
    robot, desc, config
):
    law, xi0 = _running_law(robot, desc, config)
    before = law.output.rotor_forces_n.copy()
    chi_before = law.output.chi_hat_norm
    law.clik.zeta_r_dot[3] = math.inf  # an internal divergence (finite inputs)
    with np.errstate(invalid="ignore"):
        assert law.update(0.005) == Status.NONFINITE_REFERENCE
    np.testing.assert_array_equal(law.output.rotor_forces_n, before)
    assert law.output.chi_hat_norm == chi_before
    np.testing.assert_array_equal(law.clik.zeta_r, xi0[[0, 1, 2, 3, 6, 7, 8, 9, 10, 11]])
    assert law.update(0.005) == Status.OK  # recovers at the next step
    assert np.all(np.isfinite(law.output.rotor_forces_n))


def test_non_finite_reference_fields_are_rejected(robot, desc, config):
    law, xi0 = _running_law(robot, desc, config, "pid")
    ref = make_trajectory(robot, xi0).at(0.0)
    for name in ("v_W_m_s", "omega_W_rad_s", "a_W_m_s2", "alpha_W_rad_s2", "R_WE"):
        bad = dataclasses.replace(ref, **{name: getattr(ref, name) * math.nan})
        law.set_reference(bad)
        assert law.update(0.005) == Status.NONFINITE_INPUT, name


def test_singular_jacobian_is_a_status_not_an_exception(robot, desc, config, monkeypatch):
    law, _ = _running_law(robot, desc, config, "model_based")
    before = law.output.rotor_forces_n.copy()

    def singular(*args, **kwargs):
        raise np.linalg.LinAlgError("Singular matrix")

    monkeypatch.setattr("controller.clik.right_pseudo_inverse", singular)
    assert law.update(0.005) == Status.NUMERICAL_FAILURE
    np.testing.assert_array_equal(law.output.rotor_forces_n, before)


# ------------------------------------------------------------------ PID baseline


def _pid_config(config, **pid):
    return dataclasses.replace(config, pid=dataclasses.replace(config.pid, **pid))


def test_pid_anti_windup_holds_only_the_saturated_channel_pushing_further(robot, desc, config):
    # Conditional integration: with a yaw torque shortfall of +0.3 N m (asked, not given)
    # a positive yaw-rate error is not integrated, the roll/pitch rate errors are; a
    # negative yaw-rate error (asking less) is.
    cfg = _pid_config(config, anti_windup=True, rate_filter_tau_s=0.0)
    for yaw_rate, integrates in ((-0.2, False), (0.2, True)):
        law, xi0 = _running_law(robot, desc, cfg, "pid")
        law.wrench_shortfall = np.array([0.0, 0.0, 0.0, 0.3])  # [f_z, mu_x, mu_y, mu_z]
        before = law._int_rate.copy()
        rates = np.zeros(12)
        rates[3] = yaw_rate  # measured yaw rate: e_rate[psi] ~ -yaw_rate
        law.set_state(xi0, rates)
        law.update(0.005)
        d = law._int_rate - before
        assert bool(abs(d[0]) > 1e-6) is integrates, yaw_rate
        assert np.all(np.abs(d[1:]) < 1e-3)  # roll/pitch channels not short: integrated as usual
    # Without anti-windup the same step integrates all channels.
    cfg = _pid_config(config, anti_windup=False, rate_filter_tau_s=0.0)
    law, xi0 = _running_law(robot, desc, cfg, "pid")
    law.wrench_shortfall = np.array([0.0, 0.0, 0.0, 0.3])
    before = law._int_rate.copy()
    rates = np.zeros(12)
    rates[3] = -0.2
    law.set_state(xi0, rates)
    law.update(0.005)
    assert law._int_rate[0] - before[0] == pytest.approx(0.005 * 0.2 * 1.0, rel=0.05)


def test_pid_joint_integrator_holds_at_the_servo_limit(robot, desc, config):
    cfg = _pid_config(config, anti_windup=True)
    law, xi0 = _running_law(robot, desc, cfg, "pid")
    law._tau_last = np.array([3.0, -3.0, 0.0, 0.0, 0.0, 0.0])  # joints 1-2 at +-tau_max
    xi = xi0.copy()
    xi[6:8] -= 0.1  # e_q = +0.1 on joints 1, 2: pushes joint 1 further, joint 2 back
    law.set_reference(make_trajectory(robot, xi0).at(0.0))
    before = law._int_q.copy()
    law.set_state(xi, np.zeros(12))
    law.update(0.005)
    d = law._int_q - before
    assert d[0] == 0.0  # held
    assert d[1] > 0.0  # integrates (the error asks less of the saturated servo)


def test_pid_rate_filter_is_the_low_pass_of_the_attitude_rates(robot, desc, config):
    # A held roll rate of 1 rad/s: after one step the filtered rate is 1 - exp(-dt/tau),
    # so the roll-rate integrator moves by dt (rate_r - (1 - a)) with a 20 ms filter.
    tau = 0.02
    law, xi0 = _running_law(robot, desc, _pid_config(config, rate_filter_tau_s=tau), "pid")
    raw, _ = _running_law(robot, desc, _pid_config(config, rate_filter_tau_s=0.0), "pid")
    rates = np.zeros(12)
    rates[5] = 1.0  # d phi / dt
    for lw in (law, raw):
        lw._int_rate_before = lw._int_rate.copy()
        lw.set_state(xi0, rates)
        lw.update(0.005)
    a = math.exp(-0.005 / tau)
    d_filtered = law._int_rate[2] - law._int_rate_before[2]
    d_raw = raw._int_rate[2] - raw._int_rate_before[2]
    assert d_filtered - d_raw == pytest.approx(0.005 * (1.0 - (1.0 - a)), rel=1e-6)


def test_pid_joint_rates_setting_is_validated(config):
    raw = tomllib.load(open(DEFAULT_PATH, "rb"))
    raw["pid"]["joint_rates"] = "kalman"
    with pytest.raises(GainsError, match="joint_rates"):
        ControllerConfig.from_dict(raw)


# ------------------------------------------------------------------ protocols


def _members(protocol: type) -> set[str]:
    """The methods and attributes a `typing.Protocol` declares (not its machinery)."""
    names = set(getattr(protocol, "__annotations__", {}))
    names |= {n for n in vars(protocol) if not n.startswith("_")}
    return names - set(vars(Protocol))


def test_the_laws_and_the_loop_import_no_mission_and_no_io() -> None:
    # The loop is given its trajectory: neither it nor the laws know the mission layer.
    code = (
        "import sys, controller.loop, controller.interfaces\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in\n"
        "       ('mission', 'deploy', 'plant', 'pymavlink', 'zenoh', 'rerun', 'mavsdk', 'socket')]\n"
        "print(', '.join(bad), file=sys.stderr)\n"
        "sys.exit(1 if bad else 0)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=60)
    assert done.returncode == 0, done.stderr.decode()


def test_law_names_are_what_make_law_builds(robot, config):
    assert LAW_NAMES == ("adaptive", "model_based", "pid")
    for name in LAW_NAMES:
        law = make_law(name, robot=robot, config=config)
        missing = {m for m in _members(Law) if not hasattr(law, m)}
        assert not missing, (name, missing)
    with pytest.raises(ValueError, match="adaptive, model_based, pid"):
        make_law("lqr", robot=robot, config=config)


@pytest.mark.parametrize("estimator", ["first_order", "observer"])
def test_every_estimator_is_an_estimator(robot, config, estimator):
    est = make_estimator(dataclasses.replace(config, estimator=estimator), robot)
    methods = {"reset", "reanchor", "set_input", "update", "reported_state"}
    assert _members(Estimator) == methods | {"unmodelled", "payload_kg"}
    assert all(callable(getattr(est, m)) for m in methods)
    # the unmodelled acceleration: the observer's third state, none for the paper's filter
    expected_unmodelled = (12,) if estimator == "observer" else None
    assert getattr(est.unmodelled, "shape", None) == expected_unmodelled
    assert est.payload_kg == 0.0  # no estimate by default (the filter has none at all)


# ------------------------------------------------------------------ gain setters


def _value_at(config, path):
    obj = config
    for key in path:
        obj = obj[key] if isinstance(key, int) else getattr(obj, key)
    return obj


@pytest.mark.parametrize(
    ("law", "path", "value"),
    [
        ("adaptive", ("model_based", "K_pP", 0), 24.0),
        ("adaptive", ("model_based", "clik", "K_p", 0), 18.0),
        ("adaptive", ("adaptive", "beta", ), 2.5),
        ("pid", ("pid", "K_pP", 0), 30.0),
    ],
)  # fmt: skip
def test_a_live_parameter_changes_the_running_law_and_setting_it_back_restores_it(
    robot, law, path, value
) -> None:
    config = load_gains()
    xi0 = robot.desc.initial_xi()
    xi1 = xi0 + np.r_[0.02, -0.01, 0.03, 0.0, 0.01, 0.0, 0.02, 0.0, 0.0, 0.0, 0.0, 0.0]

    def forces(change: bool, restore: bool) -> np.ndarray:
        loop = ControlLoop(law, robot=robot, config=config, trajectory=make_trajectory(robot, xi0))
        loop.step(0.0, xi0)
        loop.step(0.005, xi1)  # some state in the integrators, filters and the estimate
        if change:
            loop.law.set_gains(apply_param(config, path, value))
        if restore:
            loop.law.set_gains(apply_param(config, path, float(_value_at(config, path))))
        for k in range(2, 6):
            out = loop.step(0.005 * k, xi1)
        return out.rotor_forces_n

    base = forces(False, False)
    # the new value is used at the next step, and the old one again once restored
    assert not np.array_equal(forces(True, False), base)
    np.testing.assert_array_equal(forces(True, True), base)


def _stepped(robot, desc, config, name, steps=5):
    """A law after a few steps off its reference: integrators and estimates not at rest."""
    law, xi0 = _running_law(robot, desc, config, name)
    xi = xi0 + np.r_[0.05, -0.03, 0.04, 0.02, 0.0, 0.0, 0.03, -0.02, 0.0, 0.0, 0.0, 0.01]
    for _ in range(steps):
        law.set_state(xi, np.zeros(12))
        assert law.update(0.005) == Status.OK
    return law, xi


def test_model_based_gains_take_effect_at_the_next_step(robot, desc, config):
    # Given two identical running laws, one given K_pP x 2 and the CLIK's K_p x 2
    mb = config.model_based
    new = dataclasses.replace(
        config,
        model_based=dataclasses.replace(
            mb, K_pP=2.0 * mb.K_pP, clik=dataclasses.replace(mb.clik, K_p=2.0 * mb.clik.K_p)
        ),
    )
    a, xi = _stepped(robot, desc, config, "model_based")
    b, _ = _stepped(robot, desc, config, "model_based")
    b.set_gains(new)
    # Then the new gains are the law's, stacked as blkdiag(K_p, K_phi, K_q) (eq. 23-25)
    assert b.config is new and b.clik.gains is new.model_based.clik
    np.testing.assert_array_equal(b.K_P[0:3], 2.0 * mb.K_pP)
    np.testing.assert_array_equal(b.K_P[3:], a.K_P[3:])
    np.testing.assert_array_equal(b.K_V, a.K_V)
    # and the next step differs only through them
    for law in (a, b):
        law.set_state(xi, np.zeros(12))
        law.update(0.005)
    assert not np.array_equal(a.output.rotor_forces_n, b.output.rotor_forces_n)


def test_the_adaptive_estimate_is_kept_and_projected_into_a_shrunk_ball(robot, desc, config):
    law, _ = _stepped(robot, desc, config, "adaptive")
    n = law.adaptive.chi_hat.shape[0]
    chi0 = np.linspace(1.0, 2.0, n)
    chi0 *= 150.0 / np.linalg.norm(chi0)  # ||chi|| = 150 inside Table III's rho = 200
    law.adaptive.reset(chi0)
    regressor = law.adaptive.regressor
    # A new beta: a new term, chi_hat as it was
    law.set_gains(apply_param(config, ("adaptive", "beta"), 2.5))
    assert law.adaptive.beta == 2.5 and law.adaptive.regressor is regressor
    np.testing.assert_array_equal(law.adaptive.chi_hat, chi0)
    # A rho above ||chi||: kept as is
    law.set_gains(apply_param(config, ("adaptive", "rho"), 300.0))
    assert law.adaptive.rho == 300.0
    np.testing.assert_array_equal(law.adaptive.chi_hat, chi0)
    # A rho below it: projected radially onto the ball of eq. (56), chi * rho / ||chi||
    law.set_gains(apply_param(config, ("adaptive", "rho"), 100.0))
    np.testing.assert_allclose(law.adaptive.chi_hat, chi0 * (100.0 / 150.0), rtol=1e-12)
    assert np.linalg.norm(law.adaptive.chi_hat) == pytest.approx(100.0, rel=1e-12)
    assert law.adaptive.enabled  # the adaptive law stays adaptive


def test_the_lyapunov_q_follows_the_gains_or_stays_when_they_make_it_indefinite(
    robot, desc, config
):
    law, _ = _stepped(robot, desc, config, "adaptive")
    a = config.adaptive
    q_table = np.array(law.adaptive.q)
    # K_qV x 2: Q's q11 = q12 k_V + q22 k_P changes with it (eq. 47, 52)
    doubled = apply_param(config, ("model_based", "K_qV", 0), 2.0 * config.model_based.K_qV[0])
    law.set_gains(doubled)
    expected = lyapunov_q(q22=a.Q_velocity, q12=a.Q_cross, K_P=law.K_P, K_V=law.K_V)
    np.testing.assert_array_equal(law.adaptive.q, expected)
    assert not np.array_equal(expected, q_table)
    # k_V = 0.5 puts q12 = 100 above q22 k_V = 50: that Q is not positive definite,
    # so the term keeps the Q it had; the new K_V itself is taken
    q_before = np.array(law.adaptive.q)
    law.set_gains(apply_param(config, ("model_based", "K_qV", 0), 0.5))
    assert law.K_V[6] == 0.5
    np.testing.assert_array_equal(law.adaptive.q, q_before)


def test_pid_gains_keep_the_integrators_and_a_new_k_i_scales_them_at_once(robot, desc, config):
    # Given two identical running PIDs, one given K_pI x 2
    a, xi = _stepped(robot, desc, config, "pid")
    b, _ = _stepped(robot, desc, config, "pid")
    new = _pid_config(config, K_pI=2.0 * config.pid.K_pI)
    b.set_gains(new)
    assert b.gains is new.pid and b.clik.gains is new.pid.clik
    np.testing.assert_array_equal(b._int_p, a._int_p)  # the integrators are kept
    for law in (a, b):
        law.set_state(xi, np.zeros(12))
        law.update(0.005)
    # Then eq. (37): u_f differs by (2 K_pI - K_pI) * integral, the integral being the same
    np.testing.assert_array_equal(b._int_p, a._int_p)
    np.testing.assert_allclose(
        b.output.u_f_W_n - a.output.u_f_W_n, config.pid.K_pI * a._int_p, rtol=1e-9, atol=1e-12
    )


@pytest.mark.parametrize(
    ("name", "path", "value"),
    [("pid", ("model_based", "K_pP", 0), 24.0), ("adaptive", ("pid", "K_pP", 0), 30.0)],
)
def test_the_other_laws_gains_are_stored_only(robot, desc, config, name, path, value):
    a, xi = _stepped(robot, desc, config, name)
    b, _ = _stepped(robot, desc, config, name)
    new = apply_param(config, path, value)
    b.set_gains(new)
    assert b.config is new
    for law in (a, b):
        law.set_state(xi, np.zeros(12))
        law.update(0.005)
    np.testing.assert_array_equal(b.output.rotor_forces_n, a.output.rotor_forces_n)
    np.testing.assert_array_equal(b.output.joint_torques_nm, a.output.joint_torques_nm)


def _with_vehicle_rows(config, feedback: str):
    return dataclasses.replace(
        config,
        model_based=dataclasses.replace(
            config.model_based, joint_feedback_in_vehicle_rows=feedback
        ),
    )


def _one_step(robot, desc, config, xi, xi_dot):
    law, _ = _running_law(robot, desc, config, "model_based")
    law.set_state(xi, xi_dot)
    assert law.update(0.005) == Status.OK
    o = law.output
    return o.u_f_W_n.copy(), o.mu_B_nm.copy(), o.joint_torques_nm.copy(), o.xi_r.copy()


def test_the_vehicle_rows_without_the_joint_loops_rate_feedback_ignore_a_joint_rate_error(
    robot, desc, config
):
    """Departure 15: with ``joint_feedback_in_vehicle_rows`` "position" or "none", a
    joint-rate error leaves u_f (eq. 26) and the body torques (eq. 33) exactly as they were
    and still reaches the joint torques; with "full" (the paper) u_f moves by exactly
    -M_pq K_q,V d(dq)."""
    d_q_dot = np.array([0.02, -0.01, 0.03, 0.01, -0.02, 0.015])
    xi0 = desc.initial_xi()
    M = robot.terms(xi0, np.zeros(12), with_coriolis=False).M
    for feedback in ("full", "position", "none"):
        cfg = _with_vehicle_rows(config, feedback)
        moved = np.zeros(12)
        moved[6:12] = d_q_dot
        f0, mu0, tau0, _ = _one_step(robot, desc, cfg, xi0, np.zeros(12))
        f1, mu1, tau1, _ = _one_step(robot, desc, cfg, xi0, moved)
        if feedback == "full":
            K_qV = cfg.model_based.K_qV
            np.testing.assert_allclose(f1 - f0, -M[0:3, 6:12] @ (K_qV * d_q_dot), atol=1e-12)
            assert np.linalg.norm(mu1 - mu0) > 1e-4
        else:
            np.testing.assert_allclose(f1 - f0, np.zeros(3), atol=1e-12)
            np.testing.assert_allclose(mu1 - mu0, np.zeros(3), atol=1e-12)
        assert np.linalg.norm(tau1 - tau0) > 1e-4  # the joint loop itself still acts


def test_the_position_setting_keeps_the_joint_position_feedback_in_the_vehicle_rows(
    robot, desc, config
):
    """ "position" and "none" differ by the joint loop's position feedback alone: at a joint
    position error e_q = q_r - q, u_f differs by exactly M_pq K_q,P e_q."""
    xi = desc.initial_xi()
    xi[6:12] += np.array([0.01, -0.02, 0.015, 0.01, -0.01, 0.02])
    f_pos, _, _, xi_r = _one_step(
        robot, desc, _with_vehicle_rows(config, "position"), xi, np.zeros(12)
    )
    f_none, _, _, _ = _one_step(robot, desc, _with_vehicle_rows(config, "none"), xi, np.zeros(12))
    M = robot.terms(xi, np.zeros(12), with_coriolis=False).M
    e_q = xi_r[6:12] - xi[6:12]
    assert np.linalg.norm(e_q) > 1e-3
    np.testing.assert_allclose(
        f_pos - f_none, M[0:3, 6:12] @ (config.model_based.K_qP * e_q), atol=1e-12
    )


def test_disturbance_feedforward_is_the_low_passed_unmodelled_acceleration(robot, desc, config):
    """``disturbance_feedforward_tau_s`` > 0 adds -M_pp w_f to eq. (26)'s u_f, w_f the
    observer's unmodelled vehicle acceleration w through 1 / (tau s + 1): after k steps of a
    constant w, exactly -M_pp w (1 - a^k), a = exp(-dt / tau). (No tilt compensation, so the
    two laws' other terms cannot differ through the commanded tilt.)"""
    tau_s, dt_s = 0.25, 0.005
    w = np.zeros(12)
    w[0:3] = (0.4, -0.3, 0.2)  # [m/s^2]
    xi0 = desc.initial_xi()
    ref = make_trajectory(robot, xi0)
    forces = []
    for tau in (0.0, tau_s):
        cfg = _with_clik(config, "model_based", tilt_compensation_damping=0.0)
        cfg = dataclasses.replace(
            cfg,
            model_based=dataclasses.replace(cfg.model_based, disturbance_feedforward_tau_s=tau),
        )
        law = make_law("model_based", robot=robot, config=cfg)
        law.reset(xi0)
        u_f = []
        for k in range(5):
            law.set_state(xi0, np.zeros(12), unmodelled_acc=w)
            law.set_reference(ref.at(k * dt_s))
            assert law.update(dt_s) == Status.OK
            u_f.append(law.output.u_f_W_n.copy())
        forces.append(np.array(u_f))
    M_pp = robot.terms(xi0, np.zeros(12), with_coriolis=False).M[0:3, 0:3]
    a = math.exp(-dt_s / tau_s)
    expected = np.array([-(M_pp @ w[0:3]) * (1.0 - a ** (k + 1)) for k in range(5)])
    np.testing.assert_allclose(forces[1] - forces[0], expected, atol=1e-12)
