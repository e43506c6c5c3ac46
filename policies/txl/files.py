"""The files of a hub-style policy folder, and checks that name what is wrong (folder.py loads and saves whole
folders; this module never imports the model, so the model can use it).

A folder written by `folder.save_policy_folder` (or `armdata pretrain`):
  config.json                       TXLConfig, draccus-encoded, with "type": "txl"
  model.safetensors                 weights
  policy_preprocessor.json (+ state files, if any)    raw sensors -> state (cleaning stats inside)
  policy_postprocessor.json                            command bins (codec inside)
No pickle: JSON and safetensors only.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from safetensors import safe_open

from armdata.errors import ConfigError
from policies.txl.configuration_txl import TXLConfig, drop_removed_fields

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
PREPROCESSOR_FILE = "policy_preprocessor.json"
POSTPROCESSOR_FILE = "policy_postprocessor.json"
POLICY_FILES = (CONFIG_FILE, WEIGHTS_FILE)
PROCESSOR_FILES = (PREPROCESSOR_FILE, POSTPROCESSOR_FILE)


class PolicyFolderError(ValueError):
    """A policy folder is incomplete or inconsistent; the message names the file and the problem."""


def check_files(path: Path, names=POLICY_FILES + PROCESSOR_FILES) -> None:
    path = Path(path)
    if not path.is_dir():
        raise PolicyFolderError(f"policy folder {path} does not exist")
    missing = [n for n in names if not (path / n).is_file()]
    if missing:
        raise PolicyFolderError(f"policy folder {path} is missing {', '.join(missing)} "
                                f"(a complete folder has {', '.join(names)})")


def load_config(path: Path, config_cls: type = TXLConfig, policy_type: str = "txl",
                hint: str = "load it with that policy's class, e.g. lerobot's make_policy"):
    """config.json -> `config_cls` (TXLConfig, or a subclass such as the fine-tuned DQNConfig of `policy_type`);
    unknown keys, another policy type or invalid values raise PolicyFolderError (`hint` says what to do with another
    type). Keys of removed options at their old defaults are dropped (`configuration_txl.drop_removed_fields`)."""
    import draccus

    path = Path(path)
    check_files(path, (CONFIG_FILE,))
    file = path / CONFIG_FILE
    try:
        raw = json.loads(file.read_text())
    except json.JSONDecodeError as e:
        raise PolicyFolderError(f"{file} is not valid JSON: {e}") from e
    if not isinstance(raw, dict):
        raise PolicyFolderError(f"{file} must hold a JSON object, got {type(raw).__name__}")
    ptype = raw.pop("type", None)
    if ptype != policy_type:
        raise PolicyFolderError(f"{file} is a config for policy type {ptype!r}, not {policy_type!r} ({hint})")
    try:
        raw = drop_removed_fields(raw, str(file))
    except ConfigError as e:
        raise PolicyFolderError(str(e)) from None
    known = {f.name for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise PolicyFolderError(f"{file} has unknown keys {unknown}; valid keys are {sorted(known)}")
    try:
        return draccus.decode(config_cls, raw)
    except Exception as e:  # draccus decoding errors, wrapping our ConfigError from __post_init__
        raise PolicyFolderError(f"{file} has an invalid value: {root_cause(e)}") from e


def root_cause(e: BaseException) -> str:
    """draccus wraps the dataclass's own error ("Couldn't instantiate class ..."): report the innermost one."""
    msgs = [str(e)]
    while e.__cause__ is not None or e.__context__ is not None:
        e = e.__cause__ or e.__context__
        msgs.append(str(e))
    return msgs[-1] if len(msgs) > 1 else msgs[0]


def check_weights(path: Path, policy) -> None:
    """model.safetensors must hold exactly the tensors `policy` (built from config.json) has, with its shapes."""
    path = Path(path)
    check_files(path, (WEIGHTS_FILE,))
    file = path / WEIGHTS_FILE
    expected = {k: tuple(v.shape) for k, v in policy.state_dict().items()}
    try:
        with safe_open(str(file), framework="pt") as f:
            found = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    except Exception as e:
        raise PolicyFolderError(f"{file} is not a readable safetensors file: {e}") from e
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    wrong = [f"{k}: {found[k]} in the file, {expected[k]} for the config"
             for k in sorted(set(expected) & set(found)) if expected[k] != found[k]]
    problems = []
    if wrong:
        problems.append("shapes do not match config.json (d_model, n_layers, n_heads, d_head, d_inner, "
                        "action_nvec, input_features): " + "; ".join(wrong[:8])
                        + (f"; and {len(wrong) - 8} more" if len(wrong) > 8 else ""))
    if missing:
        problems.append(f"missing tensors {missing[:8]}" + (f" and {len(missing) - 8} more" if len(missing) > 8
                                                              else ""))
    if unexpected:
        problems.append(f"unexpected tensors {unexpected[:8]}"
                        + (f" and {len(unexpected) - 8} more" if len(unexpected) > 8 else ""))
    if problems:
        raise PolicyFolderError(f"{file} does not match {path / CONFIG_FILE}: " + "; ".join(problems))
