"""Decoding a step's per-joint probabilities into command bins (policy.decode): the argmax, or the bin nearest the
expected joint-target change with the rounding's residual carried to the next step (error diffusion)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from policy_helpers import copy_folder, tiny_policy_config
from test_txl_ensemble import drive
from test_txl_shield import SHIELD, _config, _scene

from armdata.actions import ActionConfig, CommandCodec
from armdata.errors import ConfigError
from policies.txl import TXLPolicy
from policies.txl.closed_loop import EnsembleController, TXLController, acting_config, policy_env_config
from policies.txl.heads import argmax_commands

DELTAS = np.array(CommandCodec(ActionConfig()).deltas)  # (11,) rad, ascending, the env's bins
K = len(DELTAS)


def _policy(**kw) -> TXLPolicy:
    return TXLPolicy(tiny_policy_config(command_deltas=[float(x) for x in DELTAS], decode="expected", **kw)).eval()


def _logits(probs: np.ndarray, gripper_closed: bool = True) -> torch.Tensor:
    """Per-joint probabilities (6, K) -> logits (1, 6 K + 2) whose softmax they are."""
    g = [0.0, 1.0] if gripper_closed else [1.0, 0.0]
    return torch.tensor(np.concatenate([np.log(probs).ravel(), g]), dtype=torch.float32)[None]


def test_expected_decoding_tracks_the_expected_change_within_half_a_bin():
    rng = np.random.default_rng(0)
    policy, state = _policy(), torch.zeros(1, 7)
    policy.reset()
    half_gap = np.diff(DELTAS).max() / 2
    wanted, executed, greedy = np.zeros(6), np.zeros(6), np.zeros(6)
    for _ in range(300):
        probs = rng.dirichlet(np.full(K, 0.3), size=6)  # (6, K): a different distribution every step
        cmd = policy.commands_from(state, _logits(probs))[0].numpy()
        assert cmd[-1] == 1  # the gripper keeps its argmax
        wanted += probs @ DELTAS
        executed += DELTAS[cmd[:6]]
        greedy += DELTAS[probs.argmax(-1)]
        assert np.abs(executed - wanted).max() <= half_gap + 1e-6  # never more than half a bin behind
    assert np.abs(greedy - wanted).max() > 10 * half_gap  # where the argmax of the same steps drifts away


def test_a_two_bin_mix_alternates_in_proportion_where_argmax_keeps_one_bin():
    policy, state = _policy(), torch.zeros(1, 7)
    probs = np.full((6, K), 1e-6)
    probs[:, 6], probs[:, 7] = 0.6, 0.4  # the expert's labels split 60 / 40 between two neighbouring bins
    probs /= probs.sum(-1, keepdims=True)
    logits = _logits(probs)
    policy.reset()
    cmds = np.stack([policy.commands_from(state, logits)[0].numpy() for _ in range(100)])
    assert set(np.unique(cmds[:, :6])) == {6, 7}
    np.testing.assert_allclose(DELTAS[cmds[:, :6]].mean(0), probs @ DELTAS, atol=(DELTAS[7] - DELTAS[6]) / 100)
    assert (argmax_commands(logits, policy.config.action_nvec)[0, :6] == 6).all()


def test_a_sure_step_decodes_as_its_argmax_and_reset_forgets_the_residual():
    rng = np.random.default_rng(1)
    policy, state = _policy(), torch.zeros(1, 7)
    sure = np.full((6, K), 1e-9)
    sure[np.arange(6), rng.integers(0, K, 6)] = 1.0
    logits = _logits(sure / sure.sum(-1, keepdims=True))
    policy.reset()
    assert torch.equal(policy.commands_from(state, logits), argmax_commands(logits, policy.config.action_nvec))
    steps = [_logits(rng.dirichlet(np.ones(K), size=6)) for _ in range(20)]
    first = [policy.commands_from(state, x) for x in steps]
    policy.reset()
    again = [policy.commands_from(state, x) for x in steps]
    assert all(torch.equal(a, b) for a, b in zip(first, again))


def test_decode_is_checked_saved_and_set_for_acting(tmp_path):
    with pytest.raises(ConfigError, match=r"policy.decode.*'sample'.*argmax.*expected"):
        tiny_policy_config(decode="sample")
    assert tiny_policy_config().decode == "argmax"
    policy = _policy()
    with pytest.raises(ConfigError, match="command_deltas of the 11 bins"):
        TXLPolicy(tiny_policy_config(decode="expected")).commands_from(torch.zeros(1, 7), torch.zeros(1, 68))
    policy.save_pretrained(tmp_path / "p")
    assert json.loads((tmp_path / "p" / "config.json").read_text())["decode"] == "expected"
    assert TXLPolicy.from_pretrained(tmp_path / "p").config.decode == "expected"
    assert acting_config(tiny_policy_config(), {"decode": "expected"}).decode == "expected"


def test_the_shield_checks_the_expected_command_and_keeps_it_when_it_has_room():
    torch.manual_seed(0)
    policy = TXLPolicy(_config(**SHIELD, decode="expected")).eval()
    state = _scene(np.array([0.0, 1.8, -0.9, 0.0, 0.9, 0.0]), [(0.2, 0.6, 0.3, 0.05)])  # far to the side
    probs = np.full((6, K), 1e-6)
    probs[:, 6], probs[:, 9] = 0.55, 0.45  # argmax bin 6; expected change nearest bin 8
    logits = _logits(probs / probs.sum(-1, keepdims=True))
    policy.reset()
    cmd = policy.commands_from(state, logits)
    assert (cmd[0, :6] == 8).all() and not torch.equal(cmd, argmax_commands(logits, policy.config.action_nvec))


def test_expected_decoding_drives_a_folder_and_an_ensemble(path_planning_policy, tmp_path):
    assert TXLController(path_planning_policy).policy.config.decode == "expected"  # the recipe's, saved
    twin = copy_folder(path_planning_policy, tmp_path / "twin")
    acting = {"shield": False, "decode": "expected"}
    env_cfg = policy_env_config(path_planning_policy)
    _, alone = drive(TXLController(path_planning_policy, overrides=acting), env_cfg, 1_000_000, 20)
    _, both = drive(EnsembleController([path_planning_policy, twin], overrides=acting), env_cfg, 1_000_000, 20)
    _, greedy = drive(TXLController(path_planning_policy, overrides={"shield": False, "decode": "argmax"}), env_cfg,
                      1_000_000, 20)
    assert np.array_equal(np.stack(alone), np.stack(both))  # the residual lives in the first member, reset by it
    assert not np.array_equal(np.stack(alone), np.stack(greedy))
