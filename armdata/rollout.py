"""Run one expert episode and record everything a dataset frame needs.

Frame t holds the observation before action t, action t, and what followed it (`next.*`), as LeRobot does.
`run_expert_episode` is a pure function of its arguments: same (config, seed) -> bit-identical Episode. Safe in
worker processes (each builds its own env).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from armdata.config import EnvConfig
from armdata.constants import REWARD_TERM_NAMES

CAMERAS = ("front", "wrist")


@dataclass(frozen=True)
class SkippedAttempt:
    """An attempt `run_expert_episode(plans=...)` stopped right after the expert planned it: a kind of plan not
    asked for. Planning is most of an attempt's cost, so the rejected ones cost little more than their plan."""

    seed: int
    plan: str


@dataclass
class Episode:
    seed: int
    task: str  # task description (LeRobot's per-frame `task`)
    success: bool  # the env's success check at the end (never faked)
    sensor_names: list[str]
    sensors: np.ndarray  # (T, D_raw) float32 raw readings; NaN = dropped
    qpos: np.ndarray  # (T, nq) float64, before the step's action
    qvel: np.ndarray  # (T, nv) float64
    mocap_pos: np.ndarray  # (T, nmocap * 3) float64
    action: np.ndarray  # (T, 7) int64: the recorded command (the label)
    joint_target: np.ndarray  # (T, 7) float32, servo targets after the executed action
    action_target: np.ndarray  # (T, 7) float32, the servo targets `action` reaches from the step's start (rad, gripper)
    reward: np.ndarray  # (T,) float32
    reward_terms: np.ndarray  # (T, len(REWARD_TERM_NAMES)) float32
    done: np.ndarray  # (T,) bool, True on the last frame
    success_flags: np.ndarray  # (T,) bool
    images: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> (T, H, W, 3) uint8
    reason: str = ""  # why it failed, if it did
    plan: str = ""  # how the expert planned it at reset (its `method`, one of its PLANS; "" if it has none)

    @property
    def length(self) -> int:
        return len(self.action)


class EpisodeRecorder:
    """An `Episode` recorded step by step in `env` (frame t: the observation before action t, then what action t
    did): `observe` before each action, `act` after the env's step, `episode` at the end."""

    def __init__(self, env, cameras: tuple[str, ...] = ()):
        self.env = env.unwrapped
        self.rec: dict[str, list] = {k: [] for k in ("sensors", "qpos", "qvel", "mocap", "action", "target",
                                                     "action_target", "reward", "terms", "success")}
        self._command = None  # the env's integrated joint targets before this step's action
        self.images: dict[str, list] = {c: [] for c in cameras}

    def observe(self, obs: np.ndarray, images: dict[str, np.ndarray] | None = None) -> None:
        d = self.env.physics.data
        self.rec["sensors"].append(obs)
        self.rec["qpos"].append(d.qpos.copy())
        self.rec["qvel"].append(d.qvel.copy())
        self.rec["mocap"].append(d.mocap_pos.ravel().copy())
        self._command = self.env.command.copy()
        for c, img in (images or {}).items():
            self.images.setdefault(c, []).append(img)

    def act(self, action: np.ndarray, reward: float, info: dict) -> None:
        """`action`: the command recorded for this step (the label); its joint targets are computed as the env
        integrates a command (the env's own operations: equal to `info["joint_target"]` when it was executed)."""
        p = self.env.physics
        delta, grip = self.env.codec.decode(np.asarray(action))
        target = np.clip(self._command + delta, p.joint_low, p.joint_high)
        self.rec["action_target"].append(np.concatenate([target, [float(grip)]]).astype(np.float32))
        self.rec["action"].append(action)
        self.rec["target"].append(info["joint_target"])
        self.rec["reward"].append(reward)
        self.rec["terms"].append(info["reward_terms_vec"])
        self.rec["success"].append(info["is_success"])

    def __len__(self) -> int:
        return len(self.rec["action"])

    def episode(self, seed: int, success: bool, reason: str = "", plan: str = "") -> Episode:
        rec, env, T = self.rec, self.env, len(self)
        done = np.zeros(T, bool)
        done[-1] = True
        return Episode(
            seed=seed, task=env.task.description, success=success, sensor_names=list(env.sensor_names),
            sensors=np.array(rec["sensors"], np.float32), qpos=np.array(rec["qpos"]), qvel=np.array(rec["qvel"]),
            mocap_pos=np.array(rec["mocap"]).reshape(T, -1), action=np.array(rec["action"], np.int64),
            joint_target=np.array(rec["target"], np.float32),
            action_target=np.array(rec["action_target"], np.float32).reshape(T, -1), reward=np.array(rec["reward"], np.float32),
            reward_terms=np.array(rec["terms"], np.float32).reshape(T, len(REWARD_TERM_NAMES)), done=done,
            success_flags=np.array(rec["success"], bool),
            images={c: np.stack(v) for c, v in self.images.items()}, reason=reason, plan=plan)


def episode_seed(base_seed: int, index: int) -> int:
    """Per-episode seed: independent streams for every (recipe seed, episode index), whatever the worker count."""
    return int(np.random.SeedSequence([base_seed, index]).generate_state(1, np.uint32)[0])


def _ask(controller, obs, env):
    """A driver's or teacher's command, with the frames of the cameras it sees."""
    from armdata.eval.controller import render_frames

    return controller(obs, render_frames(env, controller)) if getattr(controller, "cameras", None) else controller(obs)


def run_expert_episode(env_cfg: EnvConfig, seed: int, cameras: tuple[str, ...] = (),
                       image_size: tuple[int, int] = (96, 96), env=None, expert_noise: float = 0.0,
                       driver=None, expert_prob: float = 1.0, replan: bool = True,
                       label: str = "expert", teacher=None, plans: tuple[str, ...] = ()) -> Episode | SkippedAttempt:
    """`expert_noise`: chance per joint and step that the executed command is one bin off the expert's (DART);
    `Episode.action` keeps the expert's label. Drawn from its own stream of `seed`.

    `driver` (DAgger, Ross et al. 2011): a controller (`reset()`, `__call__(observation) -> command`, e.g. a
    policy folder's `TXLController`) that sees every observation and whose command is executed on each step
    except with chance `expert_prob`, when the expert's is. The expert answers every state (with its `replan` set
    to `replan`, where it has one: False answers by the plan made at reset) and `Episode.action` is always its
    answer: the labels of the states the driver leads to. `label="driver"` (self-imitation): `Episode.action` is
    the executed command instead, and the expert is only asked on the steps it drives. `label="teacher"`: it is
    the answer of `teacher` (a controller like the driver's, e.g. the same policy with its shield), which sees
    every observation.

    `plans`: keep only scenes the expert plans with one of these kinds (its `PLANS`); any other returns a
    `SkippedAttempt` without simulating a step. Empty: every scene."""
    from armdata.envs import make_env
    from armdata.experts import make_expert

    for c in cameras:
        if c not in CAMERAS:
            raise ValueError(f"camera {c!r} is invalid: choose from {CAMERAS}")
    if (label == "teacher") != (teacher is not None):
        raise ValueError(f"label={label!r} with teacher={teacher!r}: a teacher labels exactly when label='teacher'")
    own = env is None
    env = make_env(env_cfg) if own else env
    try:
        expert = make_expert(env)
        noise_rng = np.random.default_rng([seed, 0xDA27])
        mix_rng = np.random.default_rng([seed, 0xDA66])
        if driver is not None:
            if hasattr(expert, "replan"):
                expert.replan = replan
            driver.reset()
        if teacher is not None:
            teacher.reset()
        n_joints, n_bins = env.codec.n_joints, env.config.actions.bins
        obs, _ = env.reset(seed=seed)
        asks_expert = label == "expert" or expert_prob > 0.0
        if plans and not asks_expert:
            raise ValueError(f"plans={list(plans)!r} with label={label!r} and expert_prob={expert_prob}: the expert "
                             "never plans these episodes, so there is no plan to filter by")
        plan = expert.reset_keeping(plans) if asks_expert else ""
        if plans and plan not in plans:
            return SkippedAttempt(seed=seed, plan=plan)
        recorder = EpisodeRecorder(env, cameras)
        w, h = image_size
        info: dict = {}
        while True:
            recorder.observe(obs, {c: env.render_camera(c, w, h) for c in cameras})
            by_expert = driver is None or (asks_expert and mix_rng.random() < expert_prob)
            # a plan-keeping expert must see every step; a self-imitation build asks it only when it drives
            action = expert.act() if label == "expert" or by_expert else None
            executed = action
            if driver is not None:
                # every step: the driver's memory must hold every observation (and frames, if it sees cameras)
                driven = _ask(driver, obs, env)
                if not by_expert:
                    executed = np.asarray(driven, dtype=np.int64)
            taught = None if teacher is None else np.asarray(_ask(teacher, obs, env), dtype=np.int64)
            if expert_noise > 0.0 and executed is action:
                off = np.where(noise_rng.random(n_joints) < expert_noise, noise_rng.choice([-1, 1], n_joints), 0)
                executed = action.copy()
                executed[:n_joints] = np.clip(action[:n_joints] + off, 0, n_bins - 1)
            obs, reward, terminated, truncated, info = env.step(executed)
            recorder.act({"expert": action, "driver": executed, "teacher": taught}[label], reward, info)
            if terminated or truncated:
                break
        return recorder.episode(seed, bool(info["is_success"]), info.get("reason", ""), plan)
    finally:
        if own:
            env.close()
