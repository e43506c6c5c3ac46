"""The classic baselines `pid` and `fuzzy`: registered, run every task, emit valid commands, read no simulator
state, deterministic."""

from __future__ import annotations

import json

import numpy as np
import pytest

from armdata.baselines.common import SensorReader
from armdata.cli import main
from armdata.eval import BASELINES, evaluate, get_baseline
from armdata.eval.command import REPO, parse_env

TASKS = ("grasp", "path_planning", "dynamic_obstacles", "delayed_reach")
CLASSIC = ("pid", "fuzzy")
SHORT = {"delayed_reach": ["--env.task.delay_s=2"]}  # a 2 s delay instead of 30 s: the same phases, shorter


def _env_config(task: str):
    import yaml

    block = yaml.safe_load((REPO / "recipes" / f"{task}.yaml").read_text())["env"]  # the baselines' env (noisy)
    return parse_env(block, SHORT.get(task, []), task)


class _Bare:
    """All a classic baseline's factory may read from its environment: the public config and the channel names.
    Anything else (physics, task, data: the simulator's state) is an AttributeError."""

    def __init__(self, env):
        self.config = env.unwrapped.config
        self.sensor_names = list(env.unwrapped.sensor_names)

    @property
    def unwrapped(self):
        return self


class _Recorder:
    """Wraps a controller: checks each call gets only the raw vector and records the commands."""

    cameras = ()
    image_size = None

    def __init__(self, inner, n_channels: int, nvec):
        self.inner, self.n, self.nvec, self.commands = inner, n_channels, np.asarray(nvec), []

    def check_channels(self, names):
        self.inner.check_channels(names)

    def reset(self):
        self.inner.reset()

    def __call__(self, raw, frames=None):
        assert frames is None  # no camera
        assert isinstance(raw, np.ndarray) and raw.shape == (self.n,)
        a = self.inner(raw.copy(), None)
        assert a.dtype == np.int64 and a.shape == self.nvec.shape
        assert np.all((a >= 0) & (a < self.nvec)), a
        self.commands.append(a.copy())
        return a


def _run(name: str, task: str, seeds=(0, 1)):
    recorders = []

    def factory(env):
        r = _Recorder(get_baseline(name).factory(_Bare(env)), len(env.unwrapped.sensor_names),
                      env.action_space.nvec)
        recorders.append(r)
        return r

    res = evaluate(factory, _env_config(task), list(seeds))
    return res, np.array(recorders[0].commands)


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("name", CLASSIC)
def test_a_classic_baseline_drives_each_task_from_the_raw_vector_alone_and_deterministically(name, task):
    a, cmd_a = _run(name, task)
    b, cmd_b = _run(name, task)
    assert len(a.episodes) == 2 and all(e.steps > 0 for e in a.episodes)
    assert [(e.seed, e.success, e.steps, e.reason) for e in a.episodes] == \
        [(e.seed, e.success, e.steps, e.reason) for e in b.episodes]
    np.testing.assert_array_equal(cmd_a, cmd_b)
    assert np.any(cmd_a[:, :-1] != cmd_a[0, :-1].mean())  # it moves: not one constant command


def test_they_are_registered_with_what_they_see():
    for name in CLASSIC:
        b = BASELINES[name]
        assert "raw sensor vector" in b.sees and "No simulator state" in b.sees and "latches" in b.sees
        assert "seeds 0..29" in b.seeds and "HELD_OUT_SEED" in b.seeds
    assert "expert" in BASELINES


def test_the_pid_baseline_through_armdata_eval_writes_eval_info(tmp_path):
    out = tmp_path / "pid_grasp"
    assert main(["eval", "pid", "--task", "grasp", "--episodes", "2", "--workers", "1", "--output", str(out)]) == 0
    info = json.loads((out / "eval_info.json").read_text())
    assert info["controller"]["kind"] == "baseline" and info["controller"]["name"] == "pid"
    assert info["controller"]["sees"] == BASELINES["pid"].sees
    assert info["seeds"][0] >= 1_000_000 and info["success"]["episodes"] == 2


def test_the_reader_holds_dropped_readings_and_spikes():
    r = SensorReader(["joint_pos.j1", "goal_pos.x"])
    np.testing.assert_array_equal(r.update(np.array([np.nan, 0.5])), [np.nan, 0.5])  # never read: NaN
    np.testing.assert_array_equal(r.update(np.array([0.1, 0.5])), [0.1, 0.5])
    np.testing.assert_allclose(r.update(np.array([np.nan, 0.6])), [0.1, 0.6])  # dropped: held
    np.testing.assert_allclose(r.update(np.array([8.1, 0.6])), [0.1, 0.6])  # a spike: held
    np.testing.assert_allclose(r.update(np.array([0.12, 0.6])), [0.12, 0.6])
    for _ in range(2):  # a jump that persists is real
        r.update(np.array([1.0, 0.6]))
    np.testing.assert_allclose(r.update(np.array([1.0, 0.6])), [1.0, 0.6])


def test_the_fuzzy_inference_equals_scikit_fuzzys_control_system():
    from armdata.baselines.fuzzy import PARAMS, Mamdani, control_system

    for p in PARAMS.values():
        fast, reference = Mamdani(p), control_system(p)
        for d, c in np.random.default_rng(0).uniform(0, 1, (25, 2)) * [fast.top["distance"], fast.top["clearance"]]:
            reference.input["distance"], reference.input["clearance"] = d, c
            reference.compute()
            np.testing.assert_allclose(fast(d, c), (reference.output["step"], reference.output["repulse"]),
                                       atol=1e-4)
