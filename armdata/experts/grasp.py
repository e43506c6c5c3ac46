"""Grasp expert: a phase machine of minimum-jerk Cartesian segments solved with DLS IK, top-down.

above the cube (yaw matched to the cube modulo 90 deg) -> descend -> close -> lift -> hold.
"""

from __future__ import annotations

import numpy as np

from armdata.envs.grasp import GraspTask
from armdata.experts.base import Expert, min_jerk
from armdata.experts.ik import IKSolver, topdown_quat

_ABOVE = 0.12  # m above the cube's centre before descending
_CLOSE_STEPS = 8  # control steps with the gripper closing before lifting


class GraspExpert(Expert):
    def reset(self) -> None:
        env = self.env
        task: GraspTask = env.task
        ik = IKSolver(env.physics)
        obj, yaw = task.object_pose(env.physics)
        q0 = env.command.copy()
        ik.fk(q0)
        R = ik.data.site_xmat[env.physics.tcp].reshape(3, 3)
        cur_yaw = float(np.arctan2(R[1, 0], R[0, 0]))
        # the cube is symmetric every 90 deg: pick the grasp yaw closest to the gripper's current yaw
        cands = yaw + np.arange(-4, 5) * np.pi / 2
        grasp_yaw = float(cands[np.argmin(np.abs(np.angle(np.exp(1j * (cands - cur_yaw)))))])
        quat = topdown_quat(grasp_yaw)
        above = np.array([obj[0], obj[1], obj[2] + _ABOVE])
        grasp = np.array([obj[0], obj[1], obj[2] + 0.005])
        lift = np.array([obj[0], obj[1], task.rest_z + task.cfg.lift_height + 0.06])
        q_above, _ = ik.solve(above, quat, q0, iters=200)
        # home -> above in joint space (one IK branch, no flips); descend and lift as Cartesian lines
        plan = [(q, False) for q in self._joint_move(q0, q_above)]
        q = q_above
        for a, b, closed, n in ((above, grasp, False, 14), (grasp, lift, True, 18)):
            if closed:
                plan += [(q, True)] * _CLOSE_STEPS
            for s in min_jerk(np.arange(1, n + 1) / n):
                q, _ = ik.solve(a + s * (b - a), quat, q, iters=30)
                plan.append((q, closed))
        qs = np.array([p for p, _ in plan])
        self.plan = self.retime_with(qs, np.array([g for _, g in plan]))
        self.k = 0

    def _joint_move(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        n = max(6, int(np.ceil(np.abs(b - a).max() / (0.6 * self.max_step))))
        s = min_jerk(np.arange(1, n + 1) / n)[:, None]
        return a + s * (b - a)

    def retime_with(self, plan: np.ndarray, grip: np.ndarray) -> list[tuple[np.ndarray, bool]]:
        out = []
        prev = self.env.command.copy()
        for q, g in zip(plan, grip):
            seg = self.retime(np.stack([prev, q]))[1:]
            out.extend((s, bool(g)) for s in seg)
            prev = q
        return out

    def desired(self) -> tuple[np.ndarray, bool]:
        q, g = self.plan[min(self.k, len(self.plan) - 1)]
        self.k += 1
        return q, g
