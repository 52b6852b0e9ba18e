"""The MuJoCo plant core: eq. (74) friction is stable at any speed, and equals the explicit form.

And the step's disturbances, applied through cached views, give the formulas' bits.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from bridge.geometry import rotation_from_quat_wxyz
from plant.disturbances import DisturbanceConfig, joint_friction_torque
from plant.guards import physics_fault
from plant.mjcf import IntegratorError
from plant.physics import Plant


def test_a_free_fall_onto_the_floor_does_not_diverge(desc):
    """Motors off from 2 m: the floor impact whips the wrist past 6 rad/s; MuJoCo stays sane."""
    plant = Plant(desc)
    plant.set_controls(np.zeros(8), np.zeros(6))
    peak_dq = 0.0
    for _ in range(1500):
        plant.step(1)
        peak_dq = max(peak_dq, float(np.abs(plant.data.qvel[6:]).max()))
    assert plant.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number == 0
    assert np.all(np.isfinite(plant.data.qvel)) and plant.t_s > 1.49  # not silently reset
    assert peak_dq > 6.0  # the regime where the uncapped explicit friction diverges


def test_friction_is_the_damping_f_norm_dq_of_the_steps_start(desc):
    """The damping force -b dq with b = f ||dq_k|| is eq. (74) at the step's start."""
    plant = Plant(desc)
    plant.data.qvel[6:] = np.array([0.5, -0.4, 0.3, 0.6, -0.8, 1.0])
    dq = plant.data.qvel[6:].copy()
    plant.step(1)
    b = plant.model.dof_damping[6:]
    np.testing.assert_array_equal(b, 0.02 * np.linalg.norm(dq))
    np.testing.assert_allclose(-b * dq, joint_friction_torque(dq), rtol=1e-15, atol=0)
    assert np.all(plant.model.dof_damping[:6] == 0.0)  # the vehicle has none


def _one_step_dq(desc, h: float, dq0: np.ndarray, friction: str) -> np.ndarray:
    """Joint rates after one step of size h from the hover pose at rates dq0, gravity off.

    friction: "implicit" (the plant's damping), "explicit" (eq. (74) as an applied torque)
    or "none".
    """
    dist = DisturbanceConfig(
        aerodynamic_enabled=False, joint_friction_enabled=friction == "implicit"
    )
    plant = Plant(desc, disturbances=dist, timestep_s=h)
    plant.model.opt.gravity[:] = 0.0
    plant.set_controls(np.zeros(8), np.zeros(6))
    plant.data.qvel[6:] = dq0
    if friction == "explicit":
        plant.data.qfrc_applied[6:] = joint_friction_torque(dq0)
    plant.step(1)
    return plant.data.qvel[6:].copy()


def test_implicit_friction_equals_the_explicit_form_to_first_order_at_low_speed(desc):
    """One step from the same state: both give eq. (74)'s first-order change, O(h), and
    differ from each other by O(h^2) (halving h quarters the gap)."""
    # ||dq|| = 0.16 rad/s: h b / I_eff = 3 % on the wrist (at 1.6 rad/s the gap is 24 %,
    # and still O(h^2), with a higher-order part: ratios 3.5, 3.7, 3.8)
    dq0 = 0.1 * np.array([0.5, -0.4, 0.3, 0.6, -0.8, 1.0])
    gap, effect = [], []
    for h in (1e-3, 5e-4, 2.5e-4):
        none, expl, impl = (_one_step_dq(desc, h, dq0, f) for f in ("none", "explicit", "implicit"))
        effect.append(np.linalg.norm(expl - none))
        gap.append(np.linalg.norm(impl - expl))
    assert gap[0] < 0.05 * effect[0]  # at 1 ms the two differ by < 5 % of friction's effect
    for k in (1, 2):
        assert effect[k - 1] / effect[k] == pytest.approx(2.0, rel=0.05)  # first order
        assert gap[k - 1] / gap[k] == pytest.approx(4.0, rel=0.1)  # second order


def test_implicit_friction_never_adds_energy_at_any_speed(desc):
    """Friction alone (no gravity, no controls) at 10-1000 rad/s: the kinetic energy never
    rises, where the explicit form overshoots and blows up."""
    for scale in (10.0, 100.0, 1000.0):
        dist = DisturbanceConfig(aerodynamic_enabled=False)
        plant = Plant(desc, disturbances=dist)
        plant.model.opt.gravity[:] = 0.0
        plant.set_controls(np.zeros(8), np.zeros(6))
        plant.data.qvel[6:] = scale * np.array([0.1, -0.2, 0.3, 0.5, -0.7, 1.0])
        M = np.zeros((12, 12))
        energy = []
        for _ in range(50):
            mujoco.mj_forward(plant.model, plant.data)
            mujoco.mj_fullM(plant.model, plant.data, M)
            energy.append(0.5 * plant.data.qvel @ M @ plant.data.qvel)
            plant.step(1)
        assert np.all(np.diff(energy) <= 1e-9 * energy[0]), scale
        assert energy[-1] < 0.8 * energy[0], scale


def test_the_integrator_is_chosen_and_checked(desc):
    assert Plant(desc).model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICIT
    rk4 = Plant(desc, integrator="RK4")
    assert rk4.model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    with pytest.raises(
        IntegratorError, match="integrator must be one of implicit, implicitfast, RK4"
    ):
        Plant(desc, integrator="rk45")


# ------------------------------------------- the step's fast paths equal the reference


def _reference_step(plant: Plant) -> np.ndarray:
    """One step with eq. (73)-(74) applied as the plain numpy reference; d of eq. (73)."""
    data, dist = plant.data, plant.disturbances
    qvel = data.qvel
    R = rotation_from_quat_wxyz(data.qpos[3:7])
    d = dist.aerodynamic_wrench(data.time, qvel[0:3], R @ qvel[3:6])
    data.xfrc_applied[plant._vehicle] = -d
    plant.model.dof_damping[6:] = dist.joint_friction_gain * np.linalg.norm(qvel[6:])
    mujoco.mj_step(plant.model, data)
    return d


def _random_state(plant: Plant, rng: np.random.Generator) -> None:
    """A random pose and twist (unnormalised quaternion, joints up to 30 rad/s, some zeros)."""
    data = plant.data
    data.qpos[0:3] = rng.normal(size=3) + np.array([0.0, 0.0, 2.0])
    data.qpos[3:7] = rng.normal(size=4)
    data.qpos[7:] = rng.uniform(-1.0, 1.0, size=6)
    data.qvel[:] = rng.normal(size=12) * 10.0 ** rng.uniform(-2.0, 1.5, size=12)
    data.qvel[rng.random(12) < 0.1] = rng.choice([0.0, -0.0])
    data.time = float(rng.uniform(0.0, 60.0))
    mujoco.mj_forward(plant.model, data)  # M of this state, as after a step


def test_step_applies_the_disturbances_bit_for_bit_as_the_numpy_reference(desc):
    """Cached MjData views and the skipped rotation before the onset: the formulas' bits."""
    dist = DisturbanceConfig(t_w_s=10.0)  # half the random times before the onset, half after
    fast, ref = Plant(desc, disturbances=dist), Plant(desc, disturbances=dist)
    rng = np.random.default_rng(7)
    fast_joints = 0
    for _ in range(300):
        _random_state(fast, np.random.default_rng(seed := int(rng.integers(2**32))))
        _random_state(ref, np.random.default_rng(seed))
        fast_joints += bool(np.linalg.norm(ref.data.qvel[6:]) > 10.0)
        fast.step(1)
        d = _reference_step(ref)
        for name in ("qpos", "qvel", "xfrc_applied", "qfrc_applied"):
            assert getattr(fast.data, name).tobytes() == getattr(ref.data, name).tobytes(), name
        assert fast.model.dof_damping.tobytes() == ref.model.dof_damping.tobytes()
        assert fast.disturbance_W.tobytes() == d.tobytes()
    assert fast_joints > 10  # joints past the explicit form's stability limit were stepped


# --------------------------------------- stable under every legal input (issue 12)


def _fly(plant: Plant, controls, seconds: float) -> dict:
    """Step ``seconds`` with ``controls(k)`` -> (rotors (8,), joints (6,)) or None (hold),
    judging every 5 ms frame as the plant process does; the peaks seen."""
    peak_dq = 0.0
    for k in range(round(seconds * 1000)):
        u = controls(k)
        if u is not None:
            plant.set_controls(*u)
        plant.step(1)
        if k % 5 == 4:
            fault = physics_fault(plant.data)
            assert fault is None, f"t = {plant.t_s:.3f} s: {fault}"
            peak_dq = max(peak_dq, float(np.abs(plant.data.qvel[6:]).max()))
    assert plant.t_s == pytest.approx(seconds)  # never silently reset
    assert not plant.data.warning.number.any()
    assert np.isfinite(plant.data.qpos).all() and np.isfinite(plant.data.qvel).all()
    return {"peak_dq": peak_dq, "final_dq": float(np.abs(plant.data.qvel[6:]).max())}


def test_hover_thrust_with_zero_torques_for_10_s_the_arm_falls_and_settles(desc):
    """The arm watchdog's limp action: explicit eq. (74) diverged after 1.2 s here."""
    plant = Plant(desc)
    hover = plant.model.key("hover").ctrl
    out = _fly(plant, lambda k: (hover[:8], np.zeros(6)) if k == 0 else None, 10.0)
    assert out["peak_dq"] > 6.0  # past the explicit form's stability limit
    assert out["final_dq"] < 0.1, out  # settled (measured ...)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_every_joint_at_its_maximum_torque_for_2_s(desc, sign):
    """Each joint alone, then all together, at +-max torque under hover thrust."""
    for joint in [*range(6), "all"]:
        plant = Plant(desc)
        hover = plant.model.key("hover").ctrl
        tau = np.zeros(6)
        if joint == "all":
            tau[:] = sign * desc.max_torque_nm
        else:
            tau[joint] = sign * desc.max_torque_nm[joint]
        _fly(plant, lambda k, tau=tau, f=hover[:8]: (f, tau) if k == 0 else None, 2.0)


def test_random_commands_over_the_full_legal_range_for_10_s(desc):
    """Menagerie-style: any MuJoCo warning fails. Thrusts in [0, f_max], torques in +-max,
    each held 1-50 ms."""
    plant = Plant(desc)
    rng = np.random.default_rng(12)
    lo, hi = plant.model.actuator_ctrlrange.T
    change = np.cumsum(rng.integers(1, 51, size=10_000))
    due = set(change.tolist())

    def controls(k):
        if k != 0 and k not in due:
            return None
        u = rng.uniform(lo, hi)
        ends = rng.random(14) < 0.2  # the range's ends too
        u[ends] = np.where(rng.random(14) < 0.5, lo, hi)[ends]
        return u[:8], u[8:]

    _fly(plant, controls, 10.0)
