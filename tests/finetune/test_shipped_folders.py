"""The fine-tuned folders shipped in `pretrained/finetuned/`: each is a Q-policy folder (type txl_dqn) grown from
its pretrained folder, and `armdata eval` reproduces the held-out outcomes its record (`eval/<name>.json`,
`armdata eval`'s own eval_info.json) holds, on some of that record's seeds, in a fresh clone."""

from __future__ import annotations

import json

import pytest
from finetune_helpers import REPO

from armdata.cli import main

FOLDERS = sorted(p.parent for p in (REPO / "pretrained" / "finetuned").glob("*/config.json"))
N_SEEDS = 4  # episodes per folder here (half of them recorded successes); the folder's figure itself comes from
# its record's 200


def test_the_fine_tuned_grasp_folder_is_shipped():
    assert (REPO / "pretrained" / "finetuned" / "grasp" / "config.json").is_file(), [str(f) for f in FOLDERS]


def replayed(per_episode: list[dict]) -> list[dict]:
    """The record's episodes to replay, in seed order: its first N_SEEDS / 2 successes and first N_SEEDS / 2
    failures (successes or failures again where it lacks the other), so that both outcomes are checked whatever the
    folder's success rate."""
    half = N_SEEDS // 2
    wins = [e for e in per_episode if e["success"]]
    losses = [e for e in per_episode if not e["success"]]
    picked = wins[:max(half, N_SEEDS - len(losses))] + losses[:max(half, N_SEEDS - len(wins))]
    return sorted(picked[:N_SEEDS], key=lambda e: e["seed"])


@pytest.mark.parametrize("folder", FOLDERS, ids=[f.name for f in FOLDERS])
def test_a_shipped_fine_tuned_folder_reproduces_its_record(folder, tmp_path):
    records = sorted((folder / "eval").glob("*.json"))
    assert records, f"{folder} has no eval/ record"
    rec = json.loads(records[0].read_text())
    assert rec["controller"]["trained"]["type"] == "txl_dqn" and rec["controller"]["trained"]["init"] == "pretrained"
    assert rec["success"]["episodes"] >= 200
    want = replayed(rec["per_episode"])
    assert sum(e["success"] for e in want) >= N_SEEDS // 2, "the record holds too few successes to replay"
    got = []
    for e in want:  # each seed alone: --seed starts the held-out seeds there, and a recorded seed is one
        out = tmp_path / f"eval_{e['seed']}"
        assert main(["eval", str(folder), "--task", rec["task"], "--episodes", "1", "--seed", str(e["seed"]),
                     "--workers", "1", "--output", str(out), *rec["env_overrides"]]) == 0
        got += json.loads((out / "eval_info.json").read_text())["per_episode"]
    assert [e["seed"] for e in got] == [e["seed"] for e in want]
    # the same seeds, weights and simulator: the same outcomes, but for a borderline scene on another CPU's floats
    assert sum(g["success"] != w["success"] for g, w in zip(got, want)) <= 1, (got, want)
    assert sum(g["success"] for g in got) >= 1  # a policy that works: random weights succeed on none


def test_the_replayed_episodes_hold_both_outcomes():
    rec = [{"seed": s, "success": s in (5, 9, 11)} for s in range(20)]
    assert [e["seed"] for e in replayed(rec)] == [0, 1, 5, 9]
    assert [e["seed"] for e in replayed([{"seed": s, "success": True} for s in range(6)])] == [0, 1, 2, 3]
    assert [e["seed"] for e in replayed([{"seed": s, "success": s == 3} for s in range(6)])] == [0, 1, 2, 3]
