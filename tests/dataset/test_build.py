"""`armdata build` end to end on the real simulator: deterministic, parallel, resumable, honest about failures."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from dataset_helpers import DIRTY, build_ok, write_recipe

from armdata.constants import ARMDATA_META, COMMAND_BINS, OBS_ENV_STATE, OBS_STATE, SUCCESS
from armdata.dataset.build import main, staging_root
from armdata.dataset.validate import validate_dataset

SHORT_DR = {"type": "delayed_reach", "delay_s": 2.0}  # ~110 frames per episode


def dataset_files(root: Path) -> dict[str, bytes]:
    """Every file of a dataset, with the fields that say where, how fast and from which commit it was built
    blanked (root, workers, git commit)."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file():
            rel = str(p.relative_to(root))
            data = p.read_bytes()
            if rel == ARMDATA_META:
                meta = json.loads(data)
                meta["recipe"]["root"] = meta["recipe"]["workers"] = None
                meta["git_commit"] = meta["git_dirty"] = None  # the code may be committed between two builds
                data = json.dumps(meta, sort_keys=True).encode()
            elif rel == "meta/recipe.yaml":
                data = b"\n".join(ln for ln in data.splitlines() if not ln.startswith((b"root:", b"workers:")))
            out[rel] = data
    return out


def assert_same_dataset(a: Path, b: Path) -> None:
    keys = [json.loads((r / ARMDATA_META).read_text())["simulation_key"] for r in (a, b)]
    assert keys[0] == keys[1], "the simulator's sources changed between the two builds (edited during the test?)"
    fa, fb = dataset_files(a), dataset_files(b)
    assert sorted(fa) == sorted(fb)
    differ = [k for k in fa if fa[k] != fb[k]]
    assert differ == [], f"files differ: {differ}"


def test_small_build_is_valid_loads_in_lerobot_and_records_provenance(grasp_dataset):
    from lerobot.datasets import LeRobotDataset

    assert validate_dataset(grasp_dataset) == []
    ds = LeRobotDataset("local/grasp_small", root=grasp_dataset)
    assert ds.num_episodes == 3
    meta = json.loads((grasp_dataset / ARMDATA_META).read_text())
    assert [e["success"] for e in meta["episodes"]] == [True] * 3  # failed episodes are excluded by default
    assert all(isinstance(e["seed"], int) for e in meta["episodes"])
    assert meta["recipe"]["episodes"] == 3 and meta["recipe"]["env"]["task"]["type"] == "grasp"
    assert {"lerobot", "mujoco", "armdata", "numpy"} <= set(meta["versions"])
    assert "git_commit" in meta and meta["actions"]["bins"] == 11
    # the dead tcp_acc channels (~90 % NaN) are dropped by formula 2
    dropped = [c["name"] for c in meta["cleaning"]["report"]["channels"] if c["dropped"]]
    assert dropped == ["tcp_acc.x", "tcp_acc.y", "tcp_acc.z"]
    # LeRobot's layout: the robot's channels, then the task's; joined, the cleaning's kept channels in order
    names = ds.meta.features[OBS_STATE]["names"] + ds.meta.features[OBS_ENV_STATE]["names"]
    assert names == meta["cleaning"]["stats"]["names_out"]
    assert ds.meta.features[OBS_ENV_STATE]["names"] == [n for n in names if n.startswith(("object_pos", "object_yaw"))]
    assert meta["format"] == "armdata/2"
    state = np.stack([np.concatenate([ds[i][OBS_STATE].numpy(), ds[i][OBS_ENV_STATE].numpy()])
                      for i in range(0, len(ds), 7)])
    assert np.isfinite(state).all() and state.min() >= 0 and state.max() <= 1
    assert (grasp_dataset / "README.md").is_file() and (grasp_dataset / "meta/recipe.yaml").is_file()
    assert not staging_root(grasp_dataset).exists()  # staging is removed once the dataset is in place


def test_rebuilding_the_same_recipe_is_a_no_op_and_the_stored_recipe_rebuilds_it(grasp_dataset, tmp_path,
                                                                                  capsys):
    before = dataset_files(grasp_dataset)
    recipe = grasp_dataset / "meta/recipe.yaml"
    assert main([str(recipe)]) == 0
    assert "up to date" in capsys.readouterr().err
    assert dataset_files(grasp_dataset) == before
    build_ok(recipe, f"--root={tmp_path / 'again'}", "--workers=2")  # same dataset, elsewhere, 2 workers
    assert_same_dataset(grasp_dataset, tmp_path / "again")


def test_dataset_does_not_depend_on_the_number_of_workers(tmp_path):
    recipe = write_recipe(tmp_path, "dr", SHORT_DR, episodes=4, env={"sensors": DIRTY})
    build_ok(recipe, f"--root={tmp_path / 'w1'}", "--workers=1")
    build_ok(recipe, f"--root={tmp_path / 'w2'}", "--workers=2")
    assert_same_dataset(tmp_path / "w1", tmp_path / "w2")


def test_failed_expert_episodes_are_excluded_or_kept_and_marked(tmp_path, capsys):
    # 0.5 s is too short for the grasp expert: every attempt fails
    recipe = write_recipe(tmp_path, "fail", {"type": "grasp", "max_seconds": 0.5, "time_threshold_s": 0.4},
                          episodes=2, max_attempts=3)
    assert main([str(recipe), f"--root={tmp_path / 'a'}"]) == 1
    err = capsys.readouterr().err
    assert "only 0 of the 2 episodes" in err and "0 of 3 attempts" in err and "--keep_failed=true" in err
    assert not (tmp_path / "a").exists()
    build_ok(recipe, f"--root={tmp_path / 'b'}", "--keep_failed=true")  # reuses the 3 staged attempts
    meta = json.loads((tmp_path / "b" / ARMDATA_META).read_text())
    assert [e["success"] for e in meta["episodes"]] == [False, False]
    t = pq.read_table(tmp_path / "b/meta/episodes/chunk-000/file-000.parquet")
    assert t.column("expert_success").to_pylist() == [False, False]
    data = pq.read_table(tmp_path / "b/data/chunk-000/file-000.parquet", columns=[SUCCESS])
    assert not any(data.column(SUCCESS).to_pylist())
    assert "0 of 3 attempts" not in (tmp_path / "b/README.md").read_text()


def test_plans_keep_the_scenes_planned_so_with_the_frames_an_unfiltered_build_gives_them(tmp_path, capsys):
    # short episodes; the filtered build must keep exactly the first attempts of the unfiltered one with those plans
    task = {"type": "path_planning", "max_seconds": 6.0}
    recipe = write_recipe(tmp_path, "pp", task, episodes=6, keep_failed=True)
    build_ok(recipe, f"--root={tmp_path / 'all'}")
    meta_all = json.loads((tmp_path / "all" / ARMDATA_META).read_text())
    plans_all = [e["plan"] for e in meta_all["episodes"]]
    assert set(plans_all) <= {"cartesian", "direct", "detour", "rrt", "none"}
    # at 6 s most of these scenes are RRT plans (the budget); keep a kind the first attempt does not have
    want = next(p for p in plans_all if p != plans_all[0])
    n = min(2, plans_all.count(want))
    first = [e for e in meta_all["episodes"] if e["plan"] == want][:n]
    # too few attempts: the error counts the skipped ones; the rerun plans none of them again
    k = first[0]["attempt"]
    capsys.readouterr()
    assert main([str(recipe), f"--root={tmp_path / 'some'}", f"--plans=[{want}]", "--episodes=1",
                 f"--max_attempts={k}"]) == 1
    err = capsys.readouterr().err
    assert "only 0 of the 1 episodes" in err and f"{k} attempts skipped as planned" in err, err
    build_ok(recipe, f"--root={tmp_path / 'some'}", f"--plans=[{want}]", f"--episodes={n}")
    new_skips = sum(e["plan"] != want for e in meta_all["episodes"] if k <= e["attempt"] < first[-1]["attempt"])
    planned_more = f" (and planned {new_skips} more" if new_skips else " in "
    assert f"simulated {n} episodes{planned_more}" in capsys.readouterr().err
    meta = json.loads((tmp_path / "some" / ARMDATA_META).read_text())
    assert [(e["attempt"], e["seed"], e["plan"]) for e in meta["episodes"]] == \
        [(e["attempt"], e["seed"], e["plan"]) for e in first]
    skipped = {p: sum(e["plan"] == p and e["attempt"] < first[-1]["attempt"] for e in meta_all["episodes"])
               for p in set(plans_all) - {want}}
    assert meta["attempts"]["skipped_plans"] == {p: k for p, k in skipped.items() if k} != {}
    assert meta["attempts"]["total"] == n  # the attempts simulated, not those stopped once planned
    cols = ["action", COMMAND_BINS, "command.joint_target", "episode_index"]
    a = pq.read_table(tmp_path / "all/data/chunk-000/file-000.parquet", columns=cols).to_pandas()
    b = pq.read_table(tmp_path / "some/data/chunk-000/file-000.parquet", columns=cols).to_pandas()
    for new_index, e in enumerate(first):
        ea, eb = a[a.episode_index == e["episode_index"]], b[b.episode_index == new_index]
        assert np.array_equal(np.stack(ea["action"]), np.stack(eb["action"]))
        assert np.array_equal(np.stack(ea[COMMAND_BINS]), np.stack(eb[COMMAND_BINS]))
        assert np.array_equal(np.stack(ea["command.joint_target"]), np.stack(eb["command.joint_target"]))
    t = pq.read_table(tmp_path / "some/meta/episodes/chunk-000/file-000.parquet")
    assert t.column("expert_plan").to_pylist() == [want] * n
    assert f"plans=['{want}']" in (tmp_path / "some/README.md").read_text()


def test_camera_frames_in_the_dataset_are_the_rendered_ones(video_dataset):
    from lerobot.datasets import LeRobotDataset

    from armdata.dataset.recipe import parse_recipe
    from armdata.rollout import episode_seed, run_expert_episode

    assert validate_dataset(video_dataset) == []
    ds = LeRobotDataset("local/grasp_video", root=video_dataset)
    meta = json.loads((video_dataset / ARMDATA_META).read_text())
    recipe = parse_recipe(video_dataset / "meta/recipe.yaml")
    ep = run_expert_episode(recipe.env, episode_seed(recipe.seed, meta["episodes"][1]["attempt"]),
                            cameras=("front", "wrist"), image_size=(32, 32))
    start = meta["episodes"][0]["length"]
    for t in (0, ep.length // 2, ep.length - 1):
        for cam in ("front", "wrist"):
            got = ds[start + t][f"observation.images.{cam}"].numpy().transpose(1, 2, 0) * 255
            assert np.abs(got - ep.images[cam][t]).mean() < 8, (cam, t)


def test_overwrite_replaces_a_different_dataset_only_once_the_new_one_is_complete(grasp_dataset, tmp_path):
    import shutil

    root = tmp_path / "ds"
    shutil.copytree(grasp_dataset, root)
    recipe = write_recipe(tmp_path, "other", SHORT_DR, episodes=1)
    assert main([str(recipe), f"--root={root}"]) == 2  # refused
    assert dataset_files(root) == dataset_files(grasp_dataset)
    build_ok(recipe, f"--root={root}", "--overwrite=true")
    assert json.loads((root / ARMDATA_META).read_text())["task"] == "delayed_reach"
    assert validate_dataset(root) == []


def _staged(root: Path) -> int:
    return sum(1 for _ in staging_root(root).glob("*/ep-*/meta.json"))


def test_kill_9_then_rerun_resumes_and_gives_the_same_dataset(tmp_path):
    n = 40  # ~3 s of simulation on 2 workers: the kill lands mid-simulation even on a busy machine
    recipe = write_recipe(tmp_path, "k", {"type": "delayed_reach", "delay_s": 5.0}, episodes=n,
                          env={"sensors": DIRTY}, workers=2)
    root = tmp_path / "k"
    cmd = [sys.executable, "-m", "armdata.cli", "build", str(recipe), f"--root={root}"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.monotonic() + 120
    while _staged(root) < 3 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert proc.poll() is None, "the build finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    # its workers die with it (no orphan keeps simulating and writing)
    for _ in range(500):
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.01)
    else:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail("worker processes outlived the killed build")
    staged = _staged(root)
    assert 3 <= staged < n, f"{staged} of {n} episodes staged: the kill missed the simulation"
    assert not root.exists()  # nothing half-written at the output path

    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert f"simulated {n - staged} episodes" in done.stderr, done.stderr[-500:]  # the staged ones were reused
    assert validate_dataset(root) == []

    build_ok(recipe, f"--root={tmp_path / 'clean'}", "--workers=1")  # uninterrupted
    assert_same_dataset(root, tmp_path / "clean")


def test_ctrl_c_stops_the_build_and_a_rerun_resumes(tmp_path):
    n = 120  # several seconds of simulation: the interrupt lands mid-simulation even on a busy machine
    recipe = write_recipe(tmp_path, "c", {"type": "delayed_reach", "delay_s": 5.0}, episodes=n, workers=2)
    root = tmp_path / "c"
    cmd = [sys.executable, "-m", "armdata.cli", "build", str(recipe), f"--root={root}"]
    # a terminal's foreground job: Ctrl-C not ignored, even when these tests run in the background (a shell's
    # background jobs inherit SIGINT ignored, and so would the build)
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    while _staged(root) < 2 and proc.poll() is None:
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGINT)  # what the terminal does: the whole foreground group
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "rerun the same command to resume" in err
    assert not root.exists() and 2 <= _staged(root) < n
    build_ok(recipe, f"--root={root}")
    assert validate_dataset(root) == []


def test_a_suite_builds_every_member(tmp_path):
    write_recipe(tmp_path, "dr", SHORT_DR, episodes=1)
    suite = tmp_path / "suite.yaml"
    suite.write_text("suite: s\nmembers:\n  - {recipe: dr.yaml, name: dr_2}\n"
                     "  - {recipe: dr.yaml, name: dr_3, args: ['--env.task.delay_s=3']}\n")
    build_ok(suite, f"--root={tmp_path / 'out'}")
    for name, delay in (("dr_2", 2.0), ("dr_3", 3.0)):
        meta = json.loads((tmp_path / "out" / name / ARMDATA_META).read_text())
        assert meta["recipe"]["env"]["task"]["delay_s"] == delay and meta["recipe"]["name"] == name


class _HoldController:
    """A scripted DAgger driver (the controller protocol): every joint holds, the gripper stays open."""

    cameras: tuple[str, ...] = ()
    image_size = None

    def __init__(self, acting: dict):
        from armdata.actions import ActionConfig, CommandCodec

        self.command = CommandCodec(ActionConfig()).hold()  # (A,) int64
        self.acting = acting

    def check_channels(self, names: list[str]) -> None:
        pass

    def reset(self) -> None:
        pass

    def __call__(self, raw, frames=None):
        return self.command.copy()


def _hold_loader(path: str, acting: dict) -> _HoldController:
    """A `ControllerLoader` (module-level: it pickles into the spawned workers by reference)."""
    from armdata.errors import ConfigError

    if "missing" in path:
        raise FileNotFoundError(f"{path}: no config.json")
    if acting:
        raise ConfigError(f"policy fields {sorted(acting)} are invalid here: allowed []")
    return _HoldController(acting)


def test_a_dagger_build_drives_with_the_controllers_its_loader_gives(tmp_path, capsys):
    """armdata never imports policies: a DAgger build takes a controller loader (the command line passes the
    policy package's), and its workers load the driver with it."""
    from armdata.dataset.recipe import parse_recipe
    from armdata.rollout import run_expert_episode

    recipe = write_recipe(tmp_path, "dg", {"type": "grasp", "max_seconds": 1.0}, episodes=2, workers=2)
    args = [str(recipe), "--dagger.policy=scripted/hold", "--dagger.expert_prob=0"]
    assert main([*args, f"--root={tmp_path / 'none'}"]) == 2  # no loader: refused before anything is simulated
    assert "needs a controller loader" in capsys.readouterr().err and not (tmp_path / "none").exists()
    assert main([*args, f"--root={tmp_path / 'm'}", "--dagger.policy=scripted/missing"],
                controller_loader=_hold_loader) == 2
    assert "dagger.policy='scripted/missing' is invalid: allowed a policy folder" in capsys.readouterr().err
    assert main([*args, f"--root={tmp_path / 'a'}", "--dagger.acting={shield: true}"],
                controller_loader=_hold_loader) == 2
    assert "dagger.acting={'shield': True} is invalid for 'scripted/hold'" in capsys.readouterr().err
    root = tmp_path / "dg"
    assert main([*args, f"--root={root}"], controller_loader=_hold_loader) == 0
    assert validate_dataset(root) == []
    meta = json.loads((root / ARMDATA_META).read_text())
    env_cfg = parse_recipe(recipe, args[1:]).env
    table = pq.read_table(sorted((root / "data").glob("**/*.parquet")),
                          columns=["episode_index", COMMAND_BINS, "action", "command.joint_target"])
    for e in meta["episodes"]:
        ref = run_expert_episode(env_cfg, e["seed"], driver=_HoldController({}), expert_prob=0.0)
        rows = np.array(table.column("episode_index").to_pylist()) == e["episode_index"]
        assert np.array_equal(np.array(table.column(COMMAND_BINS).to_pylist())[rows], ref.action)
        # `action`: the joint targets of the expert's labels, not those of the commands the driver executed
        target = np.array(table.column("action").to_pylist())[rows]
        assert np.array_equal(target, ref.action_target)
        assert not np.array_equal(target, np.array(table.column("command.joint_target").to_pylist())[rows])
