"""`armdata pretrain RECIPE [--field=value ...]`: cross-entropy pretraining of the Transformer-XL policy (paper 3.2.3).

    armdata pretrain recipes/pretrain_grasp.yaml --dataset=out/grasp --epochs=1 --output=out/policy
    armdata pretrain recipes/pretrain_delayed_reach.yaml --dataset=datasets/dr30 --dataset=datasets/dr60
    armdata pretrain recipes/pretrain_grasp.yaml --resume=true          # continue from the last checkpoint

The recipe is a YAML file parsed by draccus into `PretrainConfig` (the command line spells the same fields;
`--policy.<field>` reaches the model config, `TXLConfig`). What one epoch does:

* Every training episode is played in order, segment after segment (`segment_len` steps), by one of `lanes`
  parallel lanes (the batch). The Transformer-XL memory (mem_len stop-gradient states per layer) is carried from
  one segment to the next and cleared when a lane starts a new episode; episodes never share a segment. One Adam
  step per segment batch, on the cross-entropy of formula 17 over the valid steps.
* Validation episodes (a seeded split by episode, `val_fraction`) are played the same way without gradients.
* The learning rate follows Table 1's rule (default): halved after `lr_patience` epochs without validation
  improvement. `lr_schedule: step` halves it every `lr_patience` epochs regardless, which is what Table 1's
  numbers literally show.

Output (`output`): the policy folder of the best validation epoch (config.json, model.safetensors, processor
files with the cleaning statistics and command bins), plus
  training/history.json, loss_curve.png (paper Figure 3), lr_table.md (Table 1), pretrain_config.json
  checkpoints/epoch_NNN/{pretrained_model/ (a policy folder), training_state/ (optimizer, scheduler, RNG)}
Resuming from a checkpoint reproduces the uninterrupted run's curve exactly (same seed, same machine).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from armdata.errors import ConfigError, check, check_choice
from policies.txl.configuration_txl import TXLConfig

SCHEDULES = ("plateau", "step", "constant")
CHECKPOINTS_DIR = "checkpoints"
PRETRAINED_MODEL_DIR = "pretrained_model"
TRAINING_STATE_DIR = "training_state"
TRAINING_REPORT_DIR = "training"
TRAINING_STATE_FILE = "training_state.json"


@dataclass
class PretrainConfig:
    dataset: list[str] = field(default_factory=list)  # dataset roots built by `armdata build`; the first is the reference
    output: str = "out/policy"  # policy folder to write (with training/ and checkpoints/ inside)
    epochs: int = 15  # Figure 3 / Table 1 span 15 epochs
    lanes: int = 16  # episodes processed in parallel: the batch
    segment_len: int = 32  # steps per segment; the memory carries mem_len steps across segments
    val_fraction: float = 0.1  # share of each dataset's episodes held out for validation (split by episode)
    # how many times each dataset's training episodes play per epoch, one integer per `dataset` in order ([] = once
    # each): weighs a dataset of hard scenes more. Listing it twice instead would hold out two validation splits of
    # it, one of them among the other's training episodes; here its validation episodes count once
    dataset_repeat: list[int] = field(default_factory=list)
    seed: int = 0
    lr: float = 1e-3  # Adam (paper 3.2.3)
    lr_schedule: str = "plateau"  # "plateau" | "step" | "constant" (see the module docstring)
    lr_patience: int = 5  # epochs without validation improvement before halving (Table 1: 5)
    lr_factor: float = 0.5
    lr_threshold: float = 1e-4  # relative improvement that counts as "better"
    grad_clip: float = 1.0  # max gradient norm (0 = off)
    # optimizer steps over which the learning rate rises linearly from lr / lr_warmup to lr at the start of a run
    # (0 = none): Adam's first steps on long memories are what diverged without it (docs/experiments/memory.md)
    lr_warmup: int = 0
    # with policy.chunk > 1: the weight of the later commands' mean cross-entropy against 1 for the current one's
    chunk_weight: float = 1.0
    # start from this policy folder's weights (fine-tuning, e.g. on DAgger data); `policy` must describe the same
    # model. List the folder's own training datasets first, so the normalisation it learned stays the same
    init_policy: str | None = None
    threads: int = 0  # torch CPU threads (0 = torch's default)
    keep_checkpoints: int = 2  # newest checkpoints kept (the best epoch is also kept as the output folder)
    resume: bool = False  # continue from output/checkpoints/ (the recipe must match, except epochs)
    progress: bool = True  # tqdm bar with loss and samples/s
    policy: TXLConfig = field(default_factory=TXLConfig)

    def __post_init__(self):
        if isinstance(self.dataset, str):
            self.dataset = [self.dataset]
        check(isinstance(self.dataset, list) and all(isinstance(d, str) and d for d in self.dataset),
              "dataset", self.dataset, "one or more dataset paths (--dataset=PATH, repeatable)")
        if isinstance(self.dataset_repeat, int) and not isinstance(self.dataset_repeat, bool):
            self.dataset_repeat = [self.dataset_repeat]
        check(isinstance(self.dataset_repeat, list) and all(isinstance(r, int) and not isinstance(r, bool) and r >= 1
                                                            for r in self.dataset_repeat)
              and len(self.dataset_repeat) in (0, len(self.dataset)), "dataset_repeat", self.dataset_repeat,
              f"[] or {len(self.dataset)} integer(s) >= 1, one per dataset in order (--dataset_repeat=[1,2])")
        for name in ("epochs", "lanes", "segment_len", "lr_patience"):
            v = getattr(self, name)
            check(isinstance(v, int) and not isinstance(v, bool) and v >= 1, name, v, "an integer >= 1")
        check(0 <= self.val_fraction < 1, "val_fraction", self.val_fraction, "a number in [0, 1)")
        check(self.lr > 0, "lr", self.lr, "> 0")
        check_choice("lr_schedule", self.lr_schedule, SCHEDULES)
        check(0 < self.lr_factor < 1, "lr_factor", self.lr_factor, "a number in (0, 1)")
        check(self.lr_threshold >= 0, "lr_threshold", self.lr_threshold, ">= 0")
        check(self.grad_clip >= 0, "grad_clip", self.grad_clip, ">= 0 (0 = off)")
        check(isinstance(self.lr_warmup, int) and not isinstance(self.lr_warmup, bool) and self.lr_warmup >= 0,
              "lr_warmup", self.lr_warmup, "an integer >= 0 (optimizer steps; 0 = no warm-up)")
        check(isinstance(self.chunk_weight, (int, float)) and not isinstance(self.chunk_weight, bool)
              and self.chunk_weight >= 0, "chunk_weight", self.chunk_weight,
              ">= 0 (the later commands' loss weight with policy.chunk > 1)")
        check(isinstance(self.threads, int) and self.threads >= 0, "threads", self.threads, "an integer >= 0")
        check(isinstance(self.keep_checkpoints, int) and self.keep_checkpoints >= 1, "keep_checkpoints",
              self.keep_checkpoints, "an integer >= 1")
        if self.policy.ensemble != 1:
            raise ConfigError(f"policy.ensemble={self.policy.ensemble!r} is invalid for training: allowed 1 (train the "
                              "networks one by one, then join their folders with `armdata ensemble`)")


class TrainingDivergedError(RuntimeError):
    """The loss became NaN or infinite."""


# ================================================================================================================
# Learning-rate schedule (Table 1)
# ================================================================================================================


@dataclass
class LRSchedule:
    """Per-epoch learning rate: "plateau" halves it after `patience` epochs without a validation improvement
    (ReduceLROnPlateau with its counter reset after each cut), "step" every `patience` epochs, "constant" never."""

    mode: str
    lr: float
    factor: float = 0.5
    patience: int = 5
    threshold: float = 1e-4
    best: float = math.inf
    bad_epochs: int = 0
    epochs: int = 0

    def step(self, val_loss: float) -> float:
        """End of an epoch with validation loss `val_loss`: the learning rate for the next epoch."""
        self.epochs += 1
        improved = val_loss < self.best * (1 - self.threshold) if math.isfinite(self.best) else True
        if improved:
            self.best, self.bad_epochs = val_loss, 0
        else:
            self.bad_epochs += 1
        if self.mode == "plateau" and self.bad_epochs >= self.patience:
            self.lr *= self.factor
            self.bad_epochs = 0
        elif self.mode == "step" and self.epochs % self.patience == 0:
            self.lr *= self.factor
        return self.lr

    def state_dict(self) -> dict:
        return {"mode": self.mode, "lr": self.lr, "factor": self.factor, "patience": self.patience,
                "threshold": self.threshold, "best": None if not math.isfinite(self.best) else self.best,
                "bad_epochs": self.bad_epochs, "epochs": self.epochs}

    @classmethod
    def from_state_dict(cls, d: dict) -> LRSchedule:
        return cls(**{**d, "best": math.inf if d["best"] is None else d["best"]})


# ================================================================================================================
# Epochs
# ================================================================================================================


def run_epoch(policy, episodes, *, lanes: int, seg_len: int, optimizer=None, grad_clip: float = 0.0,
              order: np.ndarray | None = None, epoch: int = 0, progress: bool = False, desc: str = "",
              chunk_weight: float = 1.0, warmup: int = 0, step0: int = 0) -> dict:
    """One pass over `episodes` in lanes of consecutive segments; trains when `optimizer` is given. An action-chunk
    policy (policy.chunk > 1) also trains on each step's later commands, weighted by `chunk_weight`. While the run's
    optimizer step (`step0` before this epoch) is below `warmup`, the learning rate is scaled by (step + 1) / warmup.

    Returns {"loss": mean CE over valid steps, "per_head": [...], "samples": valid steps, "steps": optimizer steps,
    "seconds": wall time}.
    """
    import torch

    from policies.txl.data import iterate_segments, plan_lanes
    from policies.txl.network import TXLMemory

    if not episodes:
        return {"loss": float("nan"), "per_head": [], "samples": 0, "seconds": 0.0}
    train = optimizer is not None
    policy.train(train)
    n_lanes = min(lanes, len(episodes))
    plan = plan_lanes([len(e) for e in episodes], lanes, seg_len, np.arange(len(episodes)) if order is None
                      else order)
    n_segments = max(sum(-(-len(episodes[i]) // seg_len) for i in lane) for lane in plan)
    memory = TXLMemory.empty(policy.config, n_lanes)
    total, total_heads, n_total, steps = 0.0, None, 0, 0
    base_lr = optimizer.param_groups[0]["lr"] if train else 0.0
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_segments, desc=desc, unit="seg", leave=False, dynamic_ncols=True, file=sys.stderr)
    with torch.set_grad_enabled(train):
        # action chunks: the later commands' targets, for training only (the reported loss is the current command's)
        ahead = policy.config.chunk - 1 if train else 0
        for i, batch in enumerate(iterate_segments(episodes, lanes, seg_len, order, ahead=ahead)):
            memory.reset_lanes(torch.from_numpy(batch.reset))
            n = batch.n_valid
            if n:
                states = torch.from_numpy(batch.states)
                actions = torch.from_numpy(batch.actions)
                valid = torch.from_numpy(batch.valid)
                images = None if batch.images is None else torch.from_numpy(batch.images)
                later = None if batch.ahead is None else tuple(torch.from_numpy(a) for a in batch.ahead)
                loss, per_head, memory = policy.forward_segment(states, actions, valid, memory, images, later,
                                                                chunk_weight)
                if not torch.isfinite(loss):
                    lr = optimizer.param_groups[0]["lr"] if train else None
                    raise TrainingDivergedError(
                        f"{'training' if train else 'validation'} loss is {loss.item()} at epoch {epoch + 1}, "
                        f"segment {i + 1} (lr {lr}): training stopped. Try a lower --lr, --grad_clip=1, or check "
                        "the dataset's observation.state for extreme values")
                if train:
                    if step0 + steps < warmup:
                        for g in optimizer.param_groups:
                            g["lr"] = base_lr * (step0 + steps + 1) / warmup
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    if grad_clip > 0:
                        torch.nn.utils.clip_grad_norm_(policy.parameters(), grad_clip)
                    optimizer.step()
                    steps += 1
                total += float(per_head.sum()) * n
                total_heads = per_head * n if total_heads is None else total_heads + per_head * n
                n_total += n
            if bar is not None:
                dt = time.perf_counter() - t0
                bar.set_postfix(loss=f"{total / max(n_total, 1):.4f}", samples_s=f"{n_total / max(dt, 1e-9):.0f}")
                bar.update(1)
    if bar is not None:
        bar.close()
    if train:
        for g in optimizer.param_groups:
            g["lr"] = base_lr
    return {"loss": total / max(n_total, 1), "per_head": (total_heads / max(n_total, 1)).tolist()
            if total_heads is not None else [], "samples": n_total, "steps": steps,
            "seconds": time.perf_counter() - t0}


# ================================================================================================================
# Checkpoints
# ================================================================================================================


def _write_policy(path: Path, policy, pre, post) -> None:
    """Write a policy folder atomically: into a sibling temp dir, then swap the files in."""
    from policies.txl.folder import save_policy_folder

    path = Path(path)
    tmp = path.parent / f".{path.name}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    save_policy_folder(tmp, policy, pre, post)
    path.mkdir(parents=True, exist_ok=True)
    for f in tmp.iterdir():
        os.replace(f, path / f.name)
    tmp.rmdir()


def save_checkpoint(out: Path, epoch: int, policy, pre, post, optimizer, state: dict, keep: int) -> Path:
    """checkpoints/epoch_NNN: `policy` as a policy folder, and the optimizer, RNG and `state` to resume from."""
    from lerobot.optim.optimizers import save_optimizer_state
    from lerobot.utils.random_utils import save_rng_state

    ckpt = out / CHECKPOINTS_DIR / f"epoch_{epoch:03d}"
    tmp = ckpt.parent / f".{ckpt.name}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / TRAINING_STATE_DIR).mkdir(parents=True)
    from policies.txl.folder import save_policy_folder

    save_policy_folder(tmp / PRETRAINED_MODEL_DIR, policy, pre, post)
    meta = out / TRAINING_REPORT_DIR / "dataset_meta.json"
    if meta.is_file():  # the run's env and datasets: `closed_loop` then evaluates a checkpoint like the output folder
        (tmp / PRETRAINED_MODEL_DIR / TRAINING_REPORT_DIR).mkdir()
        shutil.copy2(meta, tmp / PRETRAINED_MODEL_DIR / TRAINING_REPORT_DIR / meta.name)
    save_optimizer_state(optimizer, tmp / TRAINING_STATE_DIR)
    save_rng_state(tmp / TRAINING_STATE_DIR)
    (tmp / TRAINING_STATE_DIR / TRAINING_STATE_FILE).write_text(json.dumps(state, indent=1))
    shutil.rmtree(ckpt, ignore_errors=True)
    os.replace(tmp, ckpt)
    for old in sorted(ckpt.parent.glob("epoch_*"))[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return ckpt


def latest_checkpoint(out: Path) -> Path | None:
    ckpts = sorted((Path(out) / CHECKPOINTS_DIR).glob("epoch_[0-9][0-9][0-9]"))
    return ckpts[-1] if ckpts else None


def episode_plays(train_eps: list, repeat: list[int]) -> np.ndarray:
    """(N,) int64: how many times each training episode plays per epoch, `repeat[i]` for dataset i
    (`PretrainConfig.dataset_repeat`; []: once)."""
    return np.array([repeat[e.dataset] if e.dataset < len(repeat) else 1 for e in train_eps], dtype=np.int64)


def epoch_order(train_eps: list, repeat: list[int], seed: int, epoch: int) -> np.ndarray:
    """The epoch's training order: indices into `train_eps`, shuffled per (seed, epoch), each as many times as
    `episode_plays` says. With every repeat 1 it is the permutation the runs before `dataset_repeat` used."""
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(2, epoch)))
    return rng.permutation(np.repeat(np.arange(len(train_eps)), episode_plays(train_eps, repeat)))


# PretrainConfig fields of options measured as no gain and deleted (docs/experiments/txl_options.md), at the values
# that meant "off": a checkpoint saved with them at those values resumes
REMOVED_FIELDS = {"ema_decay": 0.0, "change_weight": 1.0, "clearance_weight": 1.0, "clearance_near": 0.06,
                  "start_weight": 1.0, "start_steps": 8, "avoid_weight": 0.0, "avoid_margin": 0.02,
                  "veto_weight": 0.0, "veto_margin": 0.005, "veto_datasets": [], "mirror_augment": False}


def _saved_comparable(saved: dict) -> dict:
    """A checkpoint's recorded `_comparable` config without the deleted fields at their old defaults (a deleted
    option that was on stays, so the comparison refuses to resume it)."""
    from policies.txl.configuration_txl import REMOVED_FIELDS as REMOVED_POLICY_FIELDS

    out = {k: v for k, v in saved.items() if not (k in REMOVED_FIELDS and v == REMOVED_FIELDS[k])}
    if isinstance(out.get("policy"), dict):
        out["policy"] = {k: v for k, v in out["policy"].items()
                         if not (k in REMOVED_POLICY_FIELDS and v == REMOVED_POLICY_FIELDS[k])}
    return out


def _comparable(cfg: PretrainConfig) -> dict:
    import draccus

    d = draccus.encode(cfg)
    for k in ("epochs", "resume", "progress", "threads", "keep_checkpoints"):
        d.pop(k, None)
    for k in ("dataset_repeat", "lr_warmup"):  # off: checkpoints from before the field resume as they did
        if not d.get(k):
            d.pop(k, None)
    pol = d.get("policy") or {}
    for k in ("mirror_signs", "mirror_joint_signs"):  # filled from the dataset, which is compared already
        pol.pop(k, None)
    if not pol.get("mirror"):
        pol.pop("mirror", None)
    if pol.get("mixture") == 1:  # likewise
        pol.pop("mixture", None)
    return json.loads(json.dumps(d))  # tuples -> lists, as read back from JSON


# ================================================================================================================
# Report: Figure 3 and Table 1
# ================================================================================================================


def lr_table(history: list[dict]) -> str:
    lines = ["| Epoch | Learning Rate | Training Loss | Validation Loss |", "|---:|---:|---:|---:|"]
    for h in history:
        lines.append(f"| {h['epoch']} | {h['lr']:.6g} | {h['train_loss']:.4f} | {h['val_loss']:.4f} |")
    return "\n".join(lines)


def plot_losses(history: list[dict], path: Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    ax.plot(ep, [h["train_loss"] for h in history], "o-", label="training loss")
    if any(math.isfinite(h["val_loss"]) for h in history):
        ax.plot(ep, [h["val_loss"] for h in history], "s-", label="validation loss")
    ax.set_xlabel("epoch")
    ax.set_ylabel("cross-entropy (sum over command heads)")
    ax.set_xticks(ep if len(ep) <= 20 else ep[:: max(1, len(ep) // 15)])
    ax.grid(alpha=0.3)
    ax2 = ax.twinx()
    ax2.step(ep, [h["lr"] for h in history], where="mid", color="gray", ls="--", lw=1, label="learning rate")
    ax2.set_ylabel("learning rate", color="gray")
    ax2.set_yscale("log")
    ax2.tick_params(axis="y", colors="gray")
    lines = ax.get_legend_handles_labels()
    lines2 = ax2.get_legend_handles_labels()
    ax.legend(lines[0] + lines2[0], lines[1] + lines2[1], loc="upper right")
    ax.set_title(title or "Training and validation loss (cf. paper Figure 3)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_report(out: Path, history: list[dict], title: str = "") -> None:
    rep = Path(out) / TRAINING_REPORT_DIR
    rep.mkdir(parents=True, exist_ok=True)
    (rep / "history.json").write_text(json.dumps(history, indent=1))
    (rep / "lr_table.md").write_text(lr_table(history) + "\n")
    plot_losses(history, rep / "loss_curve.png", title)


# ================================================================================================================
# Training
# ================================================================================================================


def init_weights(policy, folder: Path) -> None:
    """Load a policy folder's weights into `policy`; ConfigError when the folder describes another model."""
    from policies.txl.folder import load_config
    from policies.txl.modeling_txl import TXLPolicy

    try:
        init_cfg = load_config(folder)
    except Exception as e:  # noqa: BLE001 - a missing or malformed folder, named in the message
        raise ConfigError(f"init_policy={str(folder)!r} is invalid: allowed a policy folder ({e})") from None
    arch = ("d_model", "n_layers", "n_heads", "d_head", "d_inner", "gating", "action_nvec", "cameras", "image_dim",
            "set_inputs", "set_dim", "set_index", "kinematics", "kin_arm", "kin_goal", "chunk", "ensemble",
            "mixture")
    # a folder of one head may seed a mixture (`grown_mixture`); anything else must match
    grow = init_cfg.mixture == 1 < policy.config.mixture
    diff = [f"{k}: folder {getattr(init_cfg, k)!r}, recipe {getattr(policy.config, k)!r}" for k in arch
            if getattr(init_cfg, k) != getattr(policy.config, k) and not (grow and k == "mixture")]
    ours, theirs = policy.config.input_features, init_cfg.input_features
    if {k: tuple(v.shape) for k, v in ours.items()} != {k: tuple(v.shape) for k, v in theirs.items()}:
        diff.append(f"input features: folder {theirs}, datasets {ours}")
    if grow and init_cfg.ensemble > 1:
        diff.append(f"mixture: folder 1, recipe {policy.config.mixture} (an ensemble folder's heads do not grow)")
    if diff:
        raise ConfigError(f"init_policy={str(folder)!r} is invalid: allowed a folder of the same model "
                          f"({'; '.join(diff)})")
    state = TXLPolicy.from_pretrained(folder).state_dict()
    if grow:
        state = grown_mixture(state, policy.config.mixture)
    policy.load_state_dict(state)
    print(f"[pretrain] starting from the weights of {folder}"
          + (f", its head copied into {policy.config.mixture} mixture components" if grow else ""), file=sys.stderr)


def grown_mixture(state: dict, mixture: int, noise: float = 0.1, seed: int = 0) -> dict:
    """A one-head state dict -> the same network with `mixture` components: each a copy of the head with seeded
    noise (noise x the head's weight std; identical copies would get identical gradients forever), the mixture
    weights uniform (their logits' weights and biases zero)."""
    import torch

    g = torch.Generator().manual_seed(seed)
    w, b = state["model.head.weight"], state["model.head.bias"]  # (chunk * C, d), (chunk * C,)
    scale = noise * float(w.std())
    ws = [w + scale * torch.randn(w.shape, generator=g) for _ in range(mixture)]
    out = dict(state)
    out["model.head.weight"] = torch.cat([*ws, w.new_zeros(mixture, w.size(1))])
    out["model.head.bias"] = torch.cat([*(b for _ in range(mixture)), b.new_zeros(mixture)])
    return out


def cleaned_state_range(ref) -> list[list[float]] | None:
    """[min, max] of each state channel before the cleaning's normalisation (formula 5), from the dataset's cleaning
    statistics; None if it has none that match its state channels."""
    if ref.cleaning is None or list(ref.cleaning.names_out) != list(ref.state_names):
        return None
    return [[float(lo), float(hi)] for lo, hi in zip(ref.cleaning.min, ref.cleaning.max)]


def fill_kinematics(pcfg, ref) -> None:
    """policy.kinematics: the dataset's arm, joint-target channels and state ranges into the policy config."""
    from policies.txl.configuration_txl import KIN_JOINTS

    joints = list(KIN_JOINTS)
    missing = [n for n in joints if n not in ref.state_names]
    if missing:
        raise ConfigError(f"policy.kinematics=True is invalid for this dataset: allowed with the joint-target "
                          f"channels {joints} in the state (missing {missing}; state: {ref.state_names})")
    state_range = cleaned_state_range(ref)
    if state_range is None:
        raise ConfigError("policy.kinematics=True is invalid for this dataset: allowed with the cleaning statistics "
                          "of its state (meta/armdata.json has none that match its state channels)")
    arm = ref.armdata["recipe"]["env"]["sim"]["arm"]
    if pcfg.kin_arm and pcfg.kin_arm != arm:
        raise ConfigError(f"policy.kin_arm={pcfg.kin_arm!r} is invalid: allowed the dataset's arm {arm!r} "
                          "(or leave it empty)")
    pcfg.kin_arm = arm
    pcfg.kin_joint_index = [ref.state_names.index(n) for n in joints]
    pcfg.state_range = state_range
    if pcfg.kin_goal:
        goal = [f"{pcfg.kin_goal}.{c}" for c in "xyz"]
        if not set(goal) <= set(ref.state_names):
            prefixes = sorted({n.rsplit(".", 1)[0] for n in ref.state_names if n.endswith(".z")})
            raise ConfigError(f"policy.kin_goal={pcfg.kin_goal!r} is invalid for this dataset: allowed a state-channel "
                              f"prefix with .x .y .z, one of {prefixes} (or \"\")")
        pcfg.kin_goal_index = [ref.state_names.index(n) for n in goal]


def fill_mirror(pcfg, ref, required: bool) -> None:
    """policy.mirror_signs and mirror_joint_signs (and state_range) from the dataset's arm and state names. Left empty
    where the arm has no mirror symmetry or a state channel no known mirror image: a ConfigError saying which if
    `required` (policy.mirror asked for)."""
    from armdata.sim.dh import TABLES, mirror_signs
    from policies.txl.configuration_txl import mirror_signs_from_names

    arm = (((ref.armdata or {}).get("recipe") or {}).get("env") or {}).get("sim", {}).get("arm")
    joints = mirror_signs(TABLES[arm]) if arm in TABLES else None
    signs, why = [], None
    if arm not in TABLES:
        why = f"its meta/armdata.json names no known arm (got {arm!r}; known: {sorted(TABLES)})"
    elif joints is None:
        why = f"the dataset's arm {arm!r} is not its own mirror image (armdata.sim.dh.mirror_signs)"
    elif cleaned_state_range(ref) is None:
        why = "the dataset has no cleaning statistics of its state (meta/armdata.json)"
    else:
        signs, unknown = mirror_signs_from_names(ref.state_names, joints)
        if unknown:
            why = (f"the state channels {unknown} have no known mirror image (build the dataset without them: "
                   "--cleaning.drop)")
    if why:
        if required:
            raise ConfigError(f"policy.mirror=True is invalid for this dataset: {why}")
        pcfg.mirror_signs, pcfg.mirror_joint_signs = [], []
        return
    pcfg.mirror_signs, pcfg.mirror_joint_signs = signs, list(joints)
    if not pcfg.state_range:
        pcfg.state_range = cleaned_state_range(ref)


def pretrain(cfg: PretrainConfig) -> list[dict]:
    """Run (or resume) pretraining as configured; returns the per-epoch history."""
    import draccus
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.optim.optimizers import load_optimizer_state
    from lerobot.utils.random_utils import load_rng_state

    from armdata.constants import ACTION, OBS_STATE
    from armdata.eval.seeds import dataset_seeds
    from policies.txl.configuration_txl import set_fields_from_names, set_index_from_names
    from policies.txl.data import load_datasets, split_episodes
    from policies.txl.modeling_txl import TXLPolicy
    from policies.txl.processor_txl import make_txl_pre_post_processors

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.output)
    pcfg = cfg.policy
    ref, per_ds = load_datasets(cfg.dataset, pcfg.cameras)
    train_eps, val_eps = split_episodes(per_ds, cfg.val_fraction, cfg.seed)
    if not train_eps:
        raise ConfigError(f"dataset={cfg.dataset!r} is invalid: allowed datasets with at least one training "
                          "episode after the validation split")

    pcfg.input_features = {OBS_STATE: PolicyFeature(type=FeatureType.STATE, shape=(len(ref.state_names),)),
                           **{k: PolicyFeature(type=FeatureType.VISUAL, shape=ref.image_shapes[c])
                              for k, c in zip(pcfg.image_keys, pcfg.cameras)}}
    pcfg.output_features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ref.n_actions,))}
    if pcfg.action_nvec and pcfg.action_nvec != ref.nvec:
        raise ConfigError(f"policy.action_nvec={pcfg.action_nvec!r} is invalid: allowed the dataset's command "
                          f"classes {ref.nvec} (or leave it empty)")
    pcfg.action_nvec = ref.nvec
    pcfg.command_deltas = [float(x) for x in ref.codec.deltas]
    pcfg.control_period = 1.0 / ref.fps
    index = set_index_from_names(pcfg.set_inputs, ref.state_names)
    if pcfg.set_index and pcfg.set_index != index:
        raise ConfigError(f"policy.set_index={pcfg.set_index!r} is invalid: allowed the dataset's {index} for "
                          f"set_inputs {pcfg.set_inputs} (or leave it empty)")
    pcfg.set_index = index
    pcfg.set_fields = set_fields_from_names(index, ref.state_names)
    if pcfg.kinematics:
        fill_kinematics(pcfg, ref)
    fill_mirror(pcfg, ref, required=pcfg.mirror)
    pcfg.validate_features()

    torch.manual_seed(cfg.seed)
    policy = TXLPolicy(pcfg)
    pre, post = make_txl_pre_post_processors(pcfg, cleaning=ref.cleaning, codec=ref.codec)
    if cfg.init_policy is not None:
        init_weights(policy, Path(cfg.init_policy))
    optimizer = torch.optim.Adam(policy.parameters(), lr=cfg.lr)
    sched = LRSchedule(cfg.lr_schedule, cfg.lr, cfg.lr_factor, cfg.lr_patience, cfg.lr_threshold)
    history: list[dict] = []
    start = 0
    best_val = math.inf

    if cfg.resume:
        ckpt = latest_checkpoint(out)
        if ckpt is None:
            raise ConfigError(f"resume=True is invalid: allowed only with a checkpoint under {out / CHECKPOINTS_DIR}")
        state = json.loads((ckpt / TRAINING_STATE_DIR / TRAINING_STATE_FILE).read_text())
        saved = _saved_comparable(state["config"])
        if saved != _comparable(cfg):
            diff = sorted(k for k in set(saved) | set(_comparable(cfg)) if saved.get(k) != _comparable(cfg).get(k))
            raise ConfigError(f"resume=True is invalid: allowed only with the recipe of {ckpt} "
                              f"(these fields differ: {diff}; only epochs may change)")
        loaded = TXLPolicy.from_pretrained(ckpt / PRETRAINED_MODEL_DIR)
        policy.load_state_dict(loaded.state_dict())
        optimizer = load_optimizer_state(optimizer, ckpt / TRAINING_STATE_DIR)
        load_rng_state(ckpt / TRAINING_STATE_DIR)
        sched = LRSchedule.from_state_dict(state["schedule"])
        history, start, best_val = state["history"], state["epoch"], state["best_val"]
        best_val = math.inf if best_val is None else best_val
        print(f"[pretrain] resuming from {ckpt} (epoch {start} done)", file=sys.stderr)
    elif (out / CHECKPOINTS_DIR).is_dir():  # a fresh run must not leave an older run's checkpoints to resume from
        old = sorted((out / CHECKPOINTS_DIR).iterdir())
        print(f"[pretrain] starting afresh in {out}: removing {len(old)} checkpoint(s) of an earlier run "
              "(--resume=true continues one instead)", file=sys.stderr)
        shutil.rmtree(out / CHECKPOINTS_DIR)
        shutil.rmtree(out / TRAINING_REPORT_DIR, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    (out / TRAINING_REPORT_DIR).mkdir(exist_ok=True)
    (out / TRAINING_REPORT_DIR / "pretrain_config.json").write_text(json.dumps(draccus.encode(cfg), indent=1))
    (out / TRAINING_REPORT_DIR / "dataset_meta.json").write_text(json.dumps(
        {"root": str(ref.root), "fps": ref.fps, "task": ref.task, "state_names": ref.state_names,
         "datasets": [str(d) for d in cfg.dataset], "armdata": ref.armdata,
         "seeds": dataset_seeds(cfg.dataset)}, indent=1))
    n_params = sum(p.numel() for p in policy.parameters())
    print(f"[pretrain] {len(train_eps)} train / {len(val_eps)} val episodes "
          f"({sum(map(len, train_eps))} / {sum(map(len, val_eps))} steps) from {len(cfg.dataset)} dataset(s); "
          + (f"training episodes played {cfg.dataset_repeat} times per epoch "
             f"({int(np.dot([len(e) for e in train_eps], episode_plays(train_eps, cfg.dataset_repeat)))} steps); "
             if cfg.dataset_repeat else "") +
          f"TXL {pcfg.n_layers}x{pcfg.d_model}, mem_len {pcfg.mem_len} (receptive field {pcfg.receptive_field} "
          f"steps), {n_params / 1e3:.0f}k parameters; lanes {cfg.lanes} x segment {cfg.segment_len}"
          + (f"; sets {pcfg.set_inputs}: {len(pcfg.set_index)} elements of {len(pcfg.set_index[0])} channels"
             if pcfg.set_index else ""), file=sys.stderr)

    for epoch in range(start, cfg.epochs):
        for g in optimizer.param_groups:
            g["lr"] = sched.lr
        order = epoch_order(train_eps, cfg.dataset_repeat, cfg.seed, epoch)
        tr = run_epoch(policy, train_eps, lanes=cfg.lanes, seg_len=cfg.segment_len, optimizer=optimizer,
                       grad_clip=cfg.grad_clip, order=order, epoch=epoch, progress=cfg.progress,
                       chunk_weight=cfg.chunk_weight, desc=f"epoch {epoch + 1}/{cfg.epochs}",
                       warmup=cfg.lr_warmup, step0=sum(h.get("steps", 0) for h in history))
        va = run_epoch(policy, val_eps, lanes=cfg.lanes, seg_len=cfg.segment_len, epoch=epoch)
        val_loss = va["loss"] if val_eps else tr["loss"]  # no validation split: the schedule follows training
        rec = {"epoch": epoch + 1, "lr": sched.lr, "train_loss": tr["loss"], "val_loss": va["loss"],
               "train_per_head": tr["per_head"], "val_per_head": va["per_head"], "train_samples": tr["samples"],
               "steps": tr["steps"],
               "samples_per_s": tr["samples"] / max(tr["seconds"], 1e-9), "seconds": tr["seconds"] + va["seconds"]}
        history.append(rec)
        sched.step(val_loss)
        print(f"[pretrain] epoch {epoch + 1:3d}  lr {rec['lr']:.6g}  train {tr['loss']:.4f}  val {va['loss']:.4f}"
              f"  {rec['samples_per_s']:.0f} samples/s  {rec['seconds']:.1f} s", file=sys.stderr)
        if val_loss < best_val:
            best_val = val_loss
            _write_policy(out, policy, pre, post)  # the output folder holds the best epoch
        state = {"epoch": epoch + 1, "history": history, "schedule": sched.state_dict(),
                 "best_val": None if not math.isfinite(best_val) else best_val, "config": _comparable(cfg)}
        save_checkpoint(out, epoch + 1, policy, pre, post, optimizer, state, cfg.keep_checkpoints)
        write_report(out, history, title=f"TXL pretraining on {ref.task or ref.root.name} (cf. paper Figure 3)")
    if not (out / "model.safetensors").is_file():  # e.g. every validation loss was NaN-free but not better
        _write_policy(out, policy, pre, post)
    return history


def main(argv: list[str] | None = None) -> int:
    """`armdata pretrain RECIPE [--field=value ...]` (`--dataset` may repeat)."""
    import draccus

    from policies.recipe_cli import recipe_argv

    got = recipe_argv("armdata pretrain", PretrainConfig, __doc__, argv, "recipes/pretrain_grasp.yaml")
    if isinstance(got, int):
        return got
    recipe, rest = got
    try:
        args = _merge_dataset_args(rest)
        cfg = draccus.parse(PretrainConfig, config_path=recipe, args=args)
    except SystemExit as e:  # argparse: unknown option (already printed)
        return int(e.code or 2)
    except Exception as e:  # draccus decoding errors, wrapping our ConfigError from __post_init__
        from policies.txl.folder import root_cause

        print(f"armdata pretrain: {recipe}: {root_cause(e)}", file=sys.stderr)
        return 2
    try:
        history = pretrain(cfg)
    except (TrainingDivergedError, ConfigError, ValueError, FileNotFoundError) as e:
        print(f"armdata pretrain: {e}", file=sys.stderr)
        return 1
    print(lr_table(history))
    rep = Path(cfg.output) / TRAINING_REPORT_DIR
    print(f"\npolicy folder: {cfg.output}\nloss curve:    {rep / 'loss_curve.png'}\ntable:         "
          f"{rep / 'lr_table.md'}")
    return 0


def _merge_dataset_args(args: list[str]) -> list[str]:
    """`--dataset=A --dataset B` (or `--dataset=[A,B]`) -> one `--dataset=[A,B]` for draccus."""
    values, rest, i = [], [], 0
    while i < len(args):
        a = args[i]
        if a == "--dataset" and i + 1 < len(args):
            values.append(args[i + 1])
            i += 2
            continue
        if a.startswith("--dataset="):
            values.append(a.split("=", 1)[1])
        else:
            rest.append(a)
        i += 1
    if not values:
        return rest
    items = []
    for v in values:
        v = v.strip()
        if v.startswith("[") and v.endswith("]"):
            items += [x.strip().strip("'\"") for x in v[1:-1].split(",") if x.strip()]
        else:
            items.append(v)
    return [*rest, "--dataset=" + json.dumps(items)]


if __name__ == "__main__":
    sys.exit(main())
