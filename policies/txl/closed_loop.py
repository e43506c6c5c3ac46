"""Closed-loop evaluation of Transformer-XL policy folders: the command line that wires `policies.txl.controller`
into the shared loop (`armdata.eval`), where a folder alone drives the simulator from raw sensor readings.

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
from pathlib import Path

from armdata.eval import (
    HELD_OUT_SEED,
    ClosedLoopResult,
    EpisodeResult,
    evaluate,
    held_out_seeds,
    policy_env_config,
    training_seeds,
)
from policies.txl.controller import EnsembleController, TXLController, acting_config

__all__ = ["HELD_OUT_SEED", "ClosedLoopResult", "EnsembleController", "EpisodeResult", "TXLController",
           "acting_config", "evaluate_closed_loop", "held_out_seeds", "main", "policy_env_config",
           "training_seeds"]


def evaluate_closed_loop(policy_dir: str | Path | list, env_config=None, seeds: list[int] | None = None,
                         episodes: int = 20, progress: bool = False, threads: int = 1, agreement: bool = False,
                         expert_steps: int = 0, by_plan: bool = False, policy_overrides: dict | None = None
                         ) -> ClosedLoopResult:
    """Run the policy folder in its task's environment on held-out seeds (`armdata.eval.evaluate`); success = the
    env's `is_success`. A list of several folders acts as one `EnsembleController` (the first folder's
    environment; the seeds of every member's training data are held out).

    One decision is tiny: it runs on `threads` torch threads (1: no thread hand-offs, no contention).
    `agreement`, `expert_steps`, `by_plan`: the loop's expert diagnostics (`armdata.eval.loop`);
    `policy_overrides`: acting-only policy fields (`ACTING_FIELDS`), e.g. {"shield": True}."""
    if not (isinstance(expert_steps, int) and expert_steps >= 0):
        raise ValueError(f"expert_steps={expert_steps!r} is invalid: an integer >= 0")
    import torch

    prev_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        dirs = list(policy_dir) if isinstance(policy_dir, (list, tuple)) else [policy_dir]
        env_config = env_config or policy_env_config(dirs[0])
        seeds = seeds if seeds is not None else held_out_seeds(episodes, exclude=training_seeds(dirs))
        ctrl = (EnsembleController(dirs, overrides=policy_overrides) if len(dirs) > 1
                else TXLController(dirs[0], overrides=policy_overrides))
        return evaluate(ctrl, env_config, seeds, progress=progress, agreement=agreement,
                        expert_steps=expert_steps, by_plan=by_plan)
    finally:
        torch.set_num_threads(prev_threads)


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
        Path(args.json).write_text(json.dumps(res.record(
            policies=args.policy, seed=args.seed, policy_overrides=policy_overrides, env_overrides=env_overrides,
            expert_steps=args.expert_steps), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
