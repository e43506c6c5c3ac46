"""Classic tabular Q-learning (the paper's "classic Q-learning" baseline, 4.2-4.4): a discretised state read from
the raw observation, a small set of Cartesian moves, epsilon-greedy Q-learning on the task's own reward (3.3.3).

    armdata train-baseline qlearning --task grasp [--episodes 1500] [--output FILE]   # -> pretrained/baselines/
    armdata eval qlearning --task grasp --episodes 50 --workers 1                    # loads the saved table

State (`QSpec.state`), from the raw sensor vector only (no simulator state):
  * the TCP, by the arm's D-H forward kinematics (armdata.sim.dh, plus the TCP offset) of the exact `joint_cmd`
    channels (the integrated servo targets the robot commanded), and the target's offset from it binned per axis
    into 7 bins (`offset_edges`: 25, 8, 1.5 cm; 1.2 cm for grasp): the goal (`goal_pos`, path_planning / dynamic_obstacles), the cube (`object_pos`
    + 5 mm, grasp), the cued target (delayed_reach);
  * grasp: also the gripper command (`gripper.cmd`) and the cube's lift above its resting height (`object_pos.z`,
    3 bins);
  * path_planning / dynamic_obstacles: the nearest obstacle's clearance from the TCP (`obstacle<k>.*`; radius
    from the `r` channel, or the task config's fixed radius for dynamic_obstacles) in 3 bins (`clear_edges`) and,
    when it is near, the dominant axis and sign of the direction to it (6), and for dynamic_obstacles whether it
    is closing in (relative velocity along that direction, 2);
  * delayed_reach: the go signal, and the cued target, latched by the controller from the `cue.<k>` channels
    during the first second (the cue is shown only then): which target is part of the controller's own state,
    kept through the delay (a perfect one-slot memory, not learned; the table only learns to wait and reach).
Actions (`QSpec.actions`): move the TCP 2 cm along +-x / +-y / +-z (damped least-squares IK on the D-H Jacobian,
keeping the tool's orientation: top-down at the cube's yaw for grasp, the first step's orientation otherwise;
quantised to the command bins by `armdata.actions.CommandCodec.encode_tracking`), `hold` (delayed_reach: wait
for the go signal), `close` / `open` the gripper (grasp).

Training: `train(task, episodes)` on seeds 0.. (below the held-out 1,000,000), in the task's dataset-recipe env
(recipes/TASK.yaml, its sensor noise; the channels read are exact ones; DelayedReach with a 3 s delay, which its
state cannot tell from 30-90 s), alpha 0.1, gamma 0.95, epsilon falling
linearly from 0.3 to 0.02, ties broken at random while training and by the lowest action index when acting. The
table (npz) keeps the spec, the counts, the training budget and its success curve per chunk of episodes.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from armdata.actions import ActionConfig, CommandCodec
from armdata.constants import TASKS
from armdata.errors import ConfigError
from armdata.sim.dh import TABLES, DHTable

PROG = "armdata train-baseline"
REPO = Path(__file__).resolve().parents[2]
DEFAULT_DIR = REPO / "pretrained" / "baselines"
TABLE_DIR_ENV = "ARMDATA_QLEARNING_DIR"  # where `armdata eval qlearning` looks for the tables, if set
FORMAT = 1
MOVES = ("+x", "-x", "+y", "-y", "+z", "-z")
DEFAULT_EPISODES = {"grasp": 800, "path_planning": 500, "dynamic_obstacles": 150, "delayed_reach": 300}  # shipped
# DelayedReach trains with a 3 s delay: the table's state (go signal, latched cue) cannot tell a 3 s wait from a
# 90 s one, and epsilon-greedy exploration through a 30 s wait leaves the home ball in nearly every episode
DEFAULT_ENV_OVERRIDES = {"delayed_reach": ["--env.task.delay_s=3"]}

SEES = ("the raw sensor vector only: joint_cmd (-> the TCP by D-H forward kinematics), gripper.cmd and the task's "
        "exact channels (object_pos/object_yaw, goal_pos, obstacle<k>, target<k>, cue.<k>, go), binned into a table "
        "state; DelayedReach's cue is latched by the controller in its first second")
SEEDS = ("the Q-table is trained by `armdata train-baseline qlearning` on seeds 0..N-1 (below HELD_OUT_SEED); "
         "evaluated from HELD_OUT_SEED on, skipping every seed recorded in pretrained/ and datasets/")


def table_path(task: str, directory: str | Path | None = None) -> Path:
    """Where the table of `task` lives: `directory`, else $ARMDATA_QLEARNING_DIR, else pretrained/baselines/."""
    directory = directory or os.environ.get(TABLE_DIR_ENV) or DEFAULT_DIR
    return Path(directory) / f"qlearning_{task}.npz"


# --- kinematics of the arm's own joint targets --------------------------------------------------------------------
class DHKinematics:
    """Standard D-H forward kinematics (armdata.sim.dh) of a joint vector: the TCP, the tool rotation and the 6x6
    geometric Jacobian of the TCP (revolute joints: J_v,i = z_{i-1} x (p - o_{i-1}), J_w,i = z_{i-1})."""

    def __init__(self, table: DHTable, tcp_offset: float):
        self.table = table
        self.tcp_offset = tcp_offset

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(tcp (3,), tool rotation (3, 3), Jacobian (6, 6))."""
        from armdata.sim.dh import forward_kinematics

        frames = forward_kinematics(self.table, q)
        R = frames[-1][:3, :3]
        tcp = frames[-1][:3, 3] + self.tcp_offset * R[:, 2]
        origins = [np.zeros(3)] + [f[:3, 3] for f in frames[:-1]]
        axes = [np.array([0.0, 0.0, 1.0])] + [f[:3, 2] for f in frames[:-1]]
        J = np.zeros((6, 6))
        for i in range(6):
            J[:3, i] = np.cross(axes[i], tcp - origins[i])
            J[3:, i] = axes[i]
        return tcp, R, J


def topdown_rotation(yaw: float) -> np.ndarray:
    """Rz(yaw) @ Rx(pi): the tool's z straight down."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])


def orientation_error(R: np.ndarray, Rd: np.ndarray) -> np.ndarray:
    """Small-angle rotation vector taking R towards Rd (both (3, 3))."""
    return 0.5 * sum(np.cross(R[:, i], Rd[:, i]) for i in range(3))


# --- the discretisation -------------------------------------------------------------------------------------------
@dataclass
class QSpec:
    """The table's discretisation and action set; saved with the table."""

    task: str
    sensor_names: list[str]
    arm: str = "spherical_wrist"
    tcp_offset: float = 0.11
    actions_cfg: dict = field(default_factory=lambda: asdict(ActionConfig()))
    joint_low: list[float] = field(default_factory=list)
    joint_high: list[float] = field(default_factory=list)
    offset_edges: list[float] = field(default_factory=lambda: [-0.25, -0.08, -0.015, 0.015, 0.08, 0.25])  # m/axis
    target_dz: float = 0.0  # m added to the target's z (grasp: 5 mm above the cube's centre)
    lift_edges: list[float] = field(default_factory=lambda: [0.02, 0.10])  # m, grasp: the cube above its rest
    rest_z: float = 0.02  # m, grasp: the cube's resting centre height (the task config's object_size / 2)
    clear_edges: list[float] = field(default_factory=lambda: [0.03, 0.08])  # m, TCP to the nearest obstacle surface
    obstacle_radius: float = 0.0  # dynamic_obstacles: the config's fixed radius (the channels carry none)
    step: float = 0.02  # m per move
    orient_weight: float = 0.5  # of the orientation error against the position step in the IK
    damping: float = 0.02
    actions: list[str] = field(default_factory=list)

    def __post_init__(self):
        if not self.actions:
            self.actions = list(MOVES) + {"grasp": ["close", "open"], "delayed_reach": ["hold"]}.get(self.task, [])
        if self.task == "grasp" and self.target_dz == 0.0:
            self.offset_edges = [-0.25, -0.08, -0.012, 0.012, 0.08, 0.25]
            self.target_dz = 0.005

    @property
    def n_offset(self) -> int:
        return (len(self.offset_edges) + 1) ** 3

    @property
    def n_extra(self) -> int:
        """States besides the offset bins."""
        if self.task == "grasp":
            return 2 * (len(self.lift_edges) + 1)
        if self.task == "path_planning":
            return 1 + (len(self.clear_edges)) * 6
        if self.task == "dynamic_obstacles":
            return 1 + (len(self.clear_edges)) * 6 * 2
        return 2  # delayed_reach: the go signal

    @property
    def n_states(self) -> int:
        return self.n_offset * self.n_extra

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def for_env(cls, env) -> QSpec:
        """The spec of `env`'s task: its channels, arm, command bins, joint limits and fixed task constants."""
        from armdata.sim.scene import TCP_OFFSET

        u = env.unwrapped
        cfg = u.config
        task = cfg.task.name
        extra = {}
        if task == "grasp":
            extra["rest_z"] = cfg.task.object_size / 2
        if task == "dynamic_obstacles":
            extra["obstacle_radius"] = cfg.task.obstacle_radius
        return cls(task=task, sensor_names=list(u.sensor_names), arm=cfg.sim.arm, tcp_offset=TCP_OFFSET,
                   actions_cfg=asdict(cfg.actions), joint_low=[float(x) for x in u.physics.joint_low],
                   joint_high=[float(x) for x in u.physics.joint_high], **extra)


class Discretiser:
    """Raw sensor vector -> table state, and a table action -> a command; keeps the per-episode state a
    controller needs (the latched cue, the orientation to keep)."""

    def __init__(self, spec: QSpec):
        self.spec = spec
        names = spec.sensor_names
        ix = {n: i for i, n in enumerate(names)}
        self.ix_cmd = np.array([ix[f"joint_cmd.j{i + 1}"] for i in range(6)])
        self.ix_grip = ix["gripper.cmd"]
        t = spec.task
        if t == "grasp":
            self.ix_target = np.array([ix[f"object_pos.{a}"] for a in "xyz"])
            self.ix_yaw = np.array([ix["object_yaw.cos4"], ix["object_yaw.sin4"]])
        elif t in ("path_planning", "dynamic_obstacles"):
            self.ix_target = np.array([ix[f"goal_pos.{a}"] for a in "xyz"])
            k, obs = 0, []
            while f"obstacle{k}.x" in ix:
                obs.append(k)
                k += 1
            self.ix_obs = np.array([[ix[f"obstacle{k}.{a}"] for a in "xyz"] for k in obs])
            if t == "path_planning":
                self.ix_obs_r = np.array([ix[f"obstacle{k}.r"] for k in obs])
            else:
                self.ix_obs_v = np.array([[ix[f"obstacle{k}.v{a}"] for a in "xyz"] for k in obs])
        else:
            k, tg = 0, []
            while f"target{k}.x" in ix:
                tg.append(k)
                k += 1
            self.ix_targets = np.array([[ix[f"target{k}.{a}"] for a in "xyz"] for k in tg])
            self.ix_cue = np.array([ix[f"cue.{k}"] for k in tg])
            self.ix_go = ix["go"]
        self.kin = DHKinematics(TABLES[spec.arm], spec.tcp_offset)
        self.codec = CommandCodec(ActionConfig(**spec.actions_cfg), n_joints=6)
        self.low = np.asarray(spec.joint_low) + 1e-3 if spec.joint_low else np.full(6, -np.inf)
        self.high = np.asarray(spec.joint_high) - 1e-3 if spec.joint_high else np.full(6, np.inf)
        self.reset()

    def reset(self) -> None:
        self.cued: int | None = None
        self.keep_R: np.ndarray | None = None

    def _bin(self, x, edges) -> np.ndarray:
        return np.searchsorted(np.asarray(edges), x)

    def observe(self, raw: np.ndarray) -> tuple[int, dict]:
        """(table state, what the action step needs: q, tcp, R, J, gripper) of one raw vector."""
        s = self.spec
        q = np.asarray(raw[self.ix_cmd], dtype=np.float64)
        tcp, R, J = self.kin.fk(q)
        grip = bool(raw[self.ix_grip] > 0.5)
        if self.keep_R is None:
            self.keep_R = R.copy()
        if s.task == "delayed_reach":
            cue = np.asarray(raw[self.ix_cue])
            if self.cued is None and np.nanmax(cue) > 0.5:
                self.cued = int(np.nanargmax(cue))
            target = raw[self.ix_targets[self.cued]] if self.cued is not None else tcp
        else:
            target = np.asarray(raw[self.ix_target], dtype=np.float64)
        target = np.asarray(target, dtype=np.float64) + np.array([0.0, 0.0, s.target_dz])
        b = self._bin(target - tcp, s.offset_edges)
        nb = len(s.offset_edges) + 1
        off = int((b[0] * nb + b[1]) * nb + b[2])
        extra = 0
        if s.task == "grasp":
            lift = self._bin(float(raw[self.ix_target[2]]) - s.rest_z, s.lift_edges)
            extra = int(grip) * (len(s.lift_edges) + 1) + int(lift)
            c4, s4 = raw[self.ix_yaw]
            yaw = float(np.arctan2(s4, c4)) / 4 if np.isfinite(c4 + s4) else 0.0
            if not grip:  # the grasp yaw: the cube's (mod 90 deg) nearest the tool's current yaw
                cur = float(np.arctan2(R[1, 0], R[0, 0]))
                cands = yaw + np.arange(-4, 5) * np.pi / 2
                yaw = float(cands[np.argmin(np.abs(np.angle(np.exp(1j * (cands - cur)))))])
                self.keep_R = topdown_rotation(yaw)
        elif s.task in ("path_planning", "dynamic_obstacles"):
            centres = np.asarray(raw[self.ix_obs], dtype=np.float64)  # (K, 3)
            if s.task == "path_planning":
                radii = np.asarray(raw[self.ix_obs_r], dtype=np.float64)
                present = radii > 0
            else:
                radii = np.full(len(centres), s.obstacle_radius)
                vel = np.asarray(raw[self.ix_obs_v], dtype=np.float64)
                present = np.any(centres != 0, axis=1) | np.any(vel != 0, axis=1)
            if np.any(present):
                rel = centres - tcp
                clear = np.linalg.norm(rel, axis=1) - radii
                clear[~present] = np.inf
                k = int(np.argmin(clear))
                cb = int(self._bin(clear[k], s.clear_edges))
                if cb < len(s.clear_edges):  # near: which way it lies
                    d = rel[k]
                    ax = int(np.argmax(np.abs(d)))
                    direction = 2 * ax + int(d[ax] < 0)
                    extra = 1 + cb * 6 + direction
                    if s.task == "dynamic_obstacles":
                        closing = float(np.dot(vel[k], d)) < 0  # it moves towards the TCP
                        extra = 1 + (cb * 6 + direction) * 2 + int(closing)
        else:
            extra = int(raw[self.ix_go] > 0.5)
        return extra * self.spec.n_offset + off, {"q": q, "tcp": tcp, "R": R, "J": J, "grip": grip}

    def command(self, action: int, ctx: dict) -> np.ndarray:
        """The command bins of table action `action` from the state `ctx` (`observe`'s)."""
        s = self.spec
        name = s.actions[action]
        q, grip = ctx["q"], ctx["grip"]
        if name == "close":
            return self.codec.hold(True)
        if name == "open":
            return self.codec.hold(False)
        if name == "hold":
            return self.codec.hold(grip)
        dp = np.zeros(3)
        dp[MOVES.index(name) // 2] = s.step * (1 if name[0] == "+" else -1)
        err = np.concatenate([dp, s.orient_weight * orientation_error(ctx["R"], self.keep_R)])
        J = ctx["J"] * np.array([1, 1, 1, s.orient_weight, s.orient_weight, s.orient_weight])[:, None]
        dq = J.T @ np.linalg.solve(J @ J.T + s.damping ** 2 * np.eye(6), err)
        desired = np.clip(q + dq, self.low, self.high)
        return self.codec.encode_tracking(desired, q, grip)


# --- the table ----------------------------------------------------------------------------------------------------
def q_update(Q: np.ndarray, s: int, a: int, r: float, s2: int, terminal: bool, alpha: float, gamma: float) -> float:
    """One Q-learning step, in place: Q[s, a] += alpha (r + gamma max_a' Q[s2, a'] (0 if terminal) - Q[s, a]).
    Returns the TD error."""
    target = r + (0.0 if terminal else gamma * float(Q[s2].max()))
    td = target - float(Q[s, a])
    Q[s, a] += alpha * td
    return td


@dataclass
class QTable:
    spec: QSpec
    q: np.ndarray  # (n_states, n_actions) float32
    counts: np.ndarray  # (n_states, n_actions) int32: updates per entry
    training: dict = field(default_factory=dict)  # budget, hyper-parameters, curve

    def save(self, path: str | Path) -> Path:
        """Write the table atomically (a temporary file renamed into place)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, q=self.q.astype(np.float32), counts=self.counts.astype(np.int32),
                                    spec=np.array(json.dumps(self.spec.to_dict())),
                                    training=np.array(json.dumps(self.training)), format=np.array(FORMAT))
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
        return path

    @classmethod
    def load(cls, path: str | Path) -> QTable:
        with np.load(path, allow_pickle=False) as z:
            spec = QSpec(**json.loads(str(z["spec"])))
            table = cls(spec, z["q"].astype(np.float64), z["counts"].astype(np.int64), json.loads(str(z["training"])))
        if table.q.shape != (spec.n_states, len(spec.actions)):
            raise ValueError(f"{path}: table shape {table.q.shape} does not match its spec "
                             f"({spec.n_states} states x {len(spec.actions)} actions)")
        return table


class QLearningController:
    """A Q-table behind the controller protocol (`armdata.eval.controller`): greedy, ties to the lowest action.

    `QLearningController(env)` (the baseline registry's factory) loads `table_path(task)`; it keeps no reference to
    the env: only the table and its spec (channel names, arm, command bins, joint limits)."""

    cameras: tuple[str, ...] = ()
    image_size = None

    def __init__(self, env=None, table: QTable | None = None):
        if table is None:
            task = env.unwrapped.config.task.name
            path = table_path(task)
            if not path.is_file():
                raise ConfigError(f"no Q-table for task {task!r} at {path}: train one with `armdata train-baseline "
                                  f"qlearning --task {task}` (writes {table_path(task, DEFAULT_DIR)}), or set "
                                  f"${TABLE_DIR_ENV} to a folder holding qlearning_{task}.npz")
            table = QTable.load(path)
            if env is not None and list(env.unwrapped.sensor_names) != table.spec.sensor_names:
                raise ConfigError(f"{path} was trained on other sensor channels than the {task} env has: retrain it")
        self.table = table
        self.q = table.q
        self.disc = Discretiser(table.spec)

    def check_channels(self, names: list[str]) -> None:
        if list(names) != self.table.spec.sensor_names:
            raise ValueError(f"the table reads {len(self.table.spec.sensor_names)} channels "
                             f"({self.table.spec.sensor_names[:3]}...), the env has {len(names)} ({list(names)[:3]}...)")

    def reset(self) -> None:
        self.disc.reset()

    def __call__(self, raw: np.ndarray, frames: dict[str, np.ndarray] | None = None) -> np.ndarray:
        s, ctx = self.disc.observe(np.asarray(raw))
        return self.disc.command(int(np.argmax(self.q[s])), ctx)


# --- training -----------------------------------------------------------------------------------------------------
def baseline_env_config(task: str, overrides: list[str] | None = None):
    """The env `armdata eval BASELINE --task TASK` runs in: the task's dataset recipe's env block plus overrides."""
    import yaml

    from armdata.eval.command import parse_env

    recipe = REPO / "recipes" / f"{task}.yaml"
    block = (yaml.safe_load(recipe.read_text()) or {}).get("env") if recipe.is_file() else None
    return parse_env(block or {"task": {"type": task}}, list(overrides or []), f"the env of {recipe.name}")


def train(task: str, episodes: int, *, seed: int = 0, alpha: float = 0.1, gamma: float = 0.95,
          eps_start: float = 0.3, eps_end: float = 0.02, chunk: int = 100, env_overrides: list[str] | None = None,
          progress: bool = False, rng_seed: int = 0) -> QTable:
    """Epsilon-greedy Q-learning for `episodes` episodes on seeds seed..seed+episodes-1 (all below 1,000,000)."""
    from armdata.envs import make_env
    from armdata.eval.seeds import HELD_OUT_SEED

    if seed + episodes > HELD_OUT_SEED:
        raise ConfigError(f"training seeds {seed}..{seed + episodes - 1} reach the held-out range (>= {HELD_OUT_SEED})")
    env = make_env(baseline_env_config(task, env_overrides))
    spec = QSpec.for_env(env)
    disc = Discretiser(spec)
    n_a = len(spec.actions)
    Q = np.zeros((spec.n_states, n_a))
    counts = np.zeros((spec.n_states, n_a), dtype=np.int64)
    rng = np.random.default_rng(rng_seed)
    successes, returns, curve = [], [], []
    t0 = time.process_time()
    w0 = time.time()
    for ep in range(episodes):
        eps = eps_start + (eps_end - eps_start) * ep / max(1, episodes - 1)
        obs, _ = env.reset(seed=seed + ep)
        disc.reset()
        s, ctx = disc.observe(obs)
        total, success = 0.0, False
        while True:
            if rng.random() < eps:
                a = int(rng.integers(n_a))
            else:
                row = Q[s]
                a = int(rng.choice(np.flatnonzero(row == row.max())))
            obs, r, term, trunc, info = env.step(disc.command(a, ctx))
            s2, ctx = disc.observe(obs)
            q_update(Q, s, a, r, s2, term, alpha, gamma)
            counts[s, a] += 1
            total += r
            s = s2
            if term or trunc:
                success = bool(info["is_success"])
                break
        successes.append(success)
        returns.append(total)
        if (ep + 1) % chunk == 0 or ep + 1 == episodes:
            lo = len(curve) * chunk
            curve.append({"episodes": [lo, ep + 1], "success_rate": float(np.mean(successes[lo:])),
                          "mean_return": float(np.mean(returns[lo:])), "epsilon_end": float(eps)})
            if progress:
                c = curve[-1]
                print(f"  {task}: episodes {c['episodes'][0]}-{c['episodes'][1] - 1}: success "
                      f"{100 * c['success_rate']:.0f} %, return {c['mean_return']:.1f}, eps {eps:.2f}, "
                      f"{time.time() - w0:.0f} s", file=sys.stderr, flush=True)
    env.close()
    training = {"episodes": episodes, "seeds": [seed, seed + episodes - 1], "alpha": alpha, "gamma": gamma,
                "epsilon": [eps_start, eps_end], "epsilon_schedule": "linear over the episodes",
                "chunk": chunk, "curve": curve, "cpu_s": time.process_time() - t0, "wall_s": time.time() - w0,
                "env_overrides": list(env_overrides or []), "env": f"recipes/{task}.yaml's env block",
                "states_visited": int((counts.sum(1) > 0).sum()), "states": spec.n_states,
                "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    return QTable(spec, Q, counts, training)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG, description="Train a baseline that learns (today: tabular Q-learning, `qlearning`) on seeds "
                               "below 1,000,000 and save it where `armdata eval BASELINE` loads it.",
        epilog="The table (npz) holds the Q-values, update counts, the discretisation spec and the training budget "
               f"and curve. Default output: pretrained/baselines/qlearning_<task>.npz. Default episodes: "
               f"{', '.join(f'{k} {v}' for k, v in DEFAULT_EPISODES.items())}. --env.<field>=value overrides the "
               "env (recipes/TASK.yaml's); delayed_reach trains with --env.task.delay_s=3 unless a --env.task. "
               "override is given (the table cannot tell the delays apart: it waits for the go signal).")
    p.add_argument("baseline", choices=["qlearning"], help="the baseline to train")
    p.add_argument("--task", required=True, help=f"the task: {', '.join(TASKS)}")
    p.add_argument("--episodes", type=int, default=None, help="training episodes (default per task, see below)")
    p.add_argument("--seed", type=int, default=0, help="first training seed (default 0; all must be < 1,000,000)")
    p.add_argument("--alpha", type=float, default=0.1, help="learning rate (default 0.1)")
    p.add_argument("--gamma", type=float, default=0.95, help="discount (default 0.95)")
    p.add_argument("--chunk", type=int, default=100, help="episodes per point of the training curve (default 100)")
    p.add_argument("--output", default=None, metavar="FILE.npz",
                   help="where the table goes (default pretrained/baselines/qlearning_<task>.npz)")
    return p


def main(argv: list[str]) -> int:
    try:
        args, rest = _parser().parse_known_args(argv)
    except SystemExit as e:
        return int(e.code or 0)
    try:
        if args.task not in TASKS:
            raise ConfigError(f"--task={args.task!r} is invalid: choose one of {', '.join(map(repr, TASKS))}")
        bad = [a for a in rest if not (a.startswith("--env.") and "=" in a)]
        if bad:
            raise ConfigError(f"unknown arguments {bad}: environment overrides are spelled --env.<field>=value")
        episodes = args.episodes or DEFAULT_EPISODES[args.task]
        if episodes < 1:
            raise ConfigError(f"--episodes={episodes} is invalid: allowed an integer >= 1")
        out = Path(args.output) if args.output else table_path(args.task, DEFAULT_DIR)
        if out.suffix != ".npz" or out.is_dir():
            raise ConfigError(f"--output={str(out)!r} is invalid: allowed a file path ending in .npz")
        if not any(o.startswith("--env.task.") for o in rest):
            rest = DEFAULT_ENV_OVERRIDES.get(args.task, []) + rest
        baseline_env_config(args.task, rest)  # a bad override fails here, before training
    except ConfigError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    print(f"{PROG}: qlearning on {args.task}, {episodes} episodes from seed {args.seed}", file=sys.stderr)
    table = train(args.task, episodes, seed=args.seed, alpha=args.alpha, gamma=args.gamma, chunk=args.chunk,
                  env_overrides=rest, progress=True)
    path = table.save(out)
    tr = table.training
    print(f"wrote {path} ({path.stat().st_size / 1024:.0f} KiB): {tr['states_visited']} / {tr['states']} states "
          f"visited, {tr['cpu_s']:.0f} s CPU; last chunk success {100 * tr['curve'][-1]['success_rate']:.0f} %")
    return 0
