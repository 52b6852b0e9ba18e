"""Bottom layer, eq. (22)-(40), against hand-derived values and the model (eq. 41)."""

from __future__ import annotations

import dataclasses
import math
import tomllib

import mujoco
import numpy as np
import pytest

from bridge import geometry as co
from controller.config import DEFAULT_PATH, ControllerConfig, GainsError
from controller.laws import (
    Status,
    body_torque_from_u_mu,
    force_from_thrust_and_attitude,
    make_law,
    thrust_and_attitude_reference,
)
from controller.loop import make_trajectory
from plant.disturbances import DisturbanceConfig
from plant.physics import Plant


@pytest.fixture(scope="module")
def config() -> ControllerConfig:
    return ControllerConfig.load()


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


@pytest.mark.parametrize("law_name", ["adaptive", "model_based", "pid"])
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
    text = (ControllerConfig.load.__globals__["DEFAULT_PATH"]).read_text()
    bad = tmp_path / "gains.toml"
    bad.write_text(text.replace("beta = 5.0", "beta = nan"))
    with pytest.raises(GainsError, match="beta"):
        ControllerConfig.load(bad)
    bad.write_text(text.replace("K_pP = [12.0, 12.0, 12.0]", "K_pP = [12.0, 12.0]"))
    with pytest.raises(GainsError, match="K_pP"):
        ControllerConfig.load(bad)


def test_law_and_model_agree_eq41(robot, desc, config):
    """No noise, disturbance or friction, C compensated, no adaptation, true velocities.

    At each control instant MuJoCo's acceleration under the new input equals
    eq. (41) with d = r = 0, ddxi = alpha - M^-1 Delta_M alpha, once the one term
    an underactuated vehicle cannot realise is accounted for: the law asks for
    the force u_f (eq. 26) but the rotors give R_b e_z ||u_f|| along the current
    body axis; that difference enters the position rows only.
    """
    mb = dataclasses.replace(
        config.model_based,
        compensate_coriolis=True,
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
