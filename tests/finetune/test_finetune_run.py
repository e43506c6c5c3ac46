"""`armdata finetune RECIPE`, end to end on a tiny pretrained folder: the run writes a policy folder, its history
(an evaluation at step 0 and every eval_every env steps), its curves and its checkpoints; a run killed with
SIGKILL leaves its last checkpoint whole and `--resume=true` continues from it; a NaN loss stops the run naming
the update and env step; bad recipe values are refused naming the field; the baselines run in the same loop."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from finetune_helpers import GRASP_RECIPE, REPO, TINY_RUN

from armdata.cli import main
from armdata.errors import ConfigError
from policies.dqn.folder import load_folder
from policies.dqn.replay import Batch
from policies.dqn.train import FinetuneConfig, Learner, TrainingDivergedError, latest_checkpoint, parse


def _finetune(policy: Path, out: Path, *extra: str) -> int:
    return main(["finetune", str(GRASP_RECIPE), f"--policy={policy}", f"--output={out}", *TINY_RUN, *extra])


def _history(out: Path) -> list[dict]:
    return json.loads((out / "training" / "history.json").read_text())


def test_a_run_writes_a_folder_its_history_curves_and_checkpoints(tiny_policy, tmp_path):
    out = tmp_path / "tuned"
    assert _finetune(tiny_policy, out, "--env_steps=128") == 0
    policy, _, _ = load_folder(out)
    assert policy.config.q_prior and policy.config.type == "txl_dqn"
    hist = _history(out)
    assert [h["env_steps"] for h in hist] == [0, 64, 128]
    assert hist[0]["updates"] == 0 and hist[-1]["updates"] > 0
    for key in ("success", "success_ci", "return", "td_loss", "margin_loss", "q", "mc", "agreement", "eps",
                "env_steps_per_s"):
        assert key in hist[-1], key
    assert np.isfinite(hist[-1]["td_loss"]) and 0 <= hist[-1]["agreement"] <= 1
    assert (out / "training" / "curves.png").stat().st_size > 1000
    meta = json.loads((out / "training" / "dataset_meta.json").read_text())
    pre_seeds = set(json.loads((tiny_policy / "training" / "dataset_meta.json").read_text())["seeds"])
    assert pre_seeds < set(meta["seeds"]) and max(meta["seeds"]) < 2**32
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["step_000000064", "step_000000128"]
    assert not (out / ".actor_policy").exists()
    # a fresh run in the same folder starts afresh, refusing to mix with the old checkpoints
    assert main(["eval", str(out), "--task", "grasp", "--episodes", "1", "--workers", "1", "--output",
                 str(tmp_path / "eval")]) == 0


def test_a_run_killed_with_sigkill_resumes_from_its_last_checkpoint(tiny_policy, tmp_path):
    out = tmp_path / "tuned"
    cmd = [sys.executable, "-m", "armdata.cli", "finetune", str(GRASP_RECIPE), f"--policy={tiny_policy}",
           f"--output={out}", *TINY_RUN, "--env_steps=100000"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.time() + 300

        def newest() -> int:  # the newest checkpoint's env step (-1: none yet)
            ckpt = latest_checkpoint(out) if (out / "checkpoints").is_dir() else None
            return int(ckpt.name.split("_")[1]) if ckpt is not None else -1

        while time.time() < deadline and newest() < 128:  # one after the first updates
            time.sleep(0.5)
        assert newest() >= 128, "no checkpoint after the first updates within 300 s"
        time.sleep(1.0)  # somewhere in the middle of the next interval (or of writing its checkpoint)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    ckpt = latest_checkpoint(out)
    state = json.loads((ckpt / "training_state" / "training_state.json").read_text())
    load_folder(ckpt / "pretrained_model")  # whole: a policy folder that loads
    done = state["env_steps"]
    assert done >= 128 and state["updates"] > 0
    # the recipe must be the same (only env_steps may change) ...
    assert _finetune(tiny_policy, out, "--resume=true", f"--env_steps={done + 128}", "--lr=0.001") == 2
    # ... then it goes on from the checkpoint: its history first, the counters where they were (the replay starts
    # empty again, so the first updates wait for learning_starts new transitions)
    assert _finetune(tiny_policy, out, "--resume=true", f"--env_steps={done + 128}") == 0
    hist = _history(out)
    assert json.dumps(hist[:len(state["history"])]) == json.dumps(state["history"])  # (NaN != NaN: as text)
    assert [h["env_steps"] for h in hist[len(state["history"]):]] == [done + 64, done + 128]
    assert hist[-1]["updates"] > 0
    final = json.loads((latest_checkpoint(out) / "training_state" / "training_state.json").read_text())
    assert final["updates"] > state["updates"] and final["lane_episodes"] >= state["lane_episodes"]


def test_a_nan_loss_stops_the_run_naming_the_update_and_the_env_step(tiny_policy, tmp_path, capsys):
    assert _finetune(tiny_policy, tmp_path / "tuned", "--env_steps=128", "--lr=1e30", "--value_warmup=0") == 1
    err = capsys.readouterr().err
    assert "at learner update" in err and "env step" in err and "fine-tuning stopped" in err


def test_the_learner_refuses_a_nan_loss_before_it_steps():
    from policies.dqn.folder import grow_from_txl

    policy, _, _ = grow_from_txl(REPO / "pretrained" / "grasp")
    cfg = FinetuneConfig(policy="x", task="grasp")
    learner = Learner(policy.q, cfg, policy.config.action_nvec, 1.0)
    B, C = 4, sum(policy.config.action_nvec)
    before = [p.detach().clone() for p in policy.q.parameters()]
    batch = Batch(x=torch.randn(B, 128), prior=torch.randn(B, C), action=torch.zeros(B, 7, dtype=torch.int64),
                  ret=torch.tensor([0.0, float("nan"), 0.0, 0.0]), disc=torch.zeros(B), x_next=torch.randn(B, 128),
                  prior_next=torch.randn(B, C), demo=torch.zeros(B, dtype=torch.bool))
    with pytest.raises(TrainingDivergedError, match="at learner update 1, env step 77"):
        learner.update(batch, 77)
    assert all(torch.equal(a, b) for a, b in zip(before, policy.q.parameters()))


@pytest.mark.parametrize("args, message", [
    (["--gamma=1.5"], "gamma=1.5 is invalid"),
    (["--init=lstm"], "init='lstm' is invalid"),
    (["--explore=uniform"], "explore='uniform' is invalid with init='pretrained'"),
    (["--demo_episodes=0", "--demo_ratio=0.5"], "demo_ratio=0.5 needs demonstrations"),
    (["--eps_start=0.01", "--eps_end=0.1"], "eps_end=0.1 is invalid"),
    (["--task=jump"], "task='jump' is invalid"),
    (["--q.deviate=-1"], "q.deviate=-1"),
    (["--method=self_imitation", "--init=mlp"], "method='self_imitation' is invalid with init='mlp'"),
    (["--learning_starts=10", "--batch_size=256"], "learning_starts=10 is invalid"),
])
def test_bad_recipe_values_are_refused_naming_the_field(args, message, capsys):
    assert main(["finetune", str(GRASP_RECIPE), *args]) == 2
    assert message in capsys.readouterr().err


def test_a_misspelt_field_and_a_folder_of_another_task_are_refused(capsys, tmp_path):
    assert main(["finetune", str(GRASP_RECIPE), "--gama=0.9"]) == 2
    assert main(["finetune", str(GRASP_RECIPE), "--policy=pretrained/path_planning", f"--output={tmp_path}"]) == 2
    assert "task='grasp' is invalid for policy='pretrained/path_planning'" in capsys.readouterr().err


@pytest.mark.parametrize("task", ["grasp", "path_planning", "dynamic_obstacles", "delayed_reach"])
def test_every_shipped_recipe_parses(task):
    cfg = parse(str(REPO / "recipes" / f"finetune_{task}.yaml"), [])
    assert cfg.task == task and cfg.policy == f"pretrained/{task}" and cfg.init == "pretrained"


@pytest.mark.parametrize("extra", [["--init=scratch", "--explore=uniform", "--eps_start=1.0", "--burn_in=4",
                                    "--seq_len=8"],
                                   ["--init=mlp", "--explore=uniform", "--eps_start=1.0"],
                                   ["--method=self_imitation"]])
def test_the_baselines_run_in_the_same_loop_and_write_folders_armdata_eval_loads(tiny_policy, tmp_path, extra):
    out = tmp_path / "baseline"
    assert _finetune(tiny_policy, out, "--env_steps=64", *extra) == 0
    assert [h["env_steps"] for h in _history(out)][0] == 0
    assert main(["eval", str(out), "--task", "grasp", "--episodes", "1", "--workers", "1", "--output",
                 str(tmp_path / "eval")]) == 0


def test_config_errors_are_config_errors():
    with pytest.raises(ConfigError, match="replay_size=10 is invalid"):
        FinetuneConfig(policy="p", task="grasp", replay_size=10, batch_size=32, learning_starts=32)
