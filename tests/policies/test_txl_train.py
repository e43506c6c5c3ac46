"""Pretraining: segment batches, split, schedule, the `armdata pretrain` command, resume, divergence, datasets."""

from __future__ import annotations

import json
import math
from pathlib import Path

import draccus
import numpy as np
import pytest
import torch
from policy_helpers import tiny_policy_config

from armdata.cli import main as armdata_main
from armdata.constants import TASKS
from policies.txl.data import Episode, iterate_segments, load_datasets, split_episodes
from policies.txl.train import LRSchedule, PretrainConfig, TrainingDivergedError, epoch_order, run_epoch

ROOT = Path(__file__).resolve().parents[2]
TINY = ["--policy.d_model=32", "--policy.n_layers=2", "--policy.n_heads=2", "--policy.d_head=8",
        "--policy.d_inner=64", "--policy.mem_len=16", "--lanes=3", "--segment_len=8", "--progress=false",
        "--threads=1"]


def _episodes(lengths):
    """Episode i: state column 0 is i, column 1 the step index."""
    return [Episode(np.stack([np.full(n, i), np.arange(n)], 1).astype(np.float32), np.zeros((n, 7), np.int64), 0, i)
            for i, n in enumerate(lengths)]


def test_segments_play_each_episode_in_order_in_one_lane_with_a_reset_at_its_start():
    eps = _episodes([13, 5, 20, 8, 9])
    seen = {i: [] for i in range(len(eps))}
    for batch in iterate_segments(eps, n_lanes=2, seg_len=4, order=np.array([4, 2, 0, 1, 3])):
        for b in range(batch.states.shape[0]):
            v = batch.valid[b]
            assert not v[np.argmax(~v):].any() if not v.all() else True  # padding only at the tail
            if v.any():
                ep = int(batch.states[b, 0, 0])
                assert (batch.states[b, v, 0] == ep).all()  # one episode per lane and segment
                steps = batch.states[b, v, 1].astype(int)
                assert batch.reset[b] == (steps[0] == 0)  # memory reset exactly at an episode's start
                seen[ep] += steps.tolist()
    assert all(seen[i] == list(range(len(e))) for i, e in enumerate(eps))  # every step once, in time order


def test_split_is_by_episode_seeded_and_disjoint(synthetic_dataset):
    _, per = load_datasets([synthetic_dataset])
    tr, va = split_episodes(per, 0.34, seed=3)
    tr2, va2 = split_episodes(per, 0.34, seed=3)
    assert [e.index for e in va] == [e.index for e in va2] and len(va) == 2
    assert not {e.index for e in tr} & {e.index for e in va}
    assert len(tr) + len(va) == 6


def test_table_1_schedules():
    step = LRSchedule("step", 1e-3, 0.5, 5)
    lrs = [step.lr] + [step.step(1.0 - 0.01 * i) for i in range(14)]
    assert lrs == [1e-3] * 5 + [5e-4] * 5 + [2.5e-4] * 5  # Table 1's learning rates, epochs 1..15
    plateau = LRSchedule("plateau", 1e-3, 0.5, 5)
    vals = [1.0, 0.9, 0.95, 0.95, 0.95, 0.95, 0.95, 0.94, 0.96]
    lrs = [plateau.step(v) for v in vals]
    assert lrs == [1e-3] * 6 + [5e-4] * 3  # halved after 5 epochs without improvement on 0.9
    again = LRSchedule.from_state_dict(json.loads(json.dumps(plateau.state_dict())))
    assert again == plateau


def test_shipped_recipes_parse_and_span_delayed_reach():
    for task in TASKS:
        cfg = draccus.parse(PretrainConfig, config_path=str(ROOT / "recipes" / f"pretrain_{task}.yaml"), args=[])
        if task != "delayed_reach":
            assert cfg.dataset == [f"datasets/{task}"] and cfg.lr == 1e-3
            continue
        # one policy for every delay: each of the paper's (recipes/paper.yaml; a delay missing from the data is
        # chosen wrongly, docs/experiments/memory.md), and no delay
        assert cfg.dataset == ["datasets/delayed_reach_0", "datasets/paper/delayed_reach_30",
                               "datasets/paper/delayed_reach_60", "datasets/paper/delayed_reach_90"]
        # one memory hop spans the longest episode (1 s cue + 90 s delay + 8 s reach at 10 Hz), not a relay
        assert cfg.policy.mem_len >= 990 and cfg.policy.gating == "gru" and cfg.lr_warmup > 0


def test_pretrain_command_writes_policy_folder_figure_and_table(trained_policy, capsys):
    out = trained_policy  # armdata pretrain recipes/pretrain_grasp.yaml --dataset=... --epochs=2 --output=...
    hist = json.loads((out / "training/history.json").read_text())
    assert [h["epoch"] for h in hist] == [1, 2] and all(math.isfinite(h["train_loss"]) for h in hist)
    table = (out / "training/lr_table.md").read_text()
    assert table.startswith("| Epoch | Learning Rate | Training Loss | Validation Loss |") and table.count("\n") == 4
    assert (out / "training/loss_curve.png").stat().st_size > 10_000
    from policies.txl.folder import load_policy_folder

    policy, pre, post = load_policy_folder(out)
    assert policy.config.d_model == 32
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["epoch_001", "epoch_002"]
    assert (out / "checkpoints/epoch_002/training_state/optimizer_state.safetensors").is_file()
    # a checkpoint's policy folder carries the run's dataset record, so the closed loop finds its env and seeds
    from policies.txl.closed_loop import policy_env_config, training_seeds

    ckpt = out / "checkpoints/epoch_001/pretrained_model"
    assert (ckpt / "training/dataset_meta.json").read_text() == (out / "training/dataset_meta.json").read_text()
    assert policy_env_config(ckpt) == policy_env_config(out) and training_seeds(ckpt) == training_seeds(out)


def test_pretrain_prints_table_1(synthetic_dataset, tmp_path, capsys):
    rc = armdata_main(["pretrain", str(ROOT / "recipes/pretrain_grasp.yaml"), f"--dataset={synthetic_dataset}",
                       "--epochs=1", f"--output={tmp_path / 'p'}", *TINY])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "| Epoch | Learning Rate | Training Loss | Validation Loss |" in printed
    assert f"policy folder: {tmp_path / 'p'}" in printed


def _uninterrupted_and_resumed(recipe: str, args: list[str], tmp_path: Path) -> tuple[list[dict], list[dict]]:
    """3 epochs into tmp_path/a; 2 into tmp_path/b, then resumed there to 3: both histories."""
    assert armdata_main(["pretrain", recipe, *args, "--epochs=3", f"--output={tmp_path / 'a'}"]) == 0
    assert armdata_main(["pretrain", recipe, *args, "--epochs=2", f"--output={tmp_path / 'b'}"]) == 0
    assert armdata_main(["pretrain", recipe, *args, "--epochs=3", f"--output={tmp_path / 'b'}",
                         "--resume=true"]) == 0
    return tuple(json.loads((tmp_path / f"{n}/training/history.json").read_text()) for n in "ab")


def test_resume_gives_the_same_curve_as_an_uninterrupted_run(synthetic_dataset, tmp_path):
    recipe = str(ROOT / "recipes/pretrain_grasp.yaml")
    args = [f"--dataset={synthetic_dataset}", *TINY, "--lr_schedule=step", "--lr_patience=2", "--val_fraction=0.2"]
    a, b = _uninterrupted_and_resumed(recipe, args, tmp_path)
    keys = ("epoch", "lr", "train_loss", "val_loss")
    assert [[h[k] for k in keys] for h in a] == [[h[k] for k in keys] for h in b]
    assert len({h["lr"] for h in a}) > 1  # the schedule state was resumed too
    from safetensors.torch import load_file

    wa, wb = load_file(tmp_path / "a/model.safetensors"), load_file(tmp_path / "b/model.safetensors")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    # a changed recipe cannot resume
    assert armdata_main(["pretrain", recipe, *args, "--epochs=4", f"--output={tmp_path / 'b'}", "--resume=true",
                         "--lr=0.01"]) == 1
    # a fresh run in the same folder starts afresh: no checkpoint of the earlier run is left to resume from
    assert armdata_main(["pretrain", recipe, *args, "--epochs=1", f"--output={tmp_path / 'b'}"]) == 0
    assert sorted(p.name for p in (tmp_path / "b/checkpoints").iterdir()) == ["epoch_001"]


def test_nan_loss_stops_training_with_a_clear_message(synthetic_dataset, tmp_path, monkeypatch, capsys):
    from policies.txl import TXLPolicy

    real = TXLPolicy.forward_segment

    def poisoned(self, *a, **kw):
        loss, per_head, mem = real(self, *a, **kw)
        return loss * float("nan"), per_head, mem

    monkeypatch.setattr(TXLPolicy, "forward_segment", poisoned)
    rc = armdata_main(["pretrain", str(ROOT / "recipes/pretrain_grasp.yaml"), f"--dataset={synthetic_dataset}",
                       "--epochs=1", f"--output={tmp_path / 'p'}", *TINY])
    assert rc == 1
    assert "training loss is nan at epoch 1, segment 1" in capsys.readouterr().err


def test_run_epoch_raises_on_infinite_weights(synthetic_dataset):
    from policies.txl import TXLPolicy

    _, per = load_datasets([synthetic_dataset])
    p = TXLPolicy(tiny_policy_config(state_dim=7))
    with torch.no_grad():
        p.model.head.bias.fill_(float("inf"))
    with pytest.raises(TrainingDivergedError, match="validation loss is nan"):
        run_epoch(p, per[0], lanes=2, seg_len=8)


def test_training_lowers_the_loss(synthetic_dataset, tmp_path):
    from policies.txl.train import pretrain

    cfg = draccus.parse(PretrainConfig, config_path=str(ROOT / "recipes/pretrain_grasp.yaml"),
                        args=[f"--dataset=[{synthetic_dataset}]", "--epochs=6", f"--output={tmp_path / 'p'}",
                              "--lr=0.003", *TINY])
    hist = pretrain(cfg)
    assert hist[-1]["train_loss"] < 0.8 * hist[0]["train_loss"]


def test_several_datasets_share_the_reference_cleaning(synthetic_dataset, synthetic_dataset_b, tmp_path):
    """The second dataset was cleaned with other statistics: its states are recomputed from its raw sensors with the
    first dataset's transform, the one the policy folder applies live."""
    import pyarrow.parquet as pq

    from armdata.constants import RAW_SENSORS

    ref, per = load_datasets([synthetic_dataset, synthetic_dataset_b])
    assert [len(p) for p in per] == [6, 4]
    table = pq.read_table(sorted((synthetic_dataset_b / "data").glob("**/*.parquet")))
    raw = np.asarray(table.column(RAW_SENSORS).to_pylist(), dtype=np.float64)
    ep = table.column("episode_index").to_numpy()
    np.testing.assert_allclose(per[1][0].states, ref.cleaning.transform(raw[ep == 0]), atol=1e-6)
    out = tmp_path / "p"
    rc = armdata_main(["pretrain", str(ROOT / "recipes/pretrain_grasp.yaml"), f"--dataset={synthetic_dataset}",
                       f"--dataset={synthetic_dataset_b}", "--epochs=1", f"--output={out}", *TINY])
    assert rc == 0
    meta = json.loads((out / "training/dataset_meta.json").read_text())
    assert meta["datasets"] == [str(synthetic_dataset), str(synthetic_dataset_b)]


def test_dataset_repeat_plays_a_datasets_training_episodes_more_and_validates_them_once(
        synthetic_dataset, synthetic_dataset_b, tmp_path, capsys):
    eps = [Episode(np.zeros((n, 2), np.float32), np.zeros((n, 7), np.int64), d, i)
           for i, (n, d) in enumerate([(5, 0), (6, 1), (7, 0), (8, 1), (9, 2)])]  # dataset 2: a third one
    old = np.random.default_rng(np.random.SeedSequence(4, spawn_key=(2, 3))).permutation(len(eps))
    np.testing.assert_array_equal(epoch_order(eps, [], 4, 3), old)  # runs before the field keep their order
    np.testing.assert_array_equal(epoch_order(eps, [1, 1], 4, 3), old)
    order = epoch_order(eps, [1, 3], 4, 3)
    assert sorted(order.tolist()) == [0, 1, 1, 1, 2, 3, 3, 3, 4]
    assert order.tolist() != epoch_order(eps, [1, 3], 4, 4).tolist()  # reshuffled every epoch
    # end to end: the second dataset's training steps count twice per epoch, the validation split is unchanged
    recipe, data = str(ROOT / "recipes/pretrain_grasp.yaml"), [f"--dataset={synthetic_dataset}",
                                                               f"--dataset={synthetic_dataset_b}"]
    runs = {}
    for rep in ("[]", "[1,2]"):
        out = tmp_path / f"run{len(runs)}"
        assert armdata_main(["pretrain", recipe, *data, f"--dataset_repeat={rep}", "--epochs=1", f"--output={out}",
                             *TINY]) == 0
        runs[rep] = (json.loads((out / "training/history.json").read_text())[0],
                     json.loads((out / "training/pretrain_config.json").read_text()))
    _, per = load_datasets([synthetic_dataset, synthetic_dataset_b])
    train, _ = split_episodes(per, runs["[]"][1]["val_fraction"], seed=runs["[]"][1]["seed"])
    steps = [sum(len(e) for e in train if e.dataset == d) for d in (0, 1)]
    assert runs["[]"][0]["train_samples"] == steps[0] + steps[1]
    assert runs["[1,2]"][0]["train_samples"] == steps[0] + 2 * steps[1]
    assert runs["[1,2]"][1]["dataset_repeat"] == [1, 2]  # recorded with the run
    assert "played [1, 2] times per epoch" in capsys.readouterr().err
    for bad in ("[2]", "[1,0]", "[1,2,1]"):
        assert armdata_main(["pretrain", recipe, *data, f"--dataset_repeat={bad}", "--epochs=1", *TINY,
                             f"--output={tmp_path / 'x'}"]) == 2
        assert "dataset_repeat=" in capsys.readouterr().err


def test_bad_recipe_input_is_rejected_with_the_field_named(synthetic_dataset, tmp_path, capsys):
    recipe = tmp_path / "r.yaml"
    recipe.write_text("dataset: [x]\nepochz: 3\n")
    assert armdata_main(["pretrain", str(recipe)]) == 2
    assert "epochz" in capsys.readouterr().err
    good = str(ROOT / "recipes/pretrain_grasp.yaml")
    assert armdata_main(["pretrain", good, f"--dataset={tmp_path / 'nothing'}", f"--output={tmp_path}/o"]) == 1
    assert "is not an armdata dataset" in capsys.readouterr().err
    assert armdata_main(["pretrain", good, "--lr_schedule=cosine"]) == 2
    assert "lr_schedule='cosine'" in capsys.readouterr().err
    assert armdata_main(["pretrain", str(tmp_path / "missing.yaml")]) == 2


def test_init_policy_starts_from_a_folders_weights_and_rejects_another_model(synthetic_dataset, tmp_path, capsys):
    from safetensors.torch import load_file

    recipe = str(ROOT / "recipes/pretrain_grasp.yaml")
    args = [f"--dataset={synthetic_dataset}", *TINY, "--epochs=1"]
    assert armdata_main(["pretrain", recipe, *args, f"--output={tmp_path / 'a'}"]) == 0
    # a vanishing learning rate: the fine-tuned folder holds the initial weights, not a fresh initialisation
    assert armdata_main(["pretrain", recipe, *args, "--lr=1e-12", "--seed=5", f"--init_policy={tmp_path / 'a'}",
                         f"--output={tmp_path / 'b'}"]) == 0
    assert armdata_main(["pretrain", recipe, *args, "--lr=1e-12", "--seed=5", f"--output={tmp_path / 'c'}"]) == 0
    wa, wb, wc = (load_file(tmp_path / n / "model.safetensors") for n in "abc")
    assert all(torch.allclose(wa[k], wb[k], atol=1e-6) for k in wa)
    assert not all(torch.allclose(wa[k], wc[k], atol=1e-6) for k in wa)
    capsys.readouterr()
    bigger = [a for a in args if not a.startswith("--policy.d_model")] + ["--policy.d_model=48"]
    assert armdata_main(["pretrain", recipe, *bigger, f"--init_policy={tmp_path / 'a'}",
                         f"--output={tmp_path / 'd'}"]) == 1
    err = capsys.readouterr().err
    assert "init_policy=" in err and "d_model: folder 32, recipe 48" in err
    assert armdata_main(["pretrain", recipe, *args, f"--init_policy={tmp_path / 'none'}",
                         f"--output={tmp_path / 'e'}"]) == 1
    assert "init_policy=" in capsys.readouterr().err
