"""Fine-tuned policy folders: the hub-style layout of a pretrained folder, with a `txl_dqn` config.

    out/tuned/
      config.json                 DQNConfig (type "txl_dqn"): the pretrained TXLConfig's fields + the Q-head's
      model.safetensors           model.* (the Transformer-XL and its command head: the pretrained folder's, or
                                  with init=scratch the trunk trained with Q; absent for the MLP baseline), q.*
                                  (the Q-network)
      policy_preprocessor.json    policy_postprocessor.json   the pretrained folder's (cleaning, command bins)
      training/dataset_meta.json  the pretrained folder's, with the env it was fine-tuned in and every seed it
                                  trained on (so evaluation holds them out); finetune_config.json, history.json,
                                  curves.png (`armdata finetune`)

`load_folder(path)` -> (policy, pre, post); `DQNPolicy.from_pretrained` and LeRobot's `make_policy` load the same
folder. `save_folder` writes into a sibling temporary folder and renames it into place, so an interrupted write
(kill -9 included) leaves the previous folder whole. `grow_from_txl` makes the untrained Q-policy of a pretrained
folder (or, for the baselines, of its processors alone).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path

from armdata.errors import ConfigError
from policies.dqn.configuration_dqn import DQNConfig
from policies.txl.configuration_txl import TXLConfig
from policies.txl.files import (
    CONFIG_FILE,
    POLICY_FILES,
    PROCESSOR_FILES,
    PolicyFolderError,
    check_files,
    check_weights,
)
from policies.txl.files import load_config as load_txl_config

TRAINING_DIR = "training"
META_FILE = "dataset_meta.json"
POLICY_TYPE = "txl_dqn"
INITS = ("pretrained", "scratch", "mlp")  # FinetuneConfig.init

__all__ = ["INITS", "PolicyFolderError", "check_weights", "grow_from_txl", "load_config", "load_folder",
           "save_folder", "write_atomically"]


def folder_type(path: str | Path) -> str | None:
    """The policy type a folder's config.json names (None without a readable one)."""
    try:
        return json.loads((Path(path) / CONFIG_FILE).read_text()).get("type")
    except (OSError, ValueError, AttributeError):
        return None


def load_config(path: str | Path) -> DQNConfig:
    """config.json -> DQNConfig; another policy type, unknown keys or invalid values raise PolicyFolderError."""
    return load_txl_config(Path(path), DQNConfig, POLICY_TYPE, "a pretrained Transformer-XL folder loads with "
                           "policies.txl; fine-tune it with `armdata finetune`")


def load_folder(path: str | Path, device: str | None = None):
    """(DQNPolicy in eval mode, preprocessor, postprocessor) of a fine-tuned folder, every file checked first."""
    from lerobot.policies.factory import make_pre_post_processors

    from policies.dqn.modeling_dqn import DQNPolicy

    path = Path(path)
    check_files(path, POLICY_FILES + PROCESSOR_FILES)
    config = load_config(path)
    if device is not None:
        config.device = device
    policy = DQNPolicy.from_pretrained(path, config=config)
    try:
        pre, post = make_pre_post_processors(config, pretrained_path=str(path))
    except Exception as e:  # noqa: BLE001
        raise PolicyFolderError(f"processor files in {path} cannot be loaded: {e}") from e
    return policy, pre, post


def write_atomically(path: Path, fill) -> Path:
    """`fill(tmp)` writes a folder's contents into a sibling temporary folder, which then replaces `path` (two
    renames; the old folder is kept as `.<name>.old` until the new one is in place)."""
    path = Path(path)
    tmp, old = path.parent / f".{path.name}.tmp", path.parent / f".{path.name}.old"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    fill(tmp)
    if path.exists():
        shutil.rmtree(old, ignore_errors=True)
        os.replace(path, old)
    os.replace(tmp, path)
    shutil.rmtree(old, ignore_errors=True)
    return path


def save_folder(path: str | Path, policy, pre, post, training: dict[str, object] | None = None) -> Path:
    """Write the policy folder at `path` atomically. `training`: file name -> JSON-able object (or a Path to copy)
    for its training/ folder (dataset_meta.json at least, for `armdata eval`)."""

    def fill(tmp: Path) -> None:
        policy.save_pretrained(tmp)
        pre.save_pretrained(tmp)
        post.save_pretrained(tmp)
        if training:
            (tmp / TRAINING_DIR).mkdir()
            for name, value in training.items():
                if isinstance(value, Path):
                    shutil.copy2(value, tmp / TRAINING_DIR / name)
                else:
                    (tmp / TRAINING_DIR / name).write_text(json.dumps(value, indent=1))

    return write_atomically(Path(path), fill)


def q_config(txl: TXLConfig, init: str, shield: bool = False, **q_fields) -> DQNConfig:
    """The DQNConfig grown from a pretrained folder's TXLConfig: its fields, the shield on only with `shield` (then
    with the folder's shield_* fields; ConfigError where the folder's cannot shield), and for `init`:
      "pretrained"  the Transformer-XL trunk and its acting pipeline as the prior
      "scratch"     the same trunk size with GRU gating (GTrXL) at a seeded random init, no dropout (it learns by
                    TD: policies/dqn/sequences.py), no prior
      "mlp"         no trunk: an MLP on the current state, no prior"""
    if init not in INITS:
        raise ConfigError(f"init={init!r} is invalid: choose one of {', '.join(map(repr, INITS))}")
    base = {f.name: getattr(txl, f.name) for f in dataclasses.fields(TXLConfig) if f.init}
    base["shield"] = bool(shield)
    base["ensemble"] = 1
    if init == "scratch":
        base.update(gating="gru", mirror=False, decode="argmax", mixture=1, chunk=1, dropout=0.0, dropatt=0.0)
    if init == "mlp":
        base.update(mirror=False, decode="argmax", mixture=1, chunk=1)
    q_fields.setdefault("q_trunk", "mlp" if init == "mlp" else "txl")
    q_fields.setdefault("q_prior", init == "pretrained")
    return DQNConfig(**base, **q_fields)


def grow_from_txl(txl_dir: str | Path, init: str = "pretrained", seed: int = 0, shield: bool = False, **q_fields):
    """(DQNPolicy, pre, post): the untrained Q-policy of pretrained folder `txl_dir` (see `q_config`)."""
    import torch

    from policies.dqn.modeling_dqn import DQNPolicy
    from policies.txl.folder import load_policy_folder

    txl, pre, post = load_policy_folder(Path(txl_dir))
    if txl.config.ensemble != 1:
        raise ConfigError(f"policy={str(txl_dir)!r} is invalid: an ensemble folder ({txl.config.ensemble} networks)"
                          " cannot be fine-tuned; allowed a one-network folder")
    cfg = q_config(txl.config, init, shield, **q_fields)
    torch.manual_seed(seed)
    policy = DQNPolicy(cfg)
    if init == "pretrained":
        missing = policy.model.load_state_dict(txl.model.state_dict())
        if missing.missing_keys or missing.unexpected_keys:
            raise ConfigError(f"policy={str(txl_dir)!r}: its network does not match the Q-policy's trunk "
                              f"({missing})")
        policy.rebuild_prior()
    policy.eval()
    return policy, pre, post
