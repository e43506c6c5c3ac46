"""Fixtures for the Transformer-XL policy tests: tiny models and tiny armdata-layout datasets.

`armdata_dataset` is a real dataset built by `armdata build` (Grasp, 4 episodes) when the build works in this
checkout; `synthetic_dataset` is written with LeRobot's own writer plus an armdata meta file, in about a second,
with raw sensors (some readings dropped), cleaned states and command bins that depend on the state. The plain
helpers live in policy_helpers.py.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from policy_helpers import REPO, TINY_TRAINING, tiny_policy_config, write_synthetic_dataset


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


@pytest.fixture(scope="session")
def path_planning_dataset(tmp_path_factory) -> Path:
    """A real 3-episode PathPlanning dataset built by `armdata build` (5 obstacle slots, joint targets)."""
    from armdata.cli import main as armdata_main

    root = tmp_path_factory.mktemp("txl_pp") / "pp"
    assert armdata_main(["build", str(REPO / "recipes/path_planning.yaml"), "--episodes=3", f"--root={root}",
                         "--workers=1"]) == 0
    return root


@pytest.fixture(scope="session")
def path_planning_policy(path_planning_dataset, tmp_path_factory) -> Path:
    """`armdata pretrain recipes/pretrain_path_planning.yaml` on it, 1 epoch, tiny model, the shipped recipe's
    set encoder and arm geometry."""
    from armdata.cli import main as armdata_main

    out = tmp_path_factory.mktemp("txl_pp_policy") / "policy"
    assert armdata_main(["pretrain", str(REPO / "recipes/pretrain_path_planning.yaml"),
                         f"--dataset={path_planning_dataset}", "--epochs=1", f"--output={out}", *TINY_TRAINING,
                         "--policy.set_dim=8"]) == 0
    return out
