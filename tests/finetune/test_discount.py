"""The discount of every shipped fine-tuning recipe, checked against its task's rewards: from an episode's start,
failing at once is worth less than the slowest success the episode allows (a wait through the time threshold,
penalised every step after it, success on the last step), DelayedReach at its 30, 60 and 90 s delays included;
and the check is not vacuous: a discount at which it fails exists for every task, and the recipe is refused."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from armdata.config import EnvConfig, task_config
from armdata.constants import TASKS
from armdata.errors import ConfigError
from policies.dqn.discount import check_discount
from policies.dqn.train import FinetuneConfig, Setup

REPO = Path(__file__).resolve().parents[2]


def _recipe(task: str) -> dict:
    return yaml.safe_load((REPO / "recipes" / f"finetune_{task}.yaml").read_text())


def _envs(task: str):
    if task == "delayed_reach":
        return [EnvConfig(task=task_config(task, delay_s=d)) for d in (30.0, 60.0, 90.0)]
    return [EnvConfig(task=task_config(task))]


@pytest.mark.parametrize("task", TASKS)
def test_at_the_recipes_discount_waiting_and_succeeding_beats_failing_at_once(task):
    gamma = _recipe(task)["gamma"]
    for env in _envs(task):
        c = check_discount(env, gamma)
        assert c.ok, c.summary()
        assert c.slowest_success > c.fail_at_once and c.success_in_time > 0
    if task == "delayed_reach":  # the 90 s delay: 1 s cue + 90 s + 8 s reach at 10 Hz
        assert check_discount(_envs(task)[-1], gamma).steps == 990


@pytest.mark.parametrize("task", TASKS)
def test_the_check_can_fail_a_discount_too_close_to_one(task):
    env = _envs(task)[0]
    assert not check_discount(env, 0.9999).ok  # over a long penalised tail failing at once is the better deal


def test_the_returns_are_the_rewards_discounted_step_by_step():
    env = EnvConfig(task=task_config("grasp"))  # 120 steps, penalty from step 91 (t > 9 s)
    c = check_discount(env, 0.9)
    assert c.steps == 120 and c.penalty_from == 91
    # -1 on steps 91..120 (discounted by 0.9^90..0.9^119), +10 on step 120
    assert c.slowest_success == pytest.approx(-sum(0.9 ** k for k in range(90, 120)) + 10 * 0.9 ** 119)
    assert c.fail_at_once == -7.0 and c.success_in_time == pytest.approx(10 * 0.9 ** 89)


def test_a_recipe_whose_discount_fails_the_check_is_refused_naming_gamma():
    cfg = FinetuneConfig(policy=str(REPO / "pretrained" / "grasp"), task="grasp", gamma=0.995)
    with pytest.raises(ConfigError, match=r"gamma=0\.995 is invalid for grasp"):
        Setup.of(cfg)
