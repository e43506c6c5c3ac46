"""`armdata build RECIPE [--field=value ...]`: simulate expert episodes, clean and normalise, write a dataset.

    armdata build recipes/grasp.yaml --episodes=4 --root=out/grasp
    armdata build recipes/paper.yaml              # a suite: every dataset of the paper's experiments

Steps (each recipe):
1. Check the recipe and the output path; nothing is simulated or written if either is wrong.
2. Worker processes simulate attempts 0, 1, 2, ... (seed `episode_seed(recipe.seed, attempt)`) and stage each
   finished episode atomically in `<root>.partial/` (see `staging`). The dataset holds the first `episodes`
   attempts that are kept (successful, or all with `keep_failed`), in attempt order, so it does not depend on
   the number of workers nor on interruptions: rerunning an interrupted build reuses every staged episode.
3. Fit the cleaning stage (armdata.cleaning) on the raw sensors of the kept episodes, write the whole dataset
   into a temporary sibling of `root`, validate it, and rename it to `root`. `root` never holds a partial dataset.

Sharded builds (`--shard=I/N`, 0-based: shards 0/N .. N-1/N) build one part of the dataset, independently of
the others (see `Shard`); `armdata merge` (armdata.dataset.merge) joins the N shards into the whole dataset.

DAgger builds (`--dagger.policy=...`) drive with controllers (`armdata.eval.controller.Controller`) that a
`controller_loader` (`ControllerLoader`: (folder, acting) -> Controller) loads; armdata never imports a policy
package, so the command line (`armdata.cli`) passes one to `main`, and programmatic callers pass their own.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import dataclasses
import fcntl
import importlib
import importlib.metadata
import io
import json
import multiprocessing
import os
import platform
import re
import shutil
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import draccus

from armdata.actions import CommandCodec
from armdata.cleaning import fit_cleaning
from armdata.constants import ARMDATA_META, DATASET_FORMAT, OBS_ENV_STATE, OBS_STATE, RAW_SENSORS
from armdata.dataset.layout import dataset_format, split_names
from armdata.dataset.recipe import DaggerConfig, RecipeConfig, load_build_plan, recipe_hash, recipe_to_dict
from armdata.dataset.staging import EpisodeStore, StagedEpisode, simulation_key
from armdata.errors import ConfigError
from armdata.eval.controller import ControllerLoader
from armdata.workers import init_worker

USAGE = """usage: armdata build RECIPE [--field=value ...]

Build the LeRobot v3 dataset(s) a recipe describes (recipes/*.yaml). Any recipe field can be overridden:
  --episodes=4 --root=out/grasp --workers=2 --seed=1 --keep_failed=true --overwrite=true
  --env.task.delay_s=60 --env.sensors.noise_std=0.02 --cleaning.outliers=drop --camera.enabled=true
  --expert_noise=0.1 (DART)   --dagger.policy=out/policy --dagger.expert_prob=0.3 (DAgger: the policy drives)
  --dagger.label=driver --dagger.acting='{shield: true}' (self-imitation: its own successful episodes, shielded)
  --plans=[detour,rrt] --max_attempts=2000 (only the scenes the expert plans so; the others stop once planned)
The default output is datasets/<name>/. An interrupted build resumes when rerun with the same command.

  --shard=I/N   build only shard I of N (0-based: 0/N .. N-1/N), e.g. one task of a SLURM array
                (--shard=$SLURM_ARRAY_TASK_ID/N) or one of N machines; shards are independent, each is a complete
                dataset (default root datasets/<name>-shard-I-of-N), and `armdata merge SHARD_DIR... --output=DIR`
                joins them into the dataset a single build writes. Shard I holds episodes
                floor(I*episodes/N) .. floor((I+1)*episodes/N)-1 (their seeds), and replaces an episode whose
                expert fails from seeds after the last episode's (attempts episodes+I, episodes+I+N, ...)."""


@dataclass(frozen=True)
class Shard:
    """Shard `index` of `count` (0-based) of a recipe's episodes.

    The attempts (seeds `episode_seed(seed, attempt)`) are split so that shards never share one and need nothing
    from each other: shard I first tries its block of the single build's attempts, [lo, hi) with
    lo = floor(I * episodes / N), hi = floor((I + 1) * episodes / N) (quota hi - lo episodes), then, for the
    episodes of its block that are not kept (a failed expert without keep_failed, a scene of a kind of plan
    `plans` leaves out), the overflow attempts episodes + I, episodes + I + N, ... (below the recipe's attempt
    limit). When every attempt of the blocks is kept, the merged shards hold attempts 0..episodes-1 in order: the
    single build's episodes exactly.
    """

    index: int
    count: int

    @classmethod
    def parse(cls, text: str) -> Shard:
        m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(text))
        if not m:
            raise ConfigError(f"--shard={text!r} is invalid: allowed I/N, shard I of N counted from 0 "
                              "(0 <= I < N), e.g. --shard=0/4 .. --shard=3/4")
        i, n = int(m.group(1)), int(m.group(2))
        if n < 1:
            raise ConfigError(f"--shard={text!r} is invalid: the number of shards N is {n}; allowed N >= 1 "
                              "(e.g. --shard=0/4)")
        if i >= n:
            raise ConfigError(f"--shard={text!r} is invalid: shard {i} does not exist among {n} shards; allowed "
                              f"I in 0..{n - 1} (shards are counted from 0)")
        return cls(i, n)

    def __str__(self) -> str:
        return f"{self.index}/{self.count}"

    def block(self, episodes: int) -> range:
        """The single build's episode slots (= attempts) this shard holds when none of them fails."""
        return range(self.index * episodes // self.count, (self.index + 1) * episodes // self.count)

    def quota(self, episodes: int) -> int:
        return len(self.block(episodes))

    def attempts(self, episodes: int, limit: int) -> list[int]:
        """This shard's attempts, in the order it tries them (increasing)."""
        return [a for a in self.block(episodes) if a < limit] + list(range(episodes + self.index, limit, self.count))

    def check(self, recipe: RecipeConfig) -> None:
        if self.count > recipe.episodes:
            raise ConfigError(f"--shard={str(self)!r} is invalid for recipe {recipe.name!r}: {self.count} shards of "
                              f"{recipe.episodes} episodes would leave shards empty; allowed N <= episodes "
                              f"({recipe.episodes})")

    def to_dict(self, episodes: int) -> dict:
        b = self.block(episodes)
        return {"index": self.index, "count": self.count, "block": [b.start, b.stop]}


def shard_root(recipe: RecipeConfig, shard: Shard) -> str:
    """The default root of a shard: datasets/<name>-shard-I-of-N (next to where the whole dataset would go)."""
    root = recipe.root_path
    return str(root.with_name(f"{root.name}-shard-{shard.index}-of-{shard.count}"))


class BuildError(RuntimeError):
    """The build ran but could not produce a dataset (too many failed experts, invalid output)."""


# --- output path ---------------------------------------------------------------------------------------------
def staging_root(root: Path) -> Path:
    return root.with_name(root.name + ".partial")


def _tmp_prefix(root: Path) -> str:
    return f".{root.name}.building-"


def output_state(recipe: RecipeConfig, shard: Shard | None = None) -> str:
    """'new', 'up_to_date' or 'replace' for the recipe's root (for `shard`, that shard of it); ConfigError if it
    holds something else."""
    root = recipe.root_path
    if not root.exists():
        return "new"
    if not root.is_dir():
        raise ConfigError(f"root={str(root)!r} is invalid: it is a file; allowed a new or empty directory, or one "
                          "holding this recipe's dataset")
    if not any(root.iterdir()):
        return "new"
    meta = root / ARMDATA_META
    existing, existing_shard, fmt = None, None, DATASET_FORMAT
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
        m = json.loads(meta.read_text())
        existing = m["recipe_hash"]
        existing_shard = m.get("shard")
        fmt = dataset_format(m)
    this_shard = None if shard is None else {"index": shard.index, "count": shard.count}
    if existing_shard is not None:
        existing_shard = {k: existing_shard.get(k) for k in ("index", "count")}
    is_dataset = (root / "meta" / "info.json").is_file()
    if existing == recipe_hash(recipe) and existing_shard == this_shard:
        if fmt == DATASET_FORMAT:
            return "up_to_date"
        if not recipe.overwrite:
            raise ConfigError(f"root={str(root)!r} is invalid: it holds this recipe's dataset in the older layout "
                              f"{fmt!r}; allowed: `armdata migrate {root}` to rewrite it as {DATASET_FORMAT!r}, or "
                              "--overwrite=true to build it again")
    if recipe.overwrite and is_dataset:
        return "replace"
    what = (f"shard {existing_shard['index']}/{existing_shard['count']} of this recipe"
            + (f", not shard {shard}" if shard else ", not the whole dataset")
            if existing == recipe_hash(recipe) and existing_shard != this_shard
            else f"a different dataset (recipe hash {existing}, this recipe's is {recipe_hash(recipe)})" if existing
            else "a dataset not built from this recipe" if is_dataset else "files that are not a dataset")
    hint = ("choose another --root, or pass --overwrite=true to replace it once the new one is complete"
            if is_dataset else "choose another --root (armdata only replaces datasets)")
    raise ConfigError(f"root={str(root)!r} is invalid: it already holds {what}; allowed: {hint}")


# --- workers -------------------------------------------------------------------------------------------------
_DRIVERS: dict = {}  # per worker process: (loader, policy folder, acting) -> loaded controller (DAgger)


def _controller(loader: ControllerLoader, policy: str, acting: dict):
    """A policy folder as a controller with its `acting` fields (a DAgger driver or teacher), loaded by `loader`
    once per process; one torch thread (the workers fill the cores)."""
    key = (loader, str(policy), json.dumps(acting, sort_keys=True))
    if key not in _DRIVERS:
        import torch

        torch.set_num_threads(1)
        _DRIVERS[key] = loader(str(policy), dict(acting))
    return _DRIVERS[key]


def _require_loader(dagger: DaggerConfig, loader: ControllerLoader | None) -> ControllerLoader:
    if loader is None:
        raise ConfigError(f"dagger.policy={dagger.policy!r} needs a controller loader to drive with: run "
                          "`armdata build` (its command line wires the policy package in), or pass "
                          "controller_loader= (e.g. policies.txl.controller.load_controller)")
    return loader


def simulate_attempt(store_dir: str, env_cfg, seed_base: int, expert_noise: float, dagger: DaggerConfig | None,
                     attempt: int, cameras: tuple[str, ...], image_size: tuple[int, int], fps: int,
                     video: dict | None, plans: tuple[str, ...] = (),
                     controller_loader: ControllerLoader | None = None) -> tuple[int, bool, int]:
    """Simulate and stage one attempt (the expert's, or with an active `dagger` the policy's, labelled by the
    expert or by itself; with `plans`, only a scene planned with one of those kinds); returns (attempt, success,
    length). `controller_loader` loads the DAgger driver and teacher (a module-level function: it is pickled into
    the worker processes by reference)."""
    from armdata.rollout import SkippedAttempt, episode_seed, run_expert_episode

    dagger_kw = {}
    if dagger:
        load = _require_loader(dagger, controller_loader)
        teacher = (_controller(load, dagger.teacher_folder, dagger.teacher_acting) if dagger.teacher_folder
                   else None)
        dagger_kw = dict(driver=_controller(load, dagger.policy, dagger.acting),
                         expert_prob=float(dagger.expert_prob), replan=dagger.replan, label=dagger.label,
                         teacher=teacher)
    ep = run_expert_episode(env_cfg, episode_seed(seed_base, attempt), cameras=cameras, image_size=image_size,
                            expert_noise=expert_noise, plans=plans, **dagger_kw)
    store = EpisodeStore(Path(store_dir))
    staged = store.skip(attempt, ep) if isinstance(ep, SkippedAttempt) else store.save(attempt, ep, fps, video)
    return attempt, staged.success, staged.length


class _InlineExecutor(cf.Executor):
    """workers=1: run in this process (no start-up cost, same code path)."""

    def submit(self, fn, /, *args, **kwargs):
        f = cf.Future()
        try:
            f.set_result(fn(*args, **kwargs))
        except Exception as e:  # noqa: BLE001 - delivered through the future, as a pool would
            f.set_exception(e)
        return f


def n_workers(recipe: RecipeConfig) -> int:
    return recipe.workers or len(os.sched_getaffinity(0))


def make_executor(workers: int) -> cf.Executor:
    """The build's workers: this process for 1, else fresh 'spawn' processes (MuJoCo + EGL are not fork-safe)."""
    if workers == 1:
        return _InlineExecutor()
    return cf.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                  initializer=init_worker)


def stop_executor(executor: cf.Executor) -> None:
    """Kill the episodes in flight (Ctrl-C, an error): their attempts are simply simulated again next time."""
    if isinstance(executor, cf.ProcessPoolExecutor):
        for p in list((executor._processes or {}).values()):
            with contextlib.suppress(Exception):
                p.kill()


def _progress(total: int, initial: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="ep", desc="episodes", disable=not enabled, dynamic_ncols=True,
                file=sys.stderr)


def simulate(recipe: RecipeConfig, store: EpisodeStore, *, progress: bool = True,
             controller_loader: ControllerLoader | None = None, shard: Shard | None = None) -> list[StagedEpisode]:
    """Stage attempts until the first `recipe.episodes` kept ones are known (of a `shard`: its quota of its own
    attempts); returns them in attempt order. `controller_loader`: loads a DAgger recipe's driver and teacher (see
    `simulate_attempt`)."""
    limit = recipe.attempts_limit
    if shard is None:
        own, target = range(limit), recipe.episodes
    else:
        own, target = shard.attempts(recipe.episodes, limit), shard.quota(recipe.episodes)
    mine = set(own)
    done = {a: e for a, e in store.finished().items() if a in mine}

    def kept(a: int) -> bool:
        if done[a].skipped:
            return False
        return recipe.keep_failed or (recipe.dagger.active and recipe.dagger.label != "driver") or done[a].success

    def tried() -> list[StagedEpisode]:  # the attempts simulated to the end
        return [e for e in done.values() if not e.skipped]

    def selection() -> list[int] | None:
        sel = []
        for a in own:
            if a not in done:
                return None
            if kept(a):
                sel.append(a)
                if len(sel) == target:
                    return sel
        return sel  # every attempt is done and there are too few kept ones

    workers = n_workers(recipe)
    cameras = recipe.camera.active
    image_size = (recipe.camera.width, recipe.camera.height)
    dagger = recipe.dagger if recipe.dagger.active else None
    args = (str(store.directory), recipe.env, recipe.seed, float(recipe.expert_noise), dagger)
    plans = tuple(recipe.plans)
    video = None
    if cameras:
        from armdata.dataset.video import encoder_settings

        video = encoder_settings()
    pending: dict[cf.Future, int] = {}
    bar = _progress(target, min(target, sum(kept(a) for a in done)), progress)
    t0, n_new = time.monotonic(), 0
    n_skipped_before = sum(e.skipped for e in done.values())

    def needed(a: int) -> bool:  # could attempt `a` still be among the first `target` kept ones?
        ahead = sum(1 for b in done if b < a and kept(b)) + sum(1 for b in pending.values() if b < a)
        return ahead < target

    executor = make_executor(workers)
    try:
        while (sel := selection()) is None or len(sel) < target:
            candidates = (a for a in own if a not in done and a not in pending.values())
            for a in candidates:
                if len(pending) >= 2 * workers or not needed(a):
                    break
                pending[executor.submit(simulate_attempt, *args, a, cameras, image_size, recipe.fps, video,
                                        plans, controller_loader)] = a
            if not pending:
                ran = tried()
                n_ok = sum(e.success for e in ran)
                why = Counter(e.reason for e in ran if not e.success).most_common()
                who = "the driver" if recipe.dagger.active else "the expert"
                skipped = Counter(e.plan for e in done.values() if e.skipped)
                left_out = (f"; {sum(skipped.values())} attempts skipped as planned "
                            f"{', '.join(f'{p} x{n}' for p, n in skipped.most_common())}, not one of "
                            f"plans={recipe.plans}" if skipped else "")
                of = f" of shard {shard}" if shard else ""
                raise BuildError(
                    f"only {len(sel or [])} of the {target} episodes{of} asked for: {who} succeeded in {n_ok} of "
                    f"{len(ran)} attempts (max_attempts={limit}; failures: "
                    f"{', '.join(f'{r} x{n}' for r, n in why)}{left_out}). Raise --max_attempts, or pass "
                    "--keep_failed=true to keep failed episodes (marked as failed)")
            finished, _ = cf.wait(list(pending), return_when=cf.FIRST_COMPLETED)
            for f in finished:
                a = pending.pop(f)
                f.result()  # a worker's exception stops the build here
                done[a] = store.get(a)
                n_new += 1
                n_kept = min(target, sum(kept(b) for b in done))
                bar.update(n_kept - bar.n)
                ran = tried()
                n_ok = sum(e.success for e in ran)
                rate = f"expert success {n_ok / len(ran):.0%}" if ran else "no plan kept yet"
                skips = f", {len(done) - len(ran)} skipped by plan" if len(ran) < len(done) else ""
                bar.set_postfix_str(f"tried {len(done)}{skips}, {rate}", refresh=True)
    except BaseException:
        for f in pending:
            f.cancel()
        stop_executor(executor)
        raise
    finally:
        executor.shutdown(wait=True, cancel_futures=True)
        bar.close()
    if n_new and progress:
        dt = time.monotonic() - t0
        n_skip = sum(done[a].skipped for a in done) - n_skipped_before
        only = f" (and planned {n_skip} more, whose plans were not asked for)" if n_skip else ""
        unit = "attempts" if n_skip else "episodes"
        print(f"simulated {n_new - n_skip} episodes{only} in {dt:.1f} s ({n_new / dt:.2f} {unit}/s, {workers} workers)",
              file=sys.stderr)
    return [done[a] for a in sel]


# --- provenance ----------------------------------------------------------------------------------------------
def _git(*args: str) -> str | None:
    here = Path(__file__).resolve().parent
    try:
        r = subprocess.run(["git", *args], cwd=here, capture_output=True, text=True, timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip()


def provenance() -> dict:
    versions = {"python": platform.python_version()}
    for pkg in ("armdata", "lerobot", "mujoco", "numpy", "pyarrow", "datasets", "gymnasium", "draccus", "av",
                "torch"):
        with contextlib.suppress(importlib.metadata.PackageNotFoundError):
            versions[pkg] = importlib.metadata.version(pkg)
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {"git_commit": _git("rev-parse", "HEAD"), "git_dirty": None if status is None else bool(status),
            "versions": versions}


def dataset_card(recipe: RecipeConfig, episodes: list[StagedEpisode], attempts: int, successes: int,
                 report, names_out: list[str], shard: Shard | None = None) -> str:
    frames = sum(e.length for e in episodes)
    failed = sum(not e.success for e in episodes)
    cams = ", ".join(recipe.camera.active) or "none"
    driver = "the scripted expert" + (f" (DART noise {recipe.expert_noise})" if recipe.expert_noise else "")
    if recipe.dagger.active:
        dg = recipe.dagger
        acting = f" acting with {dg.acting}" if dg.acting else ""
        kind, labels = {
            "expert": ("DAgger", "the expert's answer in every state"
                       + ("" if dg.replan else " by the plan it made at reset")),
            "driver": ("self-imitation", "the executed command and only successful episodes are kept"),
            "teacher": ("DAgger with a policy teacher", f"the answer of policy `{dg.teacher_folder}`"
                        + (f" acting with {dg.teacher_acting}" if dg.teacher_acting else "") + " in every state"),
        }[dg.label]
        driver = (f"{kind}: policy `{dg.policy}`{acting} drives (the expert's command with chance {dg.expert_prob}); "
                  f"`command.bins` (and `action`, its joint targets) is {labels}; \"expert success\" below is the "
                  "driven episodes' success")
    dropped = ", ".join(report.dropped) or "none"
    robot, task = split_names(list(names_out))
    kinds = Counter(e.plan for e in episodes if e.plan)
    plans = (f"{', '.join(f'{p} {n}' for p, n in kinds.most_common())}"
             + (f" (only these kinds kept: `plans={recipe.plans}`)" if recipe.plans else "") if kinds else "")
    return f"""Scripted-expert demonstrations of the **{recipe.task}** task ("{episodes[0].task}") for a 6-joint \
arm simulated in MuJoCo, built by `armdata build` from a recipe.

| | |
|---|---|
| episodes | {len(episodes)} ({frames} frames at {recipe.fps} fps) |
{f"| shard | {shard.index} of {shard.count} (0-based) of the recipe's {recipe.episodes} episodes: join the shards with `armdata merge` |" + chr(10) if shard else ""}| expert success | {successes} of {attempts} attempts; {failed} failed episodes kept (`keep_failed={recipe.keep_failed}`) |
| driver | {driver} |
{f"| the expert's plans | {plans} |" + chr(10) if plans else ""}| cameras | {cams} |
| `observation.state` | {len(robot)} of the robot's own channels, cleaned and min-max normalised to [0, 1] (paper 3.1) |
| `observation.environment_state` | {len(task)} of the task's channels (object, obstacles, goal, targets, cue), likewise |
| dropped channels | {dropped} |
| recipe hash | `{recipe_hash(recipe)}` |

The layout follows LeRobot's conventions (format `{DATASET_FORMAT}`), so that stock LeRobot policies (ACT, Diffusion
Policy, ...) train on it with `lerobot-train` and normalise every input and target sanely:
- `action` (float32, 7): the joint position targets in rad that the recorded command reaches (LeRobot's arms record
  joint targets), then the gripper (0 open, 1 closed). The paper's discrete command (3.2.3) is kept exactly in
  `command.bins` (int64, one of K bins of target change per joint, gripper last), which armdata's Transformer-XL
  learns; the env plugin (`lerobot-eval --env.type=armdata`) quantises a continuous target to those bins as the
  scripted experts do.
- `observation.state` + `observation.environment_state`, joined, are the cleaned state vector in channel order.
- Normalisation (lerobot's MEAN_STD, MIN_MAX): every feature a stock policy reads or predicts is float32. In
  `meta/stats.json` the std of the two cleaned state features is floored at 0.05 (the per-episode stats keep the
  data's own): their values lie in [0, 1], so every MEAN_STD z-score, here and live, is within +-20. A channel
  constant in this dataset is exactly 0 after cleaning (live too): MEAN_STD maps it to 0, MIN_MAX to -1; a joint
  target that never moves is one exact value, normalised to 0 (MEAN_STD) or -1 (MIN_MAX).
- `sensors.raw` (raw readings, NaN = dropped) lies outside `observation.`, so no stock policy reads a NaN.

Per frame also: `sim.qpos` / `sim.qvel` / `sim.mocap_pos` (float64 on disk, for exact replay; LeRobot hands them out
as float32, so read the parquet files for replay), `command.joint_target` (servo targets after the executed
command), `next.reward`, `next.reward_terms`, `next.done`, `next.success`, the task string.
Each episode's row in `meta/episodes` also has `seed`, `attempt` and `expert_success`{
", and `expert_plan` (how the expert planned it at reset)" if plans else ""}.

```python
from lerobot.datasets import LeRobotDataset
ds = LeRobotDataset("{recipe.dataset_repo_id}", root="<this directory>")
ok = LeRobotDataset("{recipe.dataset_repo_id}", root="<this directory>", episode_filter=lambda ep: ep["expert_success"])
```

Provenance (full recipe, per-episode seeds, git commit, package versions, cleaning statistics, command bins) is in
`meta/armdata.json`; the cleaning transform for live observations is
`armdata.cleaning.CleaningStats.from_dict(meta["cleaning"]["stats"])` with `OnlineCleaner`. `meta/recipe.yaml`
rebuilds this dataset: `armdata build meta/recipe.yaml --root=<new dir>`. (A dataset recipe, not a LeRobot
"recipe", which is a chat template for language annotations.)
"""


# --- the build -----------------------------------------------------------------------------------------------
def behaviour_key(recipe: RecipeConfig) -> dict:
    """What decides the executed commands besides the env and seed (part of the staging key, so that a resumed
    build never mixes episodes of another noise level or driver); empty for the plain expert."""
    from armdata.dataset.recipe import policy_fingerprint

    out: dict = {}
    if recipe.expert_noise:
        out["expert_noise"] = float(recipe.expert_noise)
    if recipe.plans:  # a filtered build stages skip records where an unfiltered one has episodes
        out["plans"] = sorted(recipe.plans)
    if recipe.dagger.active:
        out["dagger"] = {"policy": policy_fingerprint(recipe.dagger.policy),
                         "expert_prob": float(recipe.dagger.expert_prob)}
        if not recipe.dagger.replan:
            out["dagger"]["replan"] = False
        if recipe.dagger.label != "expert":
            out["dagger"]["label"] = recipe.dagger.label
        if recipe.dagger.acting:
            out["dagger"]["acting"] = dict(sorted(recipe.dagger.acting.items()))
        if recipe.dagger.teacher_folder:
            out["dagger"]["teacher"] = policy_fingerprint(recipe.dagger.teacher_folder)
            out["dagger"]["teacher_acting"] = dict(sorted(recipe.dagger.teacher_acting.items()))
    return out


def check_dagger_policy(recipe: RecipeConfig, controller_loader: ControllerLoader | None = None) -> None:
    """The DAgger policy folder (and a teacher's) loads with `controller_loader`, takes its acting fields and reads
    this recipe's sensor channels; ConfigError naming what is wrong."""
    from armdata.envs import make_env

    dagger = recipe.dagger
    load = _require_loader(dagger, controller_loader)
    roles = [("policy", dagger.policy, "acting", dagger.acting)]
    if dagger.teacher_folder:
        roles.append(("teacher", dagger.teacher_folder, "teacher_acting", dagger.teacher_acting))
    env = make_env(recipe.env)
    try:
        for role, path, acting_name, acting in roles:
            try:
                ctrl = load(path, {})
            except Exception as e:  # noqa: BLE001 - reported as a recipe error, with the loader's reason
                raise ConfigError(f"dagger.{role}={path!r} is invalid: allowed a policy folder written by "
                                  f"`armdata pretrain` ({type(e).__name__}: {e})") from None
            if acting:  # (loaded again as it will act: the folder loads, so a ConfigError is its acting fields')
                try:
                    load(path, dict(acting))
                except ConfigError as e:
                    raise ConfigError(f"dagger.{acting_name}={acting!r} is invalid for {path!r}: {e}") from None
            try:
                ctrl.check_channels(env.unwrapped.sensor_names)
            except ValueError as e:
                raise ConfigError(f"dagger.{role}={path!r} is invalid for the recipe's {recipe.task} "
                                  f"environment: {e}") from None
    finally:
        env.close()


@contextlib.contextmanager
def exclusive_lock(lock_file: Path, busy: str, remove: bool = False):
    """Hold an exclusive, non-blocking flock on `lock_file` for the block (another process holding it: ConfigError
    `busy`); `remove`: delete the lock file afterwards."""
    lock_file.parent.mkdir(parents=True, exist_ok=True)
    fh = open(lock_file, "w")  # noqa: SIM115 - held for the whole block
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.close()
        raise ConfigError(busy) from None
    try:
        yield
    finally:
        fh.close()
        if remove:
            with contextlib.suppress(OSError):
                lock_file.unlink()


def _lock(partial: Path):
    return exclusive_lock(partial / "lock", f"root={str(partial.with_name(partial.name[:-8]))!r} is invalid: another "
                          f"build is writing it (lock {partial / 'lock'}); allowed: wait for it, or choose another "
                          "--root")


def build(recipe: RecipeConfig, *, progress: bool = True,
          controller_loader: ControllerLoader | None = None, shard: Shard | None = None) -> Path:
    """Build one recipe's dataset (or its `shard`: see `Shard`); returns its root. Idempotent: an up-to-date
    dataset is left as it is. `controller_loader`: loads a DAgger recipe's policy folders as controllers (needed
    only for those)."""
    if shard is not None:
        shard.check(recipe)
    state = output_state(recipe, shard)
    root = recipe.root_path
    if state == "up_to_date":
        print(f"{root}: up to date (recipe hash {recipe_hash(recipe)}"
              + (f", shard {shard}" if shard else "") + ")", file=sys.stderr)
        return root
    # the writer imports lerobot (and torch, ~4 s): do it while the workers simulate
    preload = threading.Thread(target=importlib.import_module, args=("armdata.dataset.writer",), daemon=True)
    preload.start()
    partial = staging_root(root)
    cameras = recipe.camera.active
    image_size = (recipe.camera.width, recipe.camera.height)
    if recipe.dagger.active:
        check_dagger_policy(recipe, controller_loader)
    key = simulation_key(draccus.encode(recipe.env), recipe.seed, cameras, image_size,
                         behaviour=behaviour_key(recipe))
    with _lock(partial):
        for stale in root.parent.glob(_tmp_prefix(root) + "*"):  # left by a killed build (we hold the lock)
            shutil.rmtree(stale, ignore_errors=True)
        store = EpisodeStore(partial / key)
        for stale in store.directory.glob(".tmp-ep-*"):
            shutil.rmtree(stale, ignore_errors=True)
        if progress:
            what = (f"shard {shard}: {shard.quota(recipe.episodes)} of the {recipe.episodes}" if shard
                    else f"{recipe.episodes}")
            print(f"building {root} ({what} {recipe.task} episodes, {n_workers(recipe)} workers)",
                  file=sys.stderr)
        episodes = simulate(recipe, store, progress=progress, controller_loader=controller_loader, shard=shard)
        preload.join()
        from armdata.dataset.validate import validate_dataset
        from armdata.dataset.writer import write_dataset

        done = store.finished()
        last = episodes[-1].attempt
        tried = [a for a in (range(last + 1) if shard is None else
                             shard.attempts(recipe.episodes, recipe.attempts_limit)) if a <= last]
        attempts = [done[a] for a in tried if not done[a].skipped]
        skipped = Counter(done[a].plan for a in tried if done[a].skipped)

        stats, report = fit_cleaning(recipe.cleaning, [e.arrays()["sensors"] for e in episodes],
                                     episodes[0].sensor_names)
        recipe_dict = recipe_to_dict(recipe)
        meta = {
            "format": DATASET_FORMAT,
            "task": recipe.task,
            "recipe": recipe_dict,
            "recipe_hash": recipe_hash(recipe),
            "simulation_key": key,
            **provenance(),
            "episodes": [{"episode_index": i, "attempt": e.attempt, "seed": e.seed, "success": e.success,
                          "length": e.length, **({"plan": e.plan} if e.plan else {}),
                          **({"reason": e.reason} if not e.success else {})}
                         for i, e in enumerate(episodes)],
            "attempts": {"total": len(attempts), "succeeded": sum(e.success for e in attempts),
                         "failure_reasons": dict(Counter(e.reason for e in attempts if not e.success)),
                         **({"skipped_plans": dict(skipped)} if skipped else {})},
            "features": dict(zip((OBS_STATE, OBS_ENV_STATE), split_names(stats.names_out)),
                             **{RAW_SENSORS: episodes[0].sensor_names}),
            "cleaning": {"config": dataclasses.asdict(recipe.cleaning), "stats": stats.to_dict(),
                         "report": report.to_dict()},
            "actions": CommandCodec(recipe.env.actions).to_dict(),
        }
        if shard is not None:  # which part of the recipe's dataset this is (armdata merge checks it)
            meta["shard"] = shard.to_dict(recipe.episodes)
        card = dataset_card(recipe, episodes, len(attempts), meta["attempts"]["succeeded"], report, stats.names_out,
                            shard)
        tmp = root.parent / f"{_tmp_prefix(root)}{os.getpid()}"
        root.parent.mkdir(parents=True, exist_ok=True)
        t0 = time.monotonic()
        try:
            write_dataset(tmp, episodes, stats, fps=recipe.fps, repo_id=recipe.dataset_repo_id,
                          robot_type=f"armdata_{recipe.env.sim.arm}", armdata_meta=meta, card=card)
            buf = io.StringIO()
            draccus.dump(recipe, buf)
            (tmp / "meta" / "recipe.yaml").write_text(buf.getvalue())
            problems = validate_dataset(tmp)
            if problems:
                raise BuildError("the written dataset failed validation:\n  " + "\n  ".join(problems))
            if state == "replace":
                old = root.parent / f"{_tmp_prefix(root)}{os.getpid()}.old"
                os.rename(root, old)
                os.rename(tmp, root)
                shutil.rmtree(old)
            else:
                if root.exists():
                    root.rmdir()  # an empty directory
                os.rename(tmp, root)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        if progress:
            frames = sum(e.length for e in episodes)
            print(f"wrote {root}: {len(episodes)} episodes, {frames} frames in {time.monotonic() - t0:.1f} s; "
                  f"expert success {meta['attempts']['succeeded']}/{len(attempts)}; "
                  f"{len(stats.names_out)}/{len(stats.names_in)} sensor channels kept", file=sys.stderr)
    shutil.rmtree(partial, ignore_errors=True)
    return root


def _shard_arg(args: list[str]) -> tuple[Shard | None, list[str]]:
    """`--shard=I/N` (or `--shard I/N`) out of the command line; the rest are recipe fields."""
    shard, rest, i = None, [], 0
    while i < len(args):
        a = args[i]
        if a == "--shard" or a.startswith("--shard="):
            if a == "--shard":
                if i + 1 >= len(args):
                    raise ConfigError("--shard needs a value: allowed I/N, shard I of N counted from 0, e.g. "
                                      "--shard=0/4")
                value, i = args[i + 1], i + 1
            else:
                value = a.split("=", 1)[1]
            if shard is not None:
                raise ConfigError(f"--shard={value!r} is invalid: --shard is given twice (first {shard})")
            shard = Shard.parse(value)
        else:
            rest.append(a)
        i += 1
    return shard, rest


def main(argv: list[str], controller_loader: ControllerLoader | None = None) -> int:
    """`armdata build`; `controller_loader` (given by `armdata.cli`) loads DAgger policy folders as controllers."""
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if argv else 2
    path, rest = argv[0], argv[1:]
    try:
        shard, rest = _shard_arg(rest)
        recipes = load_build_plan(path, rest)
        if shard is not None:
            root_given = any(a.lstrip("-").startswith("root=") for a in rest) and len(recipes) == 1
            recipes = [r if root_given else dataclasses.replace(r, root=shard_root(r, shard)) for r in recipes]
        for r in recipes:  # every output path is checked before the first simulation starts
            if shard is not None:
                shard.check(r)
            output_state(r, shard)
    except ConfigError as e:
        print(f"armdata build: error: {e}", file=sys.stderr)
        return 2
    try:
        for r in recipes:
            build(r, controller_loader=controller_loader, shard=shard)
    except ConfigError as e:
        print(f"armdata build: error: {e}", file=sys.stderr)
        return 2
    except BuildError as e:
        print(f"armdata build: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("\narmdata build: interrupted; finished episodes are kept - rerun the same command to resume",
              file=sys.stderr)
        return 130
    return 0

