"""The shipped policy folders act exactly as they did when their golden episodes were recorded.

tests/policies/golden/<folder>.safetensors holds one closed-loop episode of each folder in pretrained/ (written by
tests/policies/golden/make_golden.py, see the README there): the raw sensor vectors the controller received, step by
step, and the int64 command it returned. Here the folder is loaded with the current code, reset, and fed the same raw
vectors in order (open loop, as policies/txl/closed_loop.py's TXLController feeds them: sensors -> preprocessor ->
select_action -> postprocessor); every command, every step, every joint must be the recorded one. A refactor that
changes nothing changes no command; a deliberate change of how a shipped folder acts re-records the goldens.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from policy_helpers import REPO

GOLDEN = Path(__file__).resolve().parent / "golden"
FOLDERS = sorted(p.parent for p in (REPO / "pretrained").glob("*/config.json"))
SENSORS_KEY = "observation.sensors"  # armdata.constants.OBS_SENSORS
REGENERATE = "python tests/policies/golden/make_golden.py"


def load_golden(name: str) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    from safetensors import safe_open
    from safetensors.numpy import load_file

    file = GOLDEN / f"{name}.safetensors"
    if not file.is_file():
        pytest.fail(f"shipped folder pretrained/{name} has no golden episode {file} (record it: {REGENERATE})")
    with safe_open(str(file), framework="np") as f:
        meta = f.metadata() or {}
    return load_file(str(file)), meta


def replay(folder: Path, raws: np.ndarray, overrides: dict) -> np.ndarray:
    """(T, A) int64: the folder's commands for the raw vectors `raws` (T, D), fed in order after a reset."""
    import torch

    from policies.txl.folder import load_policy_folder

    policy, pre, post = load_policy_folder(folder, device="cpu")
    if overrides:  # closed_loop.json's acting-only fields, as TXLController sets them
        policy.config = dataclasses.replace(policy.config, **overrides)
    policy.reset()
    if hasattr(pre, "reset"):
        pre.reset()
    out = []
    for raw in raws:
        obs = {SENSORS_KEY: torch.as_tensor(np.asarray(raw, dtype=np.float32))}
        out.append(np.asarray(post(policy.select_action(pre(obs)))[0].numpy(), dtype=np.int64))
    return np.stack(out)


def assert_same_commands(got: np.ndarray, want: np.ndarray, what: str) -> None:
    assert got.shape == want.shape, f"{what}: commands of shape {got.shape}, recorded {want.shape}"
    bad = np.flatnonzero((got != want).any(axis=1))
    if len(bad):
        t = int(bad[0])
        joints = np.flatnonzero(got[t] != want[t]).tolist()
        raise AssertionError(f"{what}: {len(bad)} of {len(want)} steps differ from the recorded episode, first at "
                             f"step {t} (joints {joints}): got {got[t].tolist()}, recorded {want[t].tolist()}. "
                             f"If this folder's behaviour is meant to change, re-record: {REGENERATE}")


def test_every_shipped_folder_has_a_golden_episode():
    assert FOLDERS, f"no policy folder in {REPO / 'pretrained'}"
    names = {f.name for f in FOLDERS}
    goldens = {p.stem for p in GOLDEN.glob("*.safetensors")}
    assert names == goldens, f"shipped folders {sorted(names)}, golden episodes {sorted(goldens)} ({REGENERATE})"


@pytest.mark.parametrize("folder", FOLDERS, ids=[f.name for f in FOLDERS])
def test_shipped_folder_replays_its_golden_commands(folder):
    tensors, meta = load_golden(folder.name)
    raws, want = tensors["raw"], tensors["commands"]
    assert want.dtype == np.int64 and raws.ndim == 2 and len(raws) == len(want) >= 10, (raws.shape, want.shape)
    overrides = json.loads(meta.get("policy_overrides", "{}"))
    record = json.loads((folder / "closed_loop.json").read_text())
    assert overrides == (record.get("policy_overrides") or {}), "the golden was recorded with other overrides"
    assert_same_commands(replay(folder, raws, overrides), want, f"{folder.name} (overrides {overrides})")
    if "commands_as_loaded" in tensors:  # the folder as a user loads it (e.g. with its shield on)
        assert_same_commands(replay(folder, raws, {}), tensors["commands_as_loaded"], f"{folder.name} as loaded")
