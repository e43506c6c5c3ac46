"""`armdata eval POLICY_OR_BASELINE --task TASK`: a policy folder or a named baseline in closed loop on held-out
seeds, written as `DIR/eval_info.json` (lerobot-eval's layout plus our fields; docs/evaluation.md).

    armdata eval pretrained/grasp --task grasp --episodes 100
    armdata eval expert --task path_planning --episodes 20 --workers 2 --output out/eval/expert_pp
    armdata eval pretrained/path_planning --task path_planning --policy.shield=false --rerun out/pp.rrd

Every input is checked before the first episode, and a refused command writes nothing. The policy side comes in
through the `controller_loader` `armdata.cli` hands `main` (armdata never imports a policy package).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from armdata.config import EnvConfig
from armdata.constants import TASKS
from armdata.errors import ConfigError, check, check_choice
from armdata.eval.baselines import BASELINES, get_baseline
from armdata.eval.controller import ControllerLoader, FolderController
from armdata.eval.info import EVAL_INFO, eval_info, write_eval_info
from armdata.eval.loop import ClosedLoopResult, evaluate
from armdata.eval.seeds import HELD_OUT_SEED, held_out_seeds, known_training_seeds, training_seeds

PROG = "armdata eval"
REPO = Path(__file__).resolve().parents[2]
POLICY_FILES = ("config.json", "model.safetensors")
TRAINING_META = Path("training") / "dataset_meta.json"


def default_workers() -> int:
    return max(1, min(2, len(os.sched_getaffinity(0))))


USAGE = (f"{PROG} POLICY_OR_BASELINE --task TASK [--episodes 100] [--seed S] [--workers N]\n"
         f"{'':13}[--env.<field>=value ...] [--policy.<field>=value ...] [--output DIR] [--rerun FILE.rrd]")


def _parser() -> argparse.ArgumentParser:
    import textwrap

    baselines = "\n".join(f"  {b.name:<10} {b.summary}\n" + textwrap.fill(
        f"sees: {b.sees}", 110, initial_indent=" " * 13, subsequent_indent=" " * 13) for b in BASELINES.values())
    p = argparse.ArgumentParser(
        prog=PROG, usage=USAGE, formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Run a policy folder or a baseline in closed loop on held-out seeds and write DIR/eval_info.json\n"
                    "(lerobot-eval's per_episode/aggregated layout, plus a 95 % Wilson interval for success, failure\n"
                    "causes, episode lengths and decision time; docs/evaluation.md).",
        epilog=f"""overrides: --env.<field>=value sets any environment field; --policy.<field>=value an acting-only field
of a policy folder (e.g. --policy.shield=false: the policy alone).

baselines (registered in armdata/eval/baselines.py):
{baselines}

environment: a policy folder runs in the env its training data was recorded in (the recipe's `env` block kept in
FOLDER/training/dataset_meta.json); a baseline in the env of the task's dataset recipe (recipes/TASK.yaml), so
both see the same sensors. --env.<field>=value overrides any field (e.g. --env.task.delay_s=60).

held-out seeds: from --seed (default {HELD_OUT_SEED:,}) up; a policy folder skips every training seed it records,
a baseline every seed recorded by the folders under pretrained/ and the datasets under datasets/ (dataset seeds
are 32-bit hashes, so a few fall in that range).

decision time (paper 4.2): per step, from the raw observation handed to the controller to the command it returns
(rendering its cameras, cleaning, normalisation, features, model and postprocessing included), on one torch
thread per worker; reported as mean, std, p50 and p99 ms.""")
    p.add_argument("target", metavar="POLICY_OR_BASELINE",
                   help=f"a policy folder (armdata pretrain --output) or a baseline: {', '.join(BASELINES)}")
    p.add_argument("--task", required=True, help=f"the task: {', '.join(TASKS)} (a policy folder's must match)")
    p.add_argument("--episodes", type=int, default=100, help="episodes (default 100, the paper's test cases)")
    p.add_argument("--seed", type=int, default=HELD_OUT_SEED, help=f"first held-out seed (default {HELD_OUT_SEED})")
    p.add_argument("--workers", type=int, default=default_workers(),
                   help="worker processes the episodes are split over, each loading the controller once "
                        "(default min(2, cores)); the results do not depend on it")
    p.add_argument("--output", default=None, metavar="DIR",
                   help="output directory for eval_info.json (default out/eval/<name>_<task>); it must be new, "
                        "empty or a previous eval output")
    p.add_argument("--rerun", default=None, metavar="FILE.rrd",
                   help="also record every episode to a rerun file (with a policy's per-joint command "
                        "probabilities)")
    return p


@dataclass
class _EnvFile:
    """The env block of a recipe, parsed as recipes are (so `--env.<field>=value` errors name `env.<field>`)."""

    env: EnvConfig = field(default_factory=EnvConfig)


def parse_env(block: dict, overrides: list[str], source: str) -> EnvConfig:
    """EnvConfig from a recipe's `env` block plus `--env.<field>=value` overrides; ConfigError naming a bad one."""
    from armdata.config import rederived_env_block
    from armdata.dataset.recipe import parse_config

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "env.yaml"
        path.write_text(yaml.safe_dump({"env": rederived_env_block(block or {}, overrides)}))
        return parse_config(_EnvFile, path, list(overrides), source=source).env


def policy_task(folder: Path) -> str:
    """The task a policy folder was trained for, as its training/dataset_meta.json records it."""
    meta = json.loads((folder / TRAINING_META).read_text())
    task = (meta.get("task") or meta.get("armdata", {}).get("task")
            or ((meta.get("armdata", {}).get("recipe", {}).get("env") or {}).get("task") or {}).get("type"))
    if task not in TASKS:
        raise ConfigError(f"{str(folder)!r} records no known task in {TRAINING_META} (got {task!r}; the tasks are "
                          f"{', '.join(TASKS)})")
    return task


def check_output(out: Path) -> None:
    """ConfigError unless `out` is new, an empty directory, or a previous eval output (it holds eval_info.json)."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--output={str(out)!r} is invalid: it is a file; allowed a new or empty directory, or a "
                          f"previous eval output (holding {EVAL_INFO})")
    if out.is_dir() and not (out / EVAL_INFO).is_file():
        held = sorted(p.name for p in out.iterdir())
        if held:
            shown = ", ".join(held[:5]) + (f", ... ({len(held)} entries)" if len(held) > 5 else "")
            raise ConfigError(f"--output={str(out)!r} is invalid: it holds something else ({shown}); allowed a new "
                              f"or empty directory, or a previous eval output (holding {EVAL_INFO})")


def check_rerun(path: Path) -> None:
    if path.is_dir() or path.suffix != ".rrd":
        raise ConfigError(f"--rerun={str(path)!r} is invalid: allowed a file path ending in .rrd, e.g. out/eval.rrd")
    try:
        import armdata.viz.logger  # noqa: F401  (rerun-sdk is an optional extra)
    except ImportError as e:
        raise ConfigError(f"--rerun needs the viewer: {e}") from None


def trained_as(folder: Path, meta: dict) -> dict:
    """How a policy folder was trained, as eval_info.json records it (the report names its row from it): the
    config's policy type, and for a fine-tuned folder its `armdata finetune` init and method."""
    cfg = json.loads((folder / "config.json").read_text())
    out = {"type": cfg.get("type")}
    ft = meta.get("finetune")
    if ft:
        out |= {"init": ft.get("init"), "method": ft.get("method"), "env_steps": ft.get("env_steps")}
    return out


@dataclass
class EvalPlan:
    """Everything one `armdata eval` run needs, checked (`from_args`) before any episode runs."""

    name: str  # the baseline's name, or the policy folder's path
    kind: str  # "baseline" | "policy"
    task: str
    factory: object  # env -> Controller, picklable (a baseline's factory, a FolderController)
    env_config: EnvConfig
    env_overrides: list[str]
    seeds: list[int]
    seed_start: int
    held_out: str
    output: Path
    rerun: Path | None
    workers: int
    controller: dict  # what eval_info.json records about the controller

    @classmethod
    def from_args(cls, args: argparse.Namespace, rest: list[str],
                  controller_loader: ControllerLoader | None) -> EvalPlan:
        check_choice("--task", args.task, TASKS)
        check(args.episodes >= 1, "--episodes", args.episodes, "an integer >= 1")
        check(args.workers >= 1, "--workers", args.workers, "an integer >= 1")
        check(args.seed >= 0, "--seed", args.seed, "an integer >= 0")
        bad = [a for a in rest if not (a.startswith(("--env.", "--policy.")) and "=" in a)]
        if bad:
            raise ConfigError(f"unknown arguments {bad}: overrides are spelled --env.<field>=value (the environment) "
                              "or --policy.<field>=value (a policy folder's acting-only fields)")
        env_overrides = [a for a in rest if a.startswith("--env.")]
        acting = {a[len("--policy."):].split("=", 1)[0]: yaml.safe_load(a.split("=", 1)[1])
                  for a in rest if a.startswith("--policy.")}
        target, task = args.target, args.task
        if target in BASELINES:
            if acting:
                raise ConfigError(f"--policy.{next(iter(acting))} is invalid with the baseline {target!r}: "
                                  "--policy.<field> overrides apply to policy folders only")
            baseline = get_baseline(target)
            recipe = REPO / "recipes" / f"{task}.yaml"
            block = (yaml.safe_load(recipe.read_text()) or {}).get("env") if recipe.is_file() else None
            block = block or {"task": {"type": task}}
            env_config = parse_env(block, env_overrides, f"the env of {recipe.name}"
                                   + (" with the command-line overrides" if env_overrides else ""))
            exclude = known_training_seeds()
            held_out = (f"from {args.seed} up, skipping the {len(exclude)} seeds recorded by the policy folders "
                        "under pretrained/ and the datasets under datasets/")
            plan_kind, factory, name = "baseline", baseline.factory, target
            controller = {"kind": "baseline", "name": target, "sees": baseline.sees, "seeds": baseline.seeds}
            default_name = target
        else:
            folder = Path(target)
            if not folder.exists():
                raise ConfigError(f"POLICY_OR_BASELINE={target!r} is invalid: it is neither a baseline (choose one "
                                  f"of {', '.join(map(repr, BASELINES))}) nor an existing policy folder")
            missing = [f for f in (*POLICY_FILES, str(TRAINING_META)) if not (folder / f).is_file()]
            if not folder.is_dir() or missing:
                raise ConfigError(f"POLICY_OR_BASELINE={target!r} is not a policy folder: it lacks "
                                  f"{', '.join(missing) if folder.is_dir() else 'everything (it is a file)'}; give "
                                  "a folder written by `armdata pretrain --output` (config.json, model.safetensors, "
                                  f"{TRAINING_META}) or a baseline: {', '.join(map(repr, BASELINES))}")
            trained = policy_task(folder)
            if trained != task:
                raise ConfigError(f"--task={task!r} is invalid for {target!r}: that policy was trained for task "
                                  f"{trained!r} (its {TRAINING_META}); evaluate it with --task {trained}")
            if controller_loader is None:
                raise ConfigError(f"{target!r} is a policy folder, but no controller loader was given to load it: "
                                  "run `armdata eval` (its command line wires the policy package in), or pass "
                                  "controller_loader=")
            meta = json.loads((folder / TRAINING_META).read_text())
            block = (meta.get("armdata", {}).get("recipe", {}).get("env") or {"task": {"type": task}})
            env_config = parse_env(block, env_overrides, f"the env of {target}'s training data"
                                   + (" with the command-line overrides" if env_overrides else ""))
            exclude = training_seeds(folder)
            held_out = (f"from {args.seed} up, skipping the {len(exclude)} training seeds recorded in "
                        f"{folder / TRAINING_META}")
            plan_kind, factory, name = "policy", FolderController(controller_loader, str(folder), acting), str(folder)
            controller = {"kind": "policy", "name": str(folder), "acting": acting,
                          "trained": trained_as(folder, meta)}
            default_name = folder.resolve().name
        if env_config.task.name != task:
            raise ConfigError(f"--env.task.type={env_config.task.name!r} is invalid with --task={task!r}: the "
                              "environment's task must be the evaluated one")
        output = Path(args.output) if args.output else Path("out") / "eval" / f"{default_name}_{task}"
        check_output(output)
        rerun = Path(args.rerun) if args.rerun else None
        if rerun is not None:
            check_rerun(rerun)
        seeds = held_out_seeds(args.episodes, args.seed, exclude)
        return cls(name, plan_kind, task, factory, env_config, env_overrides, seeds, args.seed, held_out, output,
                   rerun, args.workers, controller)

    def check_controller(self) -> None:
        """Load the controller once here and check it reads the environment's sensor channels (a policy trained on
        another observation layout is refused, naming both), before any episode."""
        from armdata.envs import make_env

        env = make_env(self.env_config)
        try:
            try:
                ctrl = self.factory(env)
            except ConfigError:
                raise
            except Exception as e:  # noqa: BLE001 - a broken folder: say which, and why
                raise ConfigError(f"{self.name!r} could not be loaded as a controller: {type(e).__name__}: {e}") \
                    from e
            try:
                ctrl.check_channels(list(env.unwrapped.sensor_names))
            except ValueError as e:
                raise ConfigError(f"{self.name!r} does not read the {self.task} environment's observation layout: "
                                  f"{e}") from None
            if self.kind == "policy":
                self.controller["sees"] = (f"the observation's {len(env.unwrapped.sensor_names)} raw sensor "
                                           "channels" + (f" and cameras {list(ctrl.cameras)}" if ctrl.cameras else ""))
        finally:
            env.close()

    def run(self, progress: bool = True) -> ClosedLoopResult:
        return evaluate(self.factory, self.env_config, self.seeds, progress=progress, workers=self.workers,
                        threads=1, record=self.rerun is not None)

    def write(self, res: ClosedLoopResult, argv: list[str]) -> Path:
        """The rerun recording (if asked), then eval_info.json, each written atomically."""
        import draccus

        if self.rerun is not None:
            self.record_rerun(res)
        run = {"command": ["armdata", "eval", *argv], "episodes": len(self.seeds), "workers": self.workers,
               "rerun": str(self.rerun) if self.rerun else None,
               "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        info = eval_info(res, controller=self.controller, seed_start=self.seed_start, held_out=self.held_out,
                         env_overrides=self.env_overrides, env=draccus.encode(self.env_config), run=run)
        return write_eval_info(self.output, info)

    def record_rerun(self, res: ClosedLoopResult) -> Path:
        from armdata.viz.episode import EpisodeData
        from armdata.viz.logger import Recording
        from armdata.viz.scene import ArmScene

        with Recording(ArmScene(self.env_config), save=self.rerun, app_id=f"armdata_eval_{self.task}") as rec:
            for i, e in enumerate(res.episodes):
                outputs = {e.output[0]: e.output[1]} if e.output is not None else {}
                status = "success" if e.success else f"failed: {e.failure}"
                rec.log_episode(EpisodeData.from_rollout(
                    e.rollout, fps=self.env_config.sim.control_hz, **outputs,
                    description=f"episode {i} (seed {e.seed}), {Path(self.name).name}: {status}"), f"episode_{i}")
        return self.rerun


def main(argv: list[str], controller_loader: ControllerLoader | None = None) -> int:
    """`armdata eval`; `controller_loader` (given by `armdata.cli`) loads policy folders as controllers."""
    try:
        args, rest = _parser().parse_known_args(argv)
    except SystemExit as e:  # --help (0) or a usage error (2), already printed by argparse
        return int(e.code or 0)
    try:
        plan = EvalPlan.from_args(args, rest, controller_loader)
        plan.check_controller()
    except ConfigError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    print(f"{PROG}: {plan.name} on {plan.task}, {len(plan.seeds)} episodes from seed {plan.seeds[0]}, "
          f"{plan.workers} worker(s)", file=sys.stderr)
    try:
        res = plan.run(progress=True)
    except KeyboardInterrupt:
        print(f"\n{PROG}: interrupted; nothing written", file=sys.stderr)
        return 130
    path = plan.write(res, argv)
    info = json.loads(path.read_text())
    lo, hi = info["success"]["ci95"]
    dt = info["decision_time"]
    print(res.summary())
    print(f"success 95 % interval (Wilson): {100 * lo:.1f}-{100 * hi:.1f} %; decision time mean {dt['mean']:.3f} "
          f"ms, p50 {dt['p50']:.3f}, p99 {dt['p99']:.3f} (torch threads: {dt['torch_threads']})")
    print(f"wrote {path}" + (f" and {plan.rerun}" if plan.rerun else ""))
    return 0
