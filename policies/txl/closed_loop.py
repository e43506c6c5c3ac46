"""Closed-loop evaluation: a policy folder alone drives the simulator from raw sensor readings.

    python -m policies.txl.closed_loop --policy=out/policy_grasp --episodes=50
    python -m policies.txl.closed_loop --policy=out/policy_dr --episodes=20 --env.task.delay_s=90
    python -m policies.txl.closed_loop --policy=out/policy_pp --episodes=20 --agreement --expert_steps=20
    python -m policies.txl.closed_loop --policy=out/policy_pp --episodes=200 --policy.shield=true
    python -m policies.txl.closed_loop --policy=out/pp1 --policy=out/pp0 --policy=out/pp2 --episodes=200   # an ensemble

Diagnostics for imitation: `--agreement` also runs the task's scripted expert beside the policy and reports, per
joint, how often the policy's command equals the expert's answer in the states the *policy* reached (on-policy,
unlike the teacher-forced validation loss); `--expert_steps=K` lets the expert act for the first K steps (the
policy sees every observation, so its memory fills) and hands over: success that rises with K says the policy
can finish what it could not start; `--by_plan` has the expert tell how it would plan each scene (it never acts)
and breaks the success rate down by that (PathPlanning: "cartesian", "detour", "rrt", ...): which kinds of scene
the policy has not learnt. Several `--policy` folders act as one ensemble (`EnsembleController`).

The environment defaults to the one the policy's training dataset was recorded in (its recipe's `env` block, kept
in <policy>/training/dataset_meta.json); `--env.<field>=value` overrides any field. Seeds are held out: they start
at `--seed` (default 1_000_000) and skip every seed recorded in the training dataset's episodes.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from armdata.constants import OBS_SENSORS, OBS_STATE

HELD_OUT_SEED = 1_000_000


class TXLController:
    """raw sensor vector (D_raw,) (and, for a policy with cameras, their frames) -> command (A,) int64, through the
    folder's preprocessor, policy, postprocessor."""

    def __init__(self, policy_dir: str | Path, device: str = "cpu", overrides: dict | None = None):
        """`overrides`: acting-only config fields (ACTING_FIELDS, e.g. {"shield": True}) set on the loaded policy."""
        from policies.txl.folder import load_policy_folder
        from policies.txl.processor_txl import CleanSensorsProcessorStep

        self.policy, self.pre, self.post = load_policy_folder(Path(policy_dir), device=device)
        if overrides:
            self.policy.config = acting_config(self.policy.config, overrides, self.post)
        clean = [s for s in self.pre.steps if isinstance(s, CleanSensorsProcessorStep)]
        stats = clean[0].stats if clean else None
        self.sensor_names = list(stats.names_in) if stats is not None else None
        cfg = self.policy.config
        self.cameras: list[str] = list(cfg.cameras)  # render these every step and pass them to __call__
        self.image_size = (cfg.image_shape[2], cfg.image_shape[1]) if cfg.cameras else None  # (width, height)

    def check_channels(self, names: list[str]) -> None:
        """ValueError unless an environment's sensor channels `names` are the ones the policy was trained on."""
        if self.sensor_names is not None and list(names) != self.sensor_names:
            raise ValueError(f"the policy was trained on sensor channels {self.sensor_names}, the environment has "
                             f"{list(names)}")

    def reset(self) -> None:
        self.policy.reset()
        self.pre.reset()

    def render(self, env) -> dict[str, np.ndarray] | None:
        """The frames this policy sees, rendered from `env` now (None for a state-only policy)."""
        if not self.cameras:
            return None
        return {c: env.unwrapped.render_camera(c, *self.image_size) for c in self.cameras}

    def __call__(self, raw: np.ndarray, frames: dict[str, np.ndarray] | None = None) -> np.ndarray:
        """`frames`: camera -> (h, w, 3) uint8 image (`render`), for a policy with cameras."""
        action = self.post(self.policy.select_action(self.pre(self.observation(raw, frames))))
        return action[0].numpy()

    def observation(self, raw: np.ndarray, frames: dict[str, np.ndarray] | None = None) -> dict:
        """The raw batch the preprocessor takes: the sensor vector and, for a policy with cameras, its frames."""
        import torch

        obs = {OBS_SENSORS: torch.as_tensor(np.asarray(raw, dtype=np.float32))}
        if self.cameras:
            missing = [c for c in self.cameras if frames is None or c not in frames]
            if missing:
                raise ValueError(f"this policy sees cameras {self.cameras}: pass their frames (missing {missing})")
            for key, c in zip(self.policy.config.image_keys, self.cameras):
                # LeRobot's image convention: float (3, h, w) in [0, 1]
                obs[key] = torch.from_numpy(np.ascontiguousarray(frames[c].transpose(2, 0, 1))).float() / 255.0
        return obs


class EnsembleController:
    """Several policy folders of one task acting as one controller (the `TXLController` interface).

    Each step every member cleans the raw readings with its own preprocessor and scores the step as its
    `select_action` would (`TXLPolicy.step_scores`: its memory, its chunk ensemble); the command is the per-head
    argmax of the mean over members of each head's probabilities, through the first member's shield when it acts
    with one (`TXLPolicy.commands_from`) and its postprocessor. Members must read the same sensor channels and
    cameras, and share the command bins and a factorised head (else a ConfigError naming the folder). Why: the
    closed loop's failures differ between training seeds more than their success rates do."""

    def __init__(self, policy_dirs: list[str | Path], device: str = "cpu", overrides: dict | None = None):
        from armdata.errors import ConfigError

        if len(policy_dirs) < 2:
            raise ConfigError(f"an ensemble needs at least 2 policy folders, got {len(policy_dirs)}")
        self.members = [TXLController(d, device=device, overrides=overrides) for d in policy_dirs]
        first, cfg0 = self.members[0], self.members[0].policy.config
        for d, m in zip(policy_dirs, self.members):
            cfg = m.policy.config
            if cfg.action_head != "factorised":
                raise ConfigError(f"{d}: an ensemble averages per-head probabilities, so it needs "
                                  f"action_head='factorised', not {cfg.action_head!r}")
            for what, mine, ref in [("sensor channels", m.sensor_names, first.sensor_names),
                                    ("cameras", (m.cameras, m.image_size), (first.cameras, first.image_size)),
                                    ("command heads (action_nvec)", list(cfg.action_nvec), list(cfg0.action_nvec)),
                                    ("command bins (command_deltas)", list(cfg.command_deltas),
                                     list(cfg0.command_deltas))]:
                if mine != ref:
                    raise ConfigError(f"{d} does not fit the ensemble: its {what} are {mine}, those of "
                                      f"{policy_dirs[0]} {ref}")
        self.policy = first.policy  # (its config: the ensemble's cameras, shield and command heads)
        self.cameras, self.image_size, self.sensor_names = first.cameras, first.image_size, first.sensor_names

    def check_channels(self, names: list[str]) -> None:
        self.members[0].check_channels(names)

    def reset(self) -> None:
        for m in self.members:
            m.reset()

    def render(self, env) -> dict[str, np.ndarray] | None:
        return self.members[0].render(env)

    def __call__(self, raw: np.ndarray, frames: dict[str, np.ndarray] | None = None) -> np.ndarray:
        import torch

        from policies.txl.modeling_txl import head_log_probs

        nvec = self.policy.config.action_nvec
        obs = self.members[0].observation(raw, frames)  # the members read the same channels and cameras
        probs, states = [], None
        for m in self.members:
            batch = m.pre(dict(obs))
            states = batch[OBS_STATE] if states is None else states  # the first member's, for its shield
            probs.append(head_log_probs(m.policy.step_scores(batch), nvec).exp())  # (1, C)
        mean = torch.stack(probs).mean(0).clamp_min(1e-30).log()  # (1, C) log of the members' mean probabilities
        return self.members[0].post(self.policy.commands_from(states, mean))[0].numpy()


def acting_config(cfg, overrides: dict, post=None):
    """A copy of TXLConfig `cfg` with acting-only fields changed (checked like any config). A folder saved before
    the config kept its command deltas gets them from its postprocessor's codec (`post`)."""
    import dataclasses

    from armdata.errors import ConfigError
    from policies.txl.configuration_txl import ACTING_FIELDS
    from policies.txl.processor_txl import CommandBinsProcessorStep

    bad = sorted(set(overrides) - set(ACTING_FIELDS))
    if bad:
        raise ConfigError(f"policy fields {bad} are invalid here: allowed {list(ACTING_FIELDS)} (the others are "
                          "the trained model's)")
    changes = dict(overrides)
    if not cfg.command_deltas and post is not None:
        codecs = [s.codec for s in post.steps if isinstance(s, CommandBinsProcessorStep) and s.codec]
        if codecs:
            changes["command_deltas"] = [float(x) for x in codecs[0]["deltas"]]
    new = dataclasses.replace(cfg, **changes)
    if new.shield:
        new.check_shield()
    if new.mirror:
        new.check_mirror()
    return new


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    steps: int
    reason: str
    agreement: list[float] | None = None  # per joint: policy command == expert's answer, over the steps
    plan: str = ""  # with by_plan: how the task's expert planned this scene (its `method`)


@dataclass
class ClosedLoopResult:
    task: str
    episodes: list[EpisodeResult] = field(default_factory=list)
    seconds: float = 0.0
    decision_ms: float = 0.0  # median wall time of one controller call (preprocess + policy + postprocess)

    @property
    def success_rate(self) -> float:
        return float(np.mean([e.success for e in self.episodes])) if self.episodes else float("nan")

    def summary(self) -> str:
        n, k = len(self.episodes), sum(e.success for e in self.episodes)
        reasons: dict[str, int] = {}
        for e in self.episodes:
            if not e.success:
                reasons[e.reason or "timeout"] = reasons.get(e.reason or "timeout", 0) + 1
        fails = ", ".join(f"{r}: {c}" for r, c in sorted(reasons.items(), key=lambda x: -x[1]))
        out = (f"{self.task}: {k}/{n} successful ({100 * k / max(n, 1):.1f} %), mean length "
               f"{np.mean([e.steps for e in self.episodes]):.0f} steps, decision {self.decision_ms:.2f} ms median, "
               f"{self.seconds:.0f} s" + (f"; failures: {fails}" if fails else ""))
        plans: dict[str, list[int]] = {}
        for e in self.episodes:
            if e.plan:
                plans.setdefault(e.plan, [0, 0])
                plans[e.plan][0] += e.success
                plans[e.plan][1] += 1
        if plans:
            out += "\nsuccess by the expert's plan: " + ", ".join(
                f"{m} {k}/{n} ({100 * k / n:.0f} %)" for m, (k, n) in sorted(plans.items(), key=lambda x: -x[1][1]))
        agree = self.agreement
        if agree is not None:
            out += "\non-policy agreement with the expert, per joint: " + " ".join(f"{a:.2f}" for a in agree)
        return out

    @property
    def agreement(self) -> list[float] | None:
        """Per-joint agreement over all steps of all episodes (None when not measured)."""
        per = [(e.agreement, e.steps) for e in self.episodes if e.agreement is not None]
        if not per:
            return None
        return np.average([a for a, _ in per], axis=0, weights=[n for _, n in per]).tolist()


def policy_env_config(policy_dir: str | Path, overrides: list[str] | None = None):
    """The EnvConfig of the policy's training dataset (from its recipe), with `--field=value` overrides."""
    import tempfile

    import draccus

    from armdata.config import EnvConfig

    meta_file = Path(policy_dir) / "training" / "dataset_meta.json"
    env = {}
    if meta_file.is_file():
        env = json.loads(meta_file.read_text()).get("armdata", {}).get("recipe", {}).get("env", {}) or {}
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        json.dump(env, f)
    with draccus.config_type("json"):
        return draccus.parse(EnvConfig, config_path=f.name, args=list(overrides or []))


def training_seeds(policy_dir: str | Path | list) -> set[int]:
    """Episode seeds of every training dataset, as the folder records them (`seeds`, written by pretraining); for a
    folder from before that record, its first dataset's recipe episodes and the datasets' meta/episodes where
    they are still there. Of every folder's, for a list."""
    from policies.txl.data import episode_seeds

    if isinstance(policy_dir, (list, tuple)):
        return set().union(*[training_seeds(d) for d in policy_dir])
    meta_file = Path(policy_dir) / "training" / "dataset_meta.json"
    if not meta_file.is_file():
        return set()
    meta = json.loads(meta_file.read_text())
    if "seeds" in meta:
        return {int(s) for s in meta["seeds"]}
    seeds: set[int] = {int(e["seed"]) for e in meta.get("armdata", {}).get("episodes", []) if "seed" in e}
    return seeds | set(episode_seeds(meta.get("datasets", [])))


def held_out_seeds(n: int, start: int = HELD_OUT_SEED, exclude: set[int] | None = None) -> list[int]:
    exclude = exclude or set()
    out, s = [], start
    while len(out) < n:
        if s not in exclude:
            out.append(s)
        s += 1
    return out


def evaluate_closed_loop(policy_dir: str | Path | list, env_config=None, seeds: list[int] | None = None,
                         episodes: int = 20, progress: bool = False, threads: int = 1, agreement: bool = False,
                         expert_steps: int = 0, by_plan: bool = False, policy_overrides: dict | None = None
                         ) -> ClosedLoopResult:
    """Run the policy folder in its task's environment on held-out seeds; success = the env's `is_success`.
    A list of several folders acts as one `EnsembleController` (the first folder's environment; the seeds of
    every member's training data are held out).

    One decision is tiny: it runs on `threads` torch threads (1: no thread hand-offs, no contention).
    `agreement`: also ask the task's expert what it would command in every state reached (per-joint agreement);
    `expert_steps`: the expert acts for the first K steps, the policy after (it sees every observation);
    `by_plan`: record how the expert planned each scene (`EpisodeResult.plan`; experts without a `method`: "");
    `policy_overrides`: acting-only policy fields (`ACTING_FIELDS`), e.g. {"shield": True}."""
    if not (isinstance(expert_steps, int) and expert_steps >= 0):
        raise ValueError(f"expert_steps={expert_steps!r} is invalid: an integer >= 0")
    import torch

    from armdata.envs import make_env

    prev_threads = torch.get_num_threads()
    torch.set_num_threads(threads)

    dirs = list(policy_dir) if isinstance(policy_dir, (list, tuple)) else [policy_dir]
    env_config = env_config or policy_env_config(dirs[0])
    seeds = seeds if seeds is not None else held_out_seeds(episodes, exclude=training_seeds(dirs))
    ctrl = (EnsembleController(dirs, overrides=policy_overrides) if len(dirs) > 1
            else TXLController(dirs[0], overrides=policy_overrides))
    env = make_env(env_config)
    expert = None
    if agreement or expert_steps or by_plan:
        from armdata.experts import make_expert

        expert = make_expert(env)
    ctrl.check_channels(env.unwrapped.sensor_names)
    res = ClosedLoopResult(task=env_config.task.name)
    times: list[float] = []
    t_start = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(seeds), desc=f"closed loop {res.task}", unit="ep", file=sys.stderr)
    try:
        for seed in seeds:
            obs, info = env.reset(seed=seed)
            ctrl.reset()
            if expert is not None and (agreement or expert_steps):
                expert.reset()
            elif expert is not None:  # by_plan alone: only the kind of plan, the expert never acts
                expert.plan_kind()
            plan = str(getattr(expert, "method", "")) if by_plan else ""
            steps, terminated, truncated = 0, False, False
            same = []
            while not (terminated or truncated):
                t0 = time.perf_counter()
                action = ctrl(obs, ctrl.render(env))  # (rendering counts: it is part of the decision)
                times.append(time.perf_counter() - t0)
                if expert is not None and (agreement or steps < expert_steps):
                    answer = expert.act()  # (feedback experts read the env's current command: ask every step)
                    same.append(action[:-1] == answer[:-1])
                    if steps < expert_steps:
                        action = answer
                obs, _, terminated, truncated, info = env.step(action)
                steps += 1
            res.episodes.append(EpisodeResult(seed, bool(info.get("is_success")), steps,
                                              "" if info.get("is_success") else str(info.get("reason", "")),
                                              np.mean(same, axis=0).tolist() if agreement else None, plan))
            if bar is not None:
                bar.update(1)
                bar.set_postfix(success=f"{res.success_rate:.0%}")
    finally:
        env.close()
        torch.set_num_threads(prev_threads)
        if bar is not None:
            bar.close()
    res.seconds = time.perf_counter() - t_start
    res.decision_ms = float(np.median(times) * 1e3) if times else 0.0
    return res


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m policies.txl.closed_loop", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", required=True, action="append",
                    help="policy folder (armdata pretrain --output); repeat it to act as an ensemble of folders")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=HELD_OUT_SEED, help="first held-out seed")
    ap.add_argument("--json", default=None, help="also write the per-episode results here")
    ap.add_argument("--agreement", action="store_true", help="report per-joint agreement with the task's expert")
    ap.add_argument("--expert_steps", type=int, default=0, help="the expert acts for the first K steps")
    ap.add_argument("--by_plan", action="store_true", help="success rate by how the task's expert plans each scene")
    args, rest = ap.parse_known_args(argv)
    from policies.txl.configuration_txl import ACTING_FIELDS

    bad = [a for a in rest if not (a.startswith("--env.") or a.startswith("--policy.")) or "=" not in a]
    if bad:
        ap.error(f"unknown arguments {bad} (overrides are spelled --env.<field>=value, or --policy.<field>=value "
                 f"for the acting-only fields {list(ACTING_FIELDS)})")
    import yaml

    policy_overrides = {a[len("--policy."):].split("=", 1)[0]: yaml.safe_load(a.split("=", 1)[1])
                        for a in rest if a.startswith("--policy.")}
    env_overrides = [a for a in rest if a.startswith("--env.")]
    env_cfg = policy_env_config(args.policy[0], [a.replace("--env.", "--", 1) for a in env_overrides])
    seeds = held_out_seeds(args.episodes, args.seed, training_seeds(args.policy))
    if args.expert_steps < 0:
        ap.error(f"--expert_steps={args.expert_steps} is invalid: an integer >= 0")
    from armdata.errors import ConfigError

    try:  # (a bad --policy. override fails when the folder is loaded, before any episode)
        res = evaluate_closed_loop(args.policy, env_cfg, seeds, progress=True, agreement=args.agreement,
                                   expert_steps=args.expert_steps, by_plan=args.by_plan,
                                   policy_overrides=policy_overrides)
    except ConfigError as e:
        ap.error(str(e))
    print(res.summary())
    if args.json:
        # how it was run, too, so that a recorded figure can be rerun exactly (test_pretrained_folders.py)
        Path(args.json).write_text(json.dumps({"task": res.task, "success_rate": res.success_rate,
                                               "decision_ms": res.decision_ms, "seconds": res.seconds,
                                               "policies": args.policy, "seed": args.seed,
                                               "policy_overrides": policy_overrides, "env_overrides": env_overrides,
                                               "expert_steps": args.expert_steps, "agreement": res.agreement,
                                               "episodes": [e.__dict__ for e in res.episodes]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
