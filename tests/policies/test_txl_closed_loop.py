"""The closed-loop helper: a policy folder alone drives the simulator from raw sensor readings (the TXL
controllers of `policies.txl.controller` through `armdata.eval`'s loop), and drives DAgger builds."""

from __future__ import annotations

import json

import numpy as np
import pytest

from armdata.eval import held_out_seeds, policy_env_config, training_seeds
from policies.txl.closed_loop import evaluate_closed_loop


def test_policy_folder_drives_the_env_on_held_out_seeds(armdata_dataset, trained_policy):
    out = trained_policy  # trained on the real armdata dataset (the build recipe is shipped, or this skips)
    recorded = {e["seed"] for e in json.loads((armdata_dataset / "meta/armdata.json").read_text())["episodes"]}
    assert training_seeds(out) == recorded
    seeds = held_out_seeds(2, start=min(recorded), exclude=training_seeds(out))
    assert not set(seeds) & recorded
    env_cfg = policy_env_config(out, ["--task.max_seconds=1.5"])  # the dataset's env, shortened for the test
    assert env_cfg.task.name == "grasp" and env_cfg.sensors.noise_std > 0  # the recipe's sensors came along
    res = evaluate_closed_loop(out, env_cfg, seeds)
    assert [e.seed for e in res.episodes] == seeds
    assert all(1 <= e.steps <= 15 for e in res.episodes) and 0.0 <= res.success_rate <= 1.0
    assert np.isfinite(res.decision_ms) and res.decision_ms > 0
    assert "grasp: " in res.summary()


def test_a_folder_holds_out_its_training_seeds_without_its_datasets(armdata_dataset, trained_policy, tmp_path):
    """A folder moved away from its datasets (committed, shared) still knows which seeds it was trained on."""
    import shutil

    recorded = {e["seed"] for e in json.loads((armdata_dataset / "meta/armdata.json").read_text())["episodes"]}
    moved = tmp_path / "moved"
    shutil.copytree(trained_policy, moved, ignore=shutil.ignore_patterns("checkpoints"))
    meta_file = moved / "training" / "dataset_meta.json"
    meta = json.loads(meta_file.read_text())
    assert sorted(meta["seeds"]) == meta["seeds"] and set(meta["seeds"]) == recorded
    meta["datasets"] = [str(tmp_path / "gone")]
    meta["armdata"]["episodes"] = []
    meta_file.write_text(json.dumps(meta))
    assert training_seeds(moved) == recorded
    assert not set(held_out_seeds(3, start=min(recorded), exclude=training_seeds(moved))) & recorded


def test_expert_handover_and_on_policy_agreement(armdata_dataset, trained_policy):
    out = trained_policy
    env_cfg = policy_env_config(out, ["--task.max_seconds=1.5"])
    seeds = held_out_seeds(2, exclude=training_seeds(out))
    # the expert acting for every step: exactly the expert's own episodes, whatever the policy would have done
    from armdata.rollout import run_expert_episode

    driven = evaluate_closed_loop(out, env_cfg, seeds, agreement=True, expert_steps=10_000)
    for e, seed in zip(driven.episodes, seeds):
        ref = run_expert_episode(env_cfg, seed)
        assert (e.success, e.steps) == (ref.success, ref.length)
        assert len(e.agreement) == 6 and all(0.0 <= a <= 1.0 for a in e.agreement)
    assert len(driven.agreement) == 6 and "agreement with the expert" in driven.summary()
    plain = evaluate_closed_loop(out, env_cfg, seeds)
    assert plain.agreement is None and all(e.agreement is None for e in plain.episodes)
    with pytest.raises(ValueError, match="expert_steps=-1"):
        evaluate_closed_loop(out, env_cfg, seeds, expert_steps=-1)


def test_dagger_build_is_driven_by_the_policy_and_labelled_by_the_expert(trained_policy, tmp_path, capsys):
    from pathlib import Path

    import pyarrow.parquet as pq

    from armdata.cli import main as armdata_main
    from armdata.dataset.recipe import parse_recipe
    from armdata.rollout import run_expert_episode
    from policies.txl.controller import TXLController

    recipe, root = str(Path(__file__).resolve().parents[2] / "recipes/grasp.yaml"), tmp_path / "dagger"
    args = ["--episodes=2", "--workers=1", "--env.task.max_seconds=1.5", "--dagger.expert_prob=0.25"]
    assert armdata_main(["build", recipe, *args, f"--root={root}", f"--dagger.policy={trained_policy}"]) == 0
    meta = json.loads((root / "meta/armdata.json").read_text())
    assert meta["recipe"]["dagger"] == {"policy": str(trained_policy), "expert_prob": 0.25, "replan": True,
                                        "label": "expert", "acting": {}, "teacher": None, "teacher_acting": {}}
    assert [e["attempt"] for e in meta["episodes"]] == [0, 1]  # every attempt is kept, whatever its outcome
    assert "DAgger: policy" in (root / "README.md").read_text()
    table = pq.read_table(sorted((root / "data").glob("**/*.parquet")), columns=["episode_index", "command.bins"])
    env_cfg = parse_recipe(recipe, args).env
    for e in meta["episodes"]:
        ref = run_expert_episode(env_cfg, e["seed"], driver=TXLController(trained_policy), expert_prob=0.25)
        rows = np.array(table.column("episode_index").to_pylist()) == e["episode_index"]
        assert np.array_equal(np.array(table.column("command.bins").to_pylist())[rows], ref.action)
    capsys.readouterr()
    assert armdata_main(["build", recipe, *args, f"--root={tmp_path / 'x'}",
                         f"--dagger.policy={tmp_path / 'missing'}"]) != 0
    assert "dagger.policy=" in capsys.readouterr().err and not (tmp_path / "x").exists()


def test_self_imitation_build_keeps_the_shielded_policys_own_commands(path_planning_policy, tmp_path, capsys):
    """`--dagger.label=driver`: `action` is what the driver (acting with `dagger.acting`) executed, and only its
    successful episodes are kept."""
    from pathlib import Path

    import pyarrow.parquet as pq

    from armdata.cli import main as armdata_main
    from armdata.dataset.recipe import parse_recipe
    from armdata.rollout import run_expert_episode
    from policies.txl.controller import TXLController

    recipe = str(Path(__file__).resolve().parents[2] / "recipes/path_planning.yaml")
    args = ["--episodes=2", "--workers=1", "--env.task.max_seconds=1.5", "--dagger.expert_prob=0",
            f"--dagger.policy={path_planning_policy}", "--dagger.label=driver", "--dagger.acting={shield: true}"]
    root = tmp_path / "self"
    assert armdata_main(["build", recipe, *args, "--keep_failed=true", f"--root={root}"]) == 0
    meta = json.loads((root / "meta/armdata.json").read_text())
    assert meta["recipe"]["dagger"]["label"] == "driver" and meta["recipe"]["dagger"]["acting"] == {"shield": True}
    assert "self-imitation: policy" in (root / "README.md").read_text()
    table = pq.read_table(sorted((root / "data").glob("**/*.parquet")), columns=["episode_index", "command.bins"])
    env_cfg = parse_recipe(recipe, args).env
    for e in meta["episodes"]:
        shielded = TXLController(path_planning_policy, overrides={"shield": True})
        ref = run_expert_episode(env_cfg, e["seed"], driver=shielded, expert_prob=0.0, label="driver")
        expert_labelled = run_expert_episode(env_cfg, e["seed"], driver=shielded, expert_prob=0.0)
        rows = np.array(table.column("episode_index").to_pylist()) == e["episode_index"]
        assert np.array_equal(np.array(table.column("command.bins").to_pylist())[rows], ref.action)
        assert ref.qpos.tobytes() == expert_labelled.qpos.tobytes()  # the same drive, other labels
        assert not np.array_equal(ref.action, expert_labelled.action)
    # a tiny policy never reaches the goal in 1.5 s: without keep_failed nothing is kept, and the error says who failed
    capsys.readouterr()
    assert armdata_main(["build", recipe, *args, "--max_attempts=2", f"--root={tmp_path / 'x'}"]) != 0
    err = capsys.readouterr().err
    assert "the driver succeeded in 0 of 2 attempts" in err and not (tmp_path / "x").exists()
    assert armdata_main(["build", recipe, *args, "--dagger.acting={d_model: 8}", f"--root={tmp_path / 'y'}"]) != 0
    assert "dagger.acting={'d_model': 8} is invalid" in capsys.readouterr().err


def test_a_shielded_teacher_labels_the_states_its_unshielded_self_drives_into(path_planning_policy, tmp_path):
    from pathlib import Path

    import pyarrow.parquet as pq

    from armdata.cli import main as armdata_main
    from armdata.dataset.recipe import parse_recipe
    from armdata.rollout import run_expert_episode
    from policies.txl.controller import TXLController

    recipe = str(Path(__file__).resolve().parents[2] / "recipes/path_planning.yaml")
    # a 0.5 m margin: the shield searches on every step, so its labels differ from what the driver ran
    acting = {"shield": True, "shield_margin": 0.5}
    args = ["--episodes=2", "--workers=1", "--env.task.max_seconds=1.5", "--dagger.expert_prob=0",
            f"--dagger.policy={path_planning_policy}", "--dagger.label=teacher",
            "--dagger.teacher_acting={shield: true, shield_margin: 0.5}"]
    root = tmp_path / "taught"
    assert armdata_main(["build", recipe, *args, f"--root={root}"]) == 0  # failed attempts are kept
    meta = json.loads((root / "meta/armdata.json").read_text())
    assert [e["attempt"] for e in meta["episodes"]] == [0, 1]
    assert "DAgger with a policy teacher" in (root / "README.md").read_text()
    table = pq.read_table(sorted((root / "data").glob("**/*.parquet")), columns=["episode_index", "command.bins"])
    env_cfg = parse_recipe(recipe, args).env
    for e in meta["episodes"]:
        ref = run_expert_episode(env_cfg, e["seed"], driver=TXLController(path_planning_policy), expert_prob=0.0,
                                 label="teacher", teacher=TXLController(path_planning_policy, overrides=acting))
        own = run_expert_episode(env_cfg, e["seed"], driver=TXLController(path_planning_policy), expert_prob=0.0,
                                 label="driver")
        rows = np.array(table.column("episode_index").to_pylist()) == e["episode_index"]
        assert np.array_equal(np.array(table.column("command.bins").to_pylist())[rows], ref.action)
        assert ref.qpos.tobytes() == own.qpos.tobytes() and not np.array_equal(ref.action, own.action)


def test_by_plan_names_how_the_expert_planned_each_scene_and_changes_nothing_else(path_planning_policy):
    from armdata.envs import make_env
    from armdata.experts import make_expert

    out = path_planning_policy
    env_cfg = policy_env_config(out, ["--task.max_seconds=1.5"])
    seeds = held_out_seeds(3, exclude=training_seeds(out))
    res = evaluate_closed_loop(out, env_cfg, seeds, by_plan=True)
    env = make_env(env_cfg)
    expert = make_expert(env)
    for e, seed in zip(res.episodes, seeds):
        env.reset(seed=seed)
        expert.reset()
        assert e.plan == expert.method and e.plan in ("cartesian", "direct", "detour", "rrt", "field", "none")
    plain = evaluate_closed_loop(out, env_cfg, seeds)
    assert [(e.success, e.steps, e.reason) for e in plain.episodes] == [
        (e.success, e.steps, e.reason) for e in res.episodes]  # planning beside the policy never touches the env
    assert all(e.plan == "" for e in plain.episodes) and "by the expert's plan" not in plain.summary()
    assert "success by the expert's plan: " in res.summary()
