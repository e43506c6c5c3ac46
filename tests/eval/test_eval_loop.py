"""The evaluation seam: every kind of controller (the expert, a scripted baseline, a policy folder) runs through
one loop, `armdata.eval.evaluate`, behind the `Controller` protocol; armdata never imports policies."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from armdata.config import EnvConfig, task_config
from armdata.eval import (
    HELD_OUT_SEED,
    ClosedLoopResult,
    Controller,
    EpisodeResult,
    ExpertController,
    evaluate,
    held_out_seeds,
    training_seeds,
)

REPO = Path(__file__).resolve().parents[2]


def _grasp(max_seconds: float = 1.0) -> EnvConfig:
    return EnvConfig(task=task_config("grasp", max_seconds=max_seconds))


class _Hold:
    """A scripted baseline: always the "hold" bin of every joint, gripper open."""

    cameras: tuple[str, ...] = ()
    image_size = None

    def __init__(self, env):
        self.hold = (np.asarray(env.unwrapped.action_space.nvec) // 2).astype(np.int64)  # (A,)
        self.hold[-1] = 0
        self.resets = 0
        self.channels: list[str] | None = None

    def check_channels(self, names: list[str]) -> None:
        self.channels = list(names)

    def reset(self) -> None:
        self.resets += 1

    def __call__(self, raw: np.ndarray, frames=None) -> np.ndarray:
        assert raw.ndim == 1 and frames is None
        return self.hold.copy()


def test_the_expert_runs_through_the_loop_exactly_as_it_records_its_own_episodes():
    from armdata.rollout import run_expert_episode

    cfg, seeds = _grasp(), held_out_seeds(2)
    res = evaluate(ExpertController, cfg, seeds)  # a class is a factory: called with the env
    assert isinstance(res, ClosedLoopResult) and [e.seed for e in res.episodes] == seeds
    for e, seed in zip(res.episodes, seeds):
        ref = run_expert_episode(cfg, seed)
        assert (e.success, e.steps) == (ref.success, ref.length)
    # the expert beside itself: it answers what it commands, on every step
    both = evaluate(ExpertController, cfg, seeds, agreement=True)
    assert [(e.success, e.steps) for e in both.episodes] == [(e.success, e.steps) for e in res.episodes]
    assert both.agreement == [1.0] * 6  # per joint, the gripper aside and "grasp: " in both.summary()


def test_a_controller_instance_or_factory_follows_the_protocol_and_is_reset_every_episode():
    from armdata.envs import make_env

    env = make_env(_grasp(0.5))
    try:
        hold = _Hold(env)
        assert isinstance(hold, Controller) and isinstance(ExpertController(env), Controller)
        names = list(env.unwrapped.sensor_names)
    finally:
        env.close()
    res = evaluate(hold, _grasp(0.5), [HELD_OUT_SEED, HELD_OUT_SEED + 1])
    assert hold.resets == 2 and hold.channels == names
    assert all(isinstance(e, EpisodeResult) and not e.success and e.steps == 5 for e in res.episodes)
    assert res.decision_ms > 0 and res.agreement is None
    made = []
    evaluate(lambda env: made.append(_Hold(env)) or made[-1], _grasp(0.5), [HELD_OUT_SEED])
    assert len(made) == 1 and made[0].resets == 1


def test_a_controller_that_reads_other_channels_is_refused_before_any_episode():
    class Other(_Hold):
        def check_channels(self, names):
            raise ValueError(f"trained on other channels than {names[:2]}")

    with pytest.raises(ValueError, match="other channels"):
        evaluate(Other, _grasp(), [HELD_OUT_SEED])
    with pytest.raises(ValueError, match="expert_steps=-1"):
        evaluate(ExpertController, _grasp(), [HELD_OUT_SEED], expert_steps=-1)


def test_the_record_keeps_the_closed_loop_json_format():
    res = ClosedLoopResult("grasp", [EpisodeResult(7, True, 3, "", [1.0, 0.5], "")], seconds=1.0, decision_ms=2.0)
    rec = res.record(policies=["p"], seed=7, policy_overrides={}, env_overrides=[], expert_steps=0)
    assert list(rec) == ["task", "success_rate", "decision_ms", "seconds", "policies", "seed", "policy_overrides",
                         "env_overrides", "expert_steps", "agreement", "episodes"]
    assert list(rec["episodes"][0]) == ["seed", "success", "steps", "reason", "agreement", "plan"]
    json.dumps(rec)


def test_training_seeds_are_read_from_the_folder_record_and_skipped(tmp_path):
    assert training_seeds(tmp_path / "none") == set()
    folder = tmp_path / "p"
    (folder / "training").mkdir(parents=True)
    (folder / "training" / "dataset_meta.json").write_text(json.dumps({"seeds": [HELD_OUT_SEED + 1, 5]}))
    assert training_seeds(folder) == {HELD_OUT_SEED + 1, 5} == training_seeds([folder, tmp_path / "none"])
    assert held_out_seeds(3, exclude=training_seeds(folder)) == [HELD_OUT_SEED, HELD_OUT_SEED + 2, HELD_OUT_SEED + 3]


def test_armdata_never_imports_policies():
    """At run time (the eval seam, the build with its DAgger wiring) and by the lint rule in the test command."""
    code = ("import sys, armdata.eval, armdata.dataset.build, armdata.cli; "
            "print([m for m in sys.modules if m.split('.')[0] == 'policies'])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO)
    assert out.stdout.strip() == "[]"
    ruff = shutil.which("ruff")
    if ruff is None:
        pytest.skip("ruff is not installed")
    trial = "def f():\n    from policies.txl.controller import load_controller\n\n    return load_controller\n"
    for name, banned in [("armdata/eval/trial.py", True), ("armdata/cli.py", False), ("policies/txl/trial.py", False)]:
        r = subprocess.run([ruff, "check", "--select=TID251", "--stdin-filename", name, "-"], input=trial,
                           capture_output=True, text=True, cwd=REPO)
        assert (r.returncode != 0 and "TID251" in r.stdout) == banned, (name, r.stdout, r.stderr)


class _WrongTarget(ExpertController):
    """The DelayedReach expert, told the wrong cue: a clean reach to a target that was not cued."""

    def reset(self) -> None:
        task = self.expert.env.task
        cued = task.cued
        task.cued = (cued + 1) % task.cfg.n_targets
        try:
            super().reset()
        finally:
            task.cued = cued


def test_delayed_reach_reports_the_target_a_reach_heads_for_apart_from_success():
    """A wrong choice (memory) and a clumsy reach (control) are told apart: the expert heads for the cued target,
    an expert told another cue heads for that one, holding at home heads for none."""
    from armdata.eval.info import eval_info

    env = EnvConfig(task=task_config("delayed_reach", delay_s=1.0, reach_seconds=4.0))
    seeds = held_out_seeds(2)
    right = evaluate(ExpertController, env, seeds)
    assert right.success_rate == 1.0 and right.heading == {"cued": 2, "other": 0, "none": 0}
    wrong = evaluate(_WrongTarget, env, seeds)
    assert wrong.success_rate == 0.0 and wrong.heading == {"cued": 0, "other": 2, "none": 0}
    assert set(wrong.failures) == {"reached a target that was not cued"}
    hold = evaluate(_Hold, env, seeds)
    assert hold.heading == {"cued": 0, "other": 0, "none": 2}
    info = eval_info(wrong, controller={"kind": "test"}, seed_start=seeds[0], held_out="test", env_overrides=[],
                     env={}, run={})
    assert info["heading"]["other"] == 2 and info["heading"]["rate_cued"] == 0.0
    assert all(e["task"]["heading"] != e["task"]["cued"] for e in info["per_episode"])
    assert evaluate(_Hold, _grasp(), seeds[:1]).heading is None  # tasks without a cue report none
