"""Fixtures for the Transformer-XL policy tests: tiny models and tiny armdata-layout datasets.

`armdata_dataset` is a real dataset built by `armdata build` (Grasp, 4 episodes) when the build works in this
checkout; `synthetic_dataset` is written with LeRobot's own writer plus an armdata meta file, in about a second,
with raw sensors (some readings dropped), cleaned states and command bins that depend on the state.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from armdata.actions import ActionConfig, CommandCodec
from armdata.cleaning import CleaningConfig, fit_cleaning
from armdata.constants import ACTION, ARMDATA_META, OBS_SENSORS, OBS_STATE

RAW_NAMES = [f"sensor.{i}" for i in range(7)]


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    """Tiny models: one thread is as fast, and immune to contention on a shared 2-core machine."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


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

    codec = CommandCodec(ActionConfig())
    raws = synthetic_episodes(n_episodes, seed)
    stats, _ = fit_cleaning(CleaningConfig(), raws, RAW_NAMES)
    D = len(stats.names_out)
    features = {
        OBS_STATE: {"dtype": "float32", "shape": (D,), "names": list(stats.names_out)},
        OBS_SENSORS: {"dtype": "float32", "shape": (7,), "names": RAW_NAMES},
        ACTION: {"dtype": "int64", "shape": (7,), "names": [f"j{i + 1}" for i in range(6)] + ["gripper"]},
    }
    ds = LeRobotDataset.create(repo_id="local/txl_synthetic", fps=10, features=features, root=root,
                               use_videos=False)
    try:
        for raw in raws:
            state = stats.transform(raw)
            act = commands_for(state)
            for t in range(len(raw)):
                ds.add_frame({OBS_STATE: state[t], OBS_SENSORS: raw[t], ACTION: act[t], "task": "synthetic"})
            ds.save_episode()
    finally:
        ds.finalize()
    meta = {"task": "synthetic", "actions": codec.to_dict(), "cleaning": stats.to_dict(),
            "recipe": {"name": "synthetic", "env": {"task": {"type": "synthetic"}}}}
    (root / ARMDATA_META).write_text(json.dumps(meta, indent=1))
    return root


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory) -> Path:
    return write_synthetic_dataset(tmp_path_factory.mktemp("txl") / "synthetic", n_episodes=6, seed=0)


@pytest.fixture(scope="session")
def synthetic_dataset_b(tmp_path_factory) -> Path:
    """A second dataset with other episodes, hence other cleaning statistics."""
    return write_synthetic_dataset(tmp_path_factory.mktemp("txl") / "synthetic_b", n_episodes=4, seed=1)


@pytest.fixture()
def policy_dir(tmp_path, synthetic_dataset) -> Path:
    """A saved policy folder (tiny model, untrained) with the synthetic dataset's processors."""
    import torch

    from policies.txl import TXLPolicy, make_txl_pre_post_processors
    from policies.txl.data import read_armdata_meta
    from policies.txl.folder import save_policy_folder

    meta = read_armdata_meta(synthetic_dataset)
    torch.manual_seed(0)
    cfg = tiny_policy_config(state_dim=len(meta.state_names))
    policy = TXLPolicy(cfg)
    pre, post = make_txl_pre_post_processors(cfg, cleaning=meta.cleaning, codec=meta.codec)
    out = tmp_path / "policy"
    save_policy_folder(out, policy, pre, post)
    return out


def copy_folder(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def armdata_dataset(tmp_path_factory) -> Path:
    """A real 4-episode Grasp dataset built by `armdata build` (skipped while the build recipe is not shipped)."""
    recipe = REPO / "recipes" / "grasp.yaml"
    if not recipe.is_file():
        pytest.skip(f"{recipe} is not shipped yet: no real dataset to train on")
    from armdata.cli import main as armdata_main

    root = tmp_path_factory.mktemp("txl_real") / "grasp"
    rc = armdata_main(["build", str(recipe), "--episodes=4", f"--root={root}", "--workers=1"])
    assert rc == 0, f"armdata build {recipe} --episodes=4 failed (rc {rc})"
    return root


TINY_TRAINING = ["--policy.d_model=32", "--policy.n_layers=2", "--policy.n_heads=2", "--policy.d_head=8",
                 "--policy.d_inner=64", "--policy.mem_len=16", "--lanes=3", "--segment_len=8", "--progress=false",
                 "--threads=1"]


@pytest.fixture(scope="session")
def trained_policy(training_dataset, tmp_path_factory) -> Path:
    """`armdata pretrain recipes/pretrain_grasp.yaml --dataset=<training_dataset> --epochs=2` (tiny model)."""
    from armdata.cli import main as armdata_main

    out = tmp_path_factory.mktemp("txl_trained") / "policy"
    rc = armdata_main(["pretrain", str(REPO / "recipes/pretrain_grasp.yaml"), f"--dataset={training_dataset}",
                       "--epochs=2", f"--output={out}", *TINY_TRAINING])
    assert rc == 0
    return out


@pytest.fixture(scope="session")
def training_dataset(request, tmp_path_factory) -> Path:
    """The real armdata dataset when the build is shipped, else the synthetic one."""
    if (REPO / "recipes" / "grasp.yaml").is_file():
        return request.getfixturevalue("armdata_dataset")
    return request.getfixturevalue("synthetic_dataset")
