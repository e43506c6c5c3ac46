"""Stock LeRobot policies learn from armdata datasets: ACT and Diffusion Policy, on a camera dataset and a state-only
one, through lerobot's own factories (dataset windows, policy, processors, optimizer preset) and its training entry
point. Every normalised input and target is finite and bounded, and the loss falls."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from armdata.constants import ACTION, COMMAND_BINS, OBS_ENV_STATE, OBS_STATE

Z_MAX = 20.0  # |normalised value| bound (MEAN_STD z-scores; MIN_MAX is within [-1, 1] on the training data)
STEPS = 40
FALL = {"act": 0.8, "diffusion": 0.95}  # mean of the last 8 losses against the first 8 (diffusion's is noisier:
# a random noise level per sample)

TINY = {
    "act": dict(chunk_size=5, n_action_steps=5, dim_model=32, dim_feedforward=64, n_heads=2, n_encoder_layers=1,
                n_decoder_layers=1, n_vae_encoder_layers=1, latent_dim=8, pretrained_backbone_weights=None,
                optimizer_lr=1e-3),
    "diffusion": dict(horizon=8, n_action_steps=4, n_obs_steps=2, down_dims=(16, 32), kernel_size=3, n_groups=4,
                      diffusion_step_embed_dim=16, num_train_timesteps=20, crop_shape=None,
                      spatial_softmax_num_keypoints=8, pretrained_backbone_weights=None, resize_shape=(64, 64),
                      optimizer_lr=1e-3),  # 64 px: a 32 px frame leaves resnet18 a 1x1 map
}


def _policy_and_data(kind: str, root, **overrides):
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.policies.factory import make_policy, make_policy_config, make_pre_post_processors

    meta = LeRobotDatasetMetadata("local/armdata", root=root)
    cfg = make_policy_config(kind, device="cpu", push_to_hub=False, **{**TINY[kind], **overrides})
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    ds = LeRobotDataset("local/armdata", root=root, delta_timestamps=resolve_delta_timestamps(cfg, meta))
    return cfg, policy, pre, ds


def _normalised(batch: dict) -> dict[str, torch.Tensor]:
    """What the policy reads and regresses, after lerobot's normaliser: observation.* and action (floats)."""
    return {k: v for k, v in batch.items() if isinstance(v, torch.Tensor) and v.is_floating_point()
            and (k.startswith("observation.") or k == ACTION)}


@pytest.mark.parametrize("kind", ["act", "diffusion"])
@pytest.mark.parametrize("data", ["state_dataset", "camera_dataset"])
def test_stock_policy_trains_with_bounded_normalised_values_and_a_falling_loss(kind, data, request):
    root = request.getfixturevalue(data)
    cfg, policy, pre, ds = _policy_and_data(kind, root)
    # the policy reads the robot's state and the task's, predicts the float joint targets; never the bins
    assert set(cfg.input_features) >= {OBS_STATE, OBS_ENV_STATE} and set(cfg.output_features) == {ACTION}
    assert COMMAND_BINS not in cfg.input_features and not any(k.startswith("sensors") for k in cfg.input_features)
    assert ("observation.images.front" in cfg.input_features) == (data == "camera_dataset")
    optimizer = cfg.get_optimizer_preset().build(policy.get_optim_params())
    loader = torch.utils.data.DataLoader(ds, batch_size=8, shuffle=True, drop_last=True,
                                         generator=torch.Generator().manual_seed(0))
    policy.train()
    losses, worst = [], {}
    batches = iter(loader)
    for _ in range(STEPS):
        try:
            batch = next(batches)
        except StopIteration:
            batches = iter(loader)
            batch = next(batches)
        batch = pre(batch)
        for k, v in _normalised(batch).items():
            assert torch.isfinite(v).all(), f"{k} is not finite after normalisation"
            worst[k] = max(worst.get(k, 0.0), float(v.abs().max()))
        loss, _ = policy.forward(batch)
        assert torch.isfinite(loss), loss
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss))
    assert {OBS_STATE, OBS_ENV_STATE, ACTION} <= set(worst)
    assert max(worst.values()) <= Z_MAX, worst
    first, last = np.mean(losses[:8]), np.mean(losses[-8:])
    assert last < FALL[kind] * first, (first, last, losses)


def test_min_max_normalisation_stays_in_range_and_constant_channels_stay_finite(state_dataset):
    """MIN_MAX for every feature type: inputs and targets in [-1, 1] on the training data; a joint the grasp expert
    never moves (zero spread) is exactly constant and maps to -1, not to a division by zero."""
    from lerobot.configs.types import NormalizationMode

    stats = json.loads((state_dataset / "meta/stats.json").read_text())
    constant = [j for j, s in enumerate(stats[ACTION]["std"]) if s == 0]
    assert constant, "the grasp expert moves every joint in this dataset: nothing to check"
    mode = {"STATE": NormalizationMode.MIN_MAX, "ENV": NormalizationMode.MIN_MAX, "ACTION": NormalizationMode.MIN_MAX}
    _, _, pre, ds = _policy_and_data("act", state_dataset, normalization_mapping=mode)
    batch = pre(next(iter(torch.utils.data.DataLoader(ds, batch_size=64, shuffle=True))))
    for k, v in _normalised(batch).items():
        assert torch.isfinite(v).all() and v.min() >= -1 - 1e-5 and v.max() <= 1 + 1e-5, (k, v.min(), v.max())
    assert torch.all(batch[ACTION][..., constant] == -1)


def test_lerobot_train_learns_act_on_an_armdata_dataset(state_dataset, tmp_path):
    """The stock entry point, offline, as the README runs it: it trains and writes a loadable checkpoint."""
    out = tmp_path / "act"
    cmd = [sys.executable, "-m", "lerobot.scripts.lerobot_train", "--policy.type=act", "--dataset.repo_id=local/grasp",
           f"--dataset.root={state_dataset}", "--policy.device=cpu", "--policy.push_to_hub=false",
           "--policy.pretrained_backbone_weights=null", "--policy.chunk_size=5", "--policy.n_action_steps=5",
           "--policy.dim_model=32", "--policy.dim_feedforward=64", "--policy.n_encoder_layers=1", "--steps=3",
           "--batch_size=4", "--num_workers=0", "--save_freq=3", "--log_freq=1", "--env_eval_freq=0",
           f"--output_dir={out}"]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    logged = [float(x.split("l1_loss:")[1].split()[0]) for x in r.stderr.splitlines() if "l1_loss:" in x]
    assert len(logged) == 3 and all(np.isfinite(logged)) and max(logged) < 10, logged  # was ~6.7e6 with int64 bins
    model = out / "checkpoints/last/pretrained_model"
    assert {"config.json", "model.safetensors", "policy_preprocessor.json", "train_config.json"} <= \
        {p.name for p in model.iterdir()}


def test_lerobot_train_learns_our_txl_from_the_command_bins_and_lerobot_eval_runs_it(state_dataset, tmp_path):
    """`lerobot-train --policy.type=txl`: a fresh Transformer-XL learns the int64 `command.bins` (not the float
    joint targets in `action`) from the state and environment state joined, and its checkpoint acts in our task
    through `lerobot-eval` (its preprocessor cleans the live raw sensors with the dataset's statistics)."""
    out = tmp_path / "txl"
    cmd = [sys.executable, "-m", "lerobot.scripts.lerobot_train", "--policy.type=txl", "--policy.d_model=16",
           "--policy.n_layers=1", "--policy.n_heads=2", "--policy.d_head=8", "--policy.d_inner=16",
           "--policy.mem_len=4", "--dataset.repo_id=local/grasp", f"--dataset.root={state_dataset}",
           "--policy.device=cpu", "--policy.push_to_hub=false", "--steps=4", "--batch_size=4", "--num_workers=0",
           "--save_freq=4", "--log_freq=1", "--env_eval_freq=0", f"--output_dir={out}"]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"}
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    ce = [float(x.split(" ce:")[1].split()[0]) for x in r.stderr.splitlines() if " ce:" in x]
    # 7 heads of cross-entropy over 11 (or 2) classes: about 6 x ln 11 + ln 2 = 15.1 at the start, finite
    assert len(ce) == 4 and all(np.isfinite(ce)) and max(ce) < 30, ce
    model = out / "checkpoints/last/pretrained_model"
    ev = tmp_path / "eval"
    cmd = [sys.executable, "-m", "lerobot.scripts.lerobot_eval", f"--policy.path={model}", "--env.type=armdata",
           "--env.task=grasp", "--eval.n_episodes=1", "--eval.batch_size=1", "--policy.device=cpu",
           "--seed=1000000", f"--output_dir={ev}"]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    import json

    assert json.loads((ev / "eval_info.json").read_text())["overall"]["n_episodes"] == 1
