"""Hub-style policy folders: one call to save, one to load policy + processors (files.py checks each file).

    policy, pre, post = load_policy_folder("pretrained/grasp")
No pickle: JSON and safetensors only.
"""

from __future__ import annotations

from pathlib import Path

from policies.txl.files import (  # noqa: F401  (re-exported: the folder's file names and checks)
    CONFIG_FILE,
    POLICY_FILES,
    POSTPROCESSOR_FILE,
    PREPROCESSOR_FILE,
    PROCESSOR_FILES,
    WEIGHTS_FILE,
    PolicyFolderError,
    check_files,
    check_weights,
    load_config,
    root_cause,
)
from policies.txl.modeling_txl import TXLPolicy


def save_policy_folder(path: Path, policy, preprocessor, postprocessor) -> None:
    """config.json + model.safetensors + processor files, all in `path`."""
    path = Path(path)
    policy.save_pretrained(path)
    preprocessor.save_pretrained(path)
    postprocessor.save_pretrained(path)


def load_policy_folder(path: Path, device: str | None = None):
    """(policy in eval mode, preprocessor, postprocessor) from a folder, after checking every file."""
    from lerobot.policies.factory import make_pre_post_processors

    path = Path(path)
    check_files(path)
    config = load_config(path)
    if device is not None:
        config.device = device
    policy = TXLPolicy.from_pretrained(path, config=config)
    try:
        pre, post = make_pre_post_processors(config, pretrained_path=str(path))
    except Exception as e:
        raise PolicyFolderError(f"processor files in {path} cannot be loaded: {e}") from e
    return policy, pre, post
