"""The self-imitation baseline (`armdata finetune RECIPE --method=self_imitation`): the cheap bar RL must beat.

The pretrained policy acts alone (its own command, no exploration) in the same actor processes, on the same
training seeds and env-step budget as a DQN run; its successful episodes become a dataset of its own states and
commands, and the pretrained network is fine-tuned on them with its pretraining loss (cross-entropy, segment
recurrence: `policies.txl.train.run_epoch`). At every evaluation point the network is trained afresh from the
pretrained weights on all the successes so far (`self_imitation_epochs` epochs at `self_imitation_lr`), then
evaluated on the held-out seeds through the same loop, so its curve is success against the env steps it used.
The output is a Transformer-XL folder (type "txl") like the pretrained one.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from policies.dqn.train import (
    ACTOR_DIR,
    TRAINING_DIR,
    FinetuneConfig,
    Interval,
    Setup,
    format_record,
    plot_curves,
    training_meta,
)


def imitate(txl_dir: str, episodes: list, cfg: FinetuneConfig):
    """The pretrained TXLPolicy of `txl_dir`, fine-tuned by cross-entropy on `episodes` (data.Episode)."""
    import torch

    from policies.txl.modeling_txl import TXLPolicy
    from policies.txl.train import run_epoch

    policy = TXLPolicy.from_pretrained(txl_dir)
    if not episodes:
        return policy.eval()
    torch.manual_seed(cfg.seed)
    opt = torch.optim.Adam(policy.parameters(), lr=cfg.self_imitation_lr)
    rng = np.random.default_rng(cfg.seed)
    for epoch in range(cfg.self_imitation_epochs):
        run_epoch(policy, episodes, lanes=min(16, len(episodes)), seg_len=32, optimizer=opt, grad_clip=1.0,
                  order=rng.permutation(len(episodes)), epoch=epoch)
    return policy.eval()


def evaluate_txl(policy, pre, post, setup: Setup, scratch: Path) -> dict:
    """Held-out success of a TXLPolicy acting alone (no shield), through a folder written to `scratch`."""
    from armdata.eval.info import wilson_interval
    from armdata.eval.loop import evaluate
    from policies.dqn.folder import write_atomically
    from policies.txl.controller import TXLController
    from policies.txl.folder import save_policy_folder

    write_atomically(scratch, lambda tmp: save_policy_folder(tmp, policy, pre, post))
    ctrl = TXLController(scratch, overrides={"shield": False})
    res = evaluate(ctrl, setup.env, setup.eval_seeds)
    k, n = sum(e.success for e in res.episodes), len(res.episodes)
    lo, hi = wilson_interval(k, n)
    return {"success": k / n, "successes": k, "eval_episodes": n, "success_ci": [lo, hi],
            "eval_return": float(np.mean([e.sum_reward for e in res.episodes])), "decision_ms": res.decision_ms,
            "eval_seconds": res.seconds}


def self_imitation(cfg: FinetuneConfig) -> list[dict]:
    import draccus
    import torch
    from tqdm import tqdm

    from policies.dqn.actors import ActorPool, ActorSpec, Exploration
    from policies.dqn.folder import grow_from_txl, save_folder, write_atomically
    from policies.txl.data import Episode
    from policies.txl.folder import save_policy_folder

    torch.set_num_threads(cfg.threads)
    out = Path(cfg.output)
    setup = Setup.of(cfg)
    actor, pre, post = grow_from_txl(cfg.policy, "pretrained", cfg.seed)  # acts exactly as the pretrained folder
    (out / TRAINING_DIR).mkdir(parents=True, exist_ok=True)
    save_folder(out / ACTOR_DIR, actor, pre, post)
    spec = ActorSpec(policy_dir=str(out / ACTOR_DIR), env=setup.env, gamma=cfg.gamma, n_step=cfg.n_step,
                     lanes=cfg.lanes, seed=cfg.seed, exclude_seeds=tuple(setup.exclude))
    history: list[dict] = []
    successes: list = []
    seeds: set[int] = set()
    env_steps, t_run = 0, time.perf_counter()
    scratch = out / ".eval_policy"
    title = f"self-imitation of {cfg.policy} on {cfg.task}, seed {cfg.seed}"

    def log(policy, interval: Interval) -> None:
        ev = evaluate_txl(policy, pre, post, setup, scratch)
        rec = {"env_steps": env_steps, "demo_env_steps": 0, "updates": 0, "wall_s": time.perf_counter() - t_run,
               **ev, **interval.record(), "eps": 0.0, "tau": None, "imitated_episodes": len(successes),
               "imitated_steps": int(sum(len(e) for e in successes))}
        history.append(rec)
        print(format_record(rec) + f"  imitating {len(successes)} episodes", file=sys.stderr)
        plot_curves(history, out / TRAINING_DIR / "curves.png", title)

    interval = Interval()
    log(imitate(cfg.policy, [], cfg), interval)
    next_eval = cfg.eval_every
    with ActorPool(spec, cfg.workers) as pool:
        bar = tqdm(total=cfg.env_steps, unit="step", desc=f"self-imitation {cfg.task}", disable=not cfg.progress,
                   file=sys.stderr, dynamic_ncols=True)
        while env_steps < cfg.env_steps:
            t0 = time.perf_counter()
            pool.send_collect(None, Exploration("nudge", 0.0), cfg.round_steps, "pretrained", True)
            rounds = pool.receive()
            for rd in rounds:
                for e in rd.episodes:
                    seeds.add(e.seed)
                    if e.states is not None:  # a success: its states and the commands sent
                        successes.append(Episode(states=e.states, actions=e.actions, dataset=0,
                                                 index=len(successes)))
            steps = sum(rd.steps for rd in rounds)
            env_steps += steps
            interval.add_round(rounds, time.perf_counter() - t0)
            bar.update(min(steps, cfg.env_steps - bar.n))
            if env_steps >= next_eval or env_steps >= cfg.env_steps:
                policy = imitate(cfg.policy, list(successes), cfg)
                log(policy, interval)
                interval = Interval()
                next_eval = (env_steps // cfg.eval_every + 1) * cfg.eval_every
        bar.close()
    files = {"dataset_meta.json": training_meta(setup, cfg, seeds), "history.json": history,
             "finetune_config.json": draccus.encode(cfg)}

    def fill(tmp: Path) -> None:
        save_policy_folder(tmp, policy, pre, post)
        (tmp / TRAINING_DIR).mkdir()
        for name, value in files.items():
            (tmp / TRAINING_DIR / name).write_text(json.dumps(value, indent=1))
        shutil.copy2(out / TRAINING_DIR / "curves.png", tmp / TRAINING_DIR / "curves.png")

    write_atomically(out, fill)  # (the actor and evaluation folders inside the old one go with it)
    return history
