"""Kinematics and dynamics of the aerial manipulator in the paper's coordinates.

Pinocchio is the engine (a free-flyer root plus six revolute joints, built from
`bridge.robot_description.RobotDescription`, the same values the MuJoCo model is
generated from). Everything returned is in the paper's coordinates
xi = [p_b, phi_b, q] (eq. 11) with rates d(xi)/dt = [dp_b, dphi_b, dq] — Euler
angle rates, not body angular velocity. The velocity map of
`bridge.geometry.pinocchio_velocity_map` converts:

    v_pin = J_map(xi) dxi,   M(xi) = J_map^T M_pin J_map,
    C(xi, dxi) dxi = J_map^T (M_pin dJ_map dxi + nle_pin - g_pin),   g(xi) = J_map^T g_pin.

End-effector kinematics: the geometric Jacobian with respect to dxi,
J_xi = [J_b T_A, J_eb] (eq. 7-9), so v_e = [dp_e, omega_e] = J_xi dxi; its
columns split into J_eta, J_sigma, J_zeta as in eq. (10).

The per-step queries (`RobotModel.terms`, `RobotModel.mass_matrix_and_gravity`) write
products as ``A.dot(B)``: for operands this small NumPy's ``@`` costs about twice as
much (the matmul ufunc's dispatch), and these run every control step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from bridge.geometry import SIGMA_IDX, ZETA_IDX, PinocchioFreeFlyerMap

LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


@dataclass(frozen=True, slots=True)
class ModelTerms:
    """Everything the control law needs at one (xi, dxi), paper coordinates.

    Attributes
    ----------
    M : (12, 12) inertia matrix M(xi), eq. (14).
    c : (12,) C(xi, dxi) dxi (zeros when not requested).
    g : (12,) gravity generalised forces g(xi).
    p_e : (3,) end-effector position in the world, eq. (2) [m].
    R_e : (3, 3) end-effector orientation R_b R_e^b, eq. (4).
    J : (6, 12) J_xi with v_e = J dxi (world axes), eq. (7)-(8).
    J_dot : (6, 12) dJ_xi/dt along dxi.
    v_e : (6,) [dp_e, omega_e] = J dxi [m/s, rad/s].
    J_dot_xi_dot : (6,) dJ_zeta/dt dzeta + dJ_sigma/dt dsigma = dJ_xi/dt dxi, the
        velocity-dependent drift of eq. (15).
    """

    M: np.ndarray
    c: np.ndarray
    g: np.ndarray
    p_e: np.ndarray
    R_e: np.ndarray
    J: np.ndarray
    J_dot: np.ndarray
    v_e: np.ndarray
    J_dot_xi_dot: np.ndarray

    @property
    def J_zeta(self) -> np.ndarray:
        """(6, 10) J_zeta = [J_eta, J_eb], the columns of zeta = [p_b, psi, q] (eq. 10)."""
        return self.J[:, ZETA_IDX]

    @property
    def J_sigma(self) -> np.ndarray:
        """(6, 2) J_sigma, the columns of sigma = [theta, phi] (eq. 10)."""
        return self.J[:, SIGMA_IDX]

    @property
    def J_eta(self) -> np.ndarray:
        """(6, 4) J_eta: the first four columns of J_b T_A (eq. 10)."""
        return self.J[:, 0:4]

    @property
    def J_eb(self) -> np.ndarray:
        """(6, 6) J_eb: the manipulator Jacobian in world axes (eq. 7)."""
        return self.J[:, 6:12]


class RobotModel:
    """Pinocchio model of the robot with kinematics/dynamics in xi coordinates.

    Parameters
    ----------
    desc : `bridge.robot_description.RobotDescription` (duck-typed: only its geometry
        and inertia methods are used, no simulator is imported).
    """

    def __init__(self, desc) -> None:
        self.desc = desc
        model = pin.Model()
        model.name = "amsitl_x8_arm"
        root = model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "root")
        vehicle = pin.Inertia(
            desc.vehicle_mass_kg, np.zeros(3), np.diag(desc.vehicle_inertia_kg_m2)
        )
        X_B0 = pin.SE3(desc.X_B0[:3, :3], desc.X_B0[:3, 3])
        flange = pin.Inertia(desc.base_mass_kg, np.zeros(3), desc.base_inertia_kg_m2)
        model.appendBodyToJoint(root, vehicle, pin.SE3.Identity())
        model.appendBodyToJoint(root, X_B0.act(flange), pin.SE3.Identity())
        model.addBodyFrame("vehicle", root, pin.SE3.Identity(), 0)

        parent = root
        for i, (X, link) in enumerate(
            zip(desc.joint_placements(), desc.link_inertials(), strict=True)
        ):
            placement = pin.SE3(X[:3, :3], X[:3, 3])
            parent = model.addJoint(parent, pin.JointModelRZ(), placement, f"joint{i + 1}")
            lo, hi = desc.joint_limit_rad[i]
            model.lowerPositionLimit[model.joints[parent].idx_q] = lo
            model.upperPositionLimit[model.joints[parent].idx_q] = hi
            model.appendBodyToJoint(
                parent,
                pin.Inertia(link.mass_kg, link.com_J_m, link.inertia_J_kg_m2),
                pin.SE3.Identity(),
            )
        X_6E = desc.end_effector_placement()
        self.ee_frame_id = model.addFrame(
            pin.Frame("ee", parent, 0, pin.SE3(X_6E[:3, :3], X_6E[:3, 3]), pin.FrameType.OP_FRAME)
        )
        model.gravity.linear[:] = [0.0, 0.0, -9.81]
        self.model = model
        self.data = model.createData()
        self._map = PinocchioFreeFlyerMap()

    # ------------------------------------------------------------------ queries
    @property
    def total_mass_kg(self) -> float:
        """Sum of all body masses [kg]."""
        return float(sum(inertia.mass for inertia in self.model.inertias))

    def end_effector_pose(self, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """End-effector position (3,) [m] and orientation (3, 3), eq. (2) and (4)."""
        self._map.update(xi)
        pin.framesForwardKinematics(self.model, self.data, self._map.q)
        oMf = self.data.oMf[self.ee_frame_id]
        return oMf.translation.copy(), oMf.rotation.copy()

    def gravity(self, xi: np.ndarray) -> np.ndarray:
        """g(xi) (12,): gravity generalised forces in xi coordinates."""
        self._map.update(xi)
        return self._map.J.T @ pin.computeGeneralizedGravity(self.model, self.data, self._map.q)

    def mass_matrix(self, xi: np.ndarray) -> np.ndarray:
        """M(xi) (12, 12) of eq. (14), in xi coordinates."""
        self._map.update(xi)
        J = self._map.J
        return J.T @ pin.crba(self.model, self.data, self._map.q) @ J

    def mass_matrix_and_gravity(self, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(M(xi) (12, 12), g(xi) (12,)) of eq. (14), as `terms` computes them, in one pass."""
        self._map.update(xi)
        J, q = self._map.J, self._map.q
        M_pin = pin.crba(self.model, self.data, q)
        g_pin = pin.computeGeneralizedGravity(self.model, self.data, q)
        J_T = J.T
        return J_T.dot(M_pin).dot(J), J_T.dot(g_pin)

    def coriolis(self, xi: np.ndarray, xi_dot: np.ndarray) -> np.ndarray:
        """C(xi, dxi) dxi (12,) in xi coordinates (see the module docstring)."""
        ff = self._map
        ff.update(xi, xi_dot)
        v = ff.J @ xi_dot
        M_pin = pin.crba(self.model, self.data, ff.q)
        nle = pin.nonLinearEffects(self.model, self.data, ff.q, v)
        g_pin = pin.computeGeneralizedGravity(self.model, self.data, ff.q)
        return ff.J.T @ (M_pin @ (ff.J_dot @ xi_dot) + nle - g_pin)

    def terms(
        self, xi: np.ndarray, xi_dot: np.ndarray, *, with_coriolis: bool = True
    ) -> ModelTerms:
        """All model terms at (xi, dxi) (see `ModelTerms`).

        Parameters
        ----------
        xi : (12,) configuration [m, rad].
        xi_dot : (12,) rates [m/s, rad/s].
        with_coriolis : compute C(xi, dxi) dxi; the paper's case study leaves it
            out of the law (Sec. 6), which saves one recursive Newton-Euler pass.
        """
        model, data = self.model, self.data
        ff = self._map
        ff.update(xi, xi_dot)
        q, J_map, J_map_dot = ff.q, ff.J, ff.J_dot
        v = J_map.dot(xi_dot)
        # Kinematics, joint Jacobians and their time variation (one pass).
        pin.computeJointJacobiansTimeVariation(model, data, q, v)
        J_pin = pin.getFrameJacobian(model, data, self.ee_frame_id, LWA)
        Jd_pin = pin.getFrameJacobianTimeVariation(model, data, self.ee_frame_id, LWA)
        oMf = data.oMf[self.ee_frame_id]
        M_pin = pin.crba(model, data, q)  # full symmetric matrix (checked against MuJoCo in tests)
        g_pin = pin.computeGeneralizedGravity(model, data, q)
        J_mapT = J_map.T
        if with_coriolis:
            nle = pin.nonLinearEffects(model, data, q, v)
            c = J_mapT.dot(M_pin.dot(J_map_dot.dot(xi_dot)) + nle - g_pin)
        else:
            c = np.zeros(12)
        J = J_pin.dot(J_map)
        J_dot = Jd_pin.dot(J_map) + J_pin.dot(J_map_dot)
        return ModelTerms(
            M=J_mapT.dot(M_pin).dot(J_map),
            c=c,
            g=J_mapT.dot(g_pin),
            p_e=oMf.translation.copy(),
            R_e=oMf.rotation.copy(),
            J=J,
            J_dot=J_dot,
            v_e=J.dot(xi_dot),
            J_dot_xi_dot=J_dot.dot(xi_dot),
        )

    def joint_load_gradient(
        self,
        xi: np.ndarray,
        tau_nm: np.ndarray,
        tau_max_nm: np.ndarray,
        threshold: float = 0.0,
    ) -> np.ndarray:
        """dH/dq (6,) [1/rad] of the joint load H = 1/2 sum_j max(0, |tau_j| / tau_max,j - s)^2.

        s = ``threshold`` [-]: the fraction of each servo's limit that costs nothing (0: the
        whole torque counts). The torques tau_nm (6,) [N m] are taken to change with q as
        the joints' gravity torques g_q(xi) do (at hover they are mostly those):
        dH/dq = (dg_q/dq)^T [sign(tau_j) max(0, |tau_j| / tau_max,j - s) / tau_max,j], with
        dg_q/dq Pinocchio's analytical gravity derivatives (the velocity map of
        `bridge.geometry.pinocchio_velocity_map` is the identity on the joints). With
        tau = g_q(xi) this is the exact gradient of H(g_q(q)). tau_max_nm (6,) [N m].
        """
        ratio = tau_nm / tau_max_nm
        excess = np.sign(ratio) * np.maximum(np.abs(ratio) - threshold, 0.0)
        if not excess.any():
            return np.zeros(6)
        self._map.update(xi)
        dg_pin = pin.computeGeneralizedGravityDerivatives(self.model, self.data, self._map.q)
        return dg_pin[6:12, 6:12].T.dot(excess / tau_max_nm)

    def jacobian_dot(self, xi: np.ndarray, xi_dot: np.ndarray) -> np.ndarray:
        """dJ_xi/dt (6, 12) along dxi alone: the `terms` J_dot without the dynamics (eq. 15).

        The CLIK evaluates it along its own reference rates (``rates_from_reference``),
        where the rest of `terms` would be computed twice.
        """
        model, data = self.model, self.data
        ff = self._map
        ff.update(xi, xi_dot)
        pin.computeJointJacobiansTimeVariation(model, data, ff.q, ff.J.dot(xi_dot))
        J_pin = pin.getFrameJacobian(model, data, self.ee_frame_id, LWA)
        Jd_pin = pin.getFrameJacobianTimeVariation(model, data, self.ee_frame_id, LWA)
        return Jd_pin.dot(ff.J) + J_pin.dot(ff.J_dot)

    def forward_dynamics(self, xi: np.ndarray, xi_dot: np.ndarray, u: np.ndarray) -> np.ndarray:
        """ddxi = M^-1 (u - C dxi - g), eq. (11) with d = 0; u (12,) in xi coordinates."""
        t = self.terms(xi, xi_dot)
        return np.linalg.solve(t.M, u - t.c - t.g)
