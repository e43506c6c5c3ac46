"""`pid`: joint-space PID control tracking IK targets along straight Cartesian segments.

Each step the task's route (`armdata.baselines.common.Route`) gives a segment (from where the TCP was when the
phase began to the phase's waypoint: above the cube, the grasp, the lift; the vias and the goal; the latched
target). The reference is the point `lead` metres along that segment beyond the measured TCP's projection on it
(a carrot, so the TCP follows the straight line at a pace the servos can keep), solved into joint targets by
damped-least-squares IK on the robot's own model (top-down for grasp and delayed_reach). One `simple_pid.PID`
per joint, on that joint's measured position (the encoder channel, held over dropped readings and spikes, then
low-passed with `alpha`), outputs the joint-target change of the step (rad), clipped to the largest bin and
quantised to the nearest bins by `CommandCodec.encode`. While the route holds (delayed_reach before `go`) the
setpoint is the home joint targets.

dynamic_obstacles adds a wait rule (`wait_clearance`): when the arm, at the next IK reference, would come within
that clearance of an obstacle's position predicted `wait_horizon` s ahead from its observed velocity, the
reference stays at the current command target (the PID holds) instead of advancing.

Gains: `PIDParams` defaults, per task in `PARAMS`, chosen on tuning seeds 0..29 (below HELD_OUT_SEED); the grid
and the success of each setting: docs/experiments/baselines.md ("pid").
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from simple_pid import PID

from armdata.baselines.common import ClassicController, Goal, RouteParams


@dataclass(frozen=True)
class PIDParams:
    # the step's joint-target change (rad) = kp * e + ki * integral(e dt) + kd * d(measured)/dt (simple-pid:
    # derivative on measurement, integral clamped with the output at the largest bin); e = setpoint - measured
    kp: float = 0.6  # rad of target change per rad of error
    ki: float = 0.0  # 1/s
    kd: float = 0.0  # s
    alpha: float = 0.5  # low-pass weight of the new joint reading (1 = raw)
    lead: float = 0.04  # m: how far the reference runs ahead of the TCP along the segment
    wait_clearance: float = 0.0  # dynamic_obstacles: m (0 = no wait rule)
    wait_horizon: float = 0.5  # s ahead the obstacles are predicted for the wait rule
    route: RouteParams = field(default_factory=RouteParams)


# Tuned on seeds 0..29 by coordinate search (docs/experiments/baselines.md, "pid"; ties go to the first setting
# of the grid). Fields not named keep the defaults above.
PARAMS: dict[str, PIDParams] = {
    "grasp": PIDParams(kp=0.3, alpha=0.6, ki=0.0, kd=0.0),  # 30/30
    "path_planning": PIDParams(kp=0.3, lead=0.08),  # 23/30 (route margin 0.05, arm margin 0.01)
    "dynamic_obstacles": PIDParams(wait_clearance=0.1, wait_horizon=0.6),  # 3/30
    "delayed_reach": PIDParams(kp=0.3, alpha=0.3),  # 30/30 at a 30 s delay
}


class PIDController(ClassicController):
    """Joint-space PID on IK targets (see the module docstring). `params` overrides the task's tuned `PARAMS`."""

    def __init__(self, env, params: PIDParams | None = None, **overrides):
        from armdata.baselines.common import controller_env

        task = controller_env(env)[0].task.name
        self.params = replace(params or PARAMS[task], **overrides)
        super().__init__(env, self.params.route)
        p = self.params
        self.pids = [PID(p.kp / self.dt, p.ki / self.dt, p.kd / self.dt, setpoint=0.0, sample_time=None,
                         output_limits=(-self.max_delta / self.dt, self.max_delta / self.dt))
                     for _ in range(6)]

    def reset(self) -> None:
        super().reset()
        for pid in self.pids:
            pid.reset()
        self.q_filt = None
        self.q_ref = None

    def filter_joints(self, q: np.ndarray) -> np.ndarray:
        a = self.params.alpha
        self.q_filt = q.copy() if self.q_filt is None else a * q + (1 - a) * self.q_filt
        return self.q_filt

    def reference(self, goal: Goal) -> np.ndarray:
        """The joint setpoint of this step."""
        if goal.hold_q is not None:
            return goal.hold_q
        tcp = self.measured_tcp()
        a, b = goal.start, goal.pos
        ab = b - a
        length = float(np.linalg.norm(ab))
        if length < 1e-9:
            point = b
        else:
            s = float(np.clip(np.dot(tcp - a, ab) / length + self.params.lead, 0.0, length))
            point = a + ab * (s / length)
        warm = self.q_ref if self.q_ref is not None else self.obs.q_cmd
        q = self.model.solve(point, goal.quat, warm)
        if self.params.wait_clearance > 0 and self.task == "dynamic_obstacles" and self.blocked(q):
            q = self.obs.q_cmd.copy()
        self.q_ref = q
        return q

    def blocked(self, q: np.ndarray) -> bool:
        o = self.obs.obstacles()
        if len(o) == 0:
            return False
        radius = self.env_config.task.obstacle_radius
        ahead = o[:, :3] + self.params.wait_horizon * o[:, 3:]
        # blocked when moving on brings the arm closer than the clearance to where an obstacle will be, and
        # staying would not be closer still
        c_next = self.model.clearance(q, ahead, np.full(len(o), radius))
        c_stay = self.model.clearance(self.obs.q_cmd, ahead, np.full(len(o), radius))
        return c_next < self.params.wait_clearance and c_next < c_stay

    def move(self, goal: Goal) -> np.ndarray:
        ref = self.reference(goal)
        out = np.empty(6)
        for j, pid in enumerate(self.pids):
            pid.setpoint = float(ref[j])
            out[j] = pid(float(self.q_meas[j]), dt=self.dt)
        return out * self.dt  # rad/s -> rad per step
