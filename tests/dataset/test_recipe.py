"""Recipes: shipped files parse, overrides work, and bad input is rejected before anything is simulated or written."""

import json
from pathlib import Path

import pytest

from armdata.constants import TASKS
from armdata.dataset import build as build_mod
from armdata.dataset.build import main
from armdata.dataset.recipe import load_build_plan, parse_recipe, recipe_hash, recipe_to_dict
from armdata.errors import ConfigError

RECIPES = Path(__file__).resolve().parents[2] / "recipes"


@pytest.mark.parametrize("task", TASKS)
def test_each_task_has_a_recipe_with_defaults_under_datasets(task):
    (r,) = load_build_plan(RECIPES / f"{task}.yaml")
    assert r.task == task and r.name == task
    assert r.root_path == Path("datasets") / task and r.dataset_repo_id == f"local/{task}"


def test_paper_suite_builds_all_four_tasks_and_delayed_reach_at_30_60_90_s():
    recipes = load_build_plan(RECIPES / "paper.yaml")
    assert sorted({r.task for r in recipes}) == sorted(TASKS)
    delays = sorted(r.env.task.delay_s for r in recipes if r.task == "delayed_reach")
    assert delays == [30, 60, 90]
    for r in recipes:
        assert r.root_path == Path("datasets/paper") / r.name
        if r.task == "delayed_reach":  # derived from the member's delay, not the base recipe's
            assert r.env.task.max_seconds == r.env.task.delay_s + 9
    small = load_build_plan(RECIPES / "paper.yaml", ["--episodes=3", "--root=out/p"])
    assert {r.episodes for r in small} == {3} and all(str(r.root_path).startswith("out/p/") for r in small)


def test_command_line_overrides_any_field():
    r = parse_recipe(RECIPES / "delayed_reach.yaml", ["--episodes=4", "--root=out/x", "--env.task.delay_s=60",
                                                      "--env.sensors.noise_std=0.02", "--cleaning.outliers=drop",
                                                      "--camera.enabled=true"])
    assert (r.episodes, r.root, r.env.task.delay_s, r.env.sensors.noise_std) == (4, "out/x", 60, 0.02)
    assert r.cleaning.outliers == "drop" and r.camera.active == ("front",)


def test_the_hash_ignores_where_and_how_fast_but_not_what():
    a = parse_recipe(RECIPES / "grasp.yaml")
    assert recipe_hash(a) == recipe_hash(parse_recipe(RECIPES / "grasp.yaml", ["--workers=1", "--root=elsewhere"]))
    assert recipe_hash(a) != recipe_hash(parse_recipe(RECIPES / "grasp.yaml", ["--seed=1"]))
    # without a DAgger policy the dagger block is left out: hashes of datasets built before it existed hold
    d = recipe_to_dict(a)
    assert "dagger" in d and recipe_hash({k: v for k, v in d.items() if k != "dagger"}) == recipe_hash(a)
    # replan's default leaves DAgger hashes as they were; turning it off makes another dataset
    p = parse_recipe(RECIPES / "grasp.yaml", ["--dagger.policy=out/p"])
    old = recipe_to_dict(p)
    for key in ("replan", "label", "acting", "teacher", "teacher_acting"):  # the options added since
        old["dagger"].pop(key)
    assert recipe_hash(old) == recipe_hash(p)
    for other in (["--dagger.replan=false"], ["--dagger.label=driver"], ["--dagger.acting={shield: true}"],
                  ["--dagger.label=teacher"], ["--dagger.label=teacher", "--dagger.teacher_acting={shield: true}"]):
        assert recipe_hash(parse_recipe(RECIPES / "grasp.yaml", ["--dagger.policy=out/p", *other])) != \
            recipe_hash(p), other


def test_a_dagger_policy_counts_by_its_weights_not_its_path(tmp_path):
    for name in ("p", "q"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.json").write_text("{}")
        (tmp_path / name / "model.safetensors").write_bytes(b"weights")
    h = {n: recipe_hash(parse_recipe(RECIPES / "grasp.yaml", [f"--dagger.policy={tmp_path / n}"])) for n in "pq"}
    assert h["p"] == h["q"] != recipe_hash(parse_recipe(RECIPES / "grasp.yaml"))
    (tmp_path / "q" / "model.safetensors").write_bytes(b"other weights")
    assert recipe_hash(parse_recipe(RECIPES / "grasp.yaml", [f"--dagger.policy={tmp_path / 'q'}"])) != h["p"]


def _error(capsys, argv) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("armdata build: error:") and "\n" not in err.split("error:", 1)[1].strip()[:1]
    return err


@pytest.fixture
def no_simulation(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("simulation started on bad input")

    monkeypatch.setattr(build_mod, "simulate", boom)


def test_unknown_keys_are_all_named_with_the_valid_ones(tmp_path, capsys, no_simulation):
    f = tmp_path / "r.yaml"
    f.write_text("name: r\nepisodes: 2\nbogus: 1\ncleaning: {outlier: keep}\n")
    err = _error(capsys, [str(f)])
    assert "'bogus'" in err and "'cleaning.outlier'" in err and "did you mean 'outliers'" in err
    assert "camera, cleaning, dagger, env, episodes" in err and "iqr_k" in err


def test_unknown_task_keys_list_the_tasks_fields(tmp_path, capsys, no_simulation):
    err = _error(capsys, [str(RECIPES / "grasp.yaml"), "--env.task.delay_s=60"])
    assert "env.task.delay_s" in err and "lift_height" in err


def test_unknown_command_line_options_suggest_the_closest(capsys, no_simulation):
    err = _error(capsys, [str(RECIPES / "grasp.yaml"), "--episode=3"])
    assert "--episode" in err and "did you mean --episodes" in err


@pytest.mark.parametrize("arg,words", [
    ("--episodes=abc", ["episodes='abc'", "an integer"]),
    ("--episodes=0", ["episodes=0", ">= 1"]),
    ("--keep_failed=maybe", ["keep_failed", "true or false"]),
    ("--env.task.lift_height=0.5", ["env.task.lift_height=0.5", "0.01 <= lift_height <= 0.3"]),
    ("--env.sensors.noise_std=2", ["env.sensors.noise_std=2.0", "0 <= noise_std <= 1"]),
    ("--cleaning.outliers=remove", ["cleaning.outliers='remove'", "'keep', 'clip', 'drop'"]),
    ("--camera.names=[top]", ["camera.names", "front", "wrist"]),
    ("--camera.width=95", ["camera.width=95", "even integer"]),
    ("--expert_noise=0.7", ["expert_noise=0.7", "0..0.5"]),
    ("--dagger.expert_prob=1.5", ["dagger.expert_prob=1.5", "0..1"]),
    ("--env.task.type=walk", ["walk", "grasp", "delayed_reach"]),
    ("--plans=[detour]", ["plans=['detour']", "[] for the grasp task"]),
])
def test_wrong_types_and_out_of_range_values_name_field_value_and_allowed(arg, words, capsys, no_simulation):
    err = _error(capsys, [str(RECIPES / "grasp.yaml"), arg])
    for w in words:
        assert w in err, err


def test_plans_name_the_experts_kinds_and_leave_older_hashes_as_they_were(capsys, no_simulation):
    pp = RECIPES / "path_planning.yaml"
    err = _error(capsys, [str(pp), "--plans=[detour,sideways]"])
    assert "plans=['detour', 'sideways']" in err and "cartesian, direct, detour, rrt" in err and "'sideways'" in err
    err = _error(capsys, [str(pp), "--plans=[detour]", "--dagger.policy=out/p"])
    assert "plans=['detour']" in err and "dagger.policy" in err
    a, b = parse_recipe(pp), parse_recipe(pp, ["--plans=[detour,rrt]"])
    assert b.plans == ["detour", "rrt"] and recipe_hash(a) != recipe_hash(b)
    d = recipe_to_dict(a)  # every scene: hashes of datasets built before `plans` existed hold
    assert d["plans"] == [] and recipe_hash({k: v for k, v in d.items() if k != "plans"}) == recipe_hash(a)


def test_a_missing_recipe_file_is_named(tmp_path, capsys, no_simulation):
    err = _error(capsys, [str(tmp_path / "nope.yaml")])
    assert "nope.yaml" in err and "does not exist" in err


def test_an_output_path_holding_a_different_dataset_is_refused_and_left_untouched(tmp_path, capsys,
                                                                                  no_simulation):
    root = tmp_path / "out"
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text("{}")
    (root / "meta" / "armdata.json").write_text(json.dumps({"recipe_hash": "0123456789abcdef"}))
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    err = _error(capsys, [str(RECIPES / "grasp.yaml"), f"--root={root}"])
    assert "different dataset" in err and "--overwrite=true" in err
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "notes.txt").write_text("mine")
    err = _error(capsys, [str(RECIPES / "grasp.yaml"), f"--root={tmp_path / 'junk'}", "--overwrite=true"])
    assert "not a dataset" in err
    after = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    assert after == sorted([*before, Path("junk"), Path("junk/notes.txt")])  # nothing written, not even staging


def test_every_suite_member_is_checked_before_the_first_simulation(tmp_path, capsys, no_simulation):
    bad = tmp_path / "paper" / "delayed_reach_90"
    bad.mkdir(parents=True)
    (bad / "x").write_text("")
    err = _error(capsys, [str(RECIPES / "paper.yaml"), f"--root={tmp_path / 'paper'}"])
    assert "delayed_reach_90" in err and "not a dataset" in err
    assert not (tmp_path / "paper" / "grasp").exists()


def test_config_errors_carry_the_field_prefix_of_the_recipe():
    with pytest.raises(ConfigError, match=r"^env\.task\.delay_s=-5"):
        parse_recipe(RECIPES / "delayed_reach.yaml", ["--env.task.delay_s=-5"])
