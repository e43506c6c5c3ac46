"""What the classic baselines (`pid`, `fuzzy`) share: reading the raw sensor vector, the robot's own kinematic
model, and each task's waypoints.

What a classic controller may use, and nothing else:

* the raw observation vector handed to `__call__` (the channels of `env.unwrapped.sensor_names`, with the
  recipe's sensor noise, spikes and dropped readings): `SensorReader` holds the last valid value of a dropped
  (NaN) reading and rejects a physical reading that jumps further in one step than the arm can move (a spike);
* the robot's own kinematic model, an arm with nothing else in its scene, built from the public `EnvConfig`
  (`sim.arm`): `ArmModel` (forward kinematics, damped-least-squares IK, the arm geoms' clearance from spheres).
  It never sees the episode's scene: the object, goal, obstacles and targets come from the observation only;
* the task's public rules in `EnvConfig.task` (goal tolerance, lift height) and the command codec (`actions`).

`controller_env(env)` is the whole of what a factory reads from the environment it is given: its config and its
channel names (tests hand a stub with nothing else).

Waypoints (`Route`), one kind per task, are functions of the observation and the controller's own state:

* grasp: above the cube (12 cm, top-down, yaw matched to the cube modulo 90 deg) -> descend -> close -> lift;
* path_planning: the straight segment to the goal if the TCP's segment clears every observed sphere by
  `margin`, else the shortest of a few via paths (over the obstacles, or beside them) that does, from the TCP
  position and the observed obstacles at the first step (only the TCP's path is checked, not the arm's links);
* dynamic_obstacles: straight to the goal (the obstacles' observed positions and velocities go to the motion
  layer: the PID's wait rule, the fuzzy controller's clearance);
* delayed_reach: hold the home joint targets while `go` is off; the cue is seen only during the first second and
  is latched then (the controller's own state, like a PID's setpoint); after `go`, straight to the latched target.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from armdata.actions import CommandCodec
from armdata.experts.ik import IKSolver, topdown_quat
from armdata.experts.planning import ArmGeometry, point_segment_distance
from armdata.sim.physics import ArmPhysics
from armdata.sim.scene import SceneSpec

TASK_CHANNELS = {
    "grasp": ("object_pos", "object_yaw"),
    "path_planning": ("goal_pos", "obstacle", "start_pos"),
    "dynamic_obstacles": ("goal_pos", "obstacle"),
    "delayed_reach": ("target", "cue", "go"),
}
# largest believable change of a physical reading in one 0.1 s step (bigger: a spike, held over); the arm's
# commands move a joint at most 0.06 rad per step
_MAX_JUMP = {"joint_pos.": 0.3, "tcp_pos.": 0.15}
_SPIKE_ACCEPT = 3  # a jump seen this many steps in a row is real, not a spike


def controller_env(env):
    """(EnvConfig, channel names) of `env`: all a classic baseline's factory reads from its environment."""
    u = getattr(env, "unwrapped", env)
    return u.config, list(u.sensor_names)


class SensorReader:
    """The raw vector, cleaned online: a NaN (dropped) reading holds the channel's last valid value, a physical
    reading that jumps further than `_MAX_JUMP` in one step is a spike and holds it too (unless the jump persists
    for `_SPIKE_ACCEPT` steps). A channel never read valid stays NaN."""

    def __init__(self, names: list[str]):
        self.names = list(names)
        self.max_jump = np.array([next((v for p, v in _MAX_JUMP.items() if n.startswith(p)), np.inf)
                                  for n in self.names])
        self.reset()

    def reset(self) -> None:
        self.last = np.full(len(self.names), np.nan)
        self._held = np.zeros(len(self.names), dtype=np.int64)

    def index(self, prefix: str) -> np.ndarray:
        """Indices of the channels whose names start with `prefix`, in observation order."""
        return np.array([i for i, n in enumerate(self.names) if n.startswith(prefix)], dtype=np.int64)

    def update(self, raw: np.ndarray) -> np.ndarray:
        x = np.asarray(raw, dtype=np.float64)
        if x.shape != (len(self.names),):
            raise ValueError(f"raw sensor vector of shape {x.shape}, expected ({len(self.names)},)")
        bad = ~np.isfinite(x)
        seen = np.isfinite(self.last)
        jump = seen & ~bad & (np.abs(np.where(bad, 0.0, x) - np.where(seen, self.last, 0.0)) > self.max_jump)
        self._held = np.where(jump, self._held + 1, 0)
        spike = jump & (self._held < _SPIKE_ACCEPT)
        keep = bad | spike
        self.last = np.where(keep, self.last, x)
        return self.last.copy()


class ArmModel:
    """The robot's own kinematic model: the arm of `env_config.sim.arm` in an empty scene (no object, goal,
    obstacle or target: those come from the observation)."""

    def __init__(self, env_config):
        self.physics = ArmPhysics(env_config.sim.arm, env_config.sim.physics_dt, SceneSpec())
        self.ik = IKSolver(self.physics)
        self.geometry = ArmGeometry(self.physics)
        self.low, self.high = self.physics.joint_low, self.physics.joint_high

    def fk(self, q: np.ndarray) -> np.ndarray:
        return self.ik.fk(q)[0]

    def tool_yaw(self, q: np.ndarray) -> float:
        self.ik.fk(q)
        R = self.ik.data.site_xmat[self.physics.tcp].reshape(3, 3)
        return float(np.arctan2(R[1, 0], R[0, 0]))

    def solve(self, pos: np.ndarray, quat: np.ndarray | None, q0: np.ndarray, iters: int = 30) -> np.ndarray:
        return self.ik.solve(pos, quat, q0, iters=iters)[0]

    def clearance(self, q: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> float:
        """Smallest gap (m) between the arm's geoms at q and the spheres (inf without spheres)."""
        if len(radii) == 0:
            return np.inf
        C, R = self.geometry.poses(q)
        return self.geometry.clearance(centres, radii, C[0], R[0])

    def clearance_gradient(self, q: np.ndarray, centres: np.ndarray, radii: np.ndarray, eps: float = 1e-3
                           ) -> tuple[float, np.ndarray]:
        """(clearance at q, its gradient in the joints (6,), by central differences)."""
        c0 = self.clearance(q, centres, radii)
        g = np.zeros(len(q))
        if not np.isfinite(c0):
            return c0, g
        for j in range(len(q)):
            e = np.zeros(len(q))
            e[j] = eps
            g[j] = (self.clearance(q + e, centres, radii) - self.clearance(q - e, centres, radii)) / (2 * eps)
        return c0, g


@dataclass
class Goal:
    """What a route asks of the motion layer this step: hold joint targets `hold_q`, or move the TCP along the
    straight segment `start` -> `pos` (orientation `quat`, None = position only); gripper closed or not."""

    pos: np.ndarray | None = None
    start: np.ndarray | None = None
    quat: np.ndarray | None = None
    gripper: bool = False
    hold_q: np.ndarray | None = None
    final: bool = True  # the last waypoint (a via is passed at `via_tolerance`, the last one is tracked)


@dataclass
class RouteParams:
    """Waypoint geometry (the tolerances at which a phase is done), shared by both controllers."""

    above: float = 0.12  # grasp: m above the cube's centre before descending
    grasp_dz: float = 0.005  # grasp: m above the cube's centre at the grasp
    lift_extra: float = 0.06  # grasp: m past the required lift
    close_steps: int = 8  # grasp: control steps closing before the lift
    phase_tolerance: float = 0.012  # grasp: m from the phase's point for it to be done
    via_tolerance: float = 0.03  # path_planning: m from a via for the next one to start
    margin: float = 0.05  # path_planning: clearance (m) the TCP's path must keep from each observed sphere
    arm_margin: float = 0.01  # path_planning: clearance (m) the arm (own model, IK along the path) must keep


class Observation:
    """Named views of one cleaned observation vector."""

    def __init__(self, reader: SensorReader, task: str):
        self.reader = reader
        self.task = task
        self.i_q = reader.index("joint_pos.")
        self.i_cmd = reader.index("joint_cmd.")
        self.i_tcp = reader.index("tcp_pos.")
        idx = reader.index
        if task == "grasp":
            self.i_obj, self.i_yaw = idx("object_pos."), idx("object_yaw.")
        elif task in ("path_planning", "dynamic_obstacles"):
            self.i_goal = idx("goal_pos.")
            self.i_obs = idx("obstacle")
            self.obs_width = 4 if task == "path_planning" else 6
        else:
            self.i_targets, self.i_cue, self.i_go = idx("target"), idx("cue."), idx("go")

    def set(self, x: np.ndarray) -> None:
        self.x = x

    @property
    def q_cmd(self) -> np.ndarray:
        return self.x[self.i_cmd]

    def q_measured(self) -> np.ndarray:
        """Joint positions (held over dropped readings; the command target where a channel was never read)."""
        q = self.x[self.i_q]
        return np.where(np.isfinite(q), q, self.q_cmd)

    def obstacles(self) -> np.ndarray:
        """(n, 4) x, y, z, r of the observed static spheres (path_planning; empty slots dropped) or (n, 6)
        x, y, z, vx, vy, vz of the moving ones (dynamic_obstacles)."""
        o = self.x[self.i_obs].reshape(-1, self.obs_width)
        if self.task == "path_planning":
            return o[o[:, 3] > 0]
        return o[np.any(o[:, :3] != 0, axis=1)]


class Route:
    """A task's waypoints from the observation (see the module docstring); `goal(obs, tcp)` each step."""

    def __init__(self, task: str, env_config, model: ArmModel, params: RouteParams):
        self.task, self.cfg, self.model, self.p = task, env_config, model, params
        self.topdown = env_config.sim.arm == "spherical_wrist"
        self.reset()

    def reset(self) -> None:
        self.k = 0  # control steps so far
        self.phase = 0
        self.phase_start = None  # TCP position where the current phase began
        self.points: list[np.ndarray] = []
        self.quat = None
        self.cued: int | None = None
        self.home_q = None
        self.close_left = self.p.close_steps

    # --- per step ----------------------------------------------------------------------------------------------
    def goal(self, obs: Observation, tcp: np.ndarray) -> Goal:
        if self.k == 0:
            self.home_q = obs.q_cmd.copy()
            self.phase_start = tcp.copy()
        self.k += 1
        return getattr(self, f"_{self.task}")(obs, tcp)

    def _advance(self, tcp: np.ndarray) -> None:
        self.phase += 1
        self.phase_start = tcp.copy()

    def _grasp(self, obs: Observation, tcp: np.ndarray) -> Goal:
        p = self.p
        if not self.points:
            obj = obs.x[obs.i_obj]
            c4, s4 = obs.x[obs.i_yaw]
            # the cube looks the same every 90 deg: of its yaws, the one closest to the tool's current yaw
            cur = self.model.tool_yaw(obs.q_cmd)
            yaws = np.arctan2(s4, c4) / 4 + np.arange(-4, 5) * np.pi / 2
            yaw = float(yaws[np.argmin(np.abs(np.angle(np.exp(1j * (yaws - cur)))))])
            self.quat = topdown_quat(yaw) if self.topdown else None
            rest_z = float(obj[2])
            self.points = [obj + [0, 0, p.above], obj + [0, 0, p.grasp_dz],
                           np.array([obj[0], obj[1], rest_z + self.cfg.task.lift_height + p.lift_extra])]
        if self.phase in (0, 1) and np.linalg.norm(tcp - self.points[self.phase]) < p.phase_tolerance:
            self._advance(tcp)
        if self.phase == 2:  # closing at the grasp point
            self.close_left -= 1
            if self.close_left < 0:
                self._advance(tcp)
            else:
                return Goal(self.points[1], self.phase_start, self.quat, gripper=True)
        i = {0: 0, 1: 1, 3: 2}[self.phase]
        return Goal(self.points[i], self.phase_start, self.quat, gripper=self.phase >= 2, final=self.phase == 3)

    def _reach(self, tcp: np.ndarray) -> Goal:
        while self.phase < len(self.points) - 1 and np.linalg.norm(tcp - self.points[self.phase]) < self.p.via_tolerance:
            self._advance(tcp)
        final = self.phase == len(self.points) - 1
        return Goal(self.points[self.phase], self.phase_start, None, final=final)

    def _path_planning(self, obs: Observation, tcp: np.ndarray) -> Goal:
        if not self.points:
            o = obs.obstacles()
            self.points = via_path(tcp, obs.x[obs.i_goal], o[:, :3], o[:, 3], self.p.margin, self.model,
                                   obs.q_cmd, self.p.arm_margin)
        return self._reach(tcp)

    def _dynamic_obstacles(self, obs: Observation, tcp: np.ndarray) -> Goal:
        if not self.points:
            self.points = [obs.x[obs.i_goal].copy()]
        return self._reach(tcp)

    def _delayed_reach(self, obs: Observation, tcp: np.ndarray) -> Goal:
        cue = obs.x[obs.i_cue]
        if self.cued is None and np.any(cue > 0.5):
            self.cued = int(np.argmax(cue))  # latched: the cue channels go dark after the first second
        if obs.x[obs.i_go][0] < 0.5 or self.cued is None:
            return Goal(hold_q=self.home_q)
        if self.phase == 0:
            self._advance(tcp)
        target = obs.x[obs.i_targets].reshape(-1, 3)[self.cued]
        return Goal(target, self.phase_start, topdown_quat(0.0) if self.topdown else None)

    def others(self, obs: Observation) -> np.ndarray:
        """delayed_reach: the targets that were not cued (touching one fails), (n - 1, 3)."""
        t = obs.x[obs.i_targets].reshape(-1, 3)
        return np.delete(t, self.cued, axis=0) if self.cued is not None else t


def _polyline_clear(points: list[np.ndarray], centres: np.ndarray, radii: np.ndarray, margin: float) -> bool:
    for a, b in zip(points[:-1], points[1:]):
        if len(radii) and np.any(point_segment_distance(centres, a[None], b[None]) < radii + margin):
            return False
    return True


def arm_path_clearance(model: ArmModel, q0: np.ndarray, points: list[np.ndarray], centres: np.ndarray,
                       radii: np.ndarray, step: float = 0.02, floor: float = -np.inf) -> float:
    """Smallest clearance of the arm's geoms (own model) from the spheres along the TCP polyline `points` (from
    the TCP at q0), IK-solved every `step` m with the controller's own solver (position only, warm-started);
    stops early below `floor`."""
    q, worst = np.array(q0, dtype=float), np.inf
    for a, b in zip(points[:-1], points[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        for s in np.arange(1, n + 1) / n:
            q = model.solve(a + s * (b - a), None, q)
            worst = min(worst, model.clearance(q, centres, radii))
            if worst < floor:
                return worst
    return worst


def via_path(start: np.ndarray, goal: np.ndarray, centres: np.ndarray, radii: np.ndarray, margin: float,
             model: ArmModel | None = None, q0: np.ndarray | None = None, arm_margin: float = 0.01
             ) -> list[np.ndarray]:
    """Waypoints from `start` to `goal` (excluding start), from the observation alone: the straight segment, over
    the obstacles (up, across, down), or one via beside the line (above, below, left, right or diagonal of a
    blocking sphere, at its radius + margin + 5/10/15 cm). Of those whose TCP polyline clears every sphere by
    `margin`, the shortest whose arm (own model, IK along the path from q0) clears them by `arm_margin`; if none
    does, the one whose arm clearance is largest; with no `model`, the shortest TCP-clear one."""
    goal = np.asarray(goal, dtype=float)
    start = np.asarray(start, dtype=float)
    cands = [[start, goal]]
    if len(radii):
        top = float(np.max(centres[:, 2] + radii)) + margin + 0.02
        h = max(top, start[2], goal[2])
        cands.append([start, np.array([start[0], start[1], h]), np.array([goal[0], goal[1], h]), goal])
        d = goal - start
        u = d / max(np.linalg.norm(d), 1e-9)
        side = np.cross(u, [0.0, 0.0, 1.0])
        side = side / max(np.linalg.norm(side), 1e-9)
        up = np.cross(side, u)
        dirs = [up, side, -side, -up] + [(a + b) / np.sqrt(2) for a in (up, -up) for b in (side, -side)]
        blocking = point_segment_distance(centres, start[None], goal[None]) < radii + margin
        for c, r in zip(centres[blocking], radii[blocking]):
            s = float(np.clip(np.dot(c - start, u), 0.0, np.linalg.norm(d)))
            base = start + s * u
            for direction in dirs:
                for extra in (0.05, 0.10, 0.15):
                    # a via beside the sphere: its centre's side of the line pushed out to radius + margin + extra
                    via = base + direction * (np.dot(c - base, direction) + r + margin + extra)
                    if via[2] >= 0.05:
                        cands.append([start, via, goal])
    ok = [c for c in cands if _polyline_clear(c, centres, radii, margin)]
    ok.sort(key=lambda c: sum(np.linalg.norm(b - a) for a, b in zip(c[:-1], c[1:])))
    if not ok:
        return [goal]
    best = ok[0]
    if model is not None and len(radii):
        best_c = -np.inf
        for c in ok:
            clear = arm_path_clearance(model, q0, c, centres, radii, floor=max(best_c, arm_margin))
            if clear >= arm_margin:
                best = c
                break
            if clear > best_c:
                best, best_c = c, clear
    return [np.asarray(p, dtype=float) for p in best[1:]]


class ClassicController:
    """The controller protocol for a classic baseline: raw vector -> `SensorReader` -> `Route` -> `move` (the
    subclass's motion layer: a desired joint-target change) -> `CommandCodec.encode` (nearest bins)."""

    cameras: tuple[str, ...] = ()
    image_size = None

    def __init__(self, env, route_params: RouteParams | None = None):
        self.env_config, names = controller_env(env)
        self.task = self.env_config.task.name
        self.names = names
        self.codec = CommandCodec(self.env_config.actions, n_joints=6)
        self.max_delta = float(self.env_config.actions.max_delta)
        self.dt = 1.0 / self.env_config.sim.control_hz
        self.model = ArmModel(self.env_config)
        self.reader = SensorReader(names)
        self.obs = Observation(self.reader, self.task)
        self.route = Route(self.task, self.env_config, self.model, route_params or RouteParams())

    def check_channels(self, names: list[str]) -> None:
        if list(names) != self.names:
            raise ValueError(f"this controller was built for the channels {self.names}, the environment has "
                             f"{list(names)}")
        missing = [p for p in TASK_CHANNELS[self.task] if not any(n.startswith(p) for n in names)]
        if missing:
            raise ValueError(f"no channel starting with {missing} for task {self.task!r}")

    def reset(self) -> None:
        self.reader.reset()
        self.route.reset()

    def measured_tcp(self) -> np.ndarray:
        return self.model.fk(self.q_meas)

    def __call__(self, raw: np.ndarray, frames: dict[str, np.ndarray] | None = None) -> np.ndarray:
        self.obs.set(self.reader.update(raw))
        self.q_meas = self.filter_joints(self.obs.q_measured())
        goal = self.route.goal(self.obs, self.measured_tcp())
        dq = np.asarray(self.move(goal), dtype=np.float64)
        # never past a joint limit (that is an "unexpected action"), never more than the largest bin
        q_cmd = self.obs.q_cmd
        dq = np.clip(q_cmd + dq, self.model.low, self.model.high) - q_cmd
        dq = np.clip(dq, -self.max_delta, self.max_delta)
        return np.asarray(self.codec.encode(dq, goal.gripper), dtype=np.int64)

    def filter_joints(self, q: np.ndarray) -> np.ndarray:
        return q

    def move(self, goal: Goal) -> np.ndarray:
        raise NotImplementedError
