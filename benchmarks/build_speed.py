"""How much does writing cost next to simulating? Frames/s of three pipelines on the same expert episodes.

    python benchmarks/build_speed.py                       # recipes/grasp.yaml, 40 episodes, 96 px camera
    python benchmarks/build_speed.py --episodes=40 --recipe=recipes/delayed_reach.yaml

For 1 and 2 workers, without and with a camera (recipe's camera names, --image_size px):
  simulate-only  the experts alone, in the build's worker pool: run_expert_episode, nothing kept or written
  full build     `armdata build` end to end (simulate, stage, encode video, clean, write, validate) into a fresh root
  lerobot        the same simulation, each episode written as it arrives with LeRobot's own
                 LeRobotDataset.create -> add_frame -> save_episode -> finalize (state cleaned with the same stats)
Every pipeline runs attempts 0..N-1 (keep_failed), so all three see exactly the same episodes. Worker start-up is
inside every timing. Targets (issue 3): full build >= 0.8 x simulate-only without camera; 2 workers >= 1.7 x 1.
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import draccus
import numpy as np


@dataclass
class BenchConfig:
    recipe: str = "recipes/grasp.yaml"
    episodes: int = 40
    image_size: int = 96  # px, square, when the camera is on
    workers: tuple[int, ...] = (1, 2)
    cameras: tuple[bool, ...] = (False, True)  # without / with the recipe's camera
    repeat: int = 1  # best of N runs per cell (the machine may be shared)
    out: str | None = None  # also write the results as JSON here


def simulate_only(env_cfg, seed_base: int, attempt: int, cameras, image_size) -> int:
    from armdata.rollout import episode_seed, run_expert_episode

    return run_expert_episode(env_cfg, episode_seed(seed_base, attempt), cameras=cameras, image_size=image_size).length


def simulate_episode(env_cfg, seed_base: int, attempt: int, cameras, image_size):
    from armdata.rollout import episode_seed, run_expert_episode

    return run_expert_episode(env_cfg, episode_seed(seed_base, attempt), cameras=cameras, image_size=image_size)


def run_pool(fn, recipe, workers: int, on_result=None) -> float:
    from armdata.dataset.build import make_executor

    t0 = time.perf_counter()
    ex = make_executor(workers)
    args = (recipe.env, recipe.seed)
    cams, size = recipe.camera.active, (recipe.camera.width, recipe.camera.height)
    try:
        futures = [ex.submit(fn, *args, a, cams, size) for a in range(recipe.episodes)]
        for f in cf.as_completed(futures):
            r = f.result()
            if on_result is not None:
                on_result(r)
    finally:
        ex.shutdown(wait=True)
    return time.perf_counter() - t0


def lerobot_path(recipe, workers: int, stats, root: Path) -> float:
    """Simulate in the pool; the parent writes each finished episode through LeRobot's add_frame."""
    from lerobot.datasets import LeRobotDataset

    from armdata.constants import (
        ACTION,
        DONE,
        JOINT_TARGET,
        OBS_SENSORS,
        OBS_STATE,
        REWARD,
        REWARD_TERMS,
        SIM_MOCAP_POS,
        SIM_QPOS,
        SIM_QVEL,
        SUCCESS,
    )
    from armdata.dataset.writer import dataset_features, video_key

    state = {"ds": None}
    cams = {c: (recipe.camera.height, recipe.camera.width) for c in recipe.camera.active}

    def write(ep):
        if state["ds"] is None:
            arrays = {"action": ep.action, "qpos": ep.qpos, "qvel": ep.qvel, "mocap_pos": ep.mocap_pos}
            feats = dataset_features(ep.sensor_names, stats.names_out, arrays, cams)
            feats = {k: v for k, v in feats.items() if k not in ("timestamp", "frame_index", "episode_index",
                                                                  "index", "task_index")}
            state["ds"] = LeRobotDataset.create(recipe.dataset_repo_id, fps=recipe.fps, features=feats, root=root,
                                                robot_type="armdata", use_videos=True)
            state["mocap"] = SIM_MOCAP_POS in feats
        ds = state["ds"]
        s = stats.transform(ep.sensors)
        for t in range(ep.length):
            frame = {OBS_STATE: s[t], OBS_SENSORS: ep.sensors[t], SIM_QPOS: ep.qpos[t], SIM_QVEL: ep.qvel[t],
                     ACTION: ep.action[t], JOINT_TARGET: ep.joint_target[t],
                     REWARD: np.array([ep.reward[t]], np.float32), REWARD_TERMS: ep.reward_terms[t],
                     DONE: np.array([ep.done[t]]), SUCCESS: np.array([ep.success_flags[t]]), "task": ep.task}
            if state["mocap"]:
                frame[SIM_MOCAP_POS] = ep.mocap_pos[t]
            for c in cams:
                frame[video_key(c)] = ep.images[c][t]
            ds.add_frame(frame)
        ds.save_episode()

    t0 = time.perf_counter()
    try:
        run_pool(simulate_episode, recipe, workers, on_result=write)
    finally:
        if state["ds"] is not None:
            state["ds"].finalize()
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    import logging

    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)
    from armdata.cleaning import CleaningStats
    from armdata.constants import ARMDATA_META
    from armdata.dataset.build import build
    from armdata.dataset.recipe import parse_recipe

    cfg = draccus.parse(BenchConfig, args=sys.argv[1:] if argv is None else argv)
    tmp = Path(tempfile.mkdtemp(prefix="armdata-bench-"))
    rows = []
    try:
        # warm-up, untimed: imports (lerobot pulls in torch, ~4 s once per process) and first-call caches
        warm = parse_recipe(cfg.recipe, ["--episodes=1", "--workers=1", "--keep_failed=true",
                                         "--camera.enabled=true", f"--root={tmp / 'warm'}"])
        build(warm, progress=False)
        meta = json.loads((tmp / "warm" / ARMDATA_META).read_text())
        lerobot_path(warm, 1, CleaningStats.from_dict(meta["cleaning"]["stats"]), tmp / "warm-lr")
        for camera in cfg.cameras:
            for w in cfg.workers:
                args = [f"--episodes={cfg.episodes}", f"--workers={w}", "--keep_failed=true",
                        f"--camera.enabled={str(camera).lower()}", f"--camera.width={cfg.image_size}",
                        f"--camera.height={cfg.image_size}"]
                best = {"sim": np.inf, "build": np.inf, "lerobot": np.inf}
                frames = None
                for rep in range(cfg.repeat):
                    root = tmp / f"build-{camera}-{w}-{rep}"
                    recipe = parse_recipe(cfg.recipe, [*args, f"--root={root}"])
                    best["sim"] = min(best["sim"], run_pool(simulate_only, recipe, w))
                    t0 = time.perf_counter()
                    build(recipe, progress=False)
                    best["build"] = min(best["build"], time.perf_counter() - t0)
                    meta = json.loads((root / ARMDATA_META).read_text())
                    frames = sum(e["length"] for e in meta["episodes"])
                    stats = CleaningStats.from_dict(meta["cleaning"]["stats"])
                    best["lerobot"] = min(best["lerobot"], lerobot_path(recipe, w, stats, tmp / f"lr-{camera}-{w}-{rep}"))
                    shutil.rmtree(root)
                    shutil.rmtree(tmp / f"lr-{camera}-{w}-{rep}", ignore_errors=True)
                row = {"camera": camera, "workers": w, "frames": frames,
                       **{f"{k}_fps": frames / v for k, v in best.items()}}
                rows.append(row)
                print(f"camera={camera} workers={w}: " + ", ".join(f"{k} {frames / v:.0f} frames/s"
                                                                  for k, v in best.items()), file=sys.stderr)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    cam = f"{cfg.image_size}px " + "+".join(parse_recipe(cfg.recipe, ["--camera.enabled=true"]).camera.active)
    print(f"\n{cfg.recipe}, {cfg.episodes} episodes, best of {cfg.repeat}; frames/s (ratios to simulate-only)\n")
    print("| camera | workers | frames | simulate-only | full build | lerobot add_frame | build / sim | lerobot / sim |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {cam if r['camera'] else 'none'} | {r['workers']} | {r['frames']} | {r['sim_fps']:.0f} | "
              f"{r['build_fps']:.0f} | {r['lerobot_fps']:.0f} | {r['build_fps'] / r['sim_fps']:.2f} | "
              f"{r['lerobot_fps'] / r['sim_fps']:.2f} |")
    print()
    for camera in (False, True):
        by_w = {r["workers"]: r for r in rows if r["camera"] == camera}
        if 1 in by_w and 2 in by_w:
            print(f"camera {'on ' if camera else 'off'}: 2 workers / 1 worker = "
                  f"{by_w[2]['sim_fps'] / by_w[1]['sim_fps']:.2f} (simulate-only), "
                  f"{by_w[2]['build_fps'] / by_w[1]['build_fps']:.2f} (full build), "
                  f"{by_w[2]['lerobot_fps'] / by_w[1]['lerobot_fps']:.2f} (lerobot)")
    if cfg.out:
        Path(cfg.out).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
