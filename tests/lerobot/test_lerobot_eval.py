"""lerobot-eval in armdata's tasks through the env plugin (`--env.type=armdata`): each task runs with a stock
policy, our Transformer-XL folders give the same success as `armdata eval` on the same seeds, continuous joint
targets are quantised as the experts quantise them, and bad input is refused naming the value."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from armdata.constants import ACTION, ARMDATA_META, COMMAND_BINS, OBS_STATE, TASKS
from armdata.errors import ConfigError

REPO = Path(__file__).resolve().parents[2]  # (not from conftest: another folder's can be the one imported)
SEED = 1_000_000  # armdata eval's first held-out seed


def run_eval_policy(env_cfg, policy_path: Path, n_episodes: int, seed: int = SEED) -> dict:
    """lerobot's own eval path (lerobot_eval.eval_main without its video writing): make_env, make_policy,
    make_pre_post_processors, make_env_pre_post_processors, eval_policy."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.factory import make_env, make_env_pre_post_processors
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot.scripts.lerobot_eval import eval_policy

    pcfg = PreTrainedConfig.from_pretrained(policy_path)
    pcfg.pretrained_path = Path(policy_path)
    pcfg.device = "cpu"
    envs = make_env(env_cfg, n_envs=1)
    vec = envs[env_cfg.type][0]
    try:
        policy = make_policy(pcfg, env_cfg=env_cfg)
        pre, post = make_pre_post_processors(pcfg, pretrained_path=str(policy_path),
                                             preprocessor_overrides={"device_processor": {"device": "cpu"}})
        env_pre, env_post = make_env_pre_post_processors(env_cfg, pcfg)
        with torch.no_grad():
            return eval_policy(vec, policy, env_pre, env_post, pre, post, n_episodes=n_episodes, start_seed=seed)
    finally:
        vec.close()


def stock_policy(dataset: Path, out: Path) -> Path:
    """An (untrained) tiny ACT made by lerobot's factory from an armdata dataset, saved as a policy folder."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_policy_config, make_pre_post_processors

    meta = LeRobotDatasetMetadata("local/armdata", root=dataset)
    cfg = make_policy_config("act", device="cpu", push_to_hub=False, chunk_size=5, n_action_steps=5, dim_model=32,
                             dim_feedforward=64, n_heads=2, n_encoder_layers=1, n_vae_encoder_layers=1, latent_dim=8,
                             pretrained_backbone_weights=None)
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    for x in (policy, pre, post):
        x.save_pretrained(out)
    return out


def armdata_env(**kw):
    from lerobot_env_armdata import ArmdataEnv

    return ArmdataEnv(**kw)


@pytest.mark.parametrize("task", TASKS)
def test_each_task_runs_in_lerobots_eval_with_a_stock_policy(task, task_datasets, tmp_path):
    folder = stock_policy(task_datasets[task], tmp_path / "act")
    env_cfg = armdata_env(task=task, dataset=str(task_datasets[task]), policy_path=str(folder))
    info = run_eval_policy(env_cfg, folder, n_episodes=2)
    eps = info["per_episode"]
    assert [e["seed"] for e in eps] == [SEED, SEED + 1]
    assert all(isinstance(e["success"], bool) and np.isfinite(e["sum_reward"]) for e in eps)
    assert 0 <= info["aggregated"]["pc_success"] <= 100


@pytest.mark.parametrize("folder", ["grasp", "path_planning"])
def test_lerobot_eval_and_armdata_eval_give_the_same_success_on_the_same_seeds(folder):
    from armdata.eval.loop import evaluate, policy_env_config
    from policies.txl.controller import TXLController

    path = REPO / "pretrained" / folder
    env_cfg = armdata_env(task=folder, policy_path=str(path))  # its training env, as armdata eval runs it
    assert env_cfg.armdata_env == policy_env_config(path)
    info = run_eval_policy(env_cfg, path, n_episodes=2)
    ours = evaluate(TXLController(path), policy_env_config(path), [SEED, SEED + 1])
    assert [e["success"] for e in info["per_episode"]] == [e.success for e in ours.episodes]
    np.testing.assert_allclose([e["sum_reward"] for e in info["per_episode"]],
                               [e.sum_reward for e in ours.episodes], rtol=1e-6)


def test_continuous_joint_targets_are_quantised_as_the_expert_quantises_them(state_dataset):
    """Replaying a dataset episode's float `action` (the joint targets of the expert's commands) through the env
    plugin gives back the expert's command bins step for step, and the episode's outcome."""
    import draccus

    from armdata.config import EnvConfig
    from lerobot_env_armdata import ArmdataLeRobotEnv

    meta = json.loads((state_dataset / ARMDATA_META).read_text())
    env = ArmdataLeRobotEnv(draccus.decode(EnvConfig, meta["recipe"]["env"]), meta["cleaning"]["stats"],
                            n_robot=len(meta["features"][OBS_STATE]))
    t = pq.read_table(state_dataset / "data/chunk-000/file-000.parquet")
    ep = t.column("episode_index").to_numpy()
    targets, bins = (np.stack(t.column(k).to_numpy(zero_copy_only=False)) for k in (ACTION, COMMAND_BINS))
    try:
        obs, _ = env.reset(seed=meta["episodes"][0]["seed"])
        rows = np.flatnonzero(ep == 0)
        for i, r in enumerate(rows):
            got = env.command(targets[r])
            assert np.array_equal(got, bins[r]), (i, got, bins[r])
            assert np.array_equal(env.command(bins[r]), bins[r])  # integer bins pass as they are
            obs, _, terminated, truncated, info = env.step(targets[r])
        assert terminated and info["is_success"] == meta["episodes"][0]["success"] and i == len(rows) - 1
        with pytest.raises(ValueError, match="must be finite"):
            env.command(np.full(7, np.nan, np.float32))
        with pytest.raises(ValueError, match=r"shape \(6,\) is invalid"):
            env.command(np.zeros(6, np.float32))
    finally:
        env.close()


def test_bad_input_is_refused_naming_the_value(task_datasets, tmp_path):
    with pytest.raises(ConfigError, match="env.task='grab' is invalid: choose one of 'grasp', 'path_planning'"):
        armdata_env(task="grab")
    # our Grasp policy in PathPlanning
    with pytest.raises(ConfigError, match="env.task='path_planning' is invalid for policy .*made for task 'grasp'"):
        armdata_env(task="path_planning", policy_path=str(REPO / "pretrained/grasp"))
    # a stock policy trained on Grasp, in PathPlanning's env (cleaned with a PathPlanning dataset)
    act = stock_policy(task_datasets["grasp"], tmp_path / "act")
    with pytest.raises(ConfigError, match=r"its input 'observation.environment_state' has shape \(5,\), the task's "
                                          r"env gives \(\d+,\)"):
        armdata_env(task="path_planning", dataset=str(task_datasets["path_planning"]), policy_path=str(act))
    # a stock policy without the dataset whose cleaning it learnt
    with pytest.raises(ConfigError, match="allowed --env.dataset=ROOT"):
        armdata_env(task="grasp", policy_path=str(act))
    with pytest.raises(ConfigError, match="env.overrides="):
        armdata_env(task="grasp", overrides=["task.lift_height=5"])


def test_the_readme_command_runs_with_no_discovery_flag(tmp_path):
    """`lerobot-eval --policy.path=pretrained/grasp --env.type=armdata --env.task=grasp ...` (the plugins are found
    as installed distributions) writes eval_info.json; a task that does not exist is refused by name."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "OMP_NUM_THREADS": "1"}
    base = [sys.executable, "-m", "lerobot.scripts.lerobot_eval", "--policy.path=pretrained/grasp", "--env.type=armdata",
            "--eval.n_episodes=2", "--eval.batch_size=1", "--policy.device=cpu", f"--seed={SEED}"]
    r = subprocess.run([*base, "--env.task=grasp", f"--output_dir={tmp_path / 'ok'}"], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    info = json.loads((tmp_path / "ok" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2 and 0 <= info["overall"]["pc_success"] <= 100
    r = subprocess.run([*base, "--env.task=grab", f"--output_dir={tmp_path / 'bad'}"], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode != 0 and "env.task='grab' is invalid" in r.stderr + r.stdout
