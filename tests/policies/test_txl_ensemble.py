"""Several policy folders act as one controller (`EnsembleController`): each step, the per-head argmax of the
members' mean probabilities, through the first member's shield; misfits are named."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch
from policy_helpers import copy_folder

from armdata.constants import OBS_STATE
from armdata.errors import ConfigError
from policies.txl.closed_loop import (
    EnsembleController,
    TXLController,
    evaluate_closed_loop,
    held_out_seeds,
    main,
    policy_env_config,
    training_seeds,
)
from policies.txl.heads import argmax_commands, head_log_probs


def perturbed_copy(src, dst, seed: int = 1, scale: float = 0.3):
    """A copy of a policy folder with every float weight moved by noise: another member that decides otherwise."""
    from safetensors.torch import load_file, save_file

    out = copy_folder(src, dst)
    g = torch.Generator().manual_seed(seed)
    w = load_file(out / "model.safetensors")
    save_file({k: v + scale * v.std().nan_to_num(1.0) * torch.randn(v.shape, generator=g)
               if v.is_floating_point() and v.numel() > 1 else v for k, v in w.items()}, out / "model.safetensors")
    return out


def drive(ctrl, env_cfg, seed: int, steps: int):
    """The raw observations and commands of `steps` steps of `ctrl` driving from `seed`."""
    from armdata.envs import make_env

    env = make_env(env_cfg)
    obs, _ = env.reset(seed=seed)
    ctrl.reset()
    raws, cmds = [], []
    for _ in range(steps):
        raws.append(obs)
        cmds.append(ctrl(obs))
        obs, _, term, trunc, _ = env.step(cmds[-1])
        if term or trunc:
            break
    env.close()
    return raws, cmds


@pytest.mark.parametrize("shield", [False, True])
def test_ensemble_command_is_the_argmax_of_the_members_mean_probabilities(path_planning_policy, tmp_path, shield):
    a, b = path_planning_policy, perturbed_copy(path_planning_policy, tmp_path / "b")
    acting = {"shield": shield, "decode": "argmax"}  # the rule below; the expected decoding: test_txl_decode.py
    env_cfg = policy_env_config(a)
    ens = EnsembleController([a, b], overrides=acting)
    # the rule written out, on fresh copies of both members fed the same readings
    ma, mb = TXLController(a, overrides=acting), TXLController(b, overrides=acting)
    nvec = ma.policy.config.action_nvec
    differs = steps = 0
    for seed in held_out_seeds(3):
        raws, cmds = drive(ens, env_cfg, seed, 25)
        ma.reset(), mb.reset()
        for raw, cmd in zip(raws, cmds):
            ba, bb = ma.pre(ma.observation(raw)), mb.pre(mb.observation(raw))
            pa = head_log_probs(ma.policy.step_scores(ba), nvec).exp()
            pb = head_log_probs(mb.policy.step_scores(bb), nvec).exp()
            mean = ((pa + pb) / 2).log()
            want = (ma.policy.collision_shield(ba[OBS_STATE], mean, ma.policy.config) if shield
                    else argmax_commands(mean, nvec))
            assert np.array_equal(cmd, ma.post(want)[0].numpy())
            differs += not torch.equal(argmax_commands(pa, nvec), argmax_commands(pb, nvec))
            steps += 1
    assert steps >= 20 and differs > 0  # the members disagree, so the mean decides something


def test_an_ensemble_of_a_folder_with_itself_acts_like_the_folder(path_planning_policy, tmp_path):
    twin = copy_folder(path_planning_policy, tmp_path / "twin")
    env_cfg = policy_env_config(path_planning_policy)
    seed = held_out_seeds(1)[0]
    _, alone = drive(TXLController(path_planning_policy, overrides={"shield": False}), env_cfg, seed, 20)
    _, both = drive(EnsembleController([path_planning_policy, twin], overrides={"shield": False}), env_cfg, seed, 20)
    assert np.array_equal(np.stack(alone), np.stack(both))


def test_ensemble_closed_loop_holds_out_every_members_seeds_and_runs_from_the_command_line(
        path_planning_policy, tmp_path, capsys):
    b = perturbed_copy(path_planning_policy, tmp_path / "b")
    assert training_seeds([path_planning_policy, b]) == training_seeds(path_planning_policy) | training_seeds(b)
    env_cfg = policy_env_config(path_planning_policy, ["--task.max_seconds=1.0"])
    res = evaluate_closed_loop([path_planning_policy, b], env_cfg, episodes=2)
    assert len(res.episodes) == 2 and not {e.seed for e in res.episodes} & training_seeds(path_planning_policy)
    capsys.readouterr()
    assert main([f"--policy={path_planning_policy}", f"--policy={b}", "--episodes=1", "--env.task.max_seconds=1.0",
                 "--policy.shield=false", f"--json={tmp_path / 'r.json'}"]) == 0
    assert "path_planning: " in capsys.readouterr().out
    assert len(json.loads((tmp_path / "r.json").read_text())["episodes"]) == 1


def test_ensemble_misfits_are_named(path_planning_policy, policy_dir):
    with pytest.raises(ConfigError, match="at least 2 policy folders"):
        EnsembleController([path_planning_policy])
    with pytest.raises(ConfigError, match=re.escape(f"{policy_dir} does not fit the ensemble: its sensor channels")):
        EnsembleController([path_planning_policy, policy_dir])
    with pytest.raises(SystemExit):  # the command line says so too
        main([f"--policy={path_planning_policy}", f"--policy={policy_dir}", "--episodes=1"])
