"""UR5e kinematics: forward kinematics from the published DH parameters, analytic inverse
kinematics (all eight branches), joint limits and the reachability check the robot applies.

Frames: `base` is the UR base frame (z up, the DH frame 0); `flange` is the tool flange
(DH frame 6); `tcp` is the tool centre point, `T_flange_tcp` from the tool mount. Angles in rad,
lengths in m.
"""

from __future__ import annotations

import numpy as np

# Published UR5e DH parameters (Universal Robots, "DH parameters for calculations of kinematics
# and dynamics"): standard DH, T_i = Rz(theta) Tz(d) Tx(a) Rx(alpha).
UR5E_D_M = np.array([0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996])
UR5E_A_M = np.array([0.0, -0.425, -0.3922, 0.0, 0.0, 0.0])
UR5E_ALPHA_RAD = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])
# Joint limits: every joint +-2 pi except the elbow, which the controller limits to +-pi.
UR5E_JOINT_LIMITS_RAD = np.array([2 * np.pi, 2 * np.pi, np.pi, 2 * np.pi, 2 * np.pi, 2 * np.pi])
UNWIND_MARGIN_RAD = np.pi / 2
"""A joint move ends no nearer its joints' limits than this where a turn back allows
(`UR5e.unwound`): the nearest solution alone winds the wrist up over a session, until a
line along the head turns it into its limit, rad."""


def _dh(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    """One standard DH link transform, 4x4."""
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def _wrap(angle: np.ndarray | float) -> np.ndarray:
    """Angles wrapped into [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


class UR5e:
    """UR5e kinematics with a tool offset.

    Args:
        T_flange_tcp: TCP pose in the flange frame (4x4, m); None puts the TCP on the flange.
        joint_limits_rad: symmetric joint limits (6,), rad; None uses the UR5e's.
    """

    def __init__(
        self, T_flange_tcp: np.ndarray | None = None, joint_limits_rad: np.ndarray | None = None
    ):
        self.T_flange_tcp = np.eye(4) if T_flange_tcp is None else np.asarray(T_flange_tcp, float)
        limits = UR5E_JOINT_LIMITS_RAD if joint_limits_rad is None else joint_limits_rad
        self.joint_limits_rad = np.asarray(limits, dtype=float)

    def fk_flange(self, q_rad: np.ndarray) -> np.ndarray:
        """Flange pose T_base_flange (4x4) for joint angles `q_rad` (6,)."""
        T = np.eye(4)
        for i in range(6):
            T = T @ _dh(q_rad[i], UR5E_D_M[i], UR5E_A_M[i], UR5E_ALPHA_RAD[i])
        return T

    def fk(self, q_rad: np.ndarray) -> np.ndarray:
        """TCP pose T_base_tcp (4x4) for joint angles `q_rad` (6,)."""
        return self.fk_flange(q_rad) @ self.T_flange_tcp

    def ik_all(self, T_base_tcp: np.ndarray) -> np.ndarray:
        """All analytic IK solutions (k, 6) in [-pi, pi), k <= 8 (empty when out of reach).

        Follows the closed form for the UR geometry (shoulder angle from the wrist centre,
        wrist angles from the tool orientation, then the planar elbow). At a wrist singularity
        (sin q5 = 0) q6 is set to 0.
        """
        d, a, alpha = UR5E_D_M, UR5E_A_M, UR5E_ALPHA_RAD
        T06 = T_base_tcp @ np.linalg.inv(self.T_flange_tcp)
        R, p = T06[:3, :3], T06[:3, 3]
        p05 = p - d[5] * R[:, 2]
        r_xy = np.hypot(p05[0], p05[1])
        if r_xy < abs(d[3]) + 1e-9:
            return np.zeros((0, 6))
        phi = np.arctan2(p05[1], p05[0])
        psi = np.arccos(np.clip(d[3] / r_xy, -1.0, 1.0))
        solutions = []
        for q1 in (phi + psi + np.pi / 2, phi - psi + np.pi / 2):
            s1, c1 = np.sin(q1), np.cos(q1)
            c5 = (p[0] * s1 - p[1] * c1 - d[3]) / d[5]
            if abs(c5) > 1.0 + 1e-9:
                continue
            for q5 in (np.arccos(np.clip(c5, -1, 1)), -np.arccos(np.clip(c5, -1, 1))):
                s5 = np.sin(q5)
                if abs(s5) < 1e-9:
                    q6 = 0.0
                else:
                    q6 = np.arctan2(
                        (-R[0, 1] * s1 + R[1, 1] * c1) / s5, (R[0, 0] * s1 - R[1, 0] * c1) / s5
                    )
                T01 = _dh(q1, d[0], a[0], alpha[0])
                T45 = _dh(q5, d[4], a[4], alpha[4])
                T56 = _dh(q6, d[5], a[5], alpha[5])
                T14 = np.linalg.inv(T01) @ T06 @ np.linalg.inv(T45 @ T56)
                x, y = T14[0, 3], T14[1, 3]  # the planar elbow lies in frame 1's x-y plane
                rho2 = x * x + y * y
                c3 = (rho2 - a[1] ** 2 - a[2] ** 2) / (2 * a[1] * a[2])
                if abs(c3) > 1.0 + 1e-9:
                    continue
                for q3 in (np.arccos(np.clip(c3, -1, 1)), -np.arccos(np.clip(c3, -1, 1))):
                    q2 = np.arctan2(y, x) - np.arctan2(a[2] * np.sin(q3), a[1] + a[2] * np.cos(q3))
                    T12 = _dh(q2, d[1], a[1], alpha[1])
                    T23 = _dh(q3, d[2], a[2], alpha[2])
                    T34 = np.linalg.inv(T12 @ T23) @ T14
                    q4 = np.arctan2(T34[1, 0], T34[0, 0])
                    solutions.append([q1, q2, q3, q4, q5, q6])
        if not solutions:
            return np.zeros((0, 6))
        return _wrap(np.array(solutions))

    def ik(
        self,
        T_base_tcp: np.ndarray,
        q_near_rad: np.ndarray,
        tol_m: float = 1e-6,
        weights: np.ndarray | None = None,
    ):
        """The IK solution within the joint limits closest to `q_near_rad`, or None.

        Each branch is shifted by multiples of 2 pi to the equivalent nearest `q_near_rad`
        that the limits allow; a solution is kept only if its FK matches the pose to `tol_m`.
        Closest is by the squared joint distance, or with `weights` (6,) by the weighted sum
        of the joints' changes (`tcp_levers_m`: the TCP's travel).
        """
        q_near = np.asarray(q_near_rad, dtype=float)
        candidates = []
        for q in self.ik_all(T_base_tcp):
            shifted = q + 2 * np.pi * np.round((q_near - q) / (2 * np.pi))
            for i in range(6):  # pull back inside the limits if the nearest copy is outside
                while shifted[i] > self.joint_limits_rad[i]:
                    shifted[i] -= 2 * np.pi
                while shifted[i] < -self.joint_limits_rad[i]:
                    shifted[i] += 2 * np.pi
            if np.any(np.abs(shifted) > self.joint_limits_rad + 1e-12):
                continue
            change = shifted - q_near
            cost = np.sum(change**2) if weights is None else np.abs(change) @ weights
            candidates.append((float(cost), len(candidates), shifted))
        # Cheapest first (the earlier branch on ties): the first whose FK matches is the one.
        for _, _, shifted in sorted(candidates, key=lambda c: c[:2]):
            if _pose_close(self.fk(shifted), T_base_tcp, tol_m):
                return shifted
        return None

    def tcp_levers_m(self, q_rad: np.ndarray, rotation_radius_m: float) -> np.ndarray:
        """How far the TCP moves per radian of each joint at `q_rad` (6,): its distance from
        the joint's axis, plus `rotation_radius_m` for the turn of the tool, m/rad. Weights
        that make `ik` choose a joint move's goal by the TCP's travel, not the joints': a
        turn of the wrist sweeps the TCP far less than the same turn of the base."""
        T, tcp = np.eye(4), self.fk(q_rad)[:3, 3]
        levers = np.empty(6)
        for i in range(6):
            levers[i] = np.linalg.norm(np.cross(T[:3, 2], tcp - T[:3, 3])) + rotation_radius_m
            T = T @ _dh(q_rad[i], UR5E_D_M[i], UR5E_A_M[i], UR5E_ALPHA_RAD[i])
        return levers

    def unwound(self, q_rad: np.ndarray) -> np.ndarray:
        """The same configuration (same pose) with every joint that has a turn to spare and
        lies within `UNWIND_MARGIN_RAD` of its limit taken a turn back towards zero, so that
        the motions after it can turn that joint either way, rad."""
        q = np.asarray(q_rad, dtype=float).copy()
        limits = self.joint_limits_rad
        near = np.abs(q) > limits - UNWIND_MARGIN_RAD
        back = q - 2 * np.pi * np.sign(q)
        turn = near & (np.abs(back) <= limits)
        q[turn] = back[turn]
        return q

    def reachable(self, T_base_tcp: np.ndarray, q_near_rad: np.ndarray | None = None) -> bool:
        """Whether some joint configuration within the limits reaches the TCP pose."""
        q_near = np.zeros(6) if q_near_rad is None else q_near_rad
        return self.ik(T_base_tcp, q_near) is not None


def _pose_close(T_a: np.ndarray, T_b: np.ndarray, tol_m: float) -> bool:
    """Whether two poses agree to `tol_m` in position and `tol_m` (rad-scaled) in rotation."""
    return bool(
        np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]) < tol_m
        and np.linalg.norm(T_a[:3, :3] - T_b[:3, :3]) < max(tol_m * 100, 1e-6)
    )
