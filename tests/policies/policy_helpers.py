"""Plain helpers of the Transformer-XL policy tests (tiny configs, synthetic datasets, paths), imported by name.

A module of its own, not conftest.py: pytest imports every test folder's conftest.py as a module named `conftest`,
so `from conftest import ...` can pick up another folder's when files of two folders run in one call.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from armdata.actions import ActionConfig, CommandCodec
from armdata.cleaning import CleaningConfig, fit_cleaning
from armdata.constants import ACTION, ARMDATA_META, COMMAND_BINS, DATASET_FORMAT, OBS_STATE, RAW_SENSORS

RAW_NAMES = [f"sensor.{i}" for i in range(7)]


def tiny_policy_config(state_dim: int = 7, **kw):
    from lerobot.configs.types import FeatureType, PolicyFeature

    from policies.txl import TXLConfig

    base = dict(d_model=32, n_layers=2, n_heads=2, d_head=8, d_inner=64, mem_len=16, dropout=0.1,
                action_nvec=[11] * 6 + [2],
                input_features={OBS_STATE: PolicyFeature(type=FeatureType.STATE, shape=(state_dim,))},
                output_features={ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(7,))})
    base.update(kw)
    return TXLConfig(**base)


def synthetic_episodes(n_episodes: int, seed: int = 0, length=(30, 50)):
    """Raw sensor episodes (T, 7) with NaN drop-outs, and the commands an 'expert' gives for them."""
    rng = np.random.default_rng(seed)
    raws = []
    for _ in range(n_episodes):
        T = int(rng.integers(*length))
        t = np.arange(T)[:, None]
        phase = rng.uniform(0, 2 * np.pi, size=(1, 7))
        raw = np.sin(0.15 * t + phase) * rng.uniform(0.5, 2.0, size=(1, 7)) + rng.normal(0, 0.02, size=(T, 7))
        raw[rng.random(raw.shape) < 0.03] = np.nan
        raws.append(raw.astype(np.float32))
    return raws


def commands_for(state: np.ndarray, bins: int = 11) -> np.ndarray:
    """Joint j's bin follows state channel j; the gripper closes when channel 6 is high."""
    a = np.empty((len(state), 7), dtype=np.int64)
    a[:, :6] = np.clip(np.round(state[:, :6] * (bins - 1)), 0, bins - 1)
    a[:, 6] = state[:, 6] > 0.5
    return a


def write_synthetic_dataset(root: Path, n_episodes: int = 6, seed: int = 0) -> Path:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from armdata.dataset.writer import state_columns, state_features

    codec = CommandCodec(ActionConfig())
    raws = synthetic_episodes(n_episodes, seed)
    stats, _ = fit_cleaning(CleaningConfig(), raws, RAW_NAMES)
    names = [f"j{i + 1}" for i in range(6)] + ["gripper"]
    features = {  # the layout `armdata build` writes (armdata.dataset.layout)
        **state_features(stats.names_out),
        RAW_SENSORS: {"dtype": "float32", "shape": (7,), "names": RAW_NAMES},
        ACTION: {"dtype": "float32", "shape": (7,), "names": names},
        COMMAND_BINS: {"dtype": "int64", "shape": (7,), "names": names},
    }
    ds = LeRobotDataset.create(repo_id="local/txl_synthetic", fps=10, features=features, root=root,
                               use_videos=False)
    try:
        for raw in raws:
            state = stats.transform(raw)
            act = commands_for(state)
            cols = state_columns(state, features)
            target = np.concatenate([np.cumsum(codec.deltas[act[:, :6]], axis=0), act[:, 6:]], axis=1)
            for t in range(len(raw)):
                ds.add_frame({**{k: v[t] for k, v in cols.items()}, RAW_SENSORS: raw[t], COMMAND_BINS: act[t],
                              ACTION: target[t].astype(np.float32), "task": "synthetic"})
            ds.save_episode()
    finally:
        ds.finalize()
    meta = {"format": DATASET_FORMAT, "task": "synthetic", "actions": codec.to_dict(), "cleaning": stats.to_dict(),
            "recipe": {"name": "synthetic", "env": {"task": {"type": "synthetic"}}}}
    (root / ARMDATA_META).write_text(json.dumps(meta, indent=1))
    return root


def copy_folder(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


REPO = Path(__file__).resolve().parents[2]


TINY_TRAINING = ["--policy.d_model=32", "--policy.n_layers=2", "--policy.n_heads=2", "--policy.d_head=8",
                 "--policy.d_inner=64", "--policy.mem_len=16", "--lanes=3", "--segment_len=8", "--progress=false",
                 "--threads=1"]
