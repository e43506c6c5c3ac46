"""At step 0 the Q-policy acts exactly as the pretrained folder acts alone: per joint, its greedy command (the
argmax of Q_d = V + tau_d * centred prior_d + a zero correction) is the folder's own command (its expected
decoding with the error-diffusion residual, chunk ensembling, mirror view, mixture component), on thousands of
states: every state of a 30-episode Grasp dataset (1,830 states), and the PathPlanning states the pretrained policy reaches
on 10 held-out seeds."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from finetune_helpers import REPO, closed_loop_differ, raw_episodes

from policies.dqn.controller import DQNController
from policies.dqn.folder import grow_from_txl
from policies.txl.controller import TXLController


def _compare(ref, ours, episodes) -> tuple[int, int]:
    """(joint-steps that differ, joint-steps) of two controllers fed the same raw readings, episode by episode."""
    differ = total = 0
    for raw in episodes:
        ref.reset()
        ours.reset()
        for obs in raw:
            a, b = ref(obs), ours(obs)
            differ += int((a != b).sum())
            total += a.size
    return differ, total


@pytest.mark.parametrize("decode", ["expected", "argmax"])
def test_greedy_commands_equal_the_pretrained_grasp_folders_on_every_dataset_state(grasp_dataset, tmp_path, decode):
    folder = tmp_path / "grasp"
    shutil.copytree(REPO / "pretrained" / "grasp", folder)
    cfg = json.loads((folder / "config.json").read_text())
    cfg["decode"] = decode  # the shipped folder decodes by the expected change; argmax is the other way it can act
    (folder / "config.json").write_text(json.dumps(cfg))
    episodes = raw_episodes(grasp_dataset)
    differ, total = _compare(TXLController(folder), DQNController(*grow_from_txl(folder)), episodes)
    assert sum(len(e) for e in episodes) >= 1500
    assert (differ, total) == (0, total) and total >= 7 * 1500


def test_greedy_commands_equal_the_pretrained_path_planning_folders_in_its_own_closed_loop():
    """The shipped PathPlanning folder: a mixture of 4 chunk heads, chunk ensembling, the mirror view, expected
    decoding (acting alone, without its collision shield). The pretrained policy drives; the Q-policy sees the
    same observations and must answer the same command at every step."""
    folder = REPO / "pretrained" / "path_planning"
    ref = TXLController(folder, overrides={"shield": False})
    ours = DQNController(*grow_from_txl(folder))
    differ, total = closed_loop_differ(ref, ours, folder, range(1_000_000, 1_000_010))
    assert total >= 7 * 500 and differ == 0, f"{differ} of {total} joint commands differ"


def test_an_untrained_tiny_policy_agrees_too(tiny_policy, grasp_dataset):
    """A network that has learnt little (near-ties everywhere) is the hard case for ties in the prior."""
    episodes = raw_episodes(grasp_dataset)[:10]
    differ, total = _compare(TXLController(tiny_policy), DQNController(*grow_from_txl(tiny_policy)), episodes)
    assert differ == 0 and total > 0


def test_the_prior_is_exact_while_the_q_values_differ_from_it():
    """Q at step 0 is not the prior itself: V and tau shift and scale it, and its greedy command is unchanged."""
    import torch

    policy, _, _ = grow_from_txl(REPO / "pretrained" / "grasp")
    state = torch.rand(1, policy.config.state_dim)
    x, prior, proposal = policy.features(state)
    q = policy.q(x, prior)
    assert not torch.allclose(q, prior)
    from policies.txl.heads import argmax_commands

    assert torch.equal(argmax_commands(q, policy.config.action_nvec), proposal)
    assert np.isfinite(q.detach().numpy()).all()
