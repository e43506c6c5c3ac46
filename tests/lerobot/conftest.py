"""Fixtures of the LeRobot integration tests: tiny real datasets (built by `armdata build`) and the plugins loaded.

The plugins are loaded the way lerobot's commands load them (`register_third_party_plugins`: every installed
distribution named lerobot_policy_* / lerobot_env_*), so these tests also check that the set-up installed them.
"""

from __future__ import annotations

from pathlib import Path

import pytest

SHORT_DR = {"type": "delayed_reach", "delay_s": 2.0}  # ~110 frames per episode


@pytest.fixture(scope="session", autouse=True)
def plugins():
    """lerobot's own plugin discovery (what lerobot-train / lerobot-eval run first)."""
    import importlib.metadata

    from lerobot.utils.import_utils import register_third_party_plugins

    names = {d.metadata.get("Name") for d in importlib.metadata.distributions()}
    missing = {"lerobot_env_armdata", "lerobot_policy_txl"} - names
    assert not missing, f"{missing} not installed: run `source scripts/env.sh` (it installs plugins/)"
    register_third_party_plugins()


@pytest.fixture(scope="session", autouse=True)
def _one_torch_thread():
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def build(root: Path, task: dict, episodes: int, **fields) -> Path:
    import yaml

    from armdata.dataset.build import main

    recipe = root.parent / f"{root.name}.yaml"
    recipe.write_text(yaml.safe_dump({"name": root.name, "episodes": episodes, "workers": 1,
                                      "env": {"task": task, "sensors": {"noise_std": 0.01, "dropout_prob": 0.02}},
                                      **fields}))
    assert main([str(recipe), f"--root={root}"]) == 0
    return root


@pytest.fixture(scope="session")
def datasets_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("lerobot_datasets")


@pytest.fixture(scope="session")
def state_dataset(datasets_dir) -> Path:
    """3 Grasp episodes, no camera (~180 frames)."""
    return build(datasets_dir / "grasp_state", {"type": "grasp"}, 3)


@pytest.fixture(scope="session")
def camera_dataset(datasets_dir) -> Path:
    """2 Grasp episodes with a 32 px front camera."""
    return build(datasets_dir / "grasp_camera", {"type": "grasp"}, 2,
                 camera={"enabled": True, "names": ["front"], "width": 32, "height": 32})


@pytest.fixture(scope="session")
def task_datasets(datasets_dir, state_dataset) -> dict[str, Path]:
    """One small dataset per task (for a stock policy's features and its env's cleaning statistics)."""
    return {"grasp": state_dataset,
            "path_planning": build(datasets_dir / "pp", {"type": "path_planning"}, 1),
            # one obstacle: the space-time planner plans it in about a second (three take tens of seconds)
            "dynamic_obstacles": build(datasets_dir / "do", {"type": "dynamic_obstacles", "n_obstacles": [1, 1]}, 1),
            "delayed_reach": build(datasets_dir / "dr", SHORT_DR, 1)}
