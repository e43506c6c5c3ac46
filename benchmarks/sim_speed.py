"""Simulation speed per task: raw mj_step, env steps with random commands, expert-driven control steps.

    python benchmarks/sim_speed.py [--seconds 3]

Prints one table: physics steps/s of the task's compiled model (mj_step on its own), env control steps/s with
random commands (and the physics steps/s that implies), expert-driven control steps/s (planning and IK included),
and the ratios env/raw and expert/env in physics-step terms. One process, one core.
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np

from armdata.config import EnvConfig, task_config
from armdata.constants import TASKS
from armdata.envs import make_env
from armdata.experts import make_expert


def _cfg(task: str) -> EnvConfig:
    return EnvConfig(task=task_config(task))


def raw_rate(task: str, seconds: float) -> float:
    env = make_env(_cfg(task))
    env.reset(seed=0)
    m, d = env.physics.model, env.physics.data
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        mujoco.mj_step(m, d, nstep=100)
        n += 100
    return n / (time.perf_counter() - t0)


def env_rate(task: str, seconds: float) -> float:
    env = make_env(_cfg(task))
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    n, t0, seed = 0, time.perf_counter(), 0
    while time.perf_counter() - t0 < seconds:
        _, _, term, trunc, _ = env.step(rng.integers(env.action_space.nvec))
        n += 1
        if term or trunc:
            seed += 1
            env.reset(seed=seed)
    return n / (time.perf_counter() - t0)


def expert_rate(task: str, seconds: float) -> tuple[float, float]:
    env = make_env(_cfg(task))
    expert = make_expert(env)
    n, eps, ok, t0, seed = 0, 0, 0, time.perf_counter(), 0
    while time.perf_counter() - t0 < seconds or eps == 0:
        env.reset(seed=seed)
        expert.reset()
        while True:
            _, _, term, trunc, info = env.step(expert.act())
            n += 1
            if term or trunc:
                break
        eps += 1
        ok += info["is_success"]
        seed += 1
    return n / (time.perf_counter() - t0), eps


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=3.0, help="measuring time per cell")
    ap.add_argument("--task", action="append", choices=TASKS)
    a = ap.parse_args()
    print("| task | raw mj_step /s | env steps/s (random) | = physics steps/s | env/raw | expert steps/s | "
          "expert/env | episodes |")
    print("|---|---|---|---|---|---|---|---|")
    for task in a.task or TASKS:
        sub = _cfg(task).sim.substeps
        raw = raw_rate(task, a.seconds)
        env = env_rate(task, a.seconds)
        exp, eps = expert_rate(task, a.seconds)
        print(f"| {task} | {raw:,.0f} | {env:,.0f} | {env * sub:,.0f} | {env * sub / raw:.2f} | {exp:,.0f} | "
              f"{exp / env:.2f} | {eps} |")


if __name__ == "__main__":
    main()
