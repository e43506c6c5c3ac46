"""`armdata eval POLICY_OR_BASELINE --task TASK`: one loop for a baseline and a policy folder, on held-out seeds,
written as lerobot-eval's eval_info.json plus our fields; the same episodes whatever the worker count; every bad
input refused before any episode, naming the value and the valid choices, with nothing written."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from armdata.cli import load_txl_controller, main
from armdata.config import EnvConfig, task_config
from armdata.errors import ConfigError
from armdata.eval import (
    BASELINES,
    HELD_OUT_SEED,
    FolderController,
    evaluate,
    get_baseline,
    held_out_seeds,
    known_training_seeds,
    training_seeds,
    wilson_interval,
)

REPO = Path(__file__).resolve().parents[2]
GRASP = REPO / "pretrained" / "grasp"
# lerobot 0.6.1's eval_policy (lerobot/scripts/lerobot_eval.py): the keys of its per-task eval_info
LEROBOT_EPISODE = ("episode_ix", "sum_reward", "max_reward", "success", "seed")
LEROBOT_AGGREGATED = ("avg_sum_reward", "avg_max_reward", "pc_success", "eval_s", "eval_ep_s")


def _eval(*args: str) -> int:
    return main(["eval", *map(str, args)])


def _info(out: Path) -> dict:
    return json.loads((out / "eval_info.json").read_text())


def _entities(rrd: Path) -> set[str]:
    import rerun.chunk as ch

    reader = ch.RrdReader(rrd)
    (store,) = reader.recordings()
    return {c.entity_path for c in reader.stream(store=store).to_chunks()}


def test_the_layout_keys_are_the_ones_lerobot_eval_writes():
    src = Path(importlib.util.find_spec("lerobot.scripts.lerobot_eval").origin).read_text()
    for key in (*LEROBOT_EPISODE, *LEROBOT_AGGREGATED, "per_episode", "aggregated"):
        assert f'"{key}"' in src, key


def test_the_expert_baseline_writes_a_valid_eval_info(tmp_path, capsys):
    out = tmp_path / "expert_grasp"
    assert _eval("expert", "--task", "grasp", "--episodes", 3, "--workers", 1, "--output", out) == 0
    info = _info(out)
    assert [list(e)[:5] for e in info["per_episode"]] == [list(LEROBOT_EPISODE)] * 3
    assert list(info["aggregated"]) == list(LEROBOT_AGGREGATED)
    eps = info["per_episode"]
    assert [e["episode_ix"] for e in eps] == [0, 1, 2] and info["seeds"] == [e["seed"] for e in eps]
    assert all(s >= HELD_OUT_SEED for s in info["seeds"]) and not set(info["seeds"]) & known_training_seeds()
    k = sum(e["success"] for e in eps)
    assert info["aggregated"]["pc_success"] == pytest.approx(100 * k / 3)
    assert info["aggregated"]["avg_sum_reward"] == pytest.approx(np.mean([e["sum_reward"] for e in eps]))
    assert all(e["max_reward"] <= e["sum_reward"] or e["sum_reward"] < 0 for e in eps)
    assert info["aggregated"]["eval_s"] > 0 and info["aggregated"]["eval_ep_s"] > 0
    lo, hi = info["success"]["ci95"]
    assert lo <= info["success"]["rate"] <= hi and (info["success"]["successes"], info["success"]["episodes"]) == (k, 3)
    assert sum(info["failures"].values()) == 3 - k
    assert info["episode_length"]["mean"] == pytest.approx(np.mean([e["steps"] for e in eps]))
    dt = info["decision_time"]
    assert all(dt[f] > 0 for f in ("mean", "p50", "p99")) and dt["std"] >= 0 and dt["steps"] == sum(
        e["steps"] for e in eps)
    assert dt["p50"] <= dt["p99"] and "raw observation" in dt["definition"] and "torch_threads" in dt
    assert info["task"] == "grasp" and info["controller"]["name"] == "expert" and "privileged" in \
        info["controller"]["sees"]
    assert info["env"]["task"]["type"] == "grasp" and info["env_overrides"] == []
    assert "grasp: " in capsys.readouterr().out
    assert not list(out.glob(".*.tmp"))  # written under a temporary name, then renamed


def test_one_worker_and_two_give_the_same_episodes_and_a_rerun_recording(tmp_path):
    out = tmp_path / "out"
    args = ("expert", "--task", "grasp", "--episodes", 3, "--env.task.max_seconds=4", "--output", out)
    assert _eval(*args, "--workers", 1) == 0
    one = _info(out)
    rrd = tmp_path / "expert.rrd"
    assert _eval(*args, "--workers", 2, "--rerun", rrd) == 0  # (into a previous eval output: replaced)
    two = _info(out)
    assert two["per_episode"] == one["per_episode"] and two["failures"] == one["failures"]
    assert (one["decision_time"]["workers"], two["decision_time"]["workers"]) == (1, 2)
    assert two["env"]["task"]["max_seconds"] == 4 and two["env_overrides"] == ["--env.task.max_seconds=4"]
    entities = _entities(rrd)
    assert {f"/episode_{i}/world/tcp" for i in range(3)} <= entities


def test_the_shipped_grasp_policy_succeeds_where_its_closed_loop_record_says(tmp_path):
    out, rrd = tmp_path / "grasp", tmp_path / "grasp.rrd"
    assert _eval(GRASP, "--task", "grasp", "--episodes", 2, "--workers", 1, "--output", out, "--rerun", rrd) == 0
    info = _info(out)
    recorded = {e["seed"]: e["success"] for e in json.loads((GRASP / "closed_loop.json").read_text())["episodes"]}
    assert info["seeds"] == held_out_seeds(2, exclude=training_seeds(GRASP))
    assert [e["success"] for e in info["per_episode"]] == [recorded[s] for s in info["seeds"]]
    assert info["controller"]["kind"] == "policy" and info["decision_time"]["torch_threads"] == 1
    assert info["decision_time"]["p50"] > 0
    assert {"/episode_1/policy/probs/j1", "/episode_1/policy/probs/gripper"} <= _entities(rrd)


def test_a_recorded_policy_episode_keeps_its_per_joint_command_probabilities():
    from armdata.eval import policy_env_config

    # argmax decoding (the folder decodes the expected command): each command is its heads' likeliest bin
    res = evaluate(FolderController(load_txl_controller, str(GRASP), {"decode": "argmax"}),
                   policy_env_config(GRASP), held_out_seeds(1, exclude=training_seeds(GRASP)), record=True)
    (ep,) = res.episodes
    kind, probs = ep.output
    assert kind == "command_probs" and [p.shape for p in probs] == [(ep.steps, 11)] * 6 + [(ep.steps, 2)]
    for d, p in enumerate(probs):
        np.testing.assert_allclose(p.sum(1), 1.0, atol=1e-4)
        np.testing.assert_array_equal(p.argmax(1), ep.rollout.action[:, d])
    assert ep.rollout.length == ep.steps and ep.rollout.success == ep.success


def _not_a_policy(tmp_path: Path) -> list[str]:
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "config.json").write_text("{}")
    return [str(tmp_path / "notes"), "--task", "grasp"]


def _full_output(tmp_path: Path) -> list[str]:
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "notes.txt").write_text("mine")
    return ["expert", "--task", "grasp", "--output", str(tmp_path / "full")]


BAD = {
    "unknown baseline": (lambda t: ["mpc", "--task", "grasp"], ["'mpc'", "'expert'", "'pid'", "'qlearning'"]),
    "unknown task": (lambda t: ["expert", "--task", "graps"], ["'graps'", "'grasp'", "'delayed_reach'"]),
    "policy of another task": (lambda t: [str(GRASP), "--task", "path_planning"],
                               ["'path_planning'", "trained for task 'grasp'"]),
    "other observation layout": (lambda t: [str(REPO / "pretrained" / "path_planning"), "--task", "path_planning",
                                            "--env.task.n_obstacles=[0,2]"], ["sensor channels", "obstacle4.r"]),
    "not a policy folder": (_not_a_policy, ["notes", "is not a policy folder", "model.safetensors", "'expert'"]),
    "output holding something else": (_full_output, ["full", "notes.txt", "eval_info.json"]),
    "bad env override": (lambda t: ["expert", "--task", "grasp", "--env.task.lift_hieght=0.2"],
                         ["env.task.lift_hieght", "env.task.lift_height"]),
}


@pytest.mark.parametrize("case", list(BAD))
def test_a_bad_input_is_refused_before_any_episode_and_nothing_is_written(case, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the default output (out/eval/...) would land here
    make, words = BAD[case]
    args = make(tmp_path)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    rerun = [] if "--output" in args else ["--output", str(tmp_path / "o"), "--rerun", str(tmp_path / "r.rrd")]
    assert _eval(*args, *rerun) != 0
    err = capsys.readouterr().err
    for w in words:
        assert w in err, (w, err)
    assert "closed loop" not in err  # no episode ran
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


def test_the_baseline_registry_names_what_is_registered():
    assert "expert" in BASELINES and get_baseline("expert").factory.__name__ == "ExpertController"
    assert {"expert", "pid", "fuzzy", "qlearning"} <= set(BASELINES)
    with pytest.raises(ConfigError, match="'mpc' is not registered: choose one of 'expert'.*'pid'"):
        get_baseline("mpc")
    for b in BASELINES.values():
        assert b.sees and b.seeds and b.summary


def test_baseline_seeds_skip_every_recorded_training_seed(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    known = known_training_seeds()
    assert 1_014_129 in known  # a shipped PathPlanning training seed inside the held-out range
    assert 1_014_129 not in held_out_seeds(20_000, exclude=known)
    episodes = tmp_path / "datasets" / "d" / "meta" / "episodes" / "chunk-000"
    episodes.mkdir(parents=True)
    pq.write_table(pa.table({"seed": [HELD_OUT_SEED + 1, 7]}), episodes / "file-000.parquet")
    assert known_training_seeds([tmp_path]) == {HELD_OUT_SEED + 1, 7}


def test_the_wilson_interval_matches_its_closed_form():
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.27753), abs=1e-5)
    assert wilson_interval(5, 10) == pytest.approx((0.23659, 0.76341), abs=1e-5)
    assert wilson_interval(10, 10) == pytest.approx((0.72247, 1.0), abs=1e-5)


def test_the_environment_of_a_baseline_is_its_task_recipes():
    from armdata.eval.command import EvalPlan, _parser

    args, rest = _parser().parse_known_args(["expert", "--task", "delayed_reach", "--env.task.delay_s=60",
                                             "--episodes", "1", "--output", "/nonexistent/x"])
    plan = EvalPlan.from_args(args, rest, None)
    assert plan.env_config.task.delay_s == 60 and plan.env_config.sensors.noise_std == 0.01  # recipes/*.yaml
    assert plan.seeds == [HELD_OUT_SEED] and plan.env_config != EnvConfig(task=task_config("delayed_reach"))


def test_a_delay_override_re_derives_the_time_limit_saved_with_a_shorter_delay():
    """A policy trained on 0 s delays and evaluated at 90 s gets the 90 s episode's limits, not the 9 s saved with its
    data; a limit set on the command line stays as set."""
    from armdata.config import DelayedReachConfig, rederived_env_block
    from armdata.eval.command import parse_env

    saved = {"task": {"type": "delayed_reach", "delay_s": 0.0, "max_seconds": 9.0, "time_threshold_s": 7.0}}
    env = parse_env(saved, ["--env.task.delay_s=90"], "test")
    assert (env.task.max_seconds, env.task.time_threshold_s) == (99.0, 97.0) and env.max_steps == 990
    assert parse_env(saved, ["--env.task.delay_s=90", "--env.task.max_seconds=50"], "test").task.max_seconds == 50
    assert parse_env(saved, [], "test").task.max_seconds == 9.0
    assert rederived_env_block({"task": {"type": "grasp", "max_seconds": 12.0}}, ["--task.lift_height=0.2"]) == {
        "task": {"type": "grasp", "max_seconds": 12.0}}
    assert set(DelayedReachConfig.DERIVED) == {"max_seconds", "time_threshold_s"}
