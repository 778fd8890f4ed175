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


def _dh(theta: np.ndarray | float, d: float, a: float, alpha: float) -> np.ndarray:
    """Standard DH link transforms for joint angles `theta` (any shape S), (*S, 4, 4)."""
    theta = np.asarray(theta, dtype=float)
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    T = np.zeros((*theta.shape, 4, 4))
    T[..., 0, 0], T[..., 0, 1], T[..., 0, 2], T[..., 0, 3] = ct, -st * ca, st * sa, a * ct
    T[..., 1, 0], T[..., 1, 1], T[..., 1, 2], T[..., 1, 3] = st, ct * ca, -ct * sa, a * st
    T[..., 2, 1], T[..., 2, 2], T[..., 2, 3], T[..., 3, 3] = sa, ca, d, 1.0
    return T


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
        """Flange poses T_base_flange (..., 4, 4) for joint angles `q_rad` (..., 6)."""
        q = np.asarray(q_rad, dtype=float)
        T = np.broadcast_to(np.eye(4), (*q.shape[:-1], 4, 4))
        for i in range(6):
            T = T @ _dh(q[..., i], UR5E_D_M[i], UR5E_A_M[i], UR5E_ALPHA_RAD[i])
        return T

    def fk(self, q_rad: np.ndarray) -> np.ndarray:
        """TCP poses T_base_tcp (..., 4, 4) for joint angles `q_rad` (..., 6)."""
        return self.fk_flange(q_rad) @ self.T_flange_tcp

    def ik_all(self, T_base_tcp: np.ndarray) -> np.ndarray:
        """All analytic IK solutions (k, 6) of one pose in [-pi, pi), k <= 8 (empty when out of
        reach), in branch order (`ik_branches`)."""
        solutions = self.ik_branches(T_base_tcp)
        return solutions[~np.isnan(solutions).any(axis=1)]

    def ik_branches(self, T_base_tcp: np.ndarray) -> np.ndarray:
        """The eight analytic IK branches of each TCP pose (..., 4, 4): (..., 8, 6) joint angles
        in [-pi, pi), NaN rows where a branch has no solution.

        Follows the closed form for the UR geometry (shoulder angle from the wrist centre,
        wrist angles from the tool orientation, then the planar elbow); the branches are the
        two shoulders, each with two wrists, each with two elbows. At a wrist singularity
        (sin q5 = 0) q6 is set to 0.
        """
        d, a, alpha = UR5E_D_M, UR5E_A_M, UR5E_ALPHA_RAD
        T06 = np.asarray(T_base_tcp, dtype=float) @ np.linalg.inv(self.T_flange_tcp)
        R, p = T06[..., :3, :3], T06[..., :3, 3]
        p05 = p - d[5] * R[..., :, 2]
        r_xy = np.hypot(p05[..., 0], p05[..., 1])
        reach = r_xy >= abs(d[3]) + 1e-9
        with np.errstate(divide="ignore", invalid="ignore"):
            phi = np.arctan2(p05[..., 1], p05[..., 0])
            psi = np.arccos(np.clip(d[3] / np.where(reach, r_xy, 1.0), -1.0, 1.0))
            q1 = np.stack([phi + psi + np.pi / 2, phi - psi + np.pi / 2], axis=-1)  # (..., 2)
            s1, c1 = np.sin(q1), np.cos(q1)
            c5 = (p[..., 0, None] * s1 - p[..., 1, None] * c1 - d[3]) / d[5]
            wrist = reach[..., None] & (np.abs(c5) <= 1.0 + 1e-9)
            a5 = np.arccos(np.clip(c5, -1, 1))
            q5 = np.stack([a5, -a5], axis=-1)  # (..., 2, 2)
            s5 = np.sin(q5)
            s1, c1 = s1[..., None], c1[..., None]
            r = [[R[..., i, j, None, None] for j in range(3)] for i in range(3)]
            singular = np.abs(s5) < 1e-9
            safe_s5 = np.where(singular, 1.0, s5)
            q6 = np.where(
                singular,
                0.0,
                np.arctan2(
                    (-r[0][1] * s1 + r[1][1] * c1) / safe_s5,
                    (r[0][0] * s1 - r[1][0] * c1) / safe_s5,
                ),
            )
            q1b = np.broadcast_to(q1[..., None], q5.shape)
            T01 = _dh(q1b, d[0], a[0], alpha[0])
            T45, T56 = _dh(q5, d[4], a[4], alpha[4]), _dh(q6, d[5], a[5], alpha[5])
            T14 = np.linalg.inv(T01) @ T06[..., None, None, :, :] @ np.linalg.inv(T45 @ T56)
            x, y = T14[..., 0, 3], T14[..., 1, 3]  # the planar elbow lies in frame 1's x-y plane
            c3 = (x * x + y * y - a[1] ** 2 - a[2] ** 2) / (2 * a[1] * a[2])
            elbow = wrist[..., None] & (np.abs(c3) <= 1.0 + 1e-9)
            a3 = np.arccos(np.clip(c3, -1, 1))
            q3 = np.stack([a3, -a3], axis=-1)  # (..., 2, 2, 2)
            q2 = np.arctan2(y, x)[..., None] - np.arctan2(
                a[2] * np.sin(q3), a[1] + a[2] * np.cos(q3)
            )
            T12, T23 = _dh(q2, d[1], a[1], alpha[1]), _dh(q3, d[2], a[2], alpha[2])
            T34 = np.linalg.inv(T12 @ T23) @ T14[..., None, :, :]
            q4 = np.arctan2(T34[..., 1, 0], T34[..., 0, 0])
        shape = q3.shape
        joints = [np.broadcast_to(q[..., None], shape) for q in (q1b, q5, q6)]
        q = np.stack([joints[0], q2, q3, q4, joints[1], joints[2]], axis=-1)
        q = np.where(np.broadcast_to(elbow[..., None], shape)[..., None], _wrap(q), np.nan)
        return q.reshape(*shape[:-3], 8, 6)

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
        T = np.asarray(T_base_tcp, dtype=float)
        branches = self.ik_branches(T)
        matching = self._matching(branches, T, tol_m)
        q_near = np.asarray(q_near_rad, dtype=float)[None]
        q = self._nearest_each(branches[None], matching[None], q_near, weights)[0]
        return None if np.isnan(q).any() else q

    def ik_along(
        self, T_base_tcp: np.ndarray, q_start_rad: np.ndarray, tol_m: float = 1e-6
    ) -> np.ndarray:
        """The joints `ik` gives at each of the poses (n, 4, 4) in turn, each nearest the
        solution before it (the first nearest `q_start_rad`): (n, 6), NaN from the first pose
        without a solution on. One batch of branches for the whole path, and the choices made
        for all poses at once: each pose's nearest to the solutions found for the poses before
        it, again until none changes (then each is nearest the one before it, as in turn)."""
        T = np.asarray(T_base_tcp, dtype=float)
        branches = self.ik_branches(T)
        matching = self._matching(branches, T[:, None], tol_m)
        q_start = np.asarray(q_start_rad, dtype=float)
        out = self._nearest_each(branches, matching, np.broadcast_to(q_start, (len(T), 6)))
        for _ in range(len(T)):
            before = np.vstack([q_start, out[:-1]])
            again = self._nearest_each(branches, matching, before)
            if np.array_equal(again, out, equal_nan=True):
                break
            out = again
        missing = np.isnan(out).any(axis=1)
        if missing.any():
            out[int(np.argmax(missing)) :] = np.nan
        return out

    def _matching(self, branches: np.ndarray, T_base_tcp: np.ndarray, tol_m: float) -> np.ndarray:
        """Which branches (..., 8, 6) reach the poses T_base_tcp (broadcast to (..., 8, 4, 4))
        by their FK to `tol_m` (`_pose_close`): a check against the closed form's round-off
        near singularities."""
        fk = self.fk(np.nan_to_num(branches))
        position = np.linalg.norm(fk[..., :3, 3] - T_base_tcp[..., :3, 3], axis=-1) < tol_m
        rotation = np.linalg.norm(fk[..., :3, :3] - T_base_tcp[..., :3, :3], axis=(-2, -1))
        return position & (rotation < max(tol_m * 100, 1e-6)) & ~np.isnan(branches).any(axis=-1)

    def _nearest_each(
        self,
        branches: np.ndarray,
        matching: np.ndarray,
        q_near_rad: np.ndarray,
        weights: np.ndarray | None = None,
    ) -> np.ndarray:
        """For each of n poses, of its branches (n, 8, 6) that match it (n, 8), the copy
        (whole turns added, pulled back inside the limits) nearest its `q_near_rad` (n, 6):
        by the squared joint distance, or with `weights` (6,) the weighted sum of the joints'
        changes; the earlier branch on ties; NaN rows where none lies within the limits."""
        q_near = np.asarray(q_near_rad, dtype=float)[:, None, :]
        shifted = branches + 2 * np.pi * np.round((q_near - branches) / (2 * np.pi))
        shifted = self._within_limits(np.where(matching[..., None], shifted, 0.0))
        inside = matching & np.all(np.abs(shifted) <= self.joint_limits_rad + 1e-12, axis=-1)
        change = shifted - q_near
        if weights is None:
            cost = np.sum(change**2, axis=-1)
        else:
            cost = (np.abs(change).reshape(-1, 6) @ weights).reshape(change.shape[:-1])
        best = np.argmin(np.where(inside, cost, np.inf), axis=1)
        out = shifted[np.arange(len(best)), best]
        out[~inside.any(axis=1)] = np.nan
        return out

    def _within_limits(self, q_rad: np.ndarray) -> np.ndarray:
        """Each joint angle outside the limits taken whole turns back inside, where a turn
        can (the nearest copy of an angle may lie just outside)."""
        limits = self.joint_limits_rad
        while np.any(over := q_rad > limits):
            q_rad = np.where(over, q_rad - 2 * np.pi, q_rad)
        while np.any(under := q_rad < -limits):
            q_rad = np.where(under, q_rad + 2 * np.pi, q_rad)
        return q_rad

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
