"""Record the golden closed-loop episodes that tests/policies/test_golden_replay.py replays.

    source scripts/env.sh && python tests/policies/golden/make_golden.py [FOLDER_NAME ...]

For each shipped policy folder in pretrained/ (or the named ones): one closed-loop episode, the folder alone driving
its task's simulator from raw sensor readings on the first held-out seed of its closed_loop.json (acting with that
file's `policy_overrides`, as its recorded evaluation did). It writes <folder name>.safetensors beside this script:
  raw                 (T, D)  the raw sensor vectors the controller received, exactly as the env returned them
  commands            (T, A)  int64, the command the controller returned for each of them
  commands_as_loaded  (T, A)  int64, the commands of the folder as loaded (no overrides) fed the same raw vectors
                              open loop; only where closed_loop.json's overrides change the config (e.g. shield)
and the episode's seed, overrides and outcome in the file's metadata.

Rerun it only when a shipped folder's behaviour is meant to change (new weights, a deliberate change of how a
policy acts), and say so in the commit. Uses only APIs that outlive refactors: `load_policy_folder`, the policy's
`reset` / `select_action` / `config`, the processors, `armdata.envs.make_env` and `armdata.config.EnvConfig`;
the little controller logic (policies/txl/closed_loop.py's TXLController) is copied here on purpose.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[2]
MAX_STEPS = 150  # the episode is cut here (the files stay small, the test fast)
SENSORS_KEY = "observation.sensors"  # armdata.constants.OBS_SENSORS


def shipped_folders() -> list[Path]:
    return sorted(p.parent for p in (REPO / "pretrained").glob("*/config.json"))


def closed_loop_record(folder: Path) -> dict:
    return json.loads((folder / "closed_loop.json").read_text())


def golden_seed(folder: Path) -> int:
    """The first seed of closed_loop.json: held out from the folder's training data."""
    return int(closed_loop_record(folder)["episodes"][0]["seed"])


def golden_overrides(folder: Path) -> dict:
    return dict(closed_loop_record(folder).get("policy_overrides") or {})


class Controller:
    """raw sensor vector (D,) -> command (A,) int64: pre -> policy.select_action -> post (TXLController's logic)."""

    def __init__(self, folder: Path, overrides: dict | None = None):
        from policies.txl.folder import load_policy_folder

        self.policy, self.pre, self.post = load_policy_folder(Path(folder), device="cpu")
        cfg = self.policy.config
        if cfg.cameras:
            raise NotImplementedError(f"{folder}: a policy with cameras needs frames too (not recorded here)")
        if overrides:
            new = dataclasses.replace(cfg, **overrides)
            if getattr(new, "shield", False):
                new.check_shield()
            if getattr(new, "mirror", False):
                new.check_mirror()
            self.policy.config = new

    def reset(self) -> None:
        self.policy.reset()
        if hasattr(self.pre, "reset"):
            self.pre.reset()

    def __call__(self, raw: np.ndarray) -> np.ndarray:
        import torch

        obs = {SENSORS_KEY: torch.as_tensor(np.asarray(raw, dtype=np.float32))}
        action = self.post(self.policy.select_action(self.pre(obs)))
        return np.asarray(action[0].numpy(), dtype=np.int64)


def replay(folder: Path, raws: np.ndarray, overrides: dict | None = None) -> np.ndarray:
    """The commands (T, A) int64 the folder gives for the raw vectors `raws` (T, D), fed in order after a reset."""
    ctrl = Controller(folder, overrides)
    ctrl.reset()
    return np.stack([ctrl(r) for r in raws])


def env_config(folder: Path):
    """The EnvConfig of the folder's training data (the recipe's env block in training/dataset_meta.json)."""
    import draccus

    from armdata.config import EnvConfig

    meta_file = folder / "training" / "dataset_meta.json"
    env = json.loads(meta_file.read_text()).get("armdata", {}).get("recipe", {}).get("env", {}) or {}
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        json.dump(env, f)
    try:
        with draccus.config_type("json"):
            return draccus.parse(EnvConfig, config_path=f.name, args=[])
    finally:
        Path(f.name).unlink()


def record(folder: Path) -> dict:
    from armdata.envs import make_env

    seed, overrides = golden_seed(folder), golden_overrides(folder)
    ctrl = Controller(folder, overrides)
    env = make_env(env_config(folder))
    raws, commands = [], []
    try:
        obs, info = env.reset(seed=seed)
        ctrl.reset()
        terminated = truncated = False
        while not (terminated or truncated) and len(raws) < MAX_STEPS:
            raws.append(np.array(obs, copy=True))
            action = ctrl(obs)
            commands.append(action)
            obs, _, terminated, truncated, info = env.step(action)
    finally:
        env.close()
    out = {"raw": np.stack(raws), "commands": np.stack(commands).astype(np.int64)}
    cfg = Controller(folder).policy.config
    if any(getattr(cfg, k) != v for k, v in overrides.items()):
        out["commands_as_loaded"] = replay(folder, out["raw"])
    meta = {"folder": folder.name, "seed": str(seed), "policy_overrides": json.dumps(overrides),
            "steps": str(len(raws)), "ended": "terminated" if terminated else "truncated" if truncated else "cut",
            "success": str(bool(info.get("is_success")))}
    return {"tensors": out, "meta": meta}


def main(argv: list[str]) -> int:
    import torch
    from safetensors.numpy import save_file

    torch.set_num_threads(1)  # (as the closed loop and the tests act: no thread-count dependent reductions)
    folders = shipped_folders()
    if argv:
        folders = [f for f in folders if f.name in argv]
    for folder in folders:
        rec = record(folder)
        path = HERE / f"{folder.name}.safetensors"
        save_file(rec["tensors"], str(path), metadata=rec["meta"])
        shapes = {k: (v.shape, str(v.dtype)) for k, v in rec["tensors"].items()}
        print(f"{path.relative_to(REPO)}: {shapes} {rec['meta']} ({path.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
