"""`armdata finetune RECIPE [--field=value ...]`: online deep Q-learning from a pretrained Transformer-XL folder.

    armdata finetune recipes/finetune_grasp.yaml --policy=pretrained/grasp --env_steps=2000 --output=out/tuned
    armdata finetune recipes/finetune_grasp.yaml --output=out/tuned --resume=true     # from the last checkpoint
    armdata finetune recipes/finetune_grasp.yaml --init=scratch --explore=uniform --eps_start=1 --eps_end=0.05
    armdata finetune recipes/finetune_grasp.yaml --method=self_imitation                # the cheap bar

The recipe is parsed by draccus into `FinetuneConfig` (a YAML file and the command line are two spellings of it).
What a run does, top to bottom (`finetune`):

1. The Q-policy is grown from the pretrained folder (`folder.grow_from_txl`): its trunk frozen, Q initialised so
   that the greedy command is the folder's own (the prior), the discount checked against the task's rewards.
   (`init=scratch` instead trains a fresh GTrXL trunk with Q: replay holds whole episodes and the learner
   recomputes the features over sequences, policies/dqn/sequences.py.)
2. `workers` processes with `lanes` envs each act (`actors.ActorPool`). First the task's expert plays
   `demo_episodes` per lane (the trunk sees every observation); its successful episodes are the demonstrations,
   kept in their own replay for the whole run (DQfD).
3. Rounds: the actors take `round_steps` steps per lane with the current Q-head (greedy, `explore` around it)
   while the learner makes `updates_per_step` updates per env step of the last round on batches of
   `batch_size` (`demo_ratio` of them demonstrations): double-DQN n-step TD (Huber), DQfD's margin loss on the
   demonstration rows, Adam, gradient clipping, a Polyak-averaged target network. During the first
   `value_warmup` updates only the state value learns (the advantages, hence the greedy command, stay the
   pretrained one's while V catches up with the returns).
4. Every `eval_every` env steps (and at step 0, before any update: the pretrained policy itself): held-out
   success through `armdata.eval.evaluate` (`eval_episodes` seeds from `eval_seed` up, skipping every training
   seed; the same seeds every time), the interval's training statistics, a line of log, `training/curves.png`,
   and a checkpoint (`checkpoints/step_<N>/`: a policy folder + the replay-free training state), written to a
   temporary name and renamed.
5. The output folder: the last policy (a hub-style `txl_dqn` folder, policies/dqn/folder.py).

`--resume=true` continues from the newest checkpoint: the Q-head, its target, the optimiser and the counters; the
replay starts empty again (the demonstrations are collected again, the same episodes), the lanes start new
episodes. A NaN or infinite loss stops the run with the update and env step it happened at.
"""

from __future__ import annotations

import copy
import json
import math
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from armdata.constants import TASKS
from armdata.errors import ConfigError, check, check_choice
from armdata.eval.seeds import HELD_OUT_SEED
from policies.dqn.actors import EXPLORE_MODES
from policies.dqn.folder import INITS

METHODS = ("dqn", "self_imitation")
CHECKPOINTS_DIR = "checkpoints"
POLICY_DIR = "pretrained_model"
STATE_DIR = "training_state"
STATE_FILE = "training_state.json"
TRAINING_DIR = "training"
ACTOR_DIR = ".actor_policy"


@dataclass
class QHeadConfig:
    """The Q-head's sizes (`DQNConfig.q_*`)."""

    hidden: int = 256  # shared body width
    branch_hidden: int = 64  # per-branch correction layer width
    tau: float = 1.0  # initial weight of the pretrained prior (learnt)
    deviate: float = 2.0  # a joint leaves the pretrained command only for a bin better by this much (Q units)
    mlp_hidden: int = 256  # init=mlp: the state encoder's width
    mlp_layers: int = 2  # init=mlp: its layers


@dataclass
class FinetuneConfig:
    policy: str = ""  # the pretrained Transformer-XL folder (armdata pretrain --output): trunk, prior, processors
    task: str = ""  # the task; must be the folder's
    output: str = "out/finetune"  # the fine-tuned folder to write (training/ and checkpoints/ inside)
    # "dqn": deep Q-learning; "self_imitation": the baseline, behaviour cloning of the pretrained policy on its own
    # successful rollouts of the same env steps (policies/dqn/self_imitation.py)
    method: str = "dqn"
    # "pretrained": Q on the folder's trunk (frozen), initialised to its actions; "scratch": a GTrXL trunk of the
    # same size at a random init, trained with Q from sequence replay, no prior; "mlp": a memoryless MLP on the
    # current state
    init: str = "pretrained"
    # act (while training and in the saved folder) through the pretrained folder's collision shield, with its
    # shield_* fields: the command sent is the shielded one, and replay holds what was sent
    shield: bool = False
    env_steps: int = 20_000  # online env steps (demonstration steps are counted apart)
    env_overrides: list[str] = field(default_factory=list)  # --field=value on the folder's env, e.g. [--task.delay_s=90]
    gamma: float = 0.98  # per task: checked against its rewards (policies/dqn/discount.py)
    n_step: int = 10  # n-step returns (DQfD: 10)
    batch_size: int = 256
    lr: float = 1e-4  # Adam
    weight_decay: float = 1e-5  # L2 on the Q-head (DQfD's lambda_3)
    grad_clip: float = 10.0  # max gradient norm (0 = off)
    huber_delta: float = 1.0
    target_tau: float = 0.005  # Polyak averaging of the target network per update (1 = copy every update)
    updates_per_step: float = 0.25  # learner updates per online env step
    learning_starts: int = 1000  # online transitions in replay before the first update
    replay_size: int = 200_000  # online transitions kept (the oldest overwritten first)
    demo_episodes: int = 4  # expert episodes per lane before the online phase (only successful ones are kept)
    demo_ratio: float = 0.25  # share of each batch drawn from the demonstrations (0: none)
    margin: float = 0.8  # DQfD's large margin
    margin_weight: float = 1.0  # its weight (lambda_2)
    value_warmup: int = 500  # first updates in which only the state value learns
    # init=scratch (policies/dqn/sequences.py): a batch is batch_size // seq_len sequences of seq_len learning steps
    # each, with up to burn_in steps of context before them (from the episode's start at most; 0 for a memoryless
    # trunk) and n_step after them for the bootstrap
    seq_len: int = 16
    burn_in: int = 32
    # exploration around the greedy command: "nudge" (one-bin moves of each joint with chance eps, a gripper flip
    # with chance eps_gripper); "uniform" (the whole command uniform with chance eps: the from-scratch baselines)
    explore: str = "nudge"
    eps_start: float = 0.05
    eps_end: float = 0.01
    eps_decay_steps: int = 0  # env steps over which eps falls linearly to eps_end (0 = half of env_steps)
    eps_gripper: float = 0.0
    workers: int = 2  # actor processes
    lanes: int = 2  # envs per actor process
    round_steps: int = 32  # env steps per lane between two weight updates of the actors
    eval_every: int = 5000  # env steps between evaluations (and checkpoints)
    eval_episodes: int = 50  # held-out episodes per evaluation
    eval_seed: int = HELD_OUT_SEED  # the first held-out seed
    self_imitation_epochs: int = 3  # method=self_imitation: epochs of cross-entropy on the successful rollouts
    self_imitation_lr: float = 1.25e-4
    seed: int = 0  # Q-head init, replay sampling, exploration, episode seeds
    threads: int = 1  # torch threads of the learner (each actor uses one)
    keep_checkpoints: int = 2
    resume: bool = False
    progress: bool = True
    q: QHeadConfig = field(default_factory=QHeadConfig)

    def __post_init__(self):
        if isinstance(self.env_overrides, str):
            self.env_overrides = [self.env_overrides]

        def integer(name: str, low: int, allowed: str | None = None) -> None:
            v = getattr(self, name)
            check(isinstance(v, int) and not isinstance(v, bool) and v >= low, name, v,
                  allowed or f"an integer >= {low}")

        def number(name: str, ok, allowed: str) -> None:
            v = getattr(self, name)
            check(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and ok(v), name, v,
                  allowed)

        check(isinstance(self.policy, str) and bool(self.policy), "policy", self.policy,
              "a pretrained policy folder (--policy=pretrained/grasp)")
        check_choice("task", self.task, TASKS)
        check(isinstance(self.output, str) and bool(self.output), "output", self.output, "a folder path")
        check_choice("method", self.method, METHODS)
        check_choice("init", self.init, INITS)
        check(isinstance(self.env_overrides, list) and all(isinstance(a, str) and a.startswith("--") and "=" in a
                                                           for a in self.env_overrides),
              "env_overrides", self.env_overrides, "a list of --field=value overrides of the env, e.g. "
              "[--task.delay_s=90]")
        integer("env_steps", 1)
        number("gamma", lambda v: 0 < v < 1, "a number in (0, 1)")
        for name in ("n_step", "batch_size", "replay_size", "workers", "lanes", "round_steps", "eval_every",
                     "eval_episodes", "keep_checkpoints", "self_imitation_epochs", "learning_starts"):
            integer(name, 1)
        integer("seq_len", 1)
        for name in ("demo_episodes", "value_warmup", "eps_decay_steps", "seed", "eval_seed", "burn_in"):
            integer(name, 0)
        integer("threads", 1)
        number("lr", lambda v: v > 0, "> 0")
        number("self_imitation_lr", lambda v: v > 0, "> 0")
        number("weight_decay", lambda v: v >= 0, ">= 0")
        number("grad_clip", lambda v: v >= 0, ">= 0 (0 = off)")
        number("huber_delta", lambda v: v > 0, "> 0")
        number("target_tau", lambda v: 0 < v <= 1, "a number in (0, 1] (1: copy every update)")
        number("updates_per_step", lambda v: v >= 0, ">= 0 (0: act without learning)")
        number("demo_ratio", lambda v: 0 <= v < 1, "a number in [0, 1) (the rest of each batch is online)")
        number("margin", lambda v: v >= 0, ">= 0")
        number("margin_weight", lambda v: v >= 0, ">= 0")
        check_choice("explore", self.explore, EXPLORE_MODES)
        for name in ("eps_start", "eps_end", "eps_gripper"):
            number(name, lambda v: 0 <= v <= 1, "a probability in [0, 1]")
        check(isinstance(self.resume, bool), "resume", self.resume, "true or false")
        check(isinstance(self.shield, bool), "shield", self.shield, "true or false")
        check(isinstance(self.progress, bool), "progress", self.progress, "true or false")
        for name in ("hidden", "branch_hidden", "mlp_hidden", "mlp_layers"):
            v = getattr(self.q, name)
            check(isinstance(v, int) and not isinstance(v, bool) and v >= 1, f"q.{name}", v, "an integer >= 1")
        check(isinstance(self.q.tau, int | float) and self.q.tau > 0, "q.tau", self.q.tau, "a number > 0")
        check(isinstance(self.q.deviate, int | float) and self.q.deviate >= 0, "q.deviate", self.q.deviate,
              "a number >= 0 (0: plain argmax)")
        self.check_rules()

    def check_rules(self) -> None:
        """Every rule that ties fields together, in one place; one ConfigError naming all that break."""
        problems = []
        if self.eps_end > self.eps_start:
            problems.append(f"eps_end={self.eps_end} is invalid: allowed <= eps_start ({self.eps_start})")
        if self.explore == "uniform" and self.init == "pretrained":
            problems.append("explore='uniform' is invalid with init='pretrained': uniform random commands throw away "
                            "what imitation taught (the known way fine-tuning goes wrong); allowed 'nudge' (one-bin "
                            "moves around the greedy command), or init='scratch' / 'mlp'")
        if self.demo_ratio > 0 and self.demo_episodes == 0:
            problems.append(f"demo_ratio={self.demo_ratio} needs demonstrations: allowed demo_episodes >= 1 (or "
                            "demo_ratio=0)")
        if self.learning_starts < self.batch_size and self.updates_per_step > 0:
            problems.append(f"learning_starts={self.learning_starts} is invalid: allowed >= batch_size "
                            f"({self.batch_size}) online transitions before the first update")
        if self.replay_size < self.batch_size:
            problems.append(f"replay_size={self.replay_size} is invalid: allowed >= batch_size ({self.batch_size})")
        if self.shield and (self.init == "mlp" or self.method == "self_imitation"):
            problems.append(f"shield=true is invalid with init={self.init!r}, method={self.method!r}: allowed with "
                            "method='dqn' and init='pretrained' or 'scratch' (the shield reads the state through the "
                            "Transformer-XL's arm kinematics; the self-imitation bar acts as the pretrained folder)")
        if self.init == "scratch" and self.seq_len > self.batch_size:
            problems.append(f"seq_len={self.seq_len} is invalid with batch_size={self.batch_size}: allowed "
                            "seq_len <= batch_size (a batch is batch_size // seq_len sequences)")
        if self.method == "self_imitation" and self.init != "pretrained":
            problems.append(f"method='self_imitation' is invalid with init={self.init!r}: allowed init='pretrained' "
                            "(it imitates the pretrained policy's own successes)")
        if problems:
            raise ConfigError("the fine-tuning recipe is invalid: " + "; ".join(problems))

    def q_fields(self) -> dict:
        q = self.q
        return {"q_hidden": q.hidden, "q_branch_hidden": q.branch_hidden, "q_tau": float(q.tau),
                "q_deviate": float(q.deviate),
                "mlp_hidden": q.mlp_hidden, "mlp_layers": q.mlp_layers}

    def epsilon(self, env_steps: int) -> float:
        span = self.eps_decay_steps or max(1, self.env_steps // 2)
        frac = min(1.0, env_steps / span)
        return self.eps_start + frac * (self.eps_end - self.eps_start)


class TrainingDivergedError(RuntimeError):
    """A loss became NaN or infinite."""


# ================================================================================================================
# The learner
# ================================================================================================================


class Learner:
    """The Q-network's updates: its target network, optimiser and counters."""

    def __init__(self, q, cfg: FinetuneConfig, nvec: list[int], deviate: float = 0.0):
        import torch

        self.q, self.cfg, self.nvec, self.deviate = q, cfg, list(nvec), deviate
        self.target = copy.deepcopy(q).requires_grad_(False)
        self.opt = torch.optim.Adam(q.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        value_ids = {id(p) for p in q.value_parameters()}
        self.advantage_params = [p for p in q.parameters() if id(p) not in value_ids]
        self.updates = 0

    def rows(self, batch):
        """batch (replay.Batch) -> (Q of its states (B, C), with gradient; their double-DQN n-step targets (B,))."""
        import torch

        from policies.dqn.losses import td_target
        from policies.dqn.modeling_dqn import greedy
        from policies.txl.heads import argmax_commands

        q = self.q(batch.x, batch.prior)  # (B, C)
        with torch.no_grad():  # double DQN: the online network picks by its acting rule, the target network values
            pretrained = None if batch.prior_next is None else argmax_commands(batch.prior_next, self.nvec)
            pick = greedy(self.q(batch.x_next, batch.prior_next), pretrained, self.nvec, self.deviate)
            y = td_target(self.target(batch.x_next, batch.prior_next), pick, batch.ret, batch.disc, self.nvec)
        return q, y

    def state_values(self, batch):
        """V (B, 1) of the batch's states."""
        head = self.q.head
        return head.value(head.body(self.q.encoder(batch.x)))

    def update(self, batch, env_steps: int) -> dict[str, float]:
        """One update on `batch` (replay.Batch, or sequences.SequenceBatch) -> {"td": ..., "margin": ...}."""
        import torch

        from policies.dqn.losses import chosen_q, margin_loss, td_loss

        cfg, nvec = self.cfg, self.nvec
        self.q.train()
        q, y = self.rows(batch)  # (B, C), (B,)
        q_sa = chosen_q(q, batch.action, nvec)  # (B, A)
        td = td_loss(q_sa, y, cfg.huber_delta).mean()
        warm = self.updates < cfg.value_warmup
        margin = torch.zeros(())
        if batch.demo.any() and cfg.margin_weight > 0 and not warm:
            margin = margin_loss(q[batch.demo], batch.action[batch.demo], nvec, cfg.margin).mean()
        loss = td + cfg.margin_weight * margin
        if not torch.isfinite(loss):
            raise TrainingDivergedError(
                f"the loss is {loss.item()} (TD {td.item()}, margin {margin.item()}) at learner update "
                f"{self.updates + 1}, env step {env_steps}: fine-tuning stopped. Try a lower --lr, a smaller "
                "--grad_clip, or a smaller --gamma")
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if warm:  # the state value alone: the advantages (the greedy command) stay where they started
            for p in self.advantage_params:
                p.grad = None
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.q.parameters(), cfg.grad_clip)
        self.opt.step()
        with torch.no_grad():
            for pt, p in zip(self.target.parameters(), self.q.parameters()):
                pt.lerp_(p, cfg.target_tau)
        self.updates += 1
        return {"td": float(td.detach()), "margin": float(margin.detach())}

    def start_value_at(self, value: float, batch) -> float:
        """Shift the state value's bias so that V's mean on `batch` is `value` (the Monte Carlo return of the first
        online episodes): TD then refines a value of the right size instead of climbing to it from zero at the
        learning rate's pace (the advantages, so the greedy command, do not change). The target follows."""
        import torch

        with torch.no_grad():
            v = self.state_values(batch)  # (B, 1)
            head = self.q.head
            shift = float(value) - float(v.mean())
            head.value.bias += shift
            self.target.head.value.bias += shift
        return shift

    def save(self, folder: Path) -> None:
        from lerobot.optim.optimizers import save_optimizer_state
        from safetensors.torch import save_file

        save_optimizer_state(self.opt, folder)
        save_file({k: v.contiguous() for k, v in self.target.state_dict().items()}, str(folder / "target.safetensors"))

    def load(self, folder: Path, updates: int) -> None:
        from lerobot.optim.optimizers import load_optimizer_state
        from safetensors.torch import load_file

        self.opt = load_optimizer_state(self.opt, folder)
        self.target.load_state_dict(load_file(str(folder / "target.safetensors")))
        self.updates = updates


# ================================================================================================================
# Statistics between two evaluations
# ================================================================================================================


@dataclass
class Interval:
    """What the actors and the learner did since the last evaluation."""

    td: list[float] = field(default_factory=list)
    margin: list[float] = field(default_factory=list)
    episodes: list = field(default_factory=list)
    agree: list[int] = field(default_factory=lambda: [0, 0])
    steps: int = 0
    seconds: float = 0.0  # wall time of the rounds (acting and learning; evaluations excluded)

    def add_round(self, rounds, seconds: float) -> None:
        for r in rounds:
            self.episodes += [e for e in r.episodes if not e.demo]
            self.agree[0] += r.agree[0]
            self.agree[1] += r.agree[1]
            self.steps += r.steps
        self.seconds += seconds

    def record(self) -> dict:
        eps = self.episodes

        def mean(xs) -> float:
            return float(np.mean(xs)) if len(xs) else float("nan")

        return {"train_episodes": len(eps), "train_success": mean([e.success for e in eps]),
                "return": mean([e.ret for e in eps]), "q": mean([e.q for e in eps]), "mc": mean([e.mc for e in eps]),
                "td_loss": mean(self.td), "margin_loss": mean(self.margin), "interval_updates": len(self.td),
                "agreement": self.agree[0] / self.agree[1] if self.agree[1] else float("nan"),
                "env_steps_per_s": self.steps / self.seconds if self.seconds > 0 else float("nan"),
                "updates_per_s": len(self.td) / self.seconds if self.seconds > 0 else float("nan")}


def plot_curves(history: list[dict], path: Path, title: str) -> None:
    """Held-out success (with its 95 % interval) and the greedy value against its Monte Carlo return, per env step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [h["env_steps"] for h in history]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8), dpi=110)
    s = [100 * h["success"] for h in history]
    lo = [100 * h["success_ci"][0] for h in history]
    hi = [100 * h["success_ci"][1] for h in history]
    a.fill_between(x, lo, hi, alpha=0.25)
    a.plot(x, s, "o-", label="held-out success")
    a.axhline(s[0] - 5, color="gray", ls="--", lw=1, label="step-0 success - 5 points")
    a.set_xlabel("online env steps")
    a.set_ylabel("success (%)")
    a.grid(alpha=0.3)
    a.legend(loc="lower right", fontsize=8)
    q = [h.get("q", float("nan")) for h in history]
    mc = [h.get("mc", float("nan")) for h in history]
    b.plot(x, q, "o-", label="mean Q of the greedy command while acting")
    b.plot(x, mc, "s-", label="Monte Carlo return, same states")
    b.set_xlabel("online env steps")
    b.set_ylabel("discounted return")
    b.grid(alpha=0.3)
    b.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)


# ================================================================================================================
# Checkpoints
# ================================================================================================================


def _comparable(cfg: FinetuneConfig) -> dict:
    import draccus

    d = json.loads(json.dumps(draccus.encode(cfg)))
    for k in ("env_steps", "resume", "progress", "threads", "keep_checkpoints"):
        d.pop(k, None)
    return d


def latest_checkpoint(out: Path) -> Path | None:
    ckpts = sorted((Path(out) / CHECKPOINTS_DIR).glob("step_[0-9]*"))
    return ckpts[-1] if ckpts else None


def save_checkpoint(out: Path, env_steps: int, policy, pre, post, learner: Learner, state: dict, training: dict,
                    keep: int) -> Path:
    """checkpoints/step_<N>/: the policy folder and the replay-free training state, written under a temporary
    name and renamed (a kill at any moment leaves the previous checkpoints whole)."""
    from policies.dqn.folder import save_folder, write_atomically

    def fill(tmp: Path) -> None:
        save_folder(tmp / POLICY_DIR, policy, pre, post, training)
        (tmp / STATE_DIR).mkdir()
        learner.save(tmp / STATE_DIR)
        (tmp / STATE_DIR / STATE_FILE).write_text(json.dumps(state, indent=1))

    ckpt = write_atomically(Path(out) / CHECKPOINTS_DIR / f"step_{env_steps:09d}", fill)
    for old in sorted(ckpt.parent.glob("step_[0-9]*"))[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return ckpt


# ================================================================================================================
# The run
# ================================================================================================================


@dataclass
class Setup:
    """What a run reads before it acts: the env, the seeds it must hold out, the evaluation seeds."""

    env: object  # armdata.config.EnvConfig
    meta: dict  # the pretrained folder's training/dataset_meta.json
    exclude: list[int]  # the pretrained folder's training seeds
    eval_seeds: list[int]

    @classmethod
    def of(cls, cfg: FinetuneConfig) -> Setup:
        from armdata.eval.loop import policy_env_config
        from armdata.eval.seeds import held_out_seeds, training_seeds
        from policies.dqn.discount import check_discount

        folder = Path(cfg.policy)
        meta_file = folder / TRAINING_DIR / "dataset_meta.json"
        if not folder.is_dir() or not (folder / "config.json").is_file() or not meta_file.is_file():
            raise ConfigError(f"policy={cfg.policy!r} is invalid: allowed a pretrained policy folder with "
                              f"config.json and {TRAINING_DIR}/dataset_meta.json (armdata pretrain --output)")
        meta = json.loads(meta_file.read_text())
        trained = meta.get("task") or meta.get("armdata", {}).get("task")
        if trained != cfg.task:
            raise ConfigError(f"task={cfg.task!r} is invalid for policy={cfg.policy!r}: that folder was trained for "
                              f"{trained!r}")
        try:
            env = policy_env_config(folder, [a.replace("--env.", "--", 1) for a in cfg.env_overrides])
        except SystemExit:
            raise ConfigError(f"env_overrides={cfg.env_overrides!r} is invalid: allowed --field=value of the env "
                              "(armdata/config.py EnvConfig), e.g. --task.delay_s=90") from None
        if env.task.name != cfg.task:
            raise ConfigError(f"env_overrides={cfg.env_overrides!r} is invalid: the env's task must stay {cfg.task!r}")
        d = check_discount(env, cfg.gamma)
        if not d.ok:
            raise ConfigError(f"gamma={cfg.gamma} is invalid for {cfg.task}: at it failing at once is worth more than "
                              f"the slowest success ({d.summary()}); allowed a discount at which waiting and "
                              "succeeding is worth more")
        exclude = sorted(training_seeds(folder))
        seeds = held_out_seeds(cfg.eval_episodes, cfg.eval_seed, set(exclude))
        return cls(env, meta, exclude, seeds)


def evaluate_policy(policy, pre, post, setup: Setup) -> dict:
    """Held-out success of `policy` (a copy acts) through armdata.eval.evaluate, with its Wilson interval."""
    from armdata.eval.info import wilson_interval
    from armdata.eval.loop import evaluate
    from policies.dqn.controller import DQNController

    acting = copy.deepcopy(policy)
    acting.rebuild_prior()
    acting.eval()
    res = evaluate(DQNController(acting, copy.deepcopy(pre), post), setup.env, setup.eval_seeds, threads=None)
    k, n = sum(e.success for e in res.episodes), len(res.episodes)
    lo, hi = wilson_interval(k, n)
    same, total = acting.agreement
    return {"success": k / n, "successes": k, "eval_episodes": n, "success_ci": [lo, hi],
            "eval_agreement": same / total if total else float("nan"),
            "eval_return": float(np.mean([e.sum_reward for e in res.episodes])), "decision_ms": res.decision_ms,
            "eval_seconds": res.seconds}


def training_meta(setup: Setup, cfg: FinetuneConfig, seeds: set[int]) -> dict:
    """The fine-tuned folder's training/dataset_meta.json: the pretrained folder's, its env replaced by the one
    fine-tuned in, every seed trained on (the pretrained data's and this run's)."""
    import draccus

    meta = copy.deepcopy(setup.meta)
    meta.setdefault("armdata", {}).setdefault("recipe", {})["env"] = json.loads(json.dumps(draccus.encode(setup.env)))
    meta["seeds"] = sorted(set(setup.exclude) | {int(s) for s in seeds})
    meta["finetune"] = {"from": cfg.policy, "method": cfg.method, "init": cfg.init, "env_steps": cfg.env_steps,
                        "env_overrides": cfg.env_overrides, "online_and_demo_seeds": len(seeds)}
    return meta


def finetune(cfg: FinetuneConfig) -> list[dict]:
    """Run (or resume) deep Q-learning as configured; returns the evaluation history."""
    import draccus
    import torch
    from tqdm import tqdm

    from policies.dqn import sequences
    from policies.dqn.actors import ActorPool, ActorSpec, Exploration, stack_rows
    from policies.dqn.folder import grow_from_txl, load_folder, save_folder
    from policies.dqn.replay import MixedSampler, Replay

    torch.set_num_threads(cfg.threads)
    out = Path(cfg.output)
    setup = Setup.of(cfg)
    policy, pre, post = grow_from_txl(cfg.policy, cfg.init, cfg.seed, cfg.shield, **cfg.q_fields())
    qcfg = policy.config
    # init=scratch trains its trunk: whole episodes in replay, the trunk recomputing features over sequences
    trunk_learns = cfg.init == "scratch"
    if trunk_learns:
        burn_in = sequences.check_window(qcfg.mem_len, cfg.burn_in, cfg.seq_len, cfg.n_step)
        learner = sequences.SequenceLearner(sequences.TrunkQ(policy), cfg, qcfg.action_nvec)
    else:
        learner = Learner(policy.q, cfg, qcfg.action_nvec, qcfg.q_deviate if qcfg.q_prior else 0.0)
    state = {"env_steps": 0, "demo_env_steps": 0, "updates": 0, "lane_episodes": 0, "seeds": [], "history": [],
             "wall_s": 0.0, "config": _comparable(cfg)}
    if cfg.resume:
        ckpt = latest_checkpoint(out)
        if ckpt is None:
            raise ConfigError(f"resume=True is invalid: allowed only with a checkpoint under {out / CHECKPOINTS_DIR}")
        saved = json.loads((ckpt / STATE_DIR / STATE_FILE).read_text())
        if saved["config"] != state["config"]:
            diff = sorted(k for k in set(saved["config"]) | set(state["config"])
                          if saved["config"].get(k) != state["config"].get(k))
            raise ConfigError(f"resume=True is invalid: allowed only with the recipe of {ckpt} (these fields differ: "
                              f"{diff}; only env_steps may change)")
        loaded, _, _ = load_folder(ckpt / POLICY_DIR)
        policy.q.load_state_dict(loaded.q.state_dict())
        if trunk_learns:
            policy.model.load_state_dict(loaded.model.state_dict())
        learner.load(ckpt / STATE_DIR, saved["updates"])
        state = saved
        print(f"[finetune] resuming from {ckpt} ({state['env_steps']} env steps, {state['updates']} updates done)",
              file=sys.stderr)
    elif (out / CHECKPOINTS_DIR).is_dir():  # a fresh run must not leave an older run's checkpoints to resume from
        print(f"[finetune] starting afresh in {out}: removing the checkpoints of an earlier run (--resume=true "
              "continues one instead)", file=sys.stderr)
        shutil.rmtree(out / CHECKPOINTS_DIR)
    (out / TRAINING_DIR).mkdir(parents=True, exist_ok=True)
    title = f"{cfg.init} DQN from {cfg.policy} on {cfg.task}, seed {cfg.seed}"
    seeds_seen: set[int] = set(state["seeds"])

    def training_files() -> dict:
        return {"dataset_meta.json": training_meta(setup, cfg, seeds_seen), "history.json": state["history"],
                "finetune_config.json": draccus.encode(cfg)}

    save_folder(out / ACTOR_DIR, policy, pre, post)  # what the actor processes load (then get Q weights per round)
    spec = ActorSpec(policy_dir=str(out / ACTOR_DIR), env=setup.env, gamma=cfg.gamma, n_step=cfg.n_step,
                     lanes=cfg.lanes, seed=cfg.seed, exclude_seeds=tuple(setup.exclude),
                     first_episode=state["lane_episodes"], episodes=trunk_learns)
    with_prior = qcfg.q_prior

    def new_replay(capacity: int):
        if trunk_learns:
            return sequences.EpisodeReplay(capacity, cfg.n_step, cfg.gamma)
        return Replay(capacity, qcfg.feature_dim, sum(qcfg.action_nvec) if with_prior else 0, len(qcfg.action_nvec))

    def add(replay, rows: list, traces: list) -> None:
        if trunk_learns:
            replay.add(traces)
        elif rows:
            replay.add(stack_rows(rows, with_prior))

    online = new_replay(cfg.replay_size)
    demos = None
    print(f"[finetune] {cfg.init} Q-policy from {cfg.policy} on {cfg.task}: {cfg.env_steps} online env steps, "
          f"{cfg.workers} actor process(es) x {cfg.lanes} lanes; Q-head "
          f"{sum(p.numel() for p in policy.q.parameters()) / 1e3:.0f}k parameters"
          f"{trunk_note(learner) if trunk_learns else ''}; "
          f"{check_summary(setup.env, cfg.gamma)}", file=sys.stderr)
    t_run = time.perf_counter() - state["wall_s"]
    with ActorPool(spec, cfg.workers) as pool:
        if cfg.demo_episodes and cfg.demo_ratio > 0:
            pool.send_demos(cfg.demo_episodes)
            rounds = pool.receive()
            rows = [r for rd in rounds for r in rd.demo_rows]
            traces = [t for rd in rounds for t in rd.demo_traces]
            eps = [e for rd in rounds for e in rd.episodes]
            seeds_seen |= {e.seed for e in eps}
            kept = sum(len(t) for t in traces) if trunk_learns else len(rows)
            if kept:
                demos = new_replay(kept)
                add(demos, rows, traces)
            n_ok = sum(e.success for e in eps)
            print(f"[finetune] demonstrations: {n_ok}/{len(eps)} expert episodes succeeded, {kept} transitions "
                  f"kept ({sum(rd.demo_steps for rd in rounds)} env steps)", file=sys.stderr)
            if not state["history"]:
                state["demo_env_steps"] = sum(rd.demo_steps for rd in rounds)
        if trunk_learns:
            sampler = sequences.SequenceSampler(online, demos, cfg.batch_size, cfg.demo_ratio, cfg.seq_len, burn_in,
                                                seed=[cfg.seed, state["updates"]])
        else:
            sampler = MixedSampler(online, demos, cfg.batch_size, cfg.demo_ratio, seed=[cfg.seed, state["updates"]])
        interval = Interval()

        def log_eval() -> None:
            ev = evaluate_policy(policy, pre, post, setup)
            rec = {"env_steps": state["env_steps"], "demo_env_steps": state["demo_env_steps"],
                   "updates": learner.updates, "wall_s": time.perf_counter() - t_run, **ev, **interval.record(),
                   "eps": cfg.epsilon(state["env_steps"]),
                   "tau": None if policy.q.head.tau is None else float(policy.q.head.tau.mean())}
            state["history"].append(rec)
            print(format_record(rec), file=sys.stderr)
            state["updates"], state["seeds"], state["wall_s"] = learner.updates, sorted(seeds_seen), rec["wall_s"]
            save_checkpoint(out, state["env_steps"], policy, pre, post, learner, state, training_files(),
                            cfg.keep_checkpoints)
            plot_curves(state["history"], out / TRAINING_DIR / "curves.png", title)

        if not state["history"]:
            log_eval()  # step 0: the untrained Q-policy, i.e. the pretrained policy's own actions
        next_eval = (state["env_steps"] // cfg.eval_every + 1) * cfg.eval_every
        bar = tqdm(total=cfg.env_steps, initial=min(state["env_steps"], cfg.env_steps), unit="step",
                   desc=f"finetune {cfg.task}", disable=not cfg.progress, file=sys.stderr, dynamic_ncols=True)
        pending_updates = 0.0
        returns = [0.0, 0, 0]  # sum over online steps of their Monte Carlo return, those steps, episodes
        while state["env_steps"] < cfg.env_steps:
            t0 = time.perf_counter()
            explore = Exploration(cfg.explore, cfg.epsilon(state["env_steps"]), cfg.eps_gripper)
            weights = {"q": {k: v.detach().clone() for k, v in policy.q.state_dict().items()}}
            if trunk_learns:
                weights["model"] = {k: v.detach().clone() for k, v in policy.model.state_dict().items()}
            pool.send_collect(weights, explore, cfg.round_steps)
            # the learner works while the actors act (on the replay as it was before this round)
            n = int(pending_updates)
            pending_updates -= n
            if len(online) >= cfg.learning_starts:
                if learner.updates == 0 and n and returns[1]:
                    shift = learner.start_value_at(returns[0] / returns[1], sampler.sample())
                    print(f"[finetune] state value started at the Monte Carlo return of the first "
                          f"{returns[2]} episodes, {returns[0] / returns[1]:.3f} (bias {shift:+.3f})",
                          file=sys.stderr)
                for _ in range(n):
                    losses = learner.update(sampler.sample(), state["env_steps"])
                    interval.td.append(losses["td"])
                    interval.margin.append(losses["margin"])
            rounds = pool.receive()
            add(online, [r for rd in rounds for r in rd.rows], [t for rd in rounds for t in rd.traces])
            steps = sum(rd.steps for rd in rounds)
            for e in (e for rd in rounds for e in rd.episodes if not e.demo):  # the mean MC return per state
                returns[0] += e.mc * e.steps
                returns[1] += e.steps
                returns[2] += 1
            seeds_seen |= {e.seed for rd in rounds for e in rd.episodes}
            state["lane_episodes"] = max(state["lane_episodes"], max(rd.lane_episodes for rd in rounds))
            state["env_steps"] += steps
            if len(online) >= cfg.learning_starts:
                pending_updates += cfg.updates_per_step * steps
            interval.add_round(rounds, time.perf_counter() - t0)
            bar.update(min(steps, cfg.env_steps - bar.n))
            done = [e for rd in rounds for e in rd.episodes]
            if done:
                bar.set_postfix(success=f"{np.mean([e.success for e in interval.episodes]):.2f}",
                                td=f"{np.mean(interval.td[-50:]) if interval.td else float('nan'):.3f}",
                                steps_s=f"{interval.steps / max(interval.seconds, 1e-9):.0f}", refresh=False)
            if state["env_steps"] >= next_eval or state["env_steps"] >= cfg.env_steps:
                log_eval()
                interval = Interval()
                next_eval = (state["env_steps"] // cfg.eval_every + 1) * cfg.eval_every
        bar.close()
    state["wall_s"] = time.perf_counter() - t_run
    save_folder(out / ".final", policy, pre, post, training_files())
    _install(out / ".final", out)
    plot_curves(state["history"], out / TRAINING_DIR / "curves.png", title)
    shutil.rmtree(out / ACTOR_DIR, ignore_errors=True)
    return state["history"]


def _install(src: Path, out: Path) -> None:
    """Move the files of a finished folder `src` into `out` (which keeps its checkpoints/), one rename each."""
    import os

    for f in src.iterdir():
        dest = out / f.name
        if f.is_dir() and dest.is_dir():
            shutil.rmtree(dest)
        os.replace(f, dest)
    src.rmdir()


def trunk_note(learner) -> str:
    n = sum(p.numel() for p in learner.q.trunk.parameters() if p.requires_grad)
    return f", its trunk {n / 1e3:.0f}k more, trained (sequence replay)"


def check_summary(env, gamma: float) -> str:
    from policies.dqn.discount import check_discount

    return "discount " + check_discount(env, gamma).summary()


def format_record(r: dict) -> str:
    lo, hi = r["success_ci"]
    return (f"[finetune] env step {r['env_steps']:>7}  held-out {r['successes']}/{r['eval_episodes']} "
            f"({100 * r['success']:.1f} %, 95 % CI {100 * lo:.1f}-{100 * hi:.1f})  train success "
            f"{r['train_success']:.2f} over {r['train_episodes']} ep  return {r['return']:.2f}  TD {r['td_loss']:.4f}  "
            f"margin {r['margin_loss']:.4f}  Q {r['q']:.2f} vs MC {r['mc']:.2f}  agree {r['agreement']:.3f} "
            f"(held-out {r.get('eval_agreement', float('nan')):.4f})  "
            f"eps {r['eps']:.3f}  {r['env_steps_per_s']:.0f} env steps/s  {r['updates']} updates")


# ================================================================================================================
# Command line
# ================================================================================================================


def parse(recipe: str, args: list[str]) -> FinetuneConfig:
    """The recipe with its command-line overrides (ConfigError naming a bad field)."""
    import draccus

    from policies.txl.files import root_cause

    try:
        return draccus.parse(FinetuneConfig, config_path=recipe, args=args)
    except SystemExit as e:  # argparse: an unknown option (already printed)
        raise ConfigError(f"{recipe}: unknown or malformed option in {args}") from e
    except ConfigError:
        raise
    except Exception as e:  # draccus wraps our ConfigError from __post_init__
        raise ConfigError(f"{recipe}: {root_cause(e)}") from None


def main(argv: list[str] | None = None) -> int:
    """`armdata finetune RECIPE [--field=value ...]`."""
    from policies.recipe_cli import recipe_argv

    got = recipe_argv("armdata finetune", FinetuneConfig, __doc__, argv, "recipes/finetune_grasp.yaml")
    if isinstance(got, int):
        return got
    recipe, rest = got
    try:
        cfg = parse(recipe, rest)
    except ConfigError as e:
        print(f"armdata finetune: {e}", file=sys.stderr)
        return 2
    try:
        if cfg.method == "self_imitation":
            from policies.dqn.self_imitation import self_imitation

            history = self_imitation(cfg)
        else:
            history = finetune(cfg)
    except ConfigError as e:
        print(f"armdata finetune: {e}", file=sys.stderr)
        return 2
    except TrainingDivergedError as e:
        print(f"armdata finetune: {e}", file=sys.stderr)
        return 1
    first, last = history[0], history[-1]
    print(f"held-out success: {first['successes']}/{first['eval_episodes']} at env step 0 -> "
          f"{last['successes']}/{last['eval_episodes']} at env step {last['env_steps']} "
          f"(lowest {min(h['success'] for h in history) * 100:.1f} %)")
    print(f"policy folder: {cfg.output}\ncurves:        {Path(cfg.output) / TRAINING_DIR / 'curves.png'}")
    return 0
