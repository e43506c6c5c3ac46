"""Damped-least-squares inverse kinematics on the TCP site (mj_jacSite; ~55 us per iteration here).

Chosen over mink (146 us/iteration, extra solver dependencies) because the experts only need unconstrained
tabletop targets plus joint-limit clipping; both solve them reliably (shared/notes/mujoco-arm.md section 5).
"""

from __future__ import annotations

import mujoco
import numpy as np

from armdata.sim.physics import ArmPhysics


def topdown_quat(yaw: float) -> np.ndarray:
    """World orientation (w, x, y, z) of a TCP frame whose z points straight down, rotated `yaw` about world z."""
    # R = Rz(yaw) @ Rx(pi): tool z = -world z
    q_yaw = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    q_flip = np.array([0.0, 1.0, 0.0, 0.0])
    out = np.empty(4)
    mujoco.mju_mulQuat(out, q_yaw, q_flip)
    return out


class IKSolver:
    def __init__(self, physics: ArmPhysics, damping: float = 0.05, max_step: float = 0.2):
        self.p = physics
        self.data = mujoco.MjData(physics.model)  # scratch: never touches the episode's data
        self.damping = damping
        self.max_step = max_step
        self._jacp = np.zeros((3, physics.model.nv))
        self._jacr = np.zeros((3, physics.model.nv))

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP position (3,) and orientation quaternion (4,) at arm configuration q."""
        d = self.data
        d.qpos[self.p.qpos_idx] = q
        mujoco.mj_kinematics(self.p.model, d)
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, d.site_xmat[self.p.tcp])
        return d.site_xpos[self.p.tcp].copy(), quat

    def position_step(self, q: np.ndarray, target: np.ndarray, max_dist: float, n_joints: int = 5
                      ) -> tuple[float, np.ndarray]:
        """Resolved-rate control: (TCP distance to `target` at q, the damped least-squares joint step (6,) that
        moves the TCP towards it by at most `max_dist`), with the first `n_joints` joints (5: joint 6 only spins
        the tool about its axis)."""
        return self.dls_step(*self.tcp_jacobian(q, n_joints), target, max_dist)

    def tcp_jacobian(self, q: np.ndarray, n_joints: int = 5) -> tuple[np.ndarray, np.ndarray]:
        """(TCP position (3,), its position Jacobian (3, n_joints) in the first n_joints joints) at q: one
        kinematics pass, for a caller that picks the target from where the TCP is (then `dls_step`)."""
        p, d = self.p, self.data
        d.qpos[p.qpos_idx] = q
        mujoco.mj_kinematics(p.model, d)
        mujoco.mj_comPos(p.model, d)
        mujoco.mj_jacSite(p.model, d, self._jacp, self._jacr, p.tcp)
        return d.site_xpos[p.tcp].copy(), self._jacp[:, p.dof_idx][:, :n_joints]

    def dls_step(self, tcp: np.ndarray, J: np.ndarray, target: np.ndarray, max_dist: float
                 ) -> tuple[float, np.ndarray]:
        """`position_step` from the TCP position and Jacobian of `tcp_jacobian`."""
        e = target - tcp
        dist = float(np.linalg.norm(e))
        v = e if dist <= max_dist else e * (max_dist / dist)
        dq = np.zeros(len(self.p.dof_idx))
        dq[:J.shape[1]] = J.T @ np.linalg.solve(J @ J.T + self.damping**2 * np.eye(3), v)
        return dist, dq

    def solve(self, pos: np.ndarray, quat: np.ndarray | None, q0: np.ndarray, iters: int = 50,
              tol_pos: float = 1e-4, tol_rot: float = 1e-3, rot_weight: float = 1.0) -> tuple[np.ndarray, bool]:
        """Joint angles reaching TCP `pos` (and `quat`, if given) from warm start q0; (q, converged)."""
        p, d = self.p, self.data
        q = np.array(q0, dtype=float)
        err = np.zeros(6)
        cur = np.empty(4)
        rot = np.empty(3)
        for _ in range(iters):
            d.qpos[p.qpos_idx] = q
            mujoco.mj_kinematics(p.model, d)
            mujoco.mj_comPos(p.model, d)
            err[:3] = pos - d.site_xpos[p.tcp]
            if quat is not None:
                mujoco.mju_mat2Quat(cur, d.site_xmat[p.tcp])
                mujoco.mju_subQuat(rot, quat, cur)
                # subQuat gives the rotation in the current TCP frame; the Jacobian is in world coordinates
                err[3:] = rot_weight * (d.site_xmat[p.tcp].reshape(3, 3) @ rot)
            else:
                err[3:] = 0
            if np.linalg.norm(err[:3]) < tol_pos and (quat is None or np.linalg.norm(err[3:]) < tol_rot):
                return q, True
            mujoco.mj_jacSite(p.model, d, self._jacp, self._jacr, p.tcp)
            J = np.vstack([self._jacp[:, p.dof_idx], rot_weight * self._jacr[:, p.dof_idx]])
            if quat is None:
                J, e = J[:3], err[:3]
            else:
                e = err
            dq = J.T @ np.linalg.solve(J @ J.T + self.damping**2 * np.eye(len(e)), e)
            n = np.abs(dq).max()
            if n > self.max_step:
                dq *= self.max_step / n
            q = np.clip(q + dq, p.joint_low, p.joint_high)
        return q, False
