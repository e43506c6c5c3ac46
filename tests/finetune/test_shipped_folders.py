"""The fine-tuned folders shipped in `pretrained/finetuned/`: each is a Q-policy folder (type txl_dqn) grown from
its pretrained folder, and `armdata eval` reproduces the held-out outcomes its record (`eval/<name>.json`,
`armdata eval`'s own eval_info.json) holds, on that record's first seeds, in a fresh clone."""

from __future__ import annotations

import json

import pytest
from finetune_helpers import REPO

from armdata.cli import main

FOLDERS = sorted(p.parent for p in (REPO / "pretrained" / "finetuned").glob("*/config.json"))
N_SEEDS = 4  # episodes per folder here; the folder's figure itself comes from its record's 200


def test_the_fine_tuned_grasp_folder_is_shipped():
    assert (REPO / "pretrained" / "finetuned" / "grasp" / "config.json").is_file(), [str(f) for f in FOLDERS]


@pytest.mark.parametrize("folder", FOLDERS, ids=[f.name for f in FOLDERS])
def test_a_shipped_fine_tuned_folder_reproduces_its_record(folder, tmp_path):
    records = sorted((folder / "eval").glob("*.json"))
    assert records, f"{folder} has no eval/ record"
    rec = json.loads(records[0].read_text())
    assert rec["controller"]["trained"]["type"] == "txl_dqn" and rec["controller"]["trained"]["init"] == "pretrained"
    assert rec["success"]["episodes"] >= 200
    out = tmp_path / "eval"
    assert main(["eval", str(folder), "--task", rec["task"], "--episodes", str(N_SEEDS), "--seed",
                 str(rec["seed_start"]), "--workers", "1", "--output", str(out), *rec["env_overrides"]]) == 0
    got = json.loads((out / "eval_info.json").read_text())["per_episode"]
    want = rec["per_episode"][:N_SEEDS]
    assert [e["seed"] for e in got] == [e["seed"] for e in want]
    # the same seeds, weights and simulator: the same outcomes, but for a borderline scene on another CPU's floats
    assert sum(g["success"] != w["success"] for g, w in zip(got, want)) <= 1, (got, want)
    assert sum(g["success"] for g in got) >= N_SEEDS // 2
